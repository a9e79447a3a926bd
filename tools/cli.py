"""The `reachsteer` command line.

Each subcommand lives in the module that owns it and is imported only when chosen,
so `reachsteer run` on the vehicle never imports plotting, numba or torch.
A command module provides `add_arguments(parser)` and `main(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Order is the order shown in --help.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("controller.service", "run the shared-steering controller on the CAN bus (100 Hz)"),
    "episode": ("tools.episode_cli", "run one driver-only scenario episode, write a PNG and JSON summary"),
    "sim": ("tools.vsim.cli", "simulated car on a CAN bus: ECUs, driver model, steer-by-wire, faults, recording"),
    "dataset": ("training.reach.command", "build reachability transition datasets (simulation, CAN logs)"),
    "train-reach": ("training.reach.learn", "learn V_h and Q_h (eqs 3-7) from a transition dataset, export ONNX"),
    "validate-reach": (
        "training.reach.validate",
        "validate the learned V_h against a rollout oracle and grid value iteration; write the report",
    ),
    "replay": ("tools.replay_cli", "run the controller offline on a recorded bus log and diff its outputs"),
    "demo": ("tools.demo_cli", "simulated sudden obstacle: driver alone vs shared control, with a report"),
    "evaluate": ("tools.evaluate.cli", "shared-control harness: driver alone vs shared control over many simulated cases"),
}


def _build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reachsteer", description=__doc__.splitlines()[0])
    from controller.version import __version__

    parser.add_argument("--version", action="version", version=f"reachsteer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:  # import only the command that runs
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _build_parser(argv)
    args = parser.parse_args(argv)
    if getattr(args, "_module", None) is None:
        parser.print_help()
        return 2
    return int(args._module.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
