"""Decoding uploads in a bounded child process (time and memory), so no file can stall the server.

Why a process: HDF5 is decoded by libhdf5, a C library behind h5py's global lock. A file that
makes it misbehave (a crash path, a huge allocation, a pathological chunk index) must not take
the API's event loop, its thread pool or the lock down with it. Each upload in the HDF5 encoding
is decoded by one of a few long-lived child processes (``python -m services.decode``) with an
address-space limit (``RLIMIT_AS``) and a wall-clock deadline; a child that overruns is killed and
replaced, and the request gets a 422 naming ``body``. The child returns the scene in HiMo's own
binary arrays form (:data:`himo_lib.io.wire.ARRAYS`: JSON header + raw little-endian arrays, no
pickle), which the parent validates again with :func:`himo_lib.io.wire.decode_scene`.

The arrays and JSON encodings are decoded in-process: pure Python/NumPy whose work is bounded by
the body limit and validated before allocation (see :mod:`himo_lib.io.wire`).

Protocol on the child's stdin/stdout (little-endian u64 lengths)::

    request:  len(header) header-json  len(body) body        header = {"encoding", "sensor_period_s"}
    reply:    status(1 byte: 0 ok, 1 error)  len(payload) payload
              ok -> the scene as ARRAYS bytes; error -> {"type","field","problem","fix"} JSON
"""

from __future__ import annotations

import json
import logging
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import time
from typing import Optional

from himo_lib.io import wire
from himo_lib.errors import FormatError, HimoError, InputError
from himo_lib.types import Scene

__all__ = ["DecodeSandbox", "DecodeFailure"]

log = logging.getLogger("himo.decode")

_U64 = 8


class DecodeFailure(InputError):
    """An upload the sandbox could not decode (timeout, memory limit, decoder crash).

    ``reason`` is the metrics label: ``timeout``, ``memory``, ``crashed`` or ``internal``.
    """

    def __init__(self, reason: str, problem: str, fix: str) -> None:
        super().__init__("body", problem, fix)
        self.reason = reason


def _read_exact(fd: int, n: int, deadline: float) -> bytes:
    chunks, got = [], 0
    while got < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        r, _, _ = select.select([fd], [], [], left)
        if not r:
            raise TimeoutError
        b = os.read(fd, min(n - got, 1 << 22))
        if not b:
            raise EOFError
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


class _Child:
    def __init__(self, memory_bytes: int) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   HDF5_PLUGIN_PATH="/nonexistent")  # never load filter plugins
        self.proc = subprocess.Popen([sys.executable, "-m", "services.decode", str(int(memory_bytes))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                     start_new_session=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        try:
            self.proc.kill()
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:  # pragma: no cover - the kernel reaps it eventually
            pass
        for s in (self.proc.stdin, self.proc.stdout):
            try:
                s.close()
            except OSError:
                pass

    def call(self, header: dict, body: bytes, timeout_s: float) -> tuple[int, bytes]:
        head = json.dumps(header).encode()
        w = self.proc.stdin
        w.write(len(head).to_bytes(_U64, "little") + head + len(body).to_bytes(_U64, "little"))
        w.write(body)
        w.flush()
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        status = _read_exact(fd, 1, deadline)[0]
        n = int.from_bytes(_read_exact(fd, _U64, deadline), "little")
        return status, _read_exact(fd, n, deadline)


class DecodeSandbox:
    """A pool of decoder processes. Thread-safe; :meth:`decode` blocks a (thread-pool) thread."""

    def __init__(self, workers: int = 2, *, timeout_s: float = 60.0, memory_bytes: int = 8 << 30) -> None:
        self.timeout_s, self.memory_bytes = float(timeout_s), int(memory_bytes)
        self._idle: "queue.LifoQueue[Optional[_Child]]" = queue.LifoQueue()
        for _ in range(max(1, workers)):
            self._idle.put(None)  # started lazily, on first use
        self._lock = threading.Lock()
        self._closed = False

    def decode(self, data: bytes, encoding: str, *, sensor_period_s: Optional[float] = None) -> Scene:
        encoding = wire.encoding_for(encoding)
        if encoding != wire.HDF5:
            return wire.decode_scene(data, encoding, sensor_period_s=sensor_period_s)
        if not data:
            raise InputError("body", "is empty", "send a scene in the request body")
        child = self._idle.get()
        try:
            for attempt in (0, 1):
                fresh = child is None or not child.alive()
                if fresh:
                    if child is not None:
                        child.kill()
                    child = _Child(self.memory_bytes)
                try:
                    status, payload = child.call({"encoding": encoding, "sensor_period_s": sensor_period_s},
                                                 data, self.timeout_s)
                    break
                except TimeoutError:
                    child.kill()
                    child = None
                    raise DecodeFailure("timeout", f"decoding took longer than {self.timeout_s:g} s",
                                        "send a smaller or simpler file (plain, uncompressed datasets decode "
                                        "fastest)") from None
                except (EOFError, OSError):
                    rc = child.proc.poll()
                    child.kill()
                    child = None
                    if not fresh and attempt == 0:
                        continue  # an idle child that had ended: retry once on a fresh one
                    sig = -rc if rc is not None and rc < 0 else None
                    why = (f"the decoder process was killed by {signal.Signals(sig).name} (memory or time limit, "
                           "or a decoder crash)" if sig else f"the decoder process exited ({rc})")
                    raise DecodeFailure("crashed", f"the file could not be decoded: {why}",
                                        "check the file with h5dump/h5py; re-export it with h5py") from None
            if status != 0 and json.loads(payload).get("type") not in ("InputError", "FormatError"):
                child.kill()  # it ends itself after such an error; never reuse it
                child = None
        finally:
            self._idle.put(child)
        if status == 0:
            return wire.decode_scene(payload, wire.ARRAYS, sensor_period_s=sensor_period_s)
        err = json.loads(payload)
        kind = err.get("type")
        if kind == "FormatError":
            raise FormatError(err.get("field") or "body", err.get("problem", ""), err.get("fix", ""))
        if kind == "InputError":
            raise InputError(err.get("field") or "body", err.get("problem", ""), err.get("fix", ""))
        raise DecodeFailure("memory" if kind == "MemoryError" else "internal", err.get("problem", ""),
                            err.get("fix", ""))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        while True:
            try:
                c = self._idle.get_nowait()
            except queue.Empty:
                break
            if c is not None:
                c.kill()


# ----------------------------------------------------------------------------- the child process
def _child_main(memory_bytes: int) -> int:  # pragma: no cover - runs in the child (tested end to end)
    import resource

    if memory_bytes > 0:
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when a child ends
    rfd = sys.stdin.buffer
    out = os.fdopen(os.dup(1), "wb")  # the protocol channel; stray prints go to stderr instead
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    while True:
        raw = rfd.read(_U64)
        if len(raw) < _U64:
            return 0
        header = json.loads(rfd.read(int.from_bytes(raw, "little")))
        body = rfd.read(int.from_bytes(rfd.read(_U64), "little"))
        fatal = False
        try:
            scene = wire.decode_scene(body, header["encoding"], sensor_period_s=header.get("sensor_period_s"))
            del body
            status, payload = 0, wire.encode_scene(scene, wire.ARRAYS)
            del scene
        except HimoError as exc:
            status = 1
            payload = json.dumps({"type": type(exc).__name__ if isinstance(exc, (InputError, FormatError))
                                  else "InputError", "field": getattr(exc, "field", "body"),
                                  "problem": getattr(exc, "problem", str(exc)), "fix": getattr(exc, "fix", "")}).encode()
        except MemoryError:
            status, fatal = 1, True
            payload = json.dumps({"type": "MemoryError", "field": "body",
                                  "problem": "decoding needs more memory than this server allows",
                                  "fix": "send fewer frames per request"}).encode()
        except RecursionError:
            status = 1
            payload = json.dumps({"type": "InputError", "field": "body", "problem": "is nested too deeply",
                                  "fix": "send a flat OpenSceneFlow file"}).encode()
        except Exception as exc:  # an unknown decoder failure: answer, then start afresh
            status, fatal = 1, True
            payload = json.dumps({"type": "internal", "field": "body",
                                  "problem": f"the file could not be decoded ({type(exc).__name__})",
                                  "fix": "check the file with h5dump/h5py; re-export it with h5py"}).encode()
        out.write(bytes([status]) + len(payload).to_bytes(_U64, "little") + payload)
        out.flush()
        if fatal:
            return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_child_main(int(sys.argv[1]) if len(sys.argv) > 1 else 0))
