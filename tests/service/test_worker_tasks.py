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
