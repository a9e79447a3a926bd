"""Mutation testing of the safety-critical code (issue 13): can the tests catch a broken gate?

    PYTHONPATH=$PWD python -m tools.mutation [--config tools/mutation.toml] [--jobs 2] [--report out.json]

What is mutated and the kill-rate gate are data in tools/mutation.toml (file globs, so new
code is picked up). Each mutant is one single-point change of the AST of one file, from this
operator set:

- CMP   comparison flips: < <-> <=, > <-> >=, == <-> !=, is <-> is not, in <-> not in
- NEG   negated conditions: the test of if / while / a conditional expression / assert
        becomes `not (test)`; and <-> or; `not x` -> x
- DROP  dropped checks and statements: an if statement, a raise, an assert, a call statement,
        an augmented assignment or an assignment to an attribute becomes `pass`
- OFF   off-by-one: an integer constant n -> n + 1 and n - 1
- CONST changed constants: a non-zero float c -> 0.0 and 2c; True <-> False
- MINMAX swapped min/max: min <-> max, math.floor <-> math.ceil, abs(x) -> x
- ARITH + <-> - (binary)

Not mutated: docstrings and other strings, imports, annotations, `__all__`/`__slots__`, the
arguments of pydantic `Field(...)` (configuration defaults and validation bounds), the members
of enumerations (contract values: Mode and SbwStatus are checked against the DBC at start-up,
the fault bits against docs/safety.md by a test) and lines marked `# pragma: no mutate`.

Each mutant runs against only the tests whose coverage reaches the mutated lines (per-test
coverage contexts of one run of the configured tests), fastest first and as many as fit
`test_budget_s` of their CPU time measured in that run (tools/mutation_cputime.py: not the wall
clock, which the load on shared cores stretches; conservative: a mutant only a slower test would
kill counts as survived), stopping at the first failure (pytest -x), hypothesis derandomised, under a timeout: in a forked child of a process
that collected the tests once, with the mutated function's code swapped in place, or, where a
code swap cannot express the mutant (a class attribute, a changed closure), in a fresh
interpreter that imports the project with the mutated module in place. Killed:
a test failed, errored or the run timed out. Survived: all passed, or no test reaches the line.
The kill rate is killed / (mutants - listed equivalent mutants), per file and in all; below
`min_kill_rate` the command exits 1. Each listed equivalent mutant carries its reason; one
that is killed or no longer generated is reported (exit 1: the list must stay honest).
"""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import fnmatch
import glob
import importlib.abc
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "tools" / "mutation.toml"

_CMP_SWAP = {
    ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In,
}
_CMP_TEXT = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
    ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in",
}
_SKIP_NAMES = {"__all__", "__slots__"}
_ENUM_BASES = {"Enum", "IntEnum", "IntFlag", "Flag", "StrEnum"}


@dataclasses.dataclass(frozen=True)
class Mutant:
    file: str  # relative to the repository root
    index: int  # position in the file's walk (to apply it)
    line: int
    end_line: int
    where: str  # qualified name of the enclosing function or class, or <module>
    operator: str  # CMP, NEG, DROP, OFF, CONST, MINMAX, ARITH
    change: str  # what changes, in source terms
    id: str = ""  # stable across unrelated edits: file:where:operator:change, #k when repeated
    scope: str = "function"  # function, import (a function the import runs), class (attribute), module (constant)


# -- generation -----------------------------------------------------------------------------


def _src(node: ast.AST) -> str:
    text = ast.unparse(node)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_docstring(stmt: ast.stmt) -> bool:
    return isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str)


def _is_field_call(node: ast.AST) -> bool:
    return isinstance(node, ast.Call) and (
        (isinstance(node.func, ast.Name) and node.func.id == "Field")
        or (isinstance(node.func, ast.Attribute) and node.func.attr == "field")
    )


class _Sites(ast.NodeVisitor):
    """Walks a module in a fixed order and yields (node, operator, change, replacement factory)."""

    def __init__(self, source_lines: list[str]) -> None:
        self.lines = source_lines
        self.scope: list[str] = []
        self.kinds: list[str] = []  # "function" / "class" per scope level
        self.sites: list[tuple[ast.AST, str, str, Any, str, str]] = []
        self._skip_depth = 0

    def _where(self) -> str:
        return ".".join(self.scope) or "<module>"

    def _pragma(self, node: ast.AST) -> bool:
        line = getattr(node, "lineno", None)
        return line is not None and "pragma: no mutate" in self.lines[line - 1]

    def add(self, node: ast.AST, operator: str, change: str, make: Any) -> None:
        if self._skip_depth or self._pragma(node):
            return
        kind = "function" if "function" in self.kinds else "class" if self.kinds else "module"
        self.sites.append((node, operator, change, make, self._where(), kind))

    # scopes and skipped regions
    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        self.scope.append(node.name)
        self.kinds.append("function")
        for d in node.args.defaults + node.args.kw_defaults:
            if d is not None:
                self.visit(d)
        self._body(node.body)
        self.scope.pop()
        self.kinds.pop()

    visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        if any(isinstance(b, ast.Name) and b.id in _ENUM_BASES for b in node.bases):
            return  # enumeration values: contract data (checked against the DBC and the docs), not logic
        self.scope.append(node.name)
        self.kinds.append("class")
        self._body(node.body, drop=False)
        self.scope.pop()
        self.kinds.pop()

    def visit_Module(self, node: ast.Module) -> None:
        self._body(node.body, drop=False)

    def _body(self, body: list[ast.stmt], drop: bool = True) -> None:
        for stmt in body:
            if _is_docstring(stmt) or isinstance(stmt, (ast.Import, ast.ImportFrom)):
                continue
            if drop and self._droppable(stmt):
                self.add(stmt, "DROP", f"drop `{_src(stmt).splitlines()[0]}`", lambda n: ast.Pass())
            self.visit(stmt)

    @staticmethod
    def _droppable(stmt: ast.stmt) -> bool:
        if isinstance(stmt, (ast.If, ast.Raise, ast.Assert, ast.AugAssign)):
            return True
        if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Call):
            return True
        return isinstance(stmt, ast.Assign) and all(isinstance(t, (ast.Attribute, ast.Subscript)) for t in stmt.targets)

    def visit_Assign(self, node: ast.Assign) -> None:
        if any(isinstance(t, ast.Name) and t.id in _SKIP_NAMES for t in node.targets):
            return
        self.visit(node.value)

    def visit_AnnAssign(self, node: ast.AnnAssign) -> None:
        if node.value is not None:
            self.visit(node.value)

    def visit_Call(self, node: ast.Call) -> None:
        if _is_field_call(node):
            return  # configuration defaults and bounds
        func = node.func
        swap = {"min": "max", "max": "min"}
        if isinstance(func, ast.Name) and func.id in swap:
            other = swap[func.id]
            self.add(func, "MINMAX", f"{func.id} -> {other} in `{_src(node)}`", lambda n, o=other: ast.Name(o, ast.Load()))
        if isinstance(func, ast.Attribute) and func.attr in ("floor", "ceil"):
            other = "ceil" if func.attr == "floor" else "floor"
            self.add(func, "MINMAX", f"{func.attr} -> {other} in `{_src(node)}`",
                     lambda n, o=other: ast.Attribute(copy.deepcopy(n.value), o, ast.Load()))
        if isinstance(func, ast.Name) and func.id == "abs" and len(node.args) == 1:
            self.add(node, "MINMAX", f"drop abs in `{_src(node)}`", lambda n: copy.deepcopy(n.args[0]))
        self.generic_visit(node)

    def visit_JoinedStr(self, node: ast.JoinedStr) -> None:
        return  # messages

    def visit_Compare(self, node: ast.Compare) -> None:
        for i, op in enumerate(node.ops):
            new = _CMP_SWAP.get(type(op))
            if new is not None:
                self.add(node, "CMP", f"{_CMP_TEXT[type(op)]} -> {_CMP_TEXT[new]} in `{_src(node)}`",
                         lambda n, i=i, new=new: _with_op(n, i, new))
        self.generic_visit(node)

    def visit_BoolOp(self, node: ast.BoolOp) -> None:
        other = ast.Or if isinstance(node.op, ast.And) else ast.And
        name = "and -> or" if isinstance(node.op, ast.And) else "or -> and"
        self.add(node, "NEG", f"{name} in `{_src(node)}`", lambda n, o=other: ast.BoolOp(o(), copy.deepcopy(n.values)))
        self.generic_visit(node)

    def visit_UnaryOp(self, node: ast.UnaryOp) -> None:
        if isinstance(node.op, ast.Not):
            self.add(node, "NEG", f"drop not in `{_src(node)}`", lambda n: copy.deepcopy(n.operand))
        self.generic_visit(node)

    def _negate_test(self, node: ast.AST, kind: str) -> None:
        test = node.test  # type: ignore[attr-defined]
        self.add(test, "NEG", f"negate {kind} `{_src(test)}`", lambda n: ast.UnaryOp(ast.Not(), copy.deepcopy(n)))

    def visit_If(self, node: ast.If) -> None:
        self._negate_test(node, "if")
        self.visit(node.test)
        self._body(node.body)
        self._body(node.orelse)

    def visit_While(self, node: ast.While) -> None:
        self._negate_test(node, "while")
        self.visit(node.test)
        self._body(node.body)
        self._body(node.orelse)

    def visit_For(self, node: ast.For) -> None:
        self.visit(node.iter)
        self._body(node.body)
        self._body(node.orelse)

    def visit_With(self, node: ast.With) -> None:
        for item in node.items:
            self.visit(item.context_expr)
        self._body(node.body)

    def visit_Try(self, node: ast.Try) -> None:
        self._body(node.body)
        for h in node.handlers:
            self._body(h.body)
        self._body(node.orelse)
        self._body(node.finalbody)

    def visit_IfExp(self, node: ast.IfExp) -> None:
        self._negate_test(node, "conditional")
        self.generic_visit(node)

    def visit_Assert(self, node: ast.Assert) -> None:
        self._negate_test(node, "assert")
        self.visit(node.test)

    def visit_BinOp(self, node: ast.BinOp) -> None:
        swap = {ast.Add: (ast.Sub, "+ -> -"), ast.Sub: (ast.Add, "- -> +")}.get(type(node.op))
        if swap is not None:
            self.add(node, "ARITH", f"{swap[1]} in `{_src(node)}`",
                     lambda n, o=swap[0]: ast.BinOp(copy.deepcopy(n.left), o(), copy.deepcopy(n.right)))
        self.generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        v = node.value
        if isinstance(v, bool):
            self.add(node, "CONST", f"{v} -> {not v}", lambda n: ast.Constant(not n.value))
        elif isinstance(v, int):
            self.add(node, "OFF", f"{v} -> {v + 1}", lambda n: ast.Constant(n.value + 1))
            self.add(node, "OFF", f"{v} -> {v - 1}", lambda n: ast.Constant(n.value - 1))
        elif isinstance(v, float) and v != 0.0:
            self.add(node, "CONST", f"{v!r} -> 0.0", lambda n: ast.Constant(0.0))
            self.add(node, "CONST", f"{v!r} -> {2 * v!r}", lambda n: ast.Constant(2 * n.value))


def _with_op(node: ast.Compare, i: int, new: type) -> ast.Compare:
    out = copy.deepcopy(node)
    out.ops[i] = new()
    return out


def _sites(path: Path) -> tuple[ast.Module, list[tuple[ast.AST, str, str, Any, str, str]]]:
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, filename=str(path))
    visitor = _Sites(source.splitlines())
    visitor.visit(tree)
    return tree, visitor.sites


def _import_time_names(tree: ast.Module) -> set[str]:
    """Names the module's own top-level code uses while it is imported (a table built by a
    function): a mutant in such a function changes what was built, which a code swap cannot."""
    names: set[str] = set()
    for stmt in tree.body:
        if not isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Import, ast.ImportFrom)):
            names |= {n.id for n in ast.walk(stmt) if isinstance(n, ast.Name)}
    return names


def generate(path: Path, rel: str) -> list[Mutant]:
    """Every mutant of one file, in a fixed order, each with a stable id."""
    tree, sites = _sites(path)
    at_import = _import_time_names(tree)
    seen: Counter[str] = Counter()
    out = []
    for index, (node, operator, change, _, where, kind) in enumerate(sites):
        key = f"{rel}:{where}:{operator}:{change}"
        seen[key] += 1
        mid = key if seen[key] == 1 else f"{key}#{seen[key]}"
        if kind == "function" and where.split(".")[0] in at_import:
            kind = "import"
        out.append(Mutant(rel, index, node.lineno, getattr(node, "end_lineno", node.lineno) or node.lineno, where,
                          operator, change, mid, kind))
    return out


def mutated_code(path: Path, index: int) -> Any:
    """The compiled module with mutant `index` applied (line numbers as in the file)."""
    tree, sites = _sites(path)
    node, _, _, make, _, _ = sites[index]
    replacement = make(node)
    ast.copy_location(replacement, node)
    _Replace(node, replacement).visit(tree)
    ast.fix_missing_locations(tree)
    return compile(tree, str(path), "exec")


class _Replace(ast.NodeTransformer):
    def __init__(self, target: ast.AST, replacement: ast.AST) -> None:
        self.target, self.replacement = target, replacement

    def visit(self, node: ast.AST) -> Any:
        if node is self.target:
            return self.replacement
        return super().visit(node)


# -- configuration --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config:
    files: tuple[str, ...]
    tests: tuple[str, ...]
    min_kill_rate: float
    timeout_s: float
    test_budget_s: float
    equivalent: dict[str, str]  # mutant id -> reason


def load_config(path: Path) -> Config:
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    files: list[str] = []
    for target in raw["targets"]:
        for pattern in target["files"]:
            for f in sorted(glob.glob(str(ROOT / pattern))):
                rel = str(Path(f).relative_to(ROOT))
                if not any(fnmatch.fnmatch(rel, x) for x in target.get("exclude", [])) and rel not in files:
                    files.append(rel)
    if not files:
        raise SystemExit(f"{path}: the targets match no file")
    equivalent = {e["id"]: e["reason"] for e in raw.get("equivalent", [])}
    if any(not r.strip() for r in equivalent.values()):
        raise SystemExit(f"{path}: every equivalent mutant needs its reason")
    return Config(tuple(files), tuple(raw["tests"]), float(raw["min_kill_rate"]), float(raw["timeout_s"]),
                  float(raw["test_budget_s"]), equivalent)


# -- which tests reach which line -----------------------------------------------------------


@dataclasses.dataclass
class Coverage:
    lines: dict[str, dict[int, set[str]]]  # file -> line -> test node ids that executed it
    durations_s: dict[str, float]  # test node id -> its CPU time in the coverage run

    budget_s: float = math.inf  # of the coverage run's test CPU time per mutant
    _reach_cache: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)

    def _reach(self, file: str) -> dict[str, int]:
        """Per test, how many lines of `file` it executes."""
        if file not in self._reach_cache:
            count: Counter[str] = Counter()
            for tests in self.lines[file].values():
                count.update(tests)
            self._reach_cache[file] = dict(count)
        return self._reach_cache[file]

    def tests_for(self, m: Mutant) -> list[str]:
        """The tests that reach the mutant's lines, fastest first, as many as fit the budget (at
        least one). A line executed only at import (a module or class constant: no test context)
        is reached by every test of its file."""
        by_line = self.lines[m.file]
        tests = set().union(*(by_line.get(line, set()) for line in range(m.line, m.end_line + 1)))
        if not tests:  # executed only at import (or the file has no test-time lines): its file's tests
            tests = set().union(*by_line.values()) or set(self.durations_s)
        # first the tests named after the mutated class or function (wire_gate for WireGate), then
        # the most specific ones (reaching the fewest lines of the file: its unit tests), fastest first
        reach = self._reach(m.file)
        names = {_norm(part) for part in m.where.split(".") if part != "<module>" and len(_norm(part)) > 3}
        ordered = sorted(tests, key=lambda t: (not any(n in _norm(t) for n in names), reach.get(t, 0) > 40,
                                               self.durations_s.get(t, 1.0), t))
        chosen, spent = [], 0.0
        for t in ordered:
            spent += self.durations_s.get(t, 1.0)
            if chosen and spent > self.budget_s:
                break
            chosen.append(t)
        return chosen


def _norm(name: str) -> str:
    return name.replace("_", "").lower()


def coverage_map(config: Config, files: tuple[str, ...], jobs: int, workdir: Path) -> Coverage:
    """One run of the configured tests with per-test coverage contexts, split over `jobs` processes;
    each test's CPU time (tools/mutation_cputime.py: the budget's choice does not shrink with the load)."""
    from coverage import CoverageData

    test_files = sorted({str(p.relative_to(ROOT)) for t in config.tests for p in _test_files(ROOT / t)})
    rc = workdir / "coveragerc"
    rc.write_text("[run]\ninclude =\n" + "".join(f"    {ROOT / f}\n" for f in files), encoding="utf-8")
    procs = []
    for i in range(jobs):
        chunk = test_files[i::jobs]
        if not chunk:
            continue
        data, times = workdir / f"coverage.{i}", workdir / f"cputime.{i}.json"
        env = dict(os.environ, COVERAGE_FILE=str(data), PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1",
                   REACHSTEER_MUTATION_CPUTIME=str(times))  # fmt: skip
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", "-o", "addopts=",
               "-p", "tools.mutation_cputime", f"--cov={ROOT / 'controller'}", f"--cov-config={rc}",
               "--cov-context=test", "--cov-report=", *chunk]  # fmt: skip
        procs.append((subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT),
                      data, times))
    lines: dict[str, dict[int, set[str]]] = {f: defaultdict(set) for f in files}
    durations: dict[str, float] = {}
    for proc, data, times in procs:
        log = proc.communicate()[0].decode(errors="replace")
        if proc.returncode != 0:
            raise SystemExit(f"the unmutated tests fail (exit {proc.returncode}); fix them first:\n{log[-3000:]}")
        cov = CoverageData(basename=str(data))
        cov.read()
        for f in files:
            for line, contexts in (cov.contexts_by_lineno(str(ROOT / f)) or {}).items():
                lines[f][line].update(c.rsplit("|", 1)[0] for c in contexts if c)
                lines[f].setdefault(line, set())
        durations.update(json.loads(times.read_text(encoding="utf-8")))
    by_node = {node: durations.get(node, 1.0) for per_line in lines.values() for tests in per_line.values()
               for node in tests}  # fmt: skip
    return Coverage(lines, by_node, config.test_budget_s)


def _test_files(path: Path) -> Iterator[Path]:
    if path.is_file():
        yield path
    else:
        yield from sorted(path.rglob("test_*.py"))


# -- running one mutant ---------------------------------------------------------------------
#
# Fast path: this process collects the tests once (inside a pytest session, with the project
# imported); each mutant runs in a forked child that swaps the mutated function's code object
# in place (or rebinds a mutated module constant in every project module that imported it)
# and runs the selected test items. Mutants a code swap cannot express (a class attribute, a
# change of a function's free variables) take the slow path: a fresh interpreter imports the
# project with the mutated module in place and runs pytest on them.


class _Unpatchable(Exception):
    pass


def _patch_in_place(m: Mutant) -> None:
    """Swap the mutant into the imported project: the code (and defaults) of the function that
    contains it, or a module constant rebound in every project module that imported it."""
    module_name = m.file[:-3].replace("/", ".")
    module = sys.modules[module_name]
    ns: dict[str, Any] = {"__name__": module_name, "__file__": str(ROOT / m.file)}
    exec(mutated_code(ROOT / m.file, m.index), ns)
    parts = m.where.split(".") if m.where != "<module>" else []
    if not parts:  # a module-level constant: rebind what differs, also where it was imported by name
        for name, new in ns.items():
            old = module.__dict__.get(name, _MISSING)
            if name.startswith("__") or isinstance(new, (type, type(sys), type(_patch_in_place))):
                continue
            if old is _MISSING or _differs(old, new):
                for mod in list(sys.modules.values()):
                    if getattr(mod, "__name__", "").startswith("controller") and getattr(mod, name, _MISSING) is old:
                        setattr(mod, name, new)
        return
    old_obj, new_obj = module.__dict__[parts[0]], ns[parts[0]]
    if isinstance(old_obj, type):
        if len(parts) < 2:
            raise _Unpatchable("a class attribute")
        old_obj, new_obj = old_obj.__dict__.get(parts[1]), new_obj.__dict__.get(parts[1])
    old_fn, new_fn = _function(old_obj), _function(new_obj)
    if old_fn is None or new_fn is None:
        raise _Unpatchable(f"{m.where} is not a plain function")
    try:
        old_fn.__code__ = new_fn.__code__
    except ValueError as exc:  # free variables changed
        raise _Unpatchable(str(exc)) from None
    old_fn.__defaults__, old_fn.__kwdefaults__ = new_fn.__defaults__, new_fn.__kwdefaults__


_MISSING = object()


def _differs(old: Any, new: Any) -> bool:
    try:
        return bool(type(old) is not type(new) or old != new)
    except Exception:  # noqa: BLE001  (arrays and the like: compare by identity of content)
        return repr(old) != repr(new)


def _function(obj: Any) -> Any:
    if isinstance(obj, (staticmethod, classmethod)):
        obj = obj.__func__
    elif isinstance(obj, property):
        obj = obj.fget
    return obj if isinstance(obj, type(_function)) else None


def _slow_child_main(file: str, index: int, tests: list[str]) -> int:
    """`--run-one`: a fresh interpreter, the mutated module in place before anything imports it."""
    fd = os.open(os.devnull, os.O_WRONLY)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    path = ROOT / file
    sys.meta_path.insert(0, _MutantFinder(file[:-3].replace("/", "."), path, mutated_code(path, index)))
    _hypothesis_profile()
    import pytest

    return int(pytest.main(["-x", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", "-p", "no:cov",
                            "-o", "addopts=", "--rootdir", str(ROOT), *tests]))


def _hypothesis_profile() -> None:
    from hypothesis import settings

    settings.register_profile("mutation", derandomize=True, database=None, deadline=None, print_blob=False)
    settings.load_profile("mutation")


class _MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, module: str, path: Path, code: Any) -> None:
        self.module, self.path, self.code = module, path, code

    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001
        if fullname != self.module:
            return None
        return importlib.util.spec_from_loader(fullname, self, origin=str(self.path))

    def create_module(self, spec):  # noqa: ANN001
        return None

    def exec_module(self, module) -> None:  # noqa: ANN001
        module.__file__ = str(self.path)
        exec(self.code, module.__dict__)


@dataclasses.dataclass
class Result:
    mutant: Mutant
    status: str  # killed, survived, timeout, no_tests
    seconds: float
    tests: int
    path: str = "fast"  # fast (code swap in a fork), fresh (fork before the project is imported) or slow


_UNPATCHABLE_EXIT = 97


class _Loop:
    """pytest plugin: replaces the test loop by the mutation loop (the items are collected once)."""

    def __init__(self, mutants: list[Mutant], cov: Coverage, timeout_s: float, jobs: int, progress: bool) -> None:
        self.mutants, self.cov, self.timeout_s, self.jobs, self.progress = mutants, cov, timeout_s, jobs, progress
        self.results: list[Result] = []

    def pytest_runtestloop(self, session) -> bool:  # noqa: ANN001
        from _pytest.runner import runtestprotocol
        from tqdm import tqdm

        items = {item.nodeid: item for item in session.items}
        queue: list[tuple[Mutant, list[str], str]] = [(m, self.cov.tests_for(m), "fast") for m in self.mutants]
        running: dict[Any, tuple[Mutant, float, list[str], str]] = {}
        bar = tqdm(total=len(queue), desc="mutants", unit="mutant", disable=not self.progress, file=sys.stderr)
        while queue or running:
            while queue and len(running) < self.jobs:
                m, tests, path = queue.pop(0)
                if not tests:
                    self.results.append(Result(m, "no_tests", 0.0, 0))
                    bar.update()
                    continue
                if path == "fast":
                    selected = [items[t] for t in tests if t in items]
                    sys.stdout.flush()
                    sys.stderr.flush()
                    pid = os.fork()
                    if pid == 0:
                        _fast_child(m, selected, runtestprotocol)
                    running[pid] = (m, time.monotonic(), tests, path)
                else:
                    proc = subprocess.Popen(
                        [sys.executable, "-m", "tools.mutation", "--run-one", m.file, str(m.index), *tests],
                        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    running[proc] = (m, time.monotonic(), tests, path)
            time.sleep(0.002)
            for (m, _, tests, path), code, elapsed in _finished(running, self.timeout_s):
                if code == _UNPATCHABLE_EXIT and path == "fast":
                    queue.insert(0, (m, tests, "slow"))
                    continue
                self.results.append(Result(m, _status(code), elapsed, len(tests), path))
                bar.update()
        bar.close()
        return True


def _fast_child(m: Mutant, selected: list[Any], runtestprotocol: Any) -> None:
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        try:
            _patch_in_place(m)
        except _Unpatchable:
            os._exit(_UNPATCHABLE_EXIT)
        for i, item in enumerate(selected):
            nxt = selected[i + 1] if i + 1 < len(selected) else None
            if any(r.failed for r in runtestprotocol(item, log=False, nextitem=nxt)):
                os._exit(1)
        os._exit(0)
    except BaseException:  # noqa: BLE001  (a mutant that breaks the test machinery is killed)
        os._exit(3)


def _poll(handle: Any) -> int | None:
    if isinstance(handle, int):
        done, status = os.waitpid(handle, os.WNOHANG)
        return os.waitstatus_to_exitcode(status) if done else None
    return handle.poll()


def _finished(running: dict[Any, Any], timeout_s: float) -> list[tuple[Any, int | None, float]]:
    """The children in `running` (handle -> entry, entry[1] its start time) that exited or ran past
    timeout_s, removed from it, the latter killed: (entry, exit code or None, seconds)."""
    out = []
    for handle, entry in list(running.items()):
        code = _poll(handle)
        elapsed = time.monotonic() - entry[1]
        if code is None and elapsed <= timeout_s:
            continue
        del running[handle]
        if code is None:
            _kill(handle)
        out.append((entry, code, elapsed))
    return out


def _status(code: int | None) -> str:
    return "timeout" if code is None else "survived" if code == 0 else "killed"


def _kill(handle: Any) -> None:
    if isinstance(handle, int):
        os.kill(handle, signal.SIGKILL)
        os.waitpid(handle, 0)
    else:
        handle.kill()
        handle.wait()


def run_fresh(mutants: list[Mutant], cov: Coverage, config: Config, jobs: int, progress: bool = True) -> list[Result]:
    """Class-attribute mutants (a code swap cannot express them): each in a child forked from this
    process before it imported the project, the mutated module in place, pytest on its tests."""
    from tqdm import tqdm

    assert not any(n == "controller" or n.startswith("controller.") for n in sys.modules), "project imported"
    import pytest  # noqa: F401  (shared by the children)

    _hypothesis_profile()
    results: list[Result] = []
    queue = [(m, cov.tests_for(m)) for m in mutants]
    running: dict[int, tuple[Mutant, float, int]] = {}
    bar = tqdm(total=len(queue), desc="class-attribute mutants", unit="mutant", disable=not progress, file=sys.stderr)
    while queue or running:
        while queue and len(running) < jobs:
            m, tests = queue.pop(0)
            if not tests:
                results.append(Result(m, "no_tests", 0.0, 0, "fresh"))
                bar.update()
                continue
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                try:
                    os._exit(_slow_child_main(m.file, m.index, tests))
                except BaseException:  # noqa: BLE001
                    os._exit(3)
            running[pid] = (m, time.monotonic(), len(tests))
        time.sleep(0.002)
        for (m, _, n), code, elapsed in _finished(running, config.timeout_s):
            results.append(Result(m, _status(code), elapsed, n, "fresh"))
            bar.update()
    bar.close()
    return results


def run_all(mutants: list[Mutant], cov: Coverage, config: Config, jobs: int, progress: bool = True) -> list[Result]:
    """Collect the configured tests once in this process, then run every mutant."""
    import pytest

    _hypothesis_profile()
    loop = _Loop(mutants, cov, config.timeout_s, jobs, progress)
    tests = sorted({t.split("::")[0] for per in cov.lines.values() for ts in per.values() for t in ts})
    rc = pytest.main(["-q", "-s", "-p", "no:cacheprovider", "-p", "no:xdist", "-p", "no:cov", "-o", "addopts=",
                      "--rootdir", str(ROOT), *tests], plugins=[loop])
    if rc not in (0, 5) and not loop.results:
        raise SystemExit(f"collecting the tests failed (pytest exit {rc})")
    return loop.results


# -- report ---------------------------------------------------------------------------------


def summarise(results: list[Result], config: Config) -> dict[str, Any]:
    per_file: dict[str, Counter[str]] = {f: Counter() for f in config.files}
    generated = {r.mutant.id for r in results}
    for r in results:
        status = r.status
        if r.mutant.id in config.equivalent:
            status = "equivalent" if status in ("survived", "no_tests") else "equivalent_but_killed"
        per_file[r.mutant.file][status] += 1
    table = {}
    for f, c in per_file.items():
        killed = c["killed"] + c["timeout"]
        considered = killed + c["survived"] + c["no_tests"] + c["equivalent_but_killed"]
        table[f] = {**c, "mutants": sum(c.values()), "kill_rate": (killed + c["equivalent_but_killed"]) / considered
                    if considered else 1.0}
    killed = sum(v.get("killed", 0) + v.get("timeout", 0) + v.get("equivalent_but_killed", 0) for v in table.values())
    considered = sum(v["mutants"] - v.get("equivalent", 0) for v in table.values())
    return {
        "per_file": table,
        "mutants": len(results),
        "killed": killed,
        "non_equivalent": considered,
        "kill_rate": killed / considered if considered else 1.0,
        "survivors": [dataclasses.asdict(r.mutant) | {"status": r.status} for r in results
                      if r.status in ("survived", "no_tests") and r.mutant.id not in config.equivalent],
        "equivalent_killed": sorted(r.mutant.id for r in results
                                    if r.mutant.id in config.equivalent and r.status in ("killed", "timeout")),
        "equivalent_stale": sorted(set(config.equivalent) - generated),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--report", type=Path, help="write the full result as JSON here")
    p.add_argument("--file", action="append", help="only these target files (a quick look; the gate needs all)")
    p.add_argument("--list", action="store_true", help="list the mutants and exit")
    p.add_argument("--run-one", nargs="+", metavar=("FILE", "INDEX"), help=argparse.SUPPRESS)  # the slow path
    args = p.parse_args(argv)
    if args.run_one:
        return _slow_child_main(args.run_one[0], int(args.run_one[1]), args.run_one[2:])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    config = load_config(args.config)
    files = [f for f in config.files if not args.file or f in args.file]
    mutants = [m for f in files for m in generate(ROOT / f, f)]
    if args.list:
        for m in mutants:
            print(f"{m.file}:{m.line} {m.operator:6} {m.id}")
        print(f"{len(mutants)} mutants in {len(files)} files")
        return 0
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mutation-") as tmp:
        cov = coverage_map(config, tuple(files), args.jobs, Path(tmp))
    t_cov = time.monotonic() - t0
    fresh = ("class", "import")
    results = run_fresh([m for m in mutants if m.scope in fresh], cov, config, args.jobs)
    results += run_all([m for m in mutants if m.scope not in fresh], cov, config, args.jobs)
    wall = time.monotonic() - t0
    summary = summarise(results, dataclasses.replace(config, files=tuple(files)))
    summary |= {"wall_s": round(wall, 1), "coverage_run_s": round(t_cov, 1), "jobs": args.jobs,
                "operators": dict(Counter(m.operator for m in mutants)),
                "paths": dict(Counter(r.path for r in results))}
    if args.report:
        args.report.write_text(json.dumps(summary | {"results": [dataclasses.asdict(r.mutant) | {
            "status": r.status, "seconds": round(r.seconds, 2), "tests": r.tests, "path": r.path} for r in results]},
            indent=1))
    print(f"{'file':42} {'mutants':>7} {'killed':>6} {'timeout':>7} {'survived':>8} {'no tests':>8} {'equiv':>5} {'kill rate':>9}")
    for f, v in summary["per_file"].items():
        print(f"{f:42} {v['mutants']:7} {v.get('killed', 0):6} {v.get('timeout', 0):7} {v.get('survived', 0):8} "
              f"{v.get('no_tests', 0):8} {v.get('equivalent', 0):5} {100 * v['kill_rate']:8.1f}%")
    print(f"all: {summary['killed']} of {summary['non_equivalent']} non-equivalent mutants killed = "
          f"{100 * summary['kill_rate']:.1f} % (gate {100 * config.min_kill_rate:.0f} %), {len(config.equivalent)} "
          f"listed equivalent; {wall:.0f} s wall ({t_cov:.0f} s coverage), {args.jobs} jobs")
    for s in summary["survivors"]:
        print(f"SURVIVED {s['file']}:{s['line']} [{s['status']}] {s['id']}")
    for i in summary["equivalent_killed"]:
        print(f"LISTED AS EQUIVALENT BUT KILLED (remove it from the list): {i}")
    if not args.file:
        for i in summary["equivalent_stale"]:
            print(f"LISTED AS EQUIVALENT BUT NOT GENERATED (stale, remove it): {i}")
    bad_list = summary["equivalent_killed"] or (not args.file and summary["equivalent_stale"])
    return 0 if summary["kill_rate"] >= config.min_kill_rate and not bad_list else 1


if __name__ == "__main__":
    raise SystemExit(main())
