"""Celery on Redis: the four stage tasks, their settings, and the worker child's start-up.

Settings follow service-notes §3.2: late ack + reject on worker loss (a SIGKILLed worker's task is
redelivered), prefetch 1, JSON only (no pickle), hard/soft time limits (prefork pool only),
visibility timeout above the hard limit, bounded retries for transient Redis errors, and an
attempt counter per stage in the job record that dead-letters an input after
``HIMO_MAX_ATTEMPTS`` executions (Celery requeues worker-lost tasks unconditionally, so without it
an input that kills its worker would loop forever).

The estimator is built in ``worker_process_init`` — in each child, after the fork, never in the
parent (CUDA and ONNX Runtime do not survive a fork). Queues: ``himo.cpu`` (ground, compensate,
metrics) and ``himo.flow`` (scene flow: the GPU queue when the estimator uses one).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from pathlib import Path
from typing import Optional

from celery import Celery, chain, signals
from celery.exceptions import SoftTimeLimitExceeded
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError

from ..config import QUEUE_CPU, QUEUE_FLOW, QUEUES, Settings
from ..jobs import STAGE_QUEUE, WorkerEnv, fail_unexpected, run_stage
from ..store import RedisStore

log = logging.getLogger("himo.worker")

app = Celery("himo")
_env: Optional[WorkerEnv] = None
_settings: Optional[Settings] = None


def configure(settings: Settings) -> Celery:
    """Point the app at ``settings.redis_url`` with the reliability settings above."""
    global _settings
    _settings = settings
    limit = settings.task_time_limit_s
    app.conf.update(
        broker_url=settings.redis_url,
        result_backend=None,
        task_ignore_result=True,
        task_serializer="json", accept_content=["json"], result_serializer="json",
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        task_time_limit=limit,
        task_soft_time_limit=max(1, limit - 30) if limit > 60 else max(1, int(limit * 0.8)),
        task_track_started=True,
        task_default_queue=QUEUE_CPU,
        task_routes={f"himo.{s}": {"queue": q} for s, q in STAGE_QUEUE.items()},
        broker_transport_options={"visibility_timeout": settings.visibility_timeout_s,
                                  # sweep for tasks of dead workers every interval (kombu's default
                                  # throttle of 10 would make it 10x slower)
                                  "unacked_restore_interval": settings.restore_interval_s,
                                  "unacked_restore_throttle": 1,
                                  "socket_timeout": 5, "socket_connect_timeout": 2,
                                  "retry_on_timeout": True},
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0, "interval_step": 0.2,
                                   "interval_max": 0.5},
        worker_cancel_long_running_tasks_on_connection_loss=True,
        worker_max_tasks_per_child=200,
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
        broker_heartbeat=0,
    )
    return app


def _ensure_configured() -> Settings:
    if _settings is None:
        configure(Settings.from_env())
    return _settings  # type: ignore[return-value]


if os.environ.get("HIMO_REDIS_URL"):  # so that `celery -A services.worker.celery_app worker` works too
    configure(Settings.from_env())


def env() -> WorkerEnv:
    global _env
    if _env is None:
        s = _ensure_configured()
        _env = WorkerEnv(s, RedisStore(s.redis_url))
    return _env


@signals.worker_process_init.connect
def _child_start(**_):
    """Each pool child: open its own Redis connections, load the estimator, start heartbeats."""
    global _env
    _env = None
    e = env()
    try:
        e.estimator(e.settings.estimator)
    except Exception:  # a broken estimator must show as not-ready, not crash-loop silently
        log.exception("could not load estimator %s", e.settings.estimator)
    queues = [q for q in os.environ.get("HIMO_WORKER_QUEUES", ",".join(QUEUES)).split(",") if q]
    wid = f"{socket.gethostname()}:{os.getpid()}"
    ready_file = Path(e.settings.worker_ready_file)

    def beat():
        while True:
            try:
                e.store.heartbeat(wid, {"id": wid, "pid": os.getpid(), "queues": queues,
                                        "estimators": e.loaded_estimators})
                if e.settings.estimator in e.loaded_estimators:
                    ready_file.touch()
            except Exception as exc:  # Redis down: keep trying, the probe goes stale meanwhile
                log.warning("heartbeat failed: %s", exc)
            time.sleep(5)

    threading.Thread(target=beat, name="himo-heartbeat", daemon=True).start()


# transient store errors are retried (bounded, with backoff); input errors never (run_stage fails the job)
_RETRY = dict(autoretry_for=(RedisConnectionError, RedisTimeoutError), max_retries=2, retry_backoff=1,
              retry_backoff_max=10, retry_jitter=True)


def _task(stage: str):
    @app.task(name=f"himo.{stage}", bind=True, acks_late=True, reject_on_worker_lost=True, **_RETRY)
    def _run(self, ctx):
        try:
            return run_stage(stage, ctx, env())
        except SoftTimeLimitExceeded:
            if ctx:
                fail_unexpected(env(), ctx["job_id"], ctx["item"],
                                f"stage '{stage}' exceeded its time limit "
                                f"({env().settings.task_time_limit_s} s)", code="timeout")
            return None

    return _run


ground = _task("ground")
flow = _task("flow")
compensate = _task("compensate")
metrics = _task("metrics")


@app.task(name="himo.on_error", acks_late=True)
def on_error(task_id, job_id, item):
    """Errback (hard time limit, unexpected exception): the job fails visibly instead of hanging."""
    fail_unexpected(env(), job_id, item, f"task {task_id} failed or exceeded its hard time limit")


def chain_for(job_id: str, item: int):
    _ensure_configured()
    ctx = {"job_id": job_id, "item": item}
    return chain(ground.s(ctx).set(queue=QUEUE_CPU), flow.s().set(queue=QUEUE_FLOW),
                 compensate.s().set(queue=QUEUE_CPU), metrics.s().set(queue=QUEUE_CPU)
                 ).on_error(on_error.s(job_id, item).set(queue=QUEUE_CPU))
