"""The fault bits are a contract (the status frame's fault_bits): the code's FaultFlags against the
table in docs/safety.md, bit by bit, and the informational set."""

from __future__ import annotations

import re
from pathlib import Path

from controller.safety import INFORMATIONAL, FaultFlags, fault_bits

DOC = Path(__file__).resolve().parents[3] / "docs" / "safety.md"


def _doc_table() -> dict[str, int]:
    text = DOC.read_text(encoding="utf-8")
    section = text[text.index("## Fault bits"):]
    rows = re.findall(r"^\| (\d+) \| ([A-Z_]+) \|", section, flags=re.M)
    return {name: int(bit) for bit, name in rows}


def test_every_fault_bit_is_where_the_documentation_says() -> None:
    table = _doc_table()
    assert len(table) >= 14
    assert {f.name: f.value.bit_length() - 1 for f in FaultFlags if f.value} == table
    assert all(f.value == 1 << (f.value.bit_length() - 1) for f in FaultFlags if f.value)  # one bit each
    assert FaultFlags.NONE == 0


def test_the_informational_bits_are_exactly_those_the_documentation_names() -> None:
    assert INFORMATIONAL == FaultFlags.HANDBACK | FaultFlags.POLICY_FALLBACK | FaultFlags.SHIELD_ACTIVE | FaultFlags.ENGAGE_BLOCKED
    assert fault_bits(INFORMATIONAL) == FaultFlags.NONE
    assert fault_bits(0xFFFF) == FaultFlags(0xFFFF & ~int(INFORMATIONAL))  # unnamed bits stay faults
    assert int(fault_bits(1 << 10)) == 1 << 10
