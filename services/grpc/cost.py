"""The unary cost model: :class:`CostModel`, a lower bound of a frame's compute time from recent
measurements, with which ``Undistort`` refuses (DEADLINE_EXCEEDED) work that cannot finish before
the caller's deadline, up front and again before each frame."""

from __future__ import annotations

import threading
from collections import deque

__all__ = ["CostModel"]


class CostModel:
    """Lower bound of a frame's compute time from recent measurements, to refuse unary work that
    cannot finish before the deadline. Under t = a + b·N (a, b >= 0) a sample (N_i, t_i) gives
    t(N) >= t_i · min(1, N / N_i); the bound is the max over recent samples, so a refusal never
    happens for work the server could have done at its measured speed.

    Thread-safe: samples are added from the compute threads, bounds read on the event loop."""

    def __init__(self, keep: int = 32) -> None:
        self._samples: dict[str, deque] = {}
        self._keep = keep
        self._lock = threading.Lock()

    def add(self, estimator: str, n: int, seconds: float) -> None:
        with self._lock:
            self._samples.setdefault(estimator, deque(maxlen=self._keep)).append((max(int(n), 1), seconds))

    def lower_bound(self, estimator: str, n: int) -> float:
        with self._lock:
            samples = list(self._samples.get(estimator, ()))
        return 0.8 * max((t * min(1.0, n / ni) for ni, t in samples), default=0.0)
