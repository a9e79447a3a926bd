"""What the simulator saw and did at every tick, as preallocated arrays."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from training.sim.episode import Trajectory

F64 = NDArray[np.float64]


@dataclasses.dataclass
class Trace:
    """Per tick k (time t_s[k]); `steps` ticks are filled. NaN / -1 where nothing was known."""

    t_s: F64
    x: F64  # (T, 6) vehicle state
    u_d: F64  # (T, 2) driver's [delta_f_rad, torque_nm]
    delta_actual_rad: F64  # steer-by-wire measured angle
    delta_cmd_rad: F64  # last accepted command angle (NaN: none yet)
    gamma_cmd: F64  # gamma of that command
    following: NDArray[np.bool_]  # the steer-by-wire followed the command
    sbw_status: NDArray[np.int8]
    armed: NDArray[np.bool_]
    ctrl_mode: NDArray[np.int8]  # REACHSTEER_Status.mode while the status is valid, else -1
    ctrl_fault_bits: NDArray[np.int32]  # -1 while the status is not valid
    ctrl_overruns: NDArray[np.int32]
    ctrl_compute_time_s: F64
    ctrl_v_h: F64  # REACHSTEER_Authority (NaN while not valid)
    ctrl_caa: F64
    ctrl_cai: F64
    h: F64  # constraint function at the CG (>= 0: collision)
    vh_driver: F64  # V_h the driver model used (NaN before it perceived the obstacle)
    phase: NDArray[np.int8]  # driver phase
    obstacle_xy_m: F64  # (T, 2)
    obstacle_visible: NDArray[np.bool_]
    step_time_s: F64  # the simulator's own compute time per tick
    wall_s: F64  # the wall clock (the simulator's, CLOCK_MONOTONIC by default) when the tick began
    obstacle_a_m: float
    obstacle_b_m: float
    steps: int = 0

    @classmethod
    def allocate(cls, n: int, obstacle_a_m: float, obstacle_b_m: float) -> Trace:
        def f(*shape: int) -> F64:
            return np.full((n, *shape), np.nan)

        def i(dtype: type) -> NDArray:
            return np.full(n, -1, dtype=dtype)

        def b() -> NDArray[np.bool_]:
            return np.zeros(n, dtype=bool)

        return cls(
            t_s=f(), x=f(6), u_d=f(2), delta_actual_rad=f(), delta_cmd_rad=f(), gamma_cmd=f(), following=b(),
            sbw_status=i(np.int8), armed=b(), ctrl_mode=i(np.int8), ctrl_fault_bits=i(np.int32),
            ctrl_overruns=i(np.int32), ctrl_compute_time_s=f(), ctrl_v_h=f(), ctrl_caa=f(), ctrl_cai=f(), h=f(),
            vh_driver=f(), phase=i(np.int8), obstacle_xy_m=f(2), obstacle_visible=b(), step_time_s=f(), wall_s=f(),
            obstacle_a_m=obstacle_a_m, obstacle_b_m=obstacle_b_m,
        )  # fmt: skip

    def filled(self) -> Trace:
        """A copy holding only the filled ticks."""
        n = self.steps
        parts = {
            f.name: (v[:n].copy() if isinstance(v, np.ndarray) else v)
            for f in dataclasses.fields(self) for v in [getattr(self, f.name)]
        }  # fmt: skip
        return Trace(**parts)

    def save(self, path: str | Path) -> Path:
        """The filled ticks as a .npz of the array fields (plus the obstacle semi-axes)."""
        t = self.filled()
        arrays = {f.name: np.asarray(getattr(t, f.name)) for f in dataclasses.fields(t) if f.name != "steps"}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:  # a file object: numpy would otherwise append .npz to another suffix
            np.savez_compressed(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        with np.load(path) as z:
            parts = {k: z[k] for k in z.files}
        parts["obstacle_a_m"], parts["obstacle_b_m"] = float(parts["obstacle_a_m"]), float(parts["obstacle_b_m"])
        return cls(**parts, steps=len(parts["t_s"]))

    def trajectory(self) -> Trajectory:
        """The run as a one-episode `episode.Trajectory` (what the episode plots draw): u_m is
        the controller's command while the steer-by-wire followed it, u_f what the wheels did."""
        n = self.steps
        following = self.following[:n]
        u_f = np.stack([self.delta_actual_rad[:n], self.u_d[:n, 1]], axis=-1)
        return Trajectory(
            t_s=self.t_s[:n].copy(),
            x=self.x[None, :n].copy(),
            u_d=self.u_d[None, :n].copy(),
            u_m=np.where(following, self.delta_cmd_rad[:n], np.nan)[None],
            u_f=u_f[None],
            gamma=np.where(following, self.gamma_cmd[:n], 0.0)[None],
            h=self.h[None, :n].copy(),
            vh=self.vh_driver[None, :n].copy(),
            phase=self.phase[None, :n].copy(),
            obstacle_xy_m=self.obstacle_xy_m[None, :n].copy(),
            obstacle_a_m=np.array([self.obstacle_a_m]),
            obstacle_b_m=np.array([self.obstacle_b_m]),
        )
