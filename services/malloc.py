"""glibc's allocator tuned for a process that handles 10–100 MB buffers request after request.

By default glibc serves every allocation above a moving threshold (at most 32 MiB) with a fresh
``mmap`` and gives freed heap memory back to the kernel once 128 KiB–64 MiB lie free at its top. A
service that decodes a 30 MB upload, reads a 30 MB blob and writes a 52 MB result per request
then pays a page fault for every 4 KiB of every buffer, every request: on this machine touching
52 MB of fresh pages takes ~35 ms, and writing one HDF5 result took 0.10–0.17 s in the API
against 0.03–0.05 s once freed memory was kept for the next request (benchmarks/service.py,
docs/RESULTS.md). The library's own compute did not change (1.36 s either way for 5 × 117k points).

:func:`tune` sets, for this process (``mallopt``) and for the processes it starts (the
``MALLOC_*_`` variables glibc reads at start: the decoding sandbox, a restarted Celery worker):

* ``M_MMAP_THRESHOLD`` = 32 MiB (glibc's maximum): buffers up to that come from the heap;
* ``M_MMAP_MAX`` = 0: so do larger ones. A buffer above the threshold (the 52 MB HDF5 result of a
  5 × 117k-point scene) otherwise gets a fresh mapping each time: 12,690 page faults per result,
  45–60 ms of a 60 ms write in a thread-pool thread against 16 ms from the heap (same machine, same
  script), and in the API anything from 30 to 290 ms, as the cost of a first touch varies here;
* ``M_TRIM_THRESHOLD`` = 1 GiB: freed heap memory stays mapped for the next request;
* ``M_TOP_PAD`` = 256 MiB: the heap grows in large steps (fewer ``brk`` calls, fewer first touches);
* ``M_ARENA_MAX`` = 1: every thread allocates from the main heap, the one the settings above keep
  warm. By default each thread that meets contention gets its own arena (up to 8 per core),
  and a request lands on whichever thread-pool thread is free: its arena rarely holds the memory the
  last request freed. Measured on the embedded API (5 × 117k points, HDF5 in and out, 6–8 traced
  requests each): the result's HDF5 write took 37–218 ms of CPU with 12.7–20.7k page faults per
  request without it, 21–26 ms (outliers 60–120 ms) with it; the upload's decode went from
  0.11–0.25 s to 0.05–0.09 s. Threads then share one lock for allocations; the service's threads
  allocate a few large buffers per request, not many small ones, so it does not show.

:func:`pretouch` then faults in a first stretch of that heap once, at start (``HIMO_MALLOC_PRETOUCH_MB``,
default 256; what the JVM's ``-XX:+AlwaysPreTouch`` does): on this machine a first touch costs
4–17 µs a page, so before it a worker's first few large requests paid for every page of their
buffers (the input's LZ4 unpack 0.15–0.25 s with ~14,800 faults, then ~6 ms and none from the
fifth request on; traced). ``himo serve`` does it before it serves; a Celery pool child does it
in ``worker_process_init`` (after the fork: pages touched in the parent would fault again, copied,
in every child).

The price: a process keeps its peak memory (about its largest concurrent requests) instead of
returning it after each one (a buffer freed inside the heap serves the next request of its size,
and is not handed back) — size memory limits for the peak, which they must cover anyway.
``HIMO_MALLOC_TUNE=0`` turns it off. Variables already set in the environment win. Nothing happens
on another C library (musl, macOS): ``tune`` returns False.
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["tune", "pretouch", "SETTINGS"]

#: glibc's mallopt parameters (malloc.h) and the values set: (parameter, environment variable, value)
SETTINGS = (
    (-3, "MALLOC_MMAP_THRESHOLD_", 32 << 20),  # M_MMAP_THRESHOLD; glibc refuses more than 32 MiB on 64-bit
    (-1, "MALLOC_TRIM_THRESHOLD_", 1 << 30),   # M_TRIM_THRESHOLD
    (-2, "MALLOC_TOP_PAD_", 256 << 20),        # M_TOP_PAD
    (-4, "MALLOC_MMAP_MAX_", 0),               # M_MMAP_MAX: no buffer gets a mapping of its own
    (-8, "MALLOC_ARENA_MAX", 1),               # M_ARENA_MAX: one heap for every thread (set before threads start)
)


def _glibc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version  # only glibc has it
    except (OSError, AttributeError):
        return None
    return libc


def tune(enabled: bool = True) -> bool:
    """Apply :data:`SETTINGS` to this process and its children; True when glibc took them all."""
    if not enabled:
        return False
    libc = _glibc()
    if libc is None:
        return False
    ok = True
    for param, var, value in SETTINGS:
        chosen = os.environ.get(var)
        try:
            v = int(chosen) if chosen else value
        except ValueError:
            v = value
        ok = libc.mallopt(ctypes.c_int(param), ctypes.c_int(v)) == 1 and ok
        os.environ.setdefault(var, str(v))
    return ok


#: a page of the heap is touched every this many bytes (4 KiB pages; larger pages are touched too)
_PAGE = 4096


def pretouch(mb: int) -> int:
    """Fault in ``mb`` MiB of this process's heap now and hand them back to the allocator, which
    (tuned by :func:`tune`: no mappings of their own, no trimming) serves the next requests from
    those pages without a first touch. Returns the page faults taken (0 when off, or when the
    allocator is not tuned: then the pages would go back to the kernel at once)."""
    if mb <= 0 or _glibc() is None or os.environ.get("MALLOC_MMAP_MAX_") != "0":
        return 0
    import resource

    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    n = int(mb) << 20
    buf = bytearray(n)
    buf[::_PAGE] = b"\1" * len(range(0, n, _PAGE))
    del buf
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
