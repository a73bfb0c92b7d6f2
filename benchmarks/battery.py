"""The hostile-input battery as a table: every case of tests/service/test_bad_input_corpus.py, sent
``--rounds`` times to `himo serve` embedded and to Redis + 2 Celery workers, with the server's
health and a good request checked after each case.

    python -m benchmarks.battery [--rounds 5] [--modes embedded,celery] [--out table.md]   (or python benchmarks/battery.py)

Columns: category, cases, requests tried, correct (the documented 4xx naming the field), 5xx,
hangs (no answer within 120 s), and whether the good request after each case succeeded.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `python benchmarks/battery.py` as well as -m

from himo_lib.io.h5 import write_scene  # noqa: E402
from services.devcluster import Cluster  # noqa: E402
from tests.conftest import moving_car_scene  # noqa: E402
from tests.service.test_bad_input_corpus import KEY_A, KEY_B, _cases, _good_request, _send  # noqa: E402

CATEGORY = {"h5": "HDF5 upload", "arr": "binary arrays upload", "json": "JSON upload", "src": "batch source (server paths)",
            "q": "query parameters", "h": "headers / auth / ids"}


def run_mode(mode: str, rounds: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"himo-battery-{mode}-") as d:
        tmp = Path(d)
        env = {"HIMO_API_KEYS": f"{KEY_A},{KEY_B}", "HIMO_ESTIMATOR": "none"}
        c = Cluster(tmp, env=env, embedded=mode == "embedded")
        write_scene(moving_car_scene(), tmp / "data" / "good.h5")
        stats: dict = defaultdict(lambda: defaultdict(int))
        try:
            if mode == "celery":
                c.redis.start()
            c.start_api()
            if mode == "celery":
                c.start_worker("a")
                c.start_worker("b")
                c.ready(2)
            else:
                c.ready(0)
            for cs in _cases(tmp, tmp / "data"):
                cat = CATEGORY[cs.id.split("-")[0]]
                st = stats[cat]
                st["cases"] += 1
                for _ in range(rounds):
                    st["tried"] += 1
                    try:
                        r = _send(c.url, cs)
                    except httpx.TimeoutException:
                        st["hangs"] += 1
                        continue
                    if r.status_code >= 500:
                        st["5xx"] += 1
                    prob = r.json() if r.headers.get("content-type", "").startswith("application/problem+json") else {}
                    if r.status_code == cs.status and (cs.field is None or cs.field in (prob.get("field") or "")):
                        st["correct"] += 1
                    healthy = httpx.get(c.url + "/healthz", timeout=30).status_code == 200
                    st["unhealthy_after"] += 0 if healthy else 1
                try:
                    _good_request(c.url)
                    st["good_after_ok"] += 1
                except Exception:
                    pass
        finally:
            c.stop()
        return stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--modes", default="embedded,celery")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    rows = ["| mode | category | cases | tried | correct | 5xx | hangs | good request after each case |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    ok = True
    t0 = time.time()
    for mode in a.modes.split(","):
        stats = run_mode(mode, a.rounds)
        tot = defaultdict(int)
        for cat, st in stats.items():
            rows.append(f"| {mode} | {cat} | {st['cases']} | {st['tried']} | {st['correct']} | {st['5xx']} | "
                        f"{st['hangs']} | {st['good_after_ok']}/{st['cases']} |")
            for k, v in st.items():
                tot[k] += v
        rows.append(f"| {mode} | **all** | {tot['cases']} | {tot['tried']} | {tot['correct']} | {tot['5xx']} | "
                    f"{tot['hangs']} | {tot['good_after_ok']}/{tot['cases']} |")
        ok &= tot["correct"] == tot["tried"] and tot["5xx"] == 0 and tot["hangs"] == 0 and \
            tot["good_after_ok"] == tot["cases"] and tot["unhealthy_after"] == 0
    table = "\n".join(rows)
    print(table)
    print(f"\n{time.time() - t0:.0f} s; {'all correct' if ok else 'FAILURES'}")
    if a.out:
        a.out.write_text(table + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
