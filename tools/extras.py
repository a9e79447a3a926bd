"""Which optional extra (pyproject.toml) installs a missing module, and the one line that says so."""

from __future__ import annotations

# The top-level module -> the smallest extra that installs it (distribution and module have the
# same names here; tests/tools/test_cli.py holds this against pyproject.toml's extras).
EXTRA_OF_MODULE: dict[str, str] = {
    "numba": "sim",
    "matplotlib": "sim",
    "msgpack": "sim",
    "torch": "train",
    "onnx": "train",
    "asammdf": "mf4",
    "gymnasium": "rl",
    "ray": "rl",
}


def missing_extra(error: ModuleNotFoundError) -> str | None:
    """The extra that installs the module the error names; None for any other module (a defect)."""
    return EXTRA_OF_MODULE.get((error.name or "").split(".")[0])


def needs_extra(extra: str) -> str:
    return f"needs the [{extra}] extra: pip install 'reachsteer[{extra}]'"
