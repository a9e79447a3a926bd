"""The service configuration: one TOML file, validated by pydantic; every error names its field.

`[bus]` is handed to `can.Bus(**bus)` unchanged, so any python-can interface works
(socketcan on the car; virtual or udp_multicast on a bench). See deploy/controller.toml.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from controller.authority import AuthorityParams
from controller.can.monitor import MonitorConfig
from controller.filter import FilterConfig
from controller.geometry import NOMINAL_FRICTION_MU
from controller.rt import RealtimeConfig
from controller.safety.config import SafetyConfig
from controller.threat import HeldPathConfig
from controller.validation import first_error


class ConfigError(ValueError):
    def __init__(self, file: str | Path, field: str, problem: str) -> None:
        self.file, self.field, self.problem = str(file), field, problem
        super().__init__(f"{file}: {field}: {problem}")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BusConfig(BaseModel):
    """Keyword arguments of can.Bus; `interface` is required so nothing comes from ~/.canrc."""

    model_config = ConfigDict(extra="allow", frozen=True)

    interface: str = Field(min_length=1)
    channel: str | int | None = None
    can_filters: list[dict[str, Any]] | None = None

    @field_validator("can_filters")
    @classmethod
    def _filters_only_in_the_kernel(cls, v: list[dict[str, Any]] | None, info: Any) -> list[dict[str, Any]] | None:
        # python-can filters in software on every interface but socketcan, and its recv(timeout=0)
        # then returns None on the first filtered frame although more are queued: the drain would
        # stop early every tick and inputs would pile up. The loop ignores foreign IDs itself.
        if v and info.data.get("interface") != "socketcan":
            raise ValueError(
                f"kernel filters need interface 'socketcan' (got {info.data.get('interface')!r}); "
                "software filtering stalls the per-tick drain, leave can_filters out"
            )
        return v

    def kwargs(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class LoopConfig(_Section):
    period_s: float = Field(0.01, gt=0.0, le=0.1, description="tick period = deadline of each command (10 ms in the paper)")
    max_frames_per_tick: int = Field(
        512, ge=16, description="drain at most this many frames per tick, so a flooded bus cannot starve the loop"
    )
    own_echo: bool = Field(
        False,
        description="the interface delivers our own frames back (udp_multicast does): an exact copy of the "
        "last frame sent under one of our IDs is taken as that echo, anything else under our IDs stays a conflict",
    )
    clock: Literal["monotonic", "simulation"] = Field(
        "monotonic",
        description="the loop's time: CLOCK_MONOTONIC (the car), or the vehicle simulator's published time "
        "(controller.simclock: lock-step against tools/vsim, so a host freeze pauses both sides; simulation "
        "buses only)",
    )
    simulation_clock_path: Path | None = Field(
        None, description="clock = simulation: the file the simulator publishes its time in (its clock_path)"
    )

    @model_validator(mode="after")
    def _clock_source(self) -> LoopConfig:
        if self.clock == "simulation" and self.simulation_clock_path is None:
            raise ValueError("clock 'simulation' needs simulation_clock_path (the simulator's clock_path)")
        return self


class ModelsConfig(_Section):
    dir: Path | None = Field(None, description="folder with manifest.json; default: the installed models/")
    action_source: Literal["policy", "reachability", "filter"] = Field(
        # the argmin: it saved the most cars of the three on the held-out harness cases (docs/shared_control.md,
        # docs/rl.md); the shipped policy is one switch away
        "reachability",
        description="machine action u_m: the RL policy, the argmin of Q_h over the steering grid "
        "(needs no policy; also the fallback when the policy's output is not finite), or the "
        "least-restrictive reachability filter (controller.filter: the safe angle nearest the driver's)",
    )
    nominal_friction_mu: float = Field(
        NOMINAL_FRICTION_MU, gt=0.0, le=1.5,
        description="friction input of the networks while no estimator sends one (ESC_Friction absent or "
        "friction_valid = 0); 0.85, the middle of the data's 0.7-0.95 and the scenarios' default",
    )


class LoggingConfig(_Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    rate_limit_s: float = Field(1.0, ge=0.0, description="at most one record per kind of fault/event per interval")


class RecordConfig(_Section):
    """Optional bus recording (controller.recorder): every frame drained and sent."""

    path: Path = Field(description="log file; the suffix picks the format: .blf, .asc, .log, .mf4")
    max_bytes: int = Field(0, ge=0, description="rotate at this size (0: one file; not for .mf4)")

    @model_validator(mode="after")
    def _writable_format(self) -> RecordConfig:
        from controller.recorder import check_record_path

        check_record_path(self.path, self.max_bytes)  # RecorderError is a ValueError: names the field
        return self


class ControllerConfig(_Section):
    bus: BusConfig
    dbc: Path | None = Field(None, description="the CAN contract; default: the installed dbc/reachsteer.dbc")
    loop: LoopConfig = LoopConfig()
    models: ModelsConfig = ModelsConfig()
    authority: AuthorityParams = AuthorityParams()
    monitor: MonitorConfig = MonitorConfig()
    safety: SafetyConfig = SafetyConfig()
    filter: FilterConfig = FilterConfig()
    held_path: HeldPathConfig = HeldPathConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    logging: LoggingConfig = LoggingConfig()
    record: RecordConfig | None = None

    @field_validator("bus", mode="before")
    @classmethod
    def _bus_is_a_table(cls, v: Any) -> Any:
        if not isinstance(v, dict):
            raise ValueError("must be a table of can.Bus keyword arguments")
        return v

    @field_validator("loop")
    @classmethod
    def _simulation_clock_only_on_a_simulated_bus(cls, v: LoopConfig, info: Any) -> LoopConfig:
        bus = info.data.get("bus")
        if v.clock == "simulation" and bus is not None and not _simulated_bus(bus):
            raise ValueError(f"clock 'simulation' runs only on a simulated bus (virtual, udp_multicast, vcan*), "
                             f"not on {bus.interface} {bus.channel!r}")  # fmt: skip
        return v


def _simulated_bus(bus: BusConfig) -> bool:
    if bus.interface == "socketcan":
        return str(bus.channel).startswith("vcan")
    return bus.interface in ("virtual", "udp_multicast")


_Model = TypeVar("_Model", bound=BaseModel)


def validate_config(model: type[_Model], raw: dict[str, Any], source: str | Path = "<config>") -> _Model:
    """`model` validated from `raw`; the first error becomes a ConfigError naming its dotted field."""
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(source, *first_error(e)) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "(file)", "missing") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(path, "(file)", f"not valid TOML: {e}") from None


def parse_config(raw: dict[str, Any], source: str | Path = "<config>") -> ControllerConfig:
    return validate_config(ControllerConfig, raw, source)


def load_config(path: str | Path) -> ControllerConfig:
    return parse_config(read_toml(path), path)
