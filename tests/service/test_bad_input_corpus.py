"""The bad-input corpus against the real service, embedded and Redis + Celery workers.

Every malformed body, parameter and header below gets the stated 4xx naming the field (never a
5xx, never a hang), five rounds in a row, and after each round the server still answers: health,
an authenticated call, and -- after every case -- a good scene that is undistorted normally.
Tenant isolation is checked in both modes too. The HDF5 cases are those of tests/service/test_hostile_h5.py
(external storage of /etc/passwd, links, virtual datasets, bombs, bad attributes ...).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from dataclasses import field as _f
from pathlib import Path
from typing import Callable, Optional

import httpx
import numpy as np
import pytest

from himo_lib.io import wire
from himo_lib.io.h5 import write_scene
from services.devcluster import REDIS, Cluster, until

from tests.conftest import moving_car_scene
from .test_hostile_h5 import CASES as H5_CASES

pytestmark = pytest.mark.slow

KEY_A, KEY_B = "corpus-key-a", "corpus-key-b"
A = {"X-API-Key": KEY_A}
ROUNDS = 5


@dataclass
class Case:
    id: str
    body: bytes = b""
    ct: Optional[str] = wire.ARRAYS
    status: int = 422
    field: Optional[str] = None  # substring of the problem's `field`
    path: str = "/v1/undistort"
    method: str = "POST"
    params: dict = _f(default_factory=dict)
    headers: dict = _f(default_factory=lambda: dict(A))


def _arrays_with(edit: Callable[[dict], None]) -> bytes:
    good = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
    hlen = int.from_bytes(good[8:16], "little")
    header, body = json.loads(good[16:16 + hlen]), good[16 + hlen:]
    edit(header)
    head = json.dumps(header).encode()
    head += b" " * ((-(len(wire.MAGIC) + 8 + len(head))) % 8)
    return wire.MAGIC + len(head).to_bytes(8, "little") + head + body


def _json_scene(**frame_edits) -> dict:
    doc = json.loads(wire.encode_scene(moving_car_scene(), wire.JSON))
    for k, v in frame_edits.items():
        doc["frames"][0][k] = v
    return doc


def _j(doc) -> bytes:
    return json.dumps(doc).encode()


def _set(path: list, value):
    def edit(h):
        obj = h
        for p in path[:-1]:
            obj = obj[p]
        obj[path[-1]] = value
    return edit


def _cases(tmp: Path, data_root: Path) -> list[Case]:
    good_h5 = wire.encode_scene(moving_car_scene(), wire.HDF5)
    cs: list[Case] = []
    # ---------------------------------------------------------------- HDF5 (16 hostile files + 5)
    for name, (make, fld, _words) in sorted(H5_CASES.items()):
        d = tmp / f"h5-{name}"
        d.mkdir()
        f = fld if fld not in ("frame groups",) else "body"
        cs.append(Case(f"h5-{name}", make(d).read_bytes(), wire.HDF5, 422, f))
    cs += [Case("h5-bad-signature", b"\x89HDF-not-really" + b"\0" * 100, wire.HDF5, 422, "body"),
           Case("h5-truncated", good_h5[: len(good_h5) // 2], wire.HDF5, 422, "body"),
           Case("h5-empty-body", b"", wire.HDF5, 422, "body"),
           Case("h5-random-bytes", bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
                wire.HDF5, 422, "body")]
    one = tmp / "one.h5"
    write_scene(moving_car_scene(n_frames=1), one)
    cs.append(Case("h5-one-frame", one.read_bytes(), wire.HDF5, 422, "frames"))
    # ---------------------------------------------------------------- binary arrays form (14)
    cs += [
        Case("arr-shape-wraps-int64", _arrays_with(_set(["frames", 0, "arrays", "lidar", "shape"], [2 ** 62, 4])),
             field="frames[0].lidar"),
        Case("arr-shape-2^32-squared", _arrays_with(_set(["frames", 0, "arrays", "lidar", "shape"], [2 ** 32, 2 ** 32])),
             field="frames[0].lidar"),
        Case("arr-negative-shape", _arrays_with(_set(["frames", 0, "arrays", "lidar", "shape"], [-1, 3])),
             field="frames[0].lidar"),
        Case("arr-big-endian", _arrays_with(_set(["frames", 0, "arrays", "lidar", "dtype"], ">f4")),
             field="frames[0].lidar"),
        Case("arr-object-dtype", _arrays_with(_set(["frames", 0, "arrays", "lidar", "dtype"], "|O")),
             field="frames[0].lidar"),
        Case("arr-duplicate-keys", _arrays_with(lambda h: [f.__setitem__("key", "7") for f in h["frames"]]),
             field="key"),
        Case("arr-slash-key", _arrays_with(_set(["frames", 0, "key"], "a/../b")), field="frames[0].key"),
        Case("arr-nul-key", _arrays_with(_set(["frames", 0, "key"], "a\x00b")), field="frames[0].key"),
        Case("arr-offset-outside", _arrays_with(_set(["frames", 0, "arrays", "lidar", "offset"], 1 << 40)),
             field="frames[0].lidar"),
        Case("arr-bad-magic", b"NOTHIMO!" + b"\0" * 64, field="body"),
        Case("arr-header-length-huge", wire.MAGIC + (2 ** 64 - 1).to_bytes(8, "little") + b"{}", field="body"),
        Case("arr-header-not-json", wire.MAGIC + (8).to_bytes(8, "little") + b"{{{{{{{{", field="body"),
        Case("arr-header-not-object", wire.MAGIC + (8).to_bytes(8, "little") + b"[1,2,3] ", field="body"),
        Case("arr-timestamp-string", _arrays_with(_set(["frames", 0, "timestamp_ns"], "soon")),
             field="frames[0].timestamp_ns"),
    ]
    huge_id = wire.encode_scene(moving_car_scene(), wire.ARRAYS)  # lidar_id 300 as int16: refused
    sc = moving_car_scene()
    arrs = [wire.frame_arrays(f) for f in sc.frames]
    arrs[0]["lidar_id"] = np.full(len(arrs[0]["lidar"]), 300, np.int16)
    huge_id = wire.pack_arrays({"kind": "scene", "sensor_period_s": 0.1,
                                "frames": [{"key": f.key, "timestamp_ns": f.timestamp_ns} for f in sc.frames]}, arrs)
    cs.append(Case("arr-huge-lidar-id", huge_id, field="lidar_id"))
    arrs = [wire.frame_arrays(f) for f in sc.frames]
    arrs[0]["lidar"] = np.float32(1.0).reshape(())
    scalar = wire.pack_arrays({"kind": "scene", "sensor_period_s": 0.1,
                               "frames": [{"key": f.key, "timestamp_ns": f.timestamp_ns} for f in sc.frames]}, arrs)
    cs.append(Case("arr-scalar-lidar", scalar, field="frames[0].lidar"))
    # ---------------------------------------------------------------- JSON form (16)
    deep = b"[" * 100_000 + b"]" * 100_000
    cs += [
        Case("json-nested-100k", deep, wire.JSON, 422, "body"),
        Case("json-nested-100k-in-field", b'{"frames": ' + deep + b"}", wire.JSON, 422, "body"),
        Case("json-timestamp-1e400", _j(_json_scene()).replace(b'"timestamp_ns": 0', b'"timestamp_ns": 1e400'),
             wire.JSON, 422, "timestamp_ns"),
        Case("json-timestamp-5000-digits", _j(_json_scene()).replace(b'"timestamp_ns": 0', b'"timestamp_ns": ' + b"9" * 5000),
             wire.JSON, 422, "timestamp_ns"),
        Case("json-period-string", _j({**_json_scene(), "sensor_period_s": "fast"}), wire.JSON, 422, "sensor_period_s"),
        Case("json-period-list", _j({**_json_scene(), "sensor_period_s": [0.1, 0.1]}), wire.JSON, 422, "sensor_period_s"),
        Case("json-period-negative", _j({**_json_scene(), "sensor_period_s": -0.1}), wire.JSON, 422, "sensor_period_s"),
        Case("json-hz-tiny", _j({**_json_scene(), "sensor_hz": 2.6e-195}), wire.JSON, 422, "sensor_hz"),
        Case("json-not-object", b"[1, 2, 3]", wire.JSON, 422, "body"),
        Case("json-invalid", b'{"frames": [', wire.JSON, 422, "body"),
        Case("json-not-utf8", b'{"frames": "\xff\xfe"}', wire.JSON, 422, "body"),
        Case("json-lidar-strings", _j(_json_scene(lidar=[["a", "b", "c"]])), wire.JSON, 422, "lidar"),
        Case("json-ragged-rows", _j(_json_scene(lidar=[[1, 2, 3], [1, 2]])), wire.JSON, 422, "lidar"),
        Case("json-coordinate-1e30", _j(_json_scene(lidar=[[1e30, 0, 0]] + _json_scene()["frames"][0]["lidar"][1:])),
             wire.JSON, 422, "lidar"),
        Case("json-z-3000m", _j(_json_scene(lidar=[[1, 0, 3000]] + _json_scene()["frames"][0]["lidar"][1:])),
             wire.JSON, 422, "lidar"),
        Case("json-nan-literal", _j(_json_scene()).replace(b'"lidar": [[', b'"lidar": [[NaN, ', 1), wire.JSON, 422,
             "lidar"),
        Case("json-over-limit", b'{"frames": []}' + b" " * (9 << 20), wire.JSON, 413, "body"),
    ]
    # ---------------------------------------------------------------- batch source form (13)
    outside = tmp / "outside"
    outside.mkdir()
    write_scene(moving_car_scene(), outside / "secret.h5")
    link = data_root / "escape.h5"
    if not link.exists():
        link.symlink_to(outside / "secret.h5")
    (data_root / "linkdir").mkdir(exist_ok=True)
    dlink = data_root / "linkdir" / "escape.h5"
    if not dlink.exists():
        dlink.symlink_to(outside / "secret.h5")

    def src(doc, status=422, fld="source", cid=None):
        return Case(cid, _j(doc), wire.JSON, status, fld, path="/v1/jobs")

    cs += [
        src({"source": str(data_root / "good.h5"), "estimator": ["rigid"]}, 422, "estimator", "src-list-estimator"),
        src({"source": str(data_root / "good.h5"), "estimator": {"x": 1}}, 422, "estimator", "src-dict-estimator"),
        src({"source": str(data_root / "good.h5"), "eval_preset": 7}, 422, "eval_preset", "src-int-preset"),
        src({"source": str(data_root) + "/good\x00.h5"}, 422, "source", "src-nul-byte"),
        src({"source": "/" + "a" * 5000}, 422, "source", "src-over-long"),
        src({"source": str(data_root / ("b" * 300))}, 422, "source", "src-long-component"),
        src({"source": "/etc/passwd"}, 403, "source", "src-outside-root"),
        src({"source": str(link)}, 403, "source", "src-symlink-escape"),
        src({"source": str(data_root / "linkdir")}, 403, "source", "src-symlink-in-dir"),
        src({"source": str(data_root / ".." / ".." / "etc")}, 403, "source", "src-dotdot"),
        src({"source": "http://example.com/x.h5"}, 422, "source", "src-http-scheme"),
        src({"source": ["a", "b"]}, 422, "source", "src-list"),
        src({"source": str(data_root / "good.h5"), "sensor_hz": "10"}, 422, "sensor_hz", "src-hz-string"),
        src({"source": str(data_root / "good.h5"), "response_encoding": ["x"]}, 422, "response_encoding",
            "src-encoding-list"),
        src({"source": str(data_root / "good.h5"), "bogus": 1}, 422, "bogus", "src-unknown-field"),
    ]
    # ---------------------------------------------------------------- query parameters (10)
    good = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
    for cid, params, fld in [("q-hz-zero", {"sensor_hz": 0}, "sensor_hz"), ("q-hz-negative", {"sensor_hz": -1}, "sensor_hz"),
                             ("q-hz-tiny", {"sensor_hz": 2.6e-195}, "sensor_hz"), ("q-hz-text", {"sensor_hz": "abc"}, "sensor_hz"),
                             ("q-hz-1e400", {"sensor_hz": "1e400"}, "sensor_hz"), ("q-wait-negative", {"wait": -1}, "wait"),
                             ("q-wait-huge", {"wait": 1e9}, "wait"), ("q-estimator-unknown", {"estimator": "magic"}, "estimator"),
                             ("q-preset-unknown", {"eval_preset": "mars"}, "eval_preset"),
                             ("q-name-over-long", {"name": "n" * 500}, "name")]:
        cs.append(Case(cid, good, params=params, field=fld))
    cs.append(Case("q-item-negative", b"", None, 422, "item", "/v1/jobs/" + "0" * 32 + "/result", "GET",
                   {"item": -1}))
    # ---------------------------------------------------------------- headers (10)
    cs += [
        Case("h-no-content-type", good, None, 415, "Content-Type"),
        Case("h-unsupported-type", good, "image/png", 415, "Content-Type"),
        Case("h-no-key", good, headers={}, status=401, field="X-API-Key"),
        Case("h-wrong-key", good, headers={"X-API-Key": "nope"}, status=403, field="X-API-Key"),
        Case("h-wrong-bearer", good, headers={"Authorization": "Bearer nope"}, status=403, field="X-API-Key"),
        Case("h-idempotency-non-ascii", good, headers={**A, "Idempotency-Key": "cl\xe9".encode("latin-1")}, status=422,
             field="Idempotency-Key"),
        Case("h-idempotency-too-long", good, headers={**A, "Idempotency-Key": "k" * 300}, status=422,
             field="Idempotency-Key"),
        Case("h-content-length-over-limit", b"", wire.ARRAYS, 413, "body",
             headers={**A, "Content-Length": str(1 << 40)}),
        Case("h-job-id-traversal", b"", None, 404, None, "/v1/jobs/..%2F..%2Fetc%2Fpasswd", "GET"),
        Case("h-job-id-unknown", b"", None, 404, "job_id", "/v1/jobs/" + "f" * 32, "GET"),
    ]
    return cs


MODES = ["embedded"] + (["celery"] if REDIS is not None else [])


@pytest.fixture(scope="module", params=MODES)
def service(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"corpus-{request.param}")
    env = {"HIMO_API_KEYS": f"{KEY_A},{KEY_B}", "HIMO_ESTIMATOR": "none", "HIMO_MAX_JSON_BYTES": str(8 << 20),
           "HIMO_DECODE_TIMEOUT_S": "60"}
    c = Cluster(tmp, env=env, embedded=request.param == "embedded")
    write_scene(moving_car_scene(), tmp / "data" / "good.h5")
    try:
        if request.param == "celery":
            c.redis.start()
        c.start_api()
        if request.param == "celery":
            c.start_worker("a")
            c.start_worker("b")
            c.ready(2)
        else:
            c.ready(0)
        c.cases = {cs.id: cs for cs in _cases(tmp, tmp / "data")}
        yield c
    except BaseException:
        print(c.logs())
        raise
    finally:
        c.stop()


class _Raw:
    """The parts of a response the checks read, from http.client (which sends a declared
    Content-Length without the body, as a hostile client would)."""

    def __init__(self, status: int, headers, body: bytes) -> None:
        self.status_code, self.headers, self.content = status, {k.lower(): v for k, v in headers}, body
        self.text = body.decode("utf-8", "replace")

    def json(self):
        return json.loads(self.content)


def _send(url: str, cs: Case):
    headers = dict(cs.headers)
    if cs.ct is not None:
        headers["Content-Type"] = cs.ct
    if "Content-Length" in headers:
        import http.client

        host, port = url.split("//")[1].split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=120)
        try:
            conn.putrequest(cs.method, cs.path)
            for k, v in headers.items():
                conn.putheader(k, v)
            conn.endheaders()
            resp = conn.getresponse()
            return _Raw(resp.status, resp.getheaders(), resp.read())
        finally:
            conn.close()
    with httpx.Client(timeout=120) as client:
        return client.request(cs.method, url + cs.path, params=cs.params, headers=headers,
                              content=cs.body if cs.method == "POST" else None)


def _good_request(url: str) -> None:
    body = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
    r = httpx.post(url + "/v1/undistort", params={"wait": 120}, content=body,
                   headers={**A, "Content-Type": wire.ARRAYS}, timeout=180)
    assert r.status_code == 200, r.text
    frames, _ = wire.decode_result(r.content, wire.ARRAYS)
    assert len(frames) == 2


def _case_ids() -> list[str]:
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"himo-corpus-ids-{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "data").mkdir(exist_ok=True)
    import shutil

    try:
        return [c.id for c in _cases(tmp, tmp / "data")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


CASE_IDS = _case_ids()


def test_corpus_has_at_least_60_cases():
    assert len(CASE_IDS) >= 60 and len(set(CASE_IDS)) == len(CASE_IDS)


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_bad_input_is_a_clear_4xx_and_the_server_stays_healthy(service, case_id):
    cs = service.cases[case_id]
    for rnd in range(ROUNDS):
        r = _send(service.url, cs)
        assert r.status_code == cs.status, (rnd, r.status_code, r.text[:500])
        assert r.headers["content-type"].startswith("application/problem+json"), r.headers
        prob = r.json()
        if cs.field is not None:
            assert cs.field in (prob.get("field") or ""), (prob, cs.field)
        assert prob.get("detail") and prob.get("fix") is not None
        assert httpx.get(service.url + "/healthz", timeout=30).status_code == 200
        assert httpx.get(service.url + "/v1/estimators", headers=A, timeout=30).status_code == 200
    _good_request(service.url)


def test_hdf5_that_crashed_the_process_five_rounds_then_good_requests(service, tmp_path):
    """The reported hang: array-valued root attributes took 5 of 8 processes down for good."""
    make = H5_CASES["array_attr"][0]
    bad = make(tmp_path).read_bytes()
    for _ in range(ROUNDS):
        r = httpx.post(service.url + "/v1/undistort", content=bad, timeout=120,
                       headers={**A, "Content-Type": wire.HDF5}, params={"sensor_hz": 10})
        assert r.status_code == 422 and r.json()["field"] == "@foo"
        _good_request(service.url)


def test_rejected_uploads_leave_nothing_in_the_store(service, tmp_path):
    """Uploads are written to the store while the sandbox decodes them: a rejected one (422 here)
    is discarded, no staged key and no blob of its bytes stays behind."""
    if service.embedded:
        pytest.skip("the in-memory store: checked by the store contract tests")
    bad = H5_CASES["array_attr"][0](tmp_path).read_bytes()
    r = httpx.post(service.url + "/v1/undistort", content=bad, timeout=120,
                   headers={**A, "Content-Type": wire.HDF5}, params={"sensor_hz": 10})
    assert r.status_code == 422
    rc = service.redis.client()
    assert not rc.exists(f"himo:blob:{hashlib.sha256(bad).hexdigest()}")
    assert until(lambda: not list(rc.scan_iter("himo:blobstage:*")), 60, "staged uploads discarded")


def test_decode_failures_are_counted_in_metrics(service):
    text = httpx.get(service.url + "/metrics", timeout=30).text
    reasons = {line.split('reason="')[1].split('"')[0] for line in text.splitlines()
               if line.startswith("himo_validation_failures_total{")}
    assert {"invalid", "format"} <= reasons, reasons


def test_tenant_isolation(service):
    B = {"X-API-Key": KEY_B}
    body = wire.encode_scene(moving_car_scene(), wire.ARRAYS)
    r = httpx.post(service.url + "/v1/jobs", content=body, timeout=120,
                   headers={**A, "Content-Type": wire.ARRAYS, "Idempotency-Key": "tenant-test-1"})
    assert r.status_code == 202
    jid = r.json()["id"]
    until(lambda: httpx.get(f"{service.url}/v1/jobs/{jid}", headers=A).json()["state"] == "succeeded", 180, "job")
    for method, path in (("GET", f"/v1/jobs/{jid}"), ("GET", f"/v1/jobs/{jid}/result"), ("DELETE", f"/v1/jobs/{jid}")):
        rb = httpx.request(method, service.url + path, headers=B, timeout=30)
        assert rb.status_code == 404, (method, path, rb.text)
    rb = httpx.post(service.url + "/v1/jobs", content=body, timeout=120,
                    headers={**B, "Content-Type": wire.ARRAYS, "Idempotency-Key": "tenant-test-1"})
    assert rb.status_code == 202 and rb.json()["id"] != jid
    assert httpx.get(f"{service.url}/v1/jobs/{jid}/result", headers=A, timeout=30).status_code == 200
