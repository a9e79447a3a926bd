"""The command line on an install without the extras: with torch, numba and matplotlib made
unimportable (tests/heavy_blocker.py), every command either works or answers with one line
naming the extra to install (exit status 2), never with a traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.heavy_blocker import REPO, blocked_env, read_report
from tools import cli
from tools.extras import EXTRA_OF_MODULE

REPLAY_LOG = REPO / "tests" / "tools" / "data" / "replay" / "sudden_shared.blf"


def _command(tmp: Path, args: list[str]) -> tuple[subprocess.CompletedProcess[str], dict[str, list[str]]]:
    env, report = blocked_env(tmp)
    proc = subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=tmp, env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    return proc, read_report(report)


# command -> arguments that reach the work (not only --help), and the extra it needs (None: none)
CASES: dict[str, tuple[list[str], str | None]] = {
    "episode": (["--duration-s", "0.2", "--out", "e.png"], "sim"),
    "sim": (["--clock", "virtual", "--interface", "virtual", "--channel", "t", "--duration", "0.1", "--quiet"], "sim"),
    "dataset": (["generate", "--out", "ds", "--episodes", "1", "--workers", "1", "--no-progress"], "sim"),
    "train-reach": (["--dataset", "ds"], "train"),
    "train-reach-oracle": (["--out", "m3", "--workers", "1"], "train"),
    "validate-reach": (["--out", "v", "--quiet"], "sim"),
    "demo": (["--out", "demo"], "sim"),
    "calibrate": (["--models", "m", "--no-deploy"], "sim"),  # m: a copy of the shipped models (below)
    "train-rl": (["--total-timesteps", "10", "--out-dir", "rl"], "rl"),
    "eval-rl": (["--source", "argmin", "--cars", "1", "--episodes-per-car", "1"], "rl"),
    "evaluate": (["--out", "ev", "--cases", "sample", "-n", "1", "--workers", "1"], "sim"),
}


def test_every_command_is_covered() -> None:
    assert set(CASES) | {"run", "replay"} == set(cli.COMMANDS)  # run and replay: test_runtime_light, below


@pytest.mark.parametrize("command", sorted(CASES))
def test_a_missing_extra_is_one_line_naming_it(tmp_path: Path, command: str) -> None:
    args, extra = CASES[command]
    if command == "calibrate":  # reaches the oracle (numba) before it writes anything
        shutil.copytree(REPO / "models", tmp_path / "m")
    proc, seen = _command(tmp_path, [command, *args])
    assert proc.returncode == cli.EX_MISSING_EXTRA, proc.stderr
    assert proc.stderr.splitlines() == [proc.stderr.strip()]  # one line, no traceback
    assert proc.stderr.startswith(f"reachsteer {command}: needs the [{extra}] extra: pip install 'reachsteer[{extra}]'")
    assert len(seen["refused"]) == 1 and seen["loaded"] == []
    assert cli.COMMAND_EXTRA.get(command, EXTRA_OF_MODULE[seen["refused"][0]]) == extra


def test_replay_runs_without_the_extras_and_skips_only_the_plots(tmp_path: Path) -> None:
    proc, seen = _command(tmp_path, ["replay", str(REPLAY_LOG), "--models", str(REPO / "models"), "--report-only",
                                     "--out", "r", "--quiet"])  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "reachsteer replay: plots skipped: needs the [sim] extra: pip install 'reachsteer[sim]'"
    assert (tmp_path / "r" / "ticks.csv").stat().st_size > 10_000 and not list((tmp_path / "r").glob("*.png"))
    assert seen == {"refused": ["matplotlib"], "loaded": []}  # asked for by the plots alone, and refused


def test_the_extras_table_follows_pyproject() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]

    def names(reqs: list[str]) -> set[str]:
        out = {r.split(";")[0].split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip() for r in reqs}
        return out - {"reachsteer"}

    extras = {k: names(v) for k, v in project["optional-dependencies"].items() if k != "dev"}
    expected = {}
    for extra, mods in sorted(extras.items(), key=lambda kv: len(kv[1])):  # the smallest extra that has it
        for m in mods:
            expected.setdefault(m, extra)
    assert EXTRA_OF_MODULE == expected
    assert not set(EXTRA_OF_MODULE) & names(project["dependencies"])


def test_a_missing_module_outside_the_extras_is_a_defect_and_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(cli.COMMANDS, "broken", ("tests.tools.no_such_module", "a command whose module is missing"))
    with pytest.raises(ModuleNotFoundError):
        cli.main(["broken"])
