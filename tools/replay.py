"""Log replay: run the controller logic offline on a recorded bus, on the log's own timestamps.

Any python-can log format is read (`can.LogReader`: .blf, .asc, .log, .csv, .trc, .db, .mf4
with asammdf, and their .gz where python-can allows). Every frame that is not one of the
controller's own IDs is an input; the controller's own frames, where the log has them, are
the reference its outputs are compared with (`replay_diff`).

Ticks. The controller's `update` is called at the tick times with the frames received since
the previous tick, exactly as its loop drains the bus (each frame is received at the tick's
time, not its own), so the result is deterministic and needs no bus and no clock:

- `commands`: the ticks are the logged REACHSTEER_Command frames. The controller's own
  recording stamps a tick's drained inputs and its command with the tick time, and the
  simulator stamps a command after the inputs it answers, so this partition is exact. The
  replayed controller starts at the first command (inputs older than one period before it
  are dropped: the controller was not listening yet) and is restarted where the logged one
  was (its alive counter starts again at 0); a command without a status frame right before a
  restart or the end of the log is the final inactive command of a stopping controller.
- `grid`: ticks every period from the first frame (plus an offset), for logs without the
  controller. Logged controller frames are matched to the tick window [t_k, t_k+1) they fall in.
- `auto`: `commands` when the log holds command frames within its first `scan_s`, else `grid`.

Nothing is sent anywhere unless a `transmit` bus is given: the replay itself never creates one.
"""

from __future__ import annotations

import gc
import json
import math
import time
from bisect import bisect_right
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from operator import itemgetter
from typing import Any, Literal

import can

from controller.can import CanCodec, CanFrameError
from controller.config import ControllerConfig
from controller.loop import COMMAND, STATUS, Controller, TickOutput
from controller.models import Models
from controller.rt import collect_young
from tools.replay_diff import FrameDiff
from tools.ticks import TickTable, decisions

TickSource = Literal["auto", "grid", "commands"]
TICK_SOURCES: tuple[str, ...] = ("auto", "grid", "commands")
# Frames within this of a tick belong to it. Log formats keep 1 us or better; the simulator
# stamps a command 10 us before its next tick, so this must stay well below 10 us.
TIME_TOLERANCE_S = 5e-6
_COUNTER_MODULO = 16
_TIME = itemgetter(0)
_READ_AHEAD = 4096  # frames


def _read_ahead(messages: Iterable[can.Message], n: int) -> Iterator[can.Message]:
    it = iter(messages)
    while block := list(islice(it, n)):
        yield from block


class ReplayError(ValueError):
    """A log that cannot be replayed (missing, unknown format, unreadable); names the file."""


def read_log(path: str | Path) -> Iterator[can.Message]:
    """Every frame of a python-can log, in file order; ReplayError on any problem with the file."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such log file")
    try:
        reader = can.LogReader(path)
    except ImportError as e:
        raise ReplayError(f"{path}: this format needs a package that is not installed ({e})") from None
    except ValueError as e:
        if "log format" in str(e):  # an unknown suffix
            raise ReplayError(f"{path}: {e}") from None
        raise ReplayError(f"{path}: cannot read the log: {e!r}") from None
    except Exception as e:  # the readers raise many unrelated types on a corrupt file
        raise ReplayError(f"{path}: cannot read the log: {e!r}") from None
    try:
        with reader:
            yield from reader
    except Exception as e:
        raise ReplayError(f"{path}: cannot read the log: {e!r}") from None


def _is_controller_frame(msg: can.Message, tx_ids: frozenset[int]) -> bool:
    return msg.arbitration_id in tx_ids and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame)


def log_has_commands(messages: Iterable[can.Message], codec: CanCodec, scan_s: float = 10.0) -> bool:
    """Whether a REACHSTEER_Command frame appears within the first `scan_s` of the log."""
    command_id = codec.spec(COMMAND).frame_id
    t0 = None
    for msg in messages:
        t0 = msg.timestamp if t0 is None else t0
        if msg.timestamp - t0 > scan_s:
            return False
        if msg.arbitration_id == command_id and _is_controller_frame(msg, codec.tx_ids):
            return True
    return False


class EventCollector:
    """The controller's structlog records (mode changes, faults), stamped with the replay time."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.records: list[dict[str, Any]] = []

    def __getattr__(self, level: str) -> Callable[..., None]:
        def log(event: str, **fields: Any) -> None:
            self.records.append({"t_s": self.t_s, "level": level, "event": event, **fields})

        return log


ControllerFactory = Callable[[EventCollector], Controller]


@dataclass
class ReplayResult:
    table: TickTable
    summary: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def diff(self) -> dict[str, Any] | None:
        return self.summary["diff"]

    def write(self, out_dir: str | Path) -> dict[str, Path]:
        """ticks.csv, summary.json and events.jsonl into out_dir."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"ticks": self.table.write_csv(out / "ticks.csv"), "summary": out / "summary.json",
                 "events": out / "events.jsonl"}  # fmt: skip
        paths["summary"].write_text(json.dumps(self.summary, indent=2, default=str) + "\n", encoding="utf-8")
        with paths["events"].open("w", encoding="utf-8") as f:
            for record in self.events:
                f.write(json.dumps(record, default=str) + "\n")
        return paths


class LogReplay:
    """One pass over a log's frames. `make_controller(events)` builds a fresh controller (no bus)
    whose logger is `events`; it is called again at every restart found in the log."""

    def __init__(
        self,
        make_controller: ControllerFactory,
        *,
        ticks: Literal["grid", "commands"],
        tick_offset_s: float = 0.0,
        tolerance_lsb: float = 1.0,
        transmit: can.BusABC | None = None,
        pace: Callable[[float], None] | None = None,
        on_tick: Callable[[int], None] | None = None,
        reader: CanCodec | None = None,
    ) -> None:
        if ticks not in ("grid", "commands"):
            raise ValueError(f"ticks must be 'grid' or 'commands' (resolve 'auto' first), got {ticks!r}")
        if not (math.isfinite(tick_offset_s) and tick_offset_s >= 0.0):
            raise ValueError(f"tick_offset_s must be >= 0, got {tick_offset_s!r}")
        self._make = make_controller
        self.events = EventCollector()
        self.ctl = make_controller(self.events)
        self.ticks = ticks
        self.period_s = self.ctl.period_s
        self.tick_offset_s = tick_offset_s
        # decodes logged frames (never encodes); the controller's codec sends
        self.reader = reader if reader is not None else CanCodec(self.ctl.codec.dbc_path)
        self._tx_ids = self.ctl.codec.tx_ids
        self._command_id = self.reader.spec(COMMAND).frame_id
        self._status_id = self.reader.spec(STATUS).frame_id
        self.diff = FrameDiff(self.reader, tolerance_lsb)
        self.table = TickTable()
        self.transmit = transmit
        self.pace = pace
        self.on_tick = on_tick
        self.counts: Counter[str] = Counter()
        # (t, frame) not yet received, sorted by t, equal t in file order (logs are nearly sorted)
        self._pending: list[tuple[float, can.Message]] = []
        self._last_tick_s = -math.inf
        self._window: tuple[int, float, list[can.Message], list[can.Message]] | None = None  # grid: open tick window
        self._k = 0  # grid: the next tick
        self.t0_abs_s: float | None = None
        self.t_last_s = 0.0

    # -- one tick -------------------------------------------------------------------------

    def _tick(self, t_s: float) -> tuple[TickOutput, list[can.Message]]:
        ctl, pending = self.ctl, self._pending
        n = self._due(t_s + TIME_TOLERANCE_S)
        receive = ctl.receive
        for _, msg in pending[:n]:
            receive(msg, t_s)
        del pending[:n]
        self.events.t_s = t_s
        out = ctl.update(t_s)
        ctl.events.flush()
        self.table.add(ctl, out, n)
        self._last_tick_s = t_s
        frames = ctl.frames(out)
        if self.transmit is not None:
            if self.pace is not None:
                self.pace(t_s)
            for msg in frames:  # the controller's own IDs only, by construction
                try:
                    self.transmit.send(msg)
                except can.CanError:
                    self.counts["transmit_errors"] += 1
        collect_young()
        if self.on_tick is not None:
            self.on_tick(len(self.table))
        return out, frames

    def _compare(self, row: int, t_s: float, replayed: list[can.Message], logged: list[can.Message]) -> None:
        if logged:
            self.diff.add(row, t_s, replayed, logged)

    def _push(self, t_s: float, msg: can.Message) -> None:
        if t_s < self._last_tick_s - TIME_TOLERANCE_S:
            self.counts["late_frames"] += 1  # after its tick in the file: received at the next one
        pending = self._pending
        if not pending or t_s >= pending[-1][0]:
            pending.append((t_s, msg))
        else:  # out of file order: after the frames with the same time, as they came first
            pending.insert(bisect_right(pending, t_s, key=_TIME), (t_s, msg))

    def _due(self, t_s: float) -> int:
        """How many pending frames are stamped at or before t_s (they lead the list)."""
        pending = self._pending
        if not pending or pending[0][0] > t_s:
            return 0
        if pending[-1][0] <= t_s:
            return len(pending)
        return bisect_right(pending, t_s, key=_TIME)

    def _drop_before(self, t_s: float, what: str) -> None:
        pending = self._pending
        n = 0
        while n < len(pending) and pending[n][0] < t_s - TIME_TOLERANCE_S:
            n += 1
        if n:
            del pending[:n]
            self.counts[what] += n

    def _restart(self, t_s: float) -> None:
        """The logged controller started again: a fresh one, which hears only what came after its start."""
        self.ctl = self._make(self.events)
        self.counts["restarts"] += 1
        self._drop_before(t_s - self.period_s, "frames_while_stopped")

    # -- tick schedules ---------------------------------------------------------------------

    def _stamped(self, messages: Iterable[can.Message], *, push_inputs: bool) -> Iterator[tuple[float, can.Message, bool]]:
        """(t since the first frame, rounded to 1 us, frame, is one of the controller's own).

        push_inputs: input frames go straight to the pending list (`_push`, inlined: a replay
        handles some 10^5 frames a second) and only the controller's own frames are yielded.
        The log is read ahead in blocks: reading in bursts keeps the reader and the controller
        each in the cache while it runs, which saves about 4 %.
        """
        tx = self._tx_ids
        pending = self._pending
        n = own_n = late = 0
        t_last = 0.0
        t0 = None
        try:
            for msg in _read_ahead(messages, _READ_AHEAD):
                if t0 is None:
                    t0 = self.t0_abs_s = msg.timestamp
                t = round((msg.timestamp - t0) * 1e6) / 1e6  # absolute stamps carry ~0.2 us of float noise
                if t > t_last:
                    t_last = t
                n += 1
                own = msg.arbitration_id in tx and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame)
                if own:
                    own_n += 1
                elif push_inputs:
                    if t < self._last_tick_s - TIME_TOLERANCE_S:
                        late += 1
                    if not pending or t >= pending[-1][0]:
                        pending.append((t, msg))
                    else:  # out of file order: as in _push
                        pending.insert(bisect_right(pending, t, key=_TIME), (t, msg))
                    continue
                yield t, msg, own
        finally:
            self.t_last_s = t_last
            self.counts["frames"] += n
            self.counts["controller_frames"] += own_n
            self.counts["input_frames"] += n - own_n
            if late:
                self.counts["late_frames"] += late

    def _grid(self, messages: Iterable[can.Message]) -> None:
        for t, msg, own in self._stamped(messages, push_inputs=False):
            if own:
                self._advance_grid(t, inclusive=True)  # a frame at a tick's time answers that tick
                if self._window is None:
                    self.counts["controller_frames_before_first_tick"] += 1
                else:
                    self._window[3].append(msg)
            else:
                self._advance_grid(t, inclusive=False)
                self._push(t, msg)
        while self._pending:  # what arrived after the last tick is received at the next one
            self._grid_tick()
        self._close_window()

    def _advance_grid(self, t_s: float, *, inclusive: bool) -> None:
        """Run every grid tick before t_s (inclusive: also one at t_s)."""
        while True:
            t_k = self.tick_offset_s + self._k * self.period_s
            due = t_k <= t_s + TIME_TOLERANCE_S if inclusive else t_s > t_k + TIME_TOLERANCE_S
            if not due:
                return
            self._grid_tick()

    def _grid_tick(self) -> None:
        t_k = self.tick_offset_s + self._k * self.period_s  # not accumulated: no drift over long logs
        self._close_window()
        _, frames = self._tick(t_k)
        self._window = (len(self.table) - 1, t_k, frames, [])
        self._k += 1

    def _close_window(self) -> None:
        if self._window is not None:
            row, t_k, frames, logged = self._window
            self._compare(row, t_k, frames, logged)
            self._window = None

    def _counter(self, msg: can.Message) -> int | None:
        try:
            return self.reader.unpack(msg).counter
        except CanFrameError:
            return None

    def _commands(self, messages: Iterable[can.Message]) -> None:
        # the last command, its alive counter, the controller frames after it, whether a status frame is among them
        window: list[Any] | None = None
        for t, msg, _ in self._stamped(messages, push_inputs=True):
            if msg.arbitration_id == self._command_id:
                counter = self._counter(msg)
                if window is None:
                    self._drop_before(t - self.period_s, "frames_before_start")
                else:
                    self._close_command_window(window, t, counter)
                window = [t, counter, [msg], False]
            elif window is None:
                self.counts["controller_frames_before_first_tick"] += 1
            else:
                window[2].append(msg)
                if msg.arbitration_id == self._status_id:
                    window[3] = True
        if window is not None:
            self._close_command_window(window, None, None)
        self.counts["frames_after_last_tick"] += len(self._pending)
        self._pending.clear()

    def _close_command_window(self, window: list[Any], t_next: float | None, next_counter: int | None) -> None:
        """Tick at this window's command, unless it is a stopping controller's final frame. A
        restart shows as the next command's alive counter starting again at 0 (a fresh codec)."""
        t, counter, logged, has_status = window
        restart = (t_next is not None and next_counter == 0 and counter is not None
                   and counter != _COUNTER_MODULO - 1)  # fmt: skip
        if not has_status and (restart or t_next is None):
            self._stop_frame(logged[0])
        else:
            _, frames = self._tick(t)
            self._compare(len(self.table) - 1, t, frames, logged)
        if restart and t_next is not None:
            self._restart(t_next)

    def _stop_frame(self, command: can.Message) -> None:
        self.counts["stop_frames"] += 1
        try:
            active = self.reader.decode(command).values["cmd_active"]
        except CanFrameError:
            active = None
        if active != 0:
            self.diff.notes.append(
                f"the final command frame of a stopping controller (t = {command.timestamp - (self.t0_abs_s or 0.0):.3f} s) "
                f"is {'not decodable' if active is None else 'active'}: a stopping controller must let go"
            )

    # -- run ------------------------------------------------------------------------------

    def run(self, messages: Iterable[can.Message]) -> ReplayResult:
        wall0 = time.perf_counter()
        # As in the live loop: no automatic cyclic collection (a generation-2 pass over the
        # growing tick table costs tens of ms, every few hundred ticks); the young generations
        # are collected between ticks only if something made cycles.
        automatic_gc = gc.isenabled()
        gc.disable()
        try:
            (self._commands if self.ticks == "commands" else self._grid)(messages)
        finally:
            if automatic_gc:
                gc.enable()
        self.table.set_logged(*self.diff.finish())
        wall_s = time.perf_counter() - wall0
        if self.counts["frames"] == 0:
            raise ReplayError("the log holds no frames")
        duration = self.t_last_s
        has_logged = self.diff.compared_ticks > 0
        summary = {
            "ticks_from": self.ticks,
            "period_s": self.period_s,
            "log_start_unix_s": self.t0_abs_s,
            "log_duration_s": duration,
            "frames": dict(sorted(self.counts.items())),
            "ticks": len(self.table),
            "wall_time_s": wall_s,
            "speed_x_realtime": duration / wall_s if wall_s > 0 else None,
            "frames_per_s": self.counts["frames"] / wall_s if wall_s > 0 else None,
            "decisions": decisions(self.table),
            "diff": self.diff.report() if has_logged else None,
        }
        return ReplayResult(self.table, summary, self.events.records)


def controller_factory(config: ControllerConfig, models: Models) -> ControllerFactory:
    """Fresh controllers without a bus, sharing the loaded networks."""
    return lambda events: Controller(config, models, None, logger=events)


def replay_log(
    path: str | Path,
    config: ControllerConfig,
    models: Models,
    *,
    ticks: TickSource = "auto",
    scan_s: float = 10.0,
    **options: Any,
) -> ReplayResult:
    """Replay the log at `path` through a controller built from `config` and `models`;
    `options` go to `LogReplay` (tick_offset_s, tolerance_lsb, transmit, pace, on_tick)."""
    if ticks not in TICK_SOURCES:
        raise ValueError(f"ticks must be one of {TICK_SOURCES}, got {ticks!r}")
    reader = CanCodec(config.dbc)
    if ticks == "auto":
        ticks = "commands" if log_has_commands(read_log(path), reader, scan_s) else "grid"
    result = LogReplay(controller_factory(config, models), ticks=ticks, reader=reader, **options).run(read_log(path))
    result.summary = {"log": str(path), "models": models.hashes(), **result.summary}
    return result
