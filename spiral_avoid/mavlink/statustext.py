"""Reassembly of chunked STATUSTEXT (MAVLink 2 ``id`` / ``chunk_seq``) into whole texts."""

from __future__ import annotations

from spiral_avoid.mavlink.constants import STATUSTEXT_CHUNK_LEN
from spiral_avoid.mavlink.records import StatusText


class StatusTextAssembler:
    """Reassembles chunked STATUSTEXT (MAVLink 2 ``id`` / ``chunk_seq``) into whole texts."""

    def __init__(self, max_pending: int = 16) -> None:
        self._pending: dict[tuple[int, int], list[StatusText]] = {}
        self._max_pending = max_pending

    def push(self, part: StatusText, *, src: int = 0) -> StatusText | None:
        """Feed one STATUSTEXT; returns the whole text when it is complete."""
        if part.id == 0:
            return part
        key = (src, part.id)
        parts = self._pending.setdefault(key, [])
        parts.append(part)
        if len(part.text) >= STATUSTEXT_CHUNK_LEN:
            if len(self._pending) > self._max_pending:
                self._pending.pop(next(iter(self._pending)))
            return None
        del self._pending[key]
        parts.sort(key=lambda p: p.chunk_seq)
        return StatusText(part.severity, "".join(p.text for p in parts), part.id, 0)
