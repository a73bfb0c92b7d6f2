"""services.malloc: glibc keeps freed memory for the next request (himo serve / himo worker)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services import malloc

pytestmark = pytest.mark.skipif(malloc._glibc() is None, reason="glibc only (mallopt)")


def _run(code: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={k: v for k, v in env.items()})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_tune_sets_this_process_and_its_children(monkeypatch):
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    code = ("import json, os; from services.malloc import tune; ok = tune(); "
            "print(json.dumps({'ok': ok, 'env': {k: v for k, v in os.environ.items() if k.startswith('MALLOC_')}}))")
    got = _run(code, env)
    assert got["ok"] is True
    assert got["env"] == {var: str(v) for _p, var, v in malloc.SETTINGS}
    # an operator's own value wins, and is what the children get
    got = _run(code, {**env, "MALLOC_TOP_PAD_": str(64 << 20)})
    assert got["ok"] is True and got["env"]["MALLOC_TOP_PAD_"] == str(64 << 20)


def test_off_changes_nothing():
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    got = _run("import json, os; from services.malloc import tune; "
               "print(json.dumps({'ok': tune(False), 'env': [k for k in os.environ if k.startswith('MALLOC_')]}))", env)
    assert got == {"ok": False, "env": []}


def test_setting_reaches_serve_and_worker(monkeypatch):
    from services.config import Settings

    assert Settings.from_env().malloc_tune is True
    monkeypatch.setenv("HIMO_MALLOC_TUNE", "0")
    assert Settings.from_env().malloc_tune is False
