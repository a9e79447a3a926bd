"""The vehicle side of a controller test: input frames at their DBC cycle times, a fake clock."""

from __future__ import annotations

import copy
from collections.abc import Iterable

import can

from controller.can.codec import CanCodec
from controller.loop import MONITORED_INPUTS

# A car at 15 m/s, 10.5 m before the centre of an 8 x 5 m ellipse, 3.25 m right of its axis:
# with the analytic fixture models V_h = -5.75 (above the -10 activation threshold).
INPUT_VALUES: dict[str, dict[str, float]] = {
    "INS_Pose": {"x_m": 120.5, "y_m": -3.25},
    "INS_Motion": {"yaw_rad": 0.0, "vx_mps": 15.0, "vy_mps": 0.0, "yaw_rate_radps": 0.0},
    "DRIVER_Input": {"delta_d_rad": 0.02, "torque_d_nm": 100.0},
    "PERCEPTION_ObstacleCentre": {"obstacle_x_m": 131.0, "obstacle_y_m": 0.0, "obstacle_valid": 1, "obstacle_id": 7},
    "PERCEPTION_ObstacleShape": {
        "obstacle_yaw_rad": 0.0, "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "obstacle_valid": 1, "obstacle_id": 7,
    },
    "PERCEPTION_ObstacleMotion": {"obstacle_vx_mps": 0.0, "obstacle_vy_mps": 0.0, "obstacle_valid": 1, "obstacle_id": 7},
    "ESC_Friction": {"friction_mu": 0.8, "friction_valid": 1},
    "OPERATOR_Arming": {"enable_request": 1},
    "SBW_Feedback": {"delta_f_actual_rad": 0.02, "sbw_status": 1},
}


class FakeClock:
    """Injected time: sleeping jumps to the deadline, `advance` simulates compute time."""

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = t_s

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, deadline_s: float) -> None:
        self.t_s = max(self.t_s, deadline_s)

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s


class Vehicle:
    """Encodes the inputs with their own alive counters; `frames(k)` are those due at tick k
    of a `period_s` loop (each message at its DBC cycle time)."""

    def __init__(self, codec: CanCodec | None = None, period_s: float = 0.01, silent: Iterable[str] = ()) -> None:
        self.codec = codec or CanCodec(node="SBW")
        self.values = copy.deepcopy(INPUT_VALUES)
        self.every = {n: max(1, round(self.codec.spec(n).cycle_time_s / period_s)) for n in MONITORED_INPUTS}
        self.silent: set[str] = set(silent)  # e.g. ESC_Friction: a car without a friction estimator

    def frame(self, name: str) -> can.Message:
        return self.codec.encode(name, self.values[name])

    def frames(self, k: int, names: Iterable[str] = MONITORED_INPUTS) -> list[can.Message]:
        return [self.frame(n) for n in names if k % self.every[n] == 0 and n not in self.silent]

    def warm_up(self) -> list[can.Message]:
        """Enough frames of every input to make each message valid (recovery frames)."""
        return [self.frame(n) for _ in range(5) for n in MONITORED_INPUTS if n not in self.silent]


class Rig:
    """A controller on python-can's in-process virtual bus, the vehicle on the other end,
    and a fake clock. `tick()` sends the vehicle's due frames, steps the controller once and
    collects what the controller sent (decoded by an independent codec)."""

    _channels = 0

    def __init__(self, models, config, *, warm: bool = True, logger=None, silent: Iterable[str] = ()) -> None:
        from controller.loop import Controller

        Rig._channels += 1
        channel = f"rig-{id(self)}-{Rig._channels}"
        self.clock = FakeClock()
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.car = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.ctl = Controller(config, models, self.bus, clock=self.clock, logger=logger)
        self.period_s = config.loop.period_s
        self.vehicle = Vehicle(period_s=self.period_s, silent=silent)
        self.reader = CanCodec()
        self.k = 0
        self.sent: list[can.Message] = []
        self._warm = warm  # sent before the first tick, with the values a test set after construction

    def collect(self) -> list[can.Message]:
        got = []
        while (m := self.car.recv(timeout=0)) is not None:
            got.append(m)
        self.sent += got
        return got

    def tick(self, extra: Iterable[can.Message] = ()):
        if self._warm:
            self._warm = False
            for m in self.vehicle.warm_up():
                self.car.send(m)
        for m in self.vehicle.frames(self.k):
            self.car.send(m)
        for m in extra:
            self.car.send(m)
        self.clock.sleep_until(self.k * self.period_s)
        out = self.ctl.step()
        self.k += 1
        self.collect()
        return out

    def run(self, n: int, extra=()):
        return [self.tick(extra) for _ in range(n)]

    def decoded(self, name: str, messages: Iterable[can.Message] | None = None) -> list[dict[str, float]]:
        spec = self.reader.spec(name)
        msgs = self.sent if messages is None else messages
        return [self.reader.decode(m).values for m in msgs if m.arbitration_id == spec.frame_id]

    def close(self) -> None:
        self.bus.shutdown()
        self.car.shutdown()
