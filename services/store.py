"""Job records, blobs and service statistics: one interface, a Redis and an in-memory implementation.

Redis layout (every key under ``himo:``; the Celery broker uses its own queue keys in the same DB):

==============================  =====  ===========================================================
key                             type   content
==============================  =====  ===========================================================
``himo:job:{id}``               hash   job record; each field a JSON value (:mod:`services.jobs.model`)
``himo:idem:{key}``             str    Idempotency-Key → job id (TTL = result TTL)
``himo:blob:{digest}``          str    input scenes, intermediate arrays, results (TTL)
``himo:jobs:{state}``           set    ids of queued / running jobs (for the metrics gauge)
``himo:dead``                   list   dead-lettered {job, item, stage, reason} (capped at 10 000)
``himo:worker:{id}``            str    worker child heartbeat JSON (TTL 15 s)
``himo:stats``                  hash   counters and stage-duration histogram buckets
``himo:done:{id}``              chan   published when the job reaches a final state
``himo:lease:{id}:{i}:{stage}`` str    token of the worker executing that stage (short TTL, heartbeat)
``himo:jobblobs:{id}``          hash   blob key → "{item}|{kind}" of the job's inputs and intermediates
``himo:jobbytes:{id}``          str    bytes of claim-check blobs the job holds (bounded per job)
``himo:blobrefs:{key}``         set    jobs that hold blob ``key`` (it is deleted when none does)
==============================  =====  ===========================================================

The in-memory store mirrors it for embedded mode (one process, nothing persisted).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from typing import Any, Iterable, Optional

from .jobs.model import Fields

#: Blobs in Redis of at least this size are stored LZ4-framed when that saves ≥ 10 % (:func:`_pack`):
#: with ``appendfsync always`` every stored byte is a synchronous disk write (~7.7 ms/MB on this
#: machine), and a simulated 30 MB HDF5 upload packs to 23 MB in ~21 ms (its ground-truth flow is
#: zero on static points); real sweeps compress less, and a blob that does not is stored as it is.
PACK_MIN_BYTES = 1 << 20
_PACKED = b"HIMOBZ1\0"  # u64 LE length, then an LZ4 frame of the blob
_ESCAPED = b"HIMOBR1\0"  # the blob itself follows: only for one that starts like this or _PACKED


def _pack(data) -> bytes:
    """A blob as Redis stores it: LZ4-framed when large and compressible, else as it is (escaped
    in the rare case it starts with one of the two markers, so :func:`_unpack` never mistakes
    an upload for a packed blob). Blobs written before this existed read back unchanged."""
    n = len(data)
    if n >= PACK_MIN_BYTES:
        import lz4.frame

        z = lz4.frame.compress(data, compression_level=0)
        if len(z) <= 0.9 * n:
            return _PACKED + n.to_bytes(8, "little") + z
    head = bytes(data[:8])
    if head in (_PACKED, _ESCAPED):
        return _ESCAPED + bytes(data)
    return data


def _unpack(raw: Optional[bytes]) -> Optional[bytes]:
    if raw is None or len(raw) < 8:
        return raw
    head = raw[:8]
    if head == _ESCAPED:
        return raw[8:]
    if head != _PACKED:
        return raw
    import lz4.frame

    n = int.from_bytes(raw[8:16], "little")
    data = lz4.frame.decompress(memoryview(raw)[16:])
    if len(data) != n:
        raise RuntimeError(f"a packed blob decompressed to {len(data)} bytes, its header says {n}")
    return data


TERMINAL = ("succeeded", "failed", "cancelled")
ACTIVE = ("queued", "running")
STAGE_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)

__all__ = ["Store", "RedisStore", "MemoryStore", "IdempotencyConflict", "BlobBudgetExceeded", "JobFinished",
           "TERMINAL", "ACTIVE", "STAGE_BUCKETS", "open_store"]

#: grace period of an input blob after its last job released it (an identical upload may be between
#: its ``put_blob`` and its ``create_job``)
INPUT_GRACE_S = 60


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different request."""

    def __init__(self, job_id: str) -> None:
        super().__init__(job_id)
        self.job_id = job_id


class BlobBudgetExceeded(Exception):
    """A job would hold more claim-check bytes in the store than ``max_blob_bytes_per_job`` (→ 413)."""

    def __init__(self, job_id: str, used: int, requested: int, limit: int) -> None:
        super().__init__(f"job {job_id} would hold {used + requested} bytes of blobs in the store "
                         f"(limit {limit}: HIMO_MAX_BLOB_BYTES_PER_JOB)")
        self.job_id, self.used, self.requested, self.limit = job_id, used, requested, limit


class JobFinished(Exception):
    """A stage tried to store an output for a job that already reached a final state."""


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
    # blobs held by a job: counted against ``limit`` bytes; kind "t" (intermediate: deleted when the
    # item ends and no other job holds it), "k" (kept: results, until their TTL). put raises
    # BlobBudgetExceeded / JobFinished; claim returns False when the blob does not exist.
    def put_job_blob(self, job_id: str, item: int, key: str, data: bytes, ttl_s: int, limit: int,
                     kind: str = "t") -> None: raise NotImplementedError
    def claim_blob(self, job_id: str, item: int, key: str, limit: int, kind: str = "t") -> bool:
        raise NotImplementedError
    def release_blobs(self, job_id: str, item: Optional[int] = None) -> None: raise NotImplementedError
    # a blob the job holds that must outlive its items (the input of a result stored as arrays,
    # encoded with it at download): no longer released by the job, its TTL raised to ``ttl_s``
    # (never shortened); False when the blob does not exist
    def keep_blob(self, job_id: str, key: str, ttl_s: int) -> bool: raise NotImplementedError
    # an upload written while it is being validated: ``stage_blob`` returns a token,
    # ``commit_blob`` makes it blob ``key`` (never shortening the life of one that exists: same
    # content), ``discard_blob`` drops it (a rejected upload leaves nothing, and no other job's blob
    # of the same bytes is touched)
    def stage_blob(self, data: bytes, ttl_s: int) -> str: raise NotImplementedError
    def commit_blob(self, token: str, key: str, ttl_s: int) -> None: raise NotImplementedError
    def discard_blob(self, token: str) -> None: raise NotImplementedError
    def job_blob_bytes(self, job_id: str) -> int: raise NotImplementedError
    # stage leases: one execution of (job, item, stage) at a time; ("run", attempts) | ("busy", ms
    # left) | ("done", 0) | ("gone", 0)
    def acquire_stage(self, job_id: str, item: int, stage: str, token: str, ttl_ms: int) -> tuple[str, int]:
        raise NotImplementedError
    def renew_stage(self, job_id: str, item: int, stage: str, token: str, ttl_ms: int) -> bool:
        raise NotImplementedError
    def end_stage(self, job_id: str, item: int, stage: str, token: str, done: bool) -> None:
        raise NotImplementedError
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

_ACQUIRE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return {'gone', 0} end
if redis.call('HEXISTS', KEYS[1], ARGV[3]) == 1 then return {'done', 0} end
local cur = redis.call('GET', KEYS[2])
if cur and cur ~= ARGV[1] then return {'busy', redis.call('PTTL', KEYS[2])} end
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[2])
if redis.call('HGET', KEYS[1], ARGV[5]) == ARGV[6] then  -- the same delivery again: not a new attempt
  return {'run', tonumber(redis.call('HGET', KEYS[1], ARGV[4]) or '0')}
end
redis.call('HSET', KEYS[1], ARGV[5], ARGV[6])
return {'run', redis.call('HINCRBY', KEYS[1], ARGV[4], 1)}
"""

_CAS_DEL = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""

_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""

_END = """
if ARGV[2] == '1' then redis.call('HSET', KEYS[1], ARGV[3], ARGV[4]) end
if redis.call('GET', KEYS[2]) == ARGV[1] then redis.call('DEL', KEYS[2]) end
return 1
"""

# KEYS: job hash, jobblobs, jobbytes, blob, blobrefs (+ put: the staging key holding the data);
# ARGV: jid, field value "{item}|{kind}", limit, ttl. put: returns -1 over budget (with the bytes
# held), -2 job final, -3 the staged data is gone (its TTL passed), 1 ok
_PUT_BLOB = """
local st = redis.call('HGET', KEYS[1], 'state')
if (not st) or st == '"succeeded"' or st == '"failed"' or st == '"cancelled"' then
  redis.call('DEL', KEYS[6]); return {-2, 0}
end
if redis.call('EXISTS', KEYS[6]) == 0 then  -- a retried call whose first run renamed it: done
  if redis.call('EXISTS', KEYS[4]) == 1 then return {1, tonumber(redis.call('GET', KEYS[3]) or '0')} end
  return {-3, 0}
end
local size = redis.call('STRLEN', KEYS[6])
local used = tonumber(redis.call('GET', KEYS[3]) or '0')
local limit = tonumber(ARGV[3])
local known = redis.call('SISMEMBER', KEYS[5], ARGV[1]) == 1
if (not known) and limit > 0 and used + size > limit then redis.call('DEL', KEYS[6]); return {-1, used} end
redis.call('RENAME', KEYS[6], KEYS[4])
redis.call('EXPIRE', KEYS[4], ARGV[4])
if not known then
  redis.call('SADD', KEYS[5], ARGV[1])
  redis.call('INCRBY', KEYS[3], size)
end
redis.call('EXPIRE', KEYS[5], ARGV[4])
if string.sub(ARGV[2], -1) ~= 'k' then redis.call('HSET', KEYS[2], KEYS[4], ARGV[2]) end
local ttl = redis.call('TTL', KEYS[1])
if ttl > 0 then redis.call('EXPIRE', KEYS[2], ttl); redis.call('EXPIRE', KEYS[3], ttl) end
return {1, used + size}
"""
# (the data is written first with a plain SET to a staging key, KEYS[6], and renamed into place
# here: a 50 MB blob passed as a script argument costs Redis a copy into Lua and the client a
# slower packing — 0.16 s against 0.045 s for a SET of 52 MB, measured)

# claim: the same without data; returns 0 when the blob does not exist
_CLAIM_BLOB = """
local size = redis.call('STRLEN', KEYS[4])
if size == 0 then return {0, 0} end
local used = tonumber(redis.call('GET', KEYS[3]) or '0')
local limit = tonumber(ARGV[3])
local known = redis.call('SISMEMBER', KEYS[5], ARGV[1]) == 1
if (not known) and limit > 0 and used + size > limit then return {-1, used, size} end
if not known then
  redis.call('SADD', KEYS[5], ARGV[1])
  redis.call('INCRBY', KEYS[3], size)
end
local bttl = redis.call('TTL', KEYS[4])
if tonumber(ARGV[4]) > 0 and bttl < tonumber(ARGV[4]) then
  redis.call('EXPIRE', KEYS[4], ARGV[4]); bttl = tonumber(ARGV[4])
end
if redis.call('TTL', KEYS[5]) < bttl then redis.call('EXPIRE', KEYS[5], bttl) end
if string.sub(ARGV[2], -1) ~= 'k' then redis.call('HSET', KEYS[2], KEYS[4], ARGV[2]) end
local ttl = redis.call('TTL', KEYS[1])
if ttl > 0 then redis.call('EXPIRE', KEYS[2], ttl); redis.call('EXPIRE', KEYS[3], ttl) end
return {1, used + size, size}
"""

# release the job's blobs (of one item, or all with ARGV[2] == '*'): a blob no job holds any more
# is deleted (inputs: expire after a grace period)
_RELEASE = """
local fields = redis.call('HGETALL', KEYS[1])
for i = 1, #fields, 2 do
  local blob, v = fields[i], fields[i + 1]
  local sep = string.find(v, '|', 1, true)
  local item, kind = string.sub(v, 1, sep - 1), string.sub(v, sep + 1)
  if ARGV[2] == '*' or item == ARGV[2] then
    local refs = 'himo:blobrefs:' .. string.sub(blob, 11)
    redis.call('SREM', refs, ARGV[1])
    redis.call('HDEL', KEYS[1], blob)
    if redis.call('SCARD', refs) == 0 then
      if kind == 'i' then
        local t = redis.call('TTL', blob)
        if t < 0 or t > tonumber(ARGV[3]) then redis.call('EXPIRE', blob, ARGV[3]) end
      else
        redis.call('DEL', blob)
      end
    end
  end
end
return 1
"""


def _blob_io_options() -> dict:
    """Client options for 30–50 MB blobs: replies parsed by ``hiredis`` (a dependency of the
    service extra; a 45 MB GET took 0.12 s against 0.18 s with redis-py's Python parser), commands
    packed by redis-py's Python serializer (hiredis' packer copies every argument: a 52 MB SET took
    0.16 s against 0.045 s). Measured on the 2-core machine; without hiredis, the defaults."""
    try:
        from redis._parsers.encoders import Encoder
        from redis.connection import PythonRespSerializer
        from redis.utils import HIREDIS_AVAILABLE
    except ImportError:  # pragma: no cover - another redis-py layout: its defaults
        return {}
    if not HIREDIS_AVAILABLE:
        return {}
    # redis-py's own argument encoding (the client's defaults: UTF-8, strict, bytes replies)
    return {"command_packer": PythonRespSerializer(6000, Encoder("utf-8", "strict", False).encode)}


# keep: the job stops releasing the blob (its entry in the job's held set goes, its reference
# stays, so no other job's release shortens it either) and the blob lives at least ARGV[1] s
_KEEP_BLOB = """
if redis.call('EXISTS', KEYS[2]) == 0 then return 0 end
redis.call('HDEL', KEYS[1], KEYS[2])
redis.call('SADD', KEYS[3], ARGV[2])
for _, k in ipairs({KEYS[2], KEYS[3]}) do
  local t = redis.call('TTL', k)
  if t >= 0 and t < tonumber(ARGV[1]) then redis.call('EXPIRE', k, ARGV[1]) end
end
return 1
"""

_COMMIT_BLOB = """
if redis.call('EXISTS', KEYS[1]) == 0 then return redis.call('EXISTS', KEYS[2]) end  -- a retry: done
local old = redis.call('TTL', KEYS[2])
redis.call('RENAME', KEYS[1], KEYS[2])
local ttl = tonumber(ARGV[1])
if old > ttl then ttl = old end
redis.call('EXPIRE', KEYS[2], ttl)
return 1
"""

class RedisStore(Store):
    kind = "redis"

    def __init__(self, url: str) -> None:
        import redis

        self.url = url
        self.r = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=2,
                                      health_check_interval=10, retry_on_timeout=True, **_blob_io_options())
        self._set_state = self.r.register_script(_SET_STATE)
        self._acquire = self.r.register_script(_ACQUIRE)
        self._renew = self.r.register_script(_RENEW)
        self._end = self.r.register_script(_END)
        self._put_blob = self.r.register_script(_PUT_BLOB)
        self._claim_blob = self.r.register_script(_CLAIM_BLOB)
        self._release = self.r.register_script(_RELEASE)
        self._keep_blob = self.r.register_script(_KEEP_BLOB)
        self._commit_blob = self.r.register_script(_COMMIT_BLOB)

    @staticmethod
    def _blob_keys(job_id: str, key: str) -> list[str]:
        return [f"himo:job:{job_id}", f"himo:jobblobs:{job_id}", f"himo:jobbytes:{job_id}", f"himo:blob:{key}",
                f"himo:blobrefs:{key}"]

    def put_job_blob(self, job_id, item, key, data, ttl_s, limit, kind="t"):
        staging = f"himo:blobstage:{key}:{uuid.uuid4().hex}"  # renamed into place by the script
        self.r.set(staging, _pack(data), ex=600)  # a writer that dies before the rename leaves it 10 min at most
        try:
            res = self._put_blob(keys=[*self._blob_keys(job_id, key), staging],
                                 args=[job_id, f"{item}|{kind}", int(limit or 0), int(ttl_s)])
        except Exception:
            try:
                self.r.delete(staging)  # best effort: it expires anyway
            except Exception:
                pass
            raise
        if res[0] == -2:
            raise JobFinished(job_id)
        if res[0] == -3:
            raise RuntimeError(f"blob {key}: its staged data expired before it was stored; the stage is retried")
        if res[0] == -1:
            raise BlobBudgetExceeded(job_id, int(res[1]), len(data), int(limit))

    def claim_blob(self, job_id, item, key, limit, kind="t", ttl_s: int = 0):
        res = self._claim_blob(keys=self._blob_keys(job_id, key),
                               args=[job_id, f"{item}|{kind}", int(limit or 0), int(ttl_s)])
        if res[0] == -1:
            raise BlobBudgetExceeded(job_id, int(res[1]), int(res[2]), int(limit))
        return res[0] == 1

    def release_blobs(self, job_id, item=None):
        self._release(keys=[f"himo:jobblobs:{job_id}"],
                      args=[job_id, "*" if item is None else str(item), INPUT_GRACE_S])

    def job_blob_bytes(self, job_id):
        return int(self.r.get(f"himo:jobbytes:{job_id}") or 0)

    @staticmethod
    def _lease_keys(job_id, item, stage):
        return [f"himo:job:{job_id}", f"himo:lease:{job_id}:{item}:{stage}"]

    def acquire_stage(self, job_id, item, stage, token, ttl_ms):
        st, n = self._acquire(keys=self._lease_keys(job_id, item, stage),
                              args=[token, int(ttl_ms), Fields.stage_done(item, stage), Fields.attempts(item, stage),
                                    Fields.lease_token(item, stage), json.dumps(token)])
        return (st.decode() if isinstance(st, bytes) else st), int(n)

    def renew_stage(self, job_id, item, stage, token, ttl_ms):
        return bool(self._renew(keys=[f"himo:lease:{job_id}:{item}:{stage}"], args=[token, int(ttl_ms)]))

    def end_stage(self, job_id, item, stage, token, done):
        self._end(keys=self._lease_keys(job_id, item, stage),
                  args=[token, "1" if done else "0", Fields.stage_done(item, stage), json.dumps(time.time())])

    def put_blob(self, key, data, ttl_s):
        # a blob that exists already (the same content: keys are content addresses) keeps a
        # longer life it has (a kept input uploaded again by a later request)
        k = f"himo:blob:{key}"
        data = _pack(data)
        if self.r.ttl(k) > int(ttl_s):  # kept longer already (same content): keep its life
            self.r.set(k, data, keepttl=True)
        else:
            self.r.set(k, data, ex=int(ttl_s))

    def get_blob(self, key):
        return _unpack(self.r.get(f"himo:blob:{key}"))

    def stage_blob(self, data, ttl_s):
        token = uuid.uuid4().hex
        self.r.set(f"himo:blobstage:upload:{token}", _pack(data), ex=max(1, int(ttl_s)))
        return token

    def commit_blob(self, token, key, ttl_s):
        if not self._commit_blob(keys=[f"himo:blobstage:upload:{token}", f"himo:blob:{key}"], args=[int(ttl_s)]):
            raise RuntimeError(f"upload {key}: its staged bytes expired before the upload was accepted")

    def discard_blob(self, token):
        self.r.delete(f"himo:blobstage:upload:{token}")

    def keep_blob(self, job_id, key, ttl_s):
        return bool(self._keep_blob(keys=[f"himo:jobblobs:{job_id}", f"himo:blob:{key}", f"himo:blobrefs:{key}"],
                                    args=[int(ttl_s), job_id]))

    def has_blob(self, key):
        return bool(self.r.exists(f"himo:blob:{key}"))

    def touch_blob(self, key, ttl_s):
        self.r.expire(f"himo:blob:{key}", int(ttl_s))

    @staticmethod
    def _enc(fields: dict) -> dict:
        return {k: json.dumps(v) for k, v in fields.items()}

    def _inputs(self, job: dict) -> list[tuple[int, str]]:
        return [(i, it["source"]["blob"]) for i, it in enumerate(job.get("items") or ())
                if isinstance(it.get("source"), dict) and "blob" in it["source"]]

    def create_job(self, job, ttl_s, idem=None, blob_limit: int = 0, blob_ttl_s: int = 3600, _depth: int = 0):
        """Create the record; its uploaded inputs count against ``blob_limit`` bytes (0: no limit,
        :class:`BlobBudgetExceeded` above it) and are held by the job until its items end."""
        jid = job["id"]
        k = f"himo:job:{jid}"
        inputs = self._inputs(job)
        if blob_limit and inputs:
            sizes = {key: int(self.r.strlen(f"himo:blob:{key}")) for _, key in inputs}
            if sum(sizes.values()) > blob_limit:
                raise BlobBudgetExceeded(jid, 0, sum(sizes.values()), blob_limit)
        p = self.r.pipeline()
        p.hset(k, mapping=self._enc(job))
        p.expire(k, int(ttl_s))
        p.sadd(f"himo:jobs:{job['state']}", jid)
        p.execute()
        for i, key in inputs:
            self.claim_blob(jid, i, key, 0, kind="i", ttl_s=blob_ttl_s)
        if idem is None:
            return job, True
        key, fingerprint = idem
        if self.r.set(f"himo:idem:{key}", jid, nx=True, ex=int(ttl_s)):
            return job, True
        self.release_blobs(jid)
        self.delete_job(jid)
        other = None
        for _ in range(50):  # the winner writes its record before its key: it exists
            other = self.r.get(f"himo:idem:{key}")
            existing = self.get_job(other.decode()) if other else None
            if existing is not None:
                if existing.get("fingerprint") != fingerprint:
                    raise IdempotencyConflict(existing["id"])
                return existing, False
            time.sleep(0.01)
        # the key names a job that is gone (its request could not be dispatched and was answered
        # 503, or the record expired): this request takes the key over
        if _depth < 3:
            if other is not None:
                self.r.eval(_CAS_DEL, 1, f"himo:idem:{key}", other)
            return self.create_job(job, ttl_s, idem, blob_limit, blob_ttl_s, _depth=_depth + 1)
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
        if res == 1 and state in TERMINAL:  # intermediates and inputs go now; results stay (TTL)
            self.release_blobs(job_id)
        return res == 1

    def incr(self, job_id, field, n=1):
        return int(self.r.hincrby(f"himo:job:{job_id}", field, n))

    def setnx_field(self, job_id, field, value):
        return bool(self.r.hsetnx(f"himo:job:{job_id}", field, json.dumps(value)))

    def expire_job(self, job_id, ttl_s):
        self.r.expire(f"himo:job:{job_id}", int(ttl_s))

    def delete_job(self, job_id):
        p = self.r.pipeline()
        p.delete(f"himo:job:{job_id}", f"himo:jobbytes:{job_id}")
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
        self._staged: dict[str, bytes] = {}
        self._blobs: dict[str, tuple[bytes, float]] = {}
        self._jobs: dict[str, tuple[dict, float]] = {}
        self._idem: dict[str, str] = {}
        self._dead: list[dict] = []
        self._workers: dict[str, tuple[dict, float]] = {}
        self._stats: dict[str, float] = {}
        self._active: dict[str, set] = {s: set() for s in ACTIVE}
        self._leases: dict[str, tuple[str, float]] = {}
        self._jobblobs: dict[str, dict[str, str]] = {}
        self._jobbytes: dict[str, int] = {}
        self._refs: dict[str, set] = {}
        self._last_gc = time.monotonic()

    # job-held blobs and stage leases: the same semantics as the Redis scripts
    def put_job_blob(self, job_id, item, key, data, ttl_s, limit, kind="t"):
        with self._lock:
            v = self._jobs.get(job_id)
            if v is None or v[0]["state"] in TERMINAL:
                raise JobFinished(job_id)
            refs = self._refs.setdefault(key, set())
            used = self._jobbytes.get(job_id, 0)
            if job_id not in refs:
                if limit and used + len(data) > limit:
                    raise BlobBudgetExceeded(job_id, used, len(data), limit)
                refs.add(job_id)
                self._jobbytes[job_id] = used + len(data)
            self.put_blob(key, data, ttl_s)
            if kind != "k":
                self._jobblobs.setdefault(job_id, {})[key] = f"{item}|{kind}"

    def claim_blob(self, job_id, item, key, limit, kind="t", ttl_s: int = 0):
        with self._lock:
            data = self.get_blob(key)
            if data is None:
                return False
            refs = self._refs.setdefault(key, set())
            used = self._jobbytes.get(job_id, 0)
            if job_id not in refs:
                if limit and used + len(data) > limit:
                    raise BlobBudgetExceeded(job_id, used, len(data), limit)
                refs.add(job_id)
                self._jobbytes[job_id] = used + len(data)
            if ttl_s:
                self._blobs[key] = (self._blobs[key][0], max(self._blobs[key][1], time.monotonic() + ttl_s))
            if kind != "k":
                self._jobblobs.setdefault(job_id, {})[key] = f"{item}|{kind}"
            return True

    def release_blobs(self, job_id, item=None):
        with self._lock:
            held = self._jobblobs.get(job_id, {})
            for key, v in list(held.items()):
                it, kind = v.split("|")
                if item is not None and it != str(item):
                    continue
                del held[key]
                refs = self._refs.get(key, set())
                refs.discard(job_id)
                if not refs:
                    self._refs.pop(key, None)
                    if kind == "i":
                        if key in self._blobs:
                            self._blobs[key] = (self._blobs[key][0],
                                                min(self._blobs[key][1], time.monotonic() + INPUT_GRACE_S))
                    else:
                        self._blobs.pop(key, None)

    def job_blob_bytes(self, job_id):
        with self._lock:
            return self._jobbytes.get(job_id, 0)

    def acquire_stage(self, job_id, item, stage, token, ttl_ms):
        with self._lock:
            v = self._jobs.get(job_id)
            if v is None:
                return "gone", 0
            job = v[0]
            if Fields.stage_done(item, stage) in job:
                return "done", 0
            lk = f"{job_id}:{item}:{stage}"
            now = time.monotonic()
            cur = self._leases.get(lk)
            if cur is not None and cur[1] > now and cur[0] != token:
                return "busy", int((cur[1] - now) * 1000)
            self._leases[lk] = (token, now + ttl_ms / 1000)
            if job.get(Fields.lease_token(item, stage)) == token:
                return "run", int(job.get(Fields.attempts(item, stage), 0))
            job[Fields.lease_token(item, stage)] = token
            return "run", self.incr(job_id, Fields.attempts(item, stage))

    def renew_stage(self, job_id, item, stage, token, ttl_ms):
        with self._lock:
            lk = f"{job_id}:{item}:{stage}"
            cur = self._leases.get(lk)
            if cur is None or cur[0] != token:
                return False
            self._leases[lk] = (token, time.monotonic() + ttl_ms / 1000)
            return True

    def end_stage(self, job_id, item, stage, token, done):
        with self._lock:
            if done and job_id in self._jobs:
                self._jobs[job_id][0][Fields.stage_done(item, stage)] = time.time()
            lk = f"{job_id}:{item}:{stage}"
            cur = self._leases.get(lk)
            if cur is not None and cur[0] == token:
                del self._leases[lk]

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
            old = self._blobs.get(key)
            until = time.monotonic() + ttl_s
            self._blobs[key] = (bytes(data), max(until, old[1]) if old else until)

    def stage_blob(self, data, ttl_s):
        token = uuid.uuid4().hex
        with self._lock:
            self._staged[token] = bytes(data)
        return token

    def commit_blob(self, token, key, ttl_s):
        with self._lock:
            self.put_blob(key, self._staged.pop(token), ttl_s)

    def discard_blob(self, token):
        with self._lock:
            self._staged.pop(token, None)

    def keep_blob(self, job_id, key, ttl_s):
        with self._lock:
            if self.get_blob(key) is None:
                return False
            self._jobblobs.get(job_id, {}).pop(key, None)
            self._refs.setdefault(key, set()).add(job_id)
            self._blobs[key] = (self._blobs[key][0], max(self._blobs[key][1], time.monotonic() + ttl_s))
            return True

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

    def create_job(self, job, ttl_s, idem=None, blob_limit: int = 0, blob_ttl_s: int = 3600):
        with self._lock:
            self._gc()
            inputs = [(i, it["source"]["blob"]) for i, it in enumerate(job.get("items") or ())
                      if isinstance(it.get("source"), dict) and "blob" in it["source"]]
            if blob_limit and inputs:
                total = sum(len(self.get_blob(k) or b"") for _, k in inputs)
                if total > blob_limit:
                    raise BlobBudgetExceeded(job["id"], 0, total, blob_limit)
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
            for i, key in inputs:
                self.claim_blob(job["id"], i, key, 0, kind="i", ttl_s=blob_ttl_s)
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
                self.release_blobs(job_id)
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
            self._jobbytes.pop(job_id, None)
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
