"""The wheel holds exactly the three packages and the shared data (the DBC and the models, under
controller/_share/, where controller.resources finds them): generic top-level names, so nothing
else may come along (README, Deployment). Built with hatchling's own API into a temporary folder."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "training", "tools")
HEAVY = ("torch", "numba", "matplotlib")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    from hatchling.builders.wheel import WheelBuilder

    out = tmp_path_factory.mktemp("wheel")
    path = next(iter(WheelBuilder(str(REPO)).build(directory=str(out), versions=["standard"])))
    return zipfile.ZipFile(path)


def _names(wheel: zipfile.ZipFile) -> list[PurePosixPath]:
    return [PurePosixPath(n) for n in wheel.namelist()]


def test_exactly_the_three_packages_and_the_dist_info(wheel: zipfile.ZipFile) -> None:
    top = {p.parts[0] for p in _names(wheel)}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and next(iter(dist_info)).startswith("reachsteer-")
    assert top - dist_info == set(PACKAGES)


def test_every_module_of_the_packages_and_nothing_compiled(wheel: zipfile.ZipFile) -> None:
    names = {str(p) for p in _names(wheel)}
    source = {str(p.relative_to(REPO).as_posix()) for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")
              if "__pycache__" not in p.parts}  # fmt: skip
    assert {n for n in names if n.endswith(".py")} == source
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_the_shared_data_is_the_dbc_and_the_models(wheel: zipfile.ZipFile) -> None:
    share = [p.relative_to("controller/_share") for p in _names(wheel) if p.parts[:2] == ("controller", "_share")]
    assert {p.parts[0] for p in share} == {"dbc", "models"}
    shipped = {str(f.relative_to(REPO).as_posix()) for d in ("dbc", "models") for f in (REPO / d).rglob("*") if f.is_file()}
    assert {str(p.as_posix()) for p in share} == shipped  # every file, candidates' subfolders too
    manifest = json.loads(wheel.read("controller/_share/models/manifest.json"))
    for role in ("vh", "qh"):
        assert wheel.read(f"controller/_share/models/{manifest[role]['file']}")  # the networks it names


def test_the_entry_point_and_a_runtime_without_the_heavy_packages(wheel: zipfile.ZipFile) -> None:
    dist_info = next(p.parts[0] for p in _names(wheel) if p.parts[0].endswith(".dist-info"))
    entry_points = wheel.read(f"{dist_info}/entry_points.txt").decode()
    assert "reachsteer = tools.cli:main" in entry_points
    metadata = wheel.read(f"{dist_info}/METADATA").decode().splitlines()
    runtime = [line for line in metadata if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert runtime and not [line for line in runtime if any(h in line for h in HEAVY)]
