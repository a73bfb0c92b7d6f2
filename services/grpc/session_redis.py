"""Stream sessions that survive their server process: the durable part of a session in Redis.

With ``HIMO_GRPC_SESSIONS=redis`` (the default when ``HIMO_REDIS_URL`` is set) every ``himo
serve`` replica sharing the Redis can continue any session: a vehicle whose connection lands on
another replica (rolling update, crash, load balancer) resumes with no gap and no duplicate.

What a replica keeps in Redis, per session id ``sid`` (all four keys expire ``session_ttl_s``
after the session's last write):

* ``himo:stream:{sid}`` (hash) — the header (mode, estimator, options, period, rig, credit) and
  the counters (highest received, last scheduled, last acknowledged, last result, end of input,
  frames and results counted), and the **epoch** of the replica that owns the session;
* ``…:frames`` (hash seq → the frame's serialized ``himo.v1.Frame``, as received) — the frames a
  window not yet computed still needs (claim-check blobs);
* ``…:results`` (hash seq → serialized ``StreamResult``) — results produced and not yet
  acknowledged by the client;
* ``…:carry`` (hash seq → bytes) — the estimator's state after the last result
  (:class:`himo_lib.estimators.base.CarriesState`: ``rigid``'s motion priors), so that the next
  frame computed by another replica equals one uninterrupted run.

**Fencing**: a replica that resumes a session another replica owned increments its epoch (a
resume on the owner itself keeps it, so the owner's writes in flight stay valid); every write checks the epoch
in one Lua script, so a replica that lost a session (its connection only looked alive) can no
longer write and stops computing it (``ABORTED``). A result is written **before** it is sent, so
a client never holds a result that another replica does not know of.

A replica that takes a session over rebuilds it (:func:`session_from_snapshot`): the frames and
results from Redis, the estimator's carried state, and the jobs of the frames not yet answered,
which it computes again (a result lost with the old replica's compute is never lost for the
client: it was never sent).
"""

from __future__ import annotations

import json
import logging
import time
from collections import OrderedDict
from typing import Optional

from himo_lib.estimators.base import CarriesState

from .chunks import decode_frame_bytes
from .session import Session
from .wire import pb

__all__ = ["RedisSessions", "Snapshot", "session_from_snapshot", "Fenced", "KEPT"]

log = logging.getLogger("himo.grpc")

PREFIX = "himo:stream:"

# KEYS: meta. ARGV: ttl_ms, field, value, ... → 1 created (epoch 1), 0 exists
_CREATE = """
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
for i = 2, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('HSET', KEYS[1], 'epoch', 1)
redis.call('PEXPIRE', KEYS[1], ARGV[1])
return 1
"""

# KEYS: meta, frames, results, carry. ARGV: ttl_ms, the caller's own epoch (0: none) → {epoch,
# 1 = taken over (epoch + 1) | 0 = the caller still owns it (unchanged)}, or false when there is none
_TAKE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return false end
for i = 1, #KEYS do redis.call('PEXPIRE', KEYS[i], ARGV[1]) end
local cur = tonumber(redis.call('HGET', KEYS[1], 'epoch'))
local mine = tonumber(ARGV[2])
if mine > 0 and cur == mine then return {cur, 0} end
return {redis.call('HINCRBY', KEYS[1], 'epoch', 1), 1}
"""

#: :meth:`RedisSessions.take_over`'s answer when the caller still owns the session
KEPT = "kept"

# KEYS: meta, frames, results, carry. ARGV: epoch, ttl_ms, n_meta, (counter, value) × n_meta, then
# for frames, results, carry each: drop_below, n_set, (seq, blob) × n_set.
# Counters only grow (every one is monotonic): two writes of one replica that reach Redis out of
# order cannot move one back. Fields of a blob hash below drop_below are deleted (-1: none).
# → 1 written, 0 fenced
_APPLY = """
if redis.call('HGET', KEYS[1], 'epoch') ~= ARGV[1] then return 0 end
local i = 3
local n = tonumber(ARGV[i]); i = i + 1
for _ = 1, n do
  local old = tonumber(redis.call('HGET', KEYS[1], ARGV[i]))
  if old == nil or tonumber(ARGV[i + 1]) > old then redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
  i = i + 2
end
for k = 2, 4 do
  local below = tonumber(ARGV[i]); i = i + 1
  if below >= 0 then
    for _, f in ipairs(redis.call('HKEYS', KEYS[k])) do
      if tonumber(f) < below then redis.call('HDEL', KEYS[k], f) end
    end
  end
  n = tonumber(ARGV[i]); i = i + 1
  for _ = 1, n do redis.call('HSET', KEYS[k], ARGV[i], ARGV[i + 1]); i = i + 2 end
end
for k = 1, 4 do redis.call('PEXPIRE', KEYS[k], ARGV[2]) end
return 1
"""

_COUNTERS = ("highest_received", "scheduled_upto", "acked", "highest_result", "input_done",
             "n_frames", "n_results")


class Fenced(Exception):
    """This replica no longer owns the session (another one resumed it)."""


class Snapshot:
    """A session as Redis holds it (see the module docstring)."""

    def __init__(self, meta: dict, frames: dict[int, bytes], results: dict[int, bytes],
                 carry: dict[int, bytes]) -> None:
        self.meta = meta
        self.frames = frames
        self.results = results
        self.carry = carry

    @property
    def epoch(self) -> int:
        return int(self.meta["epoch"])


def _keys(sid: str) -> list[str]:
    base = PREFIX + sid
    return [base, base + ":frames", base + ":results", base + ":carry"]


def session_counters(s: Session) -> dict[str, int]:
    return {"highest_received": s.highest_received, "scheduled_upto": s.scheduled_upto,
            "acked": s.acked, "highest_result": s.highest_result, "input_done": int(s.input_done),
            "n_frames": s.n_frames, "n_results": s.n_results}


class RedisSessions:
    """The Redis half of the session store (an asyncio Redis client; every call is one round trip).

    ``ttl_s``: how long a session's keys live after its last write (``Limits.session_ttl_s``)."""

    def __init__(self, url: str, ttl_s: float) -> None:
        import redis.asyncio as aioredis

        self.url = url
        self.ttl_ms = max(1000, int(ttl_s * 1000))
        self.r = aioredis.from_url(url, decode_responses=False, health_check_interval=30,
                                   socket_connect_timeout=5, socket_timeout=30)
        self._create = self.r.register_script(_CREATE)
        self._take = self.r.register_script(_TAKE)
        self._apply = self.r.register_script(_APPLY)
        self.writes = 0
        self.bytes_written = 0

    async def ping(self) -> bool:
        return bool(await self.r.ping())

    async def close(self) -> None:
        await self.r.aclose()

    async def create(self, s: Session) -> bool:
        """Record a new session (epoch 1, owned by this replica); False when the id exists."""
        meta = {"mode": int(s.mode), "estimator": s.estimator_name, "options": json.dumps(s.options, sort_keys=True),
                "period": repr(s.period), "rig": s.rig, "credit": s.credit, **session_counters(s)}
        args: list = [self.ttl_ms]
        for k, v in meta.items():
            args += [k, v]
        ok = bool(await self._create(keys=_keys(s.sid)[:1], args=args))
        if ok:
            s.epoch = 1
        return ok

    async def meta(self, sid: str) -> Optional[dict[str, str]]:
        """The session's header and counters as Redis holds them; None when there is no such session."""
        raw = await self.r.hgetall(_keys(sid)[0])
        return {k.decode(): v.decode() for k, v in raw.items()} if raw else None

    async def take_over(self, sid: str, mine: int = 0):
        """Become the session's owner and read it: its epoch + 1 and a :class:`Snapshot`; or
        :data:`KEPT` when ``mine`` (this replica's epoch of the session it holds) is still the
        owner's (nobody resumed it elsewhere: nothing changes, so this replica's own writes in
        flight stay valid); None when Redis has no such session."""
        keys = _keys(sid)
        got = await self._take(keys=keys, args=[self.ttl_ms, int(mine)])
        if got is None:
            return None
        epoch, taken = int(got[0]), int(got[1])
        if not taken:
            return KEPT
        async with self.r.pipeline(transaction=True) as p:
            for k in keys:
                p.hgetall(k)
            meta_b, frames, results, carry = await p.execute()
        meta = {k.decode(): v.decode() for k, v in meta_b.items()}
        if int(meta.get("epoch", -1)) != int(epoch):  # a third replica took it meanwhile
            return None
        as_int = lambda d: {int(k): bytes(v) for k, v in d.items()}  # noqa: E731
        return Snapshot(meta, as_int(frames), as_int(results), as_int(carry))

    async def write(self, s: Session, *, counters: Optional[dict[str, int]] = None,
                    frames: Optional[dict[int, bytes]] = None,
                    results: Optional[dict[int, bytes]] = None, carry: Optional[dict[int, bytes]] = None,
                    drop_frames_below: int = -1, drop_results_below: int = -1,
                    drop_carry_below: int = -1) -> None:
        """The session's counters now (``counters`` overriding some), and blobs set or dropped, in one fenced write; raises
        :class:`Fenced` when another replica took the session over."""
        args: list = [s.epoch, self.ttl_ms]
        c = {**session_counters(s), **(counters or {})}
        args.append(len(c))
        for k, v in c.items():
            args += [k, v]
        size = 0
        for below, blobs in ((drop_frames_below, frames), (drop_results_below, results),
                             (drop_carry_below, carry)):
            blobs = blobs or {}
            args += [below, len(blobs)]
            for seq, blob in blobs.items():
                args += [seq, blob]
                size += len(blob)
        ok = await self._apply(keys=_keys(s.sid), args=args)
        self.writes += 1
        self.bytes_written += size
        if not ok:
            raise Fenced(s.sid)

    @staticmethod
    def rebuild(sid: str, snap: Snapshot) -> Session:
        """:func:`session_from_snapshot` (the session store calls it through its ``durable``)."""
        return session_from_snapshot(sid, snap)

    async def forget(self, sid: str) -> None:
        await self.r.delete(*_keys(sid))


def session_from_snapshot(sid: str, snap: Snapshot, attach_credit: Optional[int] = None) -> Session:
    """Rebuild a session another replica owned: header and counters, frames (and their ``file``
    flows), unacknowledged results, the estimator's carried state, and the jobs of the frames
    scheduled and not yet answered (queued again, in order). Raises ConfigError when this
    replica cannot build the session's estimator (e.g. a model it does not serve)."""
    m = snap.meta
    s = Session(sid, int(m["mode"]), m["estimator"], float(m["period"]), m.get("rig", ""),
                int(m["credit"]) if attach_credit is None else attach_credit, json.loads(m["options"]))
    s.epoch = snap.epoch
    for k in _COUNTERS:
        setattr(s, k, int(m[k]))
    s.input_done = bool(s.input_done)
    now = time.perf_counter()
    for seq in sorted(snap.frames):
        frame, flow = decode_frame_bytes(seq, snap.frames[seq])
        s.frames[seq] = frame
        if flow is not None and seq > s.highest_result:
            s.frame_flows[frame.key] = flow
    s.results = OrderedDict()
    for seq in sorted(q for q in snap.results if q > s.acked):
        s.results[seq] = pb.StreamResult.FromString(snap.results[seq])
    for seq in range(s.acked + 1, s.highest_received + 1):
        s.received_at[seq] = now  # server_s of a resumed frame counts from the takeover
    last = s.highest_result
    if isinstance(s.estimator, CarriesState):  # the state after each of the last s results, in order:
        for q in range(max(0, last - s.stride + 1), last + 1):  # frame t's priors come from t−s
            if q in snap.carry and q in s.frames:
                s.estimator.restore_state(s.frames[q], snap.carry[q])
    for seq in range(last + 1, s.scheduled_upto + 1):  # the window each was scheduled with
        s.jobs.put_nowait(s.job_for(seq, now, rebuilt=True))
        s.busy += 1
    s._prune()
    return s
