"""How the API hands jobs to Celery: one task chain per item (``CeleryDispatcher``), and the choice
between it and the embedded runner (:func:`make_dispatcher`), and the :class:`Reconciler` that sends
again an accepted item whose task was lost. The engine (:mod:`services.jobs`) knows nothing of
Celery; this is the one place the two meet."""

from __future__ import annotations

import base64
import json
import logging
import threading
from typing import Iterable, Optional

from ..config import QUEUE_AUTOLABEL, QUEUE_FLOW, WORKER_QUEUES, Settings
from ..jobs.embedded import EmbeddedDispatcher
from ..jobs.model import TASK_STAGES, ItemView, first_stage, task_of
from ..store import ACTIVE, Store

__all__ = ["CeleryDispatcher", "Reconciler", "make_dispatcher"]

log = logging.getLogger("himo.dispatch")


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

    def start_reconciler(self) -> None:
        """Run :class:`Reconciler` every ``HIMO_RECONCILE_INTERVAL_S`` in a daemon thread (the
        API's lifespan starts it; one pass at a time across replicas, by a lock in Redis)."""
        if self.settings.reconcile_interval_s <= 0 or getattr(self, "_reconciler", None) is not None:
            return
        self._reconciler = Reconciler(self.store, resend=self._resend)
        self._stop = threading.Event()
        every = self.settings.reconcile_interval_s

        def loop():
            while not self._stop.wait(every):
                try:
                    self._reconciler.run(lock_s=every)
                except Exception as exc:  # Redis down: the next pass tries again
                    log.warning("reconcile pass failed: %s: %s", type(exc).__name__, exc)

        threading.Thread(target=loop, name="himo-reconcile", daemon=True).start()

    def _resend(self, job: dict, item: int) -> None:
        from .tasks import chain_for

        chain_for(job["id"], item, first_stage(job)).apply_async()

    def shutdown(self) -> None:
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()


def _message_item(raw) -> Optional[tuple[str, int]]:
    """(job id, item) of one kombu message (a queue entry, or the message of an unacked entry), or
    None for anything else (an errback, a foreign message)."""
    try:
        msg = json.loads(raw) if isinstance(raw, (bytes, str)) else raw
        if isinstance(msg, list):  # unacked: [message, exchange, routing key]
            msg = msg[0]
            msg = json.loads(msg) if isinstance(msg, (bytes, str)) else msg
        if not str(msg.get("headers", {}).get("task", "")).startswith("himo."):
            return None
        body = msg["body"]
        if msg.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        ctx = args[0] if args and isinstance(args[0], dict) else None
        if ctx and "job_id" in ctx and "item" in ctx:
            return str(ctx["job_id"]), int(ctx["item"])
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        pass
    return None


class Reconciler:
    """Re-sends the stage of an accepted item that nothing will run any more.

    kombu's Redis transport pops a task (BRPOP) before it records it as unacknowledged: a worker
    killed or frozen in between takes the task with it, and its job would wait for ever. A pass
    lists the items of active jobs (``himo:jobs:queued|running``) that are neither done nor
    failed and have no live stage lease; when there are any, it reads every queued and every
    unacknowledged message, and an item none of them names is *orphaned*. An item orphaned in two
    passes in a row is re-sent from its first stage (``run_stage(follow=True)`` resumes at the first
    stage not done). The two passes keep the sub-second gaps in which a live item is between
    messages (a publish on its way, a BRPOP reply being read) from counting; a re-send that was
    not needed costs nothing but a duplicate, which the stage leases and the content-addressed
    outputs make a no-op.
    """

    LOCK = "himo:reconcile:lock"

    def __init__(self, store: Store, resend, queues: Iterable[str] = WORKER_QUEUES) -> None:
        self.store = store
        self.r = store.r  # the Redis store (the Celery dispatcher exists only with Redis)
        self.resend = resend
        self.queues = tuple(queues)
        self.suspects: set[tuple[str, int]] = set()

    def run(self, lock_s: float = 60) -> list[tuple[str, int]]:
        """One pass (skipped while another replica's holds the lock); the items re-sent."""
        if not self.r.set(self.LOCK, "1", nx=True, px=max(1000, int(lock_s * 1000 * 0.9))):
            return []
        return self.pass_once()

    def _unleased(self) -> dict[tuple[str, int], dict]:
        ids = sorted({x.decode() if isinstance(x, bytes) else x
                      for x in self.r.sunion([f"himo:jobs:{s}" for s in ACTIVE])})
        out: dict[tuple[str, int], dict] = {}
        for jid in ids:
            job = self.store.get_job(jid)
            if job is None or job.get("state") not in ACTIVE:
                continue
            stages = TASK_STAGES[task_of(job)]
            for i in range(len(job.get("items") or [])):
                iv = ItemView(job, i)
                if iv.done or iv.error:
                    continue
                p = self.r.pipeline()
                for st in stages:
                    p.exists(f"himo:lease:{jid}:{i}:{st}")
                if not any(p.execute()):
                    out[(jid, i)] = job
        return out

    def _named_by_messages(self) -> set[tuple[str, int]]:
        named: set[tuple[str, int]] = set()
        keys = [k for q in self.queues for k in self.r.scan_iter(match=f"{q}*") if self.r.type(k) == b"list"]
        for k in keys:
            for raw in self.r.lrange(k, 0, -1):
                it = _message_item(raw)
                if it:
                    named.add(it)
        for raw in self.r.hvals("unacked"):
            it = _message_item(raw)
            if it:
                named.add(it)
        return named

    def pass_once(self) -> list[tuple[str, int]]:
        unleased = self._unleased()
        if not unleased:
            self.suspects = set()
            return []
        named = self._named_by_messages()
        orphaned = {k for k in unleased if k not in named}
        again = sorted(orphaned & self.suspects)
        for jid, i in again:
            log.warning("job %s item %d: no queued or unacknowledged task and no running stage in two passes; "
                        "sending it again", jid, i)
            self.resend(unleased[(jid, i)], i)
            self.store.inc_stat("reconciled_total", 1, stage=first_stage(unleased[(jid, i)]))
        self.suspects = orphaned - set(again)
        return again


def make_dispatcher(settings: Settings, store: Store):
    return CeleryDispatcher(settings, store) if settings.redis_url else EmbeddedDispatcher(settings, store)
