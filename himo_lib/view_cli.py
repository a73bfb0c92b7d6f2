"""The viewing commands of ``himo``: ``plot`` (bird's-eye PNGs)."""

from __future__ import annotations

from pathlib import Path

import click

from .cli_common import friendly as _friendly


@click.command()
@click.argument("result_path", metavar="RESULT", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the PNGs (created).")
@click.option("--frame", "frame_idx", type=int, multiple=True,
              help="Frame index to plot (repeatable). Default: every frame.")
@_friendly
def plot(result_path: Path, output: Path, frame_idx: tuple[int, ...]) -> None:
    """Bird's-eye before/after PNGs of the moving objects of RESULT, coloured by LiDAR id."""
    from .io.h5 import read_scene_result
    from .plots import plot_result

    scene, result = read_scene_result(result_path)
    paths = plot_result(scene, result, output, frames=list(frame_idx) or None)
    click.echo(f"wrote {len(paths)} plots to {output}")


COMMANDS = [plot]
