"""The REST API in embedded mode (no Redis): encodings, equality with the library, bad input, limits,
auth, idempotency, cancel, metrics. The app runs with its real lifespan under Starlette's test
client; the Redis/Celery path is in tests/e2e/test_service_cluster.py."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from himo_lib.io import wire
from himo_lib.pipeline import undistort_scene
from himo_lib.sim import simulate
from services.api.app import create_app
from services.config import Settings
from services.jobs import WorkerEnv, run_stage
from services.store import MemoryStore


@pytest.fixture(scope="module")
def scene():
    return simulate("av2", frames=3, seed=3, column_scale=0.2)


@pytest.fixture(scope="module")
def library(scene):
    return undistort_scene(scene, "rigid")


@pytest.fixture(scope="module")
def client():
    app = create_app(Settings(estimator="rigid", max_body_bytes=40 << 20, max_json_bytes=6 << 20), grpc_port=None)
    with TestClient(app) as c:
        yield c


def _post(c, body, enc, path="/v1/undistort", accept=None, **params):
    return c.post(path, content=body, params=params,
                  headers={"content-type": enc, **({"accept": accept} if accept else {})})


@pytest.fixture(scope="module")
def tiny():
    s = simulate("av2", frames=2, seed=4, column_scale=0.04)
    return s, undistort_scene(s, "rigid")


@pytest.mark.parametrize("enc", [wire.HDF5, wire.ARRAYS, wire.JSON])
def test_undistort_equals_library_in_every_encoding(client, scene, library, tiny, enc):
    if enc == wire.JSON:  # JSON is for small requests
        scene, library = tiny
    body = wire.encode_scene(scene, enc)
    r = _post(client, body, enc, wait=120)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith(enc)
    arrays, meta = wire.decode_result(r.content, enc)
    for fr in library.frames:
        np.testing.assert_allclose(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted, atol=1e-6)
        np.testing.assert_allclose(arrays[fr.key]["comp_dis"], fr.comp_dis, atol=1e-6)
    # the scene has ground truth: the CDE/MPE report travels with the result and in headers
    rep = meta["report"]
    assert rep["after"]["reference"]["Total"]["cde"] < rep["before"]["reference"]["Total"]["cde"]
    assert float(r.headers["x-himo-cde-total"]) == pytest.approx(rep["after"]["reference"]["Total"]["cde"], abs=1e-6)


def test_accept_header_converts_the_result(client, scene, library):
    r = _post(client, wire.encode_scene(scene, wire.ARRAYS), wire.ARRAYS, accept=wire.HDF5, wait=120)
    assert r.status_code == 200 and r.content[:4] == b"\x89HDF"
    arrays, meta = wire.decode_result(r.content, wire.HDF5)
    assert meta["estimator"] == "rigid"
    np.testing.assert_array_equal(arrays[library.frames[1].key]["lidar_undistorted"],
                                  library.frames[1].points_undistorted)


def test_wait_zero_gives_202_then_the_job_completes(client, scene, library):
    # a distinct attribute: the identical scene of an earlier test would be answered from the cache
    fresh = type(scene)(frames=scene.frames, sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id,
                        attrs={**scene.attrs, "request": "wait-0"})
    r = _post(client, wire.encode_scene(fresh, wire.ARRAYS), wire.ARRAYS, wait=0)
    assert r.status_code == 202
    loc = r.headers["location"]
    for _ in range(600):
        j = client.get(loc).json()
        if j["state"] == "succeeded":
            break
        time.sleep(0.05)
    assert j["state"] == "succeeded" and j["progress"]["frames_done"] == len(scene)
    assert set(j["items"][0]["timings_s"]) == {"ground", "flow", "compensate", "metrics"}
    res = client.get(loc + "/result")
    arrays, _ = wire.decode_result(res.content, wire.ARRAYS)
    np.testing.assert_array_equal(arrays[library.frames[0].key]["comp_dis"], library.frames[0].comp_dis)


def _problem(r, status, field_part):
    assert r.status_code == status, r.text
    body = r.json()
    assert r.headers["content-type"].startswith("application/problem+json")
    assert field_part in (body.get("field") or ""), body
    assert body["detail"]
    return body


def test_bad_inputs_answer_4xx_naming_the_field(client, scene):
    h5 = wire.encode_scene(scene, wire.HDF5)
    _problem(_post(client, h5[: len(h5) // 2], wire.HDF5), 422, "body")  # truncated HDF5
    _problem(_post(client, b"not hdf5 at all", wire.HDF5), 422, "body")
    # mismatched lengths
    header, arrays = wire.unpack_arrays(wire.encode_scene(scene, wire.ARRAYS))
    arrays = [dict(a) for a in arrays]
    arrays[1]["lidar_dt"] = arrays[1]["lidar_dt"][:-1]
    body = _problem(_post(client, wire.pack_arrays({k: v for k, v in header.items()}, arrays), wire.ARRAYS),
                    422, "frames[1]")
    assert "lidar_dt" in body["field"] + body["detail"]
    # NaN
    header, arrays = wire.unpack_arrays(wire.encode_scene(scene, wire.ARRAYS))
    arrays = [dict(a) for a in arrays]
    pts = arrays[0]["lidar"].copy()
    pts[5, 1] = np.nan
    arrays[0]["lidar"] = pts
    _problem(_post(client, wire.pack_arrays(header, arrays), wire.ARRAYS), 422, "frames[0]")
    # wrong dtype: strings in JSON, and a non-numeric dtype in the binary table
    doc = json.loads(wire.encode_scene(scene, wire.JSON) if False else b'{"sensor_hz": 10, "frames": []}')
    doc["frames"] = [{"timestamp_ns": 0, "lidar": [["a", "b", "c"]], "lidar_dt": [0.0], "pose": np.eye(4).tolist()},
                     {"timestamp_ns": 100000000, "lidar": [[1, 2, 3]], "lidar_dt": [0.0], "pose": np.eye(4).tolist()}]
    _problem(_post(client, json.dumps(doc).encode(), wire.JSON), 422, "frames[0].lidar")
    header, arrays = wire.unpack_arrays(wire.encode_scene(scene, wire.ARRAYS))
    raw = bytearray(wire.pack_arrays(header, [dict(a) for a in arrays]))
    raw = bytes(raw).replace(b'"dtype":"<f4"', b'"dtype":"|O8"', 1)
    _problem(_post(client, raw, wire.ARRAYS), 422, "frames[0]")
    # one frame only, unknown estimator, bad parameters, unsupported media type
    one = wire.encode_scene(type(scene)(frames=scene.frames[:1], sensor_period_s=0.1), wire.ARRAYS)
    _problem(_post(client, one, wire.ARRAYS), 422, "frames")
    _problem(_post(client, h5, wire.HDF5, estimator="magic"), 422, "estimator")
    _problem(_post(client, h5, wire.HDF5, sensor_hz=-3), 422, "sensor_hz")
    _problem(_post(client, h5, wire.HDF5, eval_preset="nope"), 422, "eval_preset")
    r = _post(client, h5, "text/csv")
    assert r.status_code == 415 and r.json()["field"] == "Content-Type"
    # the service is still up and still right
    assert client.get("/healthz").status_code == 200
    assert _post(client, h5, wire.HDF5, wait=120).status_code == 200
    assert "himo_validation_failures_total" in client.get("/metrics").text


def test_upload_over_the_limit_is_413(client):
    big = b"\x89HDF\r\n\x1a\n" + b"\0" * (41 << 20)
    r = _post(client, big, wire.HDF5)
    assert r.status_code == 413 and r.json()["field"] == "body"

    def chunks():  # no Content-Length: the streamed bytes are counted
        for _ in range(50):
            yield b"\0" * (1 << 20)

    r = client.post("/v1/undistort", content=chunks(), headers={"content-type": wire.HDF5})
    assert r.status_code == 413
    r = _post(client, b"{" + b" " * (7 << 20) + b"}", wire.JSON)  # JSON is for small requests
    assert r.status_code == 413 and "JSON" in r.json()["detail"]
    assert client.get("/healthz").status_code == 200


def test_api_keys_401_403():
    app = create_app(Settings(estimator="none", api_keys=("s3cret",)), grpc_port=None)
    with TestClient(app) as c:
        r = c.get("/v1/estimators")
        assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
        assert c.get("/v1/estimators", headers={"x-api-key": "wrong"}).status_code == 403
        assert c.get("/v1/estimators", headers={"x-api-key": "s3cret"}).status_code == 200
        assert c.get("/v1/estimators", headers={"authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200


def test_idempotency_key_returns_the_same_job_and_409_on_a_different_body(client, scene):
    body = wire.encode_scene(scene, wire.ARRAYS)
    ids = []
    lock = threading.Lock()

    def send():
        r = client.post("/v1/jobs", content=body, headers={"content-type": wire.ARRAYS, "idempotency-key": "k-1"})
        with lock:
            ids.append((r.status_code, r.json()["id"]))

    ts = [threading.Thread(target=send) for _ in range(5)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert len({i for _, i in ids}) == 1 and sorted(s for s, _ in ids) == [200, 200, 200, 200, 202]
    assert client.get(f"/v1/jobs/{ids[0][1]}").json()["kind"] == "upload"  # one uploaded scene, not a batch
    other = wire.encode_scene(type(scene)(frames=scene.frames[:2], sensor_period_s=scene.sensor_period_s), wire.ARRAYS)
    r = client.post("/v1/jobs", content=other, headers={"content-type": wire.ARRAYS, "idempotency-key": "k-1"})
    assert r.status_code == 409 and r.json()["field"] == "Idempotency-Key"


def test_cancel(client):
    big = simulate("av2", frames=4, seed=5, column_scale=0.5)
    r = client.post("/v1/jobs", content=wire.encode_scene(big, wire.ARRAYS), headers={"content-type": wire.ARRAYS})
    jid = r.json()["id"]
    d = client.delete(f"/v1/jobs/{jid}")
    assert d.status_code == 200 and d.json()["state"] == "cancelled"
    time.sleep(0.5)
    assert client.get(f"/v1/jobs/{jid}").json()["state"] == "cancelled"
    assert client.get(f"/v1/jobs/{jid}/result").status_code == 409
    assert client.delete(f"/v1/jobs/{jid}").status_code == 409
    assert client.get("/v1/jobs/nope").status_code == 404


def test_server_side_paths_need_an_allowed_root(client, tmp_path):
    r = client.post("/v1/jobs", json={"source": str(tmp_path)})
    assert r.status_code == 403 and r.json()["field"] == "source"


def test_batch_job_over_a_directory(tmp_path, scene):
    from himo_lib.io.h5 import write_scene

    scenes = [simulate("av2", frames=2, seed=s, column_scale=0.15) for s in (7, 8)]
    for k, s in enumerate(scenes):
        write_scene(s, tmp_path / f"log{k}.h5")
    app = create_app(Settings(estimator="rigid", data_roots=(str(tmp_path),)), grpc_port=None)
    with TestClient(app) as c:
        outside = c.post("/v1/jobs", json={"source": "/etc"})
        assert outside.status_code == 403
        r = c.post("/v1/jobs", json={"source": f"file://{tmp_path}", "estimator": "rigid"})
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert c.get(f"/v1/jobs/{jid}").json()["kind"] == "batch"
        for _ in range(600):
            j = c.get(f"/v1/jobs/{jid}").json()
            if j["state"] in ("succeeded", "failed"):
                break
            time.sleep(0.05)
        assert j["state"] == "succeeded", j
        assert [it["name"] for it in j["items"]] == ["log0", "log1"]
        assert c.get(f"/v1/jobs/{jid}/result").status_code == 422  # which item?
        for k, s in enumerate(scenes):
            arrays, meta = wire.decode_result(c.get(f"/v1/jobs/{jid}/result", params={"item": k}).content, wire.HDF5)
            lib = undistort_scene(s, "rigid")
            for fr in lib.frames:
                np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
            assert "report" in meta


def test_metrics_exposes_the_operator_series(client):
    text = client.get("/metrics").text
    for name in ("himo_http_requests_total", "himo_requests_in_flight", "himo_request_duration_seconds_bucket", "himo_jobs{",
                 "himo_queue_depth", "himo_frames_processed_total", "himo_points_processed_total",
                 "himo_stage_duration_seconds_bucket", "himo_model_info"):
        assert name in text, name
    assert 'route="/v1/undistort"' in text


def test_a_stage_started_too_often_is_dead_lettered(scene):
    """An input that kills its worker is redelivered by Celery forever; the attempt counter stops it."""
    store = MemoryStore()
    env = WorkerEnv(Settings(max_attempts=3, estimator="none"), store)
    body = wire.encode_scene(scene, wire.ARRAYS)
    store.put_blob("in", body, 60)
    job = {"id": "j1", "kind": "batch", "state": "queued", "params": {"estimator": "none", "sensor_period_s": None,
           "eval_preset": None, "response_encoding": wire.ARRAYS},
           "items": [{"name": "s", "source": {"blob": "in", "encoding": wire.ARRAYS}, "frames": 3, "points": 1,
                      "digest": "d"}], "created_at": time.time(), "fingerprint": "f", "items_done": 0}
    store.create_job(job, 60)
    ctx = run_stage("ground", {"job_id": "j1", "item": 0}, env)
    for _ in range(3):  # three executions of 'flow' that died without finishing
        store.incr("j1", "attempts:0:flow")
    assert run_stage("flow", ctx, env) is None
    j = store.get_job("j1")
    assert j["state"] == "failed" and j["error"]["code"] == "dead_letter"
    assert store.dead_letters()[0]["stage"] == "flow"
    # below the limit the same stage runs normally
    store2 = MemoryStore()
    env2 = WorkerEnv(Settings(max_attempts=3, estimator="none"), store2)
    store2.put_blob("in", body, 60)
    store2.create_job({**job, "state": "queued"}, 60)
    ctx = run_stage("ground", {"job_id": "j1", "item": 0}, env2)
    store2.incr("j1", "attempts:0:flow")
    assert run_stage("flow", ctx, env2) is not None


def test_serve_starts_grpc_with_health_tied_to_readiness(scene, library):
    """`himo serve` runs the gRPC server in the API's event loop; its health follows /readyz."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from services.grpc.client import undistort as grpc_undistort

    app = create_app(Settings(estimator="rigid"), grpc_port=0, grpc_host="127.0.0.1")
    with TestClient(app) as c:
        port = app.state.grpc.port
        target = f"127.0.0.1:{port}"
        with grpc.insecure_channel(target) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            deadline = time.monotonic() + 10
            while True:
                st = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
                if st == health_pb2.HealthCheckResponse.SERVING or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert st == health_pb2.HealthCheckResponse.SERVING
        assert c.get("/readyz").status_code == 200
        res = grpc_undistort(scene, target, estimator="rigid", timeout=120)
        for got, want in zip(res.frames, library.frames):
            np.testing.assert_array_equal(got.points_undistorted, want.points_undistorted)


def test_identical_resubmission_reuses_the_stage_outputs(client, scene):
    """Outputs are content-addressed: the same request again recomputes nothing and answers the same bytes."""
    fresh = type(scene)(frames=scene.frames, sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id,
                        attrs={**scene.attrs, "request": "cache"})
    body = wire.encode_scene(fresh, wire.ARRAYS)
    first = _post(client, body, wire.ARRAYS, wait=120)
    second = _post(client, body, wire.ARRAYS, wait=120)
    assert first.status_code == second.status_code == 200
    assert first.content == second.content
    assert first.headers["x-himo-job-id"] != second.headers["x-himo-job-id"]
    t1 = client.get(f"/v1/jobs/{first.headers['x-himo-job-id']}").json()["items"][0]["timings_s"]
    t2 = client.get(f"/v1/jobs/{second.headers['x-himo-job-id']}").json()["items"][0]["timings_s"]
    assert t2["flow"] < 0.2 * t1["flow"]
    assert second.headers["x-himo-cde-total"] == first.headers["x-himo-cde-total"]  # report reused too


def test_a_bad_scene_in_a_batch_fails_only_its_item(tmp_path):
    from himo_lib.io.h5 import write_scene

    good = simulate("av2", frames=2, seed=9, column_scale=0.1)
    write_scene(good, tmp_path / "a_good.h5")
    (tmp_path / "b_truncated.h5").write_bytes((tmp_path / "a_good.h5").read_bytes()[:5000])
    app = create_app(Settings(estimator="rigid", data_roots=(str(tmp_path),)), grpc_port=None)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"source": str(tmp_path)}).json()["id"]
        for _ in range(600):
            j = c.get(f"/v1/jobs/{jid}").json()
            if j["state"] in ("succeeded", "failed"):
                break
            time.sleep(0.05)
        assert j["state"] == "succeeded", j
        assert j["progress"]["items_done"] == 2 and j["progress"]["items_failed"] == 1
        assert j["items"][1]["error"]["code"] == "invalid_input" and j["items"][0].get("error") is None
        assert c.get(f"/v1/jobs/{jid}/result", params={"item": 0}).status_code == 200
        bad = c.get(f"/v1/jobs/{jid}/result", params={"item": 1})
        assert bad.status_code == 422 and bad.json()["detail"]
        # a batch where every scene is bad fails as a whole
        only_bad = tmp_path / "bad"
        only_bad.mkdir()
        (only_bad / "x.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
        jid = c.post("/v1/jobs", json={"source": str(only_bad)}).json()["id"]
        for _ in range(200):
            j = c.get(f"/v1/jobs/{jid}").json()
            if j["state"] in ("succeeded", "failed"):
                break
            time.sleep(0.05)
        assert j["state"] == "failed" and j["error"]["code"] == "invalid_input"
