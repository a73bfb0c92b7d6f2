"""What every ``himo`` command module shares: the error-to-exit-status wrapper."""

from __future__ import annotations

import functools
import os
import sys

import click

from .errors import HimoError

__all__ = ["friendly"]


def friendly(fn):
    """Turn library errors (bad input, unknown names) into a one-line message and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except HimoError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except BrokenPipeError:  # `himo eval ... | head`: the reader left; not an error of ours
            try:
                sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (no flush error at exit)
            except OSError:
                pass
            sys.exit(0)
        except (OSError, MemoryError) as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return wrapper
