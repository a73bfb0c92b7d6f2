"""Model commands (filled in by the SeFlow++ work); torch is imported inside command bodies only."""

from __future__ import annotations

COMMANDS: list = []
