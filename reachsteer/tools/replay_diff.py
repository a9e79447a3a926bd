"""Process-replay diff: the controller frames a replay produces against those in the log.

Same inputs, same outputs: per tick, every compared signal of the replayed command, status
and authority frames must equal the logged one within `tolerance_lsb` steps of its DBC
resolution (integer signals exactly). Both sides are compared as the bus carries them: the
replayed frames are encoded and decoded through the DBC like the logged ones. Timing
telemetry (compute time, overrun count) depends on the machine and is not compared.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import can

from reachsteer.controller.can import CanCodec, CanFrameError, UnknownFrameError
from reachsteer.controller.loop import AUTHORITY, COMMAND, STATUS
from reachsteer.controller.safety import FaultFlags
from reachsteer.tools.ticks import fault_names

COMPARED: dict[str, tuple[str, ...]] = {
    COMMAND: ("delta_f_cmd_rad", "cmd_active", "gamma"),
    STATUS: ("mode", "shield_active", "fault_bits"),
    AUTHORITY: ("v_h", "q_h_driver", "caa", "cai"),
}
_OVERRUN = int(FaultFlags.DEADLINE_OVERRUN)
_KEEP_DEFAULT = 20


@dataclasses.dataclass(frozen=True, slots=True)
class Mismatch:
    tick: int
    t_s: float
    message: str
    signal: str
    replayed: float | None
    logged: float | None
    tolerance: float
    detail: str = ""

    def describe(self) -> str:
        return (
            f"tick {self.tick} (t = {self.t_s:.3f} s): {self.message}.{self.signal} replayed {self.replayed!r}, "
            f"logged {self.logged!r} (tolerance {self.tolerance:g})" + (f"; {self.detail}" if self.detail else "")
        )


class FrameDiff:
    """Collects the comparison of every tick that has logged controller frames.

    Fast path: the compared signals' bits of the replayed and the logged payload are equal
    (the usual case), so nothing more needs decoding; otherwise both are decoded and each
    signal is compared within its tolerance.
    """

    def __init__(self, codec: CanCodec, tolerance_lsb: float = 1.0, keep: int = _KEEP_DEFAULT) -> None:
        if not tolerance_lsb >= 0.0:
            raise ValueError(f"tolerance_lsb must be >= 0, got {tolerance_lsb!r}")
        self.codec = codec
        self.tolerance_lsb = tolerance_lsb
        self._keep = keep
        self._ids = {codec.spec(name).frame_id: name for name in COMPARED}
        self._masks = {name: _payload_mask(codec.spec(name)._dbc, COMPARED[name]) for name in COMPARED}
        # Integer signals (flags, enumerations, bit fields) are compared exactly.
        self._tol = {
            (msg, sig): 0.0 if spec.is_integer else tolerance_lsb * spec.scale * (1.0 + 1e-9)
            for msg, sigs in COMPARED.items()
            for sig in sigs
            for spec in (codec.spec(msg).signals[sig],)
        }
        self.compared_ticks = 0
        self.mismatched_ticks = 0
        self.mismatches: list[Mismatch] = []
        self.first: Mismatch | None = None
        self.undecodable = 0
        self.duplicates = 0
        self.logged_overruns = 0
        self._compared_frames = {name: 0 for name in COMPARED}
        self._signal_mismatches = {(m, s): 0 for m, sigs in COMPARED.items() for s in sigs}
        self._max_error = {(m, s): 0.0 for m, sigs in COMPARED.items() for s in sigs}
        self.notes: list[str] = []

    def _decode(self, msg: can.Message) -> dict[str, float] | None:
        try:
            return self.codec.decode(msg).values
        except (CanFrameError, UnknownFrameError):
            return None

    def compare(self, tick: int, t_s: float, replayed: Sequence[can.Message], logged: Sequence[can.Message]) -> dict[str, float]:
        """Compare one tick; returns the logged values (signal -> value) for the tick table."""
        ids = self._ids
        mine = {ids[m.arbitration_id]: m for m in replayed if m.arbitration_id in ids}
        seen: set[str] = set()
        # Mismatch records only while they are kept (the first, and up to `keep`); after that
        # a mismatching tick only counts, so a replay with other networks stays fast.
        bad: list[Mismatch] | None = [] if self.first is None or len(self.mismatches) < self._keep else None
        n_bad = 0
        flat: dict[str, float] = {}
        for msg in logged:
            name = ids.get(msg.arbitration_id)
            if name is None:
                continue
            if name in seen:
                self.duplicates += 1  # the tick grid does not match the recording; keep the first
                continue
            seen.add(name)
            values = self._decode(msg)
            if values is None:
                self.undecodable += 1
                n_bad += 1
                if bad is not None:
                    bad.append(Mismatch(tick, t_s, name, "(frame)", None, None, 0.0, "the logged frame fails the DBC/E2E checks"))
                continue
            self._compared_frames[name] += 1
            for sig in COMPARED[name]:
                flat[sig] = float(values[sig])
            if name == STATUS and int(values["fault_bits"]) & _OVERRUN:
                self.logged_overruns += 1
            ours = mine.get(name)
            mask = self._masks[name]
            if ours is not None and _payload(ours) & mask == _payload(msg) & mask:
                continue
            n_bad += self._signal_diff(tick, t_s, name, ours, values, bad)
        if seen:
            self.compared_ticks += 1
        if n_bad:
            self.mismatched_ticks += 1
            if bad:
                if self.first is None:
                    self.first = bad[0]
                room = self._keep - len(self.mismatches)
                self.mismatches.extend(bad[: max(room, 0)])
        return flat

    def _signal_diff(self, tick: int, t_s: float, name: str, ours: can.Message | None,
                     values: dict[str, float], bad: list[Mismatch] | None) -> int:  # fmt: skip
        """Count (and, into `bad` unless None, record) the signals outside their tolerance."""
        mine = self._decode(ours) if ours is not None else None
        n = 0
        for sig in COMPARED[name]:
            want = float(values[sig])
            got = float(mine[sig]) if mine is not None else None
            tol = self._tol[(name, sig)]
            if got is not None:
                err = abs(got - want)
                self._max_error[(name, sig)] = max(self._max_error[(name, sig)], err)
                if err <= tol:
                    continue
            self._signal_mismatches[(name, sig)] += 1
            n += 1
            if bad is None:
                continue
            detail = "" if got is not None else "the replay produced no such frame"
            if sig == "fault_bits" and got is not None:
                detail = f"replayed {fault_names(int(got)) or 'none'}, logged {fault_names(int(want)) or 'none'}"
                if int(want) & _OVERRUN and not int(got) & _OVERRUN:
                    detail += " (the logged controller overran its deadline: a replay cannot reproduce that)"
            bad.append(Mismatch(tick, t_s, name, sig, got, want, tol, detail))
        return n

    @property
    def matched(self) -> bool:
        return self.compared_ticks > 0 and self.mismatched_ticks == 0

    def report(self) -> dict[str, Any]:
        notes = list(self.notes)
        if self.duplicates:
            notes.append(
                f"{self.duplicates} logged controller frames shared a tick window with another of the same kind: "
                "the tick grid does not match the recording (try --ticks commands)"
            )
        if self.logged_overruns:
            notes.append(f"the logged controller reported DEADLINE_OVERRUN on {self.logged_overruns} ticks")
        per_signal = {
            f"{m}.{s}": {"compared": self._compared_frames[m], "mismatches": self._signal_mismatches[(m, s)],
                         "max_abs_error": self._max_error[(m, s)]}  # fmt: skip
            for m, sigs in COMPARED.items()
            for s in sigs
        }
        return {
            "matched": self.matched,
            "tolerance_lsb": self.tolerance_lsb,
            "compared_ticks": self.compared_ticks,
            "mismatched_ticks": self.mismatched_ticks,
            "first_mismatch": None if self.first is None else {**dataclasses.asdict(self.first), "text": self.first.describe()},
            "mismatches": [dataclasses.asdict(m) for m in self.mismatches],
            "per_signal": per_signal,
            "undecodable_frames": self.undecodable,
            "duplicate_frames": self.duplicates,
            "notes": notes,
        }


def _payload(msg: can.Message) -> int:
    return int.from_bytes(msg.data, "little")


def _payload_mask(message: Any, signals: Sequence[str]) -> int:
    """The payload bits (little-endian integer of the 8 bytes) of Intel signals."""
    mask = 0
    for name in signals:
        s = message.get_signal_by_name(name)
        mask |= ((1 << s.length) - 1) << s.start
    return mask
