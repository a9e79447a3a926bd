"""structlog JSON logging for the service, and a per-key rate limiter for records that a
misbehaving bus could otherwise emit every tick (faults, mode changes, tick exceptions)."""

from __future__ import annotations

import logging
from typing import Any, TextIO

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def configure_logging(level: str = "info", stream: TextIO | None = None) -> None:
    """One JSON object per line on stdout (journald under systemd). Global, like all structlog set-up."""
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(sort_keys=False, default=str),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        # None: print to whatever sys.stdout is at the time of each record
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )


class RateLimiter:
    """Lets a record of a given key through at most once per `interval_s` of the injected time,
    and says how many of that key were suppressed since the last one let through."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last_s: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def allow(self, key: str, now_s: float) -> int | None:
        """None if suppressed; else the number suppressed before this one."""
        last = self._last_s.get(key)
        if last is not None and now_s - last < self.interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last_s[key] = now_s
        return self._suppressed.pop(key, 0)


class EventLog:
    """Records gathered during a tick and written after the frames are sent, so a slow
    stdout never delays a command; each key is rate-limited."""

    def __init__(self, logger: Any, interval_s: float) -> None:
        self._logger = logger
        self._limiter = RateLimiter(interval_s)
        self._pending: list[tuple[str, str, dict[str, Any]]] = []

    def add(self, level: str, event: str, now_s: float, key: str | None = None, **fields: Any) -> None:
        suppressed = self._limiter.allow(key or event, now_s)
        if suppressed is None:
            return
        if suppressed:
            fields["suppressed"] = suppressed
        self._pending.append((level, event, fields))

    def flush(self) -> None:
        pending, self._pending = self._pending, []
        for level, event, fields in pending:
            try:
                getattr(self._logger, level)(event, **fields)
            except Exception:  # a broken log sink must not stop the loop
                pass
