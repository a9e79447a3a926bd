"""The mutation runner's operators and its mutant application (tools/mutation.py), on a toy module."""

from __future__ import annotations

import textwrap
from pathlib import Path

from tools.mutation import DEFAULT_CONFIG, generate, load_config, mutated_code

TOY = textwrap.dedent('''\
    """Docstring: never mutated."""
    from pydantic import Field

    LIMIT = 2.5


    def f(a, b):
        """Also not."""
        if a < b and not a:
            return min(a, b) + 1
        x = Field(3, ge=1, description="config: not mutated")
        return abs(a)  # pragma: no mutate
    ''')


def _toy(tmp_path: Path) -> Path:
    path = tmp_path / "toy.py"
    path.write_text(TOY, encoding="utf-8")
    return path


def test_each_operator_yields_its_mutants(tmp_path: Path) -> None:
    mutants = generate(_toy(tmp_path), "toy.py")
    changes = {(m.operator, m.change.split(" in ")[0]) for m in mutants}
    assert ("CMP", "< -> <=") in changes
    assert ("NEG", "and -> or") in changes and ("NEG", "drop not") in changes
    assert any(op == "NEG" and c.startswith("negate if") for op, c in changes)
    assert any(op == "DROP" and c.startswith("drop `if a < b") for op, c in changes)
    assert ("MINMAX", "min -> max") in changes
    assert ("ARITH", "+ -> -") in changes
    assert ("OFF", "1 -> 2") in changes and ("OFF", "1 -> 0") in changes
    assert ("CONST", "2.5 -> 0.0") in changes and ("CONST", "2.5 -> 5.0") in changes
    # not mutated: docstrings, Field(...) arguments, the pragma line
    assert not any("3 ->" in c or "Docstring" in c or "abs" in c for _, c in changes)
    assert len({m.id for m in mutants}) == len(mutants)  # ids unique
    assert all(m.id.startswith("toy.py:") for m in mutants)


def test_a_mutant_changes_behaviour_and_keeps_line_numbers(tmp_path: Path) -> None:
    path = _toy(tmp_path)
    mutants = generate(path, "toy.py")
    (swap,) = [m for m in mutants if m.change.startswith("min -> max")]
    ns: dict = {}
    exec(mutated_code(path, swap.index), ns)
    original: dict = {}
    exec(compile(TOY, str(path), "exec"), original)
    assert original["f"](0, 5) == 1 and ns["f"](0, 5) == 6
    assert ns["f"].__code__.co_firstlineno == original["f"].__code__.co_firstlineno
    (const,) = [m for m in mutants if m.change == "2.5 -> 0.0"]
    ns = {}
    exec(mutated_code(path, const.index), ns)
    assert ns["LIMIT"] == 0.0


def test_ids_survive_unrelated_edits(tmp_path: Path) -> None:
    path = _toy(tmp_path)
    before = [m.id for m in generate(path, "toy.py")]
    path.write_text("# a comment\n\n" + TOY, encoding="utf-8")
    assert [m.id for m in generate(path, "toy.py")] == before


def test_the_shipped_config_names_the_safety_critical_code() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    assert {"controller/safety/gate.py", "controller/safety/shaping.py", "controller/can/monitor.py",
            "controller/can/e2e.py", "controller/authority.py"} <= set(cfg.files)
    assert "controller/safety/__init__.py" not in cfg.files
    assert cfg.min_kill_rate == 0.95 and all(reason.strip() for reason in cfg.equivalent.values())
