"""Shared fixtures: the project's real parameter files."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from spiral_avoid.core.params import load_params  # noqa: E402


@pytest.fixture(scope="session")
def params() -> dict[str, dict[str, Any]]:
    """``load_params()`` of the repository's ``params/`` directory."""
    return load_params()
