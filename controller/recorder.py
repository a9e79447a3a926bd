"""Bus recording in python-can's log formats, off the caller's hot path.

The format follows the file suffix: .blf, .asc, .log (candump), and .mf4 where asammdf is
installed. With `max_bytes` > 0 the file rotates (python-can's SizedRotatingLogger) when it
reaches that size; MF4 does not rotate, as python-can's rotating logger cannot write it.

`record()` only stamps the frame and puts it on a queue (well under a microsecond); one
writer thread formats, compresses and writes. A failing disk never reaches the caller: the
error is kept in `error` and later frames are counted in `dropped`.

Timestamps are `epoch_s + (t_s - origin_s)` with the caller's own clock `t_s` (a monotonic
clock, or a simulator's virtual time), `origin_s` that clock's reading at the start and
`epoch_s` the wall time then: every format stores a plausible absolute time, and the
differences are the caller's clock exactly.
"""

from __future__ import annotations

import importlib.util
import queue
import threading
import time
from pathlib import Path

import can
from can.util import channel2int

SUFFIXES: tuple[str, ...] = (".blf", ".asc", ".log", ".mf4")
ROTATING_SUFFIXES: tuple[str, ...] = (".blf", ".asc", ".log")
MAX_PENDING_FRAMES = 1_000_000  # frames queued for the writer before new ones are dropped
# BLF and ASC store the channel as a small number that python-can reads from the trailing
# digits of the channel name; a name such as "rig-<uuid>" would overflow it and kill the file.
NUMBERED_CHANNEL_SUFFIXES: tuple[str, ...] = (".blf", ".asc")
MAX_CHANNEL_NUMBER = 254


class RecorderError(ValueError):
    """A recording that cannot be set up: unknown suffix, missing asammdf, rotation of MF4."""


def check_record_path(path: str | Path, max_bytes: int = 0) -> Path:
    """The path if python-can can write it with this rotation setting; RecorderError otherwise."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise RecorderError(f"{path}: log format {suffix or '(none)'} not supported; use one of {', '.join(SUFFIXES)}")
    if max_bytes < 0:
        raise RecorderError(f"{path}: max_bytes must be >= 0, got {max_bytes}")
    if max_bytes and suffix not in ROTATING_SUFFIXES:
        raise RecorderError(f"{path}: rotation (max_bytes) works for {', '.join(ROTATING_SUFFIXES)} only")
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise RecorderError(f"{path}: .mf4 needs the asammdf package; use .blf, .asc or .log")
    return path


class BusRecorder:
    """Writes frames to `path` from a background thread; close() flushes and joins it."""

    def __init__(self, path: str | Path, *, max_bytes: int = 0, origin_s: float = 0.0,
                 channel: str | int | None = None) -> None:  # fmt: skip
        self.path = check_record_path(path, max_bytes)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.channel = channel
        self._numbered_channels = self.path.suffix.lower() in NUMBERED_CHANNEL_SUFFIXES
        self._writer: can.Listener = (
            can.SizedRotatingLogger(self.path, max_bytes=max_bytes) if max_bytes else can.Logger(self.path)
        )
        # After the writer exists: MF4 clamps frames stamped before its own start time.
        self.epoch_s = time.time()
        self._offset_s = self.epoch_s - origin_s
        self._queue: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self.written = 0
        self._dropped_here = 0  # counted by the caller's thread
        self._lost = 0  # counted by the writer thread (after a write error)
        self.error: str | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._write_loop, name="bus-recorder", daemon=True)
        self._thread.start()

    def record(self, msg: can.Message, t_s: float, *, is_rx: bool) -> None:
        """Queue `msg` (owned by the recorder from now on: it is stamped in place)."""
        if self._closed or self.error is not None or self._queue.qsize() >= MAX_PENDING_FRAMES:
            self._dropped_here += 1
            return
        msg.timestamp = self._offset_s + t_s
        msg.is_rx = is_rx
        if self.channel is not None:
            msg.channel = self.channel
        if self._numbered_channels:
            number = channel2int(msg.channel)
            msg.channel = number if number is not None and 0 <= number <= MAX_CHANNEL_NUMBER else 0
        self._queue.put(msg)

    def _write_loop(self) -> None:
        while (msg := self._queue.get()) is not None:
            if self.error is not None:
                self._lost += 1
                continue
            try:
                self._writer.on_message_received(msg)
                self.written += 1
            except Exception as exc:  # disk full, permissions: keep the caller running
                self.error = f"{type(exc).__name__}: {exc}"
                self._lost += 1

    @property
    def dropped(self) -> int:
        """Frames not written: queue full, after close, or after a write error."""
        return self._dropped_here + self._lost

    def close(self) -> None:
        """Write what is queued, close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        try:
            self._writer.stop()
        except Exception as exc:
            self.error = self.error or f"{type(exc).__name__}: {exc}"

    def files(self) -> list[Path]:
        """The current file and any rotated ones (python-can names them <stem>_<time>_#NNN<suffix>)."""
        stem = self.path.name.split(".")[0]
        rotated = sorted(self.path.parent.glob(f"{stem}_*_#*{self.path.suffix}"))
        return rotated + ([self.path] if self.path.exists() else [])

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
