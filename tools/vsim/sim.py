"""The car on a CAN bus: vehicle model, driver model, scenario and every ECU the controller
listens to, behind one `step(now_s)`.

Tick k at t_k = k * period (10 ms, the DBC's fastest cycle):

1. drain the bus: commands go to the steer-by-wire's monitor, the controller's status and
   authority frames to the operator's monitor; every frame is recorded;
2. physics over [t_{k-1}, t_k]: the axle moves towards the target chosen at t_{k-1} and the
   vehicle integrates with the mean axle angle and the driver's torque;
3. scenario and driver at t_k: the obstacle appears (its event latch), the driver model sees
   the state and, once perceived, the obstacle, and produces u_d;
4. the axle chooses its target for the next tick: the valid active command or the driver;
5. the ECUs send what is due at t_k, through the fault injector; delayed frames that are
   due leave too, and the flood's share when no run loop paces it.

So a command computed from the frames of t_{k-1} moves the wheels from t_k on: one tick of
transport delay plus the motor's lag, as on the car.

`run()` paces the ticks: `realtime` on absolute deadlines of the monotonic clock, `lockstep`
one tick per controller command (or after `lockstep_timeout_s` without one), `virtual` as
fast as possible. In-process tests call `step()` themselves between controller ticks.
The clock is injected (`wall_clock`), and the recording's time base is the simulated time.
"""

from __future__ import annotations

import functools
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import structlog

from controller.can import CONTROLLER_NODE, CanCodec, InputMonitor, RxFault
from controller.geometry import h_ellipse
from controller.loop import AUTHORITY, STATUS
from controller.recorder import BusRecorder
from controller.simclock import SimulationClockWriter
from tools.vsim.actuator import COMMAND, ActuatorParams, SteerByWire
from tools.vsim.config import SimConfig
from tools.vsim.ecus import EcuSet, World
from tools.vsim.faults import FaultInjector, Flood
from tools.vsim.summary import RunStats, summarise
from tools.vsim.trace import Trace
from training.sim import vehicle
from training.sim.driver import DriverModel, VhFn
from training.sim.episode import OutcomeMeter
from training.sim.scenario import ScenarioBatch

log = structlog.get_logger("reachsteer.sim")

_FLOOD_SLOT_S = 0.001  # paced runs spread the flood over 1 ms slots
_TICK_GRACE_S = 0.002  # lockstep: after a command, how long to wait for the rest of its tick's frames
_TIME_TOL_S = 1e-6


def driver_vh(config: SimConfig) -> VhFn:
    if config.driver_vh.source == "models":
        from controller.models import load_models
        from controller.resources import models_dir
        from tools.replay_plots import network_vh

        return network_vh(load_models(config.driver_vh.models_dir or models_dir(), require_policy=False).vh)
    from training.sim.vh_proxy import GeometricVh

    return GeometricVh(mu=config.scenario.mu)


@dataclass(frozen=True)
class SimResult:
    summary: dict[str, Any]
    trace: Trace


class VehicleSimulator:
    """One simulated car on `bus` (created from config.bus when None; then owned and closed here)."""

    def __init__(
        self,
        config: SimConfig,
        bus: can.BusABC | None = None,
        *,
        recorder: BusRecorder | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
        vh_fn: VhFn | None = None,
    ) -> None:
        self.config = config
        self.codec = CanCodec(config.dbc, node="SBW")  # encodes every ECU's frames; the SbW's view for commands
        self.ecus = EcuSet(self.codec)
        self.period_s = self.ecus.period_s
        self.faults = FaultInjector(config.faults, self.codec, self.ecus.names, config.seed)
        self.flood = Flood(config.flood, self.codec) if config.flood is not None else None
        self.sbw = SteerByWire(ActuatorParams(**config.actuator.model_dump()), self.codec, config.command_monitor,
                               self.period_s)  # fmt: skip
        self.operator = InputMonitor(CanCodec(config.dbc, node="OPERATOR"), messages=[STATUS, AUTHORITY])
        self._command_id = self.codec.spec(COMMAND).frame_id
        self._operator_ids = {self.codec.spec(n).frame_id for n in (STATUS, AUTHORITY)}
        self._controller_ids = {s.frame_id for s in self.codec.messages.values() if s.sender == CONTROLLER_NODE}

        self.vehicle_params = config.vehicle_params()
        self.scenario = ScenarioBatch(config.scenario, 1)
        torque = self.codec.spec("DRIVER_Input").signals["torque_d_nm"]
        # The driver cannot demand more than the contract carries: the vehicle gets what the bus says.
        limits = (max(-self.vehicle_params.max_brake_torque_nm, torque.minimum),
                  min(self.vehicle_params.max_drive_torque_nm, torque.maximum))  # fmt: skip
        self._new_driver = functools.partial(DriverModel, config.driver, 1, self.period_s, vh_fn or driver_vh(config),
                                             config.seed, limits, config.scenario.mu)  # fmt: skip
        self.driver = self._new_driver()
        self._x = self.scenario.initial_state()
        self.driver.reset(self._x, self.scenario.v0_mps)
        self.meter = OutcomeMeter(self._x)
        self._perceived = np.zeros(1, dtype=bool)
        self._cai = np.array([config.cai])
        self._u_d = np.zeros(2)
        self._torque_prev_nm = 0.0
        self._obstacle_visible_always = config.scenario.kind == "lead_braking"

        self.n_steps = int(round(config.duration_s / self.period_s))
        self.trace = Trace.allocate(self.n_steps + 1, config.scenario.obstacle_a_m, config.scenario.obstacle_b_m)
        self._owns_bus = bus is None
        self.bus = bus if bus is not None else can.Bus(**config.bus.kwargs())
        # Only the controller's frames concern the ECUs; on udp_multicast this also drops the echo
        # of the simulator's own frames (that interface receives what it sends).
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._controller_ids)])
        self._owns_recorder = recorder is None and config.record is not None
        if self._owns_recorder:
            recorder = BusRecorder(config.record.path, max_bytes=config.record.max_bytes)  # type: ignore[union-attr]
        self.recorder = recorder
        self._record_flood = config.record.include_flood if config.record is not None else True
        self._clock = SimulationClockWriter(config.clock_path) if config.clock_path is not None else None
        self._wall = wall_clock

        self.flood_in_step = True  # run() takes the flood over in paced modes
        self.finished = False
        self.stop_requested = False
        self._k = 0
        self._t_last_s = 0.0
        self._wall_last_s = wall_clock()
        self._rx_last_s = 0.0
        self.counts: Counter[str] = Counter()
        self.command_faults: Counter[str] = Counter()
        self.saturated: Counter[str] = Counter()
        self.lateness_s: list[float] = []
        self._new_command = False

    # -- one tick -----------------------------------------------------------------------

    @property
    def now_s(self) -> float:
        """Simulated time of the next tick."""
        return self._k * self.period_s

    def step(self, now_s: float) -> bool:
        """Tick at simulated time `now_s` (= the next tick's time); False once the run is over."""
        if self.finished:
            raise RuntimeError("the simulation has finished")
        if abs(now_s - self.now_s) > _TIME_TOL_S:
            raise ValueError(f"step({now_s!r}): the next tick is at t = {self.now_s:.6f} s (period {self.period_s} s)")
        t0 = time.perf_counter()
        k = self._k
        self.trace.wall_s[k] = self._wall()
        self._drain()
        if k > 0:
            before = self.sbw.angle_rad
            after = self.sbw.advance()
            u = np.array([0.5 * (before + after), self._torque_prev_nm])
            self._x = vehicle.step(self._x, u, self.vehicle_params, self.period_s, mu=self.scenario.mu)

        obstacle = self.scenario.obstacle(now_s)
        newly = self.scenario.event(now_s, self._x, obstacle) & ~self._perceived & ~self.meter.done
        self._perceived |= newly
        ds = self.driver.step(self._x, obstacle, self._perceived, self._cai)
        self._u_d = ds.u_d[0]
        self._torque_prev_nm = float(self._u_d[1])
        h = h_ellipse(ds.features[:, 0], ds.features[:, 1], obstacle.a_m, obstacle.b_m)
        alive = not self.meter.done[0]
        hit = bool(self.meter.update(now_s, self._x, h, newly, self._perceived)[0])

        armed = self._armed(now_s)
        status = self.sbw.select(now_s, float(self._u_d[0]), self.faults.actuator_faulted(now_s))
        visible = bool(self._perceived[0]) or self._obstacle_visible_always
        x = self._x[0]
        world = World(
            x_m=float(x[0]), y_m=float(x[1]), yaw_rad=float(x[2]), vx_mps=float(x[3]), vy_mps=float(x[4]),
            yaw_rate_radps=float(x[5]), delta_d_rad=float(self._u_d[0]), torque_d_nm=float(self._u_d[1]),
            delta_actual_rad=self.sbw.angle_rad, sbw_status=int(status), obstacle_visible=visible,
            obstacle_x_m=float(obstacle.xy_m[0, 0]), obstacle_y_m=float(obstacle.xy_m[0, 1]),
            obstacle_yaw_rad=float(obstacle.yaw_rad[0]), obstacle_a_m=float(obstacle.a_m[0]),
            obstacle_b_m=float(obstacle.b_m[0]), obstacle_id=1, armed=armed,
            obstacle_vx_mps=float(np.broadcast_to(obstacle.vx_mps, (1,))[0]), obstacle_vy_mps=0.0,
            friction_mu=float(self.scenario.mu[0]),
        )  # fmt: skip
        self._transmit(k, now_s, world)
        if self._clock is not None:  # after the tick's frames: a controller on this clock finds them queued
            self._clock.publish(now_s)
        self._write_trace(k, now_s, ds, h[0], obstacle.xy_m[0], visible, armed)

        self._t_last_s, self._wall_last_s = now_s, self._wall()
        self.trace.step_time_s[k] = time.perf_counter() - t0
        self.trace.steps = k + 1
        self._k += 1
        if k >= self.n_steps or (hit and alive and self.config.stop_on_collision):
            self.finished = True
        return not self.finished

    def _armed(self, t_s: float) -> bool:
        a = self.config.arming
        return a.enabled and t_s >= a.start_s and (a.stop_s is None or t_s < a.stop_s)

    def _transmit(self, k: int, now_s: float, world: World) -> None:
        for name in self.ecus.due(k):
            values = self.ecus.values(name, world)
            for s in self.ecus.saturated(name, values):
                self.saturated[f"{name}.{s}"] += 1
            msg = self.faults.transmit(name, values, now_s)
            if msg is not None:
                self._send(msg, now_s, "frames_sent")
        for msg in self.faults.due(now_s):
            self._send(msg, now_s, "frames_sent")
        if self.flood is not None and self.flood_in_step:
            for msg in self.flood.frames(now_s, now_s):
                self._send(msg, now_s, "flood_sent")

    def _send(self, msg: can.Message, t_s: float, what: str) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            self.counts["send_errors"] += 1
            return
        self.counts[what] += 1
        if self.recorder is not None and (what != "flood_sent" or self._record_flood):
            self.recorder.record(msg, t_s, is_rx=False)

    def _write_trace(self, k: int, now_s: float, ds: Any, h: float, obstacle_xy: np.ndarray, visible: bool,
                     armed: bool) -> None:  # fmt: skip
        tr = self.trace
        tr.t_s[k] = now_s
        tr.x[k] = self._x[0]
        tr.u_d[k] = self._u_d
        tr.delta_actual_rad[k] = self.sbw.angle_rad
        cmd = self.sbw.command()
        if cmd is not None:
            tr.delta_cmd_rad[k], tr.gamma_cmd[k] = cmd
        tr.following[k] = self.sbw.following_command
        tr.sbw_status[k] = int(self.sbw.status)
        tr.armed[k] = armed
        if self.operator.valid(STATUS):
            st = self.operator.values(STATUS)
            tr.ctrl_mode[k], tr.ctrl_fault_bits[k] = st["mode"], st["fault_bits"]  # type: ignore[index]
            tr.ctrl_overruns[k], tr.ctrl_compute_time_s[k] = st["overrun_count"], st["compute_time_s"]  # type: ignore[index]
        if self.operator.valid(AUTHORITY):
            au = self.operator.values(AUTHORITY)
            tr.ctrl_v_h[k], tr.ctrl_caa[k], tr.ctrl_cai[k] = au["v_h"], au["caa"], au["cai"]  # type: ignore[index]
        tr.h[k] = h
        tr.vh_driver[k] = ds.vh[0]
        tr.phase[k] = ds.phase[0]
        tr.obstacle_xy_m[k] = obstacle_xy
        tr.obstacle_visible[k] = visible

    # -- receive ------------------------------------------------------------------------

    def _rx_stamp(self) -> float:
        """Simulated time of a frame received now: between the last tick and the next one."""
        if self._k == 0:
            return 0.0
        elapsed = min(max(self._wall() - self._wall_last_s, 0.0), 0.999 * self.period_s)
        self._rx_last_s = max(self._rx_last_s, self._t_last_s + elapsed)
        return self._rx_last_s

    def _recv(self, timeout_s: float) -> can.Message | None:
        """One frame, or None; a failing interface is counted, never raised (the run goes on)."""
        try:
            return self.bus.recv(timeout=timeout_s)
        except can.CanError:
            self.counts["receive_errors"] += 1
            time.sleep(min(timeout_s, self.period_s))  # as if nothing came: no busy loop on a dead interface
            return None

    def _drain(self) -> None:
        while (msg := self._recv(0.0)) is not None:
            self.handle_rx(msg, self._rx_stamp())

    def handle_rx(self, msg: can.Message, t_s: float) -> bool:
        """One received frame at simulated time t_s; True if it was a command frame."""
        self.counts["frames_received"] += 1
        if self.recorder is not None:
            self.recorder.record(msg, t_s, is_rx=True)
        if msg.arbitration_id == self._command_id and not msg.is_extended_id:
            fault = self.sbw.rx(msg, t_s)
            self.counts["commands_received"] += 1
            if fault is not None and fault is not RxFault.NONE:
                self.command_faults[fault.name] += 1
            self._new_command = True
            return True
        if msg.arbitration_id in self._operator_ids and not msg.is_extended_id:
            self.operator.rx(msg, t_s)
        return False

    # -- pacing -------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Ask run() to end after the current tick (signal handlers call this)."""
        self.stop_requested = True

    def run(self) -> SimResult:
        """Run to the end (duration, collision or request_stop) at the configured clock."""
        mode = self.config.clock
        if mode == "virtual":
            while not (self.finished or self.stop_requested):
                self.step(self.now_s)
            return self.result()
        self.flood_in_step = False
        self._warm_up()
        if self.config.wait_for_controller_s > 0.0:
            self._wait_for_controller(self.config.wait_for_controller_s)
        self._wall0_s = self._wall()
        while not (self.finished or self.stop_requested):
            now_s = self.now_s
            if mode == "realtime":
                deadline = self._wall0_s + now_s
                self._wait(deadline, until_command=False)
                self.lateness_s.append(self._wall() - deadline)
                self.step(now_s)
            else:
                self.step(now_s)
                self._new_command = False  # wait for the command that answers this tick's frames
                if not self.finished:
                    self._wait(self._wall() + self.config.lockstep_timeout_s, until_command=True)
                    if not self._new_command:
                        self.counts["lockstep_timeouts"] += 1
        return self.result()

    def _warm_up(self) -> None:
        """Run one tick's kernels once on throwaway copies before t = 0. Their first call compiles
        (numba) or initialises (onnxruntime): 0.2-0.9 s in a fresh process, which inside the paced
        run was a stall of the simulator's own making over the controller's start-up."""
        x = vehicle.step(self._x.copy(), np.zeros(2), self.vehicle_params, self.period_s, mu=self.scenario.mu)
        obstacle = self.scenario.obstacle(0.0)
        self.scenario.event(0.0, x, obstacle)
        driver = self._new_driver()
        driver.reset(x, self.scenario.v0_mps)
        for perceived in (False, True):
            ds = driver.step(x, obstacle, np.array([perceived]), self._cai)
        h_ellipse(ds.features[:, 0], ds.features[:, 1], obstacle.a_m, obstacle.b_m)
        OutcomeMeter(x).update(0.0, x, np.full(1, -1.0), np.ones(1, dtype=bool), np.ones(1, dtype=bool))

    def _wait(self, deadline_s: float, *, until_command: bool) -> None:
        """Receive (and flood) until the wall-clock deadline; with until_command, until the
        controller's tick has arrived: its command, then its status and authority frames (which
        follow the command within microseconds; at most _TICK_GRACE_S is granted for them)."""
        tick_frames: set[int] = set()
        while True:
            now = self._wall()
            if now >= deadline_s:
                return
            wake = deadline_s
            if self.flood is not None and self.config.flood is not None and self.config.flood.active(self._t_last_s):
                for msg in self.flood.frames(now - self._wall0_s, self._t_last_s):
                    self._send(msg, self._rx_stamp(), "flood_sent")
                wake = min(wake, now + _FLOOD_SLOT_S)
            msg = self._recv(max(wake - self._wall(), 0.0))
            if msg is None:
                continue
            is_command = self.handle_rx(msg, self._rx_stamp())
            if not until_command:
                continue
            if is_command:
                tick_frames = {msg.arbitration_id}
                deadline_s = min(deadline_s, self._wall() + _TICK_GRACE_S)
            elif tick_frames:
                tick_frames.add(msg.arbitration_id)
            if tick_frames == self._controller_ids:
                return

    def _wait_for_controller(self, timeout_s: float) -> bool:
        """Hold t = 0 until the controller's first frame (so the scenario's timeline starts with it)."""
        deadline = self._wall() + timeout_s
        while (left := deadline - self._wall()) > 0.0:
            msg = self._recv(left)
            if msg is not None and msg.arbitration_id in self._controller_ids and not msg.is_extended_id:
                log.info("controller_seen", frame_id=hex(msg.arbitration_id))
                return True
        log.warning("controller_not_seen", waited_s=timeout_s)
        return False

    # -- end ----------------------------------------------------------------------------

    def result(self) -> SimResult:
        trace = self.trace.filled()
        t_end = float(trace.t_s[-1]) if trace.steps else 0.0
        stats = RunStats(self.config, self.period_s, tuple(self.faults.summary()), tuple(self.lateness_s),
                         dict(self.counts), dict(self.command_faults), dict(self.saturated))
        summary = summarise(stats, trace, self.meter.outcome(t_end).summary(0))
        return SimResult(summary, trace)

    def close(self) -> None:
        if self._clock is not None:
            self._clock.close()
        if self._owns_recorder and self.recorder is not None:
            self.recorder.close()
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> VehicleSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
