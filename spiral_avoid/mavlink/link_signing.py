"""The ``signing`` argument of the encoder and the datagram decoder, and how each takes its share of the state.

MAVLink 2 signing (optional)
----------------------------
Given a :class:`~spiral_avoid.mavlink.signing.SigningConfig` (or a shared
:class:`~spiral_avoid.mavlink.signing.SigningState`), the encoder signs every frame and the decoder
accepts *only* correctly signed, fresh frames: unsigned, badly signed, replayed and too-old frames
are dropped and counted in :class:`~spiral_avoid.mavlink.datagram.DecodeStats`. There is no
fallback to unsigned. The encoder and decoder of one link share one state (and one timestamp
file); see :mod:`spiral_avoid.mavlink.signing` for why the decoder verifies signatures itself
instead of through pymavlink.
"""

from __future__ import annotations

from spiral_avoid.mavlink.signing import SigningConfig, SigningState

SigningArg = SigningConfig | SigningState | None
"""What the encoder and decoder accept as ``signing``: a config (its state is shared per timestamp
file within the process), an explicit state, or None for an unsigned link."""


def acquire_signing(signing: SigningArg) -> SigningState | None:
    """The state to use for ``signing`` (a reference taken on it; release it when done), or None."""
    if signing is None:
        return None
    if isinstance(signing, SigningState):
        return signing.retain()
    if isinstance(signing, SigningConfig):
        return SigningState.acquire(signing)
    raise TypeError(f"signing must be a SigningConfig or SigningState, not {type(signing).__name__}")
