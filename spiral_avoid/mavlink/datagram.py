"""UDP datagram -> pymavlink messages, counting (never raising on) garbage, truncation, bad CRCs, bad signatures."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.link_signing import SigningArg, acquire_signing
from spiral_avoid.mavlink.records import MavMessage
from spiral_avoid.mavlink.signing import SignatureCheck, SigningState


@dataclass
class DecodeStats:
    """Counters of what a :class:`DatagramDecoder` saw."""

    datagrams: int = 0
    messages: int = 0
    garbage_runs: int = 0
    """Runs of bytes skipped while looking for a frame start."""
    garbage_bytes: int = 0
    bad_crc: int = 0
    truncated: int = 0
    """Datagrams that ended inside a frame."""
    malformed: int = 0
    """Frames with a bad length, flags or payload."""
    unknown_msgid: int = 0
    internal_errors: int = 0
    # signed links only: every frame is one of these
    signed: int = 0
    """Correctly signed, fresh frames accepted."""
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    """Timestamp not newer than the stream's last accepted one (a copy, or out of order)."""
    too_old: int = 0
    """Timestamp more than one minute behind the local timestamp (a stale capture, a new stream)."""

    @property
    def signing_rejected(self) -> int:
        return self.unsigned_rejected + self.bad_signature + self.replayed + self.too_old

    @property
    def errors(self) -> int:
        return (
            self.garbage_runs
            + self.bad_crc
            + self.truncated
            + self.malformed
            + self.internal_errors
            + self.signing_rejected
        )


_REJECT_COUNTERS: Final[dict[SignatureCheck, str]] = {
    SignatureCheck.UNSIGNED: "unsigned_rejected",
    SignatureCheck.BAD_SIGNATURE: "bad_signature",
    SignatureCheck.REPLAYED: "replayed",
    SignatureCheck.TOO_OLD: "too_old",
}


class DatagramDecoder:
    """Parses UDP datagrams into pymavlink messages without ever raising.

    Each datagram is parsed on its own (UDP keeps message boundaries): bytes of a frame cut off at
    the end of a datagram are counted as truncated and dropped, so they cannot swallow the start
    of the next datagram.

    With ``signing`` only correctly signed frames with a fresh timestamp come out; the rest are
    counted by kind (``unsigned_rejected``, ``bad_signature``, ``replayed``, ``too_old``). The
    pymavlink parser is given no key (so it does not run its own check, see
    :mod:`spiral_avoid.mavlink.signing`) and every parsed frame is verified here, never by
    ``allow_unsigned_callback``. Without ``signing`` frames are not verified (signed ones pass).
    """

    def __init__(self, stats: DecodeStats | None = None, *, signing: SigningArg = None) -> None:
        self.stats = stats if stats is not None else DecodeStats()
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._signing = acquire_signing(signing)
        self._released = False

    @property
    def signing(self) -> SigningState | None:
        return self._signing

    def close(self) -> None:
        """Release the signing state (the last user writes the timestamp file). Idempotent.

        A signed decoder that is closed rejects everything (counted as internal errors): it never
        becomes an unsigned one.
        """
        if self._signing is not None and not self._released:
            self._released = True
            self._signing.release()

    def __enter__(self) -> DatagramDecoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _accept_signed(self, msg: MavMessage, state: SigningState) -> bool:
        if self._released:
            raise RuntimeError("signed MAVLink decoder is closed")
        header = msg._header
        verdict = state.check(msg._msgbuf, header.srcSystem, header.srcComponent)
        if verdict is SignatureCheck.ACCEPTED:
            self.stats.signed += 1
            msg._signed = True
            msg._link_id = msg._msgbuf[-13]
            return True
        counter = _REJECT_COUNTERS[verdict]
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        return False

    def _reset(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes | bytearray | memoryview) -> list[MavMessage]:
        """All well-formed messages in ``data``, in order."""
        stats = self.stats
        stats.datagrams += 1
        out: list[MavMessage] = []
        try:
            msg = self._mav.parse_char(bytes(data))
            while msg is not None:
                msg_type = msg.get_type()
                if msg_type == "BAD_DATA":
                    reason = str(getattr(msg, "reason", ""))
                    if reason == "Bad prefix":
                        stats.garbage_runs += 1
                        stats.garbage_bytes += len(msg.data)
                    elif "CRC" in reason:
                        stats.bad_crc += 1
                    else:
                        stats.malformed += 1
                elif msg_type.startswith("UNKNOWN_"):
                    stats.unknown_msgid += 1
                elif self._signing is None or self._accept_signed(msg, self._signing):
                    stats.messages += 1
                    out.append(msg)
                msg = self._mav.parse_char(b"")
            if self._mav.buf_len() > 0:
                stats.truncated += 1
        except Exception:  # a receiver must survive any byte sequence
            stats.internal_errors += 1
        finally:
            self._reset()
        return out


def decode_datagram(data: bytes | bytearray | memoryview, stats: DecodeStats | None = None) -> list[MavMessage]:
    """Decode one datagram; garbage, truncated and bad-CRC bytes are counted in ``stats``."""
    return DatagramDecoder(stats).decode(data)
