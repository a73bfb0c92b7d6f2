"""``benchmarks/far_field.py``: per range band, what ``rigid`` moved right and wrong against the
simulator's true flow (the far field that CDE/MPE's 35 m do not see)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_far_field_benchmark_counts_points_per_band_and_respects_the_range():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "far_field.py"), "--seeds", "0", "--frames", "2",
                          "--cases", "highway:av2", "--variants", "default;max_range_m=30"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    rows: dict = {}
    for line in out.stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 11 and cells[0] in ("default", "max_range_m=30") and cells[1] == "sim":
            rows.setdefault(cells[0], {})[cells[2]] = [float(c) for c in cells[3:8]]
    assert set(rows) == {"default", "max_range_m=30"}, out.stdout
    assert rows["default"].keys() == rows["max_range_m=30"].keys() and "0–35" in rows["default"]
    for name, bands in rows.items():
        for band, (points, moving, tp, fp, fn) in bands.items():
            assert tp + fn == moving <= points, (name, band)  # every truly moving point: moved or missed
            assert 0 <= fp <= points - moving, (name, band)
    assert rows["default"]["0–35"][2] > 0  # the highway's near traffic is found
    for band, (points, moving, tp, fp, fn) in rows["max_range_m=30"].items():
        if band != "0–35":  # nothing beyond the estimator's range moves
            assert tp == fp == 0, band
    for band in rows["default"]:
        assert rows["default"][band][:2] == rows["max_range_m=30"][band][:2]  # the same points, the same truth
