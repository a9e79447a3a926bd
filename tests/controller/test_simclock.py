"""The simulation clock (controller.simclock): lock-step time from the simulator's publications."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import pytest

import controller.simclock as simclock
from controller.config import ConfigError, parse_config
from controller.simclock import SimulationClock, SimulationClockWriter

P = 0.01


class FakeWall:
    def __init__(self, t_s: float = 100.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


@pytest.fixture
def rig(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """A writer, a clock on a fake wall clock, and a sleep that runs `on_sleep` (the simulator's
    next step) instead of sleeping; with no `on_sleep` the wall clock advances by the poll."""
    wall = FakeWall()
    writer = SimulationClockWriter(tmp_path / "clock")
    clock = SimulationClock(tmp_path / "clock", wall=wall)
    hooks: dict[str, Any] = {"on_sleep": None, "sleeps": 0}

    def sleep(s: float) -> None:
        hooks["sleeps"] += 1
        wall.t_s += s
        if hooks["on_sleep"] is not None:
            hooks["on_sleep"]()

    monkeypatch.setattr(simclock.time, "sleep", sleep)
    yield wall, writer, clock, hooks
    writer.close()


def test_before_the_simulation_starts_it_is_the_wall_clock(rig: Any) -> None:
    wall, _, clock, hooks = rig
    assert clock.now() == 100.0 and not clock.simulated
    clock.sleep_until(100.05)
    assert wall.t_s >= 100.05 and clock.now() == wall.t_s and hooks["sleeps"] > 0


def test_the_first_tick_meets_the_waiting_deadline_and_each_later_tick_one_deadline(rig: Any) -> None:
    wall, writer, clock, hooks = rig
    writer.publish(0.0)
    clock.sleep_until(100.004)  # the simulation's first tick: the controller ticks on it at once
    assert clock.simulated and clock.now() == pytest.approx(100.004) and hooks["sleeps"] == 0
    ticks = iter(k * P for k in range(1, 100))
    hooks["on_sleep"] = lambda: writer.publish(next(ticks))
    for k in range(1, 6):
        sleeps = hooks["sleeps"]
        clock.sleep_until(100.004 + k * P)
        assert hooks["sleeps"] == sleeps + 1  # returned on the next publication, not before
        assert clock.now() == pytest.approx(100.004 + k * P)
    wall.t_s += 0.5  # a host freeze (below hold_s): the time stands with the simulation
    assert clock.now() == pytest.approx(100.004 + 5 * P)


def test_without_ticks_for_hold_s_the_time_runs_on_and_never_back(rig: Any) -> None:
    wall, writer, clock, _ = rig
    writer.publish(0.0)
    clock.sleep_until(100.0)
    wall.t_s += clock.hold_s + 0.3  # the simulator is gone: the inputs must time out
    assert clock.now() == pytest.approx(100.3)
    writer.publish(P)  # it comes back: the time goes on from where it stood
    assert clock.now() == pytest.approx(100.3)
    writer.publish(2 * P)
    assert clock.now() == pytest.approx(100.3 + P)


def test_a_write_under_way_or_a_non_finite_time_is_not_taken(rig: Any, tmp_path: Path) -> None:
    wall, writer, clock, _ = rig
    writer.publish(0.0)
    clock.sleep_until(100.0)
    writer._map[:8] = struct.pack("<Q", 3)  # odd sequence: torn
    writer._map[8:] = struct.pack("<d", 5.0)
    assert clock.now() == pytest.approx(100.0)
    writer._map[:] = struct.pack("<Qd", 4, math.nan)
    assert clock.now() == pytest.approx(100.0)
    writer._map[:] = struct.pack("<Qd", 6, 0.02)
    assert clock.now() == pytest.approx(100.02)


def test_no_file_yet_is_not_yet_started(tmp_path: Path) -> None:
    wall = FakeWall(7.0)
    clock = SimulationClock(tmp_path / "none", wall=wall)
    clock.sleep_until(6.0)
    assert clock.now() == 7.0 and not clock.simulated


BUS = {"interface": "udp_multicast", "channel": "239.0.0.1"}
SIM_LOOP = {"clock": "simulation", "simulation_clock_path": "/dev/shm/x"}


@pytest.mark.parametrize(
    ("bus", "loop", "problem"),
    [
        ({"interface": "socketcan", "channel": "can0"}, SIM_LOOP, "only on a simulated bus"),
        ({"interface": "pcan", "channel": "PCAN_USBBUS1"}, SIM_LOOP, "only on a simulated bus"),
        (BUS, {"clock": "simulation"}, "needs simulation_clock_path"),
        (BUS, {"clock": "gps"}, "monotonic"),
    ],
)
def test_the_simulation_clock_is_refused_off_a_simulated_bus_naming_the_field(bus: dict, loop: dict, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem) as e:
        parse_config({"bus": bus, "loop": loop})
    assert e.value.field.startswith("loop")


@pytest.mark.parametrize("bus", [BUS, {"interface": "virtual"}, {"interface": "socketcan", "channel": "vcan0"}])
def test_the_simulation_clock_on_a_simulated_bus(bus: dict) -> None:
    assert parse_config({"bus": bus, "loop": SIM_LOOP}).loop.clock == "simulation"
    assert parse_config({"bus": bus}).loop.clock == "monotonic"  # the car's default
