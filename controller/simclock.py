"""The simulation clock: lock-step time for a controller that runs against the vehicle simulator.

Simulation only (`loop.clock = "simulation"`, refused on socketcan). On a host that freezes
for tens of milliseconds a few times a second, a controller on CLOCK_MONOTONIC sees every freeze
as a late tick and its inputs time out (FAULT, then the recovery ticks), while the lock-step
simulator's physics stood still: the run measures the host, not the controller. Here the
simulator publishes the simulated time of each tick, after that tick's frames are on the bus,
and the controller's clock is that time, so a freeze pauses both sides alike.

The time lives in a small shared file (`path`, /dev/shm on Linux) written with a sequence lock:
[seq: u64][t_s: f64]; seq is odd while a write is under way. `SimulationClockWriter` is the
simulator's side. Before the first publication the clock runs on the monotonic clock (the
controller's start-up ticks; the simulator waits for the first of them); at the first one it
takes the simulated time from there on, continuing monotonically. When no new tick comes for
`hold_s` of wall time (the simulator ended or hangs), the clock runs on the wall clock again
from where it stood, so the input monitor times out and the controller goes to FAULT: a dead
time source is a fault, never a frozen controller.
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path

_LAYOUT = struct.Struct("<Qd")
_POLL_S = 0.0002  # the simulator's tick takes 1-2 ms: 0.2 ms polls cost little and add at most that
# deadlines and published times are sums of the same period in floats: compared with this slack (here and in the
# loop's overrun check), so that a time which lands on a deadline counts as on it whatever the rounding
TIME_TOLERANCE_S = 1e-6
HOLD_S = 1.0  # a simulator tick never takes this long but in a host freeze, which stops us too


class SimulationClockWriter:
    """The simulator's side: `publish(t_s)` after the tick's frames were sent."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        # never shrunk below its size: a reader's mapping of a truncated file would fault (SIGBUS)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            os.ftruncate(fd, _LAYOUT.size)
            self._map = mmap.mmap(fd, _LAYOUT.size)
        finally:
            os.close(fd)
        self._seq = 0
        self._map[:] = _LAYOUT.pack(0, math.nan)

    def publish(self, t_s: float) -> None:
        self._seq += 1
        self._map[:8] = struct.pack("<Q", 2 * self._seq - 1)  # odd: writing
        self._map[8:] = struct.pack("<d", t_s)
        self._map[:8] = struct.pack("<Q", 2 * self._seq)

    def close(self) -> None:
        self._map.close()


class SimulationClock:
    """The controller's Clock (now / sleep_until) on the simulator's published time."""

    def __init__(self, path: str | Path, *, hold_s: float = HOLD_S, wall: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.hold_s = hold_s
        self._wall = wall
        self._map: mmap.mmap | None = None
        self._seq = 0  # the last publication taken
        self._t_pub_s = math.nan  # its simulated time
        self._wall_pub_s = math.nan  # the wall time when it was taken
        self._offset_s = math.nan  # controller time = simulated time + offset; NaN: on the wall clock still
        self._last_s = -math.inf  # the last time handed out (the clock never runs backwards)

    @property
    def simulated(self) -> bool:
        """The simulation's first tick has come: the time is the simulated one."""
        return not math.isnan(self._offset_s)

    def _read(self) -> tuple[int, float] | None:
        if self._map is None:
            try:
                with open(self.path, "rb") as f:
                    self._map = mmap.mmap(f.fileno(), _LAYOUT.size, access=mmap.ACCESS_READ)
            except (OSError, ValueError):
                return None  # not published yet (no file, or not sized yet)
        m = self._map
        for _ in range(100):  # a write takes a microsecond: retry what overlapped one
            seq = struct.unpack_from("<Q", m, 0)[0]
            t_s = struct.unpack_from("<d", m, 8)[0]
            if seq % 2 == 0 and struct.unpack_from("<Q", m, 0)[0] == seq:
                return seq, t_s
        return None

    def _take(self) -> bool:
        """Take a newer publication if there is one; True if taken."""
        got = self._read()
        if got is None or got[0] == 0 or got[0] == self._seq or not math.isfinite(got[1]):
            return False
        self._seq, self._t_pub_s = got
        self._wall_pub_s = self._wall()
        if self.simulated:  # after a spell on the wall clock (hold_s without ticks) time goes on from there
            self._offset_s = max(self._offset_s, self._last_s - self._t_pub_s)
        return True

    def now(self) -> float:
        if not self.simulated:
            t = self._wall()
        else:
            self._take()
            held_s = self._wall() - self._wall_pub_s - self.hold_s
            t = self._t_pub_s + self._offset_s + max(held_s, 0.0)
        self._last_s = max(self._last_s, t)
        return self._last_s

    def sleep_until(self, deadline_s: float) -> None:
        while True:
            if self.simulated:
                if self.now() >= deadline_s - TIME_TOLERANCE_S:
                    return
            elif self._take():  # the simulation's first tick: it meets this deadline
                self._offset_s = max(deadline_s, self.now()) - self._t_pub_s
                return
            elif self._wall() >= deadline_s:
                return
            time.sleep(_POLL_S)
