"""Safety layer between the learned parts and the bus: envelope, shaping, final gate, modes, CARS shield.

Pure numpy/python, one `SafetyLayer.update` per 10 ms tick. See docs/safety.md.
"""

from controller.safety.config import SafetyConfig
from controller.safety.faults import INFORMATIONAL, FaultFlags, fault_bits
from controller.safety.gate import SafetyGate
from controller.safety.layer import SafetyLayer, SafetyOutput, finite_or_zero
from controller.safety.limits import (
    Envelope,
    SteerLimits,
    SteerLimitsConfig,
    lat_accel_angle_limit_rad,
    steady_state_lat_accel_mps2,
)
from controller.safety.modes import Mode, ModeConfig, ModeMachine, ModeParams
from controller.safety.shaping import CommandShaper
from controller.safety.shield import CarsShield, QhBatch, ShieldConfig, ShieldParams, ShieldResult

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
