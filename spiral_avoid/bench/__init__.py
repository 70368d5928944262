"""Benchmarks run as scripts (``python -m spiral_avoid.bench.<name>``), each with a ``--quick`` CI mode."""
