"""The `[safety]` configuration section: envelope limits, modes and shield."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from controller.safety.limits import SteerLimitsConfig
from controller.safety.modes import ModeConfig
from controller.safety.shield import ShieldConfig


class SafetyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    limits: SteerLimitsConfig = Field(default_factory=SteerLimitsConfig)
    modes: ModeConfig = Field(default_factory=ModeConfig)
    shield: ShieldConfig = Field(default_factory=ShieldConfig)
