"""The scene/result encodings moved to :mod:`himo_lib.io.wire` (with the other formats); this
name is the same module, kept for existing imports (``from himo_lib import wire``)."""

import sys

from .io import wire as _wire

sys.modules[__name__] = _wire
