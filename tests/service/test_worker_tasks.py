"""Unit checks of the Celery task wrapper's decisions (the cluster tests run it for real)."""

from __future__ import annotations

from celery.exceptions import SoftTimeLimitExceeded

from services.worker.tasks import _soft_limit, consumed_queues


def test_the_soft_time_limit_is_recognised_also_through_compiled_code():
    """A soft limit that lands inside a numba kernel surfaces as SystemError("... returned a result
    with an exception set") caused by SoftTimeLimitExceeded: still a timeout, not a crash."""
    try:
        try:
            raise SoftTimeLimitExceeded()
        except SoftTimeLimitExceeded as inner:
            raise SystemError("CPUDispatcher(<function _vote_peaks_nb>) returned a result with an "
                              "exception set") from inner
    except SystemError as exc:
        assert _soft_limit(exc)
    assert _soft_limit(SoftTimeLimitExceeded())
    assert not _soft_limit(ValueError("a real bug"))
    assert not _soft_limit(SystemError("no cause"))


def test_a_worker_consumes_every_queue_unless_told(monkeypatch):
    monkeypatch.delenv("HIMO_WORKER_QUEUES", raising=False)
    assert consumed_queues() == ("himo.cpu", "himo.flow", "himo.autolabel")
    monkeypatch.setenv("HIMO_WORKER_QUEUES", "himo.flow")
    assert consumed_queues() == ("himo.flow",)


def test_the_consumer_watch_needs_idle_time_and_waiting_tasks_throughout():
    """services.worker.celery_app.ConsumerWatch on hand-fed samples (stall after 10 s): it speaks
    only when the child has idled for 10 s *and* every sample over those 10 s saw a task waiting;
    a running task, an empty queue or an unreadable Redis starts the count again."""
    from services.worker.celery_app import ConsumerWatch

    w = ConsumerWatch(10, now=0.0)
    waiting, empty = {"himo.cpu": 2, "himo.flow": 0}, {"himo.cpu": 0, "himo.flow": 0}
    assert w.sample(waiting, 5.0) is None  # waiting since 5
    assert w.sample(waiting, 14.0) is None  # 9 s < 10
    said = w.sample(waiting, 15.0)
    assert said is not None and "himo.cpu: 2" in said and "himo.flow" not in said and "10 s" in said

    w = ConsumerWatch(10, now=0.0)
    w.sample(waiting, 1.0)
    w.task_started()
    assert w.sample(waiting, 12.0) is None  # busy: nothing to judge
    w.task_ended(13.0)
    assert w.sample(waiting, 20.0) is None  # idle 7 s; waiting seen again from 20 only
    assert w.sample(waiting, 29.0) is None
    assert w.sample(waiting, 30.0) is not None

    w = ConsumerWatch(10, now=0.0)
    w.sample(waiting, 1.0)
    assert w.sample(empty, 6.0) is None  # the queue drained: the consumer took them
    assert w.sample(waiting, 7.0) is None
    assert w.sample(None, 12.0) is None  # Redis unreadable: no judgement, count restarts
    assert w.sample(waiting, 13.0) is None and w.sample(waiting, 22.0) is None
    assert w.sample(waiting, 23.0) is not None

    off = ConsumerWatch(0, now=0.0)  # HIMO_CONSUMER_STALL_S=0
    assert all(off.sample(waiting, t) is None for t in (1.0, 100.0, 1e6))


def test_kombu_takes_the_short_sweep_lock_and_no_remote_control(tmp_path):
    """The unacked-sweep lock reaches kombu's channel as 3 restore intervals (kombu ignores unknown
    transport options silently, so this reads the channel itself): a worker SIGKILLed while
    holding it blocks redelivery for seconds, not kombu's 300 s. And the worker holds no
    remote-control subscription (its pub/sub read hung after a Redis restart)."""
    import pytest

    from services.config import Settings
    from services.devcluster import REDIS, Redis
    from services.worker import celery_app
    from services.worker.celery_app import app, configure

    if REDIS is None:
        pytest.skip("redis-server not installed")
    r = Redis(tmp_path)
    r.start()
    before = celery_app._settings
    try:
        configure(Settings(redis_url=r.url, restore_interval_s=2))
        assert app.conf.worker_enable_remote_control is False
        with app.connection_for_write() as conn:
            ch = conn.default_channel
            assert ch.unacked_mutex_expire == 6
            assert ch.unacked_restore_interval == 2 and ch.unacked_restore_throttle == 1
    finally:
        r.kill()
        if before is not None:  # the process-wide app as the other tests found it
            configure(before)
        else:
            celery_app._settings = None


def test_the_reconciler_reads_the_job_and_item_of_real_kombu_messages(tmp_path):
    """services.worker.dispatch._message_item on what kombu really writes: a stage task published
    through Celery (the queue's list entry) and the same message as kombu records it unacknowledged
    ([message, exchange, routing key]); anything else (an errback, garbage) names no item."""
    import json

    import pytest

    from services.config import Settings
    from services.devcluster import REDIS, Redis
    from services.worker import celery_app
    from services.worker.celery_app import configure
    from services.worker.dispatch import _message_item
    from services.worker.tasks import chain_for, on_error

    if REDIS is None:
        pytest.skip("redis-server not installed")
    r = Redis(tmp_path)
    r.start()
    before = celery_app._settings
    try:
        configure(Settings(redis_url=r.url))
        chain_for("job-abc", 3).apply_async()
        on_error.s("job-abc", 3).set(queue="himo.cpu").apply_async(args=({}, None, None))
        red = r.client()
        raws = red.lrange("himo.cpu", 0, -1)
        got = [_message_item(x) for x in raws]
        assert sorted(got, key=str) == sorted([("job-abc", 3), None], key=str)
        stage_msg = next(x for x in raws if _message_item(x))
        assert _message_item(json.dumps([json.loads(stage_msg), "himo.cpu", "himo.cpu"])) == ("job-abc", 3)
        assert _message_item(b"not json") is None and _message_item(b"{}") is None
    finally:
        r.kill()
        if before is not None:
            configure(before)
        else:
            celery_app._settings = None
