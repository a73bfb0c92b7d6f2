"""Jobs: the engine that both the Celery tasks and the embedded runner execute.

A job holds one or more *items* (scenes); each item runs its pipeline's stages (undistort: ground,
flow, compensate, metrics; autolabel: one stage), passing blob keys, never arrays (claim-check),
each stage's output stored under a content-addressed key: execution at-least-once, effect
exactly-once.

    model.py     the job record: pipelines, stages, the hash's field names, typed views, job_view
    runtime.py   WorkerEnv: what a worker process keeps between tasks (estimators, caches)
    stages.py    the stages, their lease, attempts and dead-lettering (run_stage, run_item)
    embedded.py  the in-process runner (``himo serve`` without Redis)

Nothing here imports Celery: the tasks and the Celery dispatcher are in :mod:`services.worker`.
The names below are importable from ``services.jobs`` (loaded on first use, so that the store can
read :mod:`services.jobs.model` without importing the engine that imports the store).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "model": ("TASK_UNDISTORT", "TASK_AUTOLABEL", "TASKS", "STAGES", "TASK_STAGES", "ALL_STAGES",
              "STAGE_QUEUE", "NEXT_STAGE", "CODE_VERSION", "Fields", "ItemView", "StageContext",
              "task_of", "first_stage", "digest", "new_job", "error_of", "job_view"),
    "runtime": ("WorkerEnv",),
    "stages": ("LEASE_TTL_MS", "Stop", "Expired", "StageBusy", "stage_keys", "autolabel_key",
               "run_stage", "run_item", "fail_unexpected"),
    "embedded": ("EmbeddedDispatcher",),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'services.jobs' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
