"""The harness's cases: one scenario, one driver, one noise seed; grids and random samples of them.

Kinds (all on the simulator's straight lane, the car starting at y = 0):
- sudden_obstacle: the paper's scenario (a): an ellipse on the path (|offset| < b) appears
  `gap_m` ahead at t = `PRE_EVENT_S`;
- lead_braking: scenario (b): a lead car (5 x 2.5 m envelope) `gap_m` ahead at the same
  speed brakes at `PRE_EVENT_S` with `lead_decel_mps2`;
- no danger: lead_cruising (the same lead car that never brakes), obstacle_passed (an obstacle
  beside the lane with 1-3 m clearance to the lane centre: the car drives past it and leaves it
  behind), obstacle_far (clearance 5-10 m). The machine must not engage in any of them.
"""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

CaseKind = Literal["sudden_obstacle", "lead_braking", "lead_cruising", "obstacle_passed", "obstacle_far"]
DANGER_KINDS: tuple[str, ...] = ("sudden_obstacle", "lead_braking")
NO_DANGER_KINDS: tuple[str, ...] = ("lead_cruising", "obstacle_passed", "obstacle_far")
# The controller needs recovery_ticks (1 s) of healthy inputs after start-up before it may act;
# 2 s of cruise before the event leave it settled in STANDBY, as in the demo.
PRE_EVENT_S = 2.0
LEAD_SIZE_M = (5.0, 2.5)  # scenario.lead_braking's envelope of two touching cars
_NEVER_S = 30.0  # a lead car whose braking starts after the run: it cruises


class Case(BaseModel):
    """One case; `factors()` are the columns the report breaks results down by."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    case_id: int = Field(ge=0)
    kind: CaseKind = "sudden_obstacle"
    obstacle_a_m: float = Field(8.0, gt=0.0, le=50.0)
    obstacle_b_m: float = Field(5.0, gt=0.0, le=20.0)
    obstacle_y_m: float = Field(0.0, ge=-20.0, le=20.0, description="lateral offset of the obstacle centre")
    gap_m: float = Field(15.0, gt=0.0, le=100.0, description="obstacle edge ahead of the CG at the event")
    v0_mps: float = Field(12.5, ge=5.0, le=25.0)
    mu: float = Field(0.85, ge=0.3, le=1.2)
    lead_decel_mps2: float = Field(6.0, gt=0.0, le=12.0)
    cai: float = Field(0.3, ge=0.0, le=1.0, description="driver's collision-avoidance insight")
    t_m_s: float = Field(0.3, ge=0.0, le=1.5)
    k_lambda: float = Field(15.0, gt=0.0, le=100.0)
    seed: int = Field(0, ge=0, description="driver noise seed, the same for both arms (common random numbers)")

    def factors(self) -> dict[str, Any]:
        return {
            "kind": self.kind, "size_m": f"{self.obstacle_a_m:g}x{self.obstacle_b_m:g}",
            "obstacle_a_m": self.obstacle_a_m, "obstacle_b_m": self.obstacle_b_m,
            "offset_m": self.obstacle_y_m, "v0_mps": self.v0_mps, "mu": self.mu, "cai": self.cai,
            "t_m_s": self.t_m_s, "k_lambda": self.k_lambda, "gap_m": self.gap_m,
        }  # fmt: skip

    @property
    def danger(self) -> bool:
        return self.kind in DANGER_KINDS

    def scenario(self) -> dict[str, Any]:
        base = {"obstacle_a_m": self.obstacle_a_m, "obstacle_b_m": self.obstacle_b_m, "obstacle_y_m": self.obstacle_y_m,
                "gap_m": self.gap_m, "v0_mps": self.v0_mps, "mu": self.mu, "pre_event_s": PRE_EVENT_S}  # fmt: skip
        if self.kind in ("lead_braking", "lead_cruising"):
            a, b = LEAD_SIZE_M
            return {**base, "kind": "lead_braking", "obstacle_a_m": a, "obstacle_b_m": b, "obstacle_y_m": 0.0,
                    "lead_decel_mps2": self.lead_decel_mps2,
                    "pre_event_s": PRE_EVENT_S if self.kind == "lead_braking" else _NEVER_S}  # fmt: skip
        return {**base, "kind": "sudden_obstacle"}

    def sim_config(self, armed: bool, duration_s: float) -> Any:
        from tools.vsim.config import parse_sim_config

        return parse_sim_config({
            "scenario": self.scenario(), "cai": self.cai, "driver": {"t_m_s": self.t_m_s, "k_lambda": self.k_lambda},
            "duration_s": duration_s, "seed": self.seed, "arming": {"enabled": armed}, "stop_on_collision": True,
        })  # fmt: skip

    def detection_state(self) -> np.ndarray:
        """Obstacle-frame state [x_rel, y_rel, yaw_rel, vx, vy, r] at the event: cruising on the lane centre."""
        return np.array([-(self.gap_m + self.obstacle_a_m), -self.obstacle_y_m, 0.0, self.v0_mps, 0.0, 0.0])


class GridSpec(BaseModel):
    """A full factorial grid of sudden-obstacle cases plus `no_danger_per_kind` cases of each no-danger kind."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sizes_m: tuple[tuple[float, float], ...] = ((8.0, 5.0), (7.0, 5.0), (5.0, 4.0))
    offsets_frac_b: tuple[float, ...] = Field((0.0, 0.3), description="obstacle offset as a fraction of b")
    v0_mps: tuple[float, ...] = (10.0, 12.5, 15.0)
    mu: tuple[float, ...] = (0.8,)
    cai: tuple[float, ...] = (0.3, 0.7, 0.9)
    t_m_s: tuple[float, ...] = (0.3, 0.75)
    k_lambda: tuple[float, ...] = (15.0,)
    seeds: tuple[int, ...] = (0,)
    gap_m: float = 15.0
    lead_braking_per_cai: int = Field(0, ge=0, description="lead-braking cases per CAI value (speed and decel cycled)")
    no_danger_per_kind: int = Field(6, ge=0)


class SampleSpec(BaseModel):
    """Random cases, each factor drawn independently and uniformly from its range."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    a_m: tuple[float, float] = (5.0, 8.0)
    b_m: tuple[float, float] = (3.5, 5.0)
    offset_frac_b: tuple[float, float] = (-0.5, 0.5)
    gap_m: tuple[float, float] = (13.0, 20.0)
    v0_mps: tuple[float, float] = (10.0, 15.0)
    mu: tuple[float, float] = (0.75, 0.9)
    cai: tuple[float, ...] = Field((0.3, 0.5, 0.7, 0.9), description="drawn from these values (the goals' levels)")
    t_m_s: tuple[float, float] = (0.3, 0.75)
    k_lambda: tuple[float, float] = (8.0, 25.0)
    lead_decel_mps2: tuple[float, float] = (3.0, 8.0)
    share_lead_braking: float = Field(0.1, ge=0.0, le=1.0)
    share_no_danger: float = Field(0.1, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _ranges_ordered(self) -> "SampleSpec":
        for name in ("a_m", "b_m", "offset_frac_b", "gap_m", "v0_mps", "mu", "t_m_s", "k_lambda", "lead_decel_mps2"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"{name}: the range ({lo}, {hi}) must be (low, high)")
        if self.share_lead_braking + self.share_no_danger > 1.0:
            raise ValueError("share_lead_braking + share_no_danger must be <= 1")
        return self


class SpecError(ValueError):
    """A case-set file that cannot be read or does not validate; the message names the file and field."""


def load_spec(path: Path | None, kind: type[GridSpec] | type[SampleSpec], n: int = 1, seed: int = 0) -> GridSpec | SampleSpec:
    """The case set of `reachsteer evaluate --spec FILE` (TOML or JSON; the fields to change, the rest
    default), checked whole before any run: every case it gives must be a valid `Case` (the first n
    of a sample with this seed are built to find out)."""
    if path is None:
        return kind()
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise SpecError(f"{path}: cannot read the case set: {e}") from e
    try:
        spec = kind.model_validate(data)
        grid_cases(spec) if isinstance(spec, GridSpec) else sample_cases(spec, n, seed)
    except ValidationError as e:
        parts = []
        for err in e.errors():
            loc = ".".join(str(x) for x in err["loc"])
            parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
        where = "; ".join(parts)
        raise SpecError(f"{path}: {kind.__name__}: {where}") from e
    return spec


def grid_cases(spec: GridSpec) -> list[Case]:
    cases: list[Case] = []
    for (a, b), frac, v0, mu, cai, tm, kl, seed in itertools.product(
        spec.sizes_m, spec.offsets_frac_b, spec.v0_mps, spec.mu, spec.cai, spec.t_m_s, spec.k_lambda, spec.seeds
    ):
        cases.append(Case(case_id=len(cases), obstacle_a_m=a, obstacle_b_m=b, obstacle_y_m=round(frac * b, 6),
                          gap_m=spec.gap_m, v0_mps=v0, mu=mu, cai=cai, t_m_s=tm, k_lambda=kl, seed=seed))  # fmt: skip
    for cai in spec.cai:
        for i in range(spec.lead_braking_per_cai):
            cases.append(Case(case_id=len(cases), kind="lead_braking", v0_mps=spec.v0_mps[i % len(spec.v0_mps)],
                              lead_decel_mps2=(4.0, 6.0, 8.0)[i % 3], gap_m=spec.gap_m, cai=cai,
                              t_m_s=spec.t_m_s[i % len(spec.t_m_s)], seed=i))  # fmt: skip
    rng = np.random.default_rng(12345)  # fixed: the no-danger cases of a grid do not change with its size
    for kind in NO_DANGER_KINDS:
        for i in range(spec.no_danger_per_kind):
            cases.append(_no_danger(len(cases), kind, rng, spec.v0_mps[i % len(spec.v0_mps)], spec.cai[i % len(spec.cai)],
                                    spec.t_m_s[i % len(spec.t_m_s)], seed=i))  # fmt: skip
    return cases


def _no_danger(case_id: int, kind: str, rng: np.random.Generator, v0: float, cai: float, t_m: float, seed: int,
               a_m: tuple[float, float] = (5.0, 8.0), b_m: tuple[float, float] = (3.5, 5.0)) -> Case:
    a, b = float(rng.uniform(*a_m)), float(rng.uniform(*b_m))
    side = float(rng.choice([-1.0, 1.0]))
    clearance = float(rng.uniform(1.0, 3.0) if kind == "obstacle_passed" else rng.uniform(5.0, 10.0))
    return Case(case_id=case_id, kind=kind, obstacle_a_m=a, obstacle_b_m=b,  # type: ignore[arg-type]
                obstacle_y_m=side * (b + clearance) if kind != "lead_cruising" else 0.0,
                gap_m=float(rng.uniform(13.0, 25.0)), v0_mps=v0, cai=cai, t_m_s=t_m, seed=seed)


def sample_cases(spec: SampleSpec, n: int, seed: int) -> list[Case]:
    rng = np.random.default_rng(seed)
    cases: list[Case] = []

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(*r))

    for i in range(n):
        draw = rng.uniform()
        cai = float(rng.choice(spec.cai))
        common = {"case_id": i, "v0_mps": u(spec.v0_mps), "mu": u(spec.mu), "cai": cai, "t_m_s": u(spec.t_m_s),
                  "k_lambda": u(spec.k_lambda), "seed": int(rng.integers(0, 2**31 - 1))}  # fmt: skip
        if draw < spec.share_no_danger:
            kind = NO_DANGER_KINDS[int(rng.integers(len(NO_DANGER_KINDS)))]
            c = _no_danger(i, kind, rng, common["v0_mps"], cai, common["t_m_s"], common["seed"], spec.a_m, spec.b_m)
            cases.append(c.model_copy(update={"mu": common["mu"], "k_lambda": common["k_lambda"]}))
        elif draw < spec.share_no_danger + spec.share_lead_braking:
            cases.append(Case(kind="lead_braking", gap_m=u(spec.gap_m), lead_decel_mps2=u(spec.lead_decel_mps2), **common))
        else:
            b = u(spec.b_m)
            cases.append(Case(kind="sudden_obstacle", obstacle_a_m=u(spec.a_m), obstacle_b_m=b,
                              obstacle_y_m=u(spec.offset_frac_b) * b, gap_m=u(spec.gap_m), **common))  # fmt: skip
    return cases
