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


def test_a_large_buffer_freed_by_one_thread_is_reused_by_the_next_without_page_faults():
    """What the settings are for: a 52 MB buffer (an HDF5 result) written by a thread-pool thread,
    freed, and written again by another thread of the pool, touches no fresh page the second time
    (page-fault counts, not timings: the same on a loaded machine). Without them, every such
    buffer is a fresh mapping: ~12,700 faults each time."""
    import os

    code = ("import json, resource, sys; from concurrent.futures import ThreadPoolExecutor\n"
            "from services.malloc import tune; tune(sys.argv[1] == '1')\n"
            "def work(_):\n"
            "    r = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt\n"
            "    b = bytearray(52 << 20)\n"
            "    b[::4096] = b'\\1' * len(range(0, 52 << 20, 4096))\n"
            "    del b\n"
            "    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - r\n"
            "ex = ThreadPoolExecutor(4)\n"
            "print(json.dumps([ex.submit(work, k).result() for k in range(4)]))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}

    def faults(on: str) -> list:
        out = subprocess.run([sys.executable, "-c", code, on], capture_output=True, text=True, timeout=120, env=env)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    pages = (52 << 20) // 4096
    tuned, plain = faults("1"), faults("0")
    assert max(tuned[1:]) < pages // 20, tuned  # reused: (almost) no first touch
    assert min(plain) > pages // 2, plain  # the default: a fresh mapping per buffer


def test_pretouch_faults_the_heap_in_once_so_the_first_large_request_takes_none():
    import os

    code = ("import json, resource, sys; from concurrent.futures import ThreadPoolExecutor\n"
            "from services.malloc import tune, pretouch\n"
            "tuned = tune(sys.argv[1] == '1'); taken = pretouch(96)\n"
            "def work(_):\n"
            "    r = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt\n"
            "    b = bytearray(52 << 20)\n"
            "    b[::4096] = b'\\1' * len(range(0, 52 << 20, 4096))\n"
            "    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - r\n"
            "print(json.dumps([taken, ThreadPoolExecutor(2).submit(work, 0).result()]))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    pages = (52 << 20) // 4096
    out = subprocess.run([sys.executable, "-c", code, "1"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    taken, first = json.loads(out.stdout)
    assert taken > (96 << 20) // 4096 * 0.9 and first < pages // 20, (taken, first)
    out = subprocess.run([sys.executable, "-c", code, "0"], capture_output=True, text=True, timeout=120, env=env)
    taken, first = json.loads(out.stdout)
    assert taken == 0 and first > pages // 2, (taken, first)  # untuned: nothing to keep the pages in


def test_pretouch_is_a_setting():
    from services.config import Settings

    from himo_lib.errors import ConfigError

    assert Settings.from_env().malloc_pretouch_mb == 256
    with pytest.raises(ConfigError, match="HIMO_MALLOC_PRETOUCH_MB"):
        Settings(malloc_pretouch_mb=-1).validate()
