"""A small Python client of the REST API (used by ``himo submit``, the tests and the benchmark).

    from services.client import HimoClient
    c = HimoClient("http://localhost:8000", api_key=None)
    res = c.undistort_scene(scene)                                # Scene (or .h5 bytes) in, SceneResult out
    data, info = c.undistort(open("scene.h5", "rb").read())      # HDF5 in, HDF5 result out
    job = c.submit_path("/data/logs")                            # a batch job over server-side scenes
    job = c.wait(job["id"]); res = c.result(job["id"], item=0)
    h5, job = c.autolabel(open("scene.h5", "rb").read(), preset="av2")   # the labelled scene (HDF5)
    job = c.submit_path("/data/logs", task="autolabel", preset="av2")  # autolabel a batch
"""

from __future__ import annotations

import json
import time
from typing import Optional
from urllib.parse import urlencode

import urllib3

from himo_lib.io import wire
from himo_lib.types import Scene, SceneResult


class HimoAPIError(Exception):
    """A non-success answer; ``status`` and the RFC 9457 ``problem`` body."""

    def __init__(self, status: int, problem: dict) -> None:
        self.status, self.problem = status, problem
        field = problem.get("field")
        msg = f"HTTP {status}: " + (f"{field}: " if field else "") + str(problem.get("detail") or problem)
        if problem.get("fix"):
            msg += f" (fix: {problem['fix']})"
        super().__init__(msg)


class Response:
    """Status, headers (lower-case keys) and body of one answer."""

    def __init__(self, r: urllib3.BaseHTTPResponse) -> None:
        self.status_code = r.status
        self.headers = {k.lower(): v for k, v in r.headers.items()}
        self.content = r.data

    def json(self):
        return json.loads(self.content)


def result_from_bytes(data: bytes, content_type: str = wire.ARRAYS) -> SceneResult:
    """A result body of the API (binary arrays, JSON or HDF5) as a :class:`SceneResult` (its report,
    when the server scored it, in ``timings_s["report"]``)."""
    result, report = wire.result_from_bytes(data, wire.encoding_for(content_type))
    if report is None:
        return result
    return SceneResult(scene_id=result.scene_id, estimator=result.estimator, sensor_period_s=result.sensor_period_s,
                       frames=result.frames, timings_s={**result.timings_s, "report": report})


class HimoClient:
    """Thread-safe (a connection pool). urllib3 rather than httpx: it moves the 30–45 MB bodies of
    a 5-frame scene in about half the time (measured on loopback)."""

    def __init__(self, url: str, *, api_key: Optional[str] = None, timeout: float = 660.0,
                 pool_size: int = 16) -> None:
        self.url = url.rstrip("/")
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self.http = urllib3.PoolManager(maxsize=pool_size, timeout=urllib3.Timeout(connect=10, read=timeout),
                                        retries=False)

    def close(self) -> None:
        self.http.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def request(self, method: str, path: str, *, params: Optional[dict] = None, body: Optional[bytes] = None,
                headers: Optional[dict] = None) -> Response:
        url = self.url + path
        if params:
            url += "?" + urlencode({k: (str(v).lower() if isinstance(v, bool) else v) for k, v in params.items()},
                                   doseq=True)  # a list value repeats the parameter (option=a&option=b)
        r = Response(self.http.request(method, url, body=body, headers={**self.headers, **(headers or {})}))
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"detail": r.content[:500].decode(errors="replace")}
            raise HimoAPIError(r.status_code, problem if isinstance(problem, dict) else {"detail": problem})
        return r

    @staticmethod
    def _body(scene_or_bytes, encoding: Optional[str]) -> tuple[bytes, str]:
        if isinstance(scene_or_bytes, Scene):
            enc = encoding or wire.ARRAYS
            return wire.encode_scene(scene_or_bytes, enc), enc
        return bytes(scene_or_bytes), encoding or wire.HDF5

    def undistort(self, scene_or_bytes, *, encoding: Optional[str] = None, accept: Optional[str] = None,
                  estimator: Optional[str] = None, sensor_hz: Optional[float] = None, wait: float = 600.0,
                  poll_s: float = 0.2, eval_preset: Optional[str] = None,
                  metrics: Optional[bool] = None) -> tuple[bytes, dict]:
        """POST /v1/undistort; follows a 202 until the job finishes. Returns (result bytes, headers)."""
        body, enc = self._body(scene_or_bytes, encoding)
        params = {k: v for k, v in {"estimator": estimator, "sensor_hz": sensor_hz, "wait": wait,
                                    "eval_preset": eval_preset, "metrics": metrics}.items() if v is not None}
        r = self.request("POST", "/v1/undistort", params=params, body=body,
                         headers={"Content-Type": enc, "Accept": accept or enc})
        if r.status_code == 202:
            job_id = r.json()["id"]
            self.wait(job_id, poll_s=poll_s)
            r = self.request("GET", f"/v1/jobs/{job_id}/result")
        return r.content, r.headers

    def undistort_scene(self, scene_or_bytes, *, estimator: Optional[str] = None, sensor_hz: Optional[float] = None,
                        options: Optional[dict] = None, wait: float = 600.0, poll_s: float = 0.2) -> SceneResult:
        """Undistort and decode: a :class:`~himo_lib.types.Scene` (sent as binary arrays) or the
        bytes of an .h5 scene in, a :class:`~himo_lib.types.SceneResult` out (``timings_s`` and, when
        the server scored it, ``timings_s["report"]``). ``options``: estimator options, checked by
        the server like ``himo undistort -O``."""
        body, enc = self._body(scene_or_bytes, None)
        params = {k: v for k, v in {"estimator": estimator, "sensor_hz": sensor_hz, "wait": wait}.items()
                  if v is not None}
        if options:
            params["option"] = [f"{k}={'true' if v is True else 'false' if v is False else v}"
                                for k, v in options.items()]
        r = self.request("POST", "/v1/undistort", params=params, body=body,
                         headers={"Content-Type": enc, "Accept": wire.ARRAYS})
        if r.status_code == 202:
            job_id = r.json()["id"]
            self.wait(job_id, poll_s=poll_s)
            r = self.request("GET", f"/v1/jobs/{job_id}/result", headers={"Accept": wire.ARRAYS})
        return result_from_bytes(r.content, r.headers.get("content-type", wire.ARRAYS))

    def submit(self, scene_or_bytes, *, encoding: Optional[str] = None, estimator: Optional[str] = None,
               sensor_hz: Optional[float] = None, idempotency_key: Optional[str] = None,
               accept: Optional[str] = None) -> dict:
        body, enc = self._body(scene_or_bytes, encoding)
        headers = {"Content-Type": enc, "Accept": accept or enc}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        params = {k: v for k, v in {"estimator": estimator, "sensor_hz": sensor_hz}.items() if v is not None}
        return self.request("POST", "/v1/jobs", params=params, body=body, headers=headers).json()

    def submit_autolabel(self, scene_or_bytes, *, preset: Optional[str] = None, label_fn: Optional[str] = None,
                         encoding: Optional[str] = None, sensor_hz: Optional[float] = None,
                         name: Optional[str] = None, idempotency_key: Optional[str] = None) -> dict:
        """POST /v1/jobs?task=autolabel with a scene upload; returns the job (202)."""
        body, enc = self._body(scene_or_bytes, encoding)
        headers = {"Content-Type": enc}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        params = {k: v for k, v in {"task": "autolabel", "preset": preset, "label_fn": label_fn,
                                    "sensor_hz": sensor_hz, "name": name}.items() if v is not None}
        return self.request("POST", "/v1/jobs", params=params, body=body, headers=headers).json()

    def autolabel(self, scene_or_bytes, *, timeout: float = 3600.0, poll_s: float = 0.2, **params) -> tuple[bytes, dict]:
        """Autolabel a scene and wait: (the labelled scene as HDF5 bytes, the finished job). A job
        that failed raises :class:`HimoAPIError` with its problem (e.g. 422 naming the field)."""
        job = self.submit_autolabel(scene_or_bytes, **params)
        job = self.wait(job["id"], timeout=timeout, poll_s=poll_s)
        return self.result(job["id"]), job

    def submit_path(self, source: str, *, idempotency_key: Optional[str] = None, **params) -> dict:
        headers = {"Content-Type": "application/json"}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        return self.request("POST", "/v1/jobs", body=json.dumps({"source": source, **params}).encode(),
                            headers=headers).json()

    def job(self, job_id: str) -> dict:
        return self.request("GET", f"/v1/jobs/{job_id}").json()

    def wait(self, job_id: str, *, timeout: float = 3600.0, poll_s: float = 0.2) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            j = self.job(job_id)
            if j["state"] in ("succeeded", "failed", "cancelled"):
                return j
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {j['state']} after {timeout} s")
            time.sleep(poll_s)

    def result(self, job_id: str, item: Optional[int] = None) -> bytes:
        params = {"item": item} if item is not None else None
        return self.request("GET", f"/v1/jobs/{job_id}/result", params=params).content

    def cancel(self, job_id: str) -> dict:
        return self.request("DELETE", f"/v1/jobs/{job_id}").json()

    def ready(self) -> tuple[bool, dict]:
        r = Response(self.http.request("GET", self.url + "/readyz", headers=self.headers))
        return r.status_code == 200, r.json()
