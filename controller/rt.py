"""Real-time set-up of the loop process: CPU affinity, SCHED_FIFO, locked memory, frozen GC.

Each step is applied only when configured, and a refusal (no CAP_SYS_NICE, RLIMIT_MEMLOCK
too small, ...) is reported, not raised: the loop still runs, only with worse jitter.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

_MCL_CURRENT = 1
_MCL_FUTURE = 2


class RealtimeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    sched_fifo_priority: int | None = Field(
        None, ge=1, le=99, description="SCHED_FIFO priority of the loop thread; None keeps the default scheduler"
    )
    cpu_affinity: tuple[int, ...] | None = Field(None, min_length=1, description="CPUs the process may run on")
    mlockall: bool = Field(False, description="lock all current and future pages in RAM (no page faults on the hot path)")


@dataclass(frozen=True)
class Outcome:
    step: str
    applied: bool
    detail: str


def apply_realtime(cfg: RealtimeConfig) -> list[Outcome]:
    """Apply what `cfg` asks for, in the order affinity -> scheduler -> memory lock."""
    out: list[Outcome] = []
    if cfg.cpu_affinity is not None:
        try:
            os.sched_setaffinity(0, cfg.cpu_affinity)
            out.append(Outcome("cpu_affinity", True, f"cpus {sorted(os.sched_getaffinity(0))}"))
        except (OSError, ValueError) as e:
            out.append(Outcome("cpu_affinity", False, str(e)))
    if cfg.sched_fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            out.append(Outcome("sched_fifo", True, f"priority {cfg.sched_fifo_priority}"))
        except OSError as e:
            out.append(Outcome("sched_fifo", False, f"{e} (needs CAP_SYS_NICE or LimitRTPRIO)"))
    if cfg.mlockall:
        out.append(_mlockall())
    return out


def _mlockall() -> Outcome:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return Outcome("mlockall", False, f"{os.strerror(err)} (needs LimitMEMLOCK=infinity or CAP_IPC_LOCK)")
    return Outcome("mlockall", True, "current and future pages locked")


def freeze_gc() -> None:
    """After start-up: move every live object out of the collector's reach and stop automatic
    collection, so no tick pays for a generation-2 pass. The loop allocates no cycles."""
    gc.collect()
    gc.freeze()
    gc.disable()


def collect_young(threshold: int = 10_000) -> bool:
    """At a safe point (after the tick's frames are out): collect the youngest generations if
    enough new container objects survived. With a cycle-free loop this never triggers; it bounds
    the memory of any cycle a library creates."""
    if gc.get_count()[0] < threshold:
        return False
    gc.collect(1)
    return True
