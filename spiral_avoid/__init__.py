"""spiral_avoid: vision-based collision avoidance with spherical visual predictive control."""

__version__ = "0.1.0"
