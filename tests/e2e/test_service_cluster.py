"""The distributed service for real: our own redis-server (AOF on), real `himo worker` Celery
processes and the API under uvicorn (`himo serve`), all as subprocesses on loopback.

Shows: results equal the library (POST /v1/undistort and a batch job of several scenes); a worker
SIGKILLed mid-job → the job completes on the other worker with one result; Redis down → /readyz
503, API 503 + Retry-After, /healthz 200, and every accepted job completes once Redis returns.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal

import httpx
import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.io.h5 import write_scene
from himo_lib.pipeline import undistort_scene
from himo_lib.sim import simulate
from services.devcluster import REDIS, Cluster, child_pid, descendants, until
from services.jobs.model import Fields

pytestmark = pytest.mark.slow
if REDIS is None:
    pytest.skip("redis-server not installed", allow_module_level=True)

#: a visibility timeout below the time limit: a SIGKILLed worker's tasks come back within seconds
#: (the stage leases keep a duplicate from running twice); production configs may not do this
ENV = {"HIMO_ALLOW_SHORT_VISIBILITY": "1", "HIMO_VISIBILITY_TIMEOUT_S": "6", "HIMO_RESTORE_INTERVAL_S": "1", "HIMO_ESTIMATOR": "rigid",
       "HIMO_TASK_TIME_LIMIT_S": "300"}


@pytest.fixture(autouse=True)
def _dump_logs_on_failure(request):
    """When a test fails, print the logs of every process (redis-server, API, workers) of every
    cluster it used: those still running and those it started."""
    before = len(Cluster.registry)
    failed = request.session.testsfailed
    yield
    if request.session.testsfailed > failed:
        for c in Cluster.registry:
            if not c.stopped or Cluster.registry.index(c) >= before:
                print(f"\n===== logs of the cluster in {c.tmp} =====\n{c.logs()}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("cluster"), env=ENV)
    c.redis.start()
    c.start_api()
    c.start_worker("a")
    c.start_worker("b")
    try:
        c.ready(2)
        yield c
    finally:
        c.stop()


def test_readyz_reports_redis_and_workers(cluster):
    r = httpx.get(cluster.url + "/readyz").json()
    assert r["mode"] == "celery" and r["checks"]["store"]["ok"] and r["checks"]["estimator"]["ok"]
    assert r["checks"]["workers"]["detail"] == {"himo.cpu": 2, "himo.flow": 2}


def test_undistort_through_celery_equals_library(cluster):
    scene = simulate("av2", frames=3, seed=11, column_scale=0.3)
    body = wire.encode_scene(scene, wire.HDF5)
    r = httpx.post(cluster.url + "/v1/undistort", params={"wait": 120}, content=body,
                   headers={"content-type": wire.HDF5}, timeout=150)
    assert r.status_code == 200, r.text
    arrays, meta = wire.decode_result(r.content, wire.HDF5)
    lib = undistort_scene(scene, "rigid")
    for fr in lib.frames:
        np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)
    assert meta["report"]["after"]["reference"]["Total"]["cde"] is not None
    # the result is stored as arrays (the input is not copied into the store) and written as HDF5
    # with the input at download: the input is kept as long as the result, a later download equals
    rc = cluster.redis.client()
    assert rc.ttl(f"himo:blob:{hashlib.sha256(body).hexdigest()}") > 3600
    # ... and stored compactly: no lidar_undistorted (recomputed from the input, equal above), LZ4
    rec = json.loads(rc.hget(f"himo:job:{r.headers['x-himo-job-id']}", Fields.result(0)))
    assert rec["stored"] == wire.STORED_RESULT
    assert rc.strlen(f"himo:blob:{rec['key']}") < len(body) / 4
    again = httpx.get(f"{cluster.url}/v1/jobs/{r.headers['x-himo-job-id']}/result", timeout=60)
    assert again.status_code == 200 and again.headers["content-type"] == wire.HDF5
    later, _ = wire.decode_result(again.content, wire.HDF5)
    assert sorted(later) == sorted(arrays)
    for k in arrays:
        np.testing.assert_array_equal(later[k]["comp_dis"], arrays[k]["comp_dis"])
    m = httpx.get(cluster.url + "/metrics").text
    assert 'himo_frames_processed_total{stage="flow"}' in m and 'himo_workers_ready{queue="himo.flow"} 2.0' in m


def test_real_av2_log_through_celery_equals_library(cluster):
    """The real Argoverse 2 sweeps (two LiDARs, per-point offsets, annotated flow) as an HDF5
    upload through Redis + 2 Celery workers: the library's result, scored."""
    from himo_lib.io.av2 import read_av2_log
    from tests.lib.test_av2 import _need_data

    scene = read_av2_log(_need_data())
    body = wire.encode_scene(scene, wire.HDF5)
    r = httpx.post(cluster.url + "/v1/undistort", params={"wait": 300}, content=body,
                   headers={"content-type": wire.HDF5}, timeout=330)
    assert r.status_code == 200, r.text
    arrays, meta = wire.decode_result(r.content, wire.HDF5)
    lib = undistort_scene(wire.decode_scene(body, wire.HDF5), "rigid")  # the scene as the file holds it
    for fr in lib.frames:
        np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)
        # recomputed at download from the real file's points (the stored result omits it)
        np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
    after = meta["report"]["after"]["reference"]["Total"]["cde"]
    before = meta["report"]["before"]["reference"]["Total"]["cde"]
    assert after < 0.5 * before, (after, before)


def test_batch_job_of_several_scenes(cluster):
    scenes = [simulate("av2", frames=2, seed=20 + k, column_scale=0.15) for k in range(3)]
    batch = cluster.tmp / "data" / "batch"
    batch.mkdir()
    for k, s in enumerate(scenes):
        write_scene(s, batch / f"log{k}.h5")
    r = httpx.post(cluster.url + "/v1/jobs", json={"source": str(batch)}, headers={"idempotency-key": "batch-1"})
    assert r.status_code == 202, r.text
    again = httpx.post(cluster.url + "/v1/jobs", json={"source": str(batch)}, headers={"idempotency-key": "batch-1"})
    assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
    j = cluster.wait_job(r.json()["id"], timeout=180)
    assert j["state"] == "succeeded", j
    assert j["progress"]["items_done"] == 3 and j["progress"]["frames_done"] == 6
    for k, s in enumerate(scenes):
        res = httpx.get(f"{cluster.url}/v1/jobs/{j['id']}/result", params={"item": k})
        arrays, _ = wire.decode_result(res.content, wire.HDF5)
        for fr in undistort_scene(s, "rigid").frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)


def test_worker_sigkill_mid_job_completes_on_the_other_worker_once(cluster):
    # ~100k points/frame: after the first frame, 9 more (2-3 s on two fast cores here; 5 frames left
    # too little time for the kill once the flow got faster) while the worker is found and killed
    scene = simulate("av2", frames=10, seed=31)
    r = httpx.post(cluster.url + "/v1/jobs", content=wire.encode_scene(scene, wire.ARRAYS),
                   headers={"content-type": wire.ARRAYS}, timeout=30)
    jid = r.json()["id"]
    job = until(lambda: (lambda j: j if j["stage"] == "flow" and j["progress"]["frames_done"] >= 1 else None)(
        httpx.get(f"{cluster.url}/v1/jobs/{jid}").json()), 120, "flow stage running", every=0.1)
    victim = job["worker"]
    name = next(n for n, p in cluster.workers.items()
                if any(victim.endswith(f":{d}") for d in descendants(p.pid)))
    cluster.kill_worker(name)
    survivor = next(iter(cluster.workers))
    j = cluster.wait_job(jid, timeout=240)
    assert j["state"] == "succeeded", (j, cluster.logs())
    assert j["items"][0]["attempts"]["flow"] == 2  # redelivered exactly once
    assert j["progress"]["items_done"] == 1  # one result, counted once
    assert j["worker"] != victim
    arrays, _ = wire.decode_result(httpx.get(f"{cluster.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
    for fr in undistort_scene(scene, "rigid").frames:
        np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
    cluster.start_worker(name)  # back to two workers for the next test
    cluster.ready(2)
    assert survivor in cluster.workers


def test_python_client_and_himo_submit(cluster, tmp_path):
    """The shipped client and `himo submit` against the real server: same file as `himo undistort`."""
    import subprocess

    from himo_lib.io.h5 import read_result_arrays
    from services.client import HimoAPIError, HimoClient
    from services.devcluster import HIMO

    scene = simulate("av2", frames=2, seed=50, column_scale=0.2)
    src = tmp_path / "s.h5"
    write_scene(scene, src)
    lib = undistort_scene(scene, "rigid")
    out = tmp_path / "r.h5"
    p = subprocess.run([HIMO, "submit", str(src), "--url", cluster.url, "-o", str(out)], capture_output=True,
                       text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    assert "CDE" in p.stdout
    got = read_result_arrays(out, "lidar_undistorted")
    for fr in lib.frames:
        np.testing.assert_array_equal(got[fr.key], fr.points_undistorted)
    with HimoClient(cluster.url) as c:
        assert c.ready()[0]
        job = c.submit(scene, estimator="rigid", idempotency_key="client-1")
        assert c.submit(scene, estimator="rigid", idempotency_key="client-1")["id"] == job["id"]
        assert c.wait(job["id"])["state"] == "succeeded"
        arrays, _ = wire.decode_result(c.result(job["id"]), wire.ARRAYS)
        np.testing.assert_array_equal(arrays[lib.frames[0].key]["comp_dis"], lib.frames[0].comp_dis)
        with pytest.raises(HimoAPIError) as err:
            c.undistort(scene, estimator="magic")
        assert err.value.status == 422 and err.value.problem["field"] == "estimator"
    p = subprocess.run([HIMO, "submit", str(src), "--url", cluster.url, "--estimator", "magic"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "estimator" in p.stderr and "Traceback" not in p.stderr


def test_redis_down_503_and_nothing_accepted_is_lost(cluster):
    """service-notes test 11: Redis dies with one job mid-stage and others queued; once it is
    back every accepted job completes, once (also when it dies during an AOF rewrite)."""
    scenes = [simulate("av2", frames=4, seed=45, column_scale=0.8)]  # the one mid-flow
    scenes += [simulate("av2", frames=3, seed=40 + k, column_scale=0.4) for k in range(3)]
    ids = []
    for s in scenes:
        r = httpx.post(cluster.url + "/v1/jobs", content=wire.encode_scene(s, wire.ARRAYS),
                       headers={"content-type": wire.ARRAYS}, timeout=30)
        assert r.status_code == 202
        ids.append(r.json()["id"])
        if len(ids) == 1:
            until(lambda: (lambda j: j["stage"] == "flow" and j["progress"]["frames_done"] >= 1)(
                httpx.get(f"{cluster.url}/v1/jobs/{ids[0]}").json()), 120, "first job mid-flow", every=0.1)
    # killed during an AOF rewrite: the rewrite child holds the clients' sockets until it exits, so
    # the workers see the connection drop only once the new Redis answers. Their consumers used to
    # reconnect their remote-control read to it and wait there for ever (taking no task again)
    assert "rewriting" in cluster.redis.cli("bgrewriteaof")
    cluster.redis.kill()  # appendfsync always: everything acknowledged is on disk
    r = until(lambda: (lambda r: r if r.status_code == 503 else None)(httpx.get(cluster.url + "/readyz", timeout=10)),
              5, "readyz to fail")  # readiness is cached for 1 s
    assert r.headers["retry-after"]
    assert httpx.get(cluster.url + "/healthz").status_code == 200
    r = httpx.post(cluster.url + "/v1/undistort", content=wire.encode_scene(scenes[0], wire.ARRAYS),
                   headers={"content-type": wire.ARRAYS}, timeout=30)
    assert r.status_code == 503 and r.headers["retry-after"], r.text
    assert httpx.get(f"{cluster.url}/v1/jobs/{ids[0]}").status_code == 503
    cluster.redis.start()
    until(lambda: httpx.get(cluster.url + "/readyz").status_code == 200, 60, "ready again", every=0.5)
    for jid, s in zip(ids, scenes):
        j = cluster.wait_job(jid, timeout=240)
        assert j["state"] == "succeeded", j
        assert j["progress"]["items_done"] == 1
        arrays, _ = wire.decode_result(httpx.get(f"{cluster.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
        for fr in undistort_scene(s, "rigid").frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)



def test_a_worker_whose_consumer_takes_no_tasks_restarts_itself(tmp_path):
    """service-notes §5.1: a worker whose consumer stops consuming still looks alive (celery#8030).
    The Celery process is frozen (SIGSTOP) while its pool child runs a job, and a second job is
    queued; the child finishes the first, then sees the second waiting while it idles: the worker
    is killed and started again by its supervisor, and both jobs complete, equal to the library.

    (Frozen while the child runs a task, because only then has the consumer no BRPOP pending: a
    consumer frozen idle has one, and Redis hands the next task to that frozen socket.)"""
    c = Cluster(tmp_path, env={**ENV, "HIMO_CONSUMER_STALL_S": "5"})
    c.redis.start()
    c.start_api()
    sup = c.start_worker("frozen")
    frozen = -1
    try:
        c.ready(1)
        scenes = [simulate("av2", frames=3, seed=71, column_scale=0.5), simulate("av2", frames=2, seed=72, column_scale=0.1)]
        post = lambda s: httpx.post(c.url + "/v1/jobs", content=wire.encode_scene(s, wire.ARRAYS),  # noqa: E731
                                    headers={"content-type": wire.ARRAYS}, timeout=30)
        first = post(scenes[0]).json()["id"]
        until(lambda: httpx.get(f"{c.url}/v1/jobs/{first}").json()["stage"] == "flow", 120, "first job running",
              every=0.05)
        frozen = child_pid(sup.pid)  # himo worker (supervisor) → the Celery worker process
        assert frozen > 0
        os.kill(frozen, signal.SIGSTOP)
        r = post(scenes[1])
        assert r.status_code == 202, r.text
        for jid, scene in ((first, scenes[0]), (r.json()["id"], scenes[1])):
            j = c.wait_job(jid, timeout=240)
            assert j["state"] == "succeeded", j
            arrays, _ = wire.decode_result(httpx.get(f"{c.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
            for fr in undistort_scene(scene, "rigid").frames:
                np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        log = (tmp_path / "worker-frozen.log").read_text()
        assert "takes no tasks: tasks waiting (himo.cpu: 1)" in log, log[-3000:]
        assert child_pid(sup.pid) not in (frozen, -1)  # a fresh Celery process under the same supervisor
    finally:
        try:
            os.kill(frozen, signal.SIGCONT)
        except (ProcessLookupError, OSError):
            pass
        c.stop()


def _reconciled(url: str) -> float:
    m = [ln for ln in httpx.get(url + "/metrics", timeout=10).text.splitlines()
         if ln.startswith('himo_reconciled_total{stage="ground"}')]
    return float(m[0].split()[-1]) if m else 0.0


def test_an_accepted_item_whose_task_was_lost_is_sent_again(tmp_path):
    """No accepted job is lost, also when its task is: kombu pops a task before it records it as
    unacknowledged, and a worker that dies in between takes it along (here: the task is popped
    off the queue by hand, with no worker running). The API's reconciler finds an active item
    that no queued or unacknowledged task names and no stage runs, twice, and sends it again;
    a job whose task merely waits in the queue is never re-sent. Both complete once."""
    c = Cluster(tmp_path, env={**ENV, "HIMO_RECONCILE_INTERVAL_S": "1"})
    c.redis.start()
    c.start_api()
    try:
        scenes = [simulate("av2", frames=2, seed=81 + k, column_scale=0.1) for k in range(2)]
        ids = []
        for s in scenes:
            r = httpx.post(c.url + "/v1/jobs", content=wire.encode_scene(s, wire.ARRAYS),
                           headers={"content-type": wire.ARRAYS}, timeout=30)
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        red = c.redis.client()
        assert red.llen("himo.cpu") == 2
        red.rpop("himo.cpu")  # the first job's task (LPUSH in, BRPOP out): gone, as with a dead consumer
        until(lambda: _reconciled(c.url) >= 1, 120, "the lost task sent again", every=0.3)
        assert "sending it again" in (tmp_path / "api.log").read_text()
        c.start_worker("late")
        c.ready(1)
        for jid, s in zip(ids, scenes):
            j = c.wait_job(jid, timeout=240)
            assert j["state"] == "succeeded", j
            assert j["items"][0]["attempts"]["ground"] == 1, j  # the lost task never ran, the re-sent one once
            arrays, _ = wire.decode_result(httpx.get(f"{c.url}/v1/jobs/{jid}/result").content, wire.ARRAYS)
            for fr in undistort_scene(s, "rigid").frames:
                np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        assert _reconciled(c.url) == 1  # the job whose task waited in the queue was not re-sent
    finally:
        c.stop()


def test_time_limit_fails_the_job_and_the_worker_keeps_consuming(tmp_path):
    """service-notes test 15: past the soft limit the job fails `timeout`; the worker goes on."""
    c = Cluster(tmp_path, env={**ENV, "HIMO_TASK_TIME_LIMIT_S": "3"})  # soft limit 2 s
    c.redis.start()
    c.start_api()
    c.start_worker("slow")
    try:
        c.ready(1)
        # a job far past the limit by construction, not by this machine's speed (a faster flow
        # once finished 6 default frames inside 2 s): 8 frames of 285k points, every cluster
        # voting with up to 3,000 of its points against up to 20,000 region points (defaults: 48
        # and 1,000): ~1.2 s a frame on two fast cores here, ~10 s in all against the 2 s limit
        big = simulate("av2", frames=8, seed=60, column_scale=3.0)
        heavy = ["max_cluster_points=3000", "vote_samples=3000", "vote_region_points=20000"]
        r = httpx.post(c.url + "/v1/jobs", content=wire.encode_scene(big, wire.ARRAYS), params={"option": heavy},
                       headers={"content-type": wire.ARRAYS}, timeout=30)
        assert r.status_code == 202, r.text
        j = c.wait_job(r.json()["id"], timeout=120)
        assert j["state"] == "failed" and j["error"]["code"] == "timeout", j
        assert "time limit" in j["error"]["problem"]
        # the worker goes on: a job far inside the limit on any machine load (`none` flow)
        small = simulate("av2", frames=2, seed=61, column_scale=0.05)
        r = httpx.post(c.url + "/v1/undistort", params={"wait": 60, "estimator": "none"},
                       content=wire.encode_scene(small, wire.ARRAYS),
                       headers={"content-type": wire.ARRAYS}, timeout=90)
        assert r.status_code == 200, r.text
    finally:
        c.stop()


def test_workers_run_with_the_tuned_allocator(cluster):
    """``himo worker`` tunes glibc's allocator before it starts Celery (services.malloc): the Celery
    process and its pool children carry the settings (glibc reads them at start)."""
    from services import malloc

    if malloc._glibc() is None:
        pytest.skip("glibc only (mallopt)")
    want = {var: str(v) for _p, var, v in malloc.SETTINGS}
    for name, proc in cluster.workers.items():
        kids = descendants(proc.pid)
        assert kids, f"worker {name} has no Celery process"
        for pid in kids:
            with open(f"/proc/{pid}/environ", "rb") as f:
                env = dict(kv.split(b"=", 1) for kv in f.read().split(b"\0") if b"=" in kv)
            got = {k: env.get(k.encode(), b"").decode() for k in want}
            assert got == want, (name, pid, got)
