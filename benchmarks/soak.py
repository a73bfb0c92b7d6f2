"""Soak / reliability benchmark of the distributed service (a script, not a unit test).

Starts a :class:`services.devcluster.Cluster` in Redis mode (our own redis-server with AOF, two
``himo worker -c 1`` Celery workers, the API under ``himo serve``) with two API keys and short
blob/result TTLs, then submits ``--jobs`` small jobs from ``--clients`` concurrent client threads
(POST /v1/jobs with an Idempotency-Key, poll GET /v1/jobs/{id} until final, GET the result). The
clients alternate the two keys (jobs are owned by the key that created them).

Chaos (unless ``--no-chaos``), triggered by the number of accepted jobs:

* ~30 %: SIGKILL of a whole worker (supervisor, Celery, pool child: ``Cluster.kill_worker``), then
  it is started again (its in-flight stage is redelivered after the visibility timeout);
* ~45 %: SIGKILL of the other worker's pool child only (Celery forks a new one; the stage is
  redelivered at once);
* ~60 %: Redis killed and started again (AOF, ``appendfsync always``: nothing accepted is lost).

Clients retry a submission that got 503/429/5xx or a connection error with the SAME Idempotency-Key,
and keep polling through the outage.

Checks (exit status 1 if any fails, with the cluster's logs printed): submitted = succeeded, 0 lost,
0 failed, 0 duplicated (client side: distinct job ids seen per Idempotency-Key; server side: job
records per request fingerprint, each job's body is unique), every result equal to the library's
(``undistort_scene``) — *array* equality (bit-exact ``np.array_equal`` of ``lidar_undistorted``,
``comp_dis``, ``flow_est``, ``dynamic_est`` per frame, after ``wire.decode_result``): byte
equality of the result is impossible because its header carries measured flow timings — no
unexpected 5xx, jobs invisible to the other key (404), no dead letters, and after the TTLs
no job/blob/idempotency/lease key left in Redis.

Figures: p50/p95/p99 latency (first POST → final state seen by polling), throughput, RSS (VmRSS of
the process and all its descendants: API incl. decode sandboxes, each worker's supervisor + Celery +
pool child) before/after/max, Redis DBSIZE and used_memory before, right after, and after the TTLs,
with the keys by prefix.

    python benchmarks/soak.py [--jobs 1000] [--clients 8] [--no-chaos] [--ttl-wait 240] [--out FILE]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import urllib3  # noqa: E402

from himo_lib.io import wire  # noqa: E402
from himo_lib.pipeline import undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from himo_lib.types import Scene  # noqa: E402
from services.client import HimoAPIError, HimoClient  # noqa: E402
from services.devcluster import REDIS, Cluster, child_pid, descendants, until  # noqa: E402

KEYS = ("soak-key-alpha-7d1e0c", "soak-key-beta-93b4fa")
ARRAY_NAMES = ("lidar_undistorted", "comp_dis", "flow_est", "dynamic_est")
#: Redis key prefixes that must all be gone once the blob/result TTLs have passed
LEAK_PREFIXES = ("himo:job", "himo:idem", "himo:blob", "himo:blobrefs", "himo:jobblobs", "himo:jobbytes",
                 "himo:lease", "celery-task-meta")
RETRY_STATUS = (429, 502, 503, 504)
NET_ERRORS = (urllib3.exceptions.HTTPError, OSError, ValueError)  # ValueError: a truncated JSON answer


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ------------------------------------------------------------------------------ measurements

def rss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def tree_rss_mib(pid: int) -> float:
    """VmRSS of ``pid`` and all its descendants (parent + pool children / sandboxes), MiB."""
    try:
        pids = [pid, *descendants(pid)]
    except Exception:
        pids = [pid]
    return sum(rss_kib(p) for p in pids) / 1024


def prefix_of(key: str) -> str:
    if key.startswith("himo:"):
        parts = key.split(":")
        return ":".join(parts[:2]) if len(parts) > 2 else key
    if key.startswith("_kombu.binding."):
        return "_kombu.binding.*"
    if key.startswith("celery-task-meta"):
        return "celery-task-meta"
    return key.split(":")[0]


def redis_figures(cluster: Cluster) -> dict:
    r = cluster.redis.client()
    keys = collections.Counter(prefix_of(k.decode(errors="replace")) for k in r.scan_iter(count=1000))
    info = r.info("memory")
    return {"dbsize": int(r.dbsize()), "used_memory": int(info["used_memory"]), "prefixes": dict(keys),
            "queued": int(r.scard("himo:jobs:queued")), "running": int(r.scard("himo:jobs:running")),
            "dead": int(r.llen("himo:dead"))}


def server_job_records(cluster: Cluster) -> dict[str, list[tuple[str, str, str]]]:
    """fingerprint → [(job id, state, owner)] of every job record in Redis."""
    r = cluster.redis.client()
    out: dict[str, list] = collections.defaultdict(list)
    for k in r.scan_iter("himo:job:*", count=1000):
        fp, state, owner = r.hmget(k, "fingerprint", "state", "owner")
        dec = (lambda v: json.loads(v) if v else None)
        out[dec(fp) or "?"].append((k.decode()[len("himo:job:"):], dec(state), dec(owner)))
    return out


# ------------------------------------------------------------------------------ the run

class Soak:
    def __init__(self, args) -> None:
        self.args = args
        self.run_id = f"{int(time.time())}-{random.randrange(1 << 16):04x}"
        self.lock = threading.Lock()
        self.accepted = 0  # jobs with a first 200/202 answer (drives the chaos)
        self.posts_in_flight = 0
        self.results: dict[int, dict] = {}
        self.events: list[tuple[float, str]] = []
        self.counters = collections.Counter()
        self.t0 = None
        self.stop_monitor = threading.Event()
        self.rss_max: dict[str, float] = collections.defaultdict(float)
        self.unexpected: list[str] = []

        # a handful of distinct tiny scenes; each job's body is made unique (a scene attribute
        # carrying its Idempotency-Key) so every job really runs the four stages instead of being
        # answered from the content-addressed result cache
        self.scenes = [simulate("av2", frames=2 + (k % 2), seed=900 + k, column_scale=args.column_scale)
                       for k in range(args.scenes)]
        self.estimators = ["rigid" if int((j + 1) * args.rigid_share) > int(j * args.rigid_share) else "none"
                           for j in range(args.jobs)]
        log(f"{len(self.scenes)} scenes: frames {[len(s) for s in self.scenes]}, points/frame "
            f"{[int(np.mean([f.num_points for f in s.frames])) for s in self.scenes]}; "
            f"{self.estimators.count('rigid')} rigid / {self.estimators.count('none')} none jobs")
        self.reference = {}
        for k, s in enumerate(self.scenes):
            for est in set(self.estimators):
                res = undistort_scene(s, est)
                self.reference[(k, est)] = {fr.key: wire.result_frame_arrays(fr) for fr in res.frames}

    def count(self, what: str) -> None:
        with self.lock:
            self.counters[what] += 1

    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, what: str) -> None:
        with self.lock:
            self.events.append((self.now(), what))
        log(f"EVENT t={self.now():.1f}s: {what}")

    # -------------------------------------------------------------- one client job

    def body(self, j: int, idem: str) -> bytes:
        s = self.scenes[j % len(self.scenes)]
        return wire.encode_scene(Scene(frames=s.frames, sensor_period_s=s.sensor_period_s, scene_id=s.scene_id,
                                       attrs={**s.attrs, "soak": idem}), wire.ARRAYS)

    def _call(self, rec: dict, what: str, fn, deadline: float, on_404=None):
        """``fn()`` retried through 503/429/5xx answers and connection errors until ``deadline``."""
        while True:
            try:
                return fn()
            except HimoAPIError as e:
                if e.status == 404 and on_404 is not None:
                    if on_404():
                        raise
                elif e.status not in RETRY_STATUS:
                    if e.status >= 500:
                        with self.lock:
                            self.unexpected.append(f"job {rec['j']} {what}: {e}")
                        self.count(f"{what}_http_{e.status}")
                        if rec.setdefault("n500", 0) < 5:  # a 500 is a bug: counted, retried a few times
                            rec["n500"] += 1
                            time.sleep(1)
                            continue
                    raise
                self.count(f"{what}_retry_http_{e.status}")
            except NET_ERRORS as e:
                self.count(f"{what}_retry_conn")
                rec.setdefault("net_errors", []).append(type(e).__name__)
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} still failing at the job deadline")
            time.sleep(0.3 + random.random() * 0.7)

    def run_job(self, j: int) -> None:
        ki = j % 2
        c, other = self.clients[ki], self.clients[1 - ki]
        est = self.estimators[j]
        idem = f"soak-{self.run_id}-{j:05d}"
        rec = {"j": j, "idem": idem, "key": ki, "est": est, "scene": j % len(self.scenes), "ids": set(),
               "posts": 0, "state": None, "ok": False}
        self.results[j] = rec
        deadline = time.monotonic() + self.args.job_timeout
        body = self.body(j, idem)
        headers = {"Content-Type": wire.ARRAYS, "Accept": wire.ARRAYS, "Idempotency-Key": idem}
        t0 = time.monotonic()
        try:
            def post():
                rec["posts"] += 1
                with self.lock:
                    self.posts_in_flight += 1
                try:
                    r = c.request("POST", "/v1/jobs", params={"estimator": est}, body=body, headers=headers)
                finally:
                    with self.lock:
                        self.posts_in_flight -= 1
                return r.status_code, r.json()

            status, job = self._call(rec, "submit", post, deadline)
            rec["ids"].add(job["id"])  # every answer's id is kept: a retry must get the same job
            if rec["posts"] > 1:
                self.count("submit_retried_jobs")
                if status == 200:
                    self.count("submit_answered_by_idempotency")
            jid = job["id"]
            with self.lock:
                self.accepted += 1
            first_404 = [None]

            def lost_after_404() -> bool:  # a 404 for an accepted job: lost (tolerated 15 s, e.g. a Redis reload)
                first_404[0] = first_404[0] or time.monotonic()
                self.count("poll_404")
                return time.monotonic() - first_404[0] > 15

            while True:
                job = self._call(rec, "poll", lambda: c.job(jid), deadline, on_404=lost_after_404)
                first_404[0] = None
                if job["state"] in ("succeeded", "failed", "cancelled"):
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"job {jid} still {job['state']} at the deadline")
                time.sleep(self.args.poll_s)
            rec["latency"] = time.monotonic() - t0
            rec["t_final"] = self.now()
            rec["state"] = job["state"]
            rec["attempts"] = job["items"][0].get("attempts", {}) if job.get("items") else {}
            rec["error"] = job.get("error")
            if job["state"] != "succeeded":
                return
            data = self._call(rec, "result", lambda: c.result(jid), deadline)
            arrays, meta = wire.decode_result(data, wire.ARRAYS)
            ref = self.reference[(rec["scene"], est)]
            bad = [f"{fk}.{n}" for fk, want in ref.items() for n in ARRAY_NAMES
                   if n in want and not (fk in arrays and n in arrays[fk] and arrays[fk][n].dtype == want[n].dtype
                                         and np.array_equal(arrays[fk][n], want[n]))]
            if set(arrays) != set(ref):
                bad.append(f"frames {sorted(arrays)} != {sorted(ref)}")
            rec["mismatch"] = bad
            rec["ok"] = not bad
            if j % 10 == 0:  # ownership: the other tenant must not see the job
                try:
                    other.job(jid)
                    rec["ownership_violation"] = True
                except HimoAPIError as e:
                    rec["ownership_violation"] = e.status != 404
                except NET_ERRORS:
                    pass
        except Exception as e:  # recorded, reported as lost/failed
            rec["exception"] = f"{type(e).__name__}: {e}"
            log(f"job {j} ({idem}): {rec['exception']}")

    # -------------------------------------------------------------- chaos and sampling

    def sample_rss(self) -> dict[str, float]:
        out = {}
        if self.cluster.api is not None:
            out["api"] = tree_rss_mib(self.cluster.api.pid)
        for name, p in list(self.cluster.workers.items()):
            out[f"worker {name}"] = tree_rss_mib(p.pid)
        if self.cluster.redis.proc is not None and self.cluster.redis.proc.poll() is None:
            out["redis-server"] = tree_rss_mib(self.cluster.redis.proc.pid)
        for k, v in out.items():
            self.rss_max[k] = max(self.rss_max[k], v)
        return out

    def chaos(self) -> None:
        n = self.args.jobs
        plan = [(0.30, self.kill_whole_worker), (0.45, self.kill_pool_child), (0.60, self.restart_redis)]
        for frac, action in plan:
            while self.accepted < frac * n:
                if self.stop_monitor.wait(0.2):
                    return
            try:
                action()
            except Exception:
                self.unexpected.append(f"chaos {action.__name__}: {traceback.format_exc()}")
                log(f"chaos {action.__name__} failed: {traceback.format_exc()}")

    def kill_whole_worker(self) -> None:
        name = "w0"
        pids = [self.cluster.workers[name].pid, *descendants(self.cluster.workers[name].pid)]
        self.event(f"SIGKILL worker {name} (all processes {pids}) at {self.accepted} accepted")
        self.cluster.kill_worker(name)
        time.sleep(2)
        p = self.cluster.start_worker(name)
        self.event(f"worker {name} restarted")
        # /readyz still counts the dead worker's heartbeat (TTL 15 s): wait for the new pool child too
        until(lambda: child_pid(child_pid(p.pid)) > 0 and self.readyz_workers() >= 4, 120,
              "the restarted worker's pool child", every=0.5)
        self.event(f"worker {name}: new pool child up, /readyz 200")

    def kill_pool_child(self) -> None:
        name = "w1"
        celery = child_pid(self.cluster.workers[name].pid)
        pool = child_pid(celery) if celery > 0 else -1
        if pool <= 0:
            self.event(f"no pool child of worker {name} found; skipped")
            return
        self.event(f"SIGKILL pool child {pool} of worker {name} at {self.accepted} accepted")
        os.kill(pool, signal.SIGKILL)

    def restart_redis(self) -> None:
        # clients poll their job through the outage, so only a POST in flight at the kill meets it:
        # wait (up to 15 s) for two, so that the same-Idempotency-Key retry path is exercised
        t_end = time.monotonic() + 15
        while self.posts_in_flight < 2 and time.monotonic() < t_end:
            time.sleep(0.002)
        self.event(f"Redis killed at {self.accepted} accepted, {self.posts_in_flight} POSTs in flight")
        self.cluster.redis.kill()
        time.sleep(self.args.redis_down_s)
        self.cluster.redis.start()
        self.event("Redis started again (AOF reloaded)")
        until(lambda: self.readyz_workers() >= 4, 180, "ready after the Redis restart", every=0.5)
        self.event("/readyz 200 again with both workers")

    def readyz_workers(self) -> int:
        r = self.clients[0].http.request("GET", self.cluster.url + "/readyz", timeout=5)
        if r.status != 200:
            return 0
        return sum(json.loads(r.data)["checks"]["workers"]["detail"].values())

    def monitor(self) -> None:
        last = 0.0
        while not self.stop_monitor.wait(2.0):
            self.sample_rss()
            if time.monotonic() - last > 30:
                last = time.monotonic()
                done = sum(1 for r in list(self.results.values()) if r.get("state"))
                log(f"t={self.now():.0f}s accepted {self.accepted}/{self.args.jobs}, final {done}")

    # -------------------------------------------------------------- main

    def run(self) -> int:
        a = self.args
        tmp = Path(tempfile.mkdtemp(prefix="himo-soak-"))
        env = {"HIMO_API_KEYS": ",".join(KEYS), "HIMO_ESTIMATOR": "rigid",
               "HIMO_BLOB_TTL_S": str(a.blob_ttl), "HIMO_RESULT_TTL_S": str(a.result_ttl),
               "HIMO_TASK_TIME_LIMIT_S": "20", "HIMO_VISIBILITY_TIMEOUT_S": str(a.visibility_timeout),
               "HIMO_RESTORE_INTERVAL_S": "2"}
        self.cluster = c = Cluster(tmp, env=env)
        log(f"cluster in {tmp}")
        failed_checks: list[str] = []
        try:
            c.redis.start()
            c.start_api()
            c.start_worker("w0")
            c.start_worker("w1")
            c.ready(2)
            self.clients = [HimoClient(c.url, api_key=k, timeout=60, pool_size=2 * a.clients) for k in KEYS]
            time.sleep(2)
            rss_before = self.sample_rss()
            redis_before = redis_figures(c)
            self.t0 = time.monotonic()
            mon = threading.Thread(target=self.monitor, daemon=True)
            mon.start()
            chaos = None
            if not a.no_chaos:
                chaos = threading.Thread(target=self.chaos, daemon=True)
                chaos.start()
            with ThreadPoolExecutor(a.clients) as ex:
                list(ex.map(self.run_job, range(a.jobs)))
            wall = self.now()
            if chaos is not None:
                chaos.join(timeout=200)
            self.stop_monitor.set()
            mon.join()
            rss_after = self.sample_rss()
            redis_after = redis_figures(c)
            records = server_job_records(c)
            dead = c.redis.client().lrange("himo:dead", 0, 20)
            redis_ttl = None
            if a.ttl_wait > 0:
                last_final = max((r.get("t_final") or 0) for r in self.results.values())
                log(f"waiting up to {a.ttl_wait} s for the TTLs ({a.blob_ttl}/{a.result_ttl} s) to expire the keys")
                t_end = time.monotonic() + a.ttl_wait
                while True:
                    redis_ttl = redis_figures(c)
                    left = sum(v for p, v in redis_ttl["prefixes"].items() if p.startswith(LEAK_PREFIXES))
                    if (left == 0 and self.now() - last_final > a.result_ttl) or time.monotonic() > t_end:
                        break
                    time.sleep(5)
                redis_ttl["waited_s"] = self.now() - wall
                rss_ttl = self.sample_rss()
            else:
                rss_ttl = None

            # ------------------------------------------------------ checks
            res = list(self.results.values())
            ok = [r for r in res if r["state"] == "succeeded"]
            lat = [r["latency"] for r in ok]
            failed = [r for r in res if r["state"] in ("failed", "cancelled")]
            lost = [r for r in res if r["state"] is None]
            dup_client = [r for r in res if len(r["ids"]) > 1]
            mism = [r for r in ok if not r["ok"]]
            own = [r for r in res if r.get("ownership_violation")]
            own_checked = sum(1 for r in res if "ownership_violation" in r)
            client_ids = set().union(*(r["ids"] for r in res))
            by_fp_extra = {fp: v for fp, v in records.items() if len(v) > 1}
            orphans = [(jid, st) for v in records.values() for jid, st, _ in v if jid not in client_ids]
            redelivered = [r for r in ok if any(n > 1 for n in (r.get("attempts") or {}).values())]
            checks = [
                ("jobs submitted", a.jobs, len(res), len(res) == a.jobs),
                ("succeeded", a.jobs, len(ok), len(ok) == a.jobs),
                ("failed / cancelled", 0, len(failed), not failed),
                ("lost (no final state)", 0, len(lost), not lost),
                ("duplicated, client side (ids per Idempotency-Key > 1)", 0, len(dup_client), not dup_client),
                ("duplicated, server side (job records per request > 1)", 0, len(by_fp_extra), not by_fp_extra),
                ("job records not known to any client", 0, len(orphans), not orphans),
                ("results != library (array equality)", 0, len(mism), not mism),
                (f"jobs visible to the other API key (of {own_checked} checked)", 0, len(own), not own),
                ("unexpected 5xx answers", 0, len(self.unexpected), not self.unexpected),
                ("dead letters (himo:dead)", 0, redis_after["dead"], redis_after["dead"] == 0),
                ("himo:jobs:queued + running after the run", 0, redis_after["queued"] + redis_after["running"],
                 redis_after["queued"] + redis_after["running"] == 0),
            ]
            if redis_ttl is not None:
                left = {p: v for p, v in redis_ttl["prefixes"].items() if p.startswith(LEAK_PREFIXES)}
                checks.append(("job/blob/idem/lease keys left after the TTLs", 0, sum(left.values()), not left))
            failed_checks = [name for name, _, _, good in checks if not good]

            # ------------------------------------------------------ report
            L = [f"`python benchmarks/soak.py --jobs {a.jobs} --clients {a.clients}"
                 f"{' --no-chaos' if a.no_chaos else ''} --ttl-wait {a.ttl_wait}`, {time.strftime('%Y-%m-%d %H:%M')}, "
                 f"{os.cpu_count()}-core machine shared with other work; Redis mode, 2 workers `-c 1`, 2 API keys "
                 f"(alternating), blob/result TTL {a.blob_ttl}/{a.result_ttl} s, visibility timeout "
                 f"{a.visibility_timeout} s.", "",
                 f"Workload: {a.jobs} jobs of {len(self.scenes)} distinct sim scenes (av2 rig, column_scale "
                 f"{a.column_scale}, 2-3 frames, {min(f.num_points for s in self.scenes for f in s.frames)}-"
                 f"{max(f.num_points for s in self.scenes for f in s.frames)} points/frame, body made unique per job), "
                 f"{self.estimators.count('rigid')} `rigid` + {self.estimators.count('none')} `none`; binary arrays "
                 f"in and out; {a.clients} client threads, poll every {a.poll_s} s.", "",
                 "| check | expected | got | |", "|---|---|---|---|"]
            L += [f"| {n} | {e} | {g} | {'ok' if good else '**FAIL**'} |" for n, e, g, good in checks]
            L += ["", "| figure | value |", "|---|---|",
                  f"| wall time (first POST → last final) | {wall:.1f} s |",
                  f"| throughput | {len(ok) / wall:.2f} jobs/s |",
                  f"| latency p50 / p95 / p99 / max (POST → final) | {pct(lat, 50):.2f} / {pct(lat, 95):.2f} / "
                  f"{pct(lat, 99):.2f} / {max(lat, default=float('nan')):.2f} s |",
                  f"| jobs whose submission was retried (503/conn) | {self.counters['submit_retried_jobs']} "
                  f"({self.counters['submit_answered_by_idempotency']} answered 200 by the Idempotency-Key) |",
                  f"| jobs with a redelivered stage (attempts > 1) | {len(redelivered)} |",
                  f"| jobs slower than 10 s: latency, start (stage attempts) | " + (", ".join(
                      f"{r['latency']:.1f} s from t = {r['t_final'] - r['latency']:.1f} s ({r.get('attempts')})" for r in sorted(ok, key=lambda r: -r['latency'])
                      if r["latency"] > 10) or "none") + " |",
                  "| retried requests by cause | " + (", ".join(f"{k} {v}" for k, v in sorted(self.counters.items())
                                                         if "retry" in k or "http" in k or k == "poll_404") or "none")
                  + " |"]
            for t, what in self.events:
                L.append(f"| chaos at t = {t:.1f} s | {what} |")
            L += ["", "| RSS (MiB, process + descendants) | before | after | max seen |"
                  + (" after TTL wait |" if rss_ttl else ""), "|---|---|---|---|" + ("---|" if rss_ttl else "")]
            for k in sorted(set(rss_before) | set(rss_after)):
                L.append(f"| {k} | {rss_before.get(k, 0):.0f} | {rss_after.get(k, 0):.0f} | {self.rss_max[k]:.0f} |"
                         + (f" {rss_ttl.get(k, 0):.0f} |" if rss_ttl else ""))
            cols = [("before", redis_before), ("right after", redis_after)]
            if redis_ttl is not None:
                cols.append((f"after TTLs (+{redis_ttl['waited_s']:.0f} s)", redis_ttl))
            L += ["", "| Redis | " + " | ".join(n for n, _ in cols) + " |", "|---" * (len(cols) + 1) + "|",
                  "| DBSIZE | " + " | ".join(str(f["dbsize"]) for _, f in cols) + " |",
                  "| used_memory (MiB) | " + " | ".join(f"{f['used_memory'] / 2**20:.1f}" for _, f in cols) + " |"]
            for p in sorted(set().union(*(f["prefixes"] for _, f in cols))):
                L.append(f"| keys `{p}` | " + " | ".join(str(f["prefixes"].get(p, 0)) for _, f in cols) + " |")
            text = "\n".join(L) + "\n"
            print("\n" + text, flush=True)
            if a.out:
                Path(a.out).write_text(text)

            if failed_checks:
                print("FAILED CHECKS: " + "; ".join(failed_checks), flush=True)
                for r in (failed + lost + dup_client + mism + own)[:20]:
                    print("  ", {k: (sorted(v) if isinstance(v, set) else v) for k, v in r.items()}, flush=True)
                for fp, v in list(by_fp_extra.items())[:10]:
                    print("   server records for one request:", v, flush=True)
                for o in orphans[:10]:
                    print("   orphan record:", o, flush=True)
                for u in self.unexpected[:20]:
                    print("   unexpected:", u, flush=True)
                for d in dead:
                    print("   dead letter:", d.decode(errors="replace"), flush=True)
                print(f"\n===== logs of the cluster in {c.tmp} =====\n{c.logs()}", flush=True)
            return 1 if failed_checks else 0
        except BaseException:
            traceback.print_exc()
            print(f"\n===== logs of the cluster in {c.tmp} =====\n{c.logs()}", flush=True)
            return 1
        finally:
            self.stop_monitor.set()
            c.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--no-chaos", action="store_true", help="no worker kills, no Redis restart")
    ap.add_argument("--ttl-wait", type=float, default=240,
                    help="max seconds to wait after the run for the TTLs to expire the keys (0: skip that phase)")
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown tables to FILE")
    ap.add_argument("--scenes", type=int, default=6, help="distinct base scenes")
    ap.add_argument("--column-scale", type=float, default=0.02, help="sim column scale (0.02: ~2k points/frame)")
    ap.add_argument("--rigid-share", type=float, default=0.25, help="fraction of jobs with estimator rigid (else none)")
    ap.add_argument("--blob-ttl", type=int, default=60)
    ap.add_argument("--result-ttl", type=int, default=90)
    ap.add_argument("--visibility-timeout", type=int, default=30)
    ap.add_argument("--redis-down-s", type=float, default=5.0)
    ap.add_argument("--poll-s", type=float, default=0.25)
    ap.add_argument("--job-timeout", type=float, default=900)
    a = ap.parse_args()
    if REDIS is None:
        sys.exit("redis-server not found on PATH")
    sys.exit(Soak(a).run())


if __name__ == "__main__":
    main()
