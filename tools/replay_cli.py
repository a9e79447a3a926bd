"""`reachsteer replay LOG`: run the controller offline on a recorded bus (see docs/replay.md).

Writes ticks.csv (one row per tick: inputs, V_h, Q_h, CAA, CAI, gamma, u_m, u_f, mode,
faults), summary.json, events.jsonl and the plots to the output folder, and prints the
folder. Where the log holds the controller's own frames they are compared with the replay:
exit status 1 on a mismatch (0 with --report-only), 2 for a log or option that does not
work, 78 for a config or models that do not check out, 69 when the transmit bus cannot be
opened. Nothing is sent on any bus unless --transmit-on is given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EX_MISMATCH = 1
EX_USAGE = 2
EX_UNAVAILABLE = 69
EX_CONFIG = 78
_PROGRESS_EVERY = 100  # ticks between progress-bar updates


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="LOG",
                        help="bus log: .blf, .asc, .log (candump), .mf4, .csv, .trc, .db, or .gz of these")  # fmt: skip
    parser.add_argument("--out", type=Path, metavar="DIR", help="output folder (default: ./<log name>-replay)")
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="the controller TOML the log was recorded with (its [bus] is not used)")  # fmt: skip
    parser.add_argument("--models", type=Path, metavar="DIR",
                        help="folder with manifest.json (default: the config's, else models/)")  # fmt: skip
    parser.add_argument("--ticks", choices=("auto", "commands", "grid"), default="auto",
                        help="tick times: the logged command frames, a grid every period from the first frame, "
                        "or auto (commands when the log has them)")  # fmt: skip
    parser.add_argument("--tick-offset", type=float, default=0.0, metavar="S",
                        help="grid: first tick this long after the first frame")  # fmt: skip
    parser.add_argument("--tolerance-lsb", type=float, default=1.0, metavar="N",
                        help="diff: allowed difference in DBC resolution steps (integer signals: exact)")  # fmt: skip
    parser.add_argument("--report-only", action="store_true",
                        help="report a mismatch but exit 0 (e.g. replaying with new models)")  # fmt: skip
    parser.add_argument("--no-plots", action="store_true", help="CSV and summary only")
    g = parser.add_argument_group("transmission (off unless asked for)")
    g.add_argument("--transmit-on", metavar="CHANNEL", help="send the replayed controller frames on this python-can channel")
    g.add_argument("--interface", metavar="NAME", help="python-can interface of --transmit-on (socketcan, virtual, ...)")
    g.add_argument("--transmit-speed", type=float, default=1.0, metavar="X",
                   help="pace the transmission at X times the log's time (0: as fast as possible)")  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary on stderr")


def _pacer(speed: float):
    """Sleep so that tick t_s goes out at wall0 + t_s / speed."""
    import time

    start: list[float] = []

    def pace(t_s: float) -> None:
        now = time.monotonic()
        if not start:
            start.append(now - t_s / speed)
        delay = start[0] + t_s / speed - now
        if delay > 0.0:
            time.sleep(delay)

    return pace


def main(args: argparse.Namespace) -> int:
    if args.transmit_on is not None and not args.interface:
        print("reachsteer replay: --transmit-on needs --interface", file=sys.stderr)
        return EX_USAGE
    if args.interface and args.transmit_on is None:
        print("reachsteer replay: --interface is only used with --transmit-on", file=sys.stderr)
        return EX_USAGE
    if not args.transmit_speed >= 0.0:
        print(f"reachsteer replay: --transmit-speed must be >= 0, got {args.transmit_speed}", file=sys.stderr)
        return EX_USAGE

    import can
    from tqdm import tqdm

    from tools.controller_setup import SetupError, load_controller
    from tools.extras import missing_extra, needs_extra
    from tools.replay import ReplayError, replay_log
    from tools.replay_plots import Run, network_vh, write_run_plots

    try:
        config, models = load_controller(args.config, args.models)
    except SetupError as e:
        print(f"reachsteer replay: {e}", file=sys.stderr)
        return EX_CONFIG
    out_dir = args.out if args.out is not None else Path.cwd() / f"{args.log.name.split('.')[0]}-replay"
    transmit = None
    if args.transmit_on is not None:
        try:
            transmit = can.Bus(interface=args.interface, channel=args.transmit_on)
        except Exception as e:  # python-can raises interface-specific types
            print(f"reachsteer replay: cannot open {args.interface} channel {args.transmit_on}: {e}", file=sys.stderr)
            return EX_UNAVAILABLE
    bar = tqdm(desc="replay", unit="tick", disable=args.quiet, unit_scale=True)

    def on_tick(n: int) -> None:
        if n % _PROGRESS_EVERY == 0:
            bar.update(_PROGRESS_EVERY)

    try:
        result = replay_log(
            args.log, config, models, ticks=args.ticks, tick_offset_s=args.tick_offset,
            tolerance_lsb=args.tolerance_lsb, transmit=transmit,
            pace=_pacer(args.transmit_speed) if transmit is not None and args.transmit_speed > 0 else None,
            on_tick=on_tick,
        )  # fmt: skip
    except (ReplayError, ValueError) as e:
        print(f"reachsteer replay: {e}", file=sys.stderr)
        return EX_USAGE
    finally:
        bar.close()
        if transmit is not None:
            transmit.shutdown()
    result.write(out_dir)
    if not args.no_plots and len(result.table):
        try:
            write_run_plots([Run.from_table("replay", result.table)], out_dir, network_vh(models.vh),
                            models.authority(config.authority).vh_activation, title=f"replay of {args.log.name}")  # fmt: skip
        except ModuleNotFoundError as e:  # the vehicle computer's runtime install: no matplotlib
            if (extra := missing_extra(e)) is None:
                raise
            print(f"reachsteer replay: plots skipped: {needs_extra(extra)}", file=sys.stderr)
    s, diff = result.summary, result.diff
    if not args.quiet:
        speed = s["speed_x_realtime"]
        print(f"replayed {s['log_duration_s']:.2f} s of log, {s['ticks']} ticks from {s['ticks_from']}, "
              f"{s['frames']['frames']} frames, {speed:.0f}x real time" if speed else "", file=sys.stderr)  # fmt: skip
        if diff is None:
            print("diff: the log holds no controller frames to compare", file=sys.stderr)
        elif diff["matched"]:
            print(f"diff: {diff['compared_ticks']} ticks compared, all match (tolerance {diff['tolerance_lsb']:g} LSB)",
                  file=sys.stderr)  # fmt: skip
        else:
            print(f"diff: MISMATCH on {diff['mismatched_ticks']} of {diff['compared_ticks']} ticks; first: "
                  f"{diff['first_mismatch']['text']}", file=sys.stderr)  # fmt: skip
        for note in diff["notes"] if diff else ():
            print(f"note: {note}", file=sys.stderr)
    print(out_dir)
    if diff is not None and not diff["matched"] and not args.report_only:
        return EX_MISMATCH
    return 0
