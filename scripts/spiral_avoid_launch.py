#!/usr/bin/env python3
"""Run the whole spiral_avoid graph from a source checkout: ``scripts/spiral_avoid_launch.py --help``.

The same as the ``spiral-avoid-launch`` console script (:func:`spiral_avoid.launch.main`).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spiral_avoid.launch import main

if __name__ == "__main__":
    sys.exit(main())
