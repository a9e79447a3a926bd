"""Schema of `models/manifest.json`: which ONNX file is which network, its hash, its input
features (names, units, order) and the meaning and sign of its output.

Written by the training export and read by the runtime; the contract of each role (the
features it takes, the quantity it outputs) lives here once so both sides agree.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from controller.geometry import (
    ACTION_FEATURES,
    FEATURE_UNITS,
    POLICY_EXTRA_FEATURES,
    POLICY_FEATURES,
    QH_FEATURES,
    STATE_FEATURES,
    VH_FEATURES,
)
from controller.validation import first_error

MANIFEST_NAME = "manifest.json"
SCHEMA_VERSION = 1

Role = Literal["vh", "qh", "policy"]
ROLES: tuple[Role, ...] = ("vh", "qh", "policy")


class ManifestError(ValueError):
    """A manifest or model file that does not match the contract; names the file and the field."""

    def __init__(self, file: str | Path, field: str, problem: str) -> None:
        self.file = str(file)
        self.field = field
        self.problem = problem
        super().__init__(f"{self.file}: {field}: {problem}")


@dataclass(frozen=True)
class RoleContract:
    """What the runtime feeds a network and what it expects back.

    `features`: the inputs a network of this role is exported with today. `supplied`: every
    input the runtime can feed; a network may take any of them, in any order (it names them in
    the manifest), so an older network with fewer inputs stays loadable. `required`: inputs the
    runtime needs the network to take (Q_h is asked about steering angles)."""

    features: tuple[str, ...]
    supplied: tuple[str, ...]
    required: tuple[str, ...]
    quantity: str
    unit: str
    sign: str
    meaning: str


CONTRACTS: dict[Role, RoleContract] = {
    "vh": RoleContract(
        VH_FEATURES,
        STATE_FEATURES,
        (),
        quantity="vh",
        unit="1",
        sign="positive_unsafe",
        meaning="V_h(x) (eq 1): the largest future h under the best control; > 0 is the CARS",
    ),
    "qh": RoleContract(
        QH_FEATURES,
        STATE_FEATURES + ACTION_FEATURES,
        ("delta_f_rad",),
        quantity="qh",
        unit="1",
        sign="positive_unsafe",
        meaning="Q_h(x, u) (eq 2): V_h after applying u first; > 0 means u leads into the CARS",
    ),
    "policy": RoleContract(
        POLICY_FEATURES,
        STATE_FEATURES + POLICY_EXTRA_FEATURES,
        (),
        quantity="delta_f_rad",
        unit="rad",
        sign="left_positive",
        meaning="machine front-wheel angle u_m (eq 32), deterministic action of the policy",
    ),
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Feature(_Strict):
    name: str
    unit: str


class Output(_Strict):
    name: str = Field(description="ONNX output tensor name")
    quantity: str
    unit: str
    sign: str
    meaning: str


class Training(_Strict):
    """Provenance of one network: enough to reproduce it and to judge it."""

    config: dict[str, Any] = Field(description="the training configuration, as run")
    seed: int
    git_commit: str = Field(pattern=r"^([0-9a-f]{7,40}|unknown)$")
    validation: dict[str, float] = Field(description="validation metrics, name -> value")


class NetworkEntry(_Strict):
    file: str = Field(pattern=r"^[A-Za-z0-9_.\-]+\.onnx$", description="file name inside the models folder")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    input_name: str = Field(description="ONNX input tensor name: one float32 [N, len(inputs)] tensor")
    inputs: tuple[Feature, ...]
    output: Output
    training: Training


class CalibrationRef(_Strict):
    """The thresholds derived from these networks (`reachsteer calibrate`, docs/reachability.md)."""

    file: str = Field(pattern=r"^[A-Za-z0-9_.\-]+\.json$", description="file name inside the models folder")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Manifest(_Strict):
    schema_version: Literal[1] = SCHEMA_VERSION
    created_utc: str
    reachsteer_version: str
    vh: NetworkEntry
    qh: NetworkEntry
    policy: NetworkEntry | None = None
    calibration: CalibrationRef | None = None

    def entry(self, role: Role) -> NetworkEntry | None:
        return getattr(self, role)


def contract_problems(role: Role, entry: NetworkEntry) -> list[tuple[str, str]]:
    """(field, problem) for every way `entry` differs from the runtime contract of `role`."""
    c = CONTRACTS[role]
    problems: list[tuple[str, str]] = []
    names = tuple(f.name for f in entry.inputs)
    unknown = [n for n in names if n not in c.supplied]
    if unknown:
        problems.append((f"{role}.inputs", f"the runtime cannot supply {unknown} (it supplies {list(c.supplied)})"))
    if len(set(names)) != len(names):
        problems.append((f"{role}.inputs", f"feature names repeat: {list(names)}"))
    missing = [n for n in c.required if n not in names]
    if missing:
        problems.append((f"{role}.inputs", f"lacks the required inputs {missing}"))
    for i, f in enumerate(entry.inputs):
        want = FEATURE_UNITS.get(f.name)
        if want is not None and f.unit != want:
            problems.append((f"{role}.inputs[{i}].unit", f"{f.name} is in {want!r}, manifest says {f.unit!r}"))
    for field in ("quantity", "unit", "sign"):
        got, want = getattr(entry.output, field), getattr(c, field)
        if got != want:
            problems.append((f"{role}.output.{field}", f"expected {want!r}, manifest says {got!r}"))
    return problems


def load_manifest(path: str | Path) -> Manifest:
    """Parse and check a manifest; any problem raises ManifestError naming the file and the field."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError(path, "(file)", "missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ManifestError(path, "(file)", f"unreadable JSON: {e}") from None
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as e:
        raise ManifestError(path, *first_error(e)) from None
    for role in ROLES:
        entry = manifest.entry(role)
        if entry is not None:
            for field, problem in contract_problems(role, entry):
                raise ManifestError(path, field, problem)
    return manifest


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def network_entry(role: Role, onnx_path: str | Path, input_name: str, output_name: str, training: Training,
                  features: tuple[str, ...] | None = None) -> NetworkEntry:
    """The manifest entry for a freshly exported network: its inputs (default: the role's
    export features), the role's output contract and the file's hash."""
    c = CONTRACTS[role]
    onnx_path = Path(onnx_path)
    return NetworkEntry(
        file=onnx_path.name,
        sha256=sha256_file(onnx_path),
        input_name=input_name,
        inputs=tuple(Feature(name=n, unit=FEATURE_UNITS[n]) for n in (c.features if features is None else features)),
        output=Output(name=output_name, quantity=c.quantity, unit=c.unit, sign=c.sign, meaning=c.meaning),
        training=training,
    )


def write_manifest(manifest: Manifest, models_dir: str | Path) -> Path:
    path = Path(models_dir) / MANIFEST_NAME
    path.write_text(manifest.model_dump_json(indent=2) + "\n", encoding="utf-8")
    return path
