"""``himo train``: self-supervised SeFlow++ training (:mod:`himo_lib.models.train`); torch is
imported inside the command body only, so ``himo --help`` does not pay for it."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Optional

import click

from ..cli_common import friendly

__all__ = ["COMMANDS", "train_command"]

_DEFAULTS = dict(epochs=9, batch_size=4, lr=2e-4, gamma=0.1, seed=42069)


def _command_line(scenes, run_dir, preset, epochs, batch_size, lr, gamma, lr_step, seed, val, resume, max_windows,
                  augment, device, threads, init=None) -> str:
    """The command with every setting spelled out (recorded in the model's meta); for ``--resume``
    only what it takes (the run keeps its own settings and scenes)."""
    if resume:
        parts = ["himo", "train", *map(str, scenes), "-o", str(run_dir), "--resume", "--epochs", str(epochs)]
        for v in val:
            parts += ["--val", str(v)]
        if threads is not None:
            parts += ["--threads", str(threads)]
        return shlex.join(parts + ["--device", device])
    parts = ["himo", "train", *map(str, scenes), "-o", str(run_dir), "--preset", preset, "--epochs", str(epochs),
             "--batch-size", str(batch_size), "--lr", repr(lr), "--gamma", repr(gamma), "--seed", str(seed)]
    if lr_step is not None:
        parts += ["--lr-step", str(lr_step)]
    for v in val:
        parts += ["--val", str(v)]
    if max_windows is not None:
        parts += ["--max-windows", str(max_windows)]
    if threads is not None:
        parts += ["--threads", str(threads)]
    if init is not None:
        parts += ["--init", str(init)]
    parts += ["--device", device] + (["--augment"] if augment else []) + (["--resume"] if resume else [])
    return shlex.join(parts)


@click.command("train")
@click.argument("scenes", nargs=-1, type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", "run_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder: last.pt, last.state.pt, best.pt, log.csv, loss.png.")
@click.option("--preset", type=click.Choice(["compact", "full"]), default="compact", show_default=True,
              help="Network size: compact (CPU) or full (the reference's DeFlow++).")
@click.option("--epochs", type=click.IntRange(1, 10000), default=_DEFAULTS["epochs"], show_default=True,
              help="Epochs (reference SeFlow++: 9). With --resume: the new total.")
@click.option("--batch-size", type=click.IntRange(1, 1024), default=_DEFAULTS["batch_size"], show_default=True,
              help="Windows per step (reference: 4 per GPU × 4 GPUs; the loss is a mean over samples).")
@click.option("--lr", type=float, default=_DEFAULTS["lr"], show_default=True, help="Adam learning rate.")
@click.option("--gamma", type=float, default=_DEFAULTS["gamma"], show_default=True,
              help="StepLR decay factor per step.")
@click.option("--lr-step", type=click.IntRange(1, 10000), default=None,
              help="StepLR step in epochs [default: max(1, epochs // 3)].")
@click.option("--seed", type=click.IntRange(0, 2**31 - 1), default=_DEFAULTS["seed"], show_default=True)
@click.option("--val", "val", multiple=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Validation scene with ground-truth flow (repeatable): CDE/MPE per epoch, best.pt by MPE.")
@click.option("--resume", is_flag=True, help="Continue the run in RUN_DIR (its own settings and validation scenes; --epochs may extend it).")
@click.option("--max-windows", type=click.IntRange(1, None), default=None,
              help="Use at most N training windows (evenly spaced over the scenes).")
@click.option("--init", "init", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Start from this model's weights (.pt of the same preset: fine-tuning) instead of random ones.")
@click.option("--augment", is_flag=True, help="The reference's augmentations (height shift, flip, jitter); off by default.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=click.IntRange(1, 1024), default=None, help="torch CPU threads.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@friendly
def train_command(scenes: tuple[Path, ...], run_dir: Path, preset: str, epochs: int, batch_size: int, lr: float,
                  gamma: float, lr_step: Optional[int], seed: int, val: tuple[Path, ...], resume: bool,
                  max_windows: Optional[int], init: Optional[Path], augment: bool, device: str,
                  threads: Optional[int], no_progress: bool) -> None:
    """Train the SeFlow++ network on auto-labelled SCENES (himo autolabel SCENE -o LABELED.h5).

    Example: himo train a.h5 b.h5 --val sim.h5 -o runs/compact --epochs 9
    """
    from ..errors import InputError
    from .train import TrainSettings, train

    if not scenes and not resume:
        raise InputError("SCENES", "no training scenes given",
                         "pass auto-labelled .h5 scenes: himo autolabel SCENE -o LABELED.h5, then himo train LABELED.h5 -o RUN_DIR")
    settings = TrainSettings(preset=preset, epochs=epochs, batch_size=batch_size, lr=lr, gamma=gamma,
                             step_size=lr_step, seed=seed, max_windows=max_windows, augment=augment)
    res = train(list(scenes), run_dir, settings, val=list(val), resume=resume, device=device, threads=threads,
                progress=not no_progress, init=init,
                command=_command_line(scenes, run_dir, preset, epochs, batch_size, lr, gamma, lr_step, seed, val,
                                      resume, max_windows, augment, device, threads, init))
    last = res.epochs[-1] if res.epochs else {}
    spi = f"{res.seconds_per_iteration:.2f} s/iteration" if res.seconds_per_iteration else "no iteration run"
    click.echo(f"trained {res.epochs_done} epoch(s), {res.iterations} iterations, {res.wall_time_s:.1f} s ({spi}); "
               f"last loss {last.get('loss', '-')}, val CDE {last.get('val_cde') or '-'} MPE {last.get('val_mpe') or '-'}"
               f"; best.pt: epoch {res.best_epoch} by {res.best_metric}; {res.run_dir}")


COMMANDS: list = [train_command]
