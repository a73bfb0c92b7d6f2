"""Autolabel jobs through the service, for real: `himo serve` in embedded mode (no Redis), and our
own redis-server + `run_worker`-supervised Celery workers + `himo serve` (services/devcluster.py).

Shows: ``POST /v1/jobs?task=autolabel`` (upload) and ``{"source": ..., "task": "autolabel"}`` (batch)
give the labelled HDF5 whose dufo / cluster / dufocluster / nnd / label datasets equal, byte for
byte, what ``himo autolabel SCENE -o OUT.h5`` writes for the same scene (DUFOMap's labels are not
deterministic yet: a difference of that kind xfails, naming it, see :func:`same_labels`); the job
view reports per-frame progress and the labelling's timings; the per-stage Prometheus metrics
cover the stage; a worker SIGKILLed while the autolabel stage runs → the job completes on the
other worker, once; cancelling stops it; bad input (one frame, NaN, no pose, unknown preset or
label function, a batch source outside the data roots, an undistort parameter) is a 4xx
problem+json naming the field; a dedicated autolabel worker with its own time limit, and 503
while no worker consumes the queue.
"""

from __future__ import annotations

import io
import subprocess
import time
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.io.h5 import write_scene
from himo_lib.sim import simulate
from services.devcluster import HIMO, REDIS, Cluster, descendants, until

pytestmark = pytest.mark.slow

LABELS = ("dufo", "cluster", "dufocluster", "nnd", "label")
FINAL = ("succeeded", "failed", "cancelled")
#: a visibility timeout below the time limit: a SIGKILLed worker's tasks come back within seconds
#: (the stage leases keep a duplicate from running twice); production configs may not do this
ENV = {"HIMO_ALLOW_SHORT_VISIBILITY": "1", "HIMO_VISIBILITY_TIMEOUT_S": "6", "HIMO_RESTORE_INTERVAL_S": "1", "HIMO_ESTIMATOR": "rigid",
       "HIMO_TASK_TIME_LIMIT_S": "600"}
PROBLEM = "application/problem+json"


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


# ------------------------------------------------------------------------------ reference

def reference_labels(src: Path, out: Path, preset: str = "av2") -> tuple[Path, float]:
    """The labelled file of ``src`` as a user makes it: ``himo autolabel`` in a subprocess.
    Returns the file and the wall time."""
    t0 = time.perf_counter()
    p = subprocess.run([HIMO, "autolabel", str(src), "-o", str(out), "--preset", preset], capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stdout + p.stderr
    return out, time.perf_counter() - t0


def label_datasets(h5) -> dict[tuple[str, str], tuple[str, tuple, bytes]]:
    """(frame, dataset) -> (dtype, shape, raw bytes) of every label dataset of a labelled file."""
    out = {}
    with h5py.File(io.BytesIO(h5) if isinstance(h5, (bytes, bytearray)) else h5, "r") as f:
        for key, grp in f.items():
            if not isinstance(grp, h5py.Group):
                continue
            for name in LABELS:
                if name in grp:
                    a = np.ascontiguousarray(grp[name][()])
                    out[(key, name)] = (a.dtype.str, a.shape, a.tobytes())
    return out


def _differences(g: dict, r: dict) -> dict:
    """(frame, dataset) -> number of points whose label differs."""
    return {k: int(np.count_nonzero(np.frombuffer(g[k][2], g[k][0]) != np.frombuffer(r[k][2], r[k][0])))
            for k in r if k in g and g[k][:2] == r[k][:2] and g[k][2] != r[k][2]}


#: datasets computed from DUFOMap's output (``label``: seflowpp_auto weighs the DUFO ratio); the
#: others (HDBSCAN on the non-ground points, KD-tree NND) do not depend on it
DUFO_DERIVED = {"dufo", "dufocluster", "label"}


def same_labels(got: bytes, ref: Path, src: Path) -> str | None:
    """Check every label dataset of ``got`` against the reference's: dtype, shape and bytes.

    Returns None when all are byte-identical. The library's DUFOMap labels are not deterministic
    (measured: repeated runs on one scene differ in a few ``dufo`` points, e.g. 2-16 of 29 000, in
    roughly 1 of 10 runs with dufomap's default thread count, and ``dufocluster`` / ``label``
    follow), so a difference is classified: ``cluster`` or ``nnd`` (they do not depend on DUFOMap)
    differing, or ``dufo`` differing in more than 0.1 % of a frame's points, is a failure; a
    smaller ``dufo`` difference returns a note, and the test xfails naming it (:func:`settle`).
    Once the library is deterministic, every comparison is strict."""
    g, r = label_datasets(got), label_datasets(ref)
    assert r, "the reference file has no label datasets"
    assert {k[1] for k in r} == set(LABELS), sorted(r)
    assert set(g) == set(r), (sorted(set(r) - set(g)), sorted(set(g) - set(r)))
    for k in r:
        assert g[k][:2] == r[k][:2], (k, g[k][:2], r[k][:2])
    diff = _differences(g, r)
    if not diff:
        return None
    msg = f"labels differ from the reference ({src.name}; points per frame/dataset): {diff}"
    hard = {k: n for k, n in diff.items() if k[1] not in DUFO_DERIVED}
    assert not hard, f"{msg}; datasets that do not depend on DUFOMap differ: {hard}"
    big = {k: n for k, n in diff.items() if k[1] == "dufo" and n > max(20, 0.001 * r[k][1][0])}
    assert not big, f"{msg}; more dufo points than DUFOMap's nondeterminism explains: {big}"
    return f"{msg} (cluster and nnd byte-identical)"


def settle(notes: list) -> None:
    """At the end of a test (every other check has passed by then): xfail, naming the
    differences, when a label comparison met the library's nondeterminism."""
    notes = [n for n in notes if n]
    if notes:
        pytest.xfail("himo_lib.autolabel is not deterministic (DUFOMap): byte equality with the CLI "
                     "cannot be asserted: " + " | ".join(notes))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The brief's scene (3 frames, AV2 rig) as HDF5, and its reference labels."""
    d = tmp_path_factory.mktemp("small")
    scene = simulate(rig="av2", frames=3, seed=0, column_scale=0.3)
    src = write_scene(scene, d / "scene.h5")
    ref, dt = reference_labels(src, d / "ref.h5")
    print(f"himo autolabel of the 3-frame scene: {dt:.2f} s")
    return {"scene": scene, "src": src, "bytes": src.read_bytes(), "ref": ref, "ref_s": dt}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A cheaper scene (2 frames) for the batch forms, and its reference labels."""
    d = tmp_path_factory.mktemp("tiny")
    src = write_scene(simulate(rig="av2", frames=2, seed=5, column_scale=0.1), d / "tiny.h5")
    ref, _ = reference_labels(src, d / "ref.h5")
    return {"src": src, "bytes": src.read_bytes(), "ref": ref}


@pytest.fixture(scope="module")
def slow(tmp_path_factory):
    """A scene whose auto-labelling surely outlasts a 3 s limit on any machine: 4 full-density
    frames (~100k points each; 8–10 s of labelling per frame here, docs/RESULTS.md), i.e. more than
    10× the limit. (The 2-frame `tiny` scene labels in under 2 s on a quiet machine.)"""
    d = tmp_path_factory.mktemp("slow")
    return write_scene(simulate(rig="av2", frames=4, seed=1), d / "slow.h5").read_bytes()


# ------------------------------------------------------------------------------ helpers

def _job(url: str, jid: str) -> dict:
    return httpx.get(f"{url}/v1/jobs/{jid}", timeout=30).json()


def _wait_job(url: str, jid: str, timeout: float = 600) -> dict:
    return until(lambda: (lambda j: j if j["state"] in FINAL else None)(_job(url, jid)), timeout, f"job {jid}",
                 every=0.2)


def _submit(url: str, body: bytes, enc: str = wire.HDF5, **params) -> httpx.Response:
    return httpx.post(f"{url}/v1/jobs", params={"task": "autolabel", **params}, content=body,
                      headers={"content-type": enc}, timeout=120)


def _check_view(j: dict, frames: int) -> None:
    """The job view of a finished autolabel job: task, per-frame progress, the stage's timings."""
    assert j["task"] == "autolabel" and j["state"] == "succeeded", j
    assert j["progress"]["frames_done"] == j["progress"]["frames_total"] == frames * len(j["items"]), j["progress"]
    for it in j["items"]:
        assert it["timings_s"]["autolabel"] > 0 and it["attempts"] == {"autolabel": 1}, it
        al = it["autolabel"]
        assert al["preset"] == "av2"
        assert len(al["timings_s"]["per_frame"]) == frames and al["per_frame_mean_s"] > 0, al
        assert al["timings_s"]["total"] > 0, al


def _metrics_with(url: str, line: str) -> str:
    """/metrics once it shows ``line``: a stage's duration is recorded just after the job is final."""
    return until(lambda: (lambda m: m if line in m else None)(httpx.get(url + "/metrics", timeout=30).text), 60,
                 f"/metrics to show {line}", every=0.1)


def _result(url: str, jid: str, item=None) -> httpx.Response:
    r = httpx.get(f"{url}/v1/jobs/{jid}/result", params={} if item is None else {"item": item}, timeout=120)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == wire.HDF5
    assert r.headers["content-disposition"].startswith("attachment; filename=")
    assert ".autolabel.h5" in r.headers["content-disposition"]
    assert r.content[:4] == b"\x89HDF"
    return r


# ------------------------------------------------------------------------------ embedded

@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("embedded"), env={"HIMO_ESTIMATOR": "rigid"}, embedded=True)
    try:
        c.start_api()
        c.ready(0)
        yield c
    finally:
        c.stop()


def test_embedded_autolabel_equals_the_cli(embedded, small):
    url = embedded.url
    t0 = time.perf_counter()
    r = httpx.post(f"{url}/v1/jobs", params={"task": "autolabel", "preset": "av2", "name": "sim0"},
                   content=small["bytes"], headers={"content-type": wire.HDF5, "idempotency-key": "al-1"}, timeout=120)
    assert r.status_code == 202, r.text
    assert r.json()["task"] == "autolabel" and r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
    jid = r.json()["id"]
    j = _wait_job(url, jid)
    wall = time.perf_counter() - t0
    _check_view(j, 3)
    res = _result(url, jid)
    assert 'filename="sim0.autolabel.h5"' in res.headers["content-disposition"]
    assert res.headers["x-himo-task"] == "autolabel" and res.headers["x-himo-autolabel-preset"] == "av2"
    notes = [same_labels(res.content, small["ref"], small["src"])]
    print(f"embedded autolabel job: {wall:.2f} s wall, stage {j['items'][0]['timings_s']['autolabel']:.2f} s; "
          f"himo autolabel {small['ref_s']:.2f} s")
    # idempotency: the same key and request → the same job; the same key, another preset → 409
    again = httpx.post(f"{url}/v1/jobs", params={"task": "autolabel", "preset": "av2", "name": "sim0"},
                       content=small["bytes"], headers={"content-type": wire.HDF5, "idempotency-key": "al-1"})
    assert again.status_code == 200 and again.json()["id"] == jid
    other = httpx.post(f"{url}/v1/jobs", params={"task": "autolabel", "preset": "highway", "name": "sim0"},
                       content=small["bytes"], headers={"content-type": wire.HDF5, "idempotency-key": "al-1"})
    assert other.status_code == 409 and other.json()["field"] == "Idempotency-Key"
    # the same upload as an undistort job (the default task) is still the undistort result
    und = httpx.post(f"{url}/v1/jobs", content=small["bytes"], headers={"content-type": wire.HDF5})
    assert und.status_code == 202 and und.json()["task"] == "undistort"
    u = _wait_job(url, und.json()["id"])
    assert u["state"] == "succeeded" and u["items"][0]["attempts"] == dict.fromkeys(("ground", "flow", "compensate", "metrics"), 1)
    ures = httpx.get(f"{url}/v1/jobs/{u['id']}/result")
    assert ures.headers["x-himo-estimator"] == "rigid" and ".result.h5" in ures.headers["content-disposition"]
    m = _metrics_with(url, 'himo_stage_duration_seconds_count{stage="autolabel"} 1.0')
    assert 'himo_frames_processed_total{stage="autolabel"} 3.0' in m
    settle(notes)


def test_embedded_batch_source_serves_each_item(embedded, tiny):
    """A directory of scenes under the data roots: one labelled file per item (?item=i)."""
    batch = embedded.tmp / "data" / "al-batch"
    batch.mkdir()
    (batch / "a.h5").write_bytes(tiny["bytes"])
    (batch / "b.h5").write_bytes(tiny["bytes"])
    r = httpx.post(f"{embedded.url}/v1/jobs", json={"source": str(batch), "task": "autolabel", "preset": "av2"})
    assert r.status_code == 202, r.text
    j = _wait_job(embedded.url, r.json()["id"])
    assert j["state"] == "succeeded" and j["progress"]["items_done"] == 2, j
    _check_view(j, 2)
    missing = httpx.get(f"{embedded.url}/v1/jobs/{j['id']}/result")
    assert missing.status_code == 422 and missing.json()["field"] == "item"
    notes = []
    for k, name in enumerate(("a", "b")):
        res = _result(embedded.url, j["id"], item=k)
        assert f'filename="{name}.autolabel.h5"' in res.headers["content-disposition"]
        notes.append(same_labels(res.content, tiny["ref"], tiny["src"]))
    settle(notes)


def test_embedded_cancel_stops_the_labelling(embedded, tiny):
    """DELETE while the stage runs: the job is cancelled and stays so, with no result and no stage
    time recorded; the job threads go on with the next job."""
    url = embedded.url
    r = _submit(url, tiny["bytes"], preset="av2", name="cancel-me")
    jid = r.json()["id"]
    until(lambda: _job(url, jid)["stage"] == "autolabel", 120, "the autolabel stage running", every=0.05)
    c = httpx.delete(f"{url}/v1/jobs/{jid}")
    assert c.status_code == 200 and c.json()["state"] == "cancelled", c.text
    res = httpx.get(f"{url}/v1/jobs/{jid}/result")
    assert res.status_code == 409 and res.json()["code"] == "cancelled"
    nxt = _submit(url, tiny["bytes"], preset="av2", name="after-cancel")
    assert _wait_job(url, nxt.json()["id"])["state"] == "succeeded"
    j = _job(url, jid)
    assert j["state"] == "cancelled" and "autolabel" not in j["items"][0]["timings_s"], j
    assert j["items"][0]["result_url"] is None


def _problem(r: httpx.Response, status: int, field: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["field"] == field and body["detail"], body
    return body


def test_bad_inputs_are_4xx_naming_the_field(embedded, small, tiny):
    url = embedded.url
    one = simulate(rig="av2", frames=1, seed=1, column_scale=0.05)
    p = _problem(_submit(url, wire.encode_scene(one, wire.HDF5), preset="av2"), 422, "frames")
    assert "autolabel" in p["detail"] and p["fix"]
    _problem(_submit(url, small["bytes"], preset="nuscenes"), 422, "preset")
    _problem(_submit(url, small["bytes"], label_fn="magic"), 422, "label_fn")
    _problem(_submit(url, small["bytes"], estimator="rigid"), 422, "estimator")
    _problem(_submit(url, small["bytes"], task="relabel"), 422, "task")
    _problem(httpx.post(f"{url}/v1/jobs", params={"preset": "av2"}, content=small["bytes"],
                        headers={"content-type": wire.HDF5}), 422, "preset")  # undistort + preset
    # NaN coordinates, a frame without its pose: the decoder's own field names
    bad = simulate(rig="av2", frames=2, seed=2, column_scale=0.05)
    pts = bad.frames[0].points.copy()
    pts[3, 1] = np.nan
    nan_scene = bad.__class__(frames=(bad.frames[0].with_(points=pts), bad.frames[1]),
                              sensor_period_s=bad.sensor_period_s, scene_id="nan")
    r = _submit(url, wire.encode_scene(nan_scene, wire.ARRAYS), wire.ARRAYS)
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM), r.text
    assert "lidar" in (r.json()["field"] or ""), r.json()
    buf = io.BytesIO(wire.encode_scene(bad, wire.HDF5))
    with h5py.File(buf, "r+") as f:
        del f[bad.frames[1].key]["pose"]
    r = _submit(url, buf.getvalue(), preset="av2")
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM), r.text
    assert "pose" in (r.json()["field"] or "") + r.json()["detail"], r.json()
    # the batch form: unknown preset, a path outside the data roots, an undistort-only field
    data = embedded.tmp / "data"
    (data / "one.h5").write_bytes(wire.encode_scene(one, wire.HDF5))
    (data / "ok.h5").write_bytes(small["bytes"])
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(data / "ok.h5"), "task": "autolabel",
                                                 "preset": "nope"}), 422, "preset")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(small["src"]), "task": "autolabel"}), 403, "source")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": "/etc/passwd", "task": "autolabel"}), 403, "source")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(data / "ok.h5"), "task": "autolabel",
                                                 "response_encoding": wire.JSON}), 422, "response_encoding")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(data / "ok.h5"), "task": "autolabel",
                                                 "eval_preset": "av2"}), 422, "eval_preset")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(data / "ok.h5"), "task": 3}), 422, "task")
    _problem(httpx.post(f"{url}/v1/jobs", json={"source": str(data / "ok.h5"), "task": ""}), 422, "task")
    # a one-frame scene named by path is only read by the job: it fails naming the field, the
    # result is a 422 problem with it
    r = httpx.post(f"{url}/v1/jobs", json={"source": str(data / "one.h5"), "task": "autolabel", "preset": "av2"})
    assert r.status_code == 202, r.text
    j = _wait_job(url, r.json()["id"])
    assert j["state"] == "failed" and j["error"]["code"] == "invalid_input" and j["error"]["field"], j
    _problem(httpx.get(f"{url}/v1/jobs/{j['id']}/result"), 422, j["error"]["field"])
    # nothing above was a server error, and the server still labels
    assert "Traceback" not in (embedded.tmp / "api.log").read_text()
    ok = _submit(url, tiny["bytes"], preset="av2", name="after-bad")
    assert _wait_job(url, ok.json()["id"])["state"] == "succeeded"


# ------------------------------------------------------------------------------ Redis + Celery

@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if REDIS is None:
        pytest.skip("redis-server not installed")
    c = Cluster(tmp_path_factory.mktemp("al-cluster"), env=ENV)
    c.redis.start()
    c.start_api()
    c.start_worker("a")
    c.start_worker("b")
    try:
        _ready(c, 2)
        yield c
    finally:
        c.stop()


def _ready(c: Cluster, n: int) -> None:
    c.ready(n)
    until(lambda: httpx.get(c.url + "/readyz", timeout=15).json()["checks"]["autolabel"]["ok"], 180,
          "a worker consuming himo.autolabel", every=0.3)


def test_celery_autolabel_equals_the_cli(cluster, small, tiny):
    rz = httpx.get(cluster.url + "/readyz").json()
    assert rz["checks"]["workers"]["detail"] == {"himo.cpu": 2, "himo.flow": 2}
    assert rz["checks"]["autolabel"]["detail"].startswith("2 workers")
    t0 = time.perf_counter()
    r = _submit(cluster.url, small["bytes"], preset="av2", name="sim0")
    assert r.status_code == 202, r.text
    j = _wait_job(cluster.url, r.json()["id"])
    wall = time.perf_counter() - t0
    _check_view(j, 3)
    notes = [same_labels(_result(cluster.url, j["id"]).content, small["ref"], small["src"])]
    print(f"Celery autolabel job: {wall:.2f} s wall (submit → succeeded), stage "
          f"{j['items'][0]['timings_s']['autolabel']:.2f} s; himo autolabel {small['ref_s']:.2f} s")
    m = _metrics_with(cluster.url, 'himo_stage_duration_seconds_count{stage="autolabel"} 1.0')
    assert 'himo_frames_processed_total{stage="autolabel"} 3.0' in m
    assert 'himo_queue_depth{queue="himo.autolabel"} 0.0' in m
    assert 'himo_workers_ready{queue="himo.autolabel"} 2.0' in m
    # the batch form through the workers: each item its own labelled file
    batch = cluster.tmp / "data" / "al-batch"
    batch.mkdir()
    for name in ("x", "y"):
        (batch / f"{name}.h5").write_bytes(tiny["bytes"])
    r = httpx.post(cluster.url + "/v1/jobs", json={"source": str(batch), "task": "autolabel", "preset": "av2"})
    assert r.status_code == 202, r.text
    jb = _wait_job(cluster.url, r.json()["id"])
    _check_view(jb, 2)
    assert {it["autolabel"]["preset"] for it in jb["items"]} == {"av2"}
    for k in range(2):
        notes.append(same_labels(_result(cluster.url, jb["id"], item=k).content, tiny["ref"], tiny["src"]))
    settle(notes)


def test_worker_sigkill_during_autolabel_completes_once(cluster, small):
    """The victim is the worker running the stage, killed (whole process group, as a machine loss)
    once the stage has labelled its first frame (per-frame progress); the other worker takes the
    stage over after the lease lapses, and the job completes once, with the same labels as the CLI.

    The brief's scene again, under another name (the name is part of the item's digest, so nothing
    is reused): after its first frame (DUFOMap of the whole window + that frame's clusters) two
    frames of clustering remain, seconds even on an idle machine, so the kill lands in the stage.
    """
    r = _submit(cluster.url, small["bytes"], preset="av2", name="kill")
    assert r.status_code == 202, r.text
    jid = r.json()["id"]
    job = until(lambda: (lambda j: j if j["stage"] == "autolabel" and j["state"] == "running"
                         and j["progress"]["frames_done"] >= 1 else None)(_job(cluster.url, jid)), 300,
                "the autolabel stage past its first frame", every=0.05)
    victim = job["worker"]
    name = next(n for n, p in cluster.workers.items() if any(victim.endswith(f":{d}") for d in descendants(p.pid)))
    cluster.kill_worker(name)
    after = _job(cluster.url, jid)
    assert after["state"] == "running" and after["progress"]["frames_done"] < 3, \
        ("the stage finished before the kill", after["progress"])
    j = _wait_job(cluster.url, jid, timeout=900)
    assert j["state"] == "succeeded", j
    it = j["items"][0]
    assert it["attempts"]["autolabel"] == 2, it  # redelivered exactly once
    assert j["progress"]["items_done"] == 1 and j["progress"]["frames_done"] == 3  # one result, counted once
    assert j["worker"] != victim
    notes = [same_labels(_result(cluster.url, jid).content, small["ref"], small["src"])]
    _metrics_with(cluster.url, 'himo_task_redeliveries_total{stage="autolabel"} 1.0')
    print(f"SIGKILL run: killed after frame {job['progress']['frames_done']}/3; the survivor's stage "
          f"{it['timings_s']['autolabel']:.2f} s; submit → succeeded {j['finished_at'] - j['created_at']:.1f} s")
    cluster.start_worker(name)  # back to two workers for any later test
    _ready(cluster, 2)
    settle(notes)


def _start_worker(c: Cluster, name: str, queues: str) -> None:
    """A supervised worker (what `himo worker --queues QUEUES` runs) that consumes ``queues`` only."""
    import sys

    log = open(c.tmp / f"worker-{name}.log", "a")
    c.workers[name] = subprocess.Popen(
        [sys.executable, "-m", "services.worker.celery_app", "--redis-url", c.redis.url, "-Q", queues, "-c", "1",
         "--name", f"{name}@test", "--log-level", "info"],
        env={**c.env(), "HIMO_WORKER_READY_FILE": str(c.tmp / f"ready-{name}")},
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def test_dedicated_autolabel_worker_its_time_limit_and_503_without_one(tmp_path, tiny, slow):
    """Workers of the undistort queues only: /readyz stays 200 (autolabel is reported, not
    required) and an autolabel job is refused with 503 + Retry-After rather than left waiting.
    Then a dedicated `--queues himo.autolabel` worker: autolabel jobs run there under their own
    time limit (HIMO_AUTOLABEL_TIME_LIMIT_S, here 3 s: soft 2 s) and fail `timeout` naming it,
    while undistortion keeps the general limit and succeeds."""
    if REDIS is None:
        pytest.skip("redis-server not installed")
    c = Cluster(tmp_path, env={**ENV, "HIMO_AUTOLABEL_TIME_LIMIT_S": "3"})
    c.redis.start()
    c.start_api()
    _start_worker(c, "u", "himo.cpu,himo.flow")
    try:
        c.ready(1)
        rz = httpx.get(c.url + "/readyz")
        assert rz.status_code == 200 and rz.json()["checks"]["autolabel"]["ok"] is False, rz.text
        r = _submit(c.url, tiny["bytes"], preset="av2")
        assert r.status_code == 503 and r.headers["retry-after"] and r.json()["code"] == "no_workers", r.text
        assert "himo.autolabel" in r.json()["detail"] and r.headers["content-type"].startswith(PROBLEM)
        _start_worker(c, "al", "himo.autolabel")
        until(lambda: httpx.get(c.url + "/readyz", timeout=15).json()["checks"]["autolabel"]["ok"], 180,
              "the autolabel worker", every=0.3)
        r = _submit(c.url, slow, preset="av2")
        assert r.status_code == 202, r.text
        und = httpx.post(c.url + "/v1/jobs", content=tiny["bytes"], headers={"content-type": wire.HDF5})
        j = _wait_job(c.url, r.json()["id"], timeout=300)
        assert j["state"] == "failed" and j["error"]["code"] == "timeout", j
        assert "(3 s)" in j["error"]["problem"], j["error"]
        assert j["worker"].endswith(tuple(f":{d}" for d in descendants(c.workers["al"].pid))), j["worker"]
        u = _wait_job(c.url, und.json()["id"], timeout=300)
        assert u["state"] == "succeeded", u
    finally:
        c.stop()
