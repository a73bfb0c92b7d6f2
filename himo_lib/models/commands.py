"""Registers the model commands (import-checkpoint, export-onnx, train) on ``himo``.

Each command module imports torch inside its command bodies only, so ``himo --help`` and the
other commands do not pay for torch.
"""

from __future__ import annotations

import click


def register(main: click.Group) -> None:
    from . import cli_network, cli_train

    for command in (*cli_network.COMMANDS, *cli_train.COMMANDS):
        main.add_command(command)
