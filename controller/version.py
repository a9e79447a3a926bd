"""The package version: one source, the installed distribution's metadata (pyproject.toml)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

DISTRIBUTION = "reachsteer"

try:
    __version__ = version(DISTRIBUTION)
except PackageNotFoundError:  # a bare source tree on sys.path, never installed
    __version__ = "0+unknown"
