"""A local HiMo stack from real processes: redis-server (AOF on), `himo worker` Celery workers and
`himo serve` (uvicorn), all on loopback. Used by tests/test_service_cluster.py and
benchmarks/service.py, and handy by hand::

    python -m services.devcluster --workers 2      # prints the URL; Ctrl-C stops everything
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import httpx

REDIS = shutil.which("redis-server")
BIN = Path(sys.executable).parent
HIMO = str(BIN / "himo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Redis:
    def __init__(self, d: Path) -> None:
        self.dir, self.port, self.proc = d, _free_port(), None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.proc = subprocess.Popen([REDIS, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir),
                                      "--appendonly", "yes", "--appendfsync", "always", "--save", "",
                                      "--maxmemory-policy", "noeviction"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        until(lambda: subprocess.run(["redis-cli", "-p", str(self.port), "ping"], capture_output=True,
                                      text=True).stdout.strip() == "PONG", 10, "redis up")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


def until(pred, timeout: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except Exception:
            pass
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


class Cluster:
    """``redis`` (started with :meth:`start`), workers by name, and the API (``embedded=True``: no Redis)."""

    def __init__(self, tmp: Path, env: Optional[dict] = None, embedded: bool = False) -> None:
        self.tmp = tmp
        self.extra_env = dict(env or {})
        self.embedded = embedded
        (tmp / "redis").mkdir(parents=True, exist_ok=True)
        (tmp / "data").mkdir(exist_ok=True)
        self.redis = Redis(tmp / "redis")
        self.workers: dict[str, subprocess.Popen] = {}
        self.api = None
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def env(self) -> dict:
        return {**os.environ, **self.extra_env, "HIMO_DATA_ROOTS": str(self.tmp / "data"), "PYTHONUNBUFFERED": "1"}

    def start_worker(self, name: str) -> subprocess.Popen:
        log = open(self.tmp / f"worker-{name}.log", "w")
        p = subprocess.Popen([HIMO, "worker", "--redis-url", self.redis.url, "-c", "1", "--name", f"{name}@test",
                              "--log-level", "info"], env={**self.env(), "HIMO_WORKER_READY_FILE": str(self.tmp / f"ready-{name}")},
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.workers[name] = p
        return p

    def kill_worker(self, name: str) -> None:
        p = self.workers.pop(name)
        os.killpg(p.pid, signal.SIGKILL)  # the whole worker: parent and pool child, as a machine loss
        p.wait()

    def start_api(self) -> None:
        log = open(self.tmp / "api.log", "w")
        redis = [] if self.embedded else ["--redis-url", self.redis.url]
        env = self.env()
        if self.embedded:
            env.pop("HIMO_REDIS_URL", None)
        self.api = subprocess.Popen([HIMO, "serve", "--port", str(self.port), "--grpc-port", "-1", *redis],
                                    env=env, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        until(lambda: httpx.get(self.url + "/healthz").status_code == 200, 30, "api up")

    def ready(self, n_workers: int) -> None:
        def ok():
            r = httpx.get(self.url + "/readyz", timeout=5)
            if self.embedded:
                return r.status_code == 200
            return r.status_code == 200 and sum(r.json()["checks"]["workers"]["detail"].values()) >= 2 * n_workers
        until(ok, 60, f"{n_workers} workers ready", every=0.3)

    def stop(self) -> None:
        for name in list(self.workers):
            self.kill_worker(name)
        if self.api is not None:
            self.api.send_signal(signal.SIGTERM)
            try:
                self.api.wait(20)
            except subprocess.TimeoutExpired:
                self.api.kill()
        if self.redis.proc is not None:
            self.redis.kill()

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.tmp.glob("*.log")))


def child_pid(parent: int) -> int:
    """The first child process of ``parent`` (a Celery worker's pool child), or -1."""
    out = subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout.split()
    return int(out[0]) if out else -1


def main() -> None:  # pragma: no cover - manual use
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    c = Cluster(Path(tempfile.mkdtemp(prefix="himo-dev-")))
    c.redis.start()
    c.start_api()
    for k in range(args.workers):
        c.start_worker(f"w{k}")
    c.ready(args.workers)
    print(f"HiMo at {c.url} (redis {c.redis.url}); logs in {c.tmp}; Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        c.stop()


if __name__ == "__main__":
    main()
