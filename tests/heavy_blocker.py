"""Run a Python subprocess in which some packages cannot be imported, and learn what it tried.

`blocked_env(tmp, ["torch", ...])` writes a sitecustomize.py (imported at every interpreter
start, before any code of the project) that puts a finder first on sys.meta_path: an import of
a blocked package or any of its submodules raises ModuleNotFoundError, as on a machine without
it. At exit it writes to `report` the names it refused and the blocked names in sys.modules.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "numba", "matplotlib")

_SITECUSTOMIZE = '''
import atexit, json, os, sys

_BLOCKED = tuple(os.environ["REACHSTEER_TEST_BLOCK"].split(","))
_refused = []


class _Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _BLOCKED:
            _refused.append(name)
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
        return None


sys.meta_path.insert(0, _Blocker())


@atexit.register
def _report():
    loaded = sorted(m for m in sys.modules if m.partition(".")[0] in _BLOCKED)
    with open(os.environ["REACHSTEER_TEST_BLOCK_REPORT"], "w") as f:
        json.dump({"refused": _refused, "loaded": loaded}, f)
'''


def blocked_env(tmp: Path, blocked: tuple[str, ...] = HEAVY) -> tuple[dict[str, str], Path]:
    """The environment for the subprocess, and the report file it writes at exit."""
    site = tmp / "blocker-site"
    site.mkdir(parents=True, exist_ok=True)
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    report = tmp / "blocker-report.json"
    pythonpath = os.pathsep.join([str(site), str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "PYTHONPATH": pythonpath, "REACHSTEER_TEST_BLOCK": ",".join(blocked),
           "REACHSTEER_TEST_BLOCK_REPORT": str(report)}  # fmt: skip
    return env, report


def read_report(report: Path) -> dict[str, list[str]]:
    return json.loads(report.read_text())
