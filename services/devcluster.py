"""A local HiMo stack from real processes: redis-server (AOF on), `himo worker` Celery workers and
`himo serve` (uvicorn), all on loopback. Used by tests/e2e/test_service_cluster.py and
benchmarks/service.py, and handy by hand::

    python -m services.devcluster --workers 2      # prints the URL; Ctrl-C or SIGTERM stops everything

Workers run under the restart loop of ``services.worker.celery_app.run_worker`` (what ``himo worker``
runs), so a worker whose Celery process exits (e.g. ``Unrecoverable error`` from Redis) comes back.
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
        log = open(self.dir / "redis.log", "a")
        self.proc = subprocess.Popen([REDIS, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir),
                                      "--appendonly", "yes", "--appendfsync", "always", "--save", "",
                                      "--auto-aof-rewrite-min-size", "1gb",
                                      "--maxmemory-policy", "noeviction", "--logfile", ""],
                                     stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        until(lambda: self.cli("ping") == "PONG", 60, "redis up")

    def cli(self, *args: str) -> str:
        return subprocess.run(["redis-cli", "-p", str(self.port), *args], capture_output=True, text=True,
                              timeout=30).stdout.strip()

    def client(self):
        import redis

        return redis.Redis.from_url(self.url, socket_timeout=10)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait()


class ProcessExited(AssertionError):
    """A process the condition waits on has exited: waiting longer cannot help."""


def until(pred, timeout: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except ProcessExited:
            raise
        except Exception:
            pass
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


class Cluster:
    """``redis`` (started with :meth:`start`), workers by name, and the API (``embedded=True``: no Redis)."""

    #: every cluster made in this process (tests print the logs of those a failed test used)
    registry: list["Cluster"] = []

    def __init__(self, tmp: Path, env: Optional[dict] = None, embedded: bool = False) -> None:
        Cluster.registry.append(self)
        self.stopped = False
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
        log = open(self.tmp / f"worker-{name}.log", "a")
        p = subprocess.Popen([sys.executable, "-m", "services.worker.celery_app", "--redis-url", self.redis.url,
                              "-c", "1", "--name", f"{name}@test", "--log-level", "info"],
                             env={**self.env(), "HIMO_WORKER_READY_FILE": str(self.tmp / f"ready-{name}")},
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.workers[name] = p
        return p

    def kill_worker(self, name: str) -> None:
        p = self.workers.pop(name)
        try:
            os.killpg(p.pid, signal.SIGKILL)  # the whole worker: supervisor, Celery, pool child, as a machine loss
        except ProcessLookupError:
            pass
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
        def up():
            if self.api.poll() is not None:  # exited: fail now, with its log, not after the deadline
                raise ProcessExited(f"himo serve exited with {self.api.returncode}:\n{(self.tmp / 'api.log').read_text()[-4000:]}")
            return httpx.get(self.url + "/healthz", timeout=10).status_code == 200
        until(up, 120, "api up")  # generous: a loaded 2-core machine imports slowly

    def ready(self, n_workers: int) -> None:
        def ok():
            r = httpx.get(self.url + "/readyz", timeout=15)
            if self.embedded:
                return r.status_code == 200
            return r.status_code == 200 and sum(r.json()["checks"]["workers"]["detail"].values()) >= 2 * n_workers
        until(ok, 180, f"{n_workers} workers ready", every=0.3)

    def pids(self) -> list[int]:
        """Every process this cluster started and their descendants (alive now)."""
        roots = [p.pid for p in self.workers.values()] + [x.pid for x in (self.api, self.redis.proc) if x is not None]
        return [d for r in roots for d in [r, *descendants(r)]]

    def stop(self) -> None:
        self.stopped = True
        for name in list(self.workers):
            self.kill_worker(name)
        if self.api is not None:
            if self.api.poll() is None:
                self.api.send_signal(signal.SIGTERM)
            try:
                self.api.wait(20)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.api.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.api.wait()
        if self.redis.proc is not None:
            self.redis.kill()

    def broker_state(self) -> str:
        """One line on what Redis holds for the workers: the length of each queue, the deliveries
        in kombu's unacked set (with their age) and the live stage leases. A job-wait that times
        out reports it, so a lost message (queues empty, nothing unacked) reads differently from a
        stalled consumer (a message queued that no worker takes) or a stuck stage (a live lease)."""
        if self.embedded or self.redis.proc is None or self.redis.proc.poll() is not None:
            return "redis: not running"
        try:
            import json
            import time as _t

            r = self.redis.client()
            qs = {k.decode(): r.llen(k) for k in r.scan_iter("himo.*") if r.type(k) == b"list"}
            now = _t.time()
            unacked = []
            for tag, ts in r.zrange("unacked_index", 0, -1, withscores=True):
                raw = r.hget("unacked", tag)
                msg = json.loads(raw)[0] if raw else {}
                msg = json.loads(msg) if isinstance(msg, (str, bytes)) else msg
                task = msg.get("headers", {}).get("task", "?")
                unacked.append(f"{task} {now - ts:.0f}s")
            leases = sorted(k.decode().split(":", 2)[-1] for k in r.scan_iter("himo:lease:*"))
            return f"redis: queues {qs or '{}'}; unacked [{', '.join(unacked)}]; leases {leases}"
        except Exception as exc:  # a diagnostic must not hide the failure it describes
            return f"redis: state not readable ({type(exc).__name__}: {exc})"

    def wait_job(self, jid: str, timeout: float = 240) -> dict:
        """The job once it is terminal; on timeout an AssertionError naming its last record and
        :meth:`broker_state` (the logs are printed by the tests' failure hook)."""
        last: dict = {}

        def final():
            last["job"] = httpx.get(f"{self.url}/v1/jobs/{jid}", timeout=10).json()
            return last["job"] if last["job"].get("state") in ("succeeded", "failed", "cancelled") else None

        try:
            return until(final, timeout, f"job {jid}", every=0.2)
        except AssertionError:
            j = last.get("job", {})
            brief = {k: j.get(k) for k in ("state", "stage", "progress", "worker", "updated_at") if k in j}
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for job {jid}: last {brief}; "
                                 f"{self.broker_state()}") from None

    def logs(self, tail: int = 6000) -> str:
        """The end of every log of every process it started (API, workers, redis-server)."""
        files = sorted(self.tmp.glob("*.log")) + sorted((self.tmp / "redis").glob("*.log"))
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-tail:]}" for p in files)


def descendants(pid: int) -> list[int]:
    """All descendants of ``pid`` (children first)."""
    out, todo = [], [pid]
    while todo:
        kids = [int(x) for x in subprocess.run(["pgrep", "-P", str(todo.pop())], capture_output=True,
                                                 text=True).stdout.split()]
        out += kids
        todo += kids
    return out


def child_pid(parent: int) -> int:
    """The first child process of ``parent`` (a Celery worker's pool child), or -1."""
    out = subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout.split()
    return int(out[0]) if out else -1


class _Stop(BaseException):
    pass


def main(argv: Optional[list[str]] = None) -> None:
    """Start the stack; SIGTERM, SIGINT (Ctrl-C) or SIGHUP stop every process it started, also
    while it is still starting. Prints ``HiMo at URL`` once ready."""
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dir", type=Path, default=None, help="where logs and Redis data go (default: a temp dir)")
    args = ap.parse_args(argv)

    def on_signal(sig, _frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one stop at a time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise _Stop(sig)

    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, on_signal)
    d = args.dir or Path(tempfile.mkdtemp(prefix="himo-dev-"))
    d.mkdir(parents=True, exist_ok=True)
    c = Cluster(d)
    try:
        c.redis.start()
        c.start_api()
        for k in range(args.workers):
            c.start_worker(f"w{k}")
        c.ready(args.workers)
        print(f"HiMo at {c.url} (redis {c.redis.url}); logs in {c.tmp}; Ctrl-C to stop", flush=True)
        while True:
            time.sleep(1)
    except _Stop:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        c.stop()
        print("HiMo stopped", flush=True)


if __name__ == "__main__":
    main()
