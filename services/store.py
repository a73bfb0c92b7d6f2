"""Job records, blobs and service statistics: one interface, a Redis and an in-memory implementation.

Redis layout (every key under ``himo:``; the Celery broker uses its own queue keys in the same DB):

==============================  =====  ===========================================================
key                             type   content
==============================  =====  ===========================================================
``himo:job:{id}``               hash   job record; each field a JSON value (see :mod:`services.jobs`)
``himo:idem:{key}``             str    Idempotency-Key → job id (TTL = result TTL)
``himo:blob:{digest}``          str    input scenes, intermediate arrays, results (TTL)
``himo:jobs:{state}``           set    ids of queued / running jobs (for the metrics gauge)
``himo:dead``                   list   dead-lettered {job, item, stage, reason} (capped at 10 000)
``himo:worker:{id}``            str    worker child heartbeat JSON (TTL 15 s)
``himo:stats``                  hash   counters and stage-duration histogram buckets
``himo:done:{id}``              chan   published when the job reaches a final state
==============================  =====  ===========================================================

The in-memory store mirrors it for embedded mode (one process, nothing persisted).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Iterable, Optional

TERMINAL = ("succeeded", "failed", "cancelled")
ACTIVE = ("queued", "running")
STAGE_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)

__all__ = ["Store", "RedisStore", "MemoryStore", "IdempotencyConflict", "TERMINAL", "ACTIVE",
           "STAGE_BUCKETS", "open_store"]


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different request."""

    def __init__(self, job_id: str) -> None:
        super().__init__(job_id)
        self.job_id = job_id


def _stat_field(name: str, **labels) -> str:
    return name + "".join(f"|{k}={v}" for k, v in sorted(labels.items()))


def _stage_fields(stage: str, seconds: float, frames: int, points: int) -> dict[str, float]:
    f = {_stat_field("stage_seconds_sum", stage=stage): seconds,
         _stat_field("stage_seconds_count", stage=stage): 1,
         _stat_field("frames_processed_total", stage=stage): frames,
         _stat_field("points_processed_total", stage=stage): points}
    for le in STAGE_BUCKETS:
        if seconds <= le:
            f[_stat_field("stage_seconds_bucket", stage=stage, le=le)] = 1
    return f


class Store:
    """Interface (both implementations are thread-safe)."""

    kind = "abstract"

    # blobs
    def put_blob(self, key: str, data: bytes, ttl_s: int) -> None: raise NotImplementedError
    def get_blob(self, key: str) -> Optional[bytes]: raise NotImplementedError
    def has_blob(self, key: str) -> bool: raise NotImplementedError
    def touch_blob(self, key: str, ttl_s: int) -> None: raise NotImplementedError
    # jobs
    def create_job(self, job: dict, ttl_s: int, idem: Optional[tuple[str, str]] = None) -> tuple[dict, bool]:
        raise NotImplementedError
    def get_job(self, job_id: str) -> Optional[dict]: raise NotImplementedError
    def job_state(self, job_id: str) -> Optional[str]: raise NotImplementedError
    def update_job(self, job_id: str, **fields) -> None: raise NotImplementedError
    def set_state(self, job_id: str, state: str, **fields) -> bool: raise NotImplementedError
    def incr(self, job_id: str, field: str, n: int = 1) -> int: raise NotImplementedError
    def setnx_field(self, job_id: str, field: str, value: Any) -> bool: raise NotImplementedError
    def expire_job(self, job_id: str, ttl_s: int) -> None: raise NotImplementedError
    def delete_job(self, job_id: str) -> None: raise NotImplementedError
    # operations
    def dead_letter(self, entry: dict) -> None: raise NotImplementedError
    def dead_letters(self, n: int = 100) -> list[dict]: raise NotImplementedError
    def heartbeat(self, worker_id: str, info: dict, ttl_s: int = 15) -> None: raise NotImplementedError
    def workers(self) -> list[dict]: raise NotImplementedError
    def observe_stage(self, stage: str, seconds: float, frames: int, points: int) -> None:
        raise NotImplementedError
    def inc_stat(self, name: str, n: float = 1, **labels) -> None: raise NotImplementedError
    def stats(self) -> dict[str, float]: raise NotImplementedError
    def active_counts(self) -> dict[str, int]: raise NotImplementedError
    def ping(self) -> float: raise NotImplementedError


# ------------------------------------------------------------------------------------------ Redis

_SET_STATE = """
local cur = redis.call('HGET', KEYS[1], 'state')
if not cur then return 0 end
if cur == '"succeeded"' or cur == '"failed"' or cur == '"cancelled"' then return -1 end
for i = 2, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
local old = string.sub(cur, 2, -2)
local new = string.sub(ARGV[1], 2, -2)
redis.call('SREM', 'himo:jobs:' .. old, KEYS[2])
if new == 'queued' or new == 'running' then
  redis.call('SADD', 'himo:jobs:' .. new, KEYS[2])
else
  redis.call('HINCRBY', 'himo:stats', 'jobs_total|state=' .. new, 1)
  redis.call('PUBLISH', 'himo:done:' .. KEYS[2], new)
end
return 1
"""


class RedisStore(Store):
    kind = "redis"

    def __init__(self, url: str) -> None:
        import redis

        self.url = url
        self.r = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=2,
                                      health_check_interval=10, retry_on_timeout=True)
        self._set_state = self.r.register_script(_SET_STATE)

    def put_blob(self, key, data, ttl_s):
        self.r.set(f"himo:blob:{key}", data, ex=int(ttl_s))

    def get_blob(self, key):
        return self.r.get(f"himo:blob:{key}")

    def has_blob(self, key):
        return bool(self.r.exists(f"himo:blob:{key}"))

    def touch_blob(self, key, ttl_s):
        self.r.expire(f"himo:blob:{key}", int(ttl_s))

    @staticmethod
    def _enc(fields: dict) -> dict:
        return {k: json.dumps(v) for k, v in fields.items()}

    def create_job(self, job, ttl_s, idem=None):
        jid = job["id"]
        k = f"himo:job:{jid}"
        p = self.r.pipeline()
        p.hset(k, mapping=self._enc(job))
        p.expire(k, int(ttl_s))
        p.sadd(f"himo:jobs:{job['state']}", jid)
        p.execute()
        if idem is None:
            return job, True
        key, fingerprint = idem
        if self.r.set(f"himo:idem:{key}", jid, nx=True, ex=int(ttl_s)):
            return job, True
        self.delete_job(jid)
        for _ in range(50):  # the winner writes its record before its key: it exists
            other = self.r.get(f"himo:idem:{key}")
            existing = self.get_job(other.decode()) if other else None
            if existing is not None:
                if existing.get("fingerprint") != fingerprint:
                    raise IdempotencyConflict(existing["id"])
                return existing, False
            time.sleep(0.01)
        raise RuntimeError("idempotency key points to a vanished job")

    def get_job(self, job_id):
        raw = self.r.hgetall(f"himo:job:{job_id}")
        if not raw:
            return None
        return {k.decode(): json.loads(v) for k, v in raw.items()}

    def job_state(self, job_id):
        v = self.r.hget(f"himo:job:{job_id}", "state")
        return json.loads(v) if v is not None else None

    async def wait_final(self, job_id: str, timeout: float) -> None:
        """Wait for the job's final-state notification (pub/sub), at most ``timeout`` s, without
        polling at a high rate (the state is re-read once a second in case a message is missed)."""
        import asyncio

        import redis.asyncio as aioredis

        loop = asyncio.get_running_loop()
        if getattr(self, "_aio_loop", None) is not loop:
            self._aio = aioredis.Redis.from_url(self.url, socket_timeout=5, socket_connect_timeout=2)
            self._aio_loop = loop
        deadline = loop.time() + timeout
        ps = self._aio.pubsub()
        try:
            await ps.subscribe(f"himo:done:{job_id}")
            while True:
                v = await self._aio.hget(f"himo:job:{job_id}", "state")
                if v is None or json.loads(v) in TERMINAL:
                    return
                left = deadline - loop.time()
                if left <= 0:
                    return
                if await ps.get_message(ignore_subscribe_messages=True, timeout=min(1.0, left)):
                    return
        finally:
            await ps.aclose()

    def update_job(self, job_id, **fields):
        if fields:
            self.r.hset(f"himo:job:{job_id}", mapping=self._enc(fields))

    def set_state(self, job_id, state, **fields):
        st = json.dumps(state)
        args = [st, "state", st]
        for k, v in fields.items():
            args += [k, json.dumps(v)]
        res = self._set_state(keys=[f"himo:job:{job_id}", job_id], args=args)
        return res == 1

    def incr(self, job_id, field, n=1):
        return int(self.r.hincrby(f"himo:job:{job_id}", field, n))

    def setnx_field(self, job_id, field, value):
        return bool(self.r.hsetnx(f"himo:job:{job_id}", field, json.dumps(value)))

    def expire_job(self, job_id, ttl_s):
        self.r.expire(f"himo:job:{job_id}", int(ttl_s))

    def delete_job(self, job_id):
        p = self.r.pipeline()
        p.delete(f"himo:job:{job_id}")
        for s in ACTIVE:
            p.srem(f"himo:jobs:{s}", job_id)
        p.execute()

    def dead_letter(self, entry):
        p = self.r.pipeline()
        p.lpush("himo:dead", json.dumps(entry))
        p.ltrim("himo:dead", 0, 9999)
        p.hincrby("himo:stats", _stat_field("dead_letter_total", stage=entry.get("stage", "")), 1)
        p.execute()

    def dead_letters(self, n=100):
        return [json.loads(x) for x in self.r.lrange("himo:dead", 0, n - 1)]

    def heartbeat(self, worker_id, info, ttl_s=15):
        self.r.set(f"himo:worker:{worker_id}", json.dumps({**info, "ts": time.time()}), ex=ttl_s)

    def workers(self):
        keys = list(self.r.scan_iter("himo:worker:*", count=200))
        vals = self.r.mget(keys) if keys else []
        return [json.loads(v) for v in vals if v]

    def observe_stage(self, stage, seconds, frames, points):
        p = self.r.pipeline()
        for f, v in _stage_fields(stage, seconds, frames, points).items():
            p.hincrbyfloat("himo:stats", f, v)
        p.execute()

    def inc_stat(self, name, n=1, **labels):
        self.r.hincrbyfloat("himo:stats", _stat_field(name, **labels), n)

    def stats(self):
        return {k.decode(): float(v) for k, v in self.r.hgetall("himo:stats").items()}

    def active_counts(self):
        p = self.r.pipeline()
        for s in ACTIVE:
            p.scard(f"himo:jobs:{s}")
        return dict(zip(ACTIVE, (int(x) for x in p.execute())))

    def queue_depths(self, queues: Iterable[str]) -> dict[str, int]:
        p = self.r.pipeline()
        qs = list(queues)
        for q in qs:
            p.llen(q)
        return dict(zip(qs, (int(x) for x in p.execute())))

    def ping(self):
        t0 = time.perf_counter()
        self.r.ping()
        return time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ memory

class MemoryStore(Store):
    """Embedded mode: the same records in dicts (jobs are lost when the process exits)."""

    kind = "memory"

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._blobs: dict[str, tuple[bytes, float]] = {}
        self._jobs: dict[str, tuple[dict, float]] = {}
        self._idem: dict[str, str] = {}
        self._dead: list[dict] = []
        self._workers: dict[str, tuple[dict, float]] = {}
        self._stats: dict[str, float] = {}
        self._active: dict[str, set] = {s: set() for s in ACTIVE}
        self._last_gc = time.monotonic()

    def _gc(self) -> None:
        now = time.monotonic()
        if now - self._last_gc < 5:
            return
        self._last_gc = now
        for d in (self._blobs, self._jobs, self._workers):
            for k in [k for k, (_, exp) in d.items() if exp < now]:
                del d[k]

    def put_blob(self, key, data, ttl_s):
        with self._lock:
            self._gc()
            self._blobs[key] = (bytes(data), time.monotonic() + ttl_s)

    def get_blob(self, key):
        with self._lock:
            v = self._blobs.get(key)
            return v[0] if v and v[1] >= time.monotonic() else None

    def has_blob(self, key):
        return self.get_blob(key) is not None

    def touch_blob(self, key, ttl_s):
        with self._lock:
            if key in self._blobs:
                self._blobs[key] = (self._blobs[key][0], time.monotonic() + ttl_s)

    def create_job(self, job, ttl_s, idem=None):
        with self._lock:
            self._gc()
            if idem is not None:
                key, fingerprint = idem
                other = self._idem.get(key)
                existing = self.get_job(other) if other else None
                if existing is not None:
                    if existing.get("fingerprint") != fingerprint:
                        raise IdempotencyConflict(existing["id"])
                    return existing, False
                self._idem[key] = job["id"]
            self._jobs[job["id"]] = (json.loads(json.dumps(job)), time.monotonic() + ttl_s)
            self._active[job["state"]].add(job["id"])
            return job, True

    def get_job(self, job_id):
        with self._lock:
            v = self._jobs.get(job_id)
            return json.loads(json.dumps(v[0])) if v and v[1] >= time.monotonic() else None

    def job_state(self, job_id):
        with self._lock:
            v = self._jobs.get(job_id)
            return v[0]["state"] if v and v[1] >= time.monotonic() else None

    def update_job(self, job_id, **fields):
        with self._lock:
            if job_id in self._jobs:
                self._jobs[job_id][0].update(json.loads(json.dumps(fields)))

    def set_state(self, job_id, state, **fields):
        with self._lock:
            v = self._jobs.get(job_id)
            if v is None:
                return False
            job = v[0]
            if job["state"] in TERMINAL:
                return False
            self._active.get(job["state"], set()).discard(job_id)
            job.update(json.loads(json.dumps(fields)))
            job["state"] = state
            if state in ACTIVE:
                self._active[state].add(job_id)
            else:
                self.inc_stat("jobs_total", 1, state=state)
            return True

    def incr(self, job_id, field, n=1):
        with self._lock:
            job = self._jobs[job_id][0]
            job[field] = int(job.get(field, 0)) + n
            return job[field]

    def setnx_field(self, job_id, field, value):
        with self._lock:
            job = self._jobs[job_id][0]
            if field in job:
                return False
            job[field] = json.loads(json.dumps(value))
            return True

    def expire_job(self, job_id, ttl_s):
        with self._lock:
            if job_id in self._jobs:
                self._jobs[job_id] = (self._jobs[job_id][0], time.monotonic() + ttl_s)

    def delete_job(self, job_id):
        with self._lock:
            self._jobs.pop(job_id, None)
            for s in self._active.values():
                s.discard(job_id)

    def dead_letter(self, entry):
        with self._lock:
            self._dead.insert(0, entry)
            del self._dead[10000:]
            self.inc_stat("dead_letter_total", 1, stage=entry.get("stage", ""))

    def dead_letters(self, n=100):
        with self._lock:
            return list(self._dead[:n])

    def heartbeat(self, worker_id, info, ttl_s=15):
        with self._lock:
            self._workers[worker_id] = ({**info, "ts": time.time()}, time.monotonic() + ttl_s)

    def workers(self):
        with self._lock:
            now = time.monotonic()
            return [w for w, exp in self._workers.values() if exp >= now]

    def observe_stage(self, stage, seconds, frames, points):
        with self._lock:
            for f, v in _stage_fields(stage, seconds, frames, points).items():
                self._stats[f] = self._stats.get(f, 0.0) + v

    def inc_stat(self, name, n=1, **labels):
        with self._lock:
            f = _stat_field(name, **labels)
            self._stats[f] = self._stats.get(f, 0.0) + n

    def stats(self):
        with self._lock:
            return dict(self._stats)

    def active_counts(self):
        with self._lock:
            return {s: len(v) for s, v in self._active.items()}

    def ping(self):
        return 0.0


def open_store(redis_url: Optional[str]) -> Store:
    return RedisStore(redis_url) if redis_url else MemoryStore()
