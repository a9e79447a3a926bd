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
import numpy as np
from numpy.typing import NDArray

from controller.can import CanCodec
from controller.can.codec import FRAME_LENGTH
from controller.loop import AUTHORITY, COMMAND, STATUS
from controller.safety import FaultFlags
from tools.ticks import fault_names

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


class _Pending:
    """The entries of one compared message not yet checked: a few bytes each, so the memory
    stays bounded whatever the log's length (checked every `_FLUSH_ENTRIES`)."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.seq: list[int] = []  # order of arrival over all messages (the records' order)
        self.row: list[int] = []
        self.t_s: list[float] = []
        self.logged = bytearray()  # 8 bytes an entry; zeros where the frame is not a data frame of 8 bytes
        self.frame_ok: list[bool] = []
        self.replayed = bytearray()  # 8 bytes an entry; zeros where the replay made no such frame
        self.has_replayed: list[bool] = []


# a message's block after its check: entries, which logged frames pass, their values, the replayed values (if decoded)
_Checked = tuple[_Pending, NDArray[np.bool_], dict[str, NDArray[np.float64]], dict[str, NDArray[np.float64]] | None]


class FrameDiff:
    """Collects the comparison of every tick that has logged controller frames.

    `add` keeps the payloads of a tick; they are checked in blocks (`CanCodec.decode_many`:
    the DBC and E2E checks of every logged frame, vectorised) and compared: where the compared
    signals' bits of the replayed and the logged payload are equal (the usual case) nothing
    more is needed; otherwise each signal is compared within its tolerance. `finish` checks what
    is left and returns the logged values per table row.
    """

    _FLUSH_ENTRIES = 4096

    def __init__(self, codec: CanCodec, tolerance_lsb: float = 1.0, keep: int = _KEEP_DEFAULT) -> None:
        if not tolerance_lsb >= 0.0:
            raise ValueError(f"tolerance_lsb must be >= 0, got {tolerance_lsb!r}")
        self.codec = codec
        self.tolerance_lsb = tolerance_lsb
        self._keep = keep
        self._ids = {codec.spec(name).frame_id: name for name in COMPARED}
        self._masks = {name: np.uint64(_payload_mask(codec.spec(name)._dbc, COMPARED[name])) for name in COMPARED}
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
        self._pending = {name: _Pending() for name in COMPARED}
        self._entries = 0
        self._seq = 0
        self._logged_values: list[tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]] = []

    def add(self, tick: int, t_s: float, replayed: Sequence[can.Message], logged: Sequence[can.Message]) -> None:
        """One tick's replayed frames and the log's controller frames at it (`tick`: its table row)."""
        ids = self._ids
        seen: set[str] = set()
        for msg in logged:
            name = ids.get(msg.arbitration_id)
            if name is None:
                continue
            if name in seen:
                self.duplicates += 1  # the tick grid does not match the recording; keep the first
                continue
            seen.add(name)
            p = self._pending[name]
            p.seq.append(self._seq)
            self._seq += 1
            p.row.append(tick)
            p.t_s.append(t_s)
            data = msg.data
            ok = (not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd)
                  and msg.dlc == FRAME_LENGTH and data is not None and len(data) == FRAME_LENGTH)  # fmt: skip
            p.frame_ok.append(ok)
            p.logged += data if ok else _ZEROS
            ours = next((m for m in replayed if m.arbitration_id == msg.arbitration_id), None)
            p.has_replayed.append(ours is not None)
            p.replayed += ours.data if ours is not None else _ZEROS
            self._entries += 1
        if seen:
            self.compared_ticks += 1
        if self._entries >= self._FLUSH_ENTRIES:
            self._flush()

    def finish(self) -> tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]:
        """Check what is pending; the table rows with logged controller frames, and the logged
        values per signal at those rows (NaN where the frame failed its checks or is absent)."""
        self._flush()
        blocks, self._logged_values = self._logged_values, []
        if not blocks:
            return np.zeros(0, dtype=np.int64), {sig: np.zeros(0) for sig in _SIGNALS}
        return np.concatenate([r for r, _ in blocks]), {sig: np.concatenate([v[sig] for _, v in blocks]) for sig in _SIGNALS}

    # -- the vectorised check -------------------------------------------------------------

    def _flush(self) -> None:
        if not self._entries:
            return
        # per failing (frame, signal): arrival order, signal index (-1: the frame), message, entry
        found: list[tuple[NDArray[np.int64], int, str, NDArray[np.int64]]] = []
        bad_rows: list[NDArray[np.int64]] = []
        checked: dict[str, _Checked] = {}
        for name, p in self._pending.items():
            if not p.row:
                continue
            n = len(p.row)
            rows, seq = np.asarray(p.row, dtype=np.int64), np.asarray(p.seq, dtype=np.int64)
            logged = np.frombuffer(bytes(p.logged), dtype=np.uint8).reshape(n, FRAME_LENGTH)
            values, ok = self.codec.decode_many(name, logged)
            ok &= np.asarray(p.frame_ok, dtype=bool)
            self.undecodable += int(n - np.count_nonzero(ok))
            self._compared_frames[name] += int(np.count_nonzero(ok))
            if name == STATUS:
                overrun = (values["fault_bits"].astype(np.int64) & _OVERRUN) != 0
                self.logged_overruns += int(np.count_nonzero(ok & overrun))
            has = np.asarray(p.has_replayed, dtype=bool)
            ours = np.frombuffer(bytes(p.replayed), dtype="<u8")
            mask = self._masks[name]
            check = ok & ~(has & ((logged.view("<u8")[:, 0] & mask) == (ours & mask)))
            undecodable = np.flatnonzero(~ok)
            found.append((seq[undecodable], -1, name, undecodable))
            bad_rows.append(rows[undecodable])
            mine = None
            if check.any():
                mine, _ = self.codec.decode_many(name, ours.view(np.uint8).reshape(n, FRAME_LENGTH))
                with_ours = check & has
                for j, sig in enumerate(COMPARED[name]):
                    err = np.abs(mine[sig] - values[sig])
                    if with_ours.any():
                        self._max_error[(name, sig)] = max(self._max_error[(name, sig)], float(err[with_ours].max()))
                    bad = np.flatnonzero(check & (~has | (err > self._tol[(name, sig)])))
                    self._signal_mismatches[(name, sig)] += int(bad.size)
                    found.append((seq[bad], j, name, bad))
                    bad_rows.append(rows[bad])
            checked[name] = (p, ok, values, mine)
        self.mismatched_ticks += int(np.unique(np.concatenate(bad_rows)).size) if bad_rows else 0
        # records in the order the frames came, each frame's signals in COMPARED order; built only for those kept
        room = max(self._keep - len(self.mismatches), 0)
        wanted = max(room, 1 if self.first is None else 0)
        # each array is in arrival order, so its first `wanted` hold every candidate
        order = sorted((int(q), j, name, int(k)) for seqs, j, name, ks in found for q, k in zip(seqs[:wanted], ks[:wanted]))
        for i, (_, j, name, k) in enumerate(order[:wanted]):
            p, _, values, mine = checked[name]
            if j < 0:
                rec = Mismatch(p.row[k], p.t_s[k], name, "(frame)", None, None, 0.0,
                               "the logged frame fails the DBC/E2E checks")  # fmt: skip
            else:
                sig = COMPARED[name][j]
                got = float(mine[sig][k]) if mine is not None and p.has_replayed[k] else None
                rec = self._record(p.row[k], p.t_s[k], name, sig, got, float(values[sig][k]), self._tol[(name, sig)])
            if self.first is None:
                self.first = rec
            if i < room:
                self.mismatches.append(rec)
        self._logged_values.append(_logged_block(checked))
        for p in self._pending.values():
            p.clear()
        self._entries = 0

    def _record(self, tick: int, t_s: float, name: str, sig: str, got: float | None, want: float, tol: float) -> Mismatch:
        detail = "" if got is not None else "the replay produced no such frame"
        if sig == "fault_bits" and got is not None:
            detail = f"replayed {fault_names(int(got)) or 'none'}, logged {fault_names(int(want)) or 'none'}"
            if int(want) & _OVERRUN and not int(got) & _OVERRUN:
                detail += " (the logged controller overran its deadline: a replay cannot reproduce that)"
        return Mismatch(tick, t_s, name, sig, got, want, tol, detail)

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


def _payload_mask(message: Any, signals: Sequence[str]) -> int:
    """The payload bits (little-endian integer of the 8 bytes) of Intel signals."""
    mask = 0
    for name in signals:
        s = message.get_signal_by_name(name)
        mask |= ((1 << s.length) - 1) << s.start
    return mask


_SIGNALS: tuple[str, ...] = tuple(sig for sigs in COMPARED.values() for sig in sigs)
_ZEROS = bytes(FRAME_LENGTH)


def _logged_block(checked: dict[str, _Checked]) -> tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]:
    """The block's table rows with logged frames and, per signal, the logged value at each (NaN: none)."""
    rows = np.unique(np.concatenate([np.asarray(p.row, dtype=np.int64) for p, _, _, _ in checked.values()]))
    out = {sig: np.full(rows.size, np.nan) for sig in _SIGNALS}
    for name, (p, ok, values, _) in checked.items():
        at = np.searchsorted(rows, np.asarray(p.row, dtype=np.int64)[ok])
        for sig in COMPARED[name]:
            out[sig][at] = values[sig][ok]
    return rows, out
