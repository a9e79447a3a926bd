"""The vehicle computer's runtime needs neither torch, numba nor matplotlib: with the three made
unimportable (tests/heavy_blocker.py), every module of `controller` imports and `reachsteer run
--check` passes on the example config with the shipped models, and none of the three is even
asked for."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from tests.heavy_blocker import REPO, blocked_env, read_report

IMPORT_ALL = """
import importlib, pkgutil, controller
names = [m.name for m in pkgutil.walk_packages(controller.__path__, "controller.")]
for name in names:
    importlib.import_module(name)
print(len(names))
"""


def deploy_config_with_shipped_models(tmp: Path) -> Path:
    """deploy/controller.toml with its [models] dir pointed at the shipped models/."""
    text = (REPO / "deploy" / "controller.toml").read_text()
    text, n = re.subn(r'(?m)^dir = "[^"]*"', f"dir = {json.dumps(str(REPO / 'models'))}", text)
    assert n == 1, "deploy/controller.toml: no [models] dir line"
    path = tmp / "controller.toml"
    path.write_text(text)
    return path


def _run(args: list[str], tmp: Path) -> tuple[subprocess.CompletedProcess[str], dict[str, list[str]]]:
    env, report = blocked_env(tmp)
    proc = subprocess.run([sys.executable, *args], cwd=tmp, env=env, capture_output=True, text=True, timeout=120)
    return proc, read_report(report)


def test_every_controller_module_imports_without_torch_numba_matplotlib(tmp_path: Path) -> None:
    proc, seen = _run(["-c", IMPORT_ALL], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout) >= 25  # every module of controller/, its subpackages included
    assert seen == {"refused": [], "loaded": []}


def test_run_check_on_the_deploy_config_without_torch_numba_matplotlib(tmp_path: Path) -> None:
    config = deploy_config_with_shipped_models(tmp_path)
    proc, seen = _run(["-m", "tools.cli", "run", "--config", str(config), "--check"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert '"check_ok"' in proc.stdout + proc.stderr
    assert seen == {"refused": [], "loaded": []}


def test_the_blocker_blocks(tmp_path: Path) -> None:
    proc, seen = _run(["-c", "import matplotlib.pyplot"], tmp_path)
    assert proc.returncode == 1 and "ModuleNotFoundError" in proc.stderr
    assert seen == {"refused": ["matplotlib"], "loaded": []}  # the parent package is looked for first
