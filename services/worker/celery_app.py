"""Celery on Redis: the app, its settings, the worker child's start-up and the supervised worker.

The stage tasks are in :mod:`services.worker.tasks` (loaded by the worker through ``include``;
task names ``himo.{stage}`` unchanged, so messages in flight across an upgrade still run).

Settings follow service-notes §3.2: late ack + reject on worker loss (a SIGKILLed worker's task is
redelivered), prefetch 1, JSON only (no pickle), hard/soft time limits (prefork pool only),
visibility timeout above the hard limit, transient Redis errors (down, loading, out of memory)
retried in the worker until Redis answers, and an attempt counter per stage in the job record that
dead-letters an input after ``HIMO_MAX_ATTEMPTS`` executions (Celery requeues worker-lost tasks
unconditionally, so without it an input that kills its worker would loop forever). Attempts count
executions, not deliveries: a stage holds a lease while it runs (services/jobs/stages.py), so a duplicate
delivery is re-checked later instead of run twice.

Each stage task sends the next one itself (after its output is stored, before its late ack) with
retries, instead of a Celery chain whose publish failure would drop the rest of the pipeline.
``on_error`` is every stage's errback. ``run_worker`` supervises the Celery worker process and
restarts it when it exits (``himo worker``). The Redis transport is kombu's with OOM-tolerant
delivery bookkeeping (``Transport``).

The estimator is built in ``worker_process_init`` — in each child, after the fork, never in the
parent (CUDA and ONNX Runtime do not survive a fork). The served model (``HIMO_MODEL``, estimator
``seflowpp``) is loaded there too, once per child, before the child takes a task (the pool waits up
to ``worker_proc_alive_timeout`` for it); the child's heartbeat names it (estimator, sha256, backend),
and its ready file is touched only once it is loaded. The supervisor (``main``/``himo worker``)
loads it once first: a missing or corrupt file is one line and exit status 2, before any child. Queues: ``himo.cpu`` (ground, compensate,
metrics), ``himo.flow`` (scene flow: the GPU queue when the estimator uses one) and
``himo.autolabel`` (the one-stage autolabel jobs: a whole scene per task, so a backlog of them never
sits in front of the short CPU stages; kombu's Redis consumer alternates between the queues a
worker consumes). A worker consumes all three unless told otherwise (``-Q``).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Optional

from celery import Celery, signals
from kombu.transport import redis as _kredis
from redis.exceptions import OutOfMemoryError, ReadOnlyError

from ..config import QUEUE_CPU, WORKER_QUEUES, Settings, soft_time_limit_s
from ..jobs.model import STAGE_QUEUE
from ..jobs.runtime import WorkerEnv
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
        task_soft_time_limit=soft_time_limit_s(limit),
        task_track_started=True,
        task_default_queue=QUEUE_CPU,
        task_routes={f"himo.{s}": {"queue": q} for s, q in STAGE_QUEUE.items()},
        broker_transport_options={"visibility_timeout": settings.visibility_timeout_s,
                                  # sweep for tasks of dead workers every interval (kombu's default
                                  # throttle of 10 would make it 10x slower)
                                  "unacked_restore_interval": settings.restore_interval_s,
                                  "unacked_restore_throttle": 1,
                                  # the sweep holds a lock in Redis for its few milliseconds; a
                                  # worker SIGKILLed (or Redis killed) while it holds it left it
                                  # for kombu's 300 s, and no worker redelivered anything until then
                                  # (seen: the SIGKILL cluster test timed out with the lock set by
                                  # the killed worker). Restores are WATCH/MULTI transactions, so two
                                  # sweeps at once cannot restore a task twice: a short lock is safe
                                  "unacked_mutex_expire": max(5, 3 * settings.restore_interval_s),
                                  "socket_timeout": 5, "socket_connect_timeout": 2,
                                  "retry_on_timeout": True},
        broker_transport="services.worker.celery_app:Transport",
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0, "interval_step": 0.2,
                                   "interval_max": 0.5},
        # a stage running when the broker connection drops keeps going: its store calls retry until
        # Redis is back (``_retrying``), it sends the next stage and finishes. Its late ack may be
        # lost with the old connection; the redelivered copy then finds the stage done and is
        # dropped (stage leases, services/jobs/stages.py). Cancelling it instead (True) would leave the job
        # waiting a whole visibility timeout (2 h by default) after every Redis blip.
        worker_cancel_long_running_tasks_on_connection_loss=False,
        worker_max_tasks_per_child=200,
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
        # a pool child loads its estimator and the served model in worker_process_init before it
        # reports up; Celery's default of 4 s kills a child that imports torch on a busy machine
        worker_proc_alive_timeout=180.0,
        broker_heartbeat=0,
        # no remote-control (pidbox) subscription. Its pub/sub read is the one blocking read in the
        # consumer's event loop, and redis-py reconnects it transparently: when Redis restarts
        # while its clients' sockets stay open (a SIGKILL during an AOF rewrite: the rewrite child
        # holds them until it exits, by when the new Redis answers), the read reconnected to the
        # new server and waited there for a control message for ever. The consumer never saw the
        # connection loss and never took another task (reproduced: tests/e2e/test_service_cluster.py,
        # the Redis-down test). Nothing here uses `celery inspect`/`control`: liveness and readiness
        # come from the store heartbeats and the consumer watch (ConsumerWatch).
        worker_enable_remote_control=False,
        include=["services.worker.tasks"],  # the stage tasks, registered when a worker starts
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


class ConsumerWatch:
    """Whether this worker's Celery consumer still takes work, judged from a pool child.

    A worker whose consumer stops taking tasks still looks alive: its process runs, its child's
    heartbeat goes on (service-notes §5.1; celery#8030, #10205). With prefetch 1 an attached
    consumer hands a waiting task to an idle child within a second, so a child that has been idle
    for ``stall_s`` while every sample of the queues its worker consumes saw a task waiting is
    looking at a detached consumer. :meth:`sample` says so; the heartbeat thread then restarts the
    worker (:func:`_restart_worker`). A sample that cannot be taken (Redis down) or that finds the
    queues empty starts the count again, and so does a running task.

    Deferred tasks (a countdown re-check of a busy stage) are held by the consumer, not left in the
    queue, so they never count as waiting."""

    def __init__(self, stall_s: float, now: float) -> None:
        self.stall_s = stall_s
        self.running = 0
        self.idle_since = now
        self.waiting_since: Optional[float] = None

    def task_started(self) -> None:
        self.running += 1

    def task_ended(self, now: float) -> None:
        self.running = max(0, self.running - 1)
        if not self.running:
            self.idle_since = now

    def sample(self, depths: Optional[dict], now: float) -> Optional[str]:
        """The evidence of a stall (a sentence) when there is one, else None. ``depths``: queue →
        tasks waiting, None when they could not be read."""
        if self.stall_s <= 0 or self.running or not depths or not any(depths.values()):
            self.waiting_since = None
            return None
        if self.waiting_since is None:
            self.waiting_since = now
        since = max(self.waiting_since, self.idle_since)
        if now - since < self.stall_s:
            return None
        waiting = ", ".join(f"{q}: {n}" for q, n in sorted(depths.items()) if n)
        return f"tasks waiting ({waiting}) while this worker has been idle for {now - since:.0f} s"


_watch: Optional[ConsumerWatch] = None


@signals.task_prerun.connect
def _task_started(**_):
    if _watch is not None:
        _watch.task_started()


@signals.task_postrun.connect
def _task_ended(**_):
    if _watch is not None:
        _watch.task_ended(time.monotonic())


def _restart_worker(grace_s: float) -> None:
    """End the Celery worker process this pool child belongs to, so that its supervisor
    (``himo worker``, :func:`run_worker`) or the pod starts a fresh one: SIGTERM (warm shutdown:
    nothing runs here), SIGKILL if it is still there after ``grace_s`` (a consumer blocked in a
    read does not act on SIGTERM), then this child exits too. Tasks are acknowledged late, so
    nothing the worker held is lost."""
    import signal

    parent = os.getppid()
    if parent <= 1:
        os._exit(75)
    try:
        os.kill(parent, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and os.getppid() == parent:
            time.sleep(0.5)
        if os.getppid() == parent:
            log.error("celery worker %d did not stop within %.0f s; killing it", parent, grace_s)
            os.kill(parent, signal.SIGKILL)
    except ProcessLookupError:
        pass
    os._exit(75)


@signals.worker_process_init.connect
def _child_start(**_):
    """Each pool child: open its own Redis connections, load the estimator, start heartbeats
    and the consumer watch."""
    global _env, _watch
    _env = None
    e = env()  # loads the served model (services.models.load_served), once per child
    if e.settings.malloc_tune:
        from ..malloc import pretouch

        pretouch(e.settings.malloc_pretouch_mb)  # here, after the fork: the parent's pages would be copied
    try:
        e.estimator(e.settings.estimator)
    except Exception:  # a broken estimator must show as not-ready, not crash-loop silently
        log.exception("could not load estimator %s", e.settings.estimator)
    models = [e.model.heartbeat()] if e.model is not None else []
    model_ok = e.model is not None or not e.settings.serves_model_strictly()
    queues = [q for q in os.environ.get("HIMO_WORKER_QUEUES", ",".join(WORKER_QUEUES)).split(",") if q]
    wid = f"{socket.gethostname()}:{os.getpid()}"
    ready_file = Path(e.settings.worker_ready_file)
    stall_s = e.settings.consumer_stall_s
    _watch = watch = ConsumerWatch(stall_s, time.monotonic())
    period = min(5.0, max(1.0, stall_s / 4)) if stall_s > 0 else 5.0

    def beat():
        while True:
            depths = None
            try:
                e.store.heartbeat(wid, {"id": wid, "pid": os.getpid(), "queues": queues,
                                        "estimators": e.loaded_estimators, "models": models})
                if e.settings.estimator in e.loaded_estimators and model_ok:
                    ready_file.touch()
                # judged only when Redis takes writes: out of memory, the consumer may be holding a
                # popped task while it retries recording it (_QoS.append); a restart would lose it
                if stall_s > 0:
                    depths = e.store.queue_depths(queues)
            except Exception as exc:  # Redis down or full: keep trying, the probe goes stale meanwhile
                log.warning("heartbeat failed: %s: %s", type(exc).__name__, exc)
            stalled = watch.sample(depths, time.monotonic())
            if stalled:
                # not ready from now on (no heartbeat, no touch), then a fresh Celery process
                log.error("the Celery consumer of this worker takes no tasks: %s (HIMO_CONSUMER_STALL_S=%d); "
                          "restarting the worker", stalled, stall_s)
                _restart_worker(grace_s=min(30.0, max(5.0, float(stall_s))))
                return
            time.sleep(period)

    threading.Thread(target=beat, name="himo-heartbeat", daemon=True).start()


# ----------------------------------------------------------------------------- broker OOM

class _QoS(_kredis.QoS):
    """kombu's Redis QoS, except that recording a delivered message in the unacked set is retried
    while Redis is out of memory. Stock kombu BRPOPs the message off the queue first and then
    writes it to ``unacked``: under OOM that write fails, the message existed nowhere any more and
    the consumer died with ``Unrecoverable error: OutOfMemoryError``."""

    def append(self, message, delivery_tag):
        delay = 0.25
        while True:
            try:
                return super().append(message, delivery_tag)
            except (OutOfMemoryError, ReadOnlyError) as exc:
                log.warning("broker cannot record a delivery (%s); retrying in %.1f s", exc, delay)
                time.sleep(delay)
                delay = min(delay * 2, 5.0)

    def restore_visible(self, *args, **kwargs):
        # the sweep takes a mutex with SET NX: under OOM that raised out of the event loop and
        # killed the consumer. Skip the sweep instead (its restores are MULTI transactions that
        # Redis aborts whole under OOM: nothing is lost) and try again at the next interval.
        try:
            return super().restore_visible(*args, **kwargs)
        except (OutOfMemoryError, ReadOnlyError) as exc:
            log.warning("broker cannot restore unacked messages now (%s)", exc)


class _Channel(_kredis.Channel):
    QoS = _QoS


class Transport(_kredis.Transport):
    """The Redis transport with :class:`_QoS` (``broker_transport`` of :func:`configure`)."""

    Channel = _Channel


# ----------------------------------------------------------------------------- supervision

def _celery_argv(queues: str, concurrency: int, node: str, log_level: str) -> list[str]:
    return [sys.executable, "-m", "celery", "-A", "services.worker.celery_app", "worker", "-Q", queues,
            "-c", str(concurrency), "-n", node, "-P", "prefork", "--loglevel", log_level,
            "--without-gossip", "--without-mingle"]


def run_worker(redis_url: str, queues: str = ",".join(WORKER_QUEUES), concurrency: int = 1, node: Optional[str] = None,
               log_level: str = "info", estimator: Optional[str] = None, max_backoff_s: float = 30.0) -> int:
    """Run a Celery worker under supervision (what ``himo worker`` should call).

    The worker is a child process (``celery -A services.worker.celery_app worker …``); when it
    exits on its own — e.g. ``Unrecoverable error`` from the broker (Redis out of memory, a bad
    reply) — it is started again after a backoff (1 s doubling to ``max_backoff_s``; back to 1 s
    after a minute of running). SIGTERM / SIGINT / SIGQUIT are passed to it (warm / cold shutdown)
    and end the loop; the return value is the worker's exit status.
    """
    import signal
    import subprocess

    env = {**os.environ, "HIMO_REDIS_URL": redis_url, "HIMO_WORKER_QUEUES": queues}
    if estimator:
        env["HIMO_ESTIMATOR"] = estimator
    node = node or f"himo-{os.getpid()}@{socket.gethostname()}"
    argv = _celery_argv(queues, concurrency, node, log_level)
    state = {"stop": None, "child": None}

    def forward(sig, _frame):
        state["stop"] = sig
        child = state["child"]
        if child is not None and child.poll() is None:
            child.send_signal(sig)

    old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGQUIT)}
    backoff = 1.0
    try:
        while True:
            t0 = time.monotonic()
            state["child"] = child = subprocess.Popen(argv, env=env)
            rc = child.wait()
            if state["stop"] is not None:
                return rc
            if time.monotonic() - t0 > 60:
                backoff = 1.0
            log.error("celery worker %s exited with status %s; restarting in %.0f s", node, rc, backoff)
            print(f"himo worker: celery worker exited with status {rc}; restarting in {backoff:.0f} s",
                  file=sys.stderr, flush=True)
            deadline = time.monotonic() + backoff
            while time.monotonic() < deadline and state["stop"] is None:
                time.sleep(0.1)
            if state["stop"] is not None:
                return rc
            backoff = min(backoff * 2, max_backoff_s)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: Optional[list[str]] = None) -> None:
    """``python -m services.worker.celery_app --redis-url URL [-Q queues] [-c N] [-n node]``."""
    import argparse

    ap = argparse.ArgumentParser(description=run_worker.__doc__)
    ap.add_argument("--redis-url", default=os.environ.get("HIMO_REDIS_URL"), required=not os.environ.get("HIMO_REDIS_URL"))
    ap.add_argument("-Q", "--queues", default=",".join(WORKER_QUEUES))
    ap.add_argument("-c", "--concurrency", type=int, default=1)
    ap.add_argument("-n", "--name", default=None)
    ap.add_argument("--estimator", default=None)
    ap.add_argument("--log-level", default="info")
    a = ap.parse_args(argv)
    from himo_lib.errors import ConfigError

    try:  # a bad setting or model file is one line and status 2, not a child that crash-loops
        from ..models import check_served

        settings = Settings.from_env(redis_url=a.redis_url, estimator=a.estimator)
        check_served(settings)
    except ConfigError as exc:
        print(f"himo worker: configuration error: {exc}", file=sys.stderr)
        sys.exit(2)
    from ..malloc import tune

    tune(settings.malloc_tune)  # the pool children fork from here: they inherit it
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(run_worker(a.redis_url, a.queues, a.concurrency, a.name, a.log_level, a.estimator))


if __name__ == "__main__":
    main()
