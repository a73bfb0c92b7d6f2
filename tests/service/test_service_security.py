"""Security of the REST service: tenants, limits, protected ops routes, slow and oversized clients,
headers that cannot be injected, batch sources that cannot escape the data roots, and a SIGTERM
that ends `himo serve` within its grace period even while a job is stuck.

The API runs for real: `himo serve` as a subprocess (devcluster, embedded mode) or the ASGI app
in-process through Starlette's TestClient (same app object, lifespan included)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import unquote

import httpx
import pytest
from fastapi.testclient import TestClient

from himo_lib.io import wire
from himo_lib.io.h5 import write_scene
from services.api.app import create_app, owner_of
from services.config import Settings
from services.devcluster import HIMO, Cluster, until

from tests.conftest import moving_car_scene

KEYS = ("key-a", "key-b")
A, B = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
SCENE = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
CT = {"content-type": wire.ARRAYS}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("sec"), embedded=True,
                env={"HIMO_API_KEYS": ",".join(KEYS), "HIMO_HEADER_TIMEOUT_S": "2", "HIMO_PROTECT_OPS": "1",
                     "HIMO_ESTIMATOR": "none"})
    try:
        c.start_api()
        c.ready(0)
        yield c
    except BaseException:
        print(c.logs())
        raise
    finally:
        c.stop()


def _closed_by_server(sk: socket.socket, timeout: float) -> bool:
    sk.settimeout(timeout)
    try:
        while True:
            b = sk.recv(65536)
            if not b:
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except socket.timeout:
        return False


def test_slow_headers_and_slow_bodies_are_cut_and_others_are_served(served):
    port = served.port
    slow = []
    for i in range(20):
        sk = socket.create_connection(("127.0.0.1", port))
        if i % 2:
            sk.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")  # headers never finish
        else:
            sk.sendall(b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n"
                       b"Content-Type: application/json\r\nX-API-Key: key-a\r\n\r\n{\"a\":")  # body stalls
        slow.append(sk)
    # while they hang, others are answered
    assert httpx.get(served.url + "/healthz", timeout=30).status_code == 200
    # a client that dribbles header bytes faster than the deadline is cut anyway (slowloris)
    drib = socket.create_connection(("127.0.0.1", port))
    drib.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    t0 = time.monotonic()
    cut = False
    while time.monotonic() - t0 < 60:
        try:
            drib.sendall(b"X-a: b\r\n")
        except (BrokenPipeError, ConnectionResetError):
            cut = True
            break
        if _closed_by_server(drib, 0.5):
            cut = True
            break
    assert cut, "a dribbling client held its connection for 60 s"
    for sk in slow:
        assert _closed_by_server(sk, 60), "a slow client was not cut within 60 s (deadline 2 s)"
        sk.close()
    assert httpx.get(served.url + "/healthz", timeout=30).status_code == 200


def _refused(**kw) -> bool:
    try:
        r = httpx.get(kw.pop("url") + "/healthz", timeout=30, **kw)
    except (httpx.ReadError, httpx.RemoteProtocolError, httpx.WriteError):
        return True  # the server dropped the connection: refused
    return r.status_code in (400, 431)


def test_oversized_headers_are_refused(served):
    assert _refused(url=served.url, headers={"X-Big": "a" * (1 << 20)})
    assert _refused(url=served.url, headers={f"X-H{i}": "v" * 100 for i in range(2000)})
    assert httpx.get(served.url + "/healthz", headers={"X-Ok": "a" * 8000}, timeout=30).status_code == 200
    assert httpx.get(served.url + "/healthz", timeout=30).status_code == 200


def test_ops_routes_need_a_key_when_protected(served):
    for path in ("/metrics", "/docs", "/openapi.json"):
        assert httpx.get(served.url + path, timeout=30).status_code == 401, path
        assert httpx.get(served.url + path, headers={"X-API-Key": "nope"}, timeout=30).status_code == 403, path
        assert httpx.get(served.url + path, headers=A, timeout=30).status_code == 200, path
    for path in ("/healthz", "/readyz"):  # probes stay open
        assert httpx.get(served.url + path, timeout=30).status_code == 200


def test_content_disposition_cannot_be_broken_or_injected(served):
    name = 'a"; filename="evil.sh\u65e5\u672c\r\nX-Injected: 1'
    r = httpx.post(served.url + "/v1/undistort", params={"wait": 120, "name": name}, content=SCENE,
                   headers={**CT, **A}, timeout=180)
    assert r.status_code == 200, r.text
    cd = r.headers["content-disposition"]
    assert cd.count("filename=") == 1 and "X-Injected" not in r.headers
    assert cd.isascii() and "\r" not in cd and "\n" not in cd
    star = cd.split("filename*=UTF-8''", 1)[1]
    assert unquote(star) == name + ".result.himo"


def _tenant_client(**kw) -> TestClient:
    s = Settings(api_keys=KEYS, estimator="none", **kw)
    return TestClient(create_app(s))


def test_rate_limit_per_key_is_429_with_retry_after():
    with _tenant_client(rate_per_key=0.5, rate_burst=2) as c:
        codes = [c.get("/v1/estimators", headers=A).status_code for _ in range(3)]
        assert codes[:2] == [200, 200] and codes[2] == 429
        r = c.get("/v1/estimators", headers=A)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert r.json()["field"] == "X-API-Key"
        assert c.get("/v1/estimators", headers=B).status_code == 200  # another tenant is not affected
        assert "rate_limit" in c.get("/metrics").text


def test_active_job_limit_per_key():
    """While a tenant's job is queued or running, its next one gets 429 (limit 1); other tenants
    are not affected. The condition is checked on the job's state, not on timing."""
    from himo_lib.sim import simulate

    big = wire.encode_scene(simulate("av2", frames=4, seed=3), wire.ARRAYS)
    with _tenant_client(max_active_per_key=1, embedded_workers=1) as c:
        for _ in range(5):
            r1 = c.post("/v1/jobs", params={"estimator": "rigid"}, content=big, headers={**CT, **A})
            assert r1.status_code == 202, r1.text
            jid = r1.json()["id"]
            r2 = c.post("/v1/jobs", content=SCENE, headers={**CT, **A})
            state = c.get(f"/v1/jobs/{jid}", headers=A).json()["state"]
            if r2.status_code == 429:
                assert r2.json()["code"] == "too_many_jobs" and "retry-after" in r2.headers
                assert c.post("/v1/jobs", content=SCENE, headers={**CT, **B}).status_code == 202
                until(lambda: c.get(f"/v1/jobs/{jid}", headers=A).json()["state"] == "succeeded", 300, "job 1")
                assert c.post("/v1/jobs", content=SCENE, headers={**CT, **A}).status_code == 202
                return
            assert state not in ("queued", "running"), "second job accepted while the first was active"
        pytest.fail("the first job always finished before the second request: could not observe the limit")


def test_tenants_cannot_see_fetch_cancel_or_hijack_each_others_jobs():
    with _tenant_client() as c:
        r = c.post("/v1/undistort", params={"wait": 120}, content=SCENE,
                   headers={**CT, **A, "Idempotency-Key": "shared-key-1"})
        assert r.status_code == 200
        jid = r.headers["x-himo-job-id"]
        assert c.get(f"/v1/jobs/{jid}", headers=A).status_code == 200
        for call in (lambda: c.get(f"/v1/jobs/{jid}", headers=B), lambda: c.get(f"/v1/jobs/{jid}/result", headers=B),
                     lambda: c.delete(f"/v1/jobs/{jid}", headers=B)):
            resp = call()
            assert resp.status_code == 404 and resp.json()["field"] == "job_id"
        # B reusing A's Idempotency-Key gets B's own job, not A's
        rb = c.post("/v1/jobs", content=SCENE, headers={**CT, **B, "Idempotency-Key": "shared-key-1"})
        assert rb.status_code == 202 and rb.json()["id"] != jid
        # a conflict on one's own key does not name any job id
        other = wire.encode_scene(moving_car_scene(speed_mps=5.0), wire.ARRAYS)
        rc = c.post("/v1/jobs", content=other, headers={**CT, **A, "Idempotency-Key": "shared-key-1"})
        assert rc.status_code == 409 and jid not in rc.text and rb.json()["id"] not in rc.text
        assert c.get(f"/v1/jobs/{jid}", headers=A).json()["state"] == "succeeded"  # untouched
    assert owner_of("key-a") != owner_of("key-b") and "key-a" not in owner_of("key-a")


def test_batch_source_symlinks_cannot_escape_the_data_roots(tmp_path):
    root, outside = tmp_path / "data", tmp_path / "outside"
    (root / "logs").mkdir(parents=True)
    outside.mkdir()
    write_scene(moving_car_scene(), outside / "secret.h5")
    write_scene(moving_car_scene(), root / "logs" / "good.h5")
    (root / "logs" / "escape.h5").symlink_to(outside / "secret.h5")
    (root / "alias").symlink_to(outside)
    (root / "ok-link.h5").symlink_to(root / "logs" / "good.h5")  # a link inside the root is fine
    with TestClient(create_app(Settings(estimator="none", data_roots=(str(root),)))) as c:
        def submit(src):
            return c.post("/v1/jobs", json={"source": src})

        for src in (str(root / "logs"), str(root / "logs" / "escape.h5"), str(root / "alias"),
                    str(root / "alias" / "secret.h5"), f"file://{root}/logs", str(root / "logs" / ".." / ".." / "outside")):
            r = submit(src)
            assert r.status_code == 403, (src, r.text)
            assert r.json()["field"] == "source"
        assert submit(str(root / "ok-link.h5")).status_code == 202
        (root / "logs" / "escape.h5").unlink()
        assert submit(str(root / "logs")).status_code == 202


def test_sigterm_stops_serve_within_grace_while_a_job_is_stuck(tmp_path):
    """A job computing for minutes (nsfp on CPU) must not keep `himo serve` alive past --grace."""
    pytest.importorskip("torch")
    from himo_lib.sim import simulate

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    log = open(tmp_path / "serve.log", "w")
    env = {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}
    proc = subprocess.Popen([HIMO, "serve", "--port", str(port), "--grpc-port", "-1", "--grace", "3"],
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        until(lambda: httpx.get(url + "/healthz").status_code == 200, 120, "serve up")
        body = wire.encode_scene(simulate("av2", frames=3, seed=5), wire.ARRAYS)
        r = httpx.post(url + "/v1/jobs", params={"estimator": "nsfp"}, content=body, headers=CT, timeout=120)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        until(lambda: httpx.get(f"{url}/v1/jobs/{jid}").json()["stage"] == "flow", 180, "job in the flow stage")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)
        took = time.monotonic() - t0
        assert took < 60, f"serve took {took:.0f} s to stop (grace 3 s)"
        assert rc is not None
    except BaseException:
        print((tmp_path / "serve.log").read_text())
        raise
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_grpc_of_himo_serve_uses_the_same_api_keys(tmp_path):
    """The gRPC server inside `himo serve` gets HIMO_API_KEYS: no key -> UNAUTHENTICATED, health exempt."""
    grpc = pytest.importorskip("grpc")
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from services.grpc.client import undistort as grpc_undistort

    with socket.socket() as a, socket.socket() as b:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        port, gport = a.getsockname()[1], b.getsockname()[1]
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("HIMO_")},
           "HIMO_API_KEYS": ",".join(KEYS), "HIMO_ESTIMATOR": "none"}
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen([HIMO, "serve", "--port", str(port), "--grpc-port", str(gport)], stdout=log,
                            stderr=subprocess.STDOUT, env=env, start_new_session=True)
    target = f"127.0.0.1:{gport}"
    try:
        def serving():
            with grpc.insecure_channel(target) as ch:
                r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
                return r.status == health_pb2.HealthCheckResponse.SERVING
        until(serving, 120, "gRPC health SERVING without a key")
        with pytest.raises(grpc.RpcError) as ei:
            grpc_undistort(moving_car_scene(), target, timeout=60)
        assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
        res = grpc_undistort(moving_car_scene(), target, timeout=120, api_key="key-b")
        assert len(res.frames) == 2
    except BaseException:
        print((tmp_path / "serve.log").read_text())
        raise
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
