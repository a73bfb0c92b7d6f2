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

    request:  len(header) header-json  len(body) body        header = {"encoding", "sensor_period_s", "memfd"}
    reply:    status(1 byte: 0 ok, 1 error)  len(payload) payload
              ok -> the scene as ARRAYS bytes; error -> {"type","field","problem","fix"} JSON

Where Linux offers ``memfd_create`` (``"memfd": true``), the bytes do not go through the pipes:
the parent writes the upload into an anonymous memory file and passes its descriptor over a Unix
socket (``SCM_RIGHTS``) with ``len(body) = 0``; the child's libhdf5 reads that file through h5py's
file-object driver (no temporary file, no copy into the child; libhdf5's own path-based driver
refuses ``/proc/self/fd/N``: it cannot resolve a memory file's real path) and returns an ok payload the
same way (``len(payload) = 0`` on the pipe, the ARRAYS bytes in a memory file the parent maps and
decodes in place). For a 30 MB, 5-frame upload the round trip went from 169 to 146 ms (median of
15, both transports in one run; the child's own decode is ~95 ms of it). Errors are small and
always travel on the pipe.
"""

from __future__ import annotations

import json
import logging
import mmap
import os
import queue
import select
import signal
import socket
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


#: memory files pass the bytes where the platform has them (Linux ≥ 3.17); else the pipes carry them
MEMFD = hasattr(os, "memfd_create") and hasattr(socket, "send_fds") and sys.platform.startswith("linux")


def _memfd_with(parts, name: str) -> int:
    """An anonymous memory file holding the buffers ``parts`` end to end (its descriptor, at offset 0)."""
    fd = os.memfd_create(name, os.MFD_CLOEXEC)
    try:
        for part in parts:
            mv, off = memoryview(part).cast("B"), 0
            while off < len(mv):
                off += os.write(fd, mv[off:off + (1 << 26)])
        os.lseek(fd, 0, os.SEEK_SET)  # the receiver shares this offset: it reads from the start
        return fd
    except BaseException:
        os.close(fd)
        raise


def _recv_fd(sock: socket.socket, deadline: float) -> int:
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError
    r, _, _ = select.select([sock], [], [], left)
    if not r:
        raise TimeoutError
    msg, fds, _flags, _addr = socket.recv_fds(sock, 16, 4)
    if not fds:
        raise EOFError
    for extra in fds[1:]:  # never expected; never leaked
        os.close(extra)
    return fds[0]


class _Child:
    def __init__(self, memory_bytes: int, memfd: bool = MEMFD) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   HDF5_PLUGIN_PATH="/nonexistent")  # never load filter plugins
        args = [sys.executable, "-m", "services.decode", str(int(memory_bytes))]
        self.sock = theirs = None
        if memfd:
            self.sock, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
            args.append(str(theirs.fileno()))
        try:
            self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                         start_new_session=True, pass_fds=[theirs.fileno()] if theirs else ())
        finally:
            if theirs is not None:
                theirs.close()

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
        for s in (self.proc.stdin, self.proc.stdout, self.sock):
            try:
                if s is not None:
                    s.close()
            except OSError:
                pass

    def call(self, header: dict, body: bytes, timeout_s: float) -> tuple[int, bytes | memoryview]:
        """One decode; an ok payload arrives as bytes, or (memory file) as a read-only view of a map."""
        deadline = time.monotonic() + timeout_s
        header = dict(header, memfd=self.sock is not None)
        head = json.dumps(header).encode()
        w = self.proc.stdin
        if self.sock is not None:
            fd = _memfd_with([body], "himo-upload")
            try:
                socket.send_fds(self.sock, [b"u"], [fd])
            finally:
                os.close(fd)  # the child holds its own copy of the descriptor now
            w.write(len(head).to_bytes(_U64, "little") + head + (0).to_bytes(_U64, "little"))
        else:
            w.write(len(head).to_bytes(_U64, "little") + head + len(body).to_bytes(_U64, "little"))
            w.write(body)
        w.flush()
        rfd = self.proc.stdout.fileno()
        status = _read_exact(rfd, 1, deadline)[0]
        n = int.from_bytes(_read_exact(rfd, _U64, deadline), "little")
        if status != 0 or self.sock is None:
            return status, _read_exact(rfd, n, deadline)
        fd = _recv_fd(self.sock, deadline)  # sent before the reply: already here
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                raise EOFError
            m = mmap.mmap(fd, size, prot=mmap.PROT_READ)  # the arrays are views of it (no copy)
        finally:
            os.close(fd)
        return status, memoryview(m)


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
def _child_main(memory_bytes: int, sock_fd: int = -1) -> int:  # pragma: no cover - runs in the child (tested end to end)
    import resource

    if memory_bytes > 0:
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when a child ends
    sock = socket.socket(fileno=sock_fd) if sock_fd >= 0 else None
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
        in_fd = -1
        if header.get("memfd"):
            _msg, fds, _f, _a = socket.recv_fds(sock, 16, 4)
            in_fd = fds[0]
            for extra in fds[1:]:
                os.close(extra)
        fatal, out_fd = False, -1
        try:
            period = header.get("sensor_period_s")
            if in_fd >= 0 and wire.encoding_for(header["encoding"]) == wire.HDF5:
                with os.fdopen(in_fd, "rb", buffering=0, closefd=False) as fobj:  # h5py reads the memory file
                    scene = wire.decode_hdf5_file(fobj, os.fstat(in_fd).st_size, sensor_period_s=period)
            else:
                if in_fd >= 0:
                    with open(f"/proc/self/fd/{in_fd}", "rb") as f:
                        body = f.read()
                scene = wire.decode_scene(body, header["encoding"], sensor_period_s=period)
            del body
            if in_fd >= 0:  # the arrays straight into a memory file; the pipe says only "ok"
                out_fd = _memfd_with(wire.encode_scene_parts(scene), "himo-decoded")
                socket.send_fds(sock, [b"d"], [out_fd])
                status, payload = 0, b""
            else:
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
        finally:
            for fd in (in_fd, out_fd):
                if fd >= 0:
                    os.close(fd)
        out.write(bytes([status]) + len(payload).to_bytes(_U64, "little") + payload)
        out.flush()
        if fatal:
            return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_child_main(int(sys.argv[1]) if len(sys.argv) > 1 else 0,
                         int(sys.argv[2]) if len(sys.argv) > 2 else -1))
