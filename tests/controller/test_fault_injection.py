"""Fault injection: every public method of the monitor, the networks' inference and the safety
layer, broken in turn. `Controller.update()` must return every tick, and the command frame on
the bus must be inactive with a fault bit (within the input timeout where the broken method
only stops inputs arriving). The list of methods is read from the classes, so a new public
method is injected too."""

from __future__ import annotations

import inspect

import pytest

from controller.can.monitor import InputMonitor
from controller.models import Inference
from controller.safety import FaultFlags, SafetyLayer
from tests.controller.test_loop import RECOVERY, config, models  # noqa: F401  (fixture)
from tests.controller.vehicle import Rig

# After a broken rx() the inputs stop counting: inactive once they time out (5 cycles, then one tick).
TICKS_TO_INACTIVE = 7


def _public(cls: type) -> list[str]:
    return sorted(n for n, v in inspect.getmembers(cls) if not n.startswith("_") and (callable(v) or isinstance(v, property)))


TARGETS = (
    [("monitor", n) for n in _public(InputMonitor)]
    + [("inference", n) for n in _public(Inference)]
    + [("safety", n) for n in _public(SafetyLayer) if n != "from_config"]  # a constructor
)


def _owner(rig: Rig, which: str):
    return {"monitor": rig.ctl.monitor, "inference": rig.ctl.inference, "safety": rig.ctl.safety}[which]


def test_the_lists_are_not_empty() -> None:
    # guard against a refactor that hides every method: the parametrisation would pass vacuously
    assert {"rx", "tick", "values", "valid", "status"} <= {n for w, n in TARGETS if w == "monitor"}
    assert {"vh", "qh", "qh_grid", "policy", "set_state"} <= {n for w, n in TARGETS if w == "inference"}
    assert "update" in {n for w, n in TARGETS if w == "safety"}


@pytest.mark.parametrize(("which", "name"), TARGETS)
def test_a_broken_method_never_makes_update_raise(models, monkeypatch, which: str, name: str) -> None:  # noqa: F811
    rig = Rig(models, config())
    try:
        assert rig.run(RECOVERY + 3)[-1].active  # intervening before the fault
        owner = _owner(rig, which)
        attr = inspect.getattr_static(type(owner), name)

        def broken(*a, **k):
            raise RuntimeError(f"injected: {which}.{name}")

        if isinstance(attr, property):
            monkeypatch.setattr(type(owner), name, property(broken))
        else:
            monkeypatch.setattr(owner, name, broken)
        commands, statuses = [], []
        # Phase 1: healthy traffic. Phase 2: the steer-by-wire feedback stops as well, so the
        # methods only a faulty tick calls (fault(), status() for the log) are reached too.
        for phase in (1, 2):
            if phase == 2:
                rig.vehicle.silent = {"SBW_Feedback"}
            for _ in range(TICKS_TO_INACTIVE):
                out = rig.tick()  # must not raise
                assert out is not None
                commands.append(rig.decoded("REACHSTEER_Command")[-1])
                statuses.append(rig.decoded("REACHSTEER_Status")[-1])
            # Every tick sent its command frame; the last is inactive and its status carries a fault bit.
            assert len(rig.decoded("REACHSTEER_Command")) == RECOVERY + 3 + phase * TICKS_TO_INACTIVE
            if phase == 1 and commands[0]["cmd_active"]:
                # a method a healthy tick calls makes the very first tick inactive; the others are
                # only called on a fault path (phase 2) or on the receive path
                assert (which, name) in CONDITIONAL, (which, name)
                continue
            assert commands[-1]["cmd_active"] == 0 and commands[-1]["gamma"] == 0, (phase, commands[-1])
            assert statuses[-1]["fault_bits"] & REAL, (phase, statuses[-1])
    finally:
        monkeypatch.undo()
        rig.close()


REAL = 0xFFFF & ~int(FaultFlags.HANDBACK | FaultFlags.POLICY_FALLBACK | FaultFlags.SHIELD_ACTIVE | FaultFlags.ENGAGE_BLOCKED)
# Methods a healthy tick does not call: rx (the receive path: its failure shows as an input
# timeout), fault (only for an invalid input), status (only to log a new fault); the layer's
# mode and shield_batch_size (start-up and tests).
CONDITIONAL = {("monitor", "rx"), ("monitor", "fault"), ("monitor", "status"), ("safety", "mode"),
               ("safety", "shield_batch_size")}
