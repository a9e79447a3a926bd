"""Where the shipped, non-code files live (the DBC contract, the trained models).

In a source checkout (editable install) they are the top-level `dbc/` and `models/`
folders; a wheel carries them under `controller/_share/`.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def share_dir(name: str) -> Path:
    """Return the folder `name` ("dbc" or "models") from the wheel or the checkout."""
    for candidate in (_PACKAGE_DIR / "_share" / name, _PACKAGE_DIR.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"reachsteer resource folder {name!r} not found next to {_PACKAGE_DIR}")


def dbc_path() -> Path:
    return share_dir("dbc") / "reachsteer.dbc"


def models_dir() -> Path:
    return share_dir("models")
