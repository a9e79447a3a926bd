"""The vehicle's ECUs as the DBC defines them: which frames the simulator sends, when, and
with which SI values taken from the simulated world.

Every message the controller receives and another node sends is played here; the simulator
refuses a DBC with a message it has no signal source for (`EcuSet` raises), so the contract
and the simulator cannot drift apart silently.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from controller.can import CONTROLLER_NODE, CanCodec, DbcContractError
from controller.geometry import wrap_angle


@dataclass(frozen=True, slots=True)
class World:
    """What the ECUs measure at one tick (SI units)."""

    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    delta_d_rad: float  # driver's front-wheel angle (hand-wheel / ratio)
    torque_d_nm: float  # driver's total wheel torque
    delta_actual_rad: float  # steer-by-wire measured angle
    sbw_status: int
    obstacle_visible: bool
    obstacle_x_m: float
    obstacle_y_m: float
    obstacle_yaw_rad: float
    obstacle_a_m: float
    obstacle_b_m: float
    obstacle_id: int
    armed: bool
    obstacle_vx_mps: float  # over the ground, obstacle frame (along its major axis)
    obstacle_vy_mps: float
    friction_mu: float  # the simulated road's: the ESC's estimate is taken as exact


def _obstacle_centre(w: World) -> dict[str, float]:
    if not w.obstacle_visible:
        return {"obstacle_x_m": 0.0, "obstacle_y_m": 0.0, "obstacle_valid": 0, "obstacle_id": w.obstacle_id}
    return {"obstacle_x_m": w.obstacle_x_m, "obstacle_y_m": w.obstacle_y_m, "obstacle_valid": 1, "obstacle_id": w.obstacle_id}


def _obstacle_shape(w: World) -> dict[str, float]:
    if not w.obstacle_visible:
        return {"obstacle_yaw_rad": 0.0, "obstacle_a_m": 0.0, "obstacle_b_m": 0.0, "obstacle_valid": 0,
                "obstacle_id": w.obstacle_id}  # fmt: skip
    return {
        "obstacle_yaw_rad": float(wrap_angle(w.obstacle_yaw_rad)),
        "obstacle_a_m": w.obstacle_a_m,
        "obstacle_b_m": w.obstacle_b_m,
        "obstacle_valid": 1,
        "obstacle_id": w.obstacle_id,
    }


def _obstacle_motion(w: World) -> dict[str, float]:
    if not w.obstacle_visible:
        return {"obstacle_vx_mps": 0.0, "obstacle_vy_mps": 0.0, "obstacle_valid": 0, "obstacle_id": w.obstacle_id}
    return {"obstacle_vx_mps": w.obstacle_vx_mps, "obstacle_vy_mps": w.obstacle_vy_mps, "obstacle_valid": 1,
            "obstacle_id": w.obstacle_id}  # fmt: skip


# message name -> SI payload values from the world
SIGNAL_SOURCES: Mapping[str, Callable[[World], dict[str, float]]] = {
    "SBW_Feedback": lambda w: {"delta_f_actual_rad": w.delta_actual_rad, "sbw_status": w.sbw_status},
    "INS_Pose": lambda w: {"x_m": w.x_m, "y_m": w.y_m},
    "INS_Motion": lambda w: {
        "yaw_rad": float(wrap_angle(w.yaw_rad)),
        "vx_mps": w.vx_mps,
        "vy_mps": w.vy_mps,
        "yaw_rate_radps": w.yaw_rate_radps,
    },
    "DRIVER_Input": lambda w: {"delta_d_rad": w.delta_d_rad, "torque_d_nm": w.torque_d_nm},
    "PERCEPTION_ObstacleCentre": _obstacle_centre,
    "PERCEPTION_ObstacleShape": _obstacle_shape,
    "PERCEPTION_ObstacleMotion": _obstacle_motion,
    "ESC_Friction": lambda w: {"friction_mu": w.friction_mu, "friction_valid": 1},
    "OPERATOR_Arming": lambda w: {"enable_request": int(w.armed)},
}


class EcuSet:
    """The frames the simulator sends: every DBC message that the controller receives from
    another node, each at its cycle time on a grid of `period_s` (the fastest cycle)."""

    def __init__(self, codec: CanCodec) -> None:
        names = sorted(
            name for name, spec in codec.messages.items()
            if spec.sender != CONTROLLER_NODE and CONTROLLER_NODE in spec.receivers
        )  # fmt: skip
        missing = [n for n in names if n not in SIGNAL_SOURCES]
        if missing:
            raise DbcContractError(f"the simulator has no signal source for {missing} ({codec.dbc_path.name})")
        self.names: tuple[str, ...] = tuple(names)
        self.period_s = min(codec.spec(n).cycle_time_s for n in names)
        self._every: dict[str, int] = {}
        for n in names:
            ratio = codec.spec(n).cycle_time_s / self.period_s
            if abs(ratio - round(ratio)) > 1e-9:
                raise DbcContractError(f"{n}: cycle time is not a multiple of the fastest cycle {self.period_s * 1e3:g} ms")
            self._every[n] = round(ratio)
        self._codec = codec

    def due(self, step: int) -> list[str]:
        """Messages to send at tick `step` (all of them at step 0)."""
        return [n for n in self.names if step % self._every[n] == 0]

    def values(self, name: str, world: World) -> dict[str, float]:
        return SIGNAL_SOURCES[name](world)

    def saturated(self, name: str, values: Mapping[str, float]) -> list[str]:
        """Signals outside their DBC range: the ECU sends them clipped (a sensor's measuring range)."""
        spec = self._codec.spec(name)
        return [
            s for s, v in values.items()
            if not spec.signals[s].choices and not (spec.signals[s].minimum <= v <= spec.signals[s].maximum)
            and math.isfinite(v)
        ]  # fmt: skip
