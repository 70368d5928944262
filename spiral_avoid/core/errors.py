"""Exceptions raised by the core on bad input or bad configuration."""

from __future__ import annotations


class SpiralAvoidError(Exception):
    """Base class of every error the project raises on purpose."""


class InvalidInputError(SpiralAvoidError, ValueError):
    """A run-time input (bearing, attitude, feature, cost) is not usable: NaN, inf, zero length."""


class ParameterError(SpiralAvoidError, ValueError):
    """A parameter file or value is wrong; the message names the file, node and key."""
