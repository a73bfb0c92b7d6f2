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
HIMO_ESTIMATOR_OPTIONS         (unset)         that estimator's options, KEY=VALUE,... (e.g. threads=1); a request's own win
HIMO_MODEL                     (shipped)       the seflowpp model file served (.onnx or .pt); default the shipped compact model if present
HIMO_MODEL_BACKEND             auto            auto|onnx|torch: how workers run that model (auto: ONNX Runtime for .onnx)
HIMO_MAX_ATTEMPTS              3               executions of one stage before the job is dead-lettered
HIMO_TASK_TIME_LIMIT_S         3600            hard limit per stage task (soft limit 30 s earlier)
HIMO_AUTOLABEL_TIME_LIMIT_S    (unset)         hard limit of an autolabel task (one whole scene); unset = the above
HIMO_VISIBILITY_TIMEOUT_S      7200            Redis redelivery of unacked tasks (> every task time limit: checked)
HIMO_ALLOW_SHORT_VISIBILITY    0               1 = allow a visibility timeout <= a time limit (tests' fast redelivery)
HIMO_RESTORE_INTERVAL_S        10              how often workers sweep for unacked tasks to redeliver
HIMO_CONSUMER_STALL_S          60              a worker idle this long while its queues hold tasks restarts its Celery process (0 = never)
HIMO_RECONCILE_INTERVAL_S      60              API: how often to look for accepted items no task will run (sent again after 2 looks; 0 = never)
HIMO_FUSE_STAGES               1               a worker runs the next stage itself when it consumes its queue
HIMO_EMBEDDED_WORKERS          2               embedded mode: job threads
HIMO_MAX_QUEUED                256             jobs waiting before new ones get 503 + Retry-After
HIMO_WAIT_MAX_S                600             longest ?wait= on POST /v1/undistort
HIMO_WORKER_READY_FILE         /tmp/himo-worker-ready   touched by a ready worker child
HIMO_PROTECT_OPS               0               1 = /metrics, /docs, /openapi.json also need an API key
HIMO_RATE_PER_KEY              0               requests per second per API key on /v1 (0 = unlimited)
HIMO_RATE_BURST                20              token-bucket burst of the per-key rate limit
HIMO_MAX_ACTIVE_PER_KEY        0               jobs a key may have queued/running at once (0 = unlimited)
HIMO_MAX_BLOB_BYTES_PER_JOB    1073741824      claim-check bytes one job may hold in Redis, as stored (large blobs LZ4-framed; 413 above it)
HIMO_DECODE_TIMEOUT_S          60              wall-clock limit of one upload's decoding (sandbox process)
HIMO_DECODE_MEMORY_BYTES       8589934592      address-space limit of the decoding sandbox process
HIMO_HEADER_TIMEOUT_S          15              slow clients: seconds to send request headers / between body reads
HIMO_GRPC_TLS_CERT             (unset)         PEM server certificate chain; set with _KEY = gRPC over TLS
HIMO_GRPC_TLS_KEY              (unset)         PEM private key of that certificate
HIMO_GRPC_TLS_CLIENT_CA        (unset)         PEM CA bundle; set = mutual TLS (client certificates required)
HIMO_GRPC_REFLECTION           0               1 = serve gRPC server reflection
HIMO_GRPC_SESSIONS             auto            redis|memory|auto: stream sessions in Redis resume on any replica (auto: redis when HIMO_REDIS_URL is set)
HIMO_MALLOC_TUNE               1               glibc keeps freed memory for the next request (services/malloc.py); 0 = glibc's defaults
HIMO_MALLOC_PRETOUCH_MB        256             MiB of heap faulted in at start, so the first requests pay no first touch (services/malloc.py); 0 = off
=============================  ==============  ==================================================

:meth:`Settings.validate` checks every value (sizes and limits positive, the visibility timeout above
every task time limit, a known estimator, a model file that exists and a known model backend; the gRPC
server checks its TLS files itself) and raises
:class:`~himo_lib.errors.ConfigError` naming the variable and the fix; ``himo serve`` and
``himo worker`` print that one line and exit 2 instead of starting a service that would misbehave.
Whether the model file *loads* (a corrupt file) is checked at start by :func:`services.models.check_served`
(``himo serve``/``himo worker``: the same one line and exit 2), not here: that needs ONNX Runtime or torch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Optional

from himo_lib.errors import ConfigError

#: the compact SeFlow++ model shipped with the package (the default of HIMO_MODEL when present);
#: the same path as :data:`himo_lib.estimators.seflowpp.SHIPPED_MODEL` (spelled here: this module must not
#: import the estimator's dependencies)
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "himo_lib" / "models" / "weights" / "seflowpp-compact.onnx"
#: HIMO_MODEL_BACKEND's values
MODEL_BACKENDS = ("auto", "onnx", "torch")
GRPC_SESSIONS = ("auto", "memory", "redis")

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
    if v in (None, ""):
        return default
    try:
        return int(v)
    except ValueError:
        raise ConfigError(f"{name}={v!r} is not a whole number; set it like {name}={default}") from None


def _float(name: str, default: float) -> float:
    v = os.environ.get(name)
    if v in (None, ""):
        return default
    try:
        return float(v)
    except ValueError:
        raise ConfigError(f"{name}={v!r} is not a number; set it like {name}={default}") from None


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
    #: HIMO_ESTIMATOR_OPTIONS: the default estimator's options ("threads=1,voxel_m=0.5"): the base
    #: of every request for that estimator (REST, jobs, gRPC); a request's own options override them
    estimator_options: str = ""
    max_attempts: int = 3
    task_time_limit_s: int = 3600
    autolabel_time_limit_s: int = 0  # 0: task_time_limit_s
    visibility_timeout_s: int = 7200
    restore_interval_s: int = 10
    #: HIMO_CONSUMER_STALL_S: a worker child idle for this long while a queue its worker consumes
    #: holds tasks concludes that the Celery consumer no longer takes work and restarts that worker
    #: (services.worker.celery_app.ConsumerWatch); 0 disables the check
    consumer_stall_s: int = 60
    #: HIMO_RECONCILE_INTERVAL_S: the API's pass over active jobs that re-sends an item no queued
    #: or unacknowledged task names and no stage runs (services.worker.dispatch.Reconciler); 0: off
    reconcile_interval_s: int = 60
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
    #: HIMO_GRPC_SESSIONS: where stream sessions live: ``redis`` (resumable on any replica sharing
    #: HIMO_REDIS_URL), ``memory`` (this process only), ``auto`` (redis when HIMO_REDIS_URL is set)
    grpc_sessions: str = "auto"
    allow_short_visibility: bool = False
    fuse_stages: bool = True
    #: HIMO_MODEL: the seflowpp model file the deployment serves; None = the shipped compact model
    #: (himo_lib/models/weights/seflowpp-compact.onnx) when it is there
    model: Optional[str] = None
    model_backend: str = "auto"  #: HIMO_MODEL_BACKEND
    #: HIMO_MALLOC_TUNE: ``himo serve`` / ``himo worker`` tune glibc's allocator for large buffers
    #: (services.malloc: no page faults on every 30-50 MB buffer of every request)
    malloc_tune: bool = True
    #: HIMO_MALLOC_PRETOUCH_MB: MiB of heap faulted in at start (services.malloc.pretouch; 0 = off)
    malloc_pretouch_mb: int = 256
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
                estimator_options=os.environ.get("HIMO_ESTIMATOR_OPTIONS", cls.estimator_options),
                max_attempts=_int("HIMO_MAX_ATTEMPTS", cls.max_attempts),
                task_time_limit_s=_int("HIMO_TASK_TIME_LIMIT_S", cls.task_time_limit_s),
                autolabel_time_limit_s=_int("HIMO_AUTOLABEL_TIME_LIMIT_S", cls.autolabel_time_limit_s),
                visibility_timeout_s=_int("HIMO_VISIBILITY_TIMEOUT_S", cls.visibility_timeout_s),
                restore_interval_s=_int("HIMO_RESTORE_INTERVAL_S", cls.restore_interval_s),
                consumer_stall_s=_int("HIMO_CONSUMER_STALL_S", cls.consumer_stall_s),
                reconcile_interval_s=_int("HIMO_RECONCILE_INTERVAL_S", cls.reconcile_interval_s),
                embedded_workers=_int("HIMO_EMBEDDED_WORKERS", cls.embedded_workers),
                max_queued=_int("HIMO_MAX_QUEUED", cls.max_queued),
                wait_max_s=_float("HIMO_WAIT_MAX_S", cls.wait_max_s),
                worker_ready_file=os.environ.get("HIMO_WORKER_READY_FILE", cls.worker_ready_file),
                protect_ops=_bool("HIMO_PROTECT_OPS", cls.protect_ops),
                rate_per_key=_float("HIMO_RATE_PER_KEY", cls.rate_per_key),
                rate_burst=_int("HIMO_RATE_BURST", cls.rate_burst),
                max_active_per_key=_int("HIMO_MAX_ACTIVE_PER_KEY", cls.max_active_per_key),
                max_blob_bytes_per_job=_int("HIMO_MAX_BLOB_BYTES_PER_JOB", cls.max_blob_bytes_per_job),
                decode_timeout_s=_float("HIMO_DECODE_TIMEOUT_S", cls.decode_timeout_s),
                decode_memory_bytes=_int("HIMO_DECODE_MEMORY_BYTES", cls.decode_memory_bytes),
                header_timeout_s=_float("HIMO_HEADER_TIMEOUT_S", cls.header_timeout_s),
                grpc_tls_cert=os.environ.get("HIMO_GRPC_TLS_CERT") or None,
                grpc_tls_key=os.environ.get("HIMO_GRPC_TLS_KEY") or None,
                grpc_tls_client_ca=os.environ.get("HIMO_GRPC_TLS_CLIENT_CA") or None,
                grpc_reflection=_bool("HIMO_GRPC_REFLECTION", cls.grpc_reflection),
                grpc_sessions=(os.environ.get("HIMO_GRPC_SESSIONS") or cls.grpc_sessions).strip().lower(),
                allow_short_visibility=_bool("HIMO_ALLOW_SHORT_VISIBILITY", cls.allow_short_visibility),
                fuse_stages=_bool("HIMO_FUSE_STAGES", cls.fuse_stages),
                model=os.environ.get("HIMO_MODEL") or None,
                model_backend=(os.environ.get("HIMO_MODEL_BACKEND") or cls.model_backend).strip().lower(),
                malloc_tune=_bool("HIMO_MALLOC_TUNE", cls.malloc_tune),
                malloc_pretouch_mb=_int("HIMO_MALLOC_PRETOUCH_MB", cls.malloc_pretouch_mb))
        return replace(s, **{k: v for k, v in overrides.items() if v is not None}).validate()

    def validate(self) -> "Settings":
        """Self, when every value is usable; else :class:`ConfigError` naming the variable and the fix."""
        for f in fields(self):
            lo = _MINIMUM.get(f.name)
            v = getattr(self, f.name)
            if lo is not None and v < lo:
                var = _var(f.name)
                raise ConfigError(f"{var}={v} is below its minimum {lo}; set {var} >= {lo} "
                                  f"(default {f.default})")
        longest = max(self.task_time_limit_s, self.autolabel_time_limit_s)
        if self.visibility_timeout_s <= longest and not self.allow_short_visibility:
            which = ("HIMO_AUTOLABEL_TIME_LIMIT_S" if self.autolabel_time_limit_s > self.task_time_limit_s
                     else "HIMO_TASK_TIME_LIMIT_S")
            raise ConfigError(
                f"HIMO_VISIBILITY_TIMEOUT_S={self.visibility_timeout_s} must exceed {which}={longest}: Redis would "
                f"hand a task that is still running to a second worker; set HIMO_VISIBILITY_TIMEOUT_S >= "
                f"{longest + 60} (or lower {which})")
        if self.grpc_sessions not in GRPC_SESSIONS:
            raise ConfigError(f"HIMO_GRPC_SESSIONS={self.grpc_sessions!r} is not a session store; choose one of "
                              f"{', '.join(GRPC_SESSIONS)} (redis: streams resume on any replica)")
        if self.grpc_sessions == "redis" and not self.redis_url:
            raise ConfigError("HIMO_GRPC_SESSIONS=redis needs HIMO_REDIS_URL (the Redis the replicas share); "
                              "set it, or HIMO_GRPC_SESSIONS=memory")
        from himo_lib.estimators import REGISTRY

        if self.estimator not in REGISTRY:
            raise ConfigError(f"HIMO_ESTIMATOR={self.estimator!r} is not an estimator; choose one of "
                              f"{', '.join(sorted(REGISTRY))}")
        self.default_options(self.estimator)  # HIMO_ESTIMATOR_OPTIONS parse for the estimator
        if self.model_backend not in MODEL_BACKENDS:
            raise ConfigError(f"HIMO_MODEL_BACKEND={self.model_backend!r} is not a backend; choose one of "
                              f"{', '.join(MODEL_BACKENDS)} (auto: ONNX Runtime for an .onnx file, torch for a .pt)")
        if self.model is not None and not os.path.isfile(self.model):
            raise ConfigError(f"HIMO_MODEL={self.model!r}: no model file there; set HIMO_MODEL to a .onnx or .pt "
                              f"model file (himo export-onnx writes one), or unset it for the shipped model")
        if self.estimator == "seflowpp" and self.model_path() is None:
            raise ConfigError(f"HIMO_ESTIMATOR=seflowpp: no model file at {SHIPPED_MODEL}; set HIMO_MODEL to "
                              f"the model file to serve (.onnx or .pt)")
        return self

    def default_options(self, name: str) -> dict:
        """HIMO_ESTIMATOR_OPTIONS, typed and checked, when ``name`` is the default estimator; else {}.
        ConfigError naming the variable."""
        if name != self.estimator or not self.estimator_options.strip():
            return {}
        from himo_lib.estimators.options import parse_options

        items = [t.strip() for t in self.estimator_options.split(",") if t.strip()]
        try:
            return parse_options(name, items)
        except ConfigError as exc:
            raise ConfigError(f"HIMO_ESTIMATOR_OPTIONS={self.estimator_options!r}: {exc}; give KEY=VALUE pairs "
                              f"separated by commas (`himo options {name}` lists them)") from None

    def grpc_session_url(self) -> Optional[str]:
        """The Redis URL that holds the gRPC stream sessions (HIMO_GRPC_SESSIONS), None = memory."""
        if self.grpc_sessions == "memory":
            return None
        return self.redis_url

    def model_path(self) -> Optional[str]:
        """The seflowpp model file this deployment serves: HIMO_MODEL, else the shipped compact model
        when it is installed, else None (no model served)."""
        if self.model is not None:
            return self.model
        return str(SHIPPED_MODEL) if SHIPPED_MODEL.is_file() else None

    def serves_model_strictly(self) -> bool:
        """Whether the deployment is configured to serve seflowpp (HIMO_ESTIMATOR=seflowpp or HIMO_MODEL
        set): then a model that does not load stops the start (exit 2). A shipped model that is merely
        present is served when it loads and skipped with a warning when it does not."""
        return self.estimator == "seflowpp" or self.model is not None

    def time_limit_s(self, stage: str) -> int:
        """The hard time limit of one task of ``stage`` (an autolabel task labels a whole scene)."""
        if stage == "autolabel" and self.autolabel_time_limit_s > 0:
            return self.autolabel_time_limit_s
        return self.task_time_limit_s


#: the smallest usable value of each numeric setting
_MINIMUM = {"max_body_bytes": 1, "max_json_bytes": 1, "blob_ttl_s": 1, "result_ttl_s": 1, "max_attempts": 1,
            "task_time_limit_s": 1, "autolabel_time_limit_s": 0, "visibility_timeout_s": 1,
            "restore_interval_s": 1, "consumer_stall_s": 0, "reconcile_interval_s": 0, "embedded_workers": 1, "max_queued": 1, "wait_max_s": 0.0,
            "rate_per_key": 0.0, "rate_burst": 1, "max_active_per_key": 0, "max_blob_bytes_per_job": 1,
            "decode_timeout_s": 0.001, "decode_memory_bytes": 1 << 20, "header_timeout_s": 0.001,
            "malloc_pretouch_mb": 0}


def _var(name: str) -> str:
    """The environment variable of a setting."""
    return "HIMO_" + name.upper()


def env_help() -> str:
    """The table of environment variables (this module's doc), for ``--help``."""
    doc = __doc__ or ""
    return doc[doc.index("====="):doc.rindex("=====") + 5] if "=====" in doc else ""


def soft_time_limit_s(hard: int) -> int:
    """The soft limit that goes with a hard one: 30 s earlier, or 80 % of short limits."""
    return max(1, hard - 30) if hard > 60 else max(1, int(hard * 0.8))
