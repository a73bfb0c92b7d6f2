"""The stage tasks ``himo.{stage}`` and their errback ``himo.on_error``, on the app of
:mod:`services.worker.celery_app`.

Each stage task runs :func:`services.jobs.run_stage` and sends the next stage itself (after its
output is stored, before its late ack) with retries, instead of a Celery chain whose publish
failure would drop the rest of the pipeline. With ``HIMO_FUSE_STAGES`` (the default) a worker that
consumes the next stage's queue runs it in the same task instead (the arrays are in its memory; no
publish, no Redis round trip, no second decode of the input on another worker); every stage keeps
its own lease, attempt count and stored output, and a redelivered message resumes the chain at the
first stage not done (``run_stage(..., follow=True)``), so a worker killed in a later stage loses
nothing. The task's time limit then bounds the stages it runs together. Transient store errors are retried in the worker
(``_retrying``); a duplicate delivery of a stage running elsewhere re-checks later
(:class:`services.jobs.StageBusy`).
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from typing import Optional

from celery.exceptions import SoftTimeLimitExceeded
from kombu.exceptions import OperationalError as KombuOperationalError
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import OutOfMemoryError, ReadOnlyError, TryAgainError
from redis.exceptions import TimeoutError as RedisTimeoutError

from ..config import QUEUE_CPU, WORKER_QUEUES, soft_time_limit_s
from ..jobs.model import NEXT_STAGE, STAGE_QUEUE
from ..jobs.stages import StageBusy, fail_unexpected, run_stage
from .celery_app import _ensure_configured, app, env

log = logging.getLogger("himo.worker")

__all__ = ["chain_for", "on_error", "ground", "flow", "compensate", "metrics", "autolabel"]


# Transient store errors: connection loss, timeouts, Redis loading its AOF after a restart, and
# Redis out of memory (noeviction). They are retried *in the worker process* with capped backoff
# until the store answers (bounded by the task's soft time limit), never through Celery's retry:
# that needs the broker, which is the thing that is down, and a failed retry publish drops the task.
TRANSIENT = (RedisConnectionError, RedisTimeoutError, OutOfMemoryError, ReadOnlyError, TryAgainError,
             KombuOperationalError)


def _retrying(fn, what: str, give_up_after: Optional[float] = None):
    delay, t0 = 0.25, time.monotonic()
    while True:
        try:
            return fn()
        except TRANSIENT as exc:
            if give_up_after is not None and time.monotonic() - t0 > give_up_after:
                raise
            log.warning("%s: store unavailable (%s: %s); retrying in %.1f s", what, type(exc).__name__, exc, delay)
            time.sleep(delay)
            delay = min(delay * 2, 5.0)


def _sig(stage: str, ctx: dict):
    settings = _ensure_configured()
    limits = {}
    hard = settings.time_limit_s(stage)
    if hard != settings.task_time_limit_s:  # per message (autolabel: HIMO_AUTOLABEL_TIME_LIMIT_S)
        limits = {"time_limit": hard, "soft_time_limit": soft_time_limit_s(hard)}
    return app.signature(f"himo.{stage}", args=(ctx,), queue=STAGE_QUEUE[stage],
                         link_error=[on_error.s(ctx["job_id"], ctx["item"]).set(queue=QUEUE_CPU)], **limits)


def _send(stage: str, ctx: dict, countdown: Optional[float] = None) -> None:
    """Publish a stage task (retried until the broker takes it: the current task is acked only
    after this returns, so a stage is never lost between two tasks)."""
    _retrying(lambda: _sig(stage, ctx).apply_async(countdown=countdown), f"publish himo.{stage}")


def consumed_queues() -> tuple[str, ...]:
    """The queues this worker consumes (``himo worker --queues``; all of them by default)."""
    return tuple(q for q in os.environ.get("HIMO_WORKER_QUEUES", ",".join(WORKER_QUEUES)).split(",") if q)


def _soft_limit(exc: BaseException) -> bool:
    """Whether ``exc`` is the soft time limit, also when the signal landed inside compiled code: a
    numba kernel interrupted by it returns with the exception set, and Python raises SystemError
    with the SoftTimeLimitExceeded as its cause (seen as a rare ``internal`` failure of a timed-out
    job)."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, SoftTimeLimitExceeded):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def _task(stage: str):
    @app.task(name=f"himo.{stage}", bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None)
    def _run(self, ctx):
        if not ctx:
            return None
        e = env()
        token = f"{e.worker_id}:{uuid.uuid4().hex[:12]}"  # this delivery
        fuse = e.settings.fuse_stages
        cur, cur_ctx = stage, ctx
        try:
            while True:
                nxt = NEXT_STAGE[cur]
                here = fuse and nxt is not None and STAGE_QUEUE[nxt] in consumed_queues()
                out = _retrying(lambda: run_stage(cur, cur_ctx, e, token=token, follow=fuse, local_next=here),
                                f"stage {cur}")
                if out is None or nxt is None:
                    break
                if here:
                    # this worker takes the next stage's queue: run it here, on the arrays this
                    # process holds, instead of a publish and (on another worker) a Redis round
                    # trip and a second decode of the input
                    cur, cur_ctx = nxt, out
                    continue
                _send(nxt, out)
                break
        except StageBusy as busy:
            # a duplicate delivery while the stage runs elsewhere: a copy re-checks later (if that
            # execution dies its lease lapses and the copy runs it: redelivered once, not lost)
            log.info("himo.%s of %s/%s runs elsewhere; re-checking in %.1f s", cur, ctx["job_id"],
                     ctx["item"], busy.retry_in_s)
            _send(cur, cur_ctx, countdown=busy.retry_in_s)
        except Exception as exc:
            if not _soft_limit(exc):
                raise
            _retrying(lambda: fail_unexpected(e, ctx["job_id"], ctx["item"],
                                              f"stage '{cur}' exceeded its time limit "
                                              f"({e.settings.time_limit_s(cur)} s)", code="timeout"),
                      "fail job", give_up_after=60)
        return None

    return _run


ground = _task("ground")
flow = _task("flow")
compensate = _task("compensate")
metrics = _task("metrics")
autolabel = _task("autolabel")


@app.task(name="himo.on_error", acks_late=True)
def on_error(request, exc, traceback, job_id, item):
    """Errback of each stage task (an unexpected exception, the hard time limit): the item fails
    visibly instead of hanging. Celery calls a link_error task whose signature takes more than one
    argument in the failing worker as ``errback(request, exc, traceback, *its own args)``
    (``celery.backends.base.Backend._call_task_errbacks``); a one-argument errback would instead be
    sent as a task with the failed task's id."""
    from celery.exceptions import TimeLimitExceeded

    task = getattr(request, "task", None) or "stage"
    code = "timeout" if isinstance(exc, TimeLimitExceeded) else "internal"
    what = (f"{task} exceeded its hard time limit ({env().settings.time_limit_s(str(task).rsplit('.', 1)[-1])} s)"
            if code == "timeout"
            else f"{task} crashed: {type(exc).__name__}: {exc}")
    _retrying(lambda: fail_unexpected(env(), job_id, item, what, code=code), "fail job", give_up_after=30)


def chain_for(job_id: str, item: int, stage: str = "ground"):
    """The first stage of item ``item`` (``ground`` for undistortion, ``autolabel``); each stage
    sends the next one itself, see ``_send``."""
    _ensure_configured()
    return _sig(stage, {"job_id": job_id, "item": item})
