"""The controller configuration and checked models for the offline tools (replay, demo).

The same `ControllerConfig` and `load_models` as `reachsteer run`; only the bus section is a
placeholder when no file is given, because these tools never open the controller's bus.
"""

from __future__ import annotations

from pathlib import Path

from controller.config import ConfigError, ControllerConfig, ModelsConfig, load_config, parse_config
from controller.manifest import MANIFEST_NAME, ManifestError
from controller.models import Models, load_models

# The machine action of the tools, the scenarios and deploy/controller.toml: the Q_h argmin. Chosen by
# the harness (success first, then M.N.S.A.D.): on the held-out sample (seed 11, 120 cases) it saved
# 100.0 % / 90.9 % of the avoidable CAI 0.3 / 0.7 cases against the filter's 88.9 % / 90.9 % and the
# shipped SAC policy's 66.7 % / 77.3 % (docs/shared_control.md, docs/rl.md); "policy" and "filter"
# stay one switch away.
DEFAULT_MACHINE_SOURCE: str = ModelsConfig.model_fields["action_source"].default

# Required by the schema, never opened by the offline tools.
_PLACEHOLDER_BUS = {"interface": "virtual", "channel": "reachsteer-offline"}


class SetupError(ValueError):
    """Config or models that do not check out; the message says which file and what to do."""


def default_models_dir() -> Path:
    from controller.resources import models_dir

    try:
        return models_dir()
    except FileNotFoundError as e:
        raise SetupError(
            f"no trained models: models/{MANIFEST_NAME} not found ({e}). Train and export them "
            "(see the README), or pass --models DIR"
        ) from None


def load_controller(
    config_path: str | Path | None, models_dir: str | Path | None
) -> tuple[ControllerConfig, Models]:
    """Config (the file, or the defaults) and its models (`models_dir`, else the config's, else models/).

    Without a config file (or one silent on it) the action source is the controller's default,
    DEFAULT_MACHINE_SOURCE (the one the harness chose, docs/shared_control.md and docs/rl.md),
    whether or not the manifest lists a policy; a config file's choice is kept as written.
    """
    try:
        config = load_config(config_path) if config_path is not None else parse_config({"bus": _PLACEHOLDER_BUS})
    except ConfigError as e:
        raise SetupError(str(e)) from None
    directory = Path(models_dir) if models_dir is not None else config.models.dir or default_models_dir()
    manifest_path = directory / MANIFEST_NAME
    if not manifest_path.is_file():
        raise SetupError(
            f"no trained models: {manifest_path} is missing. Train and export them (see the README), "
            "or pass --models DIR"
        )
    try:
        models = load_models(directory, require_policy=config.models.action_source == "policy")
    except ManifestError as e:
        raise SetupError(f"models refused: {e}") from None
    return config, models
