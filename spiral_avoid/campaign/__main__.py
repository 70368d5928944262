"""``python -m spiral_avoid.campaign``."""

import sys

from spiral_avoid.campaign.cli import main

sys.exit(main())
