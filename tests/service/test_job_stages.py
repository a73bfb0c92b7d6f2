"""The job engine's stages against the in-memory store, without HTTP or Celery: the result equals
the library's, progress/timing/attempt fields are written through the job model, a redelivered
stage is not run twice, cancellation stops the flow stage between frames, bad input fails the job
naming the field."""

from __future__ import annotations

import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.estimators import build_estimator
from himo_lib.pipeline import undistort_scene
from himo_lib.types import Scene
from services.config import Settings
from services.jobs import STAGES, ItemView, WorkerEnv, digest, new_job, run_item, run_stage
from services.store import MemoryStore
from tests.lib.test_estimators import rigid_object_scene


def _submit(store: MemoryStore, scene: Scene, estimator: str = "rigid") -> dict:
    body = wire.encode_scene(scene, wire.ARRAYS)
    key = digest(body)
    store.put_blob(key, body, 600)
    item = {"name": scene.scene_id or "s", "source": {"blob": key, "encoding": wire.ARRAYS},
            "frames": len(scene), "points": int(sum(f.num_points for f in scene.frames)), "digest": key}
    params = {"estimator": estimator, "sensor_period_s": None, "eval_preset": None,
              "response_encoding": wire.ARRAYS, "metrics": True}
    job, _ = store.create_job(new_job(kind="sync", items=[item], params=params, fingerprint=key), 600)
    return job


def _served(store: MemoryStore, job: dict, i: int) -> tuple[dict, dict]:
    """Item ``i``'s result arrays as the API serves them: the stored form, written with the
    stored input where they differ (``wire.STORED_RESULT``)."""
    res = ItemView(job, i).result
    data = store.get_blob(res["key"])
    if res["stored"] != res["content_type"]:
        data = wire.transcode_result(data, res["stored"], res["content_type"],
                                     source=store.get_blob(job["items"][i]["source"]["blob"]))
    return wire.decode_result(data, res["content_type"])


@pytest.fixture(scope="module")
def scene():
    return rigid_object_scene((18.0, 1.0), n_frames=3)


def test_the_stages_give_the_library_result_and_record_it_through_the_model(scene):
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, scene)
    run_item(env, job["id"], 0)
    j = store.get_job(job["id"])
    assert j["state"] == "succeeded", j.get("error")
    iv = ItemView(j, 0)
    assert iv.done and iv.error is None
    assert iv.progress == {"stage": "flow", "frames_done": 3, "frames_total": 3}
    assert set(iv.timings()) == set(STAGES) and iv.attempts() == {s: 1 for s in STAGES}
    assert iv.report is not None  # the scene has GT: CDE/MPE before and after
    arrays, _ = _served(store, j, 0)
    ref = undistort_scene(scene, "rigid")
    for fr in ref.frames:
        np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)
    assert np.abs(ref.frames[1].comp_dis).max() > 0.5  # the object moved: a real comparison


def test_a_redelivered_stage_is_not_run_again(scene):
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, scene)
    ctx = {"job_id": job["id"], "item": 0}
    ctx = run_stage("ground", ctx, env)
    ctx_flow = run_stage("flow", ctx, env)
    assert ctx_flow is not None
    run_stage("compensate", ctx_flow, env)
    # a duplicate delivery of 'flow' after the chain went on: dropped, not counted
    assert run_stage("flow", ctx, env) is None
    assert ItemView(store.get_job(job["id"]), 0).attempts() == {"ground": 1, "flow": 1, "compensate": 1}


class _CancelOnFirstFrame:
    """An estimator whose first frame coincides with the client cancelling the job."""

    name = "rigid"

    def __init__(self, store, job_id):
        self.store, self.job_id, self.frames = store, job_id, 0
        self.inner = build_estimator("rigid")

    def estimate(self, win):
        self.frames += 1
        if self.frames == 1:
            self.store.set_state(self.job_id, "cancelled")
        return self.inner.estimate(win)


def test_cancellation_stops_the_flow_stage_between_frames(scene):
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, scene)
    est = _CancelOnFirstFrame(store, job["id"])
    env.estimator = lambda name, options=None: est  # the per-process estimator cache, replaced here
    ctx = run_stage("ground", {"job_id": job["id"], "item": 0}, env)
    assert run_stage("flow", ctx, env) is None
    assert est.frames == 1  # frames 2 and 3 were never estimated
    assert store.get_job(job["id"])["state"] == "cancelled"


def test_bad_input_fails_the_job_naming_the_field():
    one = rigid_object_scene((10.0, 0.0), n_frames=2)
    one = Scene(frames=one.frames[:1], sensor_period_s=one.sensor_period_s, scene_id="one")
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, one)
    run_item(env, job["id"], 0)
    j = store.get_job(job["id"])
    assert j["state"] == "failed" and j["error"]["code"] == "invalid_input"
    assert j["error"]["field"] and j["error"]["fix"], j["error"]


def test_a_scene_without_ground_masks_gives_the_library_result():
    """Frames without a ground mask reach the estimator as they came (it fits its own ground, and
    ``rigid`` moves the lowest slab of moving cars with them from that fit): the service's result is
    the library's, point for point (a mask made by a service stage once broke this)."""
    from himo_lib.sim import simulate

    sim = simulate("av2", frames=3, seed=2, scenario="urban", column_scale=0.5)
    scene = Scene(frames=tuple(f.with_(ground_mask=None) for f in sim.frames), sensor_period_s=sim.sensor_period_s,
                  scene_id="no-ground", attrs=sim.attrs)
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, scene)
    run_item(env, job["id"], 0)
    j = store.get_job(job["id"])
    assert j["state"] == "succeeded", j.get("error")
    arrays, _ = _served(store, j, 0)
    est = build_estimator("rigid")
    ref = undistort_scene(scene, est)
    assert est.stats.get("rescued", 0) > 0  # the case that differed
    for fr in ref.frames:
        np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)


def test_stage_arrays_stay_in_memory_when_the_next_stage_runs_here(scene):
    """Embedded mode and a fused Celery chain hand the flow and compensation arrays to the next
    stage in memory (no pack, no store round trip); a stage whose next one may run elsewhere
    stores them (claim-check), including arrays an earlier stage handed it. Both give the same
    result, equal to the library's; a redelivery that finds the stage done but its arrays gone
    recomputes them."""
    from services.jobs.stages import LOCAL, stage_keys

    results = {}
    for how in ("local", "stored", "mixed"):
        store = MemoryStore()
        env = WorkerEnv(Settings(estimator="rigid"), store)
        job = _submit(store, scene)
        keys = stage_keys(job, 0)
        puts = []
        real_put = store.put_job_blob
        store.put_job_blob = lambda jid, i, key, data, *a, **k: (puts.append(key), real_put(jid, i, key, data, *a, **k))[1]
        ctx = {"job_id": job["id"], "item": 0}
        local = {"local": (True, True, True), "stored": (False, False, False), "mixed": (True, False, False)}[how]
        for stage, here in zip(("ground", "flow", "compensate"), local):
            ctx = run_stage(stage, ctx, env, local_next=here)
            if not here:
                assert LOCAL not in ctx and "_local_next" not in ctx  # what is published is plain JSON
        run_stage("metrics", ctx, env)
        j = store.get_job(job["id"])
        assert j["state"] == "succeeded", j.get("error")
        stored = {k for k in puts if k in (keys["flow"], keys["compensate"])}
        want = {"local": set(), "stored": {keys["flow"], keys["compensate"]},
                "mixed": {keys["flow"], keys["compensate"]}}[how]  # mixed: compensate stores flow's too
        assert stored == want, how
        results[how] = _served(store, j, 0)[0]
    ref = undistort_scene(scene, "rigid")
    for how, arrays in results.items():
        for fr in ref.frames:
            np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted, err_msg=how)
    # a worker that died after a local hand-over: 'flow' is done but its arrays exist nowhere; the
    # redelivered chain (follow) recomputes them and still finishes with the library's result
    store = MemoryStore()
    env = WorkerEnv(Settings(estimator="rigid"), store)
    job = _submit(store, scene)
    ctx0 = {"job_id": job["id"], "item": 0}
    ctx = run_stage("ground", ctx0, env, local_next=True)
    run_stage("flow", ctx, env, local_next=True)  # its hand-over is lost with the "process"
    env2 = WorkerEnv(Settings(estimator="rigid"), store)
    ctx = run_stage("ground", ctx0, env2, follow=True)
    ctx = run_stage("flow", ctx, env2, follow=True)
    ctx = run_stage("compensate", ctx, env2, follow=True)
    run_stage("metrics", ctx, env2, follow=True)
    j = store.get_job(job["id"])
    assert j["state"] == "succeeded", j.get("error")
    arrays = _served(store, j, 0)[0]
    for fr in ref.frames:
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)


def test_the_blob_cache_is_bounded_by_bytes_as_well_as_entries():
    """Large inputs do not pile up in a worker (each would need fresh memory): the cache keeps at
    most CACHE_BYTES (the newest entry always), and at most CACHE_ENTRIES small ones."""
    env = WorkerEnv(Settings(estimator="rigid"), MemoryStore())
    big = env.CACHE_BYTES // 2 + 1
    for k in range(3):
        env.cached(f"b{k}", bytes(big))
    assert env.cached("b2") is not None and env.cached("b1") is None and env.cached("b0") is None
    arrays = [{"flow_est": np.zeros((env.CACHE_BYTES // 12 + 1, 3), np.float32)}]  # a stage's arrays count too
    env.cached("arrays", arrays)
    assert env.cached("arrays") is arrays and env.cached("b2") is None
    huge = bytes(2 * env.CACHE_BYTES)  # over the bound alone: still kept (the next stage may want it)
    env.cached("huge", huge)
    assert env.cached("huge") is huge
    for k in range(env.CACHE_ENTRIES + 3):
        env.cached(f"s{k}", b"x")
    assert [env.cached(f"s{k}") for k in range(3)] == [None] * 3 and env.cached(f"s{env.CACHE_ENTRIES + 2}") == b"x"


def test_an_upload_the_sandbox_located_is_rebuilt_without_libhdf5_and_gives_the_same_result(scene, monkeypatch):
    """The API hands the sandbox's layout on with the item: the worker's scene is views of the
    stored upload (libhdf5 is not called: it would fail here), and the stages' result is the
    library's, as for the same upload without a layout."""
    from services.decode import DecodeSandbox

    body = wire.encode_scene(scene, wire.HDF5)
    sb = DecodeSandbox(1, timeout_s=120)
    try:
        decoded, layout = sb.decode_located(body, wire.HDF5)
    finally:
        sb.close()
    assert layout is not None and len(layout["frames"]) == len(scene)
    results = []
    for with_layout in (False, True):
        store = MemoryStore()
        env = WorkerEnv(Settings(estimator="rigid"), store)
        key = digest(body, with_layout)
        store.put_blob(key, body, 600)
        src = {"blob": key, "encoding": wire.HDF5, **({"layout": layout} if with_layout else {})}
        item = {"name": "s", "source": src, "frames": len(scene), "points": 1, "digest": key}
        params = {"estimator": "rigid", "sensor_period_s": None, "eval_preset": None,
                  "response_encoding": wire.ARRAYS, "metrics": False}
        job, _ = store.create_job(new_job(kind="sync", items=[item], params=params, fingerprint=key), 600)
        if with_layout:
            from himo_lib.io import h5

            monkeypatch.setattr(h5, "_h5py", lambda: (_ for _ in ()).throw(AssertionError("libhdf5 called")))
            got = env.scene(job, 0)
            assert np.shares_memory(np.frombuffer(store.get_blob(key), np.uint8), got.frames[0].points)
        run_item(env, job["id"], 0)
        j = store.get_job(job["id"])
        assert j["state"] == "succeeded", j.get("error")
        results.append(_served(store, j, 0)[0])
    for k in results[0]:
        for name in ("lidar_undistorted", "flow_est", "comp_dis"):
            np.testing.assert_array_equal(results[0][k][name], results[1][k][name])
