"""`reachsteer sim` configuration: one pydantic model, from TOML and/or command-line flags.

Flags override the file field by field (`apply_overrides` with dotted paths), then the whole
is validated once, so an error always names the field (`scenario.mu`, `faults.0.message`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from controller.can.monitor import MonitorConfig
from controller.config import BusConfig, ConfigError, read_toml, validate_config
from training.sim.driver import DriverParams
from training.sim.scenario import ScenarioParams
from training.sim.vehicle import VehicleParams

ClockMode = Literal["realtime", "lockstep", "virtual"]


_TICK_EPS_S = 1e-9  # tick times are k * period in floating point: windows compare with this slack


def _inside(t_s: float, start_s: float, duration_s: float | None) -> bool:
    """t_s in [start_s, start_s + duration_s)."""
    return start_s - _TICK_EPS_S <= t_s and (duration_s is None or t_s < start_s + duration_s - _TICK_EPS_S)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ActuatorConfig(_Section):
    """Steer-by-wire front axle: rate-limited first-order lag towards its target angle."""

    time_constant_s: float = Field(0.02, gt=0.0, le=1.0, description="first-order lag of the angle control loop")
    max_rate_radps: float = Field(2.0, gt=0.0, le=10.0, description="front-wheel angle rate limit of the motor")
    max_angle_rad: float = Field(0.6, gt=0.0, le=0.8, description="rack end stop (front-wheel angle)")
    init_s: float = Field(0.1, ge=0.0, le=5.0, description="INIT after power-up: follows the driver, refuses commands")


class ArmingConfig(_Section):
    """The test operator's arming switch (OPERATOR_Arming.enable_request)."""

    enabled: bool = Field(True, description="the operator arms the controller at all")
    start_s: float = Field(0.0, ge=0.0, description="arms at this simulated time")
    stop_s: float | None = Field(None, ge=0.0, description="disarms at this simulated time (None: never)")


class _FaultBase(_Section):
    message: str = Field(description="the simulated ECU frame the fault applies to (a DBC message name)")
    start_s: float = Field(ge=0.0, description="simulated time the fault starts")
    duration_s: float | None = Field(None, gt=0.0, description="how long it lasts (None: to the end)")
    probability: float = Field(1.0, gt=0.0, le=1.0, description="share of the frames in the window it hits")

    def active(self, t_s: float) -> bool:
        return _inside(t_s, self.start_s, self.duration_s)


class DropFault(_FaultBase):
    kind: Literal["drop"]


class DelayFault(_FaultBase):
    kind: Literal["delay"]
    delay_s: float = Field(gt=0.0, le=10.0, description="each hit frame leaves this much later")


class CounterFault(_FaultBase):
    kind: Literal["counter"]
    mode: Literal["repeat", "jump"] = Field("jump", description="repeat the previous counter or skip one value")


class CrcFault(_FaultBase):
    kind: Literal["crc"]


class StuckFault(_FaultBase):
    kind: Literal["stuck"]
    freeze_e2e: bool = Field(
        True,
        description="True: the whole frame repeats, counter and CRC included (a frozen ECU); "
        "False: the signal values freeze behind a live counter (invisible to E2E checks)",
    )


class NoiseFault(_FaultBase):
    kind: Literal["noise"]
    std: dict[str, float] = Field(description="standard deviation per signal, SI units")

    @field_validator("std")
    @classmethod
    def _positive(cls, v: dict[str, float]) -> dict[str, float]:
        if not v:
            raise ValueError("needs at least one signal")
        for name, s in v.items():
            if not s > 0.0:
                raise ValueError(f"{name}: standard deviation must be > 0, got {s}")
        return v


class ActuatorFault(_FaultBase):
    """The steer-by-wire itself reports FAULT and ignores commands (it follows the driver)."""

    kind: Literal["actuator"]
    message: str = "SBW_Feedback"


Fault = Annotated[
    DropFault | DelayFault | CounterFault | CrcFault | StuckFault | NoiseFault | ActuatorFault,
    Field(discriminator="kind"),
]
FAULT_KINDS: tuple[str, ...] = ("drop", "delay", "counter", "crc", "stuck", "noise", "actuator")


class FloodConfig(_Section):
    """Foreign traffic: frames with 11-bit IDs the DBC does not define, random DLC and payload."""

    rate_hz: float = Field(5000.0, gt=0.0, le=50_000.0, description="frames per second")
    start_s: float = Field(0.0, ge=0.0)
    duration_s: float | None = Field(None, gt=0.0, description="None: to the end")
    seed: int = 0

    def active(self, t_s: float) -> bool:
        return _inside(t_s, self.start_s, self.duration_s)


class RecordConfig(_Section):
    path: Path = Field(description="log file; the suffix picks the format: .blf, .asc, .log, .mf4")
    max_bytes: int = Field(0, ge=0, description="rotate at this size (0: one file; not for .mf4)")
    include_flood: bool = Field(True, description="also record the foreign flood frames")


class DriverVhConfig(_Section):
    """V_h the driver model uses (its eqs 15 and 20): the geometric proxy until trained networks exist."""

    source: Literal["proxy", "models"] = "proxy"
    models_dir: Path | None = Field(None, description="folder with manifest.json (source = models); default models/")


class SimConfig(_Section):
    bus: BusConfig = Field(default_factory=lambda: BusConfig(interface="virtual", channel="reachsteer"))
    dbc: Path | None = Field(None, description="the CAN contract; default: the installed dbc/reachsteer.dbc")
    clock: ClockMode = Field(
        "realtime",
        description="realtime: absolute deadlines of the monotonic clock; lockstep: advance when the "
        "controller's command for the tick arrived; virtual: as fast as possible (no controller, or in-process)",
    )
    lockstep_timeout_s: float = Field(
        0.02, gt=0.0, le=1.0, description="lockstep: step anyway when no command came for this long (wall time)"
    )
    clock_path: Path | None = Field(
        None, description="lockstep: publish each tick's simulated time here, after its frames, for a controller "
        "with loop.clock = simulation (controller.simclock; e.g. under /dev/shm)",
    )
    wait_for_controller_s: float = Field(
        10.0, ge=0.0, le=600.0, description="realtime/lockstep: wait this long for the controller's first frame (0: start at once)"
    )
    duration_s: float = Field(8.0, gt=0.0, le=3600.0, description="simulated time of the run")
    stop_on_collision: bool = True
    # The controller needs about 1.3 s from start to be armed and healthy: the event comes later.
    scenario: ScenarioParams = Field(default_factory=lambda: ScenarioParams(pre_event_s=2.0))
    driver: DriverParams = Field(default_factory=DriverParams)
    cai: float = Field(0.7, ge=0.0, le=1.0, description="the driver model's collision-avoidance insight (eqs 15, 20)")
    driver_vh: DriverVhConfig = Field(default_factory=DriverVhConfig)
    seed: int = Field(0, description="driver noise and fault randomness")
    vehicle: dict[str, float] = Field(default_factory=dict, description="VehicleParams overrides, by field name")
    actuator: ActuatorConfig = Field(default_factory=ActuatorConfig)
    command_monitor: MonitorConfig = Field(
        default_factory=MonitorConfig, description="the steer-by-wire's checks of REACHSTEER_Command"
    )
    arming: ArmingConfig = Field(default_factory=ArmingConfig)
    faults: list[Fault] = Field(default_factory=list)
    flood: FloodConfig | None = None
    record: RecordConfig | None = None
    summary_path: Path | None = Field(None, description="also write the JSON summary here")
    trace_path: Path | None = Field(None, description="write every tick's values here (.npz, numpy.load)")

    @field_validator("vehicle")
    @classmethod
    def _vehicle_params(cls, v: dict[str, float]) -> dict[str, float]:
        known = {f.name for f in dataclasses.fields(VehicleParams)}
        for name in v:
            if name not in known:
                raise ValueError(f"{name!r} is not a VehicleParams field")
        VehicleParams(**v)  # ValueError naming the field
        return v

    @model_validator(mode="after")
    def _arming_order(self) -> SimConfig:
        if self.arming.stop_s is not None and self.arming.stop_s <= self.arming.start_s:
            raise ValueError(f"arming.stop_s ({self.arming.stop_s}) must be after arming.start_s ({self.arming.start_s})")
        return self

    @model_validator(mode="after")
    def _clock_path_in_lockstep(self) -> SimConfig:
        if self.clock_path is not None and self.clock != "lockstep":
            raise ValueError(f"clock_path needs clock = 'lockstep' (got {self.clock!r}): the controller on the "
                             "simulation clock answers each tick, and only lockstep waits for that answer")  # fmt: skip
        return self

    def vehicle_params(self) -> VehicleParams:
        return VehicleParams(**self.vehicle)


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of `raw` with dotted-path values set ("scenario.mu": 0.8); lists index by number."""
    out = _deep_copy(raw)
    for path, value in overrides.items():
        node: Any = out
        keys = path.split(".")
        for key in keys[:-1]:
            if isinstance(node, list):
                node = node[int(key)]
            else:
                node = node.setdefault(key, {})
                if not isinstance(node, (dict, list)):
                    raise ConfigError("<flags>", path, f"{key} is not a table")
        if isinstance(node, list):
            node[int(keys[-1])] = value
        else:
            node[keys[-1]] = value
    return out


def _deep_copy(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _deep_copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_deep_copy(x) for x in v]
    return v


def parse_sim_config(raw: dict[str, Any], source: str | Path = "<config>") -> SimConfig:
    return validate_config(SimConfig, raw, source)


def load_sim_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> SimConfig:
    """The file (or the defaults) with the flag overrides applied, validated as a whole."""
    raw = read_toml(path) if path is not None else {}
    return parse_sim_config(apply_overrides(raw, overrides or {}), path or "<flags>")
