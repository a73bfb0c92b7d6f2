"""Decoding uploads in a bounded child process (time and memory), so no file can stall the server.

Why a process: HDF5 is decoded by libhdf5, a C library behind h5py's global lock. A file that
makes it misbehave (a crash path, a huge allocation, a pathological chunk index) must not take
the API's event loop, its thread pool or the lock down with it. Each upload in the HDF5 encoding
is decoded by one of a few long-lived child processes (``python -m services.decode``) with an
address-space limit (``RLIMIT_AS``) and a wall-clock deadline; a child that overruns is killed and
replaced, and the request gets a 422 naming ``body``.

What the child returns for an HDF5 upload (``"layout": true``, what :class:`DecodeSandbox` asks):
not the decoded arrays but the file's layout — every check of :func:`himo_lib.io.h5.check_file`
and the frame groups done by libhdf5 in the child, then, per frame, where each dataset HiMo reads
lies in the file when its bytes are its values (contiguous, unfiltered, little-endian; most files)
and the values of the others (chunked, compressed, big-endian), in HiMo's own binary arrays form
(:data:`himo_lib.io.wire.ARRAYS`: JSON header + raw little-endian arrays, no pickle). The parent
checks every location against the upload it holds, takes the arrays as views of it and validates
every frame exactly as the file read does (:func:`himo_lib.io.wire.decode_hdf5_layout`; tests
compare scenes and errors with the in-process decode). For a 30 MB, 5-frame upload the round trip
went from 91 to 33 ms (same script, same run): the child no longer reads ~30 MB of values, writes
them into a memory file, nor does the parent map them. Without ``"layout"`` the child returns the
decoded scene, as it did before.

The arrays and JSON encodings are decoded in-process: pure Python/NumPy whose work is bounded by
the body limit and validated before allocation (see :mod:`himo_lib.io.wire`).

Protocol on the child's stdin/stdout (little-endian u64 lengths)::

    request:  len(header) header-json  len(body) body        header = {"encoding", "sensor_period_s", "memfd",
                                                                       "size", "keep", "layout"}
    reply:    status(1 byte: 0 ok, 1 error)  len(payload) payload
              ok -> the layout (or the scene) as ARRAYS bytes; error -> {"type","field","problem","fix"} JSON

Where Linux offers ``memfd_create`` (``"memfd": true``), the bytes do not go through the pipes:
the parent writes the upload into an anonymous memory file and passes its descriptor over a Unix
socket (``SCM_RIGHTS``) with ``len(body) = 0``; the child's libhdf5 reads that file through h5py's
file-object driver (no temporary file, no copy into the child; libhdf5's own path-based driver
refuses ``/proc/self/fd/N``: it cannot resolve a memory file's real path) and returns an ok payload the
same way (``len(payload) = 0`` on the pipe, the ARRAYS bytes in a memory file the parent maps and
decodes in place). For a 30 MB, 5-frame upload the round trip went from 169 to 146 ms (median of
15, both transports in one run; the child's own decode is ~95 ms of it). The parent keeps one
upload memory file per child (``"keep": true`` when it is first sent; then ``"memfd": "kept"`` and
the upload written over its start, ``"size"`` bytes of it valid): its pages are reused rather than
allocated for each upload (33 → 26 ms for 30 MB). Errors are small and always travel on the pipe.
"""

from __future__ import annotations

import io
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


#: uploads up to this size reuse one memory file per child (its pages are written over, not
#: allocated again: a first touch costs 4–17 µs a page on the benchmark machine, ~15 ms for 30 MB);
#: larger ones get a memory file of their own, freed after the decode. So each child pins at most
#: this much shared memory (counted in the container's memory) between requests
KEEP_MAX_BYTES = 64 << 20


def _write_at(fd: int, data) -> None:
    """``data`` at the start of memory file ``fd`` (which may be longer: the header says the size)."""
    mv, off = memoryview(data).cast("B"), 0
    while off < len(mv):
        off += os.pwrite(fd, mv[off:off + (1 << 26)], off)


class _Window(io.RawIOBase):
    """The first ``size`` bytes of file ``fd`` as a read-only binary file (what h5py reads): a kept
    memory file is longer than the upload it holds now."""

    def __init__(self, fd: int, size: int) -> None:
        super().__init__()
        self._fd, self._size, self._pos = fd, int(size), 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        mv = memoryview(b).cast("B")
        n = min(len(mv), self._size - self._pos)
        if n <= 0:
            return 0
        got = os.preadv(self._fd, [mv[:n]], self._pos)
        self._pos += got
        return got

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        if base + offset < 0:
            raise ValueError("negative seek position")
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos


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
        self._kept = -1  # this child's upload memory file, reused request after request (see KEEP_MAX_BYTES)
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
        if self._kept >= 0:
            os.close(self._kept)
            self._kept = -1

    def call(self, header: dict, body: bytes, timeout_s: float) -> tuple[int, bytes | memoryview]:
        """One decode; an ok payload arrives as bytes, or (memory file) as a read-only view of a map."""
        deadline = time.monotonic() + timeout_s
        header = dict(header, memfd=self.sock is not None, size=len(body))
        w = self.proc.stdin
        if self.sock is not None:
            if len(body) <= KEEP_MAX_BYTES and self._kept >= 0:  # the child holds this file: overwrite it
                _write_at(self._kept, body)
                header["memfd"] = "kept"
            else:
                fd = _memfd_with([body], "himo-upload")
                keep = len(body) <= KEEP_MAX_BYTES
                try:
                    socket.send_fds(self.sock, [b"u"], [fd])
                except BaseException:
                    os.close(fd)
                    raise
                if keep:
                    self._kept, header["keep"] = fd, True
                else:
                    os.close(fd)  # the child holds its own copy of the descriptor now
            head = json.dumps(header).encode()
            w.write(len(head).to_bytes(_U64, "little") + head + (0).to_bytes(_U64, "little"))
        else:
            head = json.dumps(header).encode()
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
        return self.decode_located(data, encoding, sensor_period_s=sensor_period_s)[0]

    #: a layout larger than this (JSON bytes: many frames, large attributes) is not handed on
    LAYOUT_MAX_BYTES = 64 << 10

    def decode_located(self, data: bytes, encoding: str, *,
                       sensor_period_s: Optional[float] = None) -> tuple[Scene, Optional[dict]]:
        """:meth:`decode`, and for an HDF5 file whose every dataset the child located, that layout
        (else None; at most :data:`LAYOUT_MAX_BYTES` as JSON): with it another process rebuilds the
        scene from the same bytes without libhdf5 (``wire.decode_scene(..., layout=)``)."""
        encoding = wire.encoding_for(encoding)
        if encoding != wire.HDF5:
            return wire.decode_scene(data, encoding, sensor_period_s=sensor_period_s), None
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
                    status, payload = child.call({"encoding": encoding, "sensor_period_s": sensor_period_s,
                                                  "layout": True}, data, self.timeout_s)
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
        if status == 0:  # the child located the datasets; their values are read from our copy of the upload
            layout, inline = wire.unpack_layout(payload)
            scene = wire.located_scene(data, layout, inline, sensor_period_s=sensor_period_s)
            if any(inline) or len(json.dumps(layout)) > self.LAYOUT_MAX_BYTES:
                layout = None
            return scene, layout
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
    kept = -1  # the upload memory file the parent reuses (header "memfd": "kept")
    while True:
        raw = rfd.read(_U64)
        if len(raw) < _U64:
            return 0
        header = json.loads(rfd.read(int.from_bytes(raw, "little")))
        body = rfd.read(int.from_bytes(rfd.read(_U64), "little"))
        in_fd, own = -1, False
        if header.get("memfd") is True:
            _msg, fds, _f, _a = socket.recv_fds(sock, 16, 4)
            in_fd, own = fds[0], True
            for extra in fds[1:]:
                os.close(extra)
            if header.get("keep"):
                if kept >= 0:
                    os.close(kept)
                kept, own = in_fd, False
        elif header.get("memfd") == "kept":
            in_fd = kept
        fatal, out_fd = False, -1
        try:
            period = header.get("sensor_period_s")
            hdf5 = wire.encoding_for(header["encoding"]) == wire.HDF5
            size = int(header["size"]) if in_fd >= 0 and "size" in header else (os.fstat(in_fd).st_size if in_fd >= 0 else len(body))
            if header.get("memfd") and in_fd < 0:
                raise RuntimeError("no upload memory file")  # a parent/child mismatch: answered, then restarted
            if hdf5 and header.get("layout"):  # where the datasets lie, not their values (module doc)
                fobj = _Window(in_fd, size) if in_fd >= 0 else io.BytesIO(body)
                parts = wire.hdf5_layout_parts(fobj, size)
                scene = None
            elif in_fd >= 0 and hdf5:  # h5py reads the memory file
                scene = wire.decode_hdf5_file(_Window(in_fd, size), size, sensor_period_s=period)
                parts = wire.encode_scene_parts(scene)
            else:
                if in_fd >= 0:
                    body = os.pread(in_fd, size, 0)
                scene = wire.decode_scene(body, header["encoding"], sensor_period_s=period)
                parts = wire.encode_scene_parts(scene)
            del body, scene
            if in_fd >= 0:  # the arrays straight into a memory file; the pipe says only "ok"
                out_fd = _memfd_with(parts, "himo-decoded")
                socket.send_fds(sock, [b"d"], [out_fd])
                status, payload = 0, b""
            else:
                status, payload = 0, b"".join(parts)
            del parts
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
            for fd in ((in_fd if own else -1), out_fd):
                if fd >= 0:
                    os.close(fd)
        out.write(bytes([status]) + len(payload).to_bytes(_U64, "little") + payload)
        out.flush()
        if fatal:
            return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_child_main(int(sys.argv[1]) if len(sys.argv) > 1 else 0,
                         int(sys.argv[2]) if len(sys.argv) > 2 else -1))
