"""The HIL runs' witness of host stalls: `python -m tests.tools.stall_watch CPU OUT.json`.

Pinned to one CPU at SCHED_FIFO priority above the controller's, it does nothing but sleep
`PERIOD_S` and read CLOCK_MONOTONIC; an iteration that took `MIN_STALL_S` longer than asked is a
stretch in which nothing on that CPU ran. Such a stall cannot come from the controller or the
simulator (the witness preempts both): it is the host (the VM descheduled, a frozen machine).
On SIGTERM it writes {"cpu", "realtime", "start_s", "end_s", "stalls": [[from_s, to_s], ...]}.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

PERIOD_S = 0.002
MIN_STALL_S = 0.005
PRIORITY = 90  # above the controller's SCHED_FIFO 80 (deploy/controller.toml)


def main(cpu: int, out: Path) -> int:
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
        realtime = True
    except PermissionError:  # then its own scheduling delays count as stalls too (reported)
        realtime = False
    stopping: list[bool] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    stalls: list[list[float]] = []
    start = prev = time.monotonic()
    while not stopping:
        time.sleep(PERIOD_S)
        now = time.monotonic()
        if now - prev - PERIOD_S >= MIN_STALL_S:
            stalls.append([prev, now])
        prev = now
    out.write_text(json.dumps({"cpu": cpu, "realtime": realtime, "start_s": start, "end_s": prev, "stalls": stalls}))
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), Path(sys.argv[2])))
