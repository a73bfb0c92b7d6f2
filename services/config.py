"""Service settings, from the environment (12-factor) with safe defaults; CLI flags override.

=============================  ==============  ==================================================
variable                       default         meaning
=============================  ==============  ==================================================
HIMO_REDIS_URL                 (unset)         broker + job store; unset = embedded mode (in-process)
HIMO_API_KEYS                  (unset)         comma-separated API keys; set = /v1 needs X-API-Key
HIMO_MAX_BODY_BYTES            536870912       request body limit (413 above it)
HIMO_MAX_JSON_BYTES            8388608         JSON bodies are for small requests only
HIMO_DATA_ROOTS                (unset)         colon-separated dirs batch jobs may read server-side
HIMO_BLOB_TTL_S                3600            inputs and intermediate arrays in Redis
HIMO_RESULT_TTL_S              86400           results and job records
HIMO_ESTIMATOR                 rigid           default estimator (loaded by every worker at start)
HIMO_MAX_ATTEMPTS              3               executions of one stage before the job is dead-lettered
HIMO_TASK_TIME_LIMIT_S         3600            hard limit per stage task (soft limit 30 s earlier)
HIMO_AUTOLABEL_TIME_LIMIT_S    (unset)         hard limit of an autolabel task (one whole scene); unset = the above
HIMO_VISIBILITY_TIMEOUT_S      7200            Redis redelivery of unacked tasks (> time limit)
HIMO_RESTORE_INTERVAL_S        10              how often workers sweep for unacked tasks to redeliver
HIMO_EMBEDDED_WORKERS          2               embedded mode: job threads
HIMO_MAX_QUEUED                256             jobs waiting before new ones get 503 + Retry-After
HIMO_WAIT_MAX_S                600             longest ?wait= on POST /v1/undistort
HIMO_WORKER_READY_FILE         /tmp/himo-worker-ready   touched by a ready worker child
HIMO_PROTECT_OPS               0               1 = /metrics, /docs, /openapi.json also need an API key
HIMO_RATE_PER_KEY              0               requests per second per API key on /v1 (0 = unlimited)
HIMO_RATE_BURST                20              token-bucket burst of the per-key rate limit
HIMO_MAX_ACTIVE_PER_KEY        0               jobs a key may have queued/running at once (0 = unlimited)
HIMO_MAX_BLOB_BYTES_PER_JOB    1073741824      claim-check bytes one job may hold in Redis (413 above it)
HIMO_DECODE_TIMEOUT_S          60              wall-clock limit of one upload's decoding (sandbox process)
HIMO_DECODE_MEMORY_BYTES       8589934592      address-space limit of the decoding sandbox process
HIMO_HEADER_TIMEOUT_S          15              slow clients: seconds to send request headers / between body reads
HIMO_GRPC_TLS_CERT             (unset)         PEM server certificate chain; set with _KEY = gRPC over TLS
HIMO_GRPC_TLS_KEY              (unset)         PEM private key of that certificate
HIMO_GRPC_TLS_CLIENT_CA        (unset)         PEM CA bundle; set = mutual TLS (client certificates required)
HIMO_GRPC_REFLECTION           0               1 = serve gRPC server reflection
=============================  ==============  ==================================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Optional

QUEUE_CPU = "himo.cpu"
QUEUE_FLOW = "himo.flow"
QUEUE_AUTOLABEL = "himo.autolabel"
#: the undistort pipeline's queues: /readyz needs a consumer of each
QUEUES = (QUEUE_CPU, QUEUE_FLOW)
#: what a worker consumes by default: the pipeline's queues and the autolabel queue (its tasks run a
#: whole scene, minutes for a long log: a queue of their own keeps them from delaying the short
#: ground/compensate/metrics stages queued behind them, and lets them be scaled on their own)
WORKER_QUEUES = (QUEUE_CPU, QUEUE_FLOW, QUEUE_AUTOLABEL)


def _int(name: str, default: int) -> int:
    v = os.environ.get(name)
    return int(v) if v not in (None, "") else default


def _bool(name: str, default: bool) -> bool:
    v = os.environ.get(name)
    if v in (None, ""):
        return default
    return v.strip().lower() in ("1", "true", "yes", "on")


@dataclass(frozen=True)
class Settings:
    redis_url: Optional[str] = None
    api_keys: tuple[str, ...] = ()
    max_body_bytes: int = 512 << 20
    max_json_bytes: int = 8 << 20
    data_roots: tuple[str, ...] = ()
    blob_ttl_s: int = 3600
    result_ttl_s: int = 86400
    estimator: str = "rigid"
    max_attempts: int = 3
    task_time_limit_s: int = 3600
    autolabel_time_limit_s: int = 0  # 0: task_time_limit_s
    visibility_timeout_s: int = 7200
    restore_interval_s: int = 10
    embedded_workers: int = 2
    max_queued: int = 256
    wait_max_s: float = 600.0
    worker_ready_file: str = "/tmp/himo-worker-ready"
    protect_ops: bool = False
    rate_per_key: float = 0.0
    rate_burst: int = 20
    max_active_per_key: int = 0
    max_blob_bytes_per_job: int = 1 << 30
    decode_timeout_s: float = 60.0
    decode_memory_bytes: int = 8 << 30
    header_timeout_s: float = 15.0
    grpc_tls_cert: Optional[str] = None
    grpc_tls_key: Optional[str] = None
    grpc_tls_client_ca: Optional[str] = None
    grpc_reflection: bool = False
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_env(cls, **overrides) -> "Settings":
        keys = tuple(k.strip() for k in os.environ.get("HIMO_API_KEYS", "").split(",") if k.strip())
        roots = tuple(r for r in os.environ.get("HIMO_DATA_ROOTS", "").split(":") if r)
        s = cls(redis_url=os.environ.get("HIMO_REDIS_URL") or None, api_keys=keys,
                max_body_bytes=_int("HIMO_MAX_BODY_BYTES", cls.max_body_bytes),
                max_json_bytes=_int("HIMO_MAX_JSON_BYTES", cls.max_json_bytes),
                data_roots=roots,
                blob_ttl_s=_int("HIMO_BLOB_TTL_S", cls.blob_ttl_s),
                result_ttl_s=_int("HIMO_RESULT_TTL_S", cls.result_ttl_s),
                estimator=os.environ.get("HIMO_ESTIMATOR", cls.estimator),
                max_attempts=_int("HIMO_MAX_ATTEMPTS", cls.max_attempts),
                task_time_limit_s=_int("HIMO_TASK_TIME_LIMIT_S", cls.task_time_limit_s),
                autolabel_time_limit_s=_int("HIMO_AUTOLABEL_TIME_LIMIT_S", cls.autolabel_time_limit_s),
                visibility_timeout_s=_int("HIMO_VISIBILITY_TIMEOUT_S", cls.visibility_timeout_s),
                restore_interval_s=_int("HIMO_RESTORE_INTERVAL_S", cls.restore_interval_s),
                embedded_workers=_int("HIMO_EMBEDDED_WORKERS", cls.embedded_workers),
                max_queued=_int("HIMO_MAX_QUEUED", cls.max_queued),
                wait_max_s=float(os.environ.get("HIMO_WAIT_MAX_S", cls.wait_max_s)),
                worker_ready_file=os.environ.get("HIMO_WORKER_READY_FILE", cls.worker_ready_file),
                protect_ops=_bool("HIMO_PROTECT_OPS", cls.protect_ops),
                rate_per_key=float(os.environ.get("HIMO_RATE_PER_KEY") or cls.rate_per_key),
                rate_burst=_int("HIMO_RATE_BURST", cls.rate_burst),
                max_active_per_key=_int("HIMO_MAX_ACTIVE_PER_KEY", cls.max_active_per_key),
                max_blob_bytes_per_job=_int("HIMO_MAX_BLOB_BYTES_PER_JOB", cls.max_blob_bytes_per_job),
                decode_timeout_s=float(os.environ.get("HIMO_DECODE_TIMEOUT_S") or cls.decode_timeout_s),
                decode_memory_bytes=_int("HIMO_DECODE_MEMORY_BYTES", cls.decode_memory_bytes),
                header_timeout_s=float(os.environ.get("HIMO_HEADER_TIMEOUT_S") or cls.header_timeout_s),
                grpc_tls_cert=os.environ.get("HIMO_GRPC_TLS_CERT") or None,
                grpc_tls_key=os.environ.get("HIMO_GRPC_TLS_KEY") or None,
                grpc_tls_client_ca=os.environ.get("HIMO_GRPC_TLS_CLIENT_CA") or None,
                grpc_reflection=_bool("HIMO_GRPC_REFLECTION", cls.grpc_reflection))
        return replace(s, **{k: v for k, v in overrides.items() if v is not None})

    def time_limit_s(self, stage: str) -> int:
        """The hard time limit of one task of ``stage`` (an autolabel task labels a whole scene)."""
        if stage == "autolabel" and self.autolabel_time_limit_s > 0:
            return self.autolabel_time_limit_s
        return self.task_time_limit_s


def soft_time_limit_s(hard: int) -> int:
    """The soft limit that goes with a hard one: 30 s earlier, or 80 % of short limits."""
    return max(1, hard - 30) if hard > 60 else max(1, int(hard * 0.8))
