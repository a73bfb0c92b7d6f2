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
* ``M_TRIM_THRESHOLD`` = 1 GiB: freed heap memory stays mapped for the next request;
* ``M_TOP_PAD`` = 256 MiB: the heap grows in large steps (fewer ``brk`` calls, fewer first touches).

The price: a process keeps its peak memory (about its largest concurrent requests) instead of
returning it after each one — size memory limits for the peak, which they must cover anyway.
``HIMO_MALLOC_TUNE=0`` turns it off. Variables already set in the environment win. Nothing happens
on another C library (musl, macOS): ``tune`` returns False.
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["tune", "SETTINGS"]

#: glibc's mallopt parameters (malloc.h) and the values set: (parameter, environment variable, value)
SETTINGS = (
    (-3, "MALLOC_MMAP_THRESHOLD_", 32 << 20),  # M_MMAP_THRESHOLD; glibc refuses more than 32 MiB on 64-bit
    (-1, "MALLOC_TRIM_THRESHOLD_", 1 << 30),   # M_TRIM_THRESHOLD
    (-2, "MALLOC_TOP_PAD_", 256 << 20),        # M_TOP_PAD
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
