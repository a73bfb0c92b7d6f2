"""Self-supervised SeFlow++ training of the DeFlow++ network (reference-method.md §4.4).

``train(scenes, run_dir, settings)`` trains on the 3-frame windows of auto-labelled scenes
(:mod:`himo_lib.models.data`) with the SeFlow++ loss (:mod:`himo_lib.models.loss`):

* Adam, learning rate ``lr`` (reference SeFlow++: 2e-4), gradient-norm clip 5.0, StepLR stepped
  once per epoch with ``step_size`` (default ``max(1, epochs // 3)``, the reference's
  ``max_epochs // 3``) and ``gamma`` (default 0.1, the reference's SeFlow++ default; HiMo's slurm
  scripts use 0.5 with lr 6e-5);
* ``epochs`` default 9 (reference SeFlow++); ``batch_size`` default 4 — the reference's per-GPU
  batch (it trains 4 GPUs × 4 = 16); on a 2-core CPU 16 windows of 100k points per step are
  too slow, and the loss is a mean over samples (:mod:`.loss`), so the batch size does not scale
  the gradient the 5.0 clip acts on;
* seed 42069 (reference); the same seed, data and settings give bit-identical weights on CPU
  (``torch.use_deterministic_algorithms``; thread count fixed with ``threads``);
* augmentation off (reference ``train_aug=False``).

Outputs in ``run_dir``:

``last.pt``        the model after the last finished epoch (:func:`himo_lib.models.files.save_model`;
                   meta: preset, seed, command, training scenes with their sha256, epochs done,
                   wall time, settings, the validation history);
``last.state.pt``  optimiser, scheduler and RNG state for ``resume`` (torch.save, weights-only safe);
``best.pt``        the model of the epoch with the lowest validation **MPE** (Total, reference
                   aggregation; HiMo's headline point error, which the network's flow drives
                   directly); without validation scenes, the lowest mean training loss;
``log.csv``        one ``train`` row per iteration (loss and each term, lr, windows/s) and one
                   ``epoch`` row per epoch (mean loss and terms, validation CDE/MPE of the model
                   and of ego-motion only, ``none``);
``loss.png``       the loss curves per term and validation CDE/MPE vs epoch.

``resume=True`` continues a run exactly where its last finished epoch left it: the result equals
the uninterrupted run (tested). The run's own settings are used; only ``epochs`` may grow.
An interrupted epoch is redone from its start.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch

from ..errors import ConfigError, InputError
from .config import ModelConfig, get_preset
from .data import WindowDataset
from .deflowpp import DeFlowPP
from .files import file_sha256, load_model, save_model
from .loss import TERMS, LossSample, SeFlowPPLoss

__all__ = ["TrainSettings", "TrainResult", "train", "validate", "LOG_COLUMNS", "RUN_FILES"]

log = logging.getLogger(__name__)

LOG_COLUMNS = ("kind", "epoch", "iteration", "loss", *TERMS, "lr", "windows_per_s", "seconds",
               "val_cde", "val_mpe", "val_cde_none", "val_mpe_none")
#: Files whose presence marks a run directory as holding a run (a log.csv alone is what a run
#: that failed in its first epoch leaves: it is overwritten).
RUN_FILES = ("last.pt", "last.state.pt")
STATE_FORMAT = "himo-seflowpp-train/1"


@dataclass(frozen=True)
class TrainSettings:
    """Hyper-parameters of a run (module doc for the defaults' provenance)."""

    preset: str = "compact"
    epochs: int = 9
    batch_size: int = 4
    lr: float = 2e-4
    gamma: float = 0.1
    step_size: Optional[int] = None  #: None = max(1, epochs // 3)
    seed: int = 42069
    grad_clip: float = 5.0
    max_windows: Optional[int] = None
    augment: bool = False

    def __post_init__(self) -> None:
        def bad(name, why):
            raise ConfigError(f"train setting {name}={getattr(self, name)!r}: {why}")

        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "must be an integer >= 1")
        if self.step_size is not None and (isinstance(self.step_size, bool) or not isinstance(self.step_size, int)
                                           or self.step_size < 1):
            bad("step_size", "must be an integer >= 1 (or left out: epochs // 3)")
        if self.max_windows is not None and (not isinstance(self.max_windows, int) or self.max_windows < 1):
            bad("max_windows", "must be an integer >= 1 (or left out: all windows)")
        for name in ("lr", "grad_clip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be a finite number > 0")
        if not (isinstance(self.gamma, (int, float)) and 0 < self.gamma <= 1):
            bad("gamma", "must be in (0, 1]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            bad("seed", "must be an integer >= 0")
        get_preset(self.preset)  # ConfigError for an unknown preset

    @property
    def scheduler_step(self) -> int:
        return self.step_size if self.step_size is not None else max(1, self.epochs // 3)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainSettings":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class TrainResult:
    """What :func:`train` did: the run folder, epochs done, per-epoch rows and timings."""

    run_dir: Path
    epochs_done: int
    iterations: int
    wall_time_s: float
    epochs: list[dict] = field(default_factory=list)
    best_epoch: Optional[int] = None
    best_metric: Optional[str] = None
    seconds_per_iteration: Optional[float] = None


# ------------------------------------------------------------------ helpers
def _device(name: str) -> torch.device:
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"device {name!r}: choose auto, cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' asked for, but torch sees no CUDA device (fix: --device cpu or auto)")
    return torch.device("cuda" if name != "cpu" and torch.cuda.is_available() else "cpu")


def _deterministic(device: torch.device, threads: Optional[int]) -> None:
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"threads={threads}: must be >= 1")
        torch.set_num_threads(int(threads))
    # bit-identical on CPU; on CUDA some scatter kernels have no deterministic twin: warn only
    torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark = False


def _scene_records(paths: Sequence[Path]) -> list[dict]:
    return [{"name": p.name, "sha256": file_sha256(p)} for p in paths]


def _check_run_dir(run_dir: Path, resume: bool) -> None:
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(str(run_dir), "exists and is not a folder", "choose a run folder with -o")
    held = [n for n in RUN_FILES if (run_dir / n).exists()]
    if held and not resume:
        raise InputError(str(run_dir), f"already holds a training run ({', '.join(held)})",
                         "pass --resume to continue it, or choose another -o RUN_DIR")
    if resume and not (run_dir / "last.pt").is_file():
        raise InputError(str(run_dir), "holds no run to resume (no last.pt)",
                         "leave out --resume to start a new run there")


def _load_scenes(paths: Sequence[Union[str, os.PathLike]], what: str) -> list[Path]:
    out = [Path(p) for p in paths]
    for p in out:
        if not p.is_file():
            raise InputError(str(p), f"{what} scene does not exist or is not a file", "check the path")
    return out


def _val_scenes(paths: Sequence[Path]):
    from ..io.h5 import read_scene

    scenes = []
    for p in paths:
        s = read_scene(p)
        if not any(f.gt is not None and f.gt.flow is not None for f in s.frames):
            raise InputError(str(p), "validation scene has no ground-truth flow: CDE/MPE need it",
                             "validate on simulated scenes (himo simulate) or annotated AV2 logs")
        s.require_frames(2, "validation (scene flow)")
        scenes.append(s)
    return scenes


def _scores(scene, comp: dict):
    from ..metrics import get_preset as eval_preset, instance_scores

    cfg = eval_preset(None, scene)
    return cfg, [replace(s, frame=f"{scene.scene_id}/{s.frame}") for s in instance_scores(scene, comp, cfg)]


def _aggregate(cfg, scores) -> tuple[Optional[float], Optional[float]]:
    from ..metrics import aggregate_reference

    tot = aggregate_reference(scores, cfg)["Total"]
    return tot["cde"], tot["mpe"]


def validate(model: DeFlowPP, scenes: Sequence) -> tuple[Optional[float], Optional[float]]:
    """(CDE, MPE) Total, metres, of HiMo with the ``seflowpp`` estimator running ``model`` over
    ``scenes`` (reference aggregation over all their frames, as ``benchmarks/estimators.py``)."""
    from ..estimators.seflowpp import SeFlowPPEstimator
    from ..pipeline import undistort_scene
    from .infer import TorchFlowModel

    fm = TorchFlowModel.from_module(model)
    scores, cfg = [], None
    for s in scenes:
        res = undistort_scene(s, SeFlowPPEstimator(fm))
        cfg, sc = _scores(s, {r.key: r.comp_dis for r in res.frames})
        scores += sc
    return _aggregate(cfg, scores) if cfg is not None else (None, None)


def validate_none(scenes: Sequence) -> tuple[Optional[float], Optional[float]]:
    """(CDE, MPE) Total of ego-motion-only compensation (estimator ``none``), the baseline."""
    from ..pipeline import undistort_scene

    scores, cfg = [], None
    for s in scenes:
        res = undistort_scene(s, "none")
        cfg, sc = _scores(s, {r.key: r.comp_dis for r in res.frames})
        scores += sc
    return _aggregate(cfg, scores) if cfg is not None else (None, None)


def _samples(batch, device: torch.device):
    samples, inputs = [], []
    for w in batch:
        ni = w.inputs
        pc0, pc1, pch1 = (torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in (ni.pc0, ni.pc1, ni.pch1))
        samples.append(LossSample(pc0, pc1, pch1, w.label0, w.label1, w.labelh))
        inputs.append((pc0, pc1, pch1))
    return samples, inputs


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _write_log(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=LOG_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in LOG_COLUMNS})
    os.replace(tmp, path)


def _append_log(path: Path, row: dict) -> None:
    with path.open("a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=LOG_COLUMNS).writerow({k: row.get(k, "") for k in LOG_COLUMNS})


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


def plot_log(log_csv: Path, out_png: Path) -> Path:
    """``loss.png``: per-iteration loss and terms (left), validation CDE/MPE per epoch (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _read_log(log_csv)
    it = [r for r in rows if r["kind"] == "train"]
    ep = [r for r in rows if r["kind"] == "epoch"]

    def num(r, k):
        try:
            return float(r[k])
        except (TypeError, ValueError):
            return float("nan")

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    x = [int(r["iteration"]) for r in it]
    ex = [int(r["iteration"]) for r in ep]  # an epoch's mean, drawn at its last iteration
    for i, k in enumerate(("loss", *TERMS)):
        colour = f"C{i}"
        # per iteration (one batch: noisy) faint; the epoch means, which show the trend, bold
        a.plot(x, [num(r, k) for r in it], color=colour, lw=0.6, alpha=0.3)
        a.plot(ex, [num(r, k) for r in ep], "-o", color=colour, ms=3, lw=1.8 if k == "loss" else 1.2,
               label=f"{k} (epoch mean)")
    a.set_xlabel("iteration")
    a.set_ylabel("loss")
    a.set_yscale("symlog", linthresh=1e-2)
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    a.set_title("SeFlow++ training loss")
    e = [int(r["epoch"]) for r in ep]
    for k, style in (("val_cde", "-o"), ("val_mpe", "-s"), ("val_cde_none", ":"), ("val_mpe_none", "--")):
        ys = [num(r, k) for r in ep]
        if any(math.isfinite(y) for y in ys):
            b.plot(e, ys, style, label=k)
    if not any(math.isfinite(num(r, "val_mpe")) for r in ep):
        b.plot(e, [num(r, "loss") for r in ep], "-o", label="mean train loss (no --val)")
    b.set_xlabel("epoch")
    b.set_ylabel("metres")
    b.grid(alpha=0.3)
    b.legend(fontsize=8)
    b.set_title("validation (Total, reference aggregation)")
    fig.tight_layout()
    tmp = out_png.with_name(out_png.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out_png)
    return out_png


# ------------------------------------------------------------------ training
def train(scenes: Sequence[Union[str, os.PathLike]], run_dir: Union[str, os.PathLike],
          settings: Optional[TrainSettings] = None, *, val: Sequence[Union[str, os.PathLike]] = (),
          resume: bool = False, device: str = "auto", threads: Optional[int] = None,
          progress: bool = True, command: str = "",
          on_iteration: Optional[Callable[[int, float], None]] = None,
          model_config: Optional[ModelConfig] = None, plot: bool = True,
          init: Optional[Union[str, os.PathLike]] = None) -> TrainResult:
    """Train (or, with ``resume``, continue) a SeFlow++ run in ``run_dir`` (module doc).

    Args:
        scenes: auto-labelled ``.h5`` scenes (``himo autolabel``). With ``resume`` they may be
            left empty (the run's own are used); given, they must be the run's (same sha256).
        run_dir: the run folder; must not hold another run unless ``resume``.
        settings: hyper-parameters (None = defaults); with ``resume`` only ``epochs`` is taken
            from here (to extend a run), everything else from the run.
        val: validation scenes with ground-truth flow (CDE/MPE per epoch). With ``resume`` and none
            given: the run's own (recorded in ``last.state.pt``).
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        threads: torch CPU threads (None = torch's default).
        progress: a tqdm bar on stderr.
        command: the command line, recorded in the model's meta.
        on_iteration: called as ``on_iteration(iteration, loss)`` after each step (tests).
        model_config: a network configuration instead of ``settings.preset``'s (small test
            networks); recorded in the model file, and a resumed run keeps its own.
        plot: write ``loss.png`` after each epoch (~1 s).
        init: a model file (``.pt``, e.g. a shipped or earlier model) whose weights start the run
            instead of the seeded random ones: fine-tuning. Its network configuration must be the
            run's (the preset's, or ``model_config``); recorded in the model's meta (name, sha256,
            epochs it had). Not with ``resume`` (a resumed run continues its own weights).
    Raises:
        InputError: no or unlabelled scenes, a scene without poses, a run folder holding another
            run, nothing to resume, scenes that differ from the resumed run's.
        ConfigError: bad settings, an unknown preset or device.
    """
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    settings = settings or TrainSettings()
    _check_run_dir(run_dir, resume)
    dev = _device(device)
    prev = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
            torch.get_num_threads())
    _deterministic(dev, threads)
    try:

        state = None
        meta_prev: dict = {}
        if resume:
            state = torch.load(run_dir / "last.state.pt", map_location="cpu", weights_only=True) \
                if (run_dir / "last.state.pt").is_file() else None
            if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
                raise InputError(str(run_dir / "last.state.pt"), "is missing or not a himo training state",
                                 "start a new run in another -o RUN_DIR")
            saved = TrainSettings.from_dict(json.loads(state["settings"]))
            step = saved.scheduler_step
            settings = replace(saved, epochs=settings.epochs, step_size=step)
            if settings.epochs < int(state["epochs_done"]):
                raise InputError("epochs", f"is {settings.epochs}, but the run already did {int(state['epochs_done'])}",
                                 "pass --epochs at least the epochs done to extend the run")
            run_scenes = json.loads(state["scenes"])
            given = _load_scenes(scenes, "training")
            if given and [r["sha256"] for r in _scene_records(given)] != [r["sha256"] for r in run_scenes]:
                raise InputError("scenes", "differ from the resumed run's "
                                 f"({', '.join(r['name'] for r in run_scenes)})",
                                 "pass the run's own scenes (or none) with --resume, or start a new run")
            if not given:
                base = [Path(p) for p in json.loads(state["scene_paths"])]
                given = _load_scenes(base, "training")
            paths = given
        else:
            paths = _load_scenes(scenes, "training")
            if not paths:
                raise InputError("scenes", "no training scenes given", "pass at least one auto-labelled .h5 scene")
        if resume and not val and state is not None and state.get("val_paths"):
            # a resumed run keeps validating on its own scenes (and so keeps choosing best.pt by
            # the same metric); --val replaces them
            val = [Path(v) for v in json.loads(state["val_paths"])]
        val_paths = _load_scenes(val, "validation")

        config = model_config if model_config is not None else get_preset(settings.preset)
        init_model, init_info = None, None
        if init is not None:
            if resume:
                raise InputError("init", "was given with resume",
                                 "leave out --init: a resumed run continues from its own last.pt")
            init_path = Path(init)
            if not init_path.is_file():
                raise InputError("init", f"{str(init_path)!r} is not a file",
                                 "pass a .pt model written by himo train (its best.pt or last.pt)")
            init_model, init_meta = load_model(init_path, map_location="cpu")
            if init_model.config != config:
                raise InputError("init", f"{init_path.name} is a {init_model.config.preset!r} network whose "
                                 f"configuration differs from this run's ({config.preset!r})",
                                 f"pass --preset {init_model.config.preset} or a model of preset {config.preset}")
            init_info = {"name": init_path.name, "sha256": file_sha256(init_path),
                         "trained_on": init_meta.get("trained_on"), "epochs_done": init_meta.get("epochs_done")}
        if resume:
            loaded, meta_prev = load_model(run_dir / "last.pt", map_location="cpu")
            config = loaded.config
        records = _scene_records(paths)
        dataset = WindowDataset(paths, config, max_windows=settings.max_windows, seed=settings.seed,
                                augment=settings.augment, progress=progress)
        val_scenes = _val_scenes(val_paths)
        run_dir.mkdir(parents=True, exist_ok=True)

        torch.manual_seed(settings.seed)
        model = DeFlowPP(config).to(dev)
        if init_model is not None:
            model.load_state_dict(init_model.state_dict())
            meta_prev = {"init": init_info}
        optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=settings.scheduler_step, gamma=settings.gamma)
        loss_fn = SeFlowPPLoss()
        start_epoch, iteration, wall_before = 0, 0, 0.0
        best = {"metric": None, "value": None, "epoch": None}
        rows = []
        if resume and state is not None:
            if int(meta_prev.get("epochs_done", -1)) != int(state["epochs_done"]):
                raise InputError(str(run_dir), f"last.pt ({meta_prev.get('epochs_done')} epochs) and last.state.pt "
                                 f"({state['epochs_done']} epochs) disagree", "start a new run in another -o RUN_DIR")
            model.load_state_dict(loaded.state_dict())
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            torch.set_rng_state(state["torch_rng"])
            start_epoch, iteration = int(state["epochs_done"]), int(state["iteration"])
            wall_before = float(state["wall_time_s"])
            best = json.loads(state["best"])
            rows = [r for r in _read_log(run_dir / "log.csv") if int(r["epoch"]) <= start_epoch]
        log_path = run_dir / "log.csv"
        _write_log(log_path, rows)

        none_cde, none_mpe = validate_none(val_scenes) if val_scenes else (None, None)
        bar = None
        n_iter_epoch = math.ceil(len(dataset) / settings.batch_size)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_iter_epoch * (settings.epochs - start_epoch), unit="it", desc="train",
                       dynamic_ncols=True)
        epochs_out: list[dict] = []
        iter_times: list[float] = []
        try:
            for epoch in range(start_epoch, settings.epochs):
                model.train()
                order = dataset.epoch_order(epoch)
                sums = {k: [] for k in ("loss", *TERMS)}
                t_epoch = time.perf_counter()
                for b0 in range(0, len(order), settings.batch_size):
                    t_it = time.perf_counter()
                    batch = [dataset.item(int(i), epoch) for i in order[b0:b0 + settings.batch_size]]
                    samples, inputs = _samples(batch, dev)
                    flows = model.forward_batch(inputs)
                    total, values = loss_fn(samples, flows)
                    optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
                    optimizer.step()
                    iteration += 1
                    dt = time.perf_counter() - t_it
                    iter_times.append(dt)
                    loss_v = float(total.detach())
                    if not math.isfinite(loss_v):
                        raise InputError("loss", f"is {loss_v} at iteration {iteration}",
                                         "lower --lr, or check the scenes' labels and poses")
                    sums["loss"].append(loss_v)
                    for k in TERMS:
                        sums[k].append(values[k])
                    row = {"kind": "train", "epoch": epoch + 1, "iteration": iteration, "loss": _fmt(loss_v),
                           **{k: _fmt(values[k]) for k in TERMS}, "lr": _fmt(optimizer.param_groups[0]["lr"]),
                           "windows_per_s": _fmt(len(batch) / dt), "seconds": _fmt(dt)}
                    rows.append(row)
                    _append_log(log_path, row)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(epoch=epoch + 1, loss=f"{loss_v:.4f}", win_s=f"{len(batch) / dt:.2f}")
                    if on_iteration is not None:
                        on_iteration(iteration, loss_v)
                lr_epoch = optimizer.param_groups[0]["lr"]
                scheduler.step()
                t_train = time.perf_counter() - t_epoch
                cde, mpe = validate(model, val_scenes) if val_scenes else (None, None)
                means = {k: (float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")) for k, v in sums.items()}
                ep_row = {"kind": "epoch", "epoch": epoch + 1, "iteration": iteration,
                          **{k: _fmt(means[k]) for k in ("loss", *TERMS)}, "lr": _fmt(lr_epoch),
                          "windows_per_s": _fmt(len(order) / t_train), "seconds": _fmt(t_train),
                          "val_cde": _fmt(cde), "val_mpe": _fmt(mpe), "val_cde_none": _fmt(none_cde),
                          "val_mpe_none": _fmt(none_mpe)}
                rows.append(ep_row)
                _append_log(log_path, ep_row)
                epochs_out.append(ep_row)
                metric, value = ("val_mpe", mpe) if val_scenes else ("train_loss", means["loss"])
                # best.pt is chosen by one metric: a run that changes it (validation scenes
                # dropped or added on resume) starts a new best rather than compare unlike numbers
                same = best.get("metric") in (None, metric)
                improved = value is not None and math.isfinite(value) and (
                    not same or best["value"] is None or value < best["value"])
                if improved:
                    best = {"metric": metric, "value": value, "epoch": epoch + 1}
                wall = wall_before + time.perf_counter() - t_start
                history = list(meta_prev.get("history", [])) + [
                    {"epoch": epoch + 1, "loss": means["loss"] if math.isfinite(means["loss"]) else None,
                     "val_cde": cde, "val_mpe": mpe}]
                meta_prev = {**meta_prev, "history": history}
                names = ", ".join(r["name"] for r in records[:4]) + (f" … ({len(records)} scenes)" if len(records) > 4 else "")
                init_rec = meta_prev.get("init")
                start = (f"; fine-tuned from {init_rec['name']} (sha256 {str(init_rec['sha256'])[:12]}…, "
                         f"{init_rec.get('epochs_done')} epochs)") if init_rec else ""
                meta = {"name": f"seflowpp-{config.preset}",
                        "trained_on": f"SeFlow++ self-supervised on {len(dataset)} windows of {names}; "
                                      f"{epoch + 1} epochs{' (augmented)' if settings.augment else ''}, "
                                      f"seed {settings.seed}{start}",
                        "init": init_rec,
                        "preset": config.preset, "seed": settings.seed,
                        # a resumed run keeps the command that set it up (its settings are the
                        # run's); the commands that extended it are listed after it
                        "command": meta_prev.get("command") or command if resume else command,
                        "resumed_with": list(meta_prev.get("resumed_with", [])) + ([command] if resume else []),
                        "training_scenes": records, "validation_scenes": _scene_records(val_paths),
                        "epochs_done": epoch + 1, "iterations": iteration, "wall_time_s": wall,
                        "settings": settings.to_dict(), "history": history,
                        "val_none": {"cde": none_cde, "mpe": none_mpe}, "best": best,
                        "machine": f"{platform.machine()} {os.cpu_count()} cores, torch {torch.__version__}, {dev.type}"}
                state_out = {"format": STATE_FORMAT, "epochs_done": epoch + 1, "iteration": iteration,
                             "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                             "torch_rng": torch.get_rng_state(), "wall_time_s": wall,
                             "settings": json.dumps(settings.to_dict()), "scenes": json.dumps(records),
                             "scene_paths": json.dumps([str(p.resolve()) for p in paths]),
                             "val_paths": json.dumps([str(p.resolve()) for p in val_paths]),
                             "best": json.dumps(best)}
                tmp = run_dir / "last.state.pt.tmp"
                torch.save(state_out, tmp)
                os.replace(tmp, run_dir / "last.state.pt")
                save_model(run_dir / "last.pt", model, meta=meta)
                if improved:
                    save_model(run_dir / "best.pt", model, meta=meta)
                try:
                    if plot:
                        plot_log(log_path, run_dir / "loss.png")
                except Exception as exc:  # noqa: BLE001  (a plot must never end a training run)
                    log.warning("loss.png not written: %s", exc)
                log.info("epoch %d: loss %.4f val CDE %s MPE %s (none: %s / %s)", epoch + 1, means["loss"], cde, mpe,
                         none_cde, none_mpe)
        finally:
            if bar is not None:
                bar.close()
        wall = wall_before + time.perf_counter() - t_start
        return TrainResult(run_dir=run_dir, epochs_done=settings.epochs, iterations=iteration, wall_time_s=wall,
                           epochs=epochs_out, best_epoch=best.get("epoch"), best_metric=best.get("metric"),
                           seconds_per_iteration=float(np.median(iter_times)) if iter_times else None)
    finally:  # the process's torch settings as they were (tests and library callers share them)
        torch.use_deterministic_algorithms(prev[0], warn_only=prev[1])
        torch.set_num_threads(prev[2])
