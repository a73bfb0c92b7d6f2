"""The viewing commands of ``himo``: ``plot`` (bird's-eye PNGs), ``view`` (a 3D Rerun recording)
and ``export-ply`` (PLY point clouds). All read a result file of ``himo undistort``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import click

from .cli_common import friendly as _friendly

_FRAMES_HELP = ("Frames to show: 'all', 'middle', or indices and ranges like 0,2,4 or 1-3 "
                "(negative = from the end).")


def _read(result_path: Path):
    from .errors import InputError
    from .io.h5 import read_scene_result

    try:
        return read_scene_result(result_path)
    except KeyError as exc:  # some frames carry results, others not
        raise InputError(str(result_path), f"frame {exc} has no HiMo result",
                         "pass a file written by 'himo undistort' for the whole scene") from None


@click.command()
@click.argument("result_path", metavar="RESULT", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the PNGs (created).")
@click.option("--frames", "frames_spec", metavar="SPEC", default=None,
              help=_FRAMES_HELP + "  [default: all]")
@click.option("--frame", "frame_idx", type=int, multiple=True,
              help="A frame index to plot (repeatable; added to --frames).")
@click.option("--max-objects", type=click.IntRange(1, 20), default=6, show_default=True,
              help="Object panels per frame.")
@_friendly
def plot(result_path: Path, output: Path, frames_spec: Optional[str], frame_idx: tuple[int, ...],
         max_objects: int) -> None:
    """Bird's-eye before/after PNGs of RESULT, moving objects coloured by LiDAR.

    Per frame, KEY_bev.png (the scene within 40 m, before | after) and KEY_objects.png (the
    fastest objects zoomed, before above after, each with its id, class, speed and, when the file
    has ground truth, its CDE before -> after).

    \b
    Example: himo plot result.h5 -o plots --frames 0,2,4
    """
    from .plots import plot_result
    from .views import select_frames

    scene, result = _read(result_path)
    idxs = select_frames(frames_spec, len(scene), extra=frame_idx)
    paths = plot_result(scene, result, output, frames=idxs, max_objects=max_objects)
    click.echo(f"wrote {len(paths)} plots to {output}")


@click.command()
@click.argument("result_path", metavar="RESULT", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--frames", "frames_spec", metavar="SPEC", default=None, help=_FRAMES_HELP + "  [default: all]")
@click.option("--save", "save", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the recording to this .rrd file (open it later with `rerun FILE.rrd`). "
                   "Default when no viewer can be opened: RESULT with the suffix .rrd.")
@click.option("--spawn", is_flag=True, help="Open a native Rerun viewer (needs a display).")
@click.option("--max-arrows", type=click.IntRange(0, 1_000_000), default=500, show_default=True,
              help="Flow arrows per frame (subsampled dynamic points).")
@_friendly
def view(result_path: Path, frames_spec: Optional[str], save: Optional[Path], spawn: bool,
         max_arrows: int) -> None:
    """A 3D view of RESULT in Rerun: per frame (on the sweep_time timeline) the clouds before and
    after HiMo, one colour per LiDAR, the estimated (and GT) dynamic points, the estimated flow
    of the dynamic points as arrows, and the ego pose.

    Without --save or --spawn a viewer is opened when one can be (a display and the `rerun`
    executable), else the recording is saved beside RESULT.

    \b
    Example: himo view result.h5 --frames 0-2 --save result.rrd && rerun result.rrd
    """
    from .errors import ConfigError
    from .views import can_spawn_viewer, select_frames, spawn_viewer, write_rrd

    scene, result = _read(result_path)
    idxs = select_frames(frames_spec, len(scene))
    if spawn and not can_spawn_viewer():
        raise ConfigError("--spawn: no Rerun viewer can be opened here (no display, or no `rerun` "
                          "executable); use --save FILE.rrd and open it elsewhere")
    if save is None and not spawn:
        if can_spawn_viewer():
            spawn = True
        else:
            save = result_path.with_suffix(".rrd")
    if save is not None:
        write_rrd(scene, result, save, frames=idxs, max_arrows=max_arrows)
        click.echo(f"wrote {save}: {len(idxs)} frame(s); open it with: rerun {save}")
    if spawn:
        spawn_viewer(scene, result, frames=idxs, max_arrows=max_arrows)
        click.echo(f"sent {len(idxs)} frame(s) to the Rerun viewer")


@click.command("export-ply")
@click.argument("result_path", metavar="RESULT", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the PLY files (created).")
@click.option("--frames", "frames_spec", metavar="SPEC", default=None, help=_FRAMES_HELP + "  [default: all]")
@click.option("--which", type=click.Choice(["before", "after", "both"]), default="both", show_default=True,
              help="before = the input points, after = before + comp_dis.")
@_friendly
def export_ply_cmd(result_path: Path, output: Path, frames_spec: Optional[str], which: str) -> None:
    """PLY point clouds (binary little endian) of RESULT, per frame KEY_before.ply / KEY_after.ply.

    Vertex fields: x, y, z (float32 metres, ego frame), lidar_id, dynamic (estimated), gt_dynamic
    (GT files), comp_dx/comp_dy/comp_dz (the correction, metres), intensity (when present) and
    red/green/blue (the LiDAR's colour). Opens in CloudCompare, MeshLab, Open3D.

    \b
    Example: himo export-ply result.h5 -o ply --frames middle --which after
    """
    from .views import export_ply, select_frames

    scene, result = _read(result_path)
    idxs = select_frames(frames_spec, len(scene))
    paths = export_ply(scene, result, output, frames=idxs, which=which)
    click.echo(f"wrote {len(paths)} PLY files to {output}")


COMMANDS = [plot, view, export_ply_cmd]
