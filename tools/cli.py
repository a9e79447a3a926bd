"""The `reachsteer` command line.

Each subcommand lives in the module that owns it and is imported only when chosen,
so `reachsteer run` on the vehicle never imports plotting, numba or torch.
A command module provides `add_arguments(parser)` and `main(args) -> int`. A command whose
optional extra is not installed says so in one line (exit status 2), not with a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tools.extras import missing_extra, needs_extra

EX_MISSING_EXTRA = 2

# name -> (module, one-line help). Order is the order shown in --help.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("controller.service", "run the shared-steering controller on the CAN bus (100 Hz)"),
    "episode": ("tools.episode_cli", "run one driver-only scenario episode, write a PNG and JSON summary"),
    "sim": ("tools.vsim.cli", "simulated car on a CAN bus: ECUs, driver model, steer-by-wire, faults, recording"),
    "dataset": ("training.reach.command", "build reachability transition datasets (simulation, CAN logs)"),
    "train-reach": ("training.reach.learn_cli", "learn V_h and Q_h (eqs 3-7) from a transition dataset, export ONNX"),
    "train-reach-oracle": (
        "training.reach.supervise",
        "fit V_h and Q_h to the rollout oracle's graded value (reachability v3), export ONNX",
    ),
    "validate-reach": (
        "training.reach.validate_cli",
        "validate the learned V_h against a rollout oracle and grid value iteration; write the report",
    ),
    "calibrate": (
        "training.reach.calibrate",
        "derive the paper's thresholds (trigger, CAA, driver model, CAI window) from the shipped V_h; write them",
    ),
    "replay": ("tools.replay_cli", "run the controller offline on a recorded bus log and diff its outputs"),
    "demo": ("tools.demo_cli", "simulated sudden obstacle: driver alone vs shared control, with a report"),
    "evaluate": ("tools.evaluate.cli", "shared-control harness: driver alone vs shared control over many simulated cases"),
    "train-rl": ("training.rl.train_cli", "SAC for the machine action (eqs 31-39): one run or a seed x method sweep"),
    "eval-rl": ("training.rl.evaluate", "evaluate policies, the Q_h argmin and the driver on the same episodes"),
}
# Commands whose extra is larger than the one of the first missing module they meet (the RL
# commands import torch and numba before gymnasium): the line names the extra that is enough.
COMMAND_EXTRA: dict[str, str] = {"train-rl": "rl", "eval-rl": "rl"}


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
    try:
        parser = _build_parser(argv)
        args = parser.parse_args(argv)
        if getattr(args, "_module", None) is None:
            parser.print_help()
            return 2
        return int(args._module.main(args) or 0)
    except ModuleNotFoundError as e:
        extra = missing_extra(e)
        if extra is None:
            raise
        command = next((a for a in argv if not a.startswith("-")), "")
        extra = COMMAND_EXTRA.get(command, extra)
        print(f"reachsteer {command}: {needs_extra(extra)} ({e.name} is not installed)", file=sys.stderr)
        return EX_MISSING_EXTRA


if __name__ == "__main__":
    sys.exit(main())
