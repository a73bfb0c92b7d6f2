"""The SeFlow++ auto-labeller (himo_lib.autolabel) and ``himo autolabel``.

Hand-computed label functions and NND, the written file (dtypes, point order, read back through
the hostile-file checker), determinism, the DUFOMap sliding window, label quality on a simulated
highway scene, CLI errors, and the real AV2 log (``realdata``).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from himo_lib.autolabel import (AUTOLABEL_PRESETS, AutoLabelConfig, AutoLabels, FrameLabels,
                                autolabel_scene, get_autolabel_preset, seflow_auto, seflowpp_auto,
                                shift_cluster_id, write_labeled_scene)
from himo_lib.autolabel.dufo import DufoRunner, plan_windows, sensor_origins
from himo_lib.autolabel.nnd import nnd_labels, other_T_frame
from himo_lib.cli import main as cli
from himo_lib.errors import ConfigError, InputError
from himo_lib.geometry import pose_flow, se3
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.sim import simulate
from himo_lib.types import Frame, Scene

from tests.conftest import moving_car_scene, shared_data_dir

AV2_LOG = "av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


# --------------------------------------------------------------------------------------------
# label functions, by hand


def test_shift_cluster_id():
    out = shift_cluster_id(np.array([0, 1, 2, 0, 7]))
    assert out.dtype == np.int16
    assert out.tolist() == [0, 2, 3, 0, 8]  # 0 stays 0, k >= 1 -> k + 1 (1 is reserved)


def test_seflow_auto():
    dufo = np.array([1, 1, 0, 1, 0, 1], np.uint8)
    dufocluster = np.array([1, 2, 0, 0, 0, 1], np.int16)
    # shift -> [2, 3, 0, 0, 0, 2]; zero where dufo == 0 (index 2, 4): DUFO noise point 3 stays 0
    out = seflow_auto(dufo, dufocluster)
    assert out.dtype == np.int16
    assert out.tolist() == [2, 3, 0, 0, 0, 2]


def _cluster_of(n: int, n_dufo: int, n_nnd: int, cid: int):
    dufo = np.zeros(n, np.uint8)
    dufo[:n_dufo] = 1
    nnd = np.zeros(n, np.uint8)
    nnd[n - n_nnd:] = 1  # from the other end: the two sets need not overlap
    return np.full(n, cid, np.int16), dufo, nnd


@pytest.mark.parametrize("n_dufo,n_nnd,dynamic", [
    (1, 20, False),   # r_dufo = 1/20 = 0.05: min is not > tau1 = 0.05 (strict, as the code)
    (2, 20, True),    # r_dufo = 0.10 > 0.05, max 1.0 > 0.30
    (20, 1, False),   # symmetric: min(r) = r_nnd = 0.05
    (2, 6, False),    # min 0.10 > 0.05 but max = 6/20 = 0.30 is not > tau2 = 0.30
    (2, 7, True),     # max 0.35 > 0.30
    (7, 2, True),
    (0, 20, False),   # no DUFO evidence at all
])
def test_seflowpp_auto_min_max_rule(n_dufo, n_nnd, dynamic):
    c, d, nn = _cluster_of(20, n_dufo, n_nnd, cid=3)
    out = seflowpp_auto(d, c, nn, tau1=0.05, tau2=0.30)
    assert out.dtype == np.int16
    assert out.tolist() == ([4] * 20 if dynamic else [0] * 20)  # the shifted id 3 + 1


def test_seflowpp_auto_several_clusters_and_noise():
    c1, d1, n1 = _cluster_of(20, 10, 10, cid=1)    # dynamic
    c2, d2, n2 = _cluster_of(30, 0, 0, cid=2)      # static
    c0, d0, n0 = _cluster_of(5, 5, 5, cid=0)       # noise, all flagged: never labelled
    out = seflowpp_auto(np.r_[d1, d2, d0], np.r_[c1, c2, c0], np.r_[n1, n2, n0])
    assert out.tolist() == [2] * 20 + [0] * 30 + [0] * 5
    # the highway thresholds are looser: 1 of 30 DUFO (0.033 > 0.01) and 2 of 30 NND (0.067 > 0.05)
    c, d, nn = _cluster_of(30, 1, 2, cid=5)
    assert set(seflowpp_auto(d, c, nn, tau1=0.01, tau2=0.05).tolist()) == {6}
    assert set(seflowpp_auto(d, c, nn, tau1=0.05, tau2=0.30).tolist()) == {0}


# --------------------------------------------------------------------------------------------
# NND


def _grid(spacing: float = 0.05, size: float = 2.0) -> np.ndarray:
    g = np.arange(0.0, size, spacing)
    xx, yy = np.meshgrid(g, g)
    return np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]


@pytest.mark.parametrize("shift_m,preset,expect", [
    (0.2, "av2", 1),       # 0.14 <= 0.2 < 4.4
    (0.2, "highway", 0),   # 0.2 < 0.32
    (0.2, "scania", 0),
    (0.5, "highway", 1),
    (4.5, "av2", 0),       # >= 4.4 m: beyond the speed bound
    (6.0, "av2", 0),
])
def test_nnd_on_constructed_clouds(shift_m, preset, expect):
    """A flat grid (5 cm spacing) plus one point 10 m above it (farther from the grid than the
    4.4 m cut) that moves by shift_m along z; the next frame's ego is 1 m further along x, so the
    clouds only match after the ego move."""
    cfg = AUTOLABEL_PRESETS[preset]
    tau, top = cfg.nnd_thresholds(0.1)
    grid = _grid()
    p0 = np.r_[grid, [[1.0, 1.0, 10.0]]]
    p1_world = np.r_[grid, [[1.0, 1.0, 10.0 + shift_m]]]
    w0, w1 = se3(translation=(10.0, 0, 0)), se3(translation=(11.0, 0, 0))
    p1 = p1_world - [1.0, 0, 0]  # the same world points, in ego frame 1
    f0 = Frame.build(timestamp_ns=0, points=p0, lidar_dt_s=np.zeros(len(p0)), world_T_ego=w0)
    f1 = Frame.build(timestamp_ns=100_000_000, points=p1, lidar_dt_s=np.zeros(len(p1)), world_T_ego=w1)
    j, t = other_T_frame((f0, f1), 0)
    assert j == 1
    lab = nnd_labels(f0.points, f1.points, t, tau=tau, upper=top)
    assert lab.dtype == np.uint8
    assert lab[-1] == expect
    assert lab[:-1].sum() == 0  # the static grid matches itself
    # the last frame looks back: frame 1 against frame 0
    j, t = other_T_frame((f0, f1), 1)
    assert j == 0
    assert nnd_labels(f1.points, f0.points, t, tau=tau, upper=top)[-1] == expect


def test_nnd_interval_is_closed_open():
    """``tau <= d < upper``, checked with distances that are exact in binary (0.25, 4.5)."""
    other = np.zeros((1, 3))
    pts = np.array([[0.0, 0, 0.125], [0.0, 0, 0.25], [0.0, 0, 4.25], [0.0, 0, 4.5], [0.0, 0, 9.0]])
    lab = nnd_labels(pts, other, np.eye(4), tau=0.25, upper=4.5)
    assert lab.tolist() == [0, 1, 1, 0, 0]
    ground = np.array([False, True, False, False, False])
    assert nnd_labels(pts, other, np.eye(4), tau=0.25, upper=4.5, ground=ground).tolist() == [0, 0, 1, 0, 0]


def test_nnd_threshold_scaling():
    cfg = AUTOLABEL_PRESETS["av2"]
    assert cfg.nnd_thresholds(0.1) == pytest.approx((0.14, 4.4))
    assert cfg.nnd_thresholds(0.05) == pytest.approx((0.14, 2.2))  # tau fixed, bound is a speed
    assert cfg.with_(nnd_scale_tau=True).nnd_thresholds(0.05) == pytest.approx((0.07, 2.2))


# --------------------------------------------------------------------------------------------
# presets, origins, windows


def test_presets_and_scene_attrs():
    assert get_autolabel_preset(None).name == "av2"
    assert get_autolabel_preset("scania").nnd_tau_m == 0.32
    assert (get_autolabel_preset("av2").tau1, get_autolabel_preset("av2").tau2) == (0.05, 0.30)
    assert (get_autolabel_preset("highway").tau1, get_autolabel_preset("highway").tau2) == (0.01, 0.05)
    sc = moving_car_scene()
    mk = lambda **a: Scene(frames=sc.frames, sensor_period_s=0.1, attrs=a)  # noqa: E731
    assert get_autolabel_preset(None, mk(eval_preset="highway")).name == "highway"
    assert get_autolabel_preset(None, mk(rig="truck")).name == "scania"
    assert get_autolabel_preset(None, mk(rig="unknown-rig")).name == "av2"
    assert get_autolabel_preset("av2", mk(eval_preset="highway")).name == "av2"
    with pytest.raises(ConfigError, match="preset: unknown auto-label preset 'urban'"):
        get_autolabel_preset("urban")
    with pytest.raises(ConfigError, match="eval_preset"):
        get_autolabel_preset(None, mk(eval_preset="mars"))
    with pytest.raises(ConfigError, match="label_fn"):
        AutoLabelConfig(label_fn="magic")
    with pytest.raises(ConfigError, match="window_frames"):
        AutoLabelConfig().with_(window_frames=0)
    cfg = AutoLabelConfig().with_(label_fn="seflow_auto", window_frames=None)
    assert cfg.label_fn == "seflow_auto" and cfg.window_frames == 160
    assert AutoLabelConfig.from_json(cfg.to_json()) == cfg


def test_sensor_origins():
    sc = moving_car_scene()  # lidar ids 1 and 2
    cfg = AUTOLABEL_PRESETS["av2"]
    mk = lambda **a: Scene(frames=sc.frames, sensor_period_s=0.1, attrs=a)  # noqa: E731
    o, src = sensor_origins(mk(lidar_origins_m=json.dumps({"1": [1.35, 0, 2.0], "2": [1.35, 0, 1.8]})), cfg)
    assert src == "lidar_origins_m"
    np.testing.assert_allclose(o[2], [1.35, 0, 1.8])
    o, src = sensor_origins(mk(), cfg)
    assert "fallback" in src
    np.testing.assert_allclose(o[1], [0, 0, cfg.fallback_sensor_height_m])
    o, src = sensor_origins(mk(lidar_origins_m={"1": [0, 0, 2]}), cfg)  # a dict works too
    assert "fallback for lidar ids [2]" in src
    for bad in ("{not json", "[1, 2, 3]", json.dumps({"1": [0, 0]}), json.dumps({"1": [0, 0, 1e9]}),
                json.dumps({"x": [0, 0, 1]})):
        with pytest.raises(InputError, match="lidar_origins_m"):
            sensor_origins(mk(lidar_origins_m=bad), cfg)


@pytest.mark.parametrize("n,w", [(1, 4), (4, 4), (5, 4), (10, 4), (37, 8), (9, 1), (9, 2), (20, 160)])
def test_plan_windows(n, w):
    wins = plan_windows(n, w)
    cores = [i for win in wins for i in range(win.core_start, win.core_stop)]
    assert cores == list(range(n))  # every frame segmented exactly once, in order
    for win in wins:
        assert win.start <= win.core_start < win.core_stop <= win.stop
        assert win.stop - win.start == min(n, w)  # every map holds W frames (or the scene)
        assert 0 <= win.start and win.stop <= n


def _small_sim(frames: int = 4, column_scale: float = 0.15, rig: str = "av2") -> Scene:
    return simulate(rig=rig, frames=frames, seed=0, column_scale=column_scale)


def test_sliding_window_equals_single_map_on_the_same_frames():
    """n = 5, W = 4: windows [0,4) (core 0-1) and [1,5) (core 2-3 and 4). Frames 2-4 must be
    exactly what one map over frames 1..4 gives (the window normalises poses to its own first
    frame, as the reference does per scene), and a window covering the scene is one map."""
    scene = _small_sim(frames=5)
    cfg = get_autolabel_preset(None, scene)
    ground = [f.ground_mask for f in scene.frames]
    assert [(w.start, w.stop) for w in plan_windows(5, 4)] == [(0, 4), (1, 5), (1, 5)]

    def dufo(sc: Scene, w: int) -> dict[int, np.ndarray]:
        runner = DufoRunner(sc, cfg.with_(window_frames=w), [f.ground_mask for f in sc.frames])
        out = {}
        for win in plan_windows(len(sc), w):
            out.update(runner.segment_window(win))
        return out

    windowed = dufo(scene, 4)
    sub = Scene(frames=scene.frames[1:5], sensor_period_s=scene.sensor_period_s, attrs=scene.attrs)
    single = dufo(sub, 160)
    for i in (2, 3, 4):
        np.testing.assert_array_equal(windowed[i], single[i - 1])
    full = dufo(scene, 5)
    np.testing.assert_array_equal(np.concatenate(list(full.values())),
                                  np.concatenate(list(dufo(scene, 160).values())))
    assert all(not d[g].any() for d, g in zip(full.values(), ground))  # ground forced to 0


# --------------------------------------------------------------------------------------------
# the whole pipeline on a simulated scene


@pytest.fixture(scope="module")
def sim_scene() -> Scene:
    return simulate(rig="av2", frames=5, seed=0, column_scale=0.3)


@pytest.fixture(scope="module")
def sim_labels(sim_scene) -> AutoLabels:
    return autolabel_scene(sim_scene)


def _truth(frame: Frame, period: float, max_range: float = 35.0):
    """(truly dynamic ≥ 3 m/s, evaluated) masks: non-ground points within 35 m xy."""
    r = frame.gt.flow - pose_flow(frame.points, frame.ego_next_T_ego)
    speed = np.linalg.norm(r, axis=1) / period
    near = (np.hypot(frame.points[:, 0], frame.points[:, 1]) <= max_range) & ~frame.ground_mask
    return (speed >= 3.0) & near, near


def _precision_recall(scene: Scene, labels: AutoLabels, name: str) -> tuple[float, float]:
    tp = fp = fn = 0
    for f, fl in zip(scene.frames, labels.frames):
        truth, near = _truth(f, scene.sensor_period_s)
        pred = (getattr(fl, name) > 0) & near
        tp += int((pred & truth).sum())
        fp += int((pred & ~truth).sum())
        fn += int((~pred & truth).sum())
    return tp / max(1, tp + fp), tp / max(1, tp + fn)


def test_sim_scene_labels(sim_scene, sim_labels):
    """Moving vehicles are mostly dynamic, static structures mostly not.

    Measured (av2 rig, column_scale 0.3, 5 frames, highway preset, defaults): dufo precision
    1.00 / recall 0.41, label precision 0.994 / recall 0.80, 0.8 % of the static structures
    labelled (reference-equivalent: label 1.00 / 0.77, 0 %; full resolution, 12 frames: see
    docs/autolabel-results.md). DUFOMap cannot see a vehicle driving away from the sensor as
    dynamic in the last frames (its new position was never seen empty), which the label
    function's cluster vote partly recovers through NND.
    """
    assert sim_labels.config.name == "highway"  # the simulator's eval_preset
    assert len(sim_labels.frames) == len(sim_scene)
    p, r = _precision_recall(sim_scene, sim_labels, "dufo")
    assert p > 0.95 and r > 0.15, (p, r)
    p, r = _precision_recall(sim_scene, sim_labels, "label")
    assert p > 0.95 and r > 0.5, (p, r)
    # static structures (guard rails, signs, poles: not ground, instance 0) are almost never dynamic
    static = np.concatenate([(~f.ground_mask) & (f.gt.instance_id == 0) for f in sim_scene.frames])
    for name in ("dufo", "label"):
        pred = np.concatenate([getattr(fl, name) > 0 for fl in sim_labels.frames])
        assert pred[static].mean() < 0.02, name
    for f, fl in zip(sim_scene.frames, sim_labels.frames):
        assert not fl.dufo[f.ground_mask].any() and not fl.cluster[f.ground_mask].any()
        assert not fl.nnd[f.ground_mask].any()
        assert set(np.unique(fl.label)) <= set(np.unique(shift_cluster_id(fl.cluster)))
        assert (fl.label != 1).all()  # 1 is reserved
    t = sim_labels.timings_s
    assert len(t["per_frame"]) == len(sim_scene) and t["total"] > 0
    assert {"dufomap", "cluster", "nnd", "total", "per_frame_stages", "windows"} <= set(t)
    assert t["origins"] == "lidar_origins_m"  # the simulator records its mounts


def test_written_file_dtypes_order_and_read_back(tmp_path, sim_scene, sim_labels):
    path = write_labeled_scene(sim_scene, sim_labels, tmp_path / "labeled.h5")
    assert path.exists() and not (tmp_path / "labeled.h5.tmp").exists()
    want = {"dufo": np.uint8, "cluster": np.int16, "dufocluster": np.int16, "nnd": np.uint8,
            "label": np.int16}
    with h5py.File(path, "r") as h:
        cfg = AutoLabelConfig.from_json(h.attrs["autolabel_config"])
        assert cfg == sim_labels.config
        assert json.loads(h.attrs["autolabel_timings_s"])["windows"] == 1
        for f, fl in zip(sim_scene.frames, sim_labels.frames):
            g = h[f.key]
            np.testing.assert_array_equal(g["lidar"][()], f.points)  # point order kept
            assert g.attrs["autolabel_cost_s"] > 0
            for name, dt in want.items():
                assert g[name].dtype == dt and g[name].shape == (f.num_points,)
                np.testing.assert_array_equal(g[name][()], getattr(fl, name))
    back = read_scene(path)  # the hostile-file checker accepts the labelled file
    assert len(back) == len(sim_scene)
    for a, b in zip(back.frames, sim_scene.frames):
        np.testing.assert_array_equal(a.points, b.points)
    # a labelled file can itself be labelled again (the label datasets are replaced)
    write_labeled_scene(back, sim_labels, path)
    with pytest.raises(InputError, match="labels"):
        write_labeled_scene(Scene(frames=sim_scene.frames[:2], sensor_period_s=0.1), sim_labels,
                            tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


def test_deterministic_bytes(tmp_path):
    """Two runs, default settings (single-threaded DUFOMap, every deviation on), same bytes.

    (Multi-threaded DUFOMap, ``dufo_num_threads=0``, is not deterministic: measured 5-26 of the
    ~100k dufo labels of a 5-frame scene differ from run to run and between processes.)
    """
    scene = _small_sim(frames=3)
    a = autolabel_scene(scene, "highway")
    b = autolabel_scene(scene, AUTOLABEL_PRESETS["highway"])
    assert AUTOLABEL_PRESETS["highway"].dufo_num_threads == 1
    for fa, fb in zip(a.frames, b.frames):
        for name, arr in fa.arrays().items():
            assert arr.tobytes() == getattr(fb, name).tobytes(), name
    pa = write_labeled_scene(scene, a, tmp_path / "a.h5")
    pb = write_labeled_scene(scene, b, tmp_path / "b.h5")
    with h5py.File(pa, "r") as ha, h5py.File(pb, "r") as hb:
        for key in ha:
            for name in ("dufo", "cluster", "dufocluster", "nnd", "label"):
                assert ha[key][name][()].tobytes() == hb[key][name][()].tobytes()


def test_seflow_auto_variant_and_frame_labels_api(sim_scene, sim_labels):
    cfg = sim_labels.config.with_(label_fn="seflow_auto")
    from himo_lib.autolabel import apply_label_fn

    for fl in sim_labels.frames:
        lab = apply_label_fn(cfg, fl.dufo, fl.cluster, fl.dufocluster, fl.nnd)
        np.testing.assert_array_equal(lab, seflow_auto(fl.dufo, fl.dufocluster))
        assert isinstance(fl, FrameLabels) and fl.counts()["points"] == fl.label.size


def test_library_errors():
    one = Scene(frames=moving_car_scene().frames[:1], sensor_period_s=0.1)
    with pytest.raises(InputError, match="frames"):
        autolabel_scene(one)
    with pytest.raises(ConfigError):
        autolabel_scene(moving_car_scene(), "nope")


def test_on_frame_callback_and_progress():
    scene = moving_car_scene(n_frames=3)  # tiny: ~100 points, too few to cluster
    calls = []
    labels = autolabel_scene(scene, "av2", progress=True, on_frame=lambda d, n: calls.append((d, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    for f, fl in zip(scene.frames, labels.frames):
        assert fl.key == f.key and fl.cluster.shape == (f.num_points,)


# --------------------------------------------------------------------------------------------
# CLI


def _invoke(*args):
    return CliRunner(mix_stderr=False).invoke(cli, [str(a) for a in args])


def test_cli_one_frame_scene_exits_2(tmp_path):
    p = tmp_path / "one.h5"
    write_scene(Scene(frames=moving_car_scene().frames[:1], sensor_period_s=0.1), p)
    res = _invoke("autolabel", p, "-o", tmp_path / "l.h5")
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith("error: frames:") and "at least 2" in res.stderr
    assert not (tmp_path / "l.h5").exists()


def test_cli_poseless_file_exits_2(tmp_path):
    p = tmp_path / "nopose.h5"
    write_scene(moving_car_scene(), p)
    with h5py.File(p, "r+") as h:
        for key in h:
            del h[key]["pose"]
    res = _invoke("autolabel", p, "-o", tmp_path / "l.h5")
    assert res.exit_code == 2
    assert "pose" in res.stderr and "missing" in res.stderr and "Traceback" not in res.stderr


def test_cli_nan_points_exit_2(tmp_path):
    p = tmp_path / "nan.h5"
    write_scene(moving_car_scene(), p)
    with h5py.File(p, "r+") as h:
        key = sorted(h.keys(), key=int)[1]
        pts = h[key]["lidar"][()]
        pts[3, 1] = np.nan
        del h[key]["lidar"]
        h[key].create_dataset("lidar", data=pts)
    res = _invoke("autolabel", p, "-o", tmp_path / "l.h5")
    assert res.exit_code == 2
    assert res.stderr.startswith(f"error: {key}/lidar: ") and "NaN" in res.stderr


def test_cli_bad_origins_and_preset_exit_2(tmp_path):
    p = tmp_path / "s.h5"
    write_scene(Scene(frames=moving_car_scene().frames, sensor_period_s=0.1,
                      attrs={"lidar_origins_m": "{broken"}), p)
    res = _invoke("autolabel", p, "-o", tmp_path / "l.h5")
    assert res.exit_code == 2 and res.stderr.startswith("error: lidar_origins_m:")
    res = _invoke("autolabel", p, "-o", tmp_path / "l.h5", "--preset", "mars")
    assert res.exit_code == 2  # click's own usage error


def test_cli_small_scene(tmp_path):
    p = tmp_path / "s.h5"
    write_scene(_small_sim(frames=3), p)
    out = tmp_path / "l.h5"
    res = _invoke("autolabel", p, "-o", out, "--label-fn", "seflow_auto", "--window", "2")
    assert res.exit_code == 0, res.stderr + res.output
    assert "wrote" in res.output and "seflow_auto" in res.output and "dufo" in res.output
    with h5py.File(out, "r") as h:
        assert json.loads(h.attrs["autolabel_config"])["window_frames"] == 2
        assert json.loads(h.attrs["autolabel_timings_s"])["windows"] == 2


# --------------------------------------------------------------------------------------------
# real data


@pytest.mark.realdata
@pytest.mark.slow
def test_cli_on_real_av2_log(tmp_path):
    root = shared_data_dir()
    if root is None or not (root / AV2_LOG).is_dir():
        pytest.skip("real AV2 log not found: expected ../shared/data/" + AV2_LOG +
                    " beside the repo or under $HIMO_SHARED_DATA")
    out = tmp_path / "av2_labeled.h5"
    res = _invoke("autolabel", root / AV2_LOG, "-o", out)
    assert res.exit_code == 0, res.stderr + res.output
    assert "preset av2" in res.output and "origins: lidar_origins_m" in res.output
    with h5py.File(out, "r") as h:
        keys = sorted(h.keys(), key=int)
        assert keys == ["315966265259836000", "315966265360032000"]
        assert json.loads(h.attrs["lidar_origins_m"])["1"] == pytest.approx([1.35018, 0.0, 1.64042], abs=1e-4)
        for k in keys:
            g = h[k]
            n = g["lidar"].shape[0]
            for name in ("dufo", "cluster", "dufocluster", "nnd", "label"):
                assert g[name].shape == (n,)
            assert g["cluster"][()].max() > 50  # a city block has many objects
            assert not g["dufo"][()][g["ground_mask"][()]].any()
    back = read_scene(out)
    assert [f.num_points for f in back.frames] == [99_229, 99_466]


# --------------------------------------------------------------------------------------------
# deviations from the reference (issue 10): each option pinned on constructed cases


def _frame(points, *, x: float = 0.0, dt=None, lidar_id=None, ground=None, ts: int = 0,
           ego_next=None, yaw: float = 0.0) -> Frame:
    p = np.asarray(points, np.float64)
    n = len(p)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return Frame.build(timestamp_ns=ts, points=p, lidar_dt_s=np.zeros(n) if dt is None else dt,
                       lidar_id=np.ones(n) if lidar_id is None else lidar_id,
                       world_T_ego=se3(rot, (x, 0.0, 0.0)),
                       ground_mask=np.zeros(n, bool) if ground is None else ground,
                       ego_next_T_ego=ego_next)


def test_reference_equivalent_and_deviations():
    from himo_lib.autolabel.config import REFERENCE_VALUES

    cfg = AUTOLABEL_PRESETS["highway"]
    ref = cfg.reference_equivalent()
    assert ref.deviations() == {}
    for k, v in REFERENCE_VALUES.items():
        assert getattr(ref, k) == v
    # the defaults switch on the measured deviations; the reference constants stay
    assert set(cfg.deviations()) == {"blind_nnd_ratio", "temporal_radius_m", "noise_inherit_m",
                                     "dufo_origin_slices"}
    assert (ref.nnd_tau_m, ref.tau1, ref.tau2, ref.dufo_resolution_m) == (0.32, 0.01, 0.05, 0.15)
    assert ref.name == "highway" and AutoLabelConfig.from_json(ref.to_json()) == ref
    for bad in ({"temporal_min_vote": 1.5}, {"blind_nnd_tau_m": 5.0}, {"blind_probe_m": 0.0},
                {"dufo_origin_slices": -1}, {"blind_spacing_k": 0}, {"noise_inherit_m": -1.0}):
        with pytest.raises(ConfigError):
            cfg.with_(**bad)


def test_sweep_ego_motion_and_per_firing_origins():
    """``dufo_origin_slices``: the rays of each time slice start where the LiDAR was at the
    slice's mean firing time (ego at 25 m/s: 2.5 m per 0.1 s sweep); 0 keeps the reference's one
    origin at the sweep's reference pose."""
    from himo_lib.autolabel.dufo import pose_fraction, sweep_ego_motion

    dt = np.arange(40) * 0.0025  # 0 .. 97.5 ms
    pts = np.c_[np.full(40, 20.0), np.linspace(-5, 5, 40), np.zeros(40)]
    f0 = _frame(pts, x=0.0, dt=dt, ts=0, ego_next=se3(translation=(-2.5, 0, 0)))
    f1 = _frame(pts, x=2.5, dt=dt, ts=100_000_000)  # no ego_next_T_ego: the poses are used
    scene = Scene(frames=(f0, f1), sensor_period_s=0.1)
    rel, span = sweep_ego_motion(scene, 0)
    np.testing.assert_allclose(rel[:3, 3], [2.5, 0, 0])
    assert span == pytest.approx(0.1)
    rel1, span1 = sweep_ego_motion(scene, 1)  # the last frame repeats the previous motion
    np.testing.assert_allclose(rel1[:3, 3], [2.5, 0, 0])
    assert span1 == pytest.approx(0.1)
    mount = np.array([1.35, 0.0, 2.0])
    sel = np.arange(40)
    cfg = AUTOLABEL_PRESETS["av2"].reference_equivalent()
    runner = DufoRunner(scene, cfg, [f.ground_mask for f in scene.frames])
    (idx, o), = runner._ray_groups(0, sel, mount)  # the reference: one group at the mount
    np.testing.assert_array_equal(idx, sel)
    np.testing.assert_allclose(o, mount)
    runner = DufoRunner(scene, cfg.with_(dufo_origin_slices=4), [f.ground_mask for f in scene.frames])
    groups = runner._ray_groups(0, sel, mount)
    assert len(groups) == 4
    np.testing.assert_array_equal(np.sort(np.concatenate([g[0] for g in groups])), sel)
    for k, (idx, o) in enumerate(groups):
        np.testing.assert_array_equal(idx, np.arange(10 * k, 10 * k + 10))  # 25 ms slices
        mean_dt = dt[idx].astype(np.float32).astype(np.float64).mean()
        np.testing.assert_allclose(o, mount + [25.0 * mean_dt, 0, 0], atol=1e-6)
    # a turning ego: half the motion is half the yaw and half the translation
    turn = se3(np.array([[np.cos(0.2), -np.sin(0.2), 0], [np.sin(0.2), np.cos(0.2), 0], [0, 0, 1]]),
               (2.0, 0.4, 0.0))
    half = pose_fraction(turn, 0.5)
    np.testing.assert_allclose(half[:3, :3], se3(np.array([[np.cos(0.1), -np.sin(0.1), 0],
                                                            [np.sin(0.1), np.cos(0.1), 0],
                                                            [0, 0, 1]]))[:3, :3], atol=1e-12)
    np.testing.assert_allclose(half[:3, 3], [1.0, 0.2, 0.0])


def test_blind_clusters_rule():
    """Blind = at most ``max_seen`` of the cluster's probes seen empty; moving = more than
    ``ratio`` with blind NND; near = centroid within ``max_range_m``."""
    from himo_lib.autolabel.labels import blind_clusters

    cluster = np.repeat(np.arange(1, 5), 10).astype(np.int16)  # 4 clusters of 10 points
    seen = np.zeros(40, np.uint8)
    nnb = np.zeros(40, bool)
    nnb[0:3] = True               # c1: 0.3 > 0.2, nothing seen: blind and moving
    seen[10:12] = 1               # c2: 0.2 seen > 0.1 -> DUFOMap saw it (not blind)
    nnb[10:15] = True
    seen[20] = 1                  # c3: 0.1 seen (= max_seen, still blind) but nnd 0.2 is not > 0.2
    nnb[20:22] = True
    nnb[30:40] = True             # c4: blind, moving, but far away (checked below)
    pts = np.zeros((40, 3))
    pts[30:40, 0] = 40.0
    out = blind_clusters(cluster, seen, nnb, max_seen=0.1, ratio=0.2)
    assert out.tolist() == [False, True, False, False, True]
    out = blind_clusters(cluster, seen, nnb, max_seen=0.1, ratio=0.2, points=pts, max_range_m=35.0)
    assert out.tolist() == [False, True, False, False, False]
    # apply_label_fn: the blind cluster is labelled (shifted id), the reference rule alone is not
    from himo_lib.autolabel import apply_label_fn

    cfg = AUTOLABEL_PRESETS["highway"].with_(blind_nnd_ratio=0.2)  # the ratio used above
    z8 = np.zeros(40, np.uint8)
    lab = apply_label_fn(cfg, z8, cluster, cluster, z8, seen=seen, nnd_blind=nnb, points=pts)
    assert lab.tolist() == [2] * 10 + [0] * 30
    assert not apply_label_fn(cfg, z8, cluster, cluster, z8).any()  # no probes: reference rule
    assert not apply_label_fn(cfg.with_(blind_nnd_ratio=0.0), z8, cluster, cluster, z8, seen=seen,
                              nnd_blind=nnb).any()
    assert not apply_label_fn(cfg.with_(label_fn="seflow_auto"), z8, cluster, cluster, z8, seen=seen,
                              nnd_blind=nnb).any()


def test_dufo_probe_seen():
    """The probe 0.6 m in front of a surface is void (seen empty) where DUFOMap integrated rays
    (a dense wall at 10 m), not where it could not (a wall at 60 m, beyond the 50 m ray range)."""
    g = np.arange(-2.0, 2.0, 0.05)
    yy, zz = np.meshgrid(g, g)
    near = np.c_[np.full(yy.size, 10.0), yy.ravel(), zz.ravel() + 1.0]
    far = np.c_[np.full(yy.size, 60.0), 6 * yy.ravel(), 6 * zz.ravel() + 1.0]
    pts = np.r_[near, far]
    frames = tuple(_frame(pts, x=0.001 * i, ts=i * 100_000_000) for i in range(2))
    scene = Scene(frames=frames, sensor_period_s=0.1, attrs={"lidar_origins_m": json.dumps({"1": [0, 0, 1.0]})})
    for cfg, expect in ((AUTOLABEL_PRESETS["av2"], True), (AUTOLABEL_PRESETS["av2"].with_(blind_nnd_ratio=0.0), False)):
        runner = DufoRunner(scene, cfg, [f.ground_mask for f in scene.frames])
        runner.segment_window(plan_windows(2, 160)[0])
        assert (0 in runner.seen) == expect
        if expect:
            s = runner.seen[0]
            assert s.dtype == np.uint8 and s.shape == (len(pts),)
            assert s[:len(near)].mean() > 0.8, s[:len(near)].mean()
            assert s[len(near):].sum() == 0


def test_blind_nnd_spacing_factor():
    """The blind rule's NND: ``d ≥ max(τ_b, κ · gap)`` with gap = the other sweep's distance to
    its k-th neighbour at the match: a 0.5 m miss is motion against a 5 cm grid, sampling against
    a 1 m grid."""
    from scipy.spatial import cKDTree

    from himo_lib.autolabel.core import _nnd_blind

    cfg = AUTOLABEL_PRESETS["highway"]
    for spacing, expect in ((0.05, True), (1.0, False)):
        g = np.arange(0.0, 10.0, spacing)
        other = np.c_[g, np.zeros_like(g), np.zeros_like(g)]
        tree = cKDTree(other)
        d, k = tree.query(np.array([[5.0, 0.5, 0.0]]), k=1)
        d, k = np.atleast_1d(d), np.atleast_1d(k)
        out = _nnd_blind(cfg, d, k, tree, 0.32, 4.4, np.zeros(1, bool))
        assert out.tolist() == [expect]
        assert _nnd_blind(cfg.with_(blind_spacing_factor=0.0), d, k, tree, 0.32, 4.4,
                          np.zeros(1, bool)).tolist() == [True]  # the fixed threshold alone
    assert _nnd_blind(cfg, np.array([0.5]), np.array([0]), cKDTree(np.zeros((5, 3)) + np.arange(5)[:, None]),
                      0.32, 4.4, np.ones(1, bool)).tolist() == [False]  # ground never


def _blob(center, n: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3)) + np.asarray(center, float)


def test_persistent_clusters():
    """A blind candidate persists when a candidate of the previous or next frame lies within the
    radius of most of its points (after the ego motion: the ego drives 1 m per frame here)."""
    from himo_lib.autolabel.temporal import persistent_clusters

    a, b = _blob((10, 5, 1)), _blob((20, -5, 1), seed=1)
    pts = np.r_[a, b]
    frames = tuple(_frame(pts - [i, 0, 0], x=float(i), ts=i * 100_000_000) for i in range(3))
    scene = Scene(frames=frames, sensor_period_s=0.1)
    cl = np.r_[np.ones(30), 2 * np.ones(30)].astype(np.int16)
    ground = [f.ground_mask for f in frames]
    cand = [np.array([False, False, True]), np.array([False, True, True]), np.array([False, False, False])]
    out = persistent_clusters(scene, ground, [cl] * 3, cand, 1.0, 0.3)
    # cluster 1 is a candidate in frame 1 only: a one-off; cluster 2 in frames 0 and 1: persists
    assert [m.tolist() for m in out] == [[False, False, True], [False, False, True], [False, False, False]]
    assert [m.tolist() for m in persistent_clusters(scene, ground, [cl] * 3, cand, 0.0, 0.3)] == \
        [m.tolist() for m in cand]


def test_temporal_vote():
    """A cluster the reference rule left static becomes dynamic when its points find a dynamic
    cluster of the neighbouring frame within the radius and it has evidence of its own; the vote
    is carried frame by frame (backward, then forward)."""
    from himo_lib.autolabel.temporal import temporal_vote

    obj, wall, lone = _blob((10, 0, 1)), _blob((10, 4, 1), seed=1), _blob((-10, 0, 1), seed=2)
    pts = np.r_[obj, wall, lone]
    n = 4
    frames = tuple(_frame(pts - [0.5 * i, 0, 0], x=0.5 * i, ts=i * 100_000_000) for i in range(n))
    scene = Scene(frames=frames, sensor_period_s=0.1)
    cl = np.r_[np.ones(30), 2 * np.ones(30), 3 * np.ones(30)].astype(np.int16)
    ground = [f.ground_mask for f in frames]
    dufo = np.zeros(90, np.uint8)
    dufo[:6] = 1      # the object: 0.2 of its points DUFO-dynamic (> temporal_min_ratio 0.1)
    dufo[60:66] = 1   # the lone cluster has evidence too, but no dynamic neighbour
    nnd = np.zeros(90, np.uint8)
    labels = [np.zeros(90, np.int16) for _ in range(n)]
    labels[n - 1][:30] = 2  # only the last frame's reference rule found the object
    cfg = AUTOLABEL_PRESETS["highway"]
    out = temporal_vote(scene, ground, [cl] * n, labels, [dufo] * n, [nnd] * n, cfg)
    for lab in out:
        assert lab.dtype == np.int16
        assert lab[:30].tolist() == [2] * 30   # carried from frame 3 back to frame 0
        assert not lab[30:].any()              # the wall (no evidence) and the lone cluster stay
    weak = dufo.copy()
    weak[3:6] = 0  # 0.1 of the object: not > temporal_min_ratio
    out = temporal_vote(scene, ground, [cl] * n, labels, [weak] * n, [nnd] * n, cfg)
    assert [int(l.any()) for l in out] == [0, 0, 0, 1]
    out = temporal_vote(scene, ground, [cl] * n, labels, [dufo] * n, [nnd] * n,
                        cfg.with_(temporal_radius_m=0.0))
    assert [int(l.any()) for l in out] == [0, 0, 0, 1]  # off: the reference's labels
    out = temporal_vote(scene, ground, [cl] * n, labels, [dufo] * n, [nnd] * n,
                        cfg.with_(temporal_min_matched=31))
    assert [int(l.any()) for l in out] == [0, 0, 0, 1]  # too few matches


def test_inherit_noise():
    from himo_lib.autolabel.temporal import inherit_noise

    pts = np.array([[0, 0, 0], [0.2, 0, 0], [0.5, 0, 0], [5, 0, 0], [5.2, 0, 0], [0.1, 0.1, 0.0]], float)
    cluster = np.array([1, 0, 0, 2, 0, 0], np.int16)
    label = np.array([2, 0, 0, 0, 0, 0], np.int16)
    ground = np.array([False, False, False, False, False, True])
    out = inherit_noise(pts, ground, cluster, label, 0.3)
    # 0.2 m from the dynamic point: inherits 2; 0.5 m: too far; near the static cluster: 0; ground: 0
    assert out.tolist() == [2, 2, 0, 0, 0, 0]
    assert inherit_noise(pts, ground, cluster, label, 0.0).tolist() == label.tolist()


def test_reference_equivalent_labels_and_cluster_reuse(sim_scene, sim_labels):
    """With every deviation off the label is the reference rule on the frame's own arrays;
    ``clusters=`` reuses a run's HDBSCAN output and gives the same bytes."""
    cfg = sim_labels.config.reference_equivalent()
    ref = autolabel_scene(sim_scene, cfg, clusters=[fl.cluster for fl in sim_labels.frames])
    for fl in ref.frames:
        np.testing.assert_array_equal(fl.label, seflowpp_auto(fl.dufo, fl.cluster, fl.nnd,
                                                              tau1=cfg.tau1, tau2=cfg.tau2))
    again = autolabel_scene(sim_scene, sim_labels.config, clusters=[fl.cluster for fl in sim_labels.frames])
    for a, b in zip(again.frames, sim_labels.frames):
        for name, arr in a.arrays().items():
            assert arr.tobytes() == getattr(b, name).tobytes(), name
    # the deviations only add dynamic clusters on this scene: the default labels more
    n_ref = sum(int((fl.label > 0).sum()) for fl in ref.frames)
    n_def = sum(int((fl.label > 0).sum()) for fl in sim_labels.frames)
    assert n_def >= n_ref
    with pytest.raises(InputError, match="clusters"):
        autolabel_scene(sim_scene, cfg, clusters=[fl.cluster for fl in sim_labels.frames][:2])


def test_refine_order_and_temporal_votes_blind():
    """``_refine``: the blind rule's (persistent) clusters are added, and they vote in the
    temporal vote only with ``temporal_votes_blind``."""
    from himo_lib.autolabel.core import FrameLabels, _refine

    obj = _blob((10, 0, 1))
    frames = tuple(_frame(obj - [0.5 * i, 0, 0], x=0.5 * i, ts=i * 100_000_000) for i in range(3))
    scene = Scene(frames=frames, sensor_period_s=0.1)
    ground = [f.ground_mask for f in frames]
    cl = np.ones(30, np.int16)
    zero8 = np.zeros(30, np.uint8)
    dufo2 = zero8.copy()
    dufo2[:6] = 1  # frame 2: own evidence (0.2 > temporal_min_ratio) but not blind
    seen = [np.zeros(30, np.uint8), np.zeros(30, np.uint8), np.ones(30, np.uint8)]
    nnb = [np.ones(30, bool), np.ones(30, bool), np.zeros(30, bool)]  # frames 0, 1: blind movers
    results = [FrameLabels(key=f.key, dufo=d, cluster=cl, dufocluster=cl, nnd=zero8,
                           label=np.zeros(30, np.int16))
               for f, d in zip(frames, (zero8, zero8, dufo2))]
    pending = {i: (np.zeros(30, np.int16), seen[i], nnb[i]) for i in range(3)}
    cfg = AUTOLABEL_PRESETS["highway"]
    out = _refine(scene, cfg, ground, results, pending)
    assert [int((r.label == 2).sum()) for r in out] == [30, 30, 0]
    out = _refine(scene, cfg.with_(temporal_votes_blind=True), ground, results, pending)
    assert [int((r.label == 2).sum()) for r in out] == [30, 30, 30]
    out = _refine(scene, cfg.with_(blind_persist_fraction=1.0), ground, results, pending)
    assert [int(r.label.any()) for r in out] == [0, 0, 0]  # nothing persists: no blind labels
