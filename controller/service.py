"""`reachsteer run --config FILE`: the controller service on the vehicle computer.

Start-up: config -> models (manifest checks) -> bus -> real-time set-up -> one start-up log
record -> GC frozen -> READY=1. Then the 100 Hz loop until SIGTERM/SIGINT, which ends with a
final inactive command frame, STOPPING=1 and exit 0. A configuration or model that does not
check out refuses the start with exit status 78 (EX_CONFIG; the unit does not restart on it).
"""

from __future__ import annotations

import argparse
import platform
import signal
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import FrameType

EX_CONFIG = 78
EX_UNAVAILABLE = 69


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, metavar="FILE", help="controller TOML (see deploy/controller.toml)")
    parser.add_argument("--check", action="store_true", help="check the config, models and DBC, then exit (no bus)")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("reachsteer", "numpy", "onnxruntime", "python-can", "cantools", "pydantic", "structlog"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "not installed"
    return out


class _Stop:
    """Set by SIGTERM/SIGINT; the loop checks it once per tick."""

    def __init__(self) -> None:
        self.signal: str | None = None
        self.announced = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signal.Signals(signum).name


def main(args: argparse.Namespace) -> int:
    import can

    from controller.config import ConfigError, load_config
    from controller.logs import configure_logging
    from controller.loop import Controller
    from controller.manifest import ROLES, ManifestError
    from controller.models import load_models
    from controller.rt import apply_realtime, collect_young, freeze_gc
    from controller.sdnotify import SdNotifier
    from controller.resources import models_dir

    import structlog

    configure_logging("info")
    log = structlog.get_logger("controller")
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        log.error("config_invalid", file=e.file, field=e.field, problem=e.problem)
        print(f"reachsteer run: {e}", file=sys.stderr)
        return EX_CONFIG
    configure_logging(cfg.logging.level)
    log = structlog.get_logger("controller")
    try:
        models = load_models(cfg.models.dir or models_dir(), require_policy=cfg.models.action_source == "policy")
        ctl = Controller(cfg, models, None, logger=log)
    except (ManifestError, ValueError, FileNotFoundError) as e:
        fields = {"file": e.file, "field": e.field} if isinstance(e, ManifestError) else {}
        log.error("refusing_to_start", problem=str(e), **fields)
        print(f"reachsteer run: refusing to start: {e}", file=sys.stderr)
        return EX_CONFIG
    if args.check:
        log.info("check_ok", config=str(args.config), models=models.hashes())
        return 0

    try:
        bus = can.Bus(**cfg.bus.kwargs())
    except Exception as e:  # python-can raises interface-specific types
        log.error("bus_unavailable", bus=cfg.bus.kwargs(), error=repr(e))
        print(f"reachsteer run: cannot open the bus {cfg.bus.kwargs()}: {e}", file=sys.stderr)
        return EX_UNAVAILABLE
    ctl.bus = bus
    if cfg.record is not None:
        from controller.recorder import BusRecorder

        try:
            ctl.recorder = BusRecorder(cfg.record.path, max_bytes=cfg.record.max_bytes, origin_s=ctl.clock.now())
        except OSError as e:
            log.error("recording_unavailable", file=str(cfg.record.path), error=repr(e))
            print(f"reachsteer run: cannot record to {cfg.record.path}: {e}", file=sys.stderr)
            bus.shutdown()
            return EX_CONFIG

    notifier = SdNotifier()
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    realtime = apply_realtime(cfg.realtime)
    for o in realtime:
        (log.info if o.applied else log.warning)("realtime", step=o.step, applied=o.applied, detail=o.detail)
    log.info(
        "start",
        versions=_versions(),
        config_file=str(args.config),
        config=cfg.model_dump(mode="json"),
        models_dir=str(models.directory),
        model_sha256=models.hashes(),
        model_provenance={
            role: {"file": e.file, "git_commit": e.training.git_commit, "seed": e.training.seed,
                   "validation": e.training.validation}
            for role in ROLES if (e := models.manifest.entry(role)) is not None
        },
        dbc=str(ctl.codec.dbc_path),
        tx_ids=sorted(f"0x{i:03X}" for i in ctl.codec.tx_ids),
        watchdog_interval_s=notifier.watchdog_interval_s,
    )

    watchdog_s = notifier.watchdog_interval_s
    next_watchdog = [time.monotonic()]

    def slack() -> None:
        # after the tick's frames are out: the watchdog proves the loop (not just the process) runs
        if watchdog_s is not None:
            now = time.monotonic()
            if now >= next_watchdog[0]:
                notifier.watchdog()
                next_watchdog[0] = now + watchdog_s
        collect_young()

    def should_stop() -> bool:
        if stop.signal is None:
            return False
        if not stop.announced:
            stop.announced = True
            log.info("stopping", signal=stop.signal)
            notifier.stopping()
        return True

    freeze_gc()
    notifier.ready(status=f"{1.0 / cfg.loop.period_s:g} Hz on {cfg.bus.kwargs().get('channel')}")
    try:
        ctl.run(should_stop, on_slack=slack)  # ends with the final inactive command frame
    finally:
        if not stop.announced:  # left the loop without a signal: an error
            notifier.stopping()
        log.info(
            "stop",
            signal=stop.signal,
            ticks=ctl.ticks,
            overruns=ctl.overruns,
            send_errors=ctl.send_errors,
            max_compute_s=ctl.max_compute_s,
            frames_received=ctl.frames_drained,
        )
        bus.shutdown()
        if ctl.recorder is not None:
            ctl.recorder.close()
            log.info("recording", files=[str(p) for p in ctl.recorder.files()], frames=ctl.recorder.written,
                     dropped=ctl.recorder.dropped, error=ctl.recorder.error)
        notifier.close()
    return 0

