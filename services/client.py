"""A small Python client of the REST API (used by ``himo submit``, the tests and the benchmark).

    from services.client import HimoClient
    c = HimoClient("http://localhost:8000", api_key=None)
    data, info = c.undistort(open("scene.h5", "rb").read())      # HDF5 in, HDF5 result out
    job = c.submit_path("/data/logs")                            # a batch job over server-side scenes
    job = c.wait(job["id"]); res = c.result(job["id"], item=0)
"""

from __future__ import annotations

import time
from typing import Optional

import httpx

from himo_lib import wire
from himo_lib.types import Scene


class HimoAPIError(Exception):
    """A non-success answer; ``status`` and the RFC 9457 ``problem`` body."""

    def __init__(self, status: int, problem: dict) -> None:
        self.status, self.problem = status, problem
        field = problem.get("field")
        msg = f"HTTP {status}: " + (f"{field}: " if field else "") + str(problem.get("detail") or problem)
        if problem.get("fix"):
            msg += f" (fix: {problem['fix']})"
        super().__init__(msg)


class HimoClient:
    def __init__(self, url: str, *, api_key: Optional[str] = None, timeout: float = 660.0,
                 client: Optional[httpx.Client] = None) -> None:
        self.url = url.rstrip("/")
        headers = {"X-API-Key": api_key} if api_key else {}
        self.http = client or httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @staticmethod
    def _check(r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                body = r.json()
            except ValueError:
                body = {"detail": r.text[:500]}
            raise HimoAPIError(r.status_code, body if isinstance(body, dict) else {"detail": body})
        return r

    @staticmethod
    def _body(scene_or_bytes, encoding: Optional[str]) -> tuple[bytes, str]:
        if isinstance(scene_or_bytes, Scene):
            enc = encoding or wire.ARRAYS
            return wire.encode_scene(scene_or_bytes, enc), enc
        return bytes(scene_or_bytes), encoding or wire.HDF5

    def undistort(self, scene_or_bytes, *, encoding: Optional[str] = None, accept: Optional[str] = None,
                  estimator: Optional[str] = None, sensor_hz: Optional[float] = None, wait: float = 600.0,
                  poll_s: float = 0.2, eval_preset: Optional[str] = None) -> tuple[bytes, dict]:
        """POST /v1/undistort; follows a 202 until the job finishes. Returns (result bytes, headers)."""
        body, enc = self._body(scene_or_bytes, encoding)
        params = {k: v for k, v in {"estimator": estimator, "sensor_hz": sensor_hz, "wait": wait,
                                    "eval_preset": eval_preset}.items() if v is not None}
        headers = {"Content-Type": enc, "Accept": accept or enc}
        r = self._check(self.http.post("/v1/undistort", content=body, params=params, headers=headers))
        if r.status_code == 202:
            job_id = r.json()["id"]
            self.wait(job_id, poll_s=poll_s)
            r = self._check(self.http.get(f"/v1/jobs/{job_id}/result"))
        return r.content, dict(r.headers)

    def submit(self, scene_or_bytes, *, encoding: Optional[str] = None, estimator: Optional[str] = None,
               sensor_hz: Optional[float] = None, idempotency_key: Optional[str] = None,
               accept: Optional[str] = None) -> dict:
        body, enc = self._body(scene_or_bytes, encoding)
        headers = {"Content-Type": enc, "Accept": accept or enc}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        params = {k: v for k, v in {"estimator": estimator, "sensor_hz": sensor_hz}.items() if v is not None}
        return self._check(self.http.post("/v1/jobs", content=body, params=params, headers=headers)).json()

    def submit_path(self, source: str, *, idempotency_key: Optional[str] = None, **params) -> dict:
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._check(self.http.post("/v1/jobs", json={"source": source, **params}, headers=headers)).json()

    def job(self, job_id: str) -> dict:
        return self._check(self.http.get(f"/v1/jobs/{job_id}")).json()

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
        params = {"item": item} if item is not None else {}
        return self._check(self.http.get(f"/v1/jobs/{job_id}/result", params=params)).content

    def cancel(self, job_id: str) -> dict:
        return self._check(self.http.delete(f"/v1/jobs/{job_id}")).json()

    def ready(self) -> tuple[bool, dict]:
        r = self.http.get("/readyz")
        return r.status_code == 200, r.json()
