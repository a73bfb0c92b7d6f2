"""Auto-label quality and cost (issue 10): dynamic precision / recall of ``dufo``, ``nnd`` and
``label`` on simulated scenes and on the real AV2 log, and the cost per frame of every stage.

Truth (simulation): a point is *dynamic* when ``|gt.flow − pose_flow| / T ≥ 3 m/s`` (pose flow
from the frame's ``ego_next_T_ego``), *static* below 0.5 m/s (AV2's own dynamic threshold), and
a *slow mover* in between. Only non-ground points within 35 m (xy, from the ego origin) count.

* recall = labelled dynamic ∩ dynamic / dynamic, also per speed bin 3–5 / 5–10 / 10–20 / > 20 m/s;
* precision (strict) = labelled ∩ dynamic / labelled: a slow mover labelled dynamic counts as
  a false positive;
* precision ¬slow = the same with slow movers (0.5–3 m/s: pedestrians, cyclists, the slow parts
  of turning cars; really moving, but below the target's threshold) left out of the count.

Scenes: ``simulate(rig, frames, seed, scenario)`` for scenarios highway and urban × rigs av2 and
truck × seeds. Scores are pooled over seeds, once over *interior* frames (``--edge`` frames at
each end left out: a real log is ~150 frames long, so its first and last frames are a small
share, while in a short simulated scene they weigh a lot) and once over ALL frames.

Real data: the AV2 log in ``../shared/data`` (2 sweeps); sweep 0 is scored against
``flow_labels.feather`` (its ``dynamic`` flag, and ≥ 3 m/s from its flow minus the pose flow;
ground = ``is_ground_0``).

Every scene is labelled with its default preset (``get_autolabel_preset(None, scene)``) and, with
``--reference`` (default on), also with :meth:`AutoLabelConfig.reference_equivalent` of it (every
deviation from the reference off), reusing the default run's ``cluster`` arrays (the HDBSCAN
settings are the same, so the arrays are too).

Cost: median seconds per frame of each stage (DUFOMap, HDBSCAN ``cluster``, HDBSCAN
``dufocluster``, NND, label function + scene-level refinements) and median points per frame,
wall time on whatever machine runs it.

    .venv/bin/python benchmarks/autolabel.py                 # default: 12 frames, seeds 0 and 1
    .venv/bin/python benchmarks/autolabel.py --quick         # smoke run (~2 min)
    .venv/bin/python benchmarks/autolabel.py --markdown out/autolabel.md
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from himo_lib.autolabel import AutoLabelConfig, autolabel_scene, get_autolabel_preset  # noqa: E402
from himo_lib.geometry import pose_flow  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402

DYNAMIC_MPS = 3.0
STATIC_MPS = 0.5
MAX_RANGE_M = 35.0
SPEED_BINS = ((3.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, float("inf")))
BIN_NAMES = ("3–5", "5–10", "10–20", ">20")
AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@dataclass
class Tally:
    """Point counts of one labelling against one truth."""

    tp: int = 0
    labelled: int = 0
    labelled_slow: int = 0
    dynamic: int = 0
    bin_n: list = field(default_factory=lambda: [0] * len(SPEED_BINS))
    bin_tp: list = field(default_factory=lambda: [0] * len(SPEED_BINS))

    def add(self, pred: np.ndarray, speed: np.ndarray, evaluated: np.ndarray,
            dynamic: np.ndarray | None = None) -> None:
        pred = np.asarray(pred, bool) & evaluated
        dyn = (speed >= DYNAMIC_MPS) & evaluated if dynamic is None else dynamic & evaluated
        slow = evaluated & ~dyn & (speed >= STATIC_MPS)
        self.tp += int((pred & dyn).sum())
        self.labelled += int(pred.sum())
        self.labelled_slow += int((pred & slow).sum())
        self.dynamic += int(dyn.sum())
        for k, (lo, hi) in enumerate(SPEED_BINS):
            b = dyn & (speed >= lo) & (speed < hi)
            self.bin_n[k] += int(b.sum())
            self.bin_tp[k] += int((pred & b).sum())

    def merge(self, other: "Tally") -> None:
        self.tp += other.tp
        self.labelled += other.labelled
        self.labelled_slow += other.labelled_slow
        self.dynamic += other.dynamic
        self.bin_n = [a + b for a, b in zip(self.bin_n, other.bin_n)]
        self.bin_tp = [a + b for a, b in zip(self.bin_tp, other.bin_tp)]

    @property
    def precision(self) -> float:
        return self.tp / self.labelled if self.labelled else float("nan")

    @property
    def precision_not_slow(self) -> float:
        n = self.labelled - self.labelled_slow
        return self.tp / n if n else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / self.dynamic if self.dynamic else float("nan")

    def bin_recall(self, k: int) -> float:
        return self.bin_tp[k] / self.bin_n[k] if self.bin_n[k] else float("nan")


def sim_truth(frame, period: float) -> tuple[np.ndarray, np.ndarray]:
    """(speed m/s, evaluated mask) of a simulated frame: residual flow speed, non-ground ≤ 35 m."""
    r = frame.gt.flow - pose_flow(frame.points, frame.ego_next_T_ego)
    speed = np.linalg.norm(r, axis=1) / period
    near = np.hypot(frame.points[:, 0], frame.points[:, 1]) <= MAX_RANGE_M
    return speed, near & ~frame.ground_mask


METHODS = ("dufo", "nnd", "label", "label (reference)")


@dataclass
class Group:
    """Pooled tallies and per-frame costs of one (scenario, rig) over seeds."""

    interior: dict = field(default_factory=lambda: {m: Tally() for m in METHODS})
    all: dict = field(default_factory=lambda: {m: Tally() for m in METHODS})
    cost: dict = field(default_factory=lambda: {k: [] for k in ("points", "non_ground", "dufomap",
                                                                 "cluster", "dufocluster", "nnd",
                                                                 "label", "total", "dufomap_ref")})
    frames: int = 0
    seeds: list = field(default_factory=list)


def _costs(group: Group, scene, labels, ref_labels) -> None:
    t = labels.timings_s
    for f, st, hd, tot in zip(scene.frames, t["per_frame_stages"], t["per_frame_hdbscan"], t["per_frame"]):
        group.cost["points"].append(f.num_points)
        group.cost["non_ground"].append(int((~f.ground_mask).sum()) if f.ground_mask is not None else f.num_points)
        group.cost["dufomap"].append(st["dufomap"])
        group.cost["cluster"].append(hd["cluster"])
        group.cost["dufocluster"].append(hd["dufocluster"])
        group.cost["nnd"].append(st["nnd"])
        group.cost["label"].append(st["label"])
        group.cost["total"].append(tot)
    if ref_labels is not None:
        group.cost["dufomap_ref"].extend(s["dufomap"] for s in ref_labels.timings_s["per_frame_stages"])


def run_sim(args, log) -> dict:
    groups: dict = {}
    for scenario in args.scenarios:
        for rig in args.rigs:
            g = groups.setdefault((scenario, rig), Group())
            for seed in args.seeds:
                t0 = time.perf_counter()
                scene = simulate(rig=rig, frames=args.frames, seed=seed, scenario=scenario,
                                 column_scale=args.column_scale)
                cfg = get_autolabel_preset(None, scene)
                labels = autolabel_scene(scene, cfg)
                ref = None
                if args.reference:
                    ref = autolabel_scene(scene, cfg.reference_equivalent(),
                                          clusters=[fl.cluster for fl in labels.frames])
                n = len(scene)
                for i, f in enumerate(scene.frames):
                    speed, ev = sim_truth(f, scene.sensor_period_s)
                    preds = {"dufo": labels.frames[i].dufo > 0, "nnd": labels.frames[i].nnd > 0,
                             "label": labels.frames[i].label > 0}
                    if ref is not None:
                        preds["label (reference)"] = ref.frames[i].label > 0
                    for m, p in preds.items():
                        g.all[m].add(p, speed, ev)
                        if args.edge <= i < n - args.edge:
                            g.interior[m].add(p, speed, ev)
                _costs(g, scene, labels, ref)
                g.frames += n
                g.seeds.append(seed)
                log(f"{scenario}/{rig} seed {seed}: {n} frames, preset {cfg.name}, "
                    f"{time.perf_counter() - t0:.0f} s")
    return groups


def run_av2(args, log):
    """Tallies on sweep 0 of the real AV2 log, or None when the log is not there."""
    log_dir = Path(args.data) / AV2_LOG
    if not log_dir.is_dir():
        log(f"AV2 log not found at {log_dir}; skipped (pass --data)")
        return None
    import pyarrow.feather as feather

    from himo_lib.io.av2 import read_av2_log

    scene = read_av2_log(log_dir)
    table = feather.read_table(str(log_dir / "flow_labels.feather"))
    flow = np.stack([table.column(c).to_numpy() for c in ("flow_tx_m", "flow_ty_m", "flow_tz_m")], 1)
    av2_dynamic = table.column("dynamic").to_numpy().astype(bool)
    ground = table.column("is_ground_0").to_numpy().astype(bool)
    f = scene.frames[0]
    period = (scene.frames[1].timestamp_ns - f.timestamp_ns) * 1e-9
    speed = np.linalg.norm(flow.astype(np.float64) - pose_flow(f.points, f.ego_next_T_ego), axis=1) / period
    ev = (np.hypot(f.points[:, 0], f.points[:, 1]) <= MAX_RANGE_M) & ~ground
    cfg = get_autolabel_preset(None, scene)
    labels = autolabel_scene(scene, cfg)
    ref = autolabel_scene(scene, cfg.reference_equivalent(), clusters=[fl.cluster for fl in labels.frames])
    out = {"fast": {m: Tally() for m in METHODS}, "flag": {m: Tally() for m in METHODS}}
    preds = {"dufo": labels.frames[0].dufo > 0, "nnd": labels.frames[0].nnd > 0,
             "label": labels.frames[0].label > 0, "label (reference)": ref.frames[0].label > 0}
    for m, p in preds.items():
        out["fast"][m].add(p, speed, ev)
        out["flag"][m].add(p, speed, ev, dynamic=av2_dynamic)
    g = Group()
    _costs(g, scene, labels, ref)
    g.frames, g.seeds = len(scene), [0]
    out["group"] = g
    out["preset"] = cfg.name
    log(f"AV2 log: {len(scene)} sweeps, preset {cfg.name}")
    return out


def _f(x: float) -> str:
    return "–" if x != x else f"{x:.3f}"


def quality_table(groups: dict, av2, args) -> list[str]:
    head = ("| data | frames | labels | P | P ¬slow | R | R 3–5 | R 5–10 | R 10–20 | R >20 | dynamic pts |",
            "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = ["### Dynamic precision / recall (non-ground, ≤ 35 m; dynamic = ≥ 3 m/s)", "", *head]
    for (scenario, rig), g in groups.items():
        for which, tallies in (("interior", g.interior), ("ALL", g.all)):
            for m in METHODS:
                t = tallies[m]
                if t.dynamic == 0 and t.labelled == 0:
                    continue
                frames = f"{which} ({len(g.seeds)}×{args.frames})"
                lines.append(f"| {scenario} / {rig} | {frames} | {m} | {_f(t.precision)} | "
                             f"{_f(t.precision_not_slow)} | {_f(t.recall)} | "
                             + " | ".join(_f(t.bin_recall(k)) for k in range(len(SPEED_BINS)))
                             + f" | {t.dynamic} |")
    if av2 is not None:
        for key, name in (("fast", "≥ 3 m/s (flow_labels flow)"), ("flag", "flow_labels `dynamic`")):
            for m in METHODS:
                t = av2[key][m]
                lines.append(f"| AV2 real, sweep 0 | {name} | {m} | {_f(t.precision)} | "
                             f"{_f(t.precision_not_slow)} | {_f(t.recall)} | "
                             + " | ".join(_f(t.bin_recall(k)) for k in range(len(SPEED_BINS)))
                             + f" | {t.dynamic} |")
    return lines


def cost_table(groups: dict, av2) -> list[str]:
    lines = ["### Cost per frame (median seconds, wall time)", "",
             "| data | points | non-ground | DUFOMap | DUFOMap (reference) | cluster | dufocluster | "
             "NND | label + refinements | total |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    items = list(groups.items())
    if av2 is not None:
        items.append((("AV2 real", av2["preset"]), av2["group"]))
    for (a, b), g in items:
        c = {k: (float(np.median(v)) if v else float("nan")) for k, v in g.cost.items()}
        lines.append(f"| {a} / {b} | {c['points']:.0f} | {c['non_ground']:.0f} | {c['dufomap']:.2f} | "
                     f"{c['dufomap_ref']:.2f} | {c['cluster']:.2f} | {c['dufocluster']:.2f} | "
                     f"{c['nnd']:.2f} | {c['label']:.2f} | {c['total']:.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=12, help="frames per simulated scene (default 12)")
    ap.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1],
                    help="comma-separated seeds (default 0,1)")
    ap.add_argument("--scenarios", type=lambda s: s.split(","), default=["highway", "urban"])
    ap.add_argument("--rigs", type=lambda s: s.split(","), default=["av2", "truck"])
    ap.add_argument("--edge", type=int, default=2,
                    help="frames left out at each end for the interior scores (default 2)")
    ap.add_argument("--column-scale", type=float, default=1.0,
                    help="simulator columns per revolution scale (1 = full resolution)")
    ap.add_argument("--no-reference", dest="reference", action="store_false",
                    help="skip the reference-equivalent labels")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 6 frames, seed 0, column scale 0.3, edge 1")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"),
                    help="folder holding av2_sensor_test_logs/ (default ../shared/data)")
    ap.add_argument("--no-av2", dest="av2", action="store_false", help="skip the real AV2 log")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.seeds, args.column_scale, args.edge = 6, [0], 0.3, 1
    logging.basicConfig(level=logging.WARNING)
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)

    groups = run_sim(args, log)
    av2 = run_av2(args, log) if args.av2 else None
    cfg = AutoLabelConfig()
    lines = [f"Auto-label benchmark: {args.frames} frames per scene, seeds "
             f"{','.join(map(str, args.seeds))}, column scale {args.column_scale:g}, interior = "
             f"frames {args.edge}..{args.frames - args.edge - 1}; default deviations "
             f"{json.dumps(cfg.deviations(), sort_keys=True)}; "
             f"{time.perf_counter() - t0:.0f} s.", "",
             *quality_table(groups, av2, args), "", *cost_table(groups, av2)]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
