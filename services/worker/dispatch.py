"""How the API hands jobs to Celery: one task chain per item (``CeleryDispatcher``), and the choice
between it and the embedded runner (:func:`make_dispatcher`). The engine (:mod:`services.jobs`)
knows nothing of Celery; this is the one place the two meet."""

from __future__ import annotations

from ..config import QUEUE_AUTOLABEL, QUEUE_FLOW, Settings
from ..jobs.embedded import EmbeddedDispatcher
from ..jobs.model import first_stage
from ..store import Store

__all__ = ["CeleryDispatcher", "make_dispatcher"]


class CeleryDispatcher:
    """Sends each item as a Celery chain of the four stage tasks."""

    mode = "celery"

    def __init__(self, settings: Settings, store: Store) -> None:
        from .celery_app import configure

        self.settings = settings
        self.store = store
        self.app = configure(settings)
        # the API's own copy of the served model: GET /v1/models, the options check and readiness
        # (the workers' copies are in their memory; their heartbeats name the version they loaded)
        from ..models import load_served
        from himo_lib.errors import ConfigError

        self.model, self.model_error = None, None
        try:
            self.model = load_served(settings)
        except ConfigError as exc:
            self.model_error = str(exc)

    def queue_depth(self) -> dict[str, int]:
        from ..config import WORKER_QUEUES

        return self.store.queue_depths(WORKER_QUEUES)

    def consumers(self, queue: str) -> int:
        """Worker processes with a fresh heartbeat that consume ``queue``."""
        return sum(1 for w in self.store.workers() if queue in w.get("queues", []))

    def ready(self) -> dict:
        from ..config import QUEUES

        ws = self.store.workers()
        per_q = {q: [w for w in ws if q in w.get("queues", [])] for q in QUEUES}
        est = [w for w in per_q[QUEUE_FLOW] if self.settings.estimator in w.get("estimators", [])]
        n_auto = sum(1 for w in ws if QUEUE_AUTOLABEL in w.get("queues", []))
        out = {}
        if self.model is not None:
            v = self.model.version
            serving = [w for w in per_q[QUEUE_FLOW] if any(m.get("version") == v for m in w.get("models", []))]
            # required when configured (HIMO_ESTIMATOR=seflowpp or HIMO_MODEL); the shipped model
            # merely present: reported only (undistortion with other estimators works without it)
            out["model"] = {"ok": bool(serving), "required": self.settings.serves_model_strictly(),
                            "detail": f"{len(serving)} flow workers have loaded "
                                      f"{self.model.public()['file']} sha256 {v[:12]}"}
        elif self.model_error is not None or self.settings.serves_model_strictly():
            out["model"] = {"ok": False, "detail": f"served model not loaded: {self.model_error or 'loading'}"}
        return {**out, "workers": {"ok": all(per_q.values()),
                            "detail": {q: len(v) for q, v in per_q.items()}},
                "estimator": {"ok": bool(est), "detail": f"{len(est)} flow workers have "
                                                         f"'{self.settings.estimator}' loaded"},
                # not required for readiness: undistortion works without it; autolabel submissions
                # get 503 while no worker consumes the queue
                "autolabel": {"ok": n_auto > 0, "required": False,
                              "detail": f"{n_auto} workers consume {QUEUE_AUTOLABEL}"}}

    async def wait_final(self, job_id: str, timeout: float) -> None:
        await self.store.wait_final(job_id, timeout)

    def submit(self, job: dict) -> None:
        from .tasks import chain_for

        stage = first_stage(job)
        for i in range(len(job["items"])):
            chain_for(job["id"], i, stage).apply_async()

    def shutdown(self) -> None:
        pass


def make_dispatcher(settings: Settings, store: Store):
    return CeleryDispatcher(settings, store) if settings.redis_url else EmbeddedDispatcher(settings, store)
