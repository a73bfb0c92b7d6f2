"""SeFlow++ network inputs, the 3-frame windows of labelled scenes and ``himo train``
(himo_lib.models.inputs / data / train / cli_train).

Kept small: one tiny simulated scene (4 frames at a tenth of the columns, ~9.6k points), auto-
labelled once per module; the determinism, resume and validation tests train a 64×64-cell test
network (the compact preset is trained once, through the CLI)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from himo_lib.errors import InputError  # noqa: E402
from himo_lib.estimators.base import window  # noqa: E402
from himo_lib.geometry import transform_points  # noqa: E402
from himo_lib.models.inputs import network_inputs  # noqa: E402
from himo_lib.motion import residual_from_full_flow, next_T_cur  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402

SIM = dict(column_scale=0.1)


@pytest.fixture(scope="module")
def sim3():
    return simulate("av2", frames=3, seed=2, **SIM)


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    from himo_lib.autolabel import autolabel_scene, write_labeled_scene

    scene = simulate("av2", frames=4, seed=0, **SIM)
    path = tmp_path_factory.mktemp("lab") / "tiny_labeled.h5"
    write_labeled_scene(scene, autolabel_scene(scene), path)
    return path


@pytest.fixture(scope="module")
def val_scene(tmp_path_factory):
    from himo_lib.io.h5 import write_scene

    return write_scene(simulate("av2", frames=3, seed=5, **SIM), tmp_path_factory.mktemp("val") / "val.h5")


def tiny_config():
    from himo_lib.models.config import ModelConfig

    return ModelConfig(voxel_size=(0.8, 0.8, 6.0), point_cloud_range=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0),
                       feat_channels=8, encoder_channels=(8, 16, 32), encoder_blocks=(1, 1, 1), preset="test-tiny")


# ------------------------------------------------------------------ inputs
def test_static_points_land_on_themselves(sim3):
    """Frame t moved with T(t+1←t) and frame t−1 moved with T(t+1←t−1): a static surface point is
    where frame t+1 would see it (p + GT full flow), i.e. zero residual in every cloud."""
    w = window(sim3, 1)
    ni = network_inputs(w, None)
    cur, prev = sim3.frames[1], sim3.frames[0]
    st0 = cur.gt.instance_id[ni.index0] == 0
    assert st0.sum() > 1000
    np.testing.assert_allclose(ni.pc0[st0], (cur.points + cur.gt.flow)[ni.index0][st0], atol=2e-5)
    sth = prev.gt.instance_id[ni.indexh] == 0
    expect_h = transform_points(w.next_T_cur, (prev.points + prev.gt.flow)[ni.indexh])
    np.testing.assert_allclose(ni.pch1[sth], expect_h[sth], atol=2e-5)
    np.testing.assert_array_equal(ni.pc1, sim3.frames[2].points[ni.index1])
    assert not ni.first and not ni.mirrored


def test_index_maps_and_ground(sim3):
    w = window(sim3, 1)
    ni = network_inputs(w, None)
    for idx, frame, pts in ((ni.index0, sim3.frames[1], ni.pc0), (ni.index1, sim3.frames[2], ni.pc1),
                            (ni.indexh, sim3.frames[0], ni.pch1)):
        assert idx.dtype == np.int64 and np.all(np.diff(idx) > 0)  # point order kept
        assert not frame.ground_mask[idx].any()
        np.testing.assert_array_equal(idx, np.flatnonzero(~frame.ground_mask))  # no crop: every non-ground point
        assert pts.dtype == np.float32 and pts.shape == (idx.size, 3)
    # without a stored mask the grid fit is used; an explicit mask is honoured
    g = np.zeros(sim3.frames[1].num_points, bool)
    ni2 = network_inputs(w, None, ground=(None, g, None))
    assert ni2.index0.size == sim3.frames[1].num_points
    with pytest.raises(InputError, match=r"ground\[cur\]"):
        network_inputs(w, None, ground=(None, g[:5], None))


def test_crop_to_range(sim3):
    w = window(sim3, 1)
    full = network_inputs(w, None)
    cropped = network_inputs(w, tiny_config())
    assert 0 < cropped.index0.size < full.index0.size
    assert np.all(np.abs(cropped.pc0[:, :2]) < 25.6) and np.all(np.abs(cropped.pc1[:, :2]) < 25.6)
    assert np.all(network_inputs(w, tiny_config(), crop=False).index0 == full.index0)


def test_residual_flow_back_to_frame_t(sim3):
    """The GT residual flow, rotated into the network frame, comes back as frame t's residual."""
    f = sim3.frames[1]
    w = window(sim3, 1)
    ni = network_inputs(w, None)
    r = residual_from_full_flow(f, f.gt.flow, next_T_cur(sim3, 1))
    net = r[ni.index0] @ np.asarray(w.next_T_cur)[:3, :3].T
    back = ni.residual_flow(net)
    np.testing.assert_allclose(back[ni.index0], r[ni.index0], atol=1e-5)
    assert not back[f.ground_mask].any()
    with pytest.raises(InputError, match="flow"):
        ni.residual_flow(net[:-1])


def test_edge_windows(sim3):
    first = network_inputs(window(sim3, 0), None)
    assert first.first and not first.mirrored
    np.testing.assert_array_equal(first.pch1, first.pc0)
    np.testing.assert_array_equal(first.indexh, first.index0)
    last_w = window(sim3, 2)
    last = network_inputs(last_w, None)
    assert last.mirrored and not last.first
    # pc1 is frame t−1 as is; pc0 is frame t moved into t−1's frame
    np.testing.assert_array_equal(last.pc1, sim3.frames[1].points[last.index1])
    np.testing.assert_allclose(last.pc0, transform_points(np.linalg.inv(last_w.cur_T_prev),
                                                          sim3.frames[2].points[last.index0]), atol=1e-4)
    # a motion t → t−1 of −v (in t−1's axes) comes back as +v in frame t's axes
    v = np.array([1.0, 0.5, 0.0])
    back = last.residual_flow(np.tile(-(last_w.cur_T_prev[:3, :3].T @ v), (last.index0.size, 1)))
    np.testing.assert_allclose(back[last.index0], np.tile(v, (last.index0.size, 1)), atol=1e-5)
    lone = window(type(sim3)(frames=sim3.frames[:1], sensor_period_s=sim3.sensor_period_s), 0)
    with pytest.raises(InputError, match="neighbour"):
        network_inputs(lone, None)


# ------------------------------------------------------------------ data
def test_windows_and_labels(labeled):
    from himo_lib.io.h5 import read_scene
    from himo_lib.models.data import WindowDataset, read_frame_labels

    ds = WindowDataset([labeled], tiny_config())
    assert [w.index for w in ds.windows] == [1, 2]  # centre frames with both neighbours
    scene = read_scene(labeled)
    labels = read_frame_labels(labeled, scene)
    for w in ds.windows:
        t = w.index
        np.testing.assert_array_equal(w.label0, labels[t][w.inputs.index0])
        np.testing.assert_array_equal(w.label1, labels[t + 1][w.inputs.index1])
        np.testing.assert_array_equal(w.labelh, labels[t - 1][w.inputs.indexh])
        assert (w.label0 > 1).sum() > 256  # the scene exercises the dynamic terms
    assert not np.array_equal(ds.epoch_order(0), ds.epoch_order(1)) or len(ds) < 3
    np.testing.assert_array_equal(ds.epoch_order(3), WindowDataset([labeled], tiny_config()).epoch_order(3))
    assert [w.index for w in WindowDataset([labeled], tiny_config(), max_windows=1).windows] == [1]
    aug = WindowDataset([labeled], tiny_config(), augment=True)
    a, b = aug.item(0, 0), aug.item(0, 0)
    np.testing.assert_array_equal(a.inputs.pc0, b.inputs.pc0)
    assert not np.array_equal(a.inputs.pc0, ds[0].inputs.pc0)


def test_windows_without_points_are_skipped(labeled, tmp_path):
    import h5py

    from himo_lib.models.data import WindowDataset

    p = tmp_path / "ground3.h5"
    p.write_bytes(labeled.read_bytes())
    with h5py.File(p, "r+") as f:
        key = sorted(f.keys(), key=int)[3]
        f[key]["ground_mask"][...] = True  # frame 3 is all ground: window t = 2 has no pc1
    assert [w.index for w in WindowDataset([p], None).windows] == [1]
    with h5py.File(p, "r+") as f:
        key = sorted(f.keys(), key=int)[1]
        f[key]["ground_mask"][...] = True  # frame 1 too: window t = 1 has no pc0
    with pytest.raises(InputError, match="no training window has points"):
        WindowDataset([p], None)


def test_unlabelled_and_short_scenes_are_refused(tmp_path, sim3):
    from himo_lib.io.h5 import write_scene
    from himo_lib.models.data import WindowDataset

    plain = write_scene(sim3, tmp_path / "plain.h5")
    with pytest.raises(InputError, match=r"label.*himo autolabel"):
        WindowDataset([plain], None)
    with pytest.raises(InputError, match="no training scenes"):
        WindowDataset([], None)


# ------------------------------------------------------------------ training
def _state(run_dir):
    from himo_lib.models.files import load_model

    model, meta = load_model(run_dir / "last.pt")
    return model.state_dict(), meta


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_cli_compact_run(labeled, tmp_path):
    from himo_lib.cli import main

    run = tmp_path / "run"
    res = CliRunner().invoke(main, ["train", str(labeled), "-o", str(run), "--preset", "compact", "--epochs", "2",
                                    "--max-windows", "1", "--batch-size", "1", "--threads", "2",
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    for name in ("last.pt", "last.state.pt", "best.pt", "log.csv", "loss.png"):
        assert (run / name).is_file(), name
    rows = list(csv.DictReader((run / "log.csv").open()))
    train_rows = [r for r in rows if r["kind"] == "train"]
    assert len(train_rows) == 2 and [r["kind"] for r in rows].count("epoch") == 2
    for r in train_rows:
        assert math.isfinite(float(r["loss"])) and float(r["loss"]) > 0
        assert float(r["windows_per_s"]) > 0
    assert float(train_rows[1]["lr"]) == pytest.approx(2e-5)  # StepLR: step max(1, 2 // 3) = 1, γ 0.1
    _, meta = _state(run)
    assert meta["preset"] == "compact" and meta["seed"] == 42069 and meta["epochs_done"] == 2
    assert meta["training_scenes"][0]["name"] == labeled.name and len(meta["training_scenes"][0]["sha256"]) == 64
    assert meta["name"] == "seflowpp-compact" and labeled.name in meta["trained_on"]
    assert meta["command"].startswith("himo train ") and "--epochs 2" in meta["command"] and meta["wall_time_s"] > 0
    # a second run into the same folder without --resume is refused
    res = CliRunner().invoke(main, ["train", str(labeled), "-o", str(run), "--no-progress"])
    assert res.exit_code == 2 and "--resume" in res.output
    # extended with --resume: the meta keeps the command that set the run up (its settings are
    # the run's, not the resume command's defaults) and lists the resume command after it
    res = CliRunner().invoke(main, ["train", "-o", str(run), "--resume", "--epochs", "3", "--no-progress"])
    assert res.exit_code == 0, res.output
    _, meta3 = _state(run)
    assert meta3["epochs_done"] == 3 and meta3["command"] == meta["command"]
    assert len(meta3["resumed_with"]) == 1 and "--resume --epochs 3" in meta3["resumed_with"][0]
    assert "--lr" not in meta3["resumed_with"][0]


def _tiny_run(labeled, run_dir, epochs, *, resume=False, val=()):
    from himo_lib.models.train import TrainSettings, train

    s = TrainSettings(epochs=epochs, batch_size=2, lr=1e-3, step_size=1, gamma=0.5)
    return train([labeled], run_dir, s, resume=resume, device="cpu", threads=2, progress=False,
                 model_config=tiny_config(), val=val, plot=False)


def test_same_seed_same_weights_and_resume_equals_uninterrupted(labeled, tmp_path):
    a = _tiny_run(labeled, tmp_path / "a", 2)
    assert a.iterations == 2  # 2 windows, batch 2
    _, meta = _state(tmp_path / "a")
    assert meta["preset"] == "test-tiny"
    # two 1-epoch runs: bit-identical weights
    _tiny_run(labeled, tmp_path / "b", 1)
    _tiny_run(labeled, tmp_path / "c", 1)
    sb, _ = _state(tmp_path / "b")
    s1, _ = _state(tmp_path / "c")
    assert _same(sb, s1)
    sa, _ = _state(tmp_path / "a")
    assert not _same(s1, sa)
    # the 1-epoch run resumed to 2 epochs: the same weights and log as the uninterrupted run
    r = _tiny_run(labeled, tmp_path / "c", 2, resume=True)
    assert r.iterations == 2
    sc, meta_c = _state(tmp_path / "c")
    assert _same(sc, sa)
    assert meta_c["epochs_done"] == 2 and len(meta_c["history"]) == 2
    rows_a = [r for r in csv.DictReader((tmp_path / "a" / "log.csv").open())]
    rows_c = [r for r in csv.DictReader((tmp_path / "c" / "log.csv").open())]
    assert [(r["kind"], r["epoch"], r["iteration"], r["loss"]) for r in rows_a] == \
           [(r["kind"], r["epoch"], r["iteration"], r["loss"]) for r in rows_c]


def test_init_starts_from_the_given_weights(labeled, tmp_path):
    """``init``: the run starts from the model's weights (one step of fine-tuning differs from
    one step of the seeded random start, and from the init itself), records where it came from,
    and refuses another network configuration and ``resume``."""
    from himo_lib.models.config import ModelConfig
    from himo_lib.models.deflowpp import DeFlowPP
    from himo_lib.models.files import file_sha256, save_model
    from himo_lib.models.train import TrainSettings, train

    torch.manual_seed(7)
    start = DeFlowPP(tiny_config())
    with torch.no_grad():
        for prm in start.parameters():
            prm.add_(0.01 * torch.randn_like(prm))
    init = save_model(tmp_path / "start.pt", start, meta={"epochs_done": 3, "trained_on": "test"})
    s = TrainSettings(epochs=1, batch_size=2, lr=1e-12, step_size=1, gamma=0.5)
    kw = dict(device="cpu", threads=2, progress=False, model_config=tiny_config(), plot=False)
    train([labeled], tmp_path / "ft", s, init=init, **kw)
    tuned, meta = _state(tmp_path / "ft")
    # a learning rate of 1e-12: the parameters stay (numerically) the init's (batch-norm running
    # statistics do move in one training step; they are buffers, not parameters)
    ref = dict(start.named_parameters())
    assert all(torch.allclose(tuned[k], ref[k].detach(), atol=1e-6) for k in ref)
    _tiny_run(labeled, tmp_path / "scratch", 1)
    scratch, _ = _state(tmp_path / "scratch")
    assert not _same(scratch, tuned)
    assert meta["init"] == {"name": "start.pt", "sha256": file_sha256(init), "trained_on": "test", "epochs_done": 3}
    assert "fine-tuned from start.pt" in meta["trained_on"]
    other = ModelConfig(**{**tiny_config().__dict__, "feat_channels": 16})
    save_model(tmp_path / "other.pt", DeFlowPP(other))
    with pytest.raises(InputError, match="init"):
        train([labeled], tmp_path / "bad", s, init=tmp_path / "other.pt", **kw)
    with pytest.raises(InputError, match="init"):
        train([labeled], tmp_path / "ft", s, init=init, resume=True, **kw)
    with pytest.raises(InputError, match="init"):
        train([labeled], tmp_path / "bad2", s, init=tmp_path / "missing.pt", **kw)


def test_validation_and_best(labeled, val_scene, tmp_path):
    pytest.importorskip("himo_lib.estimators.seflowpp")
    r = _tiny_run(labeled, tmp_path / "v", 1, val=[val_scene])
    row = r.epochs[-1]
    for k in ("val_cde", "val_mpe", "val_cde_none", "val_mpe_none"):
        assert math.isfinite(float(row[k])) and float(row[k]) >= 0, k
    assert r.best_metric == "val_mpe" and r.best_epoch == 1
    assert (tmp_path / "v" / "best.pt").is_file()
    # resumed without --val: still validated on the run's own scenes, best.pt still by val MPE
    r2 = _tiny_run(labeled, tmp_path / "v", 2, resume=True)
    row2 = r2.epochs[-1]
    assert row2["epoch"] == 2 and math.isfinite(float(row2["val_mpe"]))
    assert r2.best_metric == "val_mpe"


def test_cli_errors(labeled, tmp_path, sim3):
    import h5py

    from himo_lib.cli import main
    from himo_lib.io.h5 import write_scene

    runner = CliRunner()
    res = runner.invoke(main, ["train", "-o", str(tmp_path / "r0")])
    assert res.exit_code == 2 and "no training scenes" in res.output
    plain = write_scene(sim3, tmp_path / "plain.h5")
    res = runner.invoke(main, ["train", str(plain), "-o", str(tmp_path / "r1"), "--no-progress"])
    assert res.exit_code == 2 and "himo autolabel" in res.output and "label" in res.output
    nopose = tmp_path / "nopose.h5"
    nopose.write_bytes(labeled.read_bytes())
    with h5py.File(nopose, "r+") as f:
        del f[sorted(f.keys(), key=int)[1]]["pose"]
    res = runner.invoke(main, ["train", str(nopose), "-o", str(tmp_path / "r2"), "--no-progress"])
    assert res.exit_code == 2 and "pose" in res.output
    res = runner.invoke(main, ["train", str(labeled), "-o", str(tmp_path / "r3"), "--resume", "--no-progress"])
    assert res.exit_code == 2 and "no run to resume" in res.output
    res = runner.invoke(main, ["train", str(labeled), "-o", str(tmp_path / "r6"), "--lr", "-1", "--no-progress"])
    assert res.exit_code == 2 and "lr" in res.output
    res = runner.invoke(main, ["train", str(tmp_path / "missing.h5"), "-o", str(tmp_path / "r4"), "--no-progress"])
    assert res.exit_code == 2 and "missing.h5" in res.output
    no_gt = write_scene(type(sim3)(frames=tuple(f.with_(gt=None) for f in sim3.frames),
                                   sensor_period_s=sim3.sensor_period_s), tmp_path / "no_gt.h5")
    res = runner.invoke(main, ["train", str(labeled), "--val", str(no_gt), "-o", str(tmp_path / "r5"),
                               "--no-progress"])
    assert res.exit_code == 2 and "ground-truth flow" in res.output
