"""MAVLink 2 signing: signed links over real UDP reject unsigned, forged and replayed frames, and survive restarts."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.decoders import decode_set_attitude_target
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.signing import (
    STALE_LIMIT_TICKS,
    TICKS_PER_S,
    SignatureCheck,
    SigningConfig,
    SigningState,
    config_from_params,
    load_secret_key,
    signature_fields,
    wall_clock_timestamp,
)

ROOT = Path(__file__).resolve().parents[1]
DEADLINE_S = 3.0


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "link.key"
    path.write_bytes(os.urandom(32))
    path.chmod(0o600)
    return path


def config(key_file: Path, tmp_path: Path, name: str, link_id: int = 0, interval_s: float = 0.5) -> SigningConfig:
    return SigningConfig.from_files(
        key_file, link_id=link_id, timestamp_file=tmp_path / f"{name}.ts.json", persist_interval_s=interval_s
    )


@dataclass
class End:
    """One side of a link: a bound UDP socket with its encoder and decoder."""

    sock: socket.socket
    enc: MavlinkEncoder
    dec: DatagramDecoder

    @property
    def addr(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def send(self, data: bytes, to: End) -> None:
        self.sock.sendto(data, to.addr)

    def receive(self, datagrams: int) -> list[object]:
        """Decode until the decoder has seen ``datagrams`` datagrams in total (deadline, not sleep)."""
        out: list[object] = []
        deadline = time.monotonic() + DEADLINE_S
        while self.dec.stats.datagrams < datagrams:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"only {self.dec.stats.datagrams} of {datagrams} datagrams arrived"
            self.sock.settimeout(remaining)
            data, _ = self.sock.recvfrom(65535)
            out.extend(self.dec.decode(data))
        return out

    def close(self) -> None:
        self.enc.close()
        self.dec.close()
        self.sock.close()


def make_end(system_id: int, component_id: int, signing: SigningConfig | None) -> End:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return End(sock, MavlinkEncoder(system_id, component_id, signing=signing), DatagramDecoder(signing=signing))


@pytest.fixture
def link(key_file: Path, tmp_path: Path) -> Iterator[tuple[End, End]]:
    """An offboard computer (1/191, link id 1) and an autopilot (1/1, link id 2) sharing one key."""
    companion = make_end(1, 191, config(key_file, tmp_path, "companion", link_id=1))
    autopilot = make_end(1, 1, config(key_file, tmp_path, "autopilot", link_id=2))
    yield companion, autopilot
    companion.close()
    autopilot.close()


def setpoint(end: End, thrust_n: float = 6.5, t_ms: int = 0) -> bytes:
    return end.enc.set_attitude_target(thrust_n, 0.1, t_ms)


def resign_with_crc(frame: bytes, index: int) -> bytes:
    """Flip payload byte ``index`` and fix the CRC, as an attacker without the key can."""
    buf = bytearray(frame)
    buf[index] ^= 0x01
    n = 10 + buf[1]
    crc = mavlink2.x25crc(bytes(buf[1:n]))
    crc.accumulate(bytes([mavlink2.MAVLink_set_attitude_target_message.crc_extra]))
    buf[n : n + 2] = crc.crc.to_bytes(2, "little")
    return bytes(buf)


# --- the link works ----------------------------------------------------------------------------
def test_signed_round_trip_over_udp(link: tuple[End, End]) -> None:
    companion, autopilot = link
    frames = [setpoint(companion, 5.0 + 0.1 * i, i) for i in range(20)]
    unsigned_len = len(MavlinkEncoder(1, 191).set_attitude_target(5.0, 0.1, 0))
    assert all(f[2] & 0x01 and len(f) == unsigned_len + 13 for f in frames)
    assert all(signature_fields(f) is not None and signature_fields(f)[0] == 1 for f in frames)  # type: ignore[index]
    stamps = [signature_fields(f)[1] for f in frames]  # type: ignore[index]
    assert stamps == sorted(set(stamps)), "timestamps must strictly increase"
    for f in frames:
        companion.send(f, autopilot)
    got = autopilot.receive(20)
    sps = [decode_set_attitude_target(m) for m in got]
    assert [round(sp.thrust_n, 3) for sp in sps] == [round(5.0 + 0.1 * i, 3) for i in range(20)]  # type: ignore[union-attr]
    assert all(m._signed and m._link_id == 1 for m in got)  # type: ignore[attr-defined]
    assert autopilot.dec.stats.signed == 20 and autopilot.dec.stats.signing_rejected == 0

    autopilot.send(autopilot.enc.autopilot_heartbeat(armed=True, mode="OFFBOARD", system_status=4), companion)
    for f in autopilot.enc.statustext(4, "y" * 120, chunk_id=7):
        autopilot.send(f, companion)
    back = companion.receive(4)
    assert [m.get_type() for m in back] == ["HEARTBEAT"] + ["STATUSTEXT"] * 3  # type: ignore[attr-defined]
    assert companion.dec.stats.signed == 4
    # the autopilot saw link 1's stream and its own clock follows it (spec: adopt newer timestamps)
    assert autopilot.dec.signing is not None and autopilot.dec.signing.stream_timestamp((1, 191, 1)) == stamps[-1]


def test_encoder_and_decoder_of_one_link_share_one_state_and_file(link: tuple[End, End], tmp_path: Path) -> None:
    companion, autopilot = link
    assert companion.enc.signing is companion.dec.signing is not None
    companion.send(setpoint(companion), autopilot)
    autopilot.receive(1)
    state = autopilot.dec.signing
    assert state is not None
    state.persist()
    doc = json.loads((tmp_path / "autopilot.ts.json").read_text())
    assert set(doc) == {"version", "timestamp", "clean", "streams"} and doc["clean"] is False
    assert doc["streams"]["1/191/1"] == state.stream_timestamp((1, 191, 1))
    assert doc["timestamp"] >= state.local_timestamp  # a lease, ahead of anything signed


# --- what a signed link rejects ------------------------------------------------------------------
def test_unsigned_frames_are_rejected_and_counted(link: tuple[End, End]) -> None:
    companion, autopilot = link
    plain = MavlinkEncoder(1, 191)  # same ids as the companion, no key
    v1 = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    v1_frame = bytes(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(v1, force_mavlink1=True))
    for data in [plain.set_attitude_target(0.0, 0.0, 0), v1_frame, *(plain.arm_disarm(False) for _ in range(5))]:
        companion.send(data, autopilot)
    assert autopilot.receive(7) == []
    s = autopilot.dec.stats
    assert (s.unsigned_rejected, s.messages, s.signed, s.bad_signature, s.replayed) == (7, 0, 0, 0, 0)
    assert s.errors == 7
    companion.send(setpoint(companion), autopilot)  # the genuine sender is unaffected
    assert len(autopilot.receive(8)) == 1 and s.unsigned_rejected == 7


@pytest.mark.parametrize("where", ["payload", "timestamp", "signature", "link_id", "header_sysid"])
def test_tampered_frames_are_rejected_and_counted(link: tuple[End, End], where: str) -> None:
    companion, autopilot = link
    good = setpoint(companion)
    n = 10 + good[1] + 2  # start of the signature block, which the CRC does not cover
    if where in ("payload", "header_sysid"):
        bad = resign_with_crc(good, 12 if where == "payload" else 5)
    else:
        index = {"link_id": n, "timestamp": n + 3, "signature": len(good) - 1}[where]
        bad = good[:index] + bytes([good[index] ^ 0x01]) + good[index + 1 :]
    companion.send(bad, autopilot)
    assert autopilot.receive(1) == []
    assert autopilot.dec.stats.bad_signature == 1 and autopilot.dec.stats.bad_crc == 0
    companion.send(good, autopilot)  # the untouched frame is still fresh: a forgery moved no state
    assert len(autopilot.receive(2)) == 1


def test_payload_flip_without_crc_fix_is_a_crc_error_not_a_signature_error(link: tuple[End, End]) -> None:
    companion, autopilot = link
    bad = bytearray(setpoint(companion))
    bad[12] ^= 0x01
    companion.send(bytes(bad), autopilot)
    assert autopilot.receive(1) == []
    assert (autopilot.dec.stats.bad_crc, autopilot.dec.stats.bad_signature) == (1, 0)


def test_forged_far_future_timestamp_does_not_block_the_stream(link: tuple[End, End]) -> None:
    """pymavlink stores a stream's timestamp before checking the signature; this decoder does not."""
    companion, autopilot = link
    good = setpoint(companion)
    n = 10 + good[1] + 2
    forged = good[: n + 1] + (2**47).to_bytes(6, "little") + good[n + 7 :]
    companion.send(forged, autopilot)
    companion.send(good, autopilot)
    companion.send(setpoint(companion), autopilot)
    assert len(autopilot.receive(3)) == 2
    assert autopilot.dec.stats.bad_signature == 1 and autopilot.dec.stats.replayed == 0


def test_replayed_and_out_of_order_frames_are_rejected(link: tuple[End, End]) -> None:
    companion, autopilot = link
    first, second = setpoint(companion, 5.0), setpoint(companion, 6.0)
    companion.send(second, autopilot)
    companion.send(second, autopilot)  # verbatim replay
    companion.send(first, autopilot)  # older timestamp of the same stream
    got = autopilot.receive(3)
    assert [round(decode_set_attitude_target(m).thrust_n, 3) for m in got] == [6.0]  # type: ignore[union-attr]
    assert autopilot.dec.stats.replayed == 2 and autopilot.dec.stats.signed == 1
    third = setpoint(companion, 7.0)
    companion.send(third, autopilot)
    assert len(autopilot.receive(4)) == 1


def test_wrong_key_is_rejected(link: tuple[End, End], tmp_path: Path) -> None:
    companion, autopilot = link
    other_key = tmp_path / "other.key"
    other_key.write_text(os.urandom(32).hex() + "\n")
    intruder = MavlinkEncoder(1, 191, signing=SigningConfig.from_files(other_key, link_id=1))
    for _ in range(3):
        companion.send(intruder.arm_disarm(False, force=True), autopilot)
    assert autopilot.receive(3) == []
    assert autopilot.dec.stats.bad_signature == 3 and autopilot.dec.stats.messages == 0
    intruder.close()


def test_frames_more_than_a_minute_old_are_rejected(key_file: Path) -> None:
    """The spec's one-minute rule, with the receiver's wall clock injected (no waiting a minute)."""
    key = load_secret_key(key_file)
    now = [1.8e9]
    rx = SigningState(SigningConfig(key), wall_clock=lambda: now[0])
    dec = DatagramDecoder(signing=rx)
    senders = {}
    for name, sender_clock in [("fresh", now[0] - 59.0), ("stale", now[0] - 61.0)]:
        tx = SigningState(SigningConfig(key, link_id=len(senders)), wall_clock=lambda c=sender_clock: c)
        senders[name] = MavlinkEncoder(1, 191, signing=tx)
    assert len(dec.decode(senders["fresh"].arm_disarm(True))) == 1
    assert dec.decode(senders["stale"].arm_disarm(True)) == []
    assert (dec.stats.signed, dec.stats.too_old) == (1, 1)
    # a known stream that stops advancing falls behind too: the local timestamp moves on with the wall clock
    now[0] += 61.0
    assert dec.decode(senders["fresh"].arm_disarm(True)) == [] and dec.stats.too_old == 2
    assert rx.local_timestamp - wall_clock_timestamp(now[0]) == 0
    assert STALE_LIMIT_TICKS == 60 * TICKS_PER_S


# --- restarts ------------------------------------------------------------------------------------
def test_link_keeps_working_across_a_restart_and_old_frames_stay_rejected(key_file: Path, tmp_path: Path) -> None:
    companion = make_end(1, 191, config(key_file, tmp_path, "companion", link_id=1))
    autopilot = make_end(1, 1, config(key_file, tmp_path, "autopilot", link_id=2))
    captured_up = [setpoint(companion, 5.0 + i) for i in range(3)]
    captured_down = [autopilot.enc.attitude(i, 0.1, 0, 0, 0, 0, 0) for i in range(3)]
    for f in captured_up:
        companion.send(f, autopilot)
    for f in captured_down:
        autopilot.send(f, companion)
    assert len(autopilot.receive(3)) == 3 and len(companion.receive(3)) == 3
    last_up = signature_fields(captured_up[-1])[1]  # type: ignore[index]
    companion.close()
    autopilot.close()
    assert json.loads((tmp_path / "autopilot.ts.json").read_text())["clean"] is True

    # both ends restart from the same key and timestamp files
    companion = make_end(1, 191, config(key_file, tmp_path, "companion", link_id=1))
    autopilot = make_end(1, 1, config(key_file, tmp_path, "autopilot", link_id=2))
    try:
        assert autopilot.dec.signing is not None and autopilot.dec.signing.restored_clean
        for f in captured_up:
            companion.send(f, autopilot)
        for f in captured_down:
            autopilot.send(f, companion)
        assert autopilot.receive(3) == [] and companion.receive(3) == []
        assert autopilot.dec.stats.replayed == 3 and companion.dec.stats.replayed == 3
        fresh = setpoint(companion, 9.0)
        assert signature_fields(fresh)[1] > last_up  # type: ignore[index]
        companion.send(fresh, autopilot)
        autopilot.send(autopilot.enc.attitude(9, 0.1, 0, 0, 0, 0, 0), companion)
        assert len(autopilot.receive(4)) == 1 and len(companion.receive(4)) == 1
    finally:
        companion.close()
        autopilot.close()


def test_sender_never_reuses_a_timestamp_even_if_the_clock_steps_back(key_file: Path, tmp_path: Path) -> None:
    cfg = config(key_file, tmp_path, "tx")
    t0 = 1.8e9
    first = SigningState(cfg, wall_clock=lambda: t0)
    used = [first.next_tx_timestamp() for _ in range(100)]
    first.close()
    second = SigningState(cfg, wall_clock=lambda: t0 - 3600.0)  # NTP stepped the clock back an hour
    assert second.next_tx_timestamp() > max(used)
    second.close()


def test_lease_is_written_before_it_is_exceeded(key_file: Path, tmp_path: Path) -> None:
    """A frozen wall clock and a tiny interval: every 200 frames cross the lease; the file stays ahead."""
    cfg = config(key_file, tmp_path, "lease", interval_s=0.001)
    state = SigningState(cfg, wall_clock=lambda: 1.8e9, monotonic=lambda: 0.0)  # no periodic writes
    for _ in range(5):
        for _ in range(150):
            ts = state.next_tx_timestamp()
        assert json.loads(cfg.timestamp_file.read_text())["timestamp"] >= ts  # type: ignore[union-attr]
    state.close()


CHILD = textwrap.dedent(
    """
    import os, socket, sys, time
    from spiral_avoid.mavlink.datagram import DatagramDecoder
    from spiral_avoid.mavlink.encoder import MavlinkEncoder
    from spiral_avoid.mavlink.signing import SigningConfig
    key, rx_file, tx_file, parent_port, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
    dec = DatagramDecoder(signing=SigningConfig.from_files(key, link_id=2, timestamp_file=rx_file,
                                                           persist_interval_s=0.2))
    enc = MavlinkEncoder(1, 1, signing=SigningConfig.from_files(key, link_id=3, timestamp_file=tx_file,
                                                                persist_interval_s=0.2))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    print(sock.getsockname()[1], flush=True)
    got = 0
    while got < n:
        got += len(dec.decode(sock.recvfrom(65535)[0]))
    for i in range(n):
        sock.sendto(enc.attitude(i, 0, 0, 0, 0, 0, 0), ("127.0.0.1", parent_port))
    print("done", got, flush=True)
    os._exit(0)  # like SIGKILL: no close(), no atexit, no clean write
    """
)


def test_restart_after_a_kill_rejects_replays_and_never_reuses_timestamps(key_file: Path, tmp_path: Path) -> None:
    parent = make_end(1, 191, config(key_file, tmp_path, "parent", link_id=1))
    rx_file, tx_file = tmp_path / "child_rx.json", tmp_path / "child_tx.json"
    n = 10
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(key_file), str(rx_file), str(tx_file), str(parent.addr[1]), str(n)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert child.stdout is not None
        child_port = int(child.stdout.readline())
        sent = [setpoint(parent, 5.0 + 0.1 * i) for i in range(n)]
        for f in sent:
            parent.sock.sendto(f, ("127.0.0.1", child_port))
        down = parent.receive(n)
        assert child.stdout.readline().split() == ["done", str(n)]
        assert child.wait(timeout=10) == 0
    finally:
        child.kill()
    assert len(down) == n
    child_stamps = [signature_fields(m._msgbuf)[1] for m in down]  # type: ignore[attr-defined,index]
    assert json.loads(rx_file.read_text())["clean"] is False

    # the killed receiver restarts: everything it accepted before is a replay now
    rx = DatagramDecoder(signing=SigningConfig.from_files(key_file, link_id=2, timestamp_file=rx_file))
    assert rx.signing is not None and rx.signing.restored and not rx.signing.restored_clean
    assert all(rx.decode(f) == [] for f in sent) and rx.stats.replayed == n
    # and a genuine new frame gets through once the sender's clock passes the raised floor (<= 2 intervals)
    deadline = time.monotonic() + DEADLINE_S
    while not rx.decode(setpoint(parent)):
        assert time.monotonic() < deadline, "fresh frames still rejected after a restart"
        time.sleep(0.02)
    rx.close()

    # the killed sender restarts above every timestamp it used, and its peer accepts it
    tx = MavlinkEncoder(1, 1, signing=SigningConfig.from_files(key_file, link_id=3, timestamp_file=tx_file))
    fresh = tx.attitude(99, 0, 0, 0, 0, 0, 0)
    assert signature_fields(fresh)[1] > max(child_stamps)  # type: ignore[index]
    assert len(parent.dec.decode(fresh)) == 1 and parent.dec.stats.replayed == 0
    tx.close()
    parent.close()


# --- configuration errors ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (None, "no such file"),
        ("dir", "is a directory"),
        (b"", "0-byte file"),
        (b"k" * 31, "31-byte file"),
        (b"k" * 33, "33-byte file"),
        (b"z" * 64, "64-byte file"),  # 64 characters, not hex
        (b"ab" * 31 + b"a", "63-byte file"),
        (b"\xff\xfe" * 32 + b"\n", "65-byte file"),
        (bytes(32), "all-zero"),
        (b"00" * 32, "all-zero"),
    ],
)
def test_bad_key_file_gives_a_clear_error_without_the_key(
    tmp_path: Path, content: bytes | str | None, fragment: str
) -> None:
    path = tmp_path / "bad.key"
    if content == "dir":
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    with pytest.raises(ParameterError) as err:
        SigningConfig.from_files(path, key_param="offboard.signing_key_file")
    message = str(err.value)
    assert "offboard.signing_key_file" in message and str(path) in message and fragment in message
    assert "\n" not in message
    if isinstance(content, bytes) and len(content) > 8:
        assert content[:8].decode("latin-1") not in message


@pytest.mark.parametrize("text", [os.urandom(32).hex(), os.urandom(32).hex().upper() + "\n", " ".join(["ab"] * 32)])
def test_hex_key_files_are_accepted(tmp_path: Path, text: str) -> None:
    path = tmp_path / "hex.key"
    path.write_text(text)
    assert load_secret_key(path) == bytes.fromhex("".join(text.split()))


def test_config_never_shows_the_key_and_checks_its_values(key_file: Path, tmp_path: Path) -> None:
    cfg = SigningConfig.from_files(key_file, link_id=7)
    assert cfg.secret_key.hex() not in repr(cfg) and repr(cfg.secret_key) not in repr(cfg)
    with pytest.raises(ParameterError, match="signing_link_id=256"):
        SigningConfig.from_files(key_file, link_id=256)
    with pytest.raises(ParameterError, match="persist interval"):
        SigningConfig(cfg.secret_key, persist_interval_s=0.0)
    with pytest.raises(ParameterError, match="directory"):
        SigningConfig.from_files(key_file, timestamp_file=tmp_path / "missing" / "ts.json")
    with pytest.raises(ParameterError, match="key file"):
        SigningConfig.from_files(key_file, timestamp_file=key_file)


def test_one_timestamp_file_serves_one_link_only(key_file: Path, tmp_path: Path) -> None:
    cfg = config(key_file, tmp_path, "shared", link_id=1)
    enc = MavlinkEncoder(1, 191, signing=cfg)
    with pytest.raises(ParameterError, match="another key or link id"):
        DatagramDecoder(signing=config(key_file, tmp_path, "shared", link_id=2))
    with pytest.raises(ParameterError, match="in use by another process"):
        SigningState(cfg)  # a second, independent opener (as another process would be) is refused
    enc.close()
    SigningState(cfg).close()  # free again once the link is closed


@pytest.mark.parametrize(
    "content",
    [
        b"{not json",
        b"\x00\xff\xfe garbage",
        b'{"version": 1}',
        b'{"version":1,"timestamp":-5,"clean":true,"streams":{}}',
        b'{"version":1,"timestamp":5,"clean":true,"streams":{"1/2":3}}',
        b"[" * 100000,
    ],
)
def test_corrupt_timestamp_file_is_tolerated_and_logged_once(
    key_file: Path, tmp_path: Path, content: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = config(key_file, tmp_path, "corrupt")
    assert cfg.timestamp_file is not None
    cfg.timestamp_file.write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="spiral_avoid.mavlink.signing"):
        companion = make_end(1, 191, cfg)
        autopilot = make_end(1, 1, config(key_file, tmp_path, "other", link_id=2))
    assert [r.getMessage() for r in caplog.records].count(
        f"signing timestamp file {cfg.timestamp_file} is corrupt (kept as corrupt.ts.json.corrupt):"
        " starting from the wall clock"
    ) == 1
    assert (tmp_path / "corrupt.ts.json.corrupt").read_bytes() == content
    state = companion.enc.signing
    assert state is not None and not state.restored
    assert state.local_timestamp >= wall_clock_timestamp(time.time()) - TICKS_PER_S
    assert json.loads(cfg.timestamp_file.read_text())["version"] == 1  # rewritten valid at once
    companion.send(setpoint(companion), autopilot)
    assert len(autopilot.receive(1)) == 1
    companion.close()
    autopilot.close()


def test_missing_timestamp_file_starts_from_the_wall_clock(key_file: Path, tmp_path: Path) -> None:
    state = SigningState(config(key_file, tmp_path, "new"))
    assert not state.restored
    assert abs(state.next_tx_timestamp() - wall_clock_timestamp(time.time())) < TICKS_PER_S
    state.close()
    assert state.closed and json.loads((tmp_path / "new.ts.json").read_text())["clean"] is True


# --- why the decoder verifies signatures itself ------------------------------------------------------
def test_pymavlink_pitfalls_the_decoder_avoids(key_file: Path) -> None:
    """Pins pymavlink's behaviour (2.4.50) that :mod:`spiral_avoid.mavlink.signing` works around."""
    key = load_secret_key(key_file)
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    tx.signing.secret_key, tx.signing.sign_outgoing = key, True
    tx.signing.timestamp = wall_clock_timestamp(time.time())
    good = bytes(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(tx))
    bad = good[:-1] + bytes([good[-1] ^ 1])

    def parse(mav: mavlink2.MAVLink, data: bytes) -> str:
        return str(mav.parse_char(data).get_type())

    seen: list[int] = []
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = key
    rx.signing.allow_unsigned_callback = lambda _mav, msgid: seen.append(msgid) is None
    assert parse(rx, bad) == "HEARTBEAT" and seen == [0]  # the "unsigned" callback accepted a forgery
    rx.signing.allow_unsigned_callback = None
    # a forged frame moves the stream's timestamp, so the genuine frame after it is refused
    rx2 = mavlink2.MAVLink(None)
    rx2.robust_parsing, rx2.signing.secret_key = True, key
    forged = good[:-12] + (2**47).to_bytes(6, "little") + good[-6:]  # year 2059
    assert parse(rx2, forged) == "BAD_DATA" and parse(rx2, good) == "BAD_DATA"
    # ours: the forgery is counted as such and the genuine frame passes
    state = SigningState(SigningConfig(key))
    assert state.check(forged, 1, 191) is SignatureCheck.BAD_SIGNATURE
    assert state.check(bytearray(good), 1, 191) is SignatureCheck.ACCEPTED


def test_node_parameters_map_to_a_config_or_an_unsigned_link(key_file: Path, tmp_path: Path) -> None:
    assert config_from_params("", 1, "", node="mavlink_bridge") is None
    cfg = config_from_params(str(key_file), 1, str(tmp_path / "b.json"), node="mavlink_bridge")
    assert cfg is not None and cfg.link_id == 1 and cfg.timestamp_file == tmp_path / "b.json"
    with pytest.raises(ParameterError, match=r"^quadrotor_sim\.gcs_signing_timestamp_file is empty"):
        config_from_params(str(key_file), 2, "", node="quadrotor_sim", prefix="gcs_")
    with pytest.raises(ParameterError, match=r"^quadrotor_sim\.offboard_signing_link_id=-1"):
        config_from_params(str(key_file), -1, str(tmp_path / "s.json"), node="quadrotor_sim", prefix="offboard_")
    with pytest.raises(ParameterError, match=r"^mavlink_bridge\.signing_key_file='/nonexistent': no such file"):
        config_from_params("/nonexistent", 1, str(tmp_path / "b.json"), node="mavlink_bridge")


def test_a_closed_signed_codec_fails_closed(key_file: Path, tmp_path: Path) -> None:
    cfg = config(key_file, tmp_path, "closing")
    enc, dec = MavlinkEncoder(1, 191, signing=cfg), DatagramDecoder(signing=cfg)
    other = MavlinkEncoder(1, 191, signing=SigningConfig(cfg.secret_key, link_id=9))
    dec.close()
    dec.close()  # idempotent: the encoder's reference to the shared state survives
    assert enc.signing is not None and not enc.signing.closed
    assert dec.decode(other.arm_disarm(False)) == [] and dec.stats.internal_errors == 1
    enc.close()
    assert cfg.timestamp_file is not None and json.loads(cfg.timestamp_file.read_text())["clean"] is True
    with pytest.raises(RuntimeError, match="closed"):
        enc.arm_disarm(False)  # never an unsigned frame from a signed link
    other.close()
