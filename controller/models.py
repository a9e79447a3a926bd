"""The three ONNX networks (V_h, Q_h, policy), checked against the manifest and run
with pre-allocated buffers so a tick allocates nothing.

Every network takes one float32 tensor [N, n_features] in the feature order its manifest
entry names (any of what the runtime supplies, `manifest.CONTRACTS`) and returns [N, 1]. Any mismatch between a file and the manifest
raises `ManifestError` naming the file and the field: the service refuses to start.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from controller.geometry import POLICY_EXTRA_FEATURES, STATE_FEATURES
from controller.manifest import (
    MANIFEST_NAME,
    ROLES,
    Manifest,
    ManifestError,
    NetworkEntry,
    Role,
    load_manifest,
    sha256_file,
)

# Optional ONNX metadata key the export writes: the JSON list of input feature names.
FEATURES_METADATA_KEY = "reachsteer.features"
_PROBE_ROWS = 3


def session_options() -> ort.SessionOptions:
    """One thread, sequential: the loop owns its core, and a thread pool would only add jitter."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return so


def _is_dynamic(dim: object) -> bool:
    return not isinstance(dim, int) or dim <= 0


class Batch:
    """Fixed-size input/output buffers bound to a session: write `x` in place, call `run()`."""

    def __init__(self, session: ort.InferenceSession, input_name: str, output_name: str, rows: int, n_features: int):
        self._session = session
        self.x: NDArray[np.float32] = np.zeros((rows, n_features), dtype=np.float32)
        self._y2 = np.zeros((rows, 1), dtype=np.float32)
        self.y: NDArray[np.float32] = self._y2[:, 0]
        self._io = session.io_binding()
        self._io.bind_cpu_input(input_name, self.x)
        self._io.bind_output(output_name, "cpu", 0, np.float32, self._y2.shape, self._y2.ctypes.data)

    def run(self) -> NDArray[np.float32]:
        self._session.run_with_iobinding(self._io)
        return self.y


class Network:
    """One checked ONNX network of a given role."""

    def __init__(self, role: Role, path: Path, entry: NetworkEntry):
        self.role = role
        self.path = path
        self.entry = entry
        self.features = tuple(f.name for f in entry.inputs)
        self.sha256 = entry.sha256
        if not path.is_file():
            raise ManifestError(path, f"{role}.file", "missing")
        digest = sha256_file(path)
        if digest != entry.sha256:
            raise ManifestError(path, f"{role}.sha256", f"manifest says {entry.sha256}, file has {digest}")
        try:
            self.session = ort.InferenceSession(str(path), session_options(), providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises several unrelated types for a bad file
            raise ManifestError(path, f"{role}.file", f"onnxruntime cannot load it: {e}") from None
        self._check_signature()
        self._probe()

    def _check_signature(self) -> None:
        role, path, n = self.role, self.path, len(self.features)
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1:
            raise ManifestError(path, f"{role}.input_name", f"the model has {len(inputs)} inputs, expected 1")
        i = inputs[0]
        if i.name != self.entry.input_name:
            raise ManifestError(path, f"{role}.input_name", f"manifest says {self.entry.input_name!r}, model has {i.name!r}")
        if i.type != "tensor(float)":
            raise ManifestError(path, f"{role}.input_name", f"input type is {i.type}, expected tensor(float)")
        if len(i.shape) != 2 or not _is_dynamic(i.shape[0]) or i.shape[1] != n:
            raise ManifestError(path, f"{role}.inputs", f"input shape is {i.shape}, expected [N, {n}] with N dynamic")
        if len(outputs) != 1:
            raise ManifestError(path, f"{role}.output.name", f"the model has {len(outputs)} outputs, expected 1")
        o = outputs[0]
        if o.name != self.entry.output.name:
            raise ManifestError(path, f"{role}.output.name", f"manifest says {self.entry.output.name!r}, model has {o.name!r}")
        if o.type != "tensor(float)":
            raise ManifestError(path, f"{role}.output.name", f"output type is {o.type}, expected tensor(float)")
        meta = self.session.get_modelmeta().custom_metadata_map
        if FEATURES_METADATA_KEY in meta:
            try:
                names = tuple(json.loads(meta[FEATURES_METADATA_KEY]))
            except (json.JSONDecodeError, TypeError):
                raise ManifestError(path, f"{role}.inputs", f"metadata {FEATURES_METADATA_KEY} is not a JSON list") from None
            if names != self.features:
                raise ManifestError(path, f"{role}.inputs", f"the model was exported for features {list(names)}, "
                                    f"the runtime feeds {list(self.features)}")

    def _probe(self) -> None:
        # Static shapes can be symbolic; one run settles what the model really returns.
        x = np.zeros((_PROBE_ROWS, len(self.features)), dtype=np.float32)
        try:
            (y,) = self.session.run(None, {self.entry.input_name: x})
        except Exception as e:
            raise ManifestError(self.path, f"{self.role}.file", f"a probe inference failed: {e}") from None
        if np.shape(y) != (_PROBE_ROWS, 1):
            raise ManifestError(self.path, f"{self.role}.output.name",
                                f"returns shape {list(np.shape(y))} for {_PROBE_ROWS} rows, expected [{_PROBE_ROWS}, 1]")

    def batch(self, rows: int) -> Batch:
        return Batch(self.session, self.entry.input_name, self.entry.output.name, rows, len(self.features))

    def evaluate(self, values: NDArray[np.floating], names: tuple[str, ...]) -> NDArray[np.float64]:
        """Offline batch inference (tools, validation; not the tick): values[..., len(names)]
        with named columns, a superset of this network's inputs -> outputs [...]."""
        missing = [f for f in self.features if f not in names]
        if missing:
            raise ValueError(f"{self.path}: the network takes {missing}, not among the given {list(names)}")
        v = np.asarray(values)
        x = np.ascontiguousarray(v.reshape(-1, len(names))[:, [names.index(f) for f in self.features]], dtype=np.float32)
        run = self.session.run
        out = [run(None, {self.entry.input_name: x[i : i + 65536]})[0][:, 0] for i in range(0, len(x), 65536)]
        return (np.concatenate(out) if out else np.zeros(0)).astype(np.float64).reshape(v.shape[:-1])


# calibration.json keys -> the AuthorityParams fields they set (`reachsteer calibrate`)
CALIBRATED_AUTHORITY = ("vh_activation", "c_caa", "alpha_caa")


def vh_seconds_before_cars(profile: list[dict[str, float]], seconds: float) -> float:
    """V_h of the calibration's approach state `seconds` before the learned CARS boundary
    (calibration.json vh_profile, linear between its points): a time on the V_h scale."""
    s = np.array([float(p["s_before_cars_boundary"]) for p in profile])
    v = np.array([float(p["vh"]) for p in profile])
    order = np.argsort(s)
    if not s[order[0]] <= seconds <= s[order[-1]]:
        raise ValueError(f"{seconds} s lies outside the calibration's profile [{s.min()}, {s.max()}] s")
    return float(np.interp(seconds, s[order], v[order]))


@dataclass(frozen=True)
class Models:
    directory: Path
    manifest: Manifest
    vh: Network
    qh: Network
    policy: Network | None
    calibration: dict[str, Any] | None = None  # models/calibration.json, derived from this V_h

    def authority(self, params: Any) -> Any:
        """`params` (AuthorityParams) with the calibrated thresholds of these networks wherever the
        configuration does not set them itself: the paper's numbers on this V_h's scale."""
        if self.calibration is None:
            return params
        t = self.calibration["thresholds"]
        update = {k: float(t[k]) for k in CALIBRATED_AUTHORITY if k not in params.model_fields_set}
        update.update(self._timed_levels(params, (("qh_driver_engage", params.engage_lead_s),
                                                  ("cai_q_ref", params.cai_lead_s))))
        return params.model_validate({**params.model_dump(), **update}) if update else params

    def filter(self, config: Any) -> Any:
        """`config` (FilterConfig) with its margin on these networks' scale: q_margin from margin_lead_s
        through the calibration's time scale, where the configuration does not set it itself."""
        update = self._timed_levels(config, (("q_margin", config.margin_lead_s),))
        return config.model_validate({**config.model_dump(), **update}) if update else config

    def _timed_levels(self, params: Any, levels: tuple[tuple[str, float], ...]) -> dict[str, float]:
        """The (field, seconds) pairs that `params` does not set itself, each as the V_h of the state that
        many seconds before the learned CARS boundary (the calibration's profile; none without one)."""
        profile = self.calibration.get("vh_profile") if self.calibration is not None else None
        if not profile:
            return {}
        return {field: vh_seconds_before_cars(profile, lead) for field, lead in levels if field not in params.model_fields_set}

    def hashes(self) -> dict[str, str]:
        return {n.role: n.sha256 for n in (self.vh, self.qh, self.policy) if n is not None}

    def obstacle_size_floor_m(self) -> tuple[float, float]:
        """The smallest semi-axes (a, b) of any obstacle V_h and Q_h were trained on, from the label
        ranges their manifest records (training.config.supervise.labels.a_m / b_m); (0, 0) where it
        records none. The loop asks the networks about an obstacle no smaller than this: the ellipse
        with its semi-axes raised to it contains the real one, so its CARS contains the real CARS and
        an escape from it is an escape from the real obstacle, where the networks below their data
        only extrapolate (docs/shared_control.md, "Small obstacles")."""
        floor = [0.0, 0.0]
        for net in (self.vh, self.qh):
            labels = net.entry.training.config.get("supervise", {}).get("labels", {})
            for i, key in enumerate(("a_m", "b_m")):
                rng = labels.get(key)
                if isinstance(rng, (list, tuple)) and rng and isinstance(rng[0], (int, float)) and math.isfinite(rng[0]):
                    floor[i] = max(floor[i], float(rng[0]))
        return floor[0], floor[1]

    def uses(self, feature: str) -> bool:
        """Whether any loaded network takes this input (the loop then needs its source)."""
        return any(feature in n.features for n in (self.vh, self.qh, self.policy) if n is not None)


def load_models(models_dir: str | Path, require_policy: bool) -> Models:
    """Load and check every network the manifest lists; the policy must be listed if required."""
    models_dir = Path(models_dir)
    manifest_path = models_dir / MANIFEST_NAME
    manifest = load_manifest(manifest_path)
    if require_policy and manifest.policy is None:
        raise ManifestError(manifest_path, "policy", "missing, but the configured action source is the policy")
    cal = manifest.calibration
    if cal is not None:  # thresholds derived from these networks: the file must be the one recorded
        cal_path = models_dir / cal.file
        if not cal_path.is_file():
            raise ManifestError(cal_path, "calibration.file", "missing")
        digest = sha256_file(cal_path)
        if digest != cal.sha256:
            raise ManifestError(cal_path, "calibration.sha256", f"manifest says {cal.sha256}, file has {digest}")
        try:
            calibration = json.loads(cal_path.read_text(encoding="utf-8"))
            thresholds = {k: float(calibration["thresholds"][k]) for k in CALIBRATED_AUTHORITY}
        except (ValueError, KeyError, TypeError) as e:
            raise ManifestError(cal_path, "calibration.file", f"not a calibration: {e!r}") from None
        if calibration.get("vh_sha256") != manifest.vh.sha256:
            raise ManifestError(cal_path, "calibration.file", "derived from another V_h: rerun `reachsteer calibrate`")
        if not all(map(math.isfinite, thresholds.values())):
            raise ManifestError(cal_path, "calibration.file", f"non-finite thresholds {thresholds}")
    else:
        calibration = None
    nets: dict[str, Network | None] = {}
    for role in ROLES:
        entry = manifest.entry(role)
        nets[role] = None if entry is None else Network(role, models_dir / entry.file, entry)
    return Models(models_dir, manifest, nets["vh"], nets["qh"], nets["policy"], calibration)  # type: ignore[arg-type]


class _Gather:
    """Copies the state features a network takes from the state vector into its columns,
    through a buffer of its own (no allocation per tick)."""

    def __init__(self, features: tuple[str, ...], source: tuple[str, ...]) -> None:
        pairs = [(j, source.index(f)) for j, f in enumerate(features) if f in source]
        self.cols = np.array([p[0] for p in pairs], dtype=np.intp)
        self.src = np.array([p[1] for p in pairs], dtype=np.intp)
        self._buf = np.zeros(len(pairs))

    def into(self, x: NDArray[np.float32], values: NDArray[np.float64]) -> None:
        np.take(values, self.src, out=self._buf)
        x[:, self.cols] = self._buf


class Inference:
    """Per-tick network calls on pre-allocated buffers: set the state once, then ask.

    The state is the runtime's vector (geometry.STATE_FEATURES order); each network gets the
    columns it names. `qh_grid` is the `QhBatch` of the safety package's shield: Q_h at the
    current state and driver torque for a batch of `grid_rows` front-wheel angles. It keeps
    the rows after the first for the current state: a second batch at the same state whose
    rows 1.. are the same angles (the action grid and then the shield's, one tick) costs one
    single-row call.
    """

    def __init__(self, models: Models, grid_rows: int) -> None:
        self._vh = models.vh.batch(1)
        self._qh_one = models.qh.batch(1)
        self._qh_grid = models.qh.batch(grid_rows)
        self._policy = models.policy.batch(1) if models.policy is not None else None
        self._vh_cols = _Gather(models.vh.features, STATE_FEATURES)
        self._qh_cols = _Gather(models.qh.features, STATE_FEATURES)
        qf = models.qh.features
        self._qh_delta = qf.index("delta_f_rad")
        self._qh_torque = qf.index("torque_nm") if "torque_nm" in qf else None
        if models.policy is not None:
            pf = models.policy.features
            self._policy_cols = _Gather(pf, STATE_FEATURES)
            self._policy_extra = _Gather(pf, POLICY_EXTRA_FEATURES)
        self._extra = np.zeros(len(POLICY_EXTRA_FEATURES))
        self.grid_rows = grid_rows
        self._kept_angles = b""  # rows 1.. of the last batch at this state, as bytes (cheapest to compare)
        self._kept_q = np.zeros(grid_rows, dtype=np.float32)

    def set_state(self, state: NDArray[np.float64], torque_nm: float) -> None:
        """state: this tick's state vector (STATE_FEATURES order); torque: the driver's."""
        self._kept_angles = b""
        self._vh_cols.into(self._vh.x, state)
        for b in (self._qh_one, self._qh_grid):
            self._qh_cols.into(b.x, state)
            if self._qh_torque is not None:
                b.x[:, self._qh_torque] = torque_nm
        if self._policy is not None:
            self._policy_cols.into(self._policy.x, state)

    def vh(self) -> float:
        return float(self._vh.run()[0])

    def qh(self, delta_f_rad: float) -> float:
        self._qh_one.x[0, self._qh_delta] = delta_f_rad
        return float(self._qh_one.run()[0])

    def qh_grid(self, delta_f_rad: NDArray[np.float64]) -> NDArray[np.float32]:
        kept = self._kept_q
        angles = delta_f_rad[1:].tobytes()
        if angles == self._kept_angles and len(delta_f_rad) == self.grid_rows:  # b"": also a 1-angle batch
            kept[0] = self.qh(float(delta_f_rad[0]))
            return kept
        self._qh_grid.x[:, self._qh_delta] = delta_f_rad
        q = self._qh_grid.run()
        kept[:] = q
        self._kept_angles = angles
        return q

    def policy(self, vh: float, caa: float, cai: float, gamma: float,
               delta_d_rad: float, torque_d_nm: float, u_m_prev_rad: float) -> float:
        """u_m of the policy (eq 31 state); the buffer's state columns hold this tick's state."""
        if self._policy is None:
            raise RuntimeError("no policy network loaded")
        extra = self._extra
        extra[:] = (vh, caa, cai, gamma, delta_d_rad, torque_d_nm, u_m_prev_rad)  # POLICY_EXTRA_FEATURES order
        self._policy_extra.into(self._policy.x, extra)
        return float(self._policy.run()[0])
