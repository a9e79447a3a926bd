"""Is a case avoidable by what the machine may command? The rollout oracle with its library
restricted to steering inside the safety envelope.

`training.reach.oracle.RolloutOracle` simulates a library of manoeuvres from the state at
detection in the full vehicle model. The machine commands only the front-wheel angle (eq 32:
the driver keeps the pedals) and only inside the envelope, so here the library keeps the
steering-only families (coast, steer, counter-steer) with every amplitude clipped to the
envelope's angle bound at the case's speed (lateral-acceleration and angle limit) and the
rates at or below the envelope's rate limit. A case it calls unavoidable may still be
avoidable by a cleverer steer (the library is finite) or with braking, which the machine
cannot command; such cases are reported but left out of the goals.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from controller.safety.limits import Envelope, SteerLimits
from tools.evaluate.cases import Case
from training.reach.oracle import LibraryConfig, Manoeuvre, OracleConfig, RolloutOracle
from training.reach.shapes import Ellipse

STEER_FAMILIES = ("coast", "steer", "counter")


class MachineOracle(RolloutOracle):
    """The rollout oracle with the steering-only, envelope-bounded library (module doc)."""

    def __init__(self, obstacle: Ellipse, params: Any, mu: float, limits: SteerLimits) -> None:
        rates = tuple(r for r in (0.2, 0.4, 0.6, 0.8, 1.5) if r <= limits.max_rate_radps) or (limits.max_rate_radps,)
        library = LibraryConfig(steer_rates_radps=rates, amplitude_multiples=(0.25, 0.5, 0.75, 1.0, 1.5, 2.0))
        super().__init__(obstacle, params, mu, OracleConfig(horizon_s=6.0, library=library))
        self._envelope = Envelope(limits, 0.01)

    def library(self, vx0_mps: float) -> list[Manoeuvre]:
        bound = self._envelope.angle_bound_rad(vx0_mps) or 0.0

        def clip(steer: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
            return tuple((t, float(np.clip(d, -bound, bound))) for t, d in steer)

        return [dataclasses.replace(m, steer=clip(m.steer), steer_rate_radps=min(m.steer_rate_radps,
                                    self._envelope.limits.max_rate_radps))
                for m in super().library(vx0_mps) if m.family in STEER_FAMILIES]  # fmt: skip


def avoidable_at_detection(case: Case, limits: SteerLimits) -> bool | None:
    """True/False for a static obstacle; None where the oracle does not apply (a moving lead car)."""
    if case.kind in ("lead_braking", "lead_cruising"):
        return None
    from tools.vsim.config import parse_sim_config

    params = parse_sim_config({"scenario": case.scenario()}).vehicle_params()
    oracle = MachineOracle(Ellipse(case.obstacle_a_m, case.obstacle_b_m), params, case.mu, limits)
    return bool(oracle.evaluate(case.detection_state()[None, :]).avoidable[0])
