"""Bad configuration is one line naming the variable and exit status 2, never a service that
starts and misbehaves (issue 11)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from himo_lib.errors import ConfigError
from services.config import Settings


def _env(**kw) -> dict:
    base = {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}
    return {**base, **kw}


def test_the_defaults_are_valid():
    assert Settings().validate() == Settings()


@pytest.mark.parametrize("env, names", [
    ({"HIMO_VISIBILITY_TIMEOUT_S": "300", "HIMO_TASK_TIME_LIMIT_S": "300"},
     ("HIMO_VISIBILITY_TIMEOUT_S", "HIMO_TASK_TIME_LIMIT_S", "360")),
    ({"HIMO_VISIBILITY_TIMEOUT_S": "600", "HIMO_TASK_TIME_LIMIT_S": "300", "HIMO_AUTOLABEL_TIME_LIMIT_S": "900"},
     ("HIMO_VISIBILITY_TIMEOUT_S", "HIMO_AUTOLABEL_TIME_LIMIT_S")),
    ({"HIMO_MAX_BODY_BYTES": "-1"}, ("HIMO_MAX_BODY_BYTES", ">= 1")),
    ({"HIMO_MAX_ATTEMPTS": "0"}, ("HIMO_MAX_ATTEMPTS",)),
    ({"HIMO_RATE_PER_KEY": "-0.5"}, ("HIMO_RATE_PER_KEY",)),
    ({"HIMO_BLOB_TTL_S": "an hour"}, ("HIMO_BLOB_TTL_S", "whole number")),
    ({"HIMO_WAIT_MAX_S": "soon"}, ("HIMO_WAIT_MAX_S", "not a number")),
    ({"HIMO_ESTIMATOR": "icp-flow"}, ("HIMO_ESTIMATOR", "rigid")),
    ({"HIMO_GRPC_SESSIONS": "disk"}, ("HIMO_GRPC_SESSIONS", "redis", "memory")),
    ({"HIMO_GRPC_SESSIONS": "redis"}, ("HIMO_GRPC_SESSIONS=redis", "HIMO_REDIS_URL")),
])
def test_bad_settings_name_the_variable_and_the_fix(monkeypatch, env, names):
    for k in [k for k in os.environ if k.startswith("HIMO_")]:
        monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ConfigError) as exc:
        Settings.from_env()
    for n in names:
        assert n in str(exc.value), str(exc.value)


def test_estimator_options_are_typed_checked_and_only_for_the_default_estimator(monkeypatch):
    s = Settings(estimator="rigid", estimator_options=" threads=1, voxel_m=0.9 ,axis_sweep=false").validate()
    assert s.default_options("rigid") == {"threads": 1, "voxel_m": 0.9, "axis_sweep": False}
    assert s.default_options("gt") == {} and Settings().default_options("rigid") == {}
    for bad, words in (("voxel=1", "voxel_m"), ("voxel_m=-1", "> 0"), ("voxel_m", "key=value"),
                       ("threads=many", "whole number")):
        with pytest.raises(ConfigError) as exc:
            Settings(estimator="rigid", estimator_options=bad).validate()
        assert "HIMO_ESTIMATOR_OPTIONS" in str(exc.value) and words in str(exc.value), str(exc.value)
    monkeypatch.setenv("HIMO_ESTIMATOR_OPTIONS", "threads=1")
    assert Settings.from_env().default_options("rigid") == {"threads": 1}


def test_grpc_sessions_follow_the_redis_url_unless_set(monkeypatch):
    for k in [k for k in os.environ if k.startswith("HIMO_")]:
        monkeypatch.delenv(k)
    assert Settings.from_env().grpc_session_url() is None
    monkeypatch.setenv("HIMO_REDIS_URL", "redis://127.0.0.1:9/3")
    assert Settings.from_env().grpc_session_url() == "redis://127.0.0.1:9/3"  # auto: resumable anywhere
    monkeypatch.setenv("HIMO_GRPC_SESSIONS", "memory")
    assert Settings.from_env().grpc_session_url() is None
    monkeypatch.setenv("HIMO_GRPC_SESSIONS", "Redis")
    assert Settings.from_env().grpc_session_url() == "redis://127.0.0.1:9/3"


def test_a_short_visibility_timeout_is_allowed_only_when_asked(monkeypatch):
    monkeypatch.setenv("HIMO_VISIBILITY_TIMEOUT_S", "6")
    monkeypatch.setenv("HIMO_TASK_TIME_LIMIT_S", "300")
    with pytest.raises(ConfigError):
        Settings.from_env()
    monkeypatch.setenv("HIMO_ALLOW_SHORT_VISIBILITY", "1")
    assert Settings.from_env().visibility_timeout_s == 6


@pytest.mark.parametrize("argv", [
    ["-c", "from services.cli import main; main()", "serve", "--port", "0", "--grpc-port", "-1"],
    ["-c", "from services.cli import main; main()", "worker", "--redis-url", "redis://127.0.0.1:9/0"],
    ["-m", "services.worker.celery_app", "--redis-url", "redis://127.0.0.1:9/0"],
])
@pytest.mark.parametrize("bad, name", [({"HIMO_VISIBILITY_TIMEOUT_S": "10"}, "HIMO_VISIBILITY_TIMEOUT_S"),
                                       ({"HIMO_MAX_QUEUED": "-3"}, "HIMO_MAX_QUEUED"),
                                       ({"HIMO_ESTIMATOR_OPTIONS": "voxel=1"}, "HIMO_ESTIMATOR_OPTIONS"),
                                       ({"HIMO_GRPC_SESSIONS": "disk"}, "HIMO_GRPC_SESSIONS")])
def test_serve_and_worker_exit_2_with_one_line(argv, bad, name):
    """Before binding a port or starting a Celery child (the Redis URL points nowhere: nothing may
    try to reach it)."""
    proc = subprocess.run([sys.executable, *argv], env=_env(**bad), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and name in lines[0] and "configuration error" in lines[0], proc.stderr


def test_serve_help_lists_every_variable():
    import re

    from click.testing import CliRunner

    from services import config
    from services.cli import main

    out = CliRunner().invoke(main, ["serve", "--help"]).output
    documented = set(re.findall(r"^(HIMO_[A-Z_]+)", config.__doc__, flags=re.M))
    assert len(documented) >= 30
    assert all(v in out for v in documented), sorted(v for v in documented if v not in out)
    # and every setting of the dataclass has its variable in the table
    from dataclasses import fields

    have = {"HIMO_" + f.name.upper() for f in fields(Settings)} - {"HIMO_EXTRA"}
    assert have <= documented, sorted(have - documented)


def test_grpc_requests_get_the_operator_s_estimator_options_too():
    """services.models.request_options (the gRPC header's and the unary call's options): the
    operator's HIMO_ESTIMATOR_OPTIONS under the request's own; ``threads`` from a request refused."""
    from services.models import OptionRefused, request_options

    s = Settings(estimator="rigid", estimator_options="threads=1,voxel_m=0.9").validate()
    assert request_options(s, "rigid", {"axis_sweep": "false"}) == {"threads": 1, "voxel_m": 0.9,
                                                                    "axis_sweep": False}
    assert request_options(s, "rigid", {"voxel_m": "0.5"})["voxel_m"] == 0.5
    assert request_options(s, "gt", {}) == {}
    with pytest.raises(OptionRefused):
        request_options(s, "rigid", {"threads": "4"})
