"""Modes: the transition table of docs/safety.md, read from the document and checked row by row
through the whole safety layer, plus invariants over random tick sequences. The hand-back's
own rules (rate, tolerance, time limit) are in test_handback.py."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.safety import (
    Envelope,
    FaultFlags,
    Mode,
    ModeConfig,
    ModeMachine,
    SafetyLayer,
    SafetyOutput,
    ShieldParams,
    SteerLimitsConfig,
)

DOC = Path(__file__).resolve().parents[3] / "docs" / "safety.md"
HEADER = "| from | armed | healthy | fault | intervene | engage_ok | handed_back | to |"
COLUMNS = ("armed", "healthy", "fault", "intervene", "engage_ok", "handed_back")
N = 3  # recovery_ticks in these tests
HANDBACK_MAX = 4  # handback_max_ticks in these tests
VX = 10.0  # bound 0.252 rad with the default limits
INSIDE, OUTSIDE = 0.0, 0.4  # measured angles inside / outside the envelope at VX
AWAY_RAD = 0.1  # a driver's angle this far from the last command: not handed back (tolerance 0.008)
INFO_BITS = ("ENGAGE_BLOCKED", "HANDBACK")  # informational bits a row's "to" may name


def read_table() -> list[dict[str, str]]:
    lines = DOC.read_text().splitlines()
    start = lines.index(HEADER) + 2  # skip the header and the |---| line
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows.append(dict(zip(("from", *COLUMNS, "to"), cells, strict=True)))
    return rows


TABLE = read_table()


def make_layer() -> SafetyLayer:
    env = Envelope(SteerLimitsConfig().build(), 0.01)
    modes = ModeConfig(recovery_ticks=N, handback_max_ticks=HANDBACK_MAX).build()
    return SafetyLayer(env, modes, ShieldParams(enabled=False, q_margin=0.0, q_tie=0.0, grid_points=3))


def tick(
    layer: SafetyLayer,
    *,
    armed: bool,
    intervene: bool = False,
    fault: bool = False,
    engage_ok: bool = True,
    handed_back: bool = True,
    fault_source: str = "service",
) -> SafetyOutput:
    """fault_source: how a fault arrives: a bit from the service, or a NaN the layer finds itself.
    handed_back: the target (the driver's angle when not intervening) is the last command, or
    AWAY_RAD from it."""
    last = layer._shaper.last_rad if layer.mode is Mode.ACTIVE else None
    target = 0.0 if last is None else last if handed_back else last + AWAY_RAD
    return layer.update(
        armed=armed,
        intervene=intervene,
        faults=FaultFlags.INPUT_TIMEOUT if fault and fault_source == "service" else FaultFlags.NONE,
        measured_angle_rad=math.nan if fault and fault_source == "measured" else INSIDE if engage_ok else OUTSIDE,
        vx_mps=math.nan if fault and fault_source == "speed" else VX,
        target_angle_rad=math.nan if fault and fault_source == "target" else target,
    )


FAULT_SOURCES = {
    "service": FaultFlags.INPUT_TIMEOUT,
    "target": FaultFlags.NONFINITE_OUTPUT,
    "measured": FaultFlags.INPUT_INVALID,
    "speed": FaultFlags.INPUT_INVALID,
}


# Ways to reach each (mode, does the next healthy tick complete N healthy ticks?) pre-state.
def _off_fresh(layer: SafetyLayer) -> None:
    pass


def _off_counting(layer: SafetyLayer) -> None:
    for _ in range(N - 1):
        tick(layer, armed=False)


def _off_long(layer: SafetyLayer) -> None:
    for _ in range(5 * N):
        tick(layer, armed=False)


def _standby(layer: SafetyLayer) -> None:
    for _ in range(N):
        tick(layer, armed=True)


def _active(layer: SafetyLayer) -> None:
    for _ in range(N):
        tick(layer, armed=True, intervene=True)


def _active_handing_back(layer: SafetyLayer) -> None:
    _active(layer)
    for _ in range(HANDBACK_MAX - 1):  # the next tick is the last one the time limit allows
        assert tick(layer, armed=True, handed_back=False).faults == FaultFlags.HANDBACK


def _fault_fresh(layer: SafetyLayer) -> None:
    _active(layer)
    tick(layer, armed=True, intervene=True, fault=True)


def _fault_recovering(layer: SafetyLayer) -> None:
    _fault_fresh(layer)
    for _ in range(N - 1):
        tick(layer, armed=True, intervene=True)


def _fault_while_off(layer: SafetyLayer) -> None:
    tick(layer, armed=False, fault=True)
    for _ in range(N - 1):
        tick(layer, armed=False)


PRE_STATES: dict[tuple[str, bool], list[Callable[[SafetyLayer], None]]] = {
    ("OFF", False): [_off_fresh],
    ("OFF", True): [_off_counting, _off_long],
    ("STANDBY", True): [_standby],
    ("ACTIVE", True): [_active, _active_handing_back],
    ("FAULT", False): [_fault_fresh],
    ("FAULT", True): [_fault_recovering, _fault_while_off],
}


def _matches(cell: str, value: bool) -> bool:
    return cell == "–" or cell == ("yes" if value else "no")


def _matching_rows(mode: str, values: dict[str, bool]) -> list[dict[str, str]]:
    return [r for r in TABLE if r["from"] == mode and all(_matches(r[c], values[c]) for c in COLUMNS)]


def _cases() -> list[tuple[str, bool, dict[str, bool]]]:
    out = []
    for (mode, healthy), _ in PRE_STATES.items():
        for armed, fault, intervene, engage_ok, handed_back in itertools.product((False, True), repeat=5):
            values = dict(armed=armed, healthy=healthy, fault=fault, intervene=intervene, engage_ok=engage_ok,
                          handed_back=handed_back)  # fmt: skip
            out.append((mode, healthy, values))
    return out


def test_table_is_read_and_well_formed() -> None:
    assert len(TABLE) >= 20
    allowed = {"yes", "no", "–"}
    for row in TABLE:
        assert row["from"] in Mode.__members__, row
        to_mode, *extra = row["to"].split(" + ")
        assert to_mode in Mode.__members__ and set(extra) <= set(INFO_BITS), row
        assert all(row[c] in allowed for c in COLUMNS), row
        if row["fault"] == "yes":
            assert row["to"] == "FAULT", row


@pytest.mark.parametrize(("mode", "healthy", "values"), _cases())
def test_every_reachable_case_has_exactly_one_row(mode: str, healthy: bool, values: dict[str, bool]) -> None:
    rows = _matching_rows(mode, values)
    assert len(rows) == 1, (mode, values, rows)


def test_every_row_is_reachable() -> None:
    used = {id(_matching_rows(mode, values)[0]) for mode, _, values in _cases()}
    assert used == {id(r) for r in TABLE}


@pytest.mark.parametrize(("mode", "healthy", "values"), _cases())
@pytest.mark.parametrize("fault_source", sorted(FAULT_SOURCES))
def test_documented_transition(mode: str, healthy: bool, values: dict[str, bool], fault_source: str) -> None:
    (row,) = _matching_rows(mode, values)
    to_mode, *extra = row["to"].split(" + ")
    for setup in PRE_STATES[(mode, healthy)]:
        layer = make_layer()
        setup(layer)
        assert layer.mode is Mode[mode], setup.__name__
        out = tick(
            layer,
            armed=values["armed"],
            intervene=values["intervene"],
            fault=values["fault"],
            engage_ok=values["engage_ok"],
            handed_back=values["handed_back"],
            fault_source=fault_source,
        )
        assert out.mode is Mode[to_mode], (setup.__name__, row)
        assert out.active is (out.mode is Mode.ACTIVE)
        for name in INFO_BITS:
            assert bool(out.faults & FaultFlags[name]) is (name in extra), (setup.__name__, row, name)
        if values["fault"]:
            assert out.faults & FAULT_SOURCES[fault_source]


def test_recovery_needs_exactly_n_healthy_ticks_and_arming() -> None:
    layer = make_layer()
    _fault_fresh(layer)
    for _ in range(N - 1):
        assert tick(layer, armed=True, intervene=True).mode is Mode.FAULT
    tick(layer, armed=True, fault=True)  # a fault in the middle restarts the count
    for _ in range(N - 1):
        assert tick(layer, armed=True, intervene=True).mode is Mode.FAULT
    assert tick(layer, armed=True, intervene=True).mode is Mode.ACTIVE
    # without arming, the same recovery ends in OFF
    layer = make_layer()
    _fault_fresh(layer)
    for _ in range(N - 1):
        tick(layer, armed=False)
    assert tick(layer, armed=False).mode is Mode.OFF
    assert tick(layer, armed=True, intervene=True).mode is Mode.ACTIVE  # healthy long enough already


def test_startup_needs_n_healthy_ticks() -> None:
    layer = make_layer()
    modes = [tick(layer, armed=True, intervene=True).mode for _ in range(N + 1)]
    assert modes == [Mode.OFF] * (N - 1) + [Mode.ACTIVE, Mode.ACTIVE]


def test_latched_faults_are_reported_until_fault_is_left() -> None:
    layer = make_layer()
    _active(layer)
    out = layer.update(
        armed=True,
        intervene=True,
        faults=FaultFlags.DEADLINE_OVERRUN,
        measured_angle_rad=0.0,
        vx_mps=VX,
        target_angle_rad=0.0,
    )
    assert out.faults == FaultFlags.DEADLINE_OVERRUN
    for _ in range(N - 1):
        out = tick(layer, armed=True, intervene=True)
        assert out.mode is Mode.FAULT and out.faults == FaultFlags.DEADLINE_OVERRUN
    out = tick(layer, armed=True, intervene=True)
    assert out.mode is Mode.ACTIVE and out.faults == FaultFlags.NONE


def test_unnamed_fault_bits_are_faults() -> None:
    machine = ModeMachine(ModeConfig(recovery_ticks=1).build())
    machine.step(armed=True, intervene=True, faults=FaultFlags.NONE, engage_ok=True, at_driver=False)
    assert machine.mode is Mode.ACTIVE
    assert machine.step(armed=True, intervene=True, faults=FaultFlags(1 << 20), engage_ok=True, at_driver=False) is Mode.FAULT
    for info in (FaultFlags.SHIELD_ACTIVE, FaultFlags.HANDBACK):
        assert machine.step(armed=True, intervene=True, faults=info, engage_ok=True, at_driver=False) is Mode.ACTIVE


FAULT_BITS = st.sampled_from(
    [FaultFlags.NONE] * 6
    + [FaultFlags.INPUT_TIMEOUT, FaultFlags.MODEL_ERROR, FaultFlags.SHIELD_ACTIVE, FaultFlags(1 << 20)]
)
# armed, intervene, faults, engage_ok, at_driver (mostly not: hand-backs that run to the time limit)
TICK = st.tuples(st.booleans(), st.booleans(), FAULT_BITS, st.booleans(), st.sampled_from([False] * 3 + [True]))


@given(recovery_ticks=st.integers(1, 6), handback_max=st.integers(1, 5), ticks=st.lists(TICK, max_size=200))
def test_no_path_reaches_active_without_arming_and_n_healthy_ticks(
    recovery_ticks: int, handback_max: int, ticks: list[tuple[bool, bool, FaultFlags, bool, bool]]
) -> None:
    machine = ModeMachine(ModeConfig(recovery_ticks=recovery_ticks, handback_max_ticks=handback_max).build())
    healthy_run = 0  # consecutive ticks without a fault bit, counted here
    handback_run = 0  # consecutive ACTIVE ticks without intervention, counted here
    latched = FaultFlags.NONE
    prev = Mode.OFF
    for armed, intervene, faults, engage_ok, at_driver in ticks:
        real = FaultFlags(int(faults) & ~int(FaultFlags.SHIELD_ACTIVE | FaultFlags.ENGAGE_BLOCKED))
        healthy_run = 0 if real else healthy_run + 1
        mode = machine.step(armed=armed, intervene=intervene, faults=faults, engage_ok=engage_ok, at_driver=at_driver)
        if real:
            assert mode is Mode.FAULT
        if mode in (Mode.STANDBY, Mode.ACTIVE):
            assert armed and healthy_run >= recovery_ticks
        if mode is Mode.ACTIVE:
            assert (intervene and (prev is Mode.ACTIVE or engage_ok)) or (prev is Mode.ACTIVE and not at_driver)
        if mode is Mode.FAULT and not real:
            assert prev is Mode.FAULT and healthy_run < recovery_ticks
        if mode is Mode.OFF:
            assert not armed or healthy_run < recovery_ticks
        # and the converse: healthy ticks do lead where the table says
        recovering = prev is Mode.FAULT and healthy_run < recovery_ticks
        if not real and not recovering:
            if not armed or healthy_run < recovery_ticks:
                assert mode is Mode.OFF
            else:
                blend = intervene and (prev is Mode.ACTIVE or engage_ok)
                hand_back = not intervene and prev is Mode.ACTIVE and not at_driver and handback_run < handback_max
                assert mode is (Mode.ACTIVE if blend or hand_back else Mode.STANDBY)
        handback_run = handback_run + 1 if mode is Mode.ACTIVE and not intervene else 0
        assert machine.handing_back is (handback_run > 0) and machine.handback_ticks == handback_run
        if mode is Mode.FAULT:
            latched = (latched if prev is Mode.FAULT else FaultFlags.NONE) | real
        else:
            latched = FaultFlags.NONE
        assert machine.latched == latched
        prev = mode
