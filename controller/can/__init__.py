"""CAN contract of the controller: DBC codec, E2E protection (CRC-8 + alive counter), input monitoring."""

from controller.can.codec import CONTROLLER_NODE, CanCodec, DecodedFrame, MessageSpec, RawFrame, SignalSpec
from controller.can.errors import (
    CanFrameError,
    CrcError,
    DbcContractError,
    DlcError,
    FrameTypeError,
    NotFiniteError,
    RxFault,
    SignalRangeError,
    SignalSetError,
    UnknownFrameError,
)
from controller.can.monitor import InputMonitor, MonitorConfig, RxStatus

__all__ = [
    "CONTROLLER_NODE",
    "CanCodec",
    "CanFrameError",
    "CrcError",
    "DbcContractError",
    "DecodedFrame",
    "DlcError",
    "FrameTypeError",
    "InputMonitor",
    "MessageSpec",
    "MonitorConfig",
    "NotFiniteError",
    "RawFrame",
    "RxFault",
    "RxStatus",
    "SignalRangeError",
    "SignalSetError",
    "SignalSpec",
    "UnknownFrameError",
]
