"""Exception hierarchy of himo_lib.

    HimoError                 base of everything raised on purpose by the library
    ├── InputError            bad input data: names the field, the problem and the fix
    │   └── FormatError       a file that cannot be read as the format it claims to be
    └── ConfigError           an unknown estimator, preset or option value

Transports (CLI, REST, gRPC) map ``InputError``/``ConfigError`` to a user-facing message
(exit code 2, HTTP 422, ``INVALID_ARGUMENT``), never to a traceback.
"""

from __future__ import annotations

__all__ = ["HimoError", "InputError", "FormatError", "ConfigError"]


class HimoError(Exception):
    """Base class of the library's deliberate errors."""


class InputError(HimoError, ValueError):
    """Input data violates the frame model.

    ``field`` is the offending field (e.g. ``"frames[3].lidar_dt"``), ``problem`` what is wrong
    with it and ``fix`` how the caller can repair it.
    """

    def __init__(self, field: str, problem: str, fix: str = "") -> None:
        self.field = field
        self.problem = problem
        self.fix = fix
        msg = f"{field}: {problem}"
        if fix:
            msg += f" (fix: {fix})"
        super().__init__(msg)


class FormatError(InputError):
    """A file is not a readable instance of the format it claims to be."""


class ConfigError(HimoError, ValueError):
    """An unknown name or an invalid option value."""
