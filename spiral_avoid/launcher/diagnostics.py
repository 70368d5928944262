"""Reading the values of a node's ``/diagnostics`` status (strings) as numbers."""

from __future__ import annotations

import math
from collections.abc import Mapping


def diag_float(values: Mapping[str, str], key: str) -> float | None:
    """``values[key]`` as a finite float; None when missing, not a number, or not finite."""
    try:
        v = float(values[key])
    except (KeyError, ValueError):
        return None
    return v if math.isfinite(v) else None
