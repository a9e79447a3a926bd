"""Simulator and controller in one process, on a private virtual bus, in virtual time.

Each tick the simulator steps at t_k, then the controller (`controller.loop.Controller`,
the same class `reachsteer run` runs) ticks at t_k + `controller_lag_s` on an injected clock:
deterministic, and as fast as the two can compute. The controller can be stopped and started
again mid-run (a service restart). The fast tests, the demo and replay references use this.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable

import can

from controller.config import BusConfig
from controller.loop import Controller, TickOutput
from controller.recorder import BusRecorder
from tools.vsim.config import SimConfig
from tools.vsim.sim import SimResult, VehicleSimulator
from training.sim.driver import VhFn


class RigClock:
    """The injected clock of both sides: the rig sets the time, sleeping jumps to the deadline."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, deadline_s: float) -> None:
        self.t_s = max(self.t_s, deadline_s)


ControllerFactory = Callable[[can.BusABC, RigClock], Controller]


class InProcessRig:
    """`controller_factory(bus, clock)` builds a controller on the rig's bus (None: driver alone)."""

    def __init__(
        self,
        sim_config: SimConfig,
        controller_factory: ControllerFactory | None,
        *,
        controller_lag_s: float = 0.002,
        recorder: BusRecorder | None = None,
        vh_fn: VhFn | None = None,
    ) -> None:
        self.channel = f"reachsteer-rig-{uuid.uuid4().hex}"
        self.clock = RigClock()
        cfg = sim_config.model_copy(
            update={"bus": BusConfig(interface="virtual", channel=self.channel), "clock": "virtual"}
        )
        self.sim = VehicleSimulator(cfg, self._bus(), recorder=recorder, wall_clock=self.clock.now, vh_fn=vh_fn)
        if not 0.0 < controller_lag_s < 0.5 * self.sim.period_s:
            self.sim.close()
            self.sim.bus.shutdown()
            raise ValueError(f"controller_lag_s must lie inside the first half of a tick, got {controller_lag_s}")
        self.lag_s = controller_lag_s
        self._factory = controller_factory
        self.controller: Controller | None = None
        self.outputs: list[TickOutput] = []
        self.starts = 0
        self.controller_stats: list[dict[str, float]] = []  # one per stopped controller
        self._max_drained = 0
        if controller_factory is not None:
            self.start_controller()

    def _bus(self) -> can.BusABC:
        return can.Bus(interface="virtual", channel=self.channel)

    def start_controller(self) -> None:
        if self._factory is None:
            raise RuntimeError("the rig has no controller factory")
        if self.controller is not None:
            raise RuntimeError("the controller is running")
        self.controller = self._factory(self._bus(), self.clock)
        self.starts += 1
        self._max_drained = 0

    def stop_controller(self) -> None:
        """As SIGTERM does: a final inactive command, then the process (and its state) is gone."""
        ctl, self.controller = self.controller, None
        if ctl is not None:
            ctl.stop()
            ctl.bus.shutdown()
            self.controller_stats.append({
                "ticks": ctl.ticks, "overruns": ctl.overruns, "send_errors": ctl.send_errors,
                "frames_drained": ctl.frames_drained, "max_frames_per_tick": self._max_drained,
            })  # fmt: skip

    def tick(self) -> bool:
        """One simulator tick and one controller tick; False once the simulation has ended."""
        t_s = self.sim.now_s
        self.clock.t_s = t_s
        running = self.sim.step(t_s)
        ctl = self.controller
        if ctl is not None:
            self.clock.t_s = t_s + self.lag_s
            before = ctl.frames_drained
            self.outputs.append(ctl.step())
            self._max_drained = max(self._max_drained, ctl.frames_drained - before)
        return running

    def run(self, on_tick: Callable[[InProcessRig], None] | None = None) -> SimResult:
        """Tick to the end; `on_tick(rig)` runs before every tick (stop/start the controller there)."""
        while not (self.sim.finished or self.sim.stop_requested):
            if on_tick is not None:
                on_tick(self)
            self.tick()
        return self.sim.result()

    def close(self) -> None:
        self.stop_controller()
        self.sim.close()
        self.sim.bus.shutdown()

    def __enter__(self) -> InProcessRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
