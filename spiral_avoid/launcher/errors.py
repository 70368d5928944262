"""The launcher's own error: an argument or parameter a node would refuse."""

from __future__ import annotations

from spiral_avoid.core.errors import SpiralAvoidError


class LaunchArgumentError(SpiralAvoidError):
    """A launcher argument or parameter a node would refuse (one line)."""
