"""Embedded mode: items run on a thread pool in the API process (``himo serve`` without Redis)."""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor

from ..config import Settings
from ..store import TERMINAL, Store
from .runtime import WorkerEnv
from .stages import fail_unexpected, run_item

log = logging.getLogger("himo.jobs")

__all__ = ["EmbeddedDispatcher"]


class EmbeddedDispatcher:
    """Runs items on a thread pool in this process (``himo serve`` without Redis)."""

    mode = "embedded"

    def __init__(self, settings: Settings, store: Store) -> None:
        self.settings = settings
        self.env = WorkerEnv(settings, store)  # loads the served model (HIMO_MODEL), once
        try:
            self.env.estimator(settings.estimator)  # loaded before we report ready
        except Exception:  # e.g. seflowpp without a loadable model: not ready, with the reason
            if self.env.model_error is None:
                raise
            log.error("default estimator %s not loaded: %s", settings.estimator, self.env.model_error)
        self._pool = ThreadPoolExecutor(max_workers=max(1, settings.embedded_workers),
                                        thread_name_prefix="himo-job")
        self._pending = 0
        self._lock = threading.Lock()
        self._waiters: dict[str, list] = {}

    def queue_depth(self) -> dict[str, int]:
        return {"embedded": self._pending}

    def consumers(self, queue: str) -> int:
        """Processes that would run a task of ``queue``: this process's job threads."""
        return max(1, self.settings.embedded_workers)

    async def wait_final(self, job_id: str, timeout: float) -> None:
        """Return when the job reaches a final state or after ``timeout`` s, without polling:
        a poller waking the event loop every few ms slowed the job thread by ~20 % (measured)."""
        import asyncio

        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with self._lock:
            self._waiters.setdefault(job_id, []).append((loop, fut))
        try:
            if self.env.store.job_state(job_id) in (None, *TERMINAL):
                return
            await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            pass
        finally:
            with self._lock:
                ws = self._waiters.get(job_id, [])
                if (loop, fut) in ws:
                    ws.remove((loop, fut))
                if not ws:
                    self._waiters.pop(job_id, None)

    def notify(self, job_id: str) -> None:
        """Wake the requests waiting on ``job_id`` (after it finished or was cancelled)."""
        with self._lock:
            ws = list(self._waiters.get(job_id, []))
        for loop, fut in ws:
            loop.call_soon_threadsafe(lambda f=fut: f.done() or f.set_result(None))

    @property
    def model(self):
        """The served model (:class:`services.models.ServedModel`) of this process, or None."""
        return self.env.model

    def ready(self) -> dict:
        out = {"workers": {"ok": True, "detail": f"embedded, {self.settings.embedded_workers} threads"},
               "estimator": {"ok": self.settings.estimator in self.env.loaded_estimators,
                             "detail": self.env.loaded_estimators}}
        if self.env.model is not None:
            m = self.env.model
            out["model"] = {"ok": True, "detail": f"{m.estimator} {m.public()['file']} sha256 {m.version[:12]} "
                                                  f"({m.backend}) loaded"}
        elif self.env.model_error is not None or self.settings.serves_model_strictly():
            out["model"] = {"ok": False, "detail": f"served model not loaded: {self.env.model_error or 'loading'}"}
        return out

    def submit(self, job: dict) -> None:
        for i in range(len(job["items"])):
            with self._lock:
                self._pending += 1
            self._pool.submit(self._run, job["id"], i)

    def _run(self, job_id: str, i: int) -> None:
        with self._lock:
            self._pending -= 1
        try:
            run_item(self.env, job_id, i)
        except Exception as exc:  # a bug: fail the job visibly, keep the pool alive
            log.exception("embedded job %s crashed", job_id)
            fail_unexpected(self.env, job_id, i, exc)
        if self.env.store.job_state(job_id) in (None, *TERMINAL):
            self.notify(job_id)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
