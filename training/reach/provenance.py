"""Where a generated artifact came from: the git commit of the code that made it."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any


def git_commit(path: Path | None = None) -> dict[str, Any]:
    """Commit of the source tree this code runs from ('unknown' outside a git checkout).

    git_dirty says whether tracked files differ from that commit (untracked files are ignored).
    """
    root = path or Path(__file__).resolve().parents[2]  # the repository root (training/reach/provenance.py)
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return {"git_commit": "unknown", "git_dirty": None}
    return {"git_commit": head.stdout.strip(), "git_dirty": bool(status.stdout.strip())}
