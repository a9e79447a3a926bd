"""Fault codes of received frames and the errors of the CAN codec.

`RxFault` is the single vocabulary for "what is wrong with this input": the codec's
exceptions carry one, the input monitor reports one per message, and the controller
maps them to its status fault bits and logs.
"""

from __future__ import annotations

from enum import IntEnum


class RxFault(IntEnum):
    NONE = 0
    NO_DATA = 1  # not yet `recovery_frames` accepted frames since start
    TIMEOUT = 2  # no accepted frame within timeout_cycles x cycle time
    FRAME_TYPE = 3  # extended, remote, error or CAN FD frame on a classic 11-bit ID
    DLC = 4
    CRC = 5
    COUNTER_REPEAT = 6
    COUNTER_JUMP = 7
    COUNTER_LIMIT = 8  # too many counter errors: invalid until good again for recovery_frames
    RANGE = 9  # raw value outside the DBC range or not a defined enumeration value
    NOT_FINITE = 10  # NaN or Inf given to the encoder
    PLAUSIBILITY = 11
    TX_ID_CONFLICT = 12  # another node sends one of the monitoring node's own IDs


class CanFrameError(ValueError):
    """A frame (received or to be sent) that breaks the CAN contract."""

    fault: RxFault = RxFault.NONE

    def __init__(self, message_name: str, detail: str, signal: str | None = None) -> None:
        self.message_name = message_name
        self.signal = signal
        where = f"{message_name}.{signal}" if signal else message_name
        super().__init__(f"{where}: {detail}")


class FrameTypeError(CanFrameError):
    fault = RxFault.FRAME_TYPE


class DlcError(CanFrameError):
    fault = RxFault.DLC


class CrcError(CanFrameError):
    fault = RxFault.CRC


class SignalRangeError(CanFrameError):
    fault = RxFault.RANGE


class NotFiniteError(CanFrameError):
    fault = RxFault.NOT_FINITE


class SignalSetError(ValueError):
    """encode() got missing or unknown signal names."""


class UnknownFrameError(LookupError):
    """A frame ID or name that the DBC does not define."""


class DbcContractError(ValueError):
    """The DBC file breaks an assumption the codec relies on (layout, E2E, attributes)."""
