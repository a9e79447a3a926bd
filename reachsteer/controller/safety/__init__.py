"""Safety layer between the learned parts and the bus: envelope, shaping, final gate, modes, CARS shield.

Pure numpy/python, one `SafetyLayer.update` per 10 ms tick. See docs/safety.md.
"""

from reachsteer.controller.safety.config import SafetyConfig
from reachsteer.controller.safety.faults import INFORMATIONAL, FaultFlags, fault_bits
from reachsteer.controller.safety.gate import SafetyGate
from reachsteer.controller.safety.layer import SafetyLayer, SafetyOutput, finite_or_zero
from reachsteer.controller.safety.limits import (
    Envelope,
    SteerLimits,
    SteerLimitsConfig,
    lat_accel_angle_limit_rad,
    steady_state_lat_accel_mps2,
)
from reachsteer.controller.safety.modes import Mode, ModeConfig, ModeMachine, ModeParams
from reachsteer.controller.safety.shaping import CommandShaper
from reachsteer.controller.safety.shield import CarsShield, QhBatch, ShieldConfig, ShieldParams, ShieldResult

__all__ = [
    "INFORMATIONAL",
    "CarsShield",
    "CommandShaper",
    "Envelope",
    "FaultFlags",
    "Mode",
    "ModeConfig",
    "ModeMachine",
    "ModeParams",
    "QhBatch",
    "SafetyConfig",
    "SafetyGate",
    "SafetyLayer",
    "SafetyOutput",
    "ShieldConfig",
    "ShieldParams",
    "ShieldResult",
    "SteerLimits",
    "SteerLimitsConfig",
    "fault_bits",
    "finite_or_zero",
    "lat_accel_angle_limit_rad",
    "steady_state_lat_accel_mps2",
]
