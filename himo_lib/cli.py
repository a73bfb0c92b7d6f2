"""The ``himo`` command line: simulate, undistort, autolabel, eval, export-zip, plot and the embedded demo.

Every command maps library errors to one line ``error: <field>: <problem> (fix: ...)`` and exit
status 2; there are no tracebacks for bad input.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Optional

import click

from . import __version__
from .cli_common import friendly
from .errors import ConfigError
from .estimators import DEFAULT_ESTIMATOR, DESCRIPTIONS

log = logging.getLogger("himo")


_friendly = friendly  # the name the service CLI imports


def _load(scene_path: Path, sensor_hz: Optional[float], meta: Optional[Path] = None,
          poses: Optional[Path] = None):
    """load_scene for the commands: a reader's warning (e.g. an Ouster recording without poses)
    goes to stderr; it is also in the scene's attrs, so results carry it."""
    from .io import load_scene

    scene = load_scene(scene_path, sensor_period_s=_period(sensor_hz), meta=meta, poses=poses)
    if scene.attrs.get("himo_warning"):
        click.echo(f"warning: {scene_path}: {scene.attrs['himo_warning']}", err=True)
    return scene


def _period(sensor_hz: Optional[float]) -> Optional[float]:
    if sensor_hz is None:
        return None
    if not sensor_hz > 0:
        raise click.BadParameter("must be > 0", param_hint="--sensor-hz")
    return 1.0 / sensor_hz


_SENSOR_HZ = click.option("--sensor-hz", type=float, default=None,
                          help="LiDAR rotation rate in Hz (T = 1/rate). Default: from the file "
                               "(its 'sensor_period_s' attribute or the spacing of its ns frame keys).")


def _RAW(fn):
    """--meta and --poses, for raw Ouster recordings (every command that reads scenes)."""
    fn = click.option("--poses", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                      help="Ouster only: ego poses, KITTI (one per scan), TUM or CSV (timestamped on the "
                           "sensor clock). Default: <stem>_poses_kitti.txt beside the recording; without "
                           "poses the sensor is taken as static (warned).")(fn)
    return click.option("--meta", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                        help="Ouster .pcap only: the sensor metadata JSON. Default: the JSON beside it.")(fn)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="himo")
@click.option("-v", "--verbose", count=True, help="More logging (-v info, -vv debug).")
def main(verbose: int) -> None:
    """HiMo: remove the motion distortion of moving objects from LiDAR point clouds.

    Inputs are OpenSceneFlow-style HDF5 scenes, Argoverse 2 log folders, or raw Ouster
    recordings (.pcap/.osf). Start with `himo demo`.
    """
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s")


@main.command()
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Scene file to write (OpenSceneFlow HDF5, with exact ground truth).")
@click.option("--rig", type=click.Choice(["av2", "truck"]), default="av2", show_default=True,
              help="av2: two roof LiDARs in opposite phase; truck: six LiDARs at different mounts and phases.")
@click.option("--frames", type=click.IntRange(2, 1000), default=5, show_default=True,
              help="Number of consecutive sweeps.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed of the traffic and noise.")
@click.option("--sensor-hz", type=float, default=10.0, show_default=True, help="LiDAR rotation rate in Hz.")
@click.option("--scenario", type=click.Choice(["highway", "urban"]), default="highway", show_default=True,
              help="highway: multi-lane traffic at 15-40 m/s; urban: city blocks, an intersection, turning "
                   "cars and buses, parked cars, cyclists, pedestrians, the ego on a curve.")
@_friendly
def simulate(output: Path, rig: str, frames: int, seed: int, sensor_hz: float, scenario: str) -> None:
    """Simulate a highway or city sequence with a rolling-shutter multi-LiDAR rig."""
    from .io.h5 import write_scene
    from .sim import simulate as run_sim

    scene = run_sim(rig=rig, frames=frames, seed=seed, sensor_hz=sensor_hz, progress=True, scenario=scenario)
    write_scene(scene, output)
    n = sum(f.num_points for f in scene.frames) // len(scene)
    click.echo(f"wrote {output}: {len(scene)} frames, ~{n} points per frame, {scenario}, rig {rig}, seed {seed}")


@main.command(name="options")
@click.argument("estimator", default=DEFAULT_ESTIMATOR)
@_friendly
def options_cmd(estimator: str) -> None:
    """List ESTIMATOR's options (name, type, default) for --option KEY=VALUE."""
    from .estimators.options import option_types

    types = option_types(estimator)
    defaults = {}
    if estimator in ("rigid", "rigid-da"):
        from dataclasses import fields

        from .estimators.rigid import RigidConfig

        defaults = {f.name: f.default for f in fields(RigidConfig)}
    elif estimator == "nsfp":
        from .estimators.nsfp import DEFAULTS as defaults  # noqa: N811
    elif estimator == "seflowpp":
        from .estimators.seflowpp import OPTION_DEFAULTS as defaults  # noqa: N811
    if not types:
        click.echo(f"{estimator}: no options")
    for k in sorted(types):
        click.echo(f"{k:24s} {types[k].__name__:6s} default {defaults.get(k)!r}")


@main.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Result file: a copy of the scene with lidar_undistorted, comp_dis and flow_est per "
                   "frame. When SCENE is a folder of scenes: the folder for one <scene>.h5 result each.")
@click.option("--estimator", "-e", default=DEFAULT_ESTIMATOR, show_default=True,
              help="Scene-flow estimator: " + "; ".join(f"'{k}' = {v}" for k, v in DESCRIPTIONS.items()))
@_SENSOR_HZ
@_RAW
@click.option("--compensation", type=click.Choice(["rotation-aware", "linear"]), default="linear",
              show_default=True,
              help="rotation-aware: each object's rigid motion interpolated to the point's time (where the "
                   "estimator reports motions); linear: the paper's D = F/T·ΔT everywhere.")
@click.option("--option", "-O", "options", multiple=True, metavar="KEY=VALUE",
              help="An estimator option, typed and checked against its configuration (repeatable), e.g. "
                   "-O voxel_m=0.5 -O axis_sweep=false; `himo options ESTIMATOR` lists them.")
@click.option("--flow-key", default=None, metavar="KEY",
              help="With --estimator file: the per-frame dataset holding another model's flow "
                   "(e.g. seflowpp_best); `-e file:KEY` is the same.")
@click.option("--flow-kind", type=click.Choice(["full", "residual"]), default="full", show_default=True,
              help="With --estimator file: full = ego motion included (the OpenSceneFlow convention).")
@_friendly
def undistort(scene_path: Path, output: Path, estimator: str, sensor_hz: Optional[float],
              meta: Optional[Path], poses: Optional[Path], compensation: str, options: tuple[str, ...], flow_key: Optional[str], flow_kind: str) -> None:
    """Compensate every frame of SCENE (an .h5 scene, an AV2 log folder or an Ouster recording).

    SCENE may also be a folder of scenes (.h5 files, AV2 log folders — an AV2 split folder such as
    val/ —, Ouster recordings): each is compensated into OUTPUT/<name>.h5 with its own progress bar
    under an overall one, a failing scene is reported and the rest go on, and a summary table
    (frames, s/frame, CDE/MPE before → after where the scene has ground truth) ends the run; exit
    status 1 if any scene failed.

    \b
    Examples:
      himo undistort scene.h5 -o result.h5
      himo undistort av2/val -o results/ -e rigid
    """
    from .io import is_scene_folder, list_scenes

    make = _estimator_factory(estimator, options, flow_key, flow_kind)  # bad names/options fail here
    rotation_aware = compensation == "rotation-aware"
    if is_scene_folder(scene_path):
        if meta is not None or poses is not None:
            raise ConfigError("--meta/--poses belong to one Ouster recording; with a folder of scenes "
                              "run each recording on its own (or put <stem>_poses_kitti.txt beside it)")
        scenes = list_scenes(scene_path)
        if output.exists() and not output.is_dir():
            raise ConfigError(f"--output {output}: is a file; with a folder of scenes it is the folder "
                              "for the results (pass a folder path)")
        failed = _undistort_folder(scenes, output, make, sensor_hz, rotation_aware)
        if failed:
            sys.exit(1)
        return
    if output.is_dir():
        raise ConfigError(f"--output {output}: is a folder; for one scene pass the result file, e.g. "
                          f"{output / (scene_path.stem + '.h5')}")
    est = make(scene_path)  # fail before reading anything
    result, _ = _undistort_one(scene_path, output, est, sensor_hz, rotation_aware, progress=True,
                               meta=meta, poses=poses)
    t = result.timings_s["per_frame"]
    click.echo(f"wrote {output}: {len(result.frames)} frames, estimator {result.estimator}, "
               f"median {sorted(t)[len(t) // 2] * 1e3:.1f} ms per frame")


def _estimator_factory(estimator: str, options: tuple[str, ...], flow_key: Optional[str], flow_kind: str):
    """scene path → estimator; options are parsed once (a bad option fails before any work). The
    'file' estimator reads its flow from each scene's own file unless -O path= names one."""
    from .estimators import build_estimator
    from .estimators.options import parse_options

    name, _, spec_key = estimator.partition(":") if estimator.startswith("file:") else (estimator, "", "")
    opts = parse_options(name, options)
    if name != "file":
        if flow_key:
            raise ConfigError("--flow-key is for --estimator file (another model's flow in the scene file)")
        est = build_estimator(name, **opts)
        return lambda path: est
    key = flow_key or spec_key or None

    def make(path: Path):
        return build_estimator(name, **{"path": str(path), "flow_kind": flow_kind,
                                        **({"flow_key": key} if key else {}), **opts})
    return make


def _undistort_one(scene_path: Path, output: Path, est, sensor_hz: Optional[float], rotation_aware: bool,
                   progress, meta: Optional[Path] = None, poses: Optional[Path] = None):
    from .io import scene_kind
    from .io.h5 import write_result
    from .pipeline import undistort_scene

    scene = _load(scene_path, sensor_hz, meta, poses)
    result = undistort_scene(scene, est, progress=progress, rotation_aware=rotation_aware)
    src = scene_path if scene_kind(scene_path) == "h5" else None
    write_result(result, output, scene=scene, source=src)
    return result, scene


def _scene_scores(scene, result) -> Optional[tuple[float, float, float, float]]:
    """(CDE before, after, MPE before, after) of the Total bucket, None without ground truth."""
    from .metrics import evaluate_scene

    if not any(f.gt is not None and f.gt.flow is not None for f in scene.frames):
        return None
    comp = {f.key: f.comp_dis for f in result.frames}
    resid = {f.key: f.flow_est for f in result.frames}
    before = evaluate_scene(scene).reference["Total"]
    after = evaluate_scene(scene, comp, resid).reference["Total"]
    if before["cde"] is None or after["cde"] is None:
        return None
    return before["cde"], after["cde"], before["mpe"], after["mpe"]


def _undistort_folder(scenes: list[Path], out_dir: Path, make, sensor_hz: Optional[float],
                      rotation_aware: bool) -> list[tuple[str, str]]:
    """Every scene of a folder into ``out_dir``; prints the summary; returns the failures."""
    from tqdm import tqdm

    from .errors import HimoError

    out_dir.mkdir(parents=True, exist_ok=True)
    rows, failed = [], []
    names = [p.stem if p.is_file() else p.name for p in scenes]
    if len(set(names)) < len(names):  # a.h5 beside a/ (an AV2 log): keep both results apart
        names = [p.name for p in scenes]
    overall = tqdm(total=len(scenes), desc="scenes", unit="scene", position=0)
    try:
        for path, name in zip(scenes, names):
            target = out_dir / f"{name}.h5"
            try:
                result, scene = _undistort_one(path, target, make(path), sensor_hz, rotation_aware,
                                               progress={"desc": name, "position": 1, "leave": False})
                t = sorted(result.timings_s["per_frame"])
                rows.append((name, len(result.frames), t[len(t) // 2], _scene_scores(scene, result)))
            except Exception as exc:  # noqa: BLE001  report it and go on with the rest
                msg = str(exc) if isinstance(exc, (HimoError, OSError)) else f"internal error: {exc!r}"
                failed.append((name, msg))
                tqdm.write(f"error: {name}: {msg}", file=sys.stderr)
            overall.update(1)
    finally:
        overall.close()
    click.echo(f"{'scene':32s} {'frames':>6} {'s/frame':>8} {'CDE before → after (m)':>24} "
               f"{'MPE before → after (m)':>24}")
    for name, n, spf, sc in rows:
        cde = mpe = "no GT"
        if sc is not None:
            cde = f"{sc[0]:.3f} → {sc[1]:.3f} ({100 * (sc[1] / sc[0] - 1):+.0f} %)" if sc[0] else "-"
            mpe = f"{sc[2]:.3f} → {sc[3]:.3f} ({100 * (sc[3] / sc[2] - 1):+.0f} %)" if sc[2] else "-"
        click.echo(f"{name:32s} {n:6d} {spf:8.2f} {cde:>24} {mpe:>24}")
    for name, err in failed:
        click.echo(f"{name:32s} FAILED: {err}")
    click.echo(f"wrote {len(rows)} of {len(scenes)} results to {out_dir}"
               + (f"; {len(failed)} failed" if failed else ""))
    return failed


@main.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Labelled file: the scene plus per-frame dufo, cluster, dufocluster, nnd and label.")
@click.option("--preset", type=click.Choice(["av2", "scania", "highway"]), default=None,
              help="Auto-label thresholds. Default: the scene's 'eval_preset' attribute (or rig), else av2.")
@click.option("--label-fn", type=click.Choice(["seflow_auto", "seflowpp_auto"]), default=None,
              help="Label function (preset default: seflowpp_auto).")
@click.option("--window", type=click.IntRange(1, 100_000), default=None,
              help="DUFOMap sliding window in frames (default 160: a whole AV2 log in one map).")
@_SENSOR_HZ
@_RAW
@_friendly
def autolabel(scene_path: Path, output: Path, preset: Optional[str], label_fn: Optional[str],
              window: Optional[int], sensor_hz: Optional[float], meta: Optional[Path],
              poses: Optional[Path]) -> None:
    """SeFlow++ auto-labels (DUFOMap, HDBSCAN, NND) for every frame of SCENE (an .h5 scene, an AV2
    log folder or an Ouster recording), for self-supervised training."""
    from .autolabel import autolabel_scene, get_autolabel_preset, write_labeled_scene

    if preset is not None:
        get_autolabel_preset(preset)  # fail on a bad name before reading anything
    scene = _load(scene_path, sensor_hz, meta, poses)
    cfg = get_autolabel_preset(preset, scene).with_(label_fn=label_fn, window_frames=window)
    labels = autolabel_scene(scene, cfg, progress=True)
    write_labeled_scene(scene, labels, output)
    t = labels.timings_s
    click.echo(f"{'frame':>20} {'points':>8} {'dufo':>7} {'nnd':>7} {'label':>7} {'clusters':>8} "
               f"{'dyn.cl':>6} {'dufomap':>8} {'cluster':>8} {'nnd':>6} {'total s':>8}")
    for fl, st, cost in zip(labels.frames, t["per_frame_stages"], t["per_frame"]):
        c = fl.counts()
        click.echo(f"{fl.key:>20} {c['points']:>8} {c['dufo']:>7} {c['nnd']:>7} {c['label']:>7} "
                   f"{c['clusters']:>8} {c['dynamic_clusters']:>6} {st['dufomap']:>8.2f} "
                   f"{st['cluster']:>8.2f} {st['nnd']:>6.2f} {cost:>8.2f}")
    per = sorted(t["per_frame"])
    click.echo(f"wrote {output}: {len(labels.frames)} frames, preset {cfg.name}, {cfg.label_fn}, "
               f"{t['windows']} DUFOMap window(s) of <= {cfg.window_frames} frames; "
               f"median {per[len(per) // 2]:.2f} s per frame (DUFOMap {t['dufomap']:.1f} s, "
               f"clustering {t['cluster']:.1f} s, NND {t['nnd']:.1f} s, total {t['total']:.1f} s); "
               f"origins: {t['origins']}")


@main.command(name="eval")
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("--result", "result_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="Result of `himo undistort`. Without it the input is scored as it is "
                                 "(the distortion baseline, ego-motion compensation only).")
@click.option("--json", "as_json", is_flag=True,
              help="Print one JSON object: 'reference' and 'per_object' aggregations, each with CAR, "
                   "OTHERS and Total ('cde', 'mpe' in metres, plus counts), and the three-way EPE.")
@click.option("--preset", type=click.Choice(["av2", "scania", "highway"]), default=None,
              help="Evaluation masks and thresholds. Default: the scene's 'eval_preset' attribute, else av2.")
@click.option("--min-speed", type=float, default=None,
              help="Minimum mean GT speed of an evaluated object, m/s (preset default: 3.0 av2, 1.5 highway/scania).")
@click.option("--max-range", type=float, default=None, help="xy radius of evaluated points, m (default 35).")
@click.option("--min-points", type=int, default=None, help="Minimum points of an evaluated object (default 10).")
@click.option("--instances", is_flag=True, help="With --json, also list every evaluated instance.")
@_SENSOR_HZ
@_RAW
@_friendly
def eval_cmd(scene_path: Path, result_path: Optional[Path], as_json: bool, preset: Optional[str],
             min_speed: Optional[float], max_range: Optional[float], min_points: Optional[int],
             instances: bool, sensor_hz: Optional[float], meta: Optional[Path], poses: Optional[Path]) -> None:
    """Print the paper's CDE / MPE table (CAR, OTHERS, Total) for SCENE, before or after HiMo."""
    from .io.h5 import read_result_arrays
    from .metrics import evaluate_scene, format_table, get_preset

    scene = _load(scene_path, sensor_hz, meta, poses)
    cfg = get_preset(preset, scene).with_(min_speed_mps=min_speed, max_range_m=max_range,
                                          min_points=min_points)
    comp = resid = None
    label = "ego-motion compensation only"
    if result_path is not None:
        comp = read_result_arrays(result_path, "comp_dis")
        resid = read_result_arrays(result_path, "flow_est")
        label = f"HiMo ({_result_estimator(result_path)})"
    rep = evaluate_scene(scene, comp, resid, cfg=cfg, label=label)
    if as_json:
        click.echo(json.dumps(rep.to_json(with_instances=instances), indent=2))
    else:
        click.echo(format_table([rep]))
        click.echo("")
        click.echo(format_table([rep], "per_object"))
        _echo_epe(rep.epe)


def _result_estimator(path: Path) -> str:
    from .io.h5 import result_estimator

    return result_estimator(path)


def _echo_epe(epe: dict) -> None:
    if not epe.get("frames"):
        return
    r, w = epe["reference"], epe["weighted"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731  (metres, as in --json and RESULTS.md)
    click.echo(f"\nthree-way EPE (m), {epe['frames']} frames: mean {fmt(r['three_way'])}  "
               f"FD {fmt(r['FD'])}  FS {fmt(r['FS'])}  BS {fmt(r['BS'])}   "
               f"(point-weighted: FD {fmt(w['FD'])} FS {fmt(w['FS'])} BS {fmt(w['BS'])})")


@main.command(name="export-zip")
@click.argument("results", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Zip to write: <scene_id>/<timestamp>.feather with float32 comp_dis_{x,y,z}_m, "
                   "one row per input point in input order (with --per-scene: a folder of <scene_id>.zip).")
@click.option("--scene-id", default=None,
              help="The zip folder of the (single) result; default: the AV2 log_id the result was made "
                   "from, else the input scene's id, else the file name.")
@click.option("--per-scene", is_flag=True, help="One zip per scene, <scene_id>.zip in the folder -o.")
@_friendly
def export_zip(results: tuple[Path, ...], output: Path, scene_id: Optional[str], per_scene: bool) -> None:
    """Pack RESULTS (files of `himo undistort`) into a HiMo leaderboard submission zip."""
    from .errors import InputError
    from .io.h5 import read_result_arrays, result_scene_id
    from .io.leaderboard import write_submission_zip
    from .types import FrameResult, SceneResult

    if scene_id is not None and len(results) != 1:
        raise InputError("--scene-id", f"names one scene but {len(results)} results were given",
                         "give one result per --scene-id, or leave it out (each file's own id is used)")
    scenes = []
    for path in results:
        comp = read_result_arrays(path, "comp_dis")
        frames = tuple(FrameResult(key=k, points_undistorted=v, comp_dis=v, flow_est=v) for k, v in comp.items())
        sid = scene_id or result_scene_id(path)
        scenes.append(SceneResult(scene_id=sid, estimator="", sensor_period_s=0.1, frames=frames))
    if per_scene:
        for sc in scenes:
            out = write_submission_zip(sc, output / f"{sc.scene_id}.zip")
            click.echo(f"wrote {out}: {len(sc.frames)} frames of {sc.scene_id}")
        return
    write_submission_zip(scenes, output)
    click.echo(f"wrote {output}: {sum(len(s.frames) for s in scenes)} frames from {len(scenes)} scene(s)")


def demo_report(scene, result, output: Path, *, label: str, extra: Optional[dict] = None) -> list:
    """The demo's tail, shared with the service demo: the CDE/MPE tables (before, after, and the
    ground-truth oracle), ``report.json`` and the plots. Returns the plot paths."""
    from .metrics import evaluate_scene, format_table
    from .pipeline import undistort_scene
    from .plots import plot_result

    before = evaluate_scene(scene, label="ego-motion compensation only")
    after = evaluate_scene(scene, {f.key: f.comp_dis for f in result.frames},
                           {f.key: f.flow_est for f in result.frames}, label=label)
    reports = [before, after]
    if result.estimator != "gt":
        gt = undistort_scene(scene, "gt")
        reports.append(evaluate_scene(scene, {f.key: f.comp_dis for f in gt.frames},
                                      label="ground-truth oracle (upper bound)"))
    click.echo("")
    click.echo(format_table(reports))
    click.echo("")
    click.echo(format_table(reports, "per_object"))
    doc = {"before": before.to_json(), "after": after.to_json(), **(extra or {})}
    (output / "report.json").write_text(json.dumps(doc, indent=2))
    return plot_result(scene, result, output / "plots", frames=[len(scene) // 2])


@main.command()
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True, help="Folder for the scene, the result, the JSON report and the plots.")
@click.option("--rig", type=click.Choice(["av2", "truck"]), default="truck", show_default=True,
              help="Simulated rig.")
@click.option("--frames", type=click.IntRange(2, 100), default=5, show_default=True, help="Number of sweeps.")
@click.option("--seed", type=int, default=0, show_default=True, help="Simulation seed.")
@click.option("--estimator", "-e", default=DEFAULT_ESTIMATOR, show_default=True,
              help="Estimator to undistort with (see `himo undistort --help`); 'gt' shows the oracle.")
@_friendly
def demo(output: Path, rig: str, frames: int, seed: int, estimator: str) -> None:
    """The main job on an embedded default: simulate a highway sequence, undistort it, print the
    CDE/MPE table before and after, and write before/after plots. Needs nothing running."""
    from .estimators import build_estimator
    from .io.h5 import write_result, write_scene
    from .pipeline import undistort_scene
    from .sim import simulate as run_sim

    est = build_estimator(estimator)
    output.mkdir(parents=True, exist_ok=True)
    click.echo(f"simulating {frames} sweeps of the {rig} rig (seed {seed}) ...")
    scene = run_sim(rig=rig, frames=frames, seed=seed, progress=True)
    write_scene(scene, output / "scene.h5")
    result = undistort_scene(scene, est, progress=True)
    write_result(result, output / "result.h5", source=output / "scene.h5")
    paths = demo_report(scene, result, output, label=f"HiMo ({est.name}{', oracle' if est.name == 'gt' else ''})")
    if est.name == "gt":
        click.echo("\nnote: 'gt' is the ground-truth oracle (an upper bound for testing), not an estimator.")
    t = sorted(result.timings_s["per_frame"])
    n = sum(f.num_points for f in scene.frames) // len(scene)
    click.echo(f"\n{est.name}: median {t[len(t) // 2]:.2f} s per frame at ~{n} points per frame")
    click.echo(f"wrote {output}/scene.h5, result.h5, report.json and {len(paths)} plots in {output}/plots")


from .models.commands import register as _register_model_commands  # noqa: E402  (import-checkpoint, export-onnx, train)
from .view_cli import COMMANDS as _VIEW_COMMANDS  # noqa: E402  (plot, view, export-ply)

_register_model_commands(main)
for _command in _VIEW_COMMANDS:
    main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    main()
