"""Failure paths of the distributed service, for real: our own redis-server, `run_worker`-supervised
Celery workers and the API as subprocesses (services/devcluster.py). Nothing is mocked; failures
are made the way they happen in production (data gone or corrupted in Redis, Redis out of memory,
SIGTERM to the dev stack).

- a stage that crashes fails its job visibly (error code on GET /v1/jobs/{id}), never "running" forever
- per-job blob budget → the job fails ``too_large``; what a finished job leaves in Redis
- Redis out of memory: workers survive, accepted jobs finish once memory is back
- ``python -m services.devcluster`` stops every process it started on SIGTERM
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.pipeline import undistort_scene
from himo_lib.sim import simulate
from services.devcluster import REDIS, Cluster, descendants, until
from services.jobs import stage_keys
from services.jobs.model import Fields

pytestmark = pytest.mark.slow
if REDIS is None:
    pytest.skip("redis-server not installed", allow_module_level=True)

BUDGET = 5_000_000  # bytes of blobs one job may hold: a 0.5 MB scene fits, a 3 MB one does not
#: a visibility timeout below the time limit: a SIGKILLed worker's tasks come back within seconds
#: (the stage leases keep a duplicate from running twice); production configs may not do this
ENV = {"HIMO_ALLOW_SHORT_VISIBILITY": "1", "HIMO_VISIBILITY_TIMEOUT_S": "20", "HIMO_RESTORE_INTERVAL_S": "1", "HIMO_ESTIMATOR": "rigid",
       "HIMO_TASK_TIME_LIMIT_S": "300", "HIMO_MAX_BLOB_BYTES_PER_JOB": str(BUDGET)}
FINAL = ("succeeded", "failed", "cancelled")


@pytest.fixture(autouse=True)
def _dump_logs_on_failure(request):
    """When a test fails, print the logs of every process of every cluster it used."""
    before = len(Cluster.registry)
    failed = request.session.testsfailed
    yield
    if request.session.testsfailed > failed:
        for c in Cluster.registry:
            if not c.stopped or Cluster.registry.index(c) >= before:
                print(f"\n===== logs of the cluster in {c.tmp} =====\n{c.logs()}")


def _post(c: Cluster, scene, **params) -> httpx.Response:
    return httpx.post(c.url + "/v1/jobs", params=params, content=wire.encode_scene(scene, wire.ARRAYS),
                      headers={"content-type": wire.ARRAYS}, timeout=60)


def _job(c: Cluster, jid: str) -> dict:
    return httpx.get(f"{c.url}/v1/jobs/{jid}", timeout=30).json()


def _wait_job(c: Cluster, jid: str, timeout: float = 240) -> dict:
    return c.wait_job(jid, timeout)  # on timeout: the last record and what Redis holds


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """Redis and the API; each test starts the workers it needs (`start_worker`)."""
    c = Cluster(tmp_path_factory.mktemp("failures"), env=ENV)
    c.redis.start()
    c.start_api()
    try:
        yield c
    finally:
        c.stop()


def _workers(c: Cluster, n: int) -> None:
    for k in range(n - len(c.workers)):
        c.start_worker(f"w{len(c.workers)}-{k}")
    c.ready(n)


def test_a_crashing_stage_fails_the_job_with_an_error_code(stack):
    """Accepted, then its data went wrong in Redis before a worker took it: one job's input blob
    is gone (→ invalid_input), another's record lost its parameters (a KeyError inside the stage:
    the Celery errback must fail it, with the code ``internal``). Neither stays running."""
    r = stack.redis.client()
    scene = simulate("av2", frames=2, seed=80, column_scale=0.05)
    other = simulate("av2", frames=2, seed=81, column_scale=0.05)
    gone = _post(stack, scene)
    broken = _post(stack, other)
    assert gone.status_code == broken.status_code == 202, (gone.text, broken.text)
    gid, bid = gone.json()["id"], broken.json()["id"]
    blob = json.loads(r.hget(f"himo:job:{gid}", "items"))[0]["source"]["blob"]
    assert r.delete(f"himo:blob:{blob}") == 1
    r.hset(f"himo:job:{bid}", "params", json.dumps({"response_encoding": wire.ARRAYS}))
    _workers(stack, 2)  # only now does any worker see them
    g = _wait_job(stack, gid)
    assert g["state"] == "failed" and g["error"]["code"] == "invalid_input", g
    assert g["error"]["field"] == "input" and "expired" in g["error"]["problem"]
    b = _wait_job(stack, bid)
    assert b["state"] == "failed" and b["error"]["code"] == "internal", b
    assert "KeyError" in b["error"]["problem"] and "himo.ground" in b["error"]["problem"], b
    # the workers are fine: the next job succeeds
    ok = _post(stack, simulate("av2", frames=2, seed=82, column_scale=0.05))
    assert _wait_job(stack, ok.json()["id"])["state"] == "succeeded"


def test_a_finished_job_leaves_only_its_result_in_redis(stack):
    _workers(stack, 2)
    r = stack.redis.client()
    scene = simulate("av2", frames=2, seed=83, column_scale=0.05)
    before = set(r.scan_iter("himo:blob:*"))
    jid = _post(stack, scene).json()["id"]
    j = _wait_job(stack, jid)
    assert j["state"] == "succeeded", j
    rec = {k.decode(): json.loads(v) for k, v in r.hgetall(f"himo:job:{jid}").items()}
    keys = stage_keys(rec, 0)
    inp = rec["items"][0]["source"]["blob"]
    for stage in ("ground", "flow", "compensate"):
        assert not r.exists(f"himo:blob:{keys[stage]}"), f"{stage} output left behind"
    assert r.exists(f"himo:blob:{keys['result']}") and r.ttl(f"himo:blob:{keys['result']}") > 3600
    # the upload is kept as long as its result: the response is written from both (binary arrays
    # in and out are stored compactly, wire.STORED_RESULT)
    assert rec[Fields.result(0)]["stored"] == wire.STORED_RESULT
    assert r.ttl(f"himo:blob:{inp}") > 3600
    left = {k.decode() for k in set(r.scan_iter("himo:blob:*")) - before}
    assert left <= {f"himo:blob:{x}" for x in (keys["result"], keys["result"] + ".report", inp)}, left
    # the result is still served, and an identical request is answered from it
    arrays, _ = wire.decode_result(httpx.get(f"{stack.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
    lib = undistort_scene(scene, "rigid")
    np.testing.assert_array_equal(arrays[lib.frames[0].key]["comp_dis"], lib.frames[0].comp_dis)
    again = _wait_job(stack, _post(stack, scene).json()["id"])
    assert again["state"] == "succeeded", again
    for stage in ("ground", "flow", "compensate"):  # nothing recomputed
        assert not r.exists(f"himo:blob:{keys[stage]}")


def test_a_job_over_its_blob_budget_fails_too_large(stack):
    _workers(stack, 2)
    # the budget counts bytes as Redis stores them (large blobs LZ4-framed): 4.5 MB in (a 5.9 MB
    # HDF5 file), 1.5 MB of result (4.2 MB of binary arrays: another encoding than the input's,
    # so stored as it is served): over the 5 MB budget with its result alone (a fused chain hands
    # its flow and compensation arrays over in memory, so they no longer count)
    from services.store import _pack

    big = simulate("av2", frames=3, seed=84, column_scale=0.42)
    body = wire.encode_scene(big, wire.HDF5)
    assert len(_pack(body)) < BUDGET - 400_000
    resp = httpx.post(stack.url + "/v1/jobs", content=body, timeout=60,
                      headers={"content-type": wire.HDF5, "accept": wire.ARRAYS})
    j = _wait_job(stack, resp.json()["id"])
    assert j["state"] == "failed" and j["error"]["code"] == "too_large", j
    assert "HIMO_MAX_BLOB_BYTES_PER_JOB" in j["error"]["problem"] + j["error"]["fix"]
    r = stack.redis.client()
    rec = {k.decode(): json.loads(v) for k, v in r.hgetall(f"himo:job:{j['id']}").items()}
    keys = stage_keys(rec, 0)
    left = [s for s in ("ground", "flow", "compensate", "result") if r.exists(f"himo:blob:{keys[s]}")]
    assert r.get(f"himo:jobbytes:{j['id']}") is not None and int(r.get(f"himo:jobbytes:{j['id']}")) <= BUDGET
    assert not left, left  # a failed job's intermediates are gone too


def test_redis_out_of_memory_workers_survive_and_accepted_jobs_finish(stack):
    _workers(stack, 2)
    r = stack.redis.client()
    scenes = [simulate("av2", frames=3, seed=90 + k, column_scale=0.08) for k in range(4)]
    ids = []
    for s in scenes:
        resp = _post(stack, s)
        assert resp.status_code == 202, resp.text
        ids.append(resp.json()["id"])
    used = int(r.info("memory")["used_memory"])
    r.config_set("maxmemory", used + (4 << 20))
    from redis.exceptions import OutOfMemoryError

    n = 0
    with pytest.raises(OutOfMemoryError):
        while n < 1000:
            r.set(f"filler:{n}", os.urandom(1 << 20))
            n += 1
    # hold the OOM while we look (finished jobs free their intermediates, which would end it)
    r.config_set("maxmemory", 1 << 20)
    # the workers hit OOM (stage outputs, heartbeats, deliveries) and must stay up
    until(lambda: all("maxmemory" in p.read_text(errors="replace") for p in stack.tmp.glob("worker-*.log")),
          120, "every worker to meet the OOM")
    # a new request during OOM is refused with 503 + Retry-After (the API maps the store error)
    resp = _post(stack, simulate("av2", frames=2, seed=99, column_scale=0.05))
    assert resp.status_code == 503 and resp.headers.get("retry-after"), resp.text  # API's part (app.py)
    procs = {name: p for name, p in stack.workers.items()}
    assert all(p.poll() is None for p in procs.values()), "a worker supervisor exited"
    r.config_set("maxmemory", 0)
    for k in range(n):
        r.delete(f"filler:{k}")
    for jid, s in zip(ids, scenes):
        j = _wait_job(stack, jid, timeout=300)
        assert j["state"] == "succeeded", (j["error"], j["items"])
        arrays, _ = wire.decode_result(httpx.get(f"{stack.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
        for fr in undistort_scene(s, "rigid").frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
    assert all(p.poll() is None for p in procs.values())
    stack.ready(2)  # both still (or again) consuming with a fresh heartbeat
    after = _post(stack, simulate("av2", frames=2, seed=98, column_scale=0.05))
    assert _wait_job(stack, after.json()["id"])["state"] == "succeeded"


def test_a_celery_worker_that_exits_is_restarted_by_run_worker(stack):
    """`run_worker` (what `himo worker` runs) restarts a Celery worker process that died
    (e.g. ``Unrecoverable error`` from the broker); the jobs go on."""
    _workers(stack, 2)
    name, sup = next(iter(stack.workers.items()))
    celery_pid = descendants(sup.pid)[0]
    os.kill(celery_pid, signal.SIGKILL)
    until(lambda: (lambda d: d and d[0] != celery_pid)(descendants(sup.pid)), 60, "a new Celery process")
    assert sup.poll() is None
    log = (stack.tmp / f"worker-{name}.log").read_text(errors="replace")
    assert "restarting in" in log
    stack.ready(2)
    j = _wait_job(stack, _post(stack, simulate("av2", frames=2, seed=97, column_scale=0.05)).json()["id"])
    assert j["state"] == "succeeded", j


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_devcluster_stops_everything_it_started(tmp_path, sig):
    p = subprocess.Popen([sys.executable, "-m", "services.devcluster", "--workers", "1", "--dir", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    out = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            out.append(line)
            if line.startswith("HiMo at"):
                break
        assert out and out[-1].startswith("HiMo at"), "".join(out)
        kids = descendants(p.pid)
        assert len(kids) >= 4, kids  # redis-server, API, worker supervisor + Celery + pool child
        p.send_signal(sig)
        p.wait(120)
        until(lambda: not any(_alive(k) for k in kids), 60, "every process of the dev stack to exit")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        for k in descendants(p.pid):
            os.kill(k, signal.SIGKILL)
