"""Schema fuzzing: schemathesis (examples, coverage, fuzzing and stateful phases; every check)
against a real `himo serve`. Zero failures: the OpenAPI documents every status and media type
the server returns, and the server accepts what the schema documents (see tests/service/schemathesis.toml
for the one stated exception). The seed is fixed so CI is reproducible; set HIMO_FUZZ_SEED=random
(or a number) and HIMO_FUZZ_EXAMPLES to explore further."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.devcluster import Cluster

pytest.importorskip("schemathesis")
pytestmark = pytest.mark.slow
CONFIG = Path(__file__).with_name("schemathesis.toml")


def _st() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    return [str(exe)] if exe.exists() else [shutil.which("schemathesis") or "schemathesis"]


@pytest.mark.parametrize("protect", [False, True], ids=["open-ops", "protected-ops"])
def test_schemathesis_all_phases_zero_failures(tmp_path, protect):
    env = {"HIMO_API_KEYS": "fuzz-key", "HIMO_ESTIMATOR": "none", "HIMO_PROTECT_OPS": "1" if protect else "0"}
    c = Cluster(tmp_path, env=env, embedded=True)
    try:
        c.start_api()
        c.ready(0)
        seed = os.environ.get("HIMO_FUZZ_SEED", "20261216")
        cmd = [*_st(), "--config-file", str(CONFIG), "run", f"{c.url}/openapi.json", "-H", "X-API-Key: fuzz-key",
               "--checks", "all", "--phases", "examples,coverage,fuzzing,stateful",
               "--max-examples", os.environ.get("HIMO_FUZZ_EXAMPLES", "40"), "--request-timeout", "120",
               "--no-color"]
        if seed != "random":
            cmd += ["--seed", seed]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
        out = proc.stdout + proc.stderr
        assert proc.returncode == 0, out[-12000:]
        assert " passed" in out and "failures" not in out.split("SUMMARY")[-1].lower().replace("0 failures", ""), out[-4000:]
        log = (tmp_path / "api.log").read_text()
        assert "Traceback" not in log, log[-8000:]
    except BaseException:
        print(c.logs())
        raise
    finally:
        c.stop()
