"""Test support for the MAVLink link: a trivial vehicle and a deadline-bounded polling loop."""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable


class StubVehicle:
    """A vehicle hovering in place whose heading turns slowly, recording the setpoints it is given.

    Implements :class:`spiral_avoid.mavlink.sitl.VehicleLike`; safe to drive from a server thread.
    """

    def __init__(self, *, z: float = -10.0, yaw_rate: float = 0.2, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._t0 = clock()
        self.z = z
        self.yaw_rate = yaw_rate
        self.valid = True
        self.last: tuple[float | None, float | None] = (None, None)
        self.applied = 0
        self.flown = 0
        """How many times an offboard (non-None) setpoint was applied."""

    def telemetry(self) -> tuple[float, ...]:
        t = self._clock() - self._t0
        yaw = math.remainder(self.yaw_rate * t, 2.0 * math.pi)
        values = (0.01, -0.02, yaw, 0.001, -0.002, self.yaw_rate, 1.0, 2.0, self.z, 0.1, 0.0, 0.0)
        return values if self.valid else (math.nan,) * 12

    def apply_setpoint(self, thrust_n: float | None, yaw_rate: float | None) -> None:
        with self._lock:
            self.last = (thrust_n, yaw_rate)
            self.applied += 1
            if thrust_n is not None:
                self.flown += 1


def wait_readable(socks: Iterable[socket.socket], timeout_s: float) -> None:
    """Sleep until one of ``socks`` is readable or ``timeout_s`` passes."""
    live = [s for s in socks if s.fileno() >= 0]
    if live:
        select.select(live, [], [], max(0.0, timeout_s))
    else:
        time.sleep(max(0.0, timeout_s))


def run_until(
    predicate: Callable[[], bool],
    timeout_s: float,
    *,
    tick: Callable[[float], object] | None = None,
    socks: Iterable[socket.socket] = (),
    period_s: float = 0.002,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Call ``tick(now)`` and test ``predicate`` until it holds or ``timeout_s`` passes (no blind sleeps)."""
    sock_list = list(socks)
    deadline = clock() + timeout_s
    while True:
        now = clock()
        if tick is not None:
            tick(now)
        if predicate():
            return True
        if now >= deadline:
            return False
        wait_readable(sock_list, min(period_s, deadline - now))
