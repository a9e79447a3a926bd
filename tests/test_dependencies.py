"""The dependency rules of the layout, read statically from the source (nothing is imported):
no import cycle among the modules of controller/, training/ and tools/ (imports at the top
level, inside functions and under TYPE_CHECKING alike), and controller/ imports neither
training nor tools, nor torch, numba or matplotlib (tests/test_runtime_light.py checks the
same by running it)."""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "training", "tools")
HEAVY = ("torch", "numba", "matplotlib")


def modules(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    """Module name -> file, for every .py under the packages (a package is its __init__)."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imported_names(name: str, path: Path, tree: Iterable[str] = ()) -> set[str]:
    """Every module name an import statement anywhere in the file names. `from a import b` names
    the module a.b where that is one of `tree` (as `import a.b` does; the parent package a is
    imported on the way by any import of a.b and counts for neither), else a."""
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in tree else target)
    return out


def import_graph(root: Path, packages: Iterable[str] = PACKAGES) -> dict[str, set[str]]:
    """Module -> the modules of the tree it imports."""
    mods = modules(root, packages)
    return {name: {m for m in imported_names(name, path, mods) if m in mods and m != name} for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_among_the_project_modules() -> None:
    graph = import_graph(REPO)
    assert len(graph) > 50  # the scan sees the tree
    assert cycles(graph) == []


def test_the_controller_imports_neither_training_nor_tools_nor_heavy_packages() -> None:
    bad = []
    for name, path in modules(REPO, ["controller"]).items():
        for target in imported_names(name, path):
            if target.split(".")[0] in ("training", "tools", *HEAVY):
                bad.append(f"{path.relative_to(REPO)}: {target}")
    assert bad == []


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


@pytest.mark.parametrize(
    "files",
    [
        {"pkg/__init__.py": "", "pkg/a.py": "from pkg import b\n", "pkg/b.py": "def f():\n    from pkg.a import x\n"},
        {"pkg/__init__.py": "", "pkg/a.py": "from . import b\n",
         "pkg/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import A\n"},
        {"pkg/__init__.py": "from pkg.sub.c import C\n", "pkg/sub/__init__.py": "", "pkg/sub/c.py": "import pkg\n"},
    ],
    ids=["function-level", "relative-under-TYPE_CHECKING", "package-init"],
)  # fmt: skip
def test_the_scan_finds_a_cycle_wherever_its_imports_are(tmp_path: Path, files: dict[str, str]) -> None:
    _write(tmp_path, files)
    assert len(cycles(import_graph(tmp_path, ["pkg"]))) == 1


def test_the_scan_passes_a_tree_without_cycles(tmp_path: Path) -> None:
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "from pkg import b\nimport os\n", "pkg/b.py": "import json\n"})
    assert import_graph(tmp_path, ["pkg"]) == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": set()}
    _write(tmp_path, {"pkg/a.py": "from pkg import b, B\n"})  # B: a name of pkg's __init__
    assert import_graph(tmp_path, ["pkg"])["pkg.a"] == {"pkg", "pkg.b"}
    assert cycles(import_graph(tmp_path, ["pkg"])) == []
