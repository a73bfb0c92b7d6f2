"""`python -m services.devcluster`: SIGTERM (or Ctrl-C) stops every process it started."""

from __future__ import annotations

import os
import queue
import signal
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.devcluster import descendants

pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server not installed")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_redis_the_api_and_the_workers(tmp_path: Path, sig) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "services.devcluster", "--workers", "1", "--dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    lines: "queue.Queue[str]" = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()
    seen: list[str] = []

    def read_until(text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                seen.append(lines.get(timeout=1))
            except queue.Empty:
                if proc.poll() is not None:
                    break
                continue
            if text in seen[-1]:
                return
        logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(tmp_path.glob("*.log")))
        pytest.fail(f"no {text!r} within {timeout} s; output:\n{''.join(seen)}\n{logs}")

    started: list[int] = []
    try:
        read_until("HiMo at", 240)
        started = descendants(proc.pid)
        names = {pid: Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")[:80] for pid in started
                 if _alive(pid)}
        assert any(b"redis-server" in n for n in names.values()), names
        assert any(b"celery_app" in n for n in names.values()), names
        assert any(b"serve" in n for n in names.values()), names
        proc.send_signal(sig)
        read_until("HiMo stopped", 120)
        assert proc.wait(60) == 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(_alive(p) for p in started):
            time.sleep(0.2)
        left = {p: names.get(p) for p in started if _alive(p)}
        assert not left, f"still running after the devcluster exited: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in started:
            if _alive(p):
                try:
                    os.kill(p, signal.SIGKILL)
                except ProcessLookupError:
                    pass
