"""Small ONNX networks built with onnx.helper, for tests and benchmarks (no trained model is shipped).

The analytic ones let a test predict every output:
  V_h(x)    = w_vh . s + c_vh                      (s: the state features, default the 8 pose features)
  Q_h(x, u) = V_h(x) + k * (delta - w_opt . s)^2    (so min over delta is V_h, at delta* = w_opt . s)
  policy    = w_pol . p + c_pol                    (p: the 15 policy features)
"""

from __future__ import annotations

import math

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import onnx
from numpy.typing import ArrayLike
from onnx import TensorProto, helper, numpy_helper

from controller.geometry import ACTION_FEATURES, POLICY_FEATURES, POSE_FEATURES
from controller.manifest import Manifest, Training, network_entry, write_manifest
from controller.models import FEATURES_METADATA_KEY

# The analytic fixtures take the 8 pose features (the first networks' inputs): the runtime
# must keep loading such networks. `state=VH_FEATURES` builds one with today's inputs.
N_STATE = len(POSE_FEATURES)
DELTA_COL = N_STATE + ACTION_FEATURES.index("delta_f_rad")


def _model(nodes: list, inits: list, n_in: int, features: Sequence[str] | None,
           input_name: str = "x", output_name: str = "y", n_out: int = 1) -> onnx.ModelProto:
    graph = helper.make_graph(
        nodes, "fixture",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", n_in])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["N", n_out])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if features is not None:
        helper.set_model_props(model, {FEATURES_METADATA_KEY: json.dumps(list(features))})
    onnx.checker.check_model(model)
    return model


def _const(name: str, value: ArrayLike) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=np.float32), name)


def linear(weights: ArrayLike, bias: float, features: Sequence[str] | None = None,
           input_name: str = "x", output_name: str = "y") -> onnx.ModelProto:
    w = np.asarray(weights, dtype=np.float32).reshape(-1, 1)
    nodes = [helper.make_node("MatMul", [input_name, "w"], ["xw"]), helper.make_node("Add", ["xw", "c"], [output_name])]
    return _model(nodes, [_const("w", w), _const("c", [bias])], w.shape[0], features, input_name, output_name)


def vh_linear(w_vh: ArrayLike, c_vh: float, state: Sequence[str] = POSE_FEATURES) -> onnx.ModelProto:
    return linear(w_vh, c_vh, tuple(state))


def qh_quadratic(w_vh: ArrayLike, c_vh: float, w_opt: ArrayLike, k: float,
                 state: Sequence[str] = POSE_FEATURES) -> onnx.ModelProto:
    features = tuple(state) + ACTION_FEATURES
    n, n_state = len(features), len(state)
    wv = np.zeros((n, 1), np.float32)
    wv[:n_state, 0] = w_vh
    wd = np.zeros((n, 1), np.float32)  # delta - w_opt . s as one matrix product
    wd[:n_state, 0] = -np.asarray(w_opt, dtype=np.float32)
    wd[features.index("delta_f_rad"), 0] = 1.0
    nodes = [
        helper.make_node("MatMul", ["x", "wv"], ["v0"]),
        helper.make_node("Add", ["v0", "cv"], ["v"]),
        helper.make_node("MatMul", ["x", "wd"], ["d"]),
        helper.make_node("Mul", ["d", "d"], ["d2"]),
        helper.make_node("Mul", ["d2", "k"], ["kd2"]),
        helper.make_node("Add", ["v", "kd2"], ["y"]),
    ]
    inits = [_const("wv", wv), _const("cv", [c_vh]), _const("wd", wd), _const("k", [k])]
    return _model(nodes, inits, n, features)


def policy_linear(w_pol: ArrayLike, c_pol: float) -> onnx.ModelProto:
    return linear(w_pol, c_pol, POLICY_FEATURES)


def policy_nan() -> onnx.ModelProto:
    """A policy whose output is always NaN (0 * inf would be folded; Sqrt(-1) is not)."""
    n = len(POLICY_FEATURES)
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["z"]),
        helper.make_node("Sub", ["z", "one"], ["neg"]),
        helper.make_node("Sqrt", ["neg"], ["y"]),
    ]
    return _model(nodes, [_const("w", np.zeros((n, 1))), _const("one", [1.0])], n, POLICY_FEATURES)


def mlp(n_in: int, hidden: Sequence[int] = (256, 256), seed: int = 0, features: Sequence[str] | None = None) -> onnx.ModelProto:
    """A random tanh MLP of a realistic size, for timing."""
    rng = np.random.default_rng(seed)
    nodes, inits, prev, width = [], [], "x", n_in
    sizes = list(hidden) + [1]
    for i, h in enumerate(sizes):
        inits += [_const(f"W{i}", rng.normal(0.0, 1.0 / np.sqrt(width), (width, h))), _const(f"b{i}", np.zeros(h))]
        last = i == len(sizes) - 1
        out = "y" if last else f"a{i}"
        nodes.append(helper.make_node("Gemm", [prev, f"W{i}", f"b{i}"], [out if last else f"z{i}"]))
        if not last:
            nodes.append(helper.make_node("Tanh", [f"z{i}"], [out]))
        prev, width = out, h
    return _model(nodes, inits, n_in, features)


TRAINING = Training(config={"fixture": True}, seed=0, git_commit="unknown", validation={})


def write_models(directory: str | Path, vh: onnx.ModelProto, qh: onnx.ModelProto,
                 policy: onnx.ModelProto | None = None, training: Training = TRAINING) -> Path:
    """Save the networks and a manifest that matches them (each with `training` as its provenance);
    returns the folder."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    entries = {}
    for role, model in (("vh", vh), ("qh", qh), ("policy", policy)):
        if model is None:
            continue
        path = directory / f"{role}.onnx"
        onnx.save(model, path)
        meta = {p.key: p.value for p in model.metadata_props}
        features = tuple(json.loads(meta[FEATURES_METADATA_KEY])) if FEATURES_METADATA_KEY in meta else None
        entries[role] = network_entry(role, path, model.graph.input[0].name, model.graph.output[0].name, training,
                                      features)  # fmt: skip
    write_manifest(Manifest(created_utc="2026-01-01T00:00:00Z", reachsteer_version="test", **entries), directory)
    return directory


# Default analytic fixture: V_h rises as the car closes on the obstacle along x and
# nears its centre line; the best steering is away from the centre line.
W_VH = np.array([0.5, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0])  # x_rel (negative ahead of it) and speed
C_VH = -2.0
W_OPT = np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # steer towards larger |y_rel|
K_DELTA = 20.0
W_POL = np.zeros(len(POLICY_FEATURES))
W_POL[POLICY_FEATURES.index("y_rel_m")] = 0.04
C_POL = 0.0


def write_default_models(directory: str | Path, with_policy: bool = True) -> Path:
    return write_models(
        directory,
        vh_linear(W_VH, C_VH),
        qh_quadratic(W_VH, C_VH, W_OPT, K_DELTA),
        policy_linear(W_POL, C_POL) if with_policy else None,
    )


# The analytic networks live on the paper's V_h scale (its -10 trigger, c_CAA 15), not the shipped
# networks' (the defaults): tests of the loop against eqs 8-11 use these authority settings, with
# the trigger's driver-safety condition off, as in the paper.
PAPER_AUTHORITY = {"vh_activation": -10.0, "c_caa": 15.0, "alpha_caa": 0.2, "qh_driver_engage": -math.inf,
                   "cai_q_ref": 0.0}
