"""`reachsteer sim`: the simulated car on a CAN bus, for the controller to drive.

Everything comes from a TOML file (--config, see docs/vsim.md) and/or flags; flags win.
The JSON summary goes to stdout (and --summary FILE), the readable table and the JSON log
records to stderr. Exit status 0 when the run completed (a collision is a result, not an
error), 2 for a configuration that does not check out, 69 when the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path
from typing import Any

EX_USAGE = 2
EX_UNAVAILABLE = 69

_FAULT_HELP = (
    "inject a fault, as comma-separated key=value: kind=drop|delay|counter|crc|stuck|noise|actuator, "
    "message=DBC name, start_s, duration_s, probability; delay_s (delay), mode=repeat|jump (counter), "
    "freeze_e2e (stuck), std.SIGNAL=STD (noise). Repeatable."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE", help="simulator TOML (see docs/vsim.md)")
    g = parser.add_argument_group("bus and clock")
    g.add_argument("--interface", help="python-can interface (virtual, socketcan, udp_multicast, ...)")
    g.add_argument("--channel", help="python-can channel (vcan0, a multicast group, ...)")
    g.add_argument("--bus-arg", action="append", default=[], metavar="KEY=VALUE", help="another can.Bus argument")
    g.add_argument("--clock", choices=("realtime", "lockstep", "virtual"), help="pacing (default realtime)")
    g.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default 8)")
    g = parser.add_argument_group("scenario")
    g.add_argument("--scenario", choices=("sudden_obstacle", "lead_braking"))
    g.add_argument("--obstacle-size", choices=("8x5", "7x5", "5x4"), help="semi-axes a x b in metres")
    g.add_argument("--obstacle-a", type=float, metavar="M")
    g.add_argument("--obstacle-b", type=float, metavar="M")
    g.add_argument("--obstacle-y", type=float, metavar="M", help="lateral offset of the obstacle centre")
    g.add_argument("--gap", type=float, metavar="M", help="obstacle edge ahead of the car at the event")
    g.add_argument("--speed", type=float, metavar="MPS", help="initial speed")
    g.add_argument("--pre-event", type=float, metavar="S", help="cruising time before the event (default 2)")
    g.add_argument("--mu", type=float, help="tire-road friction")
    g = parser.add_argument_group("driver")
    g.add_argument("--cai", type=float, help="driver's collision-avoidance insight, 0..1")
    g.add_argument("--t-m", type=float, metavar="S", help="driver's cognitive delay T_m")
    g.add_argument("--driver", action="append", default=[], metavar="FIELD=VALUE", help="any DriverParams field")
    g.add_argument("--seed", type=int)
    g = parser.add_argument_group("operator, faults, recording")
    g.add_argument("--no-arm", action="store_true", help="the operator never arms the controller (driver alone)")
    g.add_argument("--arm-at", type=float, metavar="S", help="the operator arms at this time")
    g.add_argument("--fault", action="append", default=[], metavar="SPEC", help=_FAULT_HELP)
    g.add_argument("--flood", type=float, nargs="?", const=5000.0, metavar="HZ",
                   help="foreign frames per second (IDs not in the DBC); default 5000")  # fmt: skip
    g.add_argument("--record", type=Path, metavar="FILE", help="record the bus (.blf, .asc, .log, .mf4)")
    g.add_argument("--record-max-bytes", type=int, metavar="N", help="rotate the recording at this size")
    g.add_argument("--summary", type=Path, metavar="FILE", help="also write the JSON summary here")
    g.add_argument("--trace", type=Path, metavar="FILE", help="write every tick's values here (.npz)")
    g.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="any config field, dotted path")
    parser.add_argument("--quiet", action="store_true", help="no table on stderr")


class _Stderr:
    """sys.stderr as it is at each write: the log set-up is process-global and may outlive a
    replaced stream (tests capture stderr per test)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def _literal(text: str) -> Any:
    """A TOML literal (number, bool, quoted string, array), or else the bare text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _pairs(items: list[str], what: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{what}: {item!r} is not KEY=VALUE")
        out[key.strip()] = _literal(value.strip())
    return out


def _fault(spec: str) -> dict[str, Any]:
    fault: dict[str, Any] = {}
    for key, value in _pairs([p for p in spec.split(",") if p.strip()], "--fault").items():
        node = fault
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return fault


def overrides(args: argparse.Namespace, raw: dict[str, Any]) -> dict[str, Any]:
    """The flags as dotted-path overrides of the config file's table `raw`."""
    from training.sim.scenario import OBSTACLE_SIZES_M

    o: dict[str, Any] = {f"bus.{k}": v for k, v in _pairs(args.bus_arg, "--bus-arg").items()}
    if args.interface is not None:
        o["bus.interface"] = args.interface
    if args.channel is not None:
        o["bus.channel"] = args.channel
    simple = {
        "clock": args.clock, "duration_s": args.duration, "scenario.kind": args.scenario,
        "scenario.obstacle_a_m": args.obstacle_a, "scenario.obstacle_b_m": args.obstacle_b,
        "scenario.obstacle_y_m": args.obstacle_y, "scenario.gap_m": args.gap, "scenario.v0_mps": args.speed,
        "scenario.pre_event_s": args.pre_event, "scenario.mu": args.mu, "cai": args.cai, "driver.t_m_s": args.t_m,
        "seed": args.seed, "arming.start_s": args.arm_at, "record.max_bytes": args.record_max_bytes,
        "summary_path": str(args.summary) if args.summary else None,
        "record.path": str(args.record) if args.record else None,
        "trace_path": str(args.trace) if args.trace else None,
    }  # fmt: skip
    o.update({k: v for k, v in simple.items() if v is not None})
    if args.obstacle_size is not None:
        o["scenario.obstacle_a_m"], o["scenario.obstacle_b_m"] = OBSTACLE_SIZES_M[args.obstacle_size]
    o.update({f"driver.{k}": v for k, v in _pairs(args.driver, "--driver").items()})
    if args.no_arm:
        o["arming.enabled"] = False
    if args.fault:
        o["faults"] = list(raw.get("faults", [])) + [_fault(s) for s in args.fault]
    if args.flood is not None:
        o["flood.rate_hz"] = args.flood
    o.update(_pairs(args.set, "--set"))
    return o


def main(args: argparse.Namespace) -> int:
    import json
    import signal

    import can
    import structlog

    from controller.config import ConfigError
    from controller.logs import configure_logging
    from controller.recorder import RecorderError
    from tools.vsim.config import apply_overrides, parse_sim_config, read_toml
    from tools.vsim.sim import VehicleSimulator
    from tools.vsim.summary import format_table

    configure_logging("info", stream=_Stderr())  # type: ignore[arg-type]
    log = structlog.get_logger("reachsteer.sim")
    try:
        raw = read_toml(args.config) if args.config is not None else {}
        cfg = parse_sim_config(apply_overrides(raw, overrides(args, raw)), args.config or "<flags>")
        sim = VehicleSimulator(cfg)
    except (ConfigError, RecorderError, ValueError) as e:
        print(f"reachsteer sim: {e}", file=sys.stderr)
        return EX_USAGE
    except (can.CanError, OSError) as e:
        print(f"reachsteer sim: cannot open the bus {cfg.bus.kwargs()}: {e}", file=sys.stderr)
        return EX_UNAVAILABLE
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: sim.request_stop())
    log.info("start", clock=cfg.clock, bus=cfg.bus.kwargs(), config=cfg.model_dump(mode="json"))
    try:
        result = sim.run()
    finally:
        sim.close()
    summary = result.summary
    if sim.recorder is not None:
        summary["recording"] = {"files": [str(p) for p in sim.recorder.files()], "frames_written": sim.recorder.written,
                                "frames_dropped": sim.recorder.dropped, "error": sim.recorder.error}  # fmt: skip
    summary["stopped_by_signal"] = sim.stop_requested
    text = json.dumps(summary, indent=2)
    if cfg.trace_path is not None:
        summary["trace"] = str(result.trace.save(cfg.trace_path))
    if cfg.summary_path is not None:
        cfg.summary_path.parent.mkdir(parents=True, exist_ok=True)
        cfg.summary_path.write_text(text + "\n", encoding="utf-8")
    if not args.quiet:
        print(format_table(summary), file=sys.stderr)
    print(text)
    return 0
