"""Fault injection on the frames the simulated ECUs send, and the foreign-frame flood.

Per outgoing frame, in the order a real failure would act: a stuck ECU (frozen values or a
frozen frame), sensor noise on the values, encoding, counter corruption, CRC corruption, then
the transport: dropped or delayed. Every hit is counted per fault for the summary.
Randomness comes from one seeded generator: a run is reproducible.
"""

from __future__ import annotations

import heapq
from collections.abc import Mapping, Sequence

import can
import numpy as np

from controller.can import CanCodec
from controller.can.e2e import COUNTER_MODULO
from controller.config import ConfigError
from tools.vsim.config import (
    ActuatorFault,
    CounterFault,
    CrcFault,
    DelayFault,
    DropFault,
    Fault,
    FloodConfig,
    NoiseFault,
    StuckFault,
)

_CRC_FLIP = 0x5A  # any non-zero XOR makes the CRC byte wrong


def _copy(msg: can.Message) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=msg.dlc, data=bytes(msg.data))


class FaultInjector:
    """Turns (message, SI values) at a time into the frames that actually leave, and when."""

    def __init__(self, faults: Sequence[Fault], codec: CanCodec, sent_names: Sequence[str], seed: int) -> None:
        for i, f in enumerate(faults):
            if f.message not in sent_names:
                raise ConfigError("<config>", f"faults.{i}.message",
                                  f"{f.message!r} is not a frame the simulator sends ({', '.join(sent_names)})")  # fmt: skip
            if isinstance(f, ActuatorFault) and f.message != "SBW_Feedback":
                raise ConfigError("<config>", f"faults.{i}.message", "an actuator fault belongs to SBW_Feedback")
            if isinstance(f, NoiseFault):
                signals = codec.spec(f.message).signals
                for s in f.std:
                    if s not in signals or signals[s].choices or signals[s].is_integer:
                        raise ConfigError("<config>", f"faults.{i}.std.{s}",
                                          f"not a numeric signal of {f.message} ({', '.join(signals)})")  # fmt: skip
        self.faults = list(faults)
        self._codec = codec
        self._rng = np.random.default_rng(seed)
        self._last_counter: dict[str, int] = {}
        self._frozen: dict[int, tuple[Mapping[str, float], can.Message]] = {}  # stuck fault index -> first frame
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        self.hits = [0] * len(self.faults)

    def _hit(self, i: int, fault: Fault) -> bool:
        if fault.probability < 1.0 and self._rng.random() >= fault.probability:
            return False
        self.hits[i] += 1
        return True

    def _active(self, name: str, t_s: float) -> list[tuple[int, Fault]]:
        return [(i, f) for i, f in enumerate(self.faults) if f.message == name and f.active(t_s)]

    def actuator_faulted(self, t_s: float) -> bool:
        """Whether the steer-by-wire is faulted at this tick (call once per tick: counts the ticks hit)."""
        faulted = False
        for i, f in enumerate(self.faults):
            if isinstance(f, ActuatorFault) and f.active(t_s):
                self.hits[i] += 1
                faulted = True
        return faulted

    def transmit(self, name: str, values: Mapping[str, float], t_s: float) -> can.Message | None:
        """The frame to send now for `name`, or None (dropped or delayed: see `due`)."""
        active = self._active(name, t_s)
        if not active:
            return self._encode(name, values, None)
        for i, f in active:
            if isinstance(f, StuckFault):
                if i not in self._frozen:  # the values (and frame) at the onset
                    self._frozen[i] = (dict(values), self._encode(name, values, None))
                    self.hits[i] += 1
                    return _copy(self._frozen[i][1])
                self.hits[i] += 1
                if f.freeze_e2e:
                    return _copy(self._frozen[i][1])
                values = self._frozen[i][0]
        values = dict(values)
        for i, f in active:
            if isinstance(f, NoiseFault) and self._hit(i, f):
                for s, std in f.std.items():
                    values[s] = values[s] + float(self._rng.normal(0.0, std))
        counter = None
        for i, f in active:
            if isinstance(f, CounterFault) and self._hit(i, f):
                last = self._last_counter.get(name, COUNTER_MODULO - 1)
                counter = last if f.mode == "repeat" else (last + 2) % COUNTER_MODULO
        msg = self._encode(name, values, counter)
        for i, f in active:
            if isinstance(f, CrcFault) and self._hit(i, f):
                msg.data[0] ^= _CRC_FLIP
        for i, f in active:
            if isinstance(f, DropFault) and self._hit(i, f):
                return None
        for i, f in active:
            if isinstance(f, DelayFault) and self._hit(i, f):
                heapq.heappush(self._delayed, (t_s + f.delay_s, self._seq, msg))
                self._seq += 1
                return None
        return msg

    def _encode(self, name: str, values: Mapping[str, float], counter: int | None) -> can.Message:
        # Sensors saturate at their DBC range, as a real measuring range does (counted by the caller).
        msg = self._codec.encode(name, values, counter=counter, saturate=True)
        self._last_counter[name] = msg.data[1] & 0x0F
        return msg

    def due(self, t_s: float) -> list[can.Message]:
        """Delayed frames whose time has come, in order."""
        out = []
        while self._delayed and self._delayed[0][0] <= t_s + 1e-9:
            out.append(heapq.heappop(self._delayed)[2])
        return out

    def summary(self) -> list[dict[str, object]]:
        return [{**f.model_dump(mode="json"), "frames_hit": n} for f, n in zip(self.faults, self.hits)]


class Flood:
    """Frames of IDs outside the DBC at a steady rate: `frames(t_s)` returns the ones due by t_s."""

    def __init__(self, config: FloodConfig, codec: CanCodec) -> None:
        self.config = config
        dbc_ids = {s.frame_id for s in codec.messages.values()}
        self._ids = np.array([i for i in range(0x800) if i not in dbc_ids], dtype=np.int64)
        self._rng = np.random.default_rng(config.seed)
        self._t0_s: float | None = None
        self.sent = 0

    def frames(self, t_s: float, sim_t_s: float) -> list[can.Message]:
        """Catch up with the rate at time base `t_s` (wall or virtual) while the window
        (simulated time `sim_t_s`) is open."""
        if not self.config.active(sim_t_s):
            self._t0_s = None
            return []
        if self._t0_s is None:
            self._t0_s, self._base = t_s, self.sent
        n = int((t_s - self._t0_s) * self.config.rate_hz) + self._base - self.sent
        if n <= 0:
            return []
        ids = self._rng.choice(self._ids, size=n)
        dlcs = self._rng.integers(0, 9, size=n)
        payload = self._rng.integers(0, 256, size=(n, 8), dtype=np.uint8)
        self.sent += n
        return [
            can.Message(arbitration_id=int(i), is_extended_id=False, dlc=int(d), data=payload[k, :d].tobytes())
            for k, (i, d) in enumerate(zip(ids, dlcs))
        ]
