"""``himo import-checkpoint`` and ``himo export-onnx``; torch is imported inside the command
bodies only, so ``himo --help`` does not pay for it.

Exit status: 0 done (export: parity within the tolerance), 1 export parity above the tolerance,
2 bad input (one line ``error: ...``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..cli_common import friendly

__all__ = ["COMMANDS", "import_checkpoint_command", "export_onnx_command"]


@click.command("import-checkpoint")
@click.argument("ckpt", type=click.Path(path_type=Path))
@click.option("-o", "--output", "output", required=True, type=click.Path(path_type=Path),
              help="Model file to write (.pt).")
@click.option("--trust", is_flag=True, default=False,
              help="Allow full unpickling of the checkpoint (needed when it pickles its Hydra "
                   "config). Unpickling can run code chosen by the file's author: use only for "
                   "checkpoints you trust.")
@click.option("--name", default=None, help="Model name recorded in the file (default: CKPT's stem).")
@friendly
def import_checkpoint_command(ckpt: Path, output: Path, trust: bool, name: str | None) -> None:
    """Import the reference's SeFlow++/DeFlow++ Lightning checkpoint CKPT as a himo model file."""
    from .checkpoint import import_checkpoint
    from .deflowpp import parameter_count
    from .files import file_sha256, load_model

    out = import_checkpoint(ckpt, output, trust=trust, name=name)
    model, _ = load_model(out)
    click.echo(f"wrote {out} (preset {model.config.preset}, {parameter_count(model):,} "
               f"parameters, sha256 {file_sha256(out)[:12]})")


@click.command("export-onnx")
@click.argument("model", type=click.Path(path_type=Path))
@click.option("-o", "--output", "output", required=True, type=click.Path(path_type=Path),
              help="ONNX file to write.")
@click.option("--opset", default=17, show_default=True, type=int, help="ONNX opset (≥ 16).")
@click.option("--tolerance", default=1e-4, show_default=True, type=float,
              help="Largest accepted |flow(ORT) − flow(torch)| in metres on the sample windows.")
@friendly
def export_onnx_command(model: Path, output: Path, opset: int, tolerance: float) -> None:
    """Export MODEL (.pt) to ONNX and check ONNX Runtime against torch on simulated windows."""
    if output.suffix.lower() != ".onnx":
        raise click.BadParameter(f"{output} does not end in .onnx", param_hint="-o")
    from .export import export_onnx

    report = export_onnx(model, output, opset=opset, tolerance_m=tolerance)
    click.echo(f"wrote {output} (opset {opset}); parity ONNX Runtime ({report.provider}) vs torch:")
    click.echo(report.table())
    if not report.ok:
        click.echo(f"error: parity {report.max_abs_m:.3e} m is above the tolerance "
                   f"{tolerance:.1e} m", err=True)
        sys.exit(1)


COMMANDS: list = [import_checkpoint_command, export_onnx_command]
