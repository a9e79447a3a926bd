"""Fault bits of the controller status frame.

One bit per cause, so the test engineer reads why the controller let go. Every bit
except the informational ones sends the mode machine to FAULT (command inactive:
the steer-by-wire follows the driver). The values are the DBC contract: 16 bits.
"""

from __future__ import annotations

from enum import IntFlag


class FaultFlags(IntFlag):
    NONE = 0
    INPUT_TIMEOUT = 1 << 0  # a required input message is older than its timeout
    INPUT_INVALID = 1 << 1  # counter, CRC, range, plausibility or NaN/inf on a required input
    MODEL_ERROR = 1 << 2  # an ONNX run raised or returned the wrong shape
    NONFINITE_OUTPUT = 1 << 3  # a network output, gamma or the blended target is NaN/inf
    DEADLINE_OVERRUN = 1 << 4  # a tick missed its 10 ms deadline
    ENVELOPE_REJECT = 1 << 5  # the final gate rejected the command about to be sent
    ACTUATOR_FAULT = 1 << 6  # the steer-by-wire reports that it cannot follow a command
    SEND_ERROR = 1 << 7  # the bus raised on sending a controller frame
    CONFIG = 1 << 8  # the runtime lacks something the configuration requires (e.g. shield without Q_h)
    INTERNAL_ERROR = 1 << 9  # an unexpected exception inside the tick (logged with its message)
    # Informational: reported, never a reason for FAULT.
    HANDBACK = 1 << 12  # ACTIVE after the intervention ended: the command returns to the driver's angle
    POLICY_FALLBACK = 1 << 13  # the policy's output was not finite: u_m is the argmin of Q_h over the grid
    SHIELD_ACTIVE = 1 << 14  # the CARS shield replaced the blended target this tick
    ENGAGE_BLOCKED = 1 << 15  # intervention wanted, but the measured angle is outside the envelope


INFORMATIONAL = (
    FaultFlags.HANDBACK | FaultFlags.POLICY_FALLBACK | FaultFlags.SHIELD_ACTIVE | FaultFlags.ENGAGE_BLOCKED
)


def fault_bits(flags: FaultFlags | int) -> FaultFlags:
    """The bits that mean FAULT: all but the informational ones, including bits this enum does not name.

    (IntFlag's own ~ would drop unnamed bits, turning an unknown fault into no fault.)
    """
    return FaultFlags(int(flags) & ~int(INFORMATIONAL))
