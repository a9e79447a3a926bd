"""DBC-driven codec: received `can.Message` -> SI values, SI values -> `can.Message`.

Built once from the DBC. Everything a frame needs at run time (E2E start state, raw
limits, enumeration sets, scaling, each signal's shift and mask) is precomputed, so a decode
is one dict lookup, a shift and mask per signal of the 64-bit frame word (every signal is
Intel, none overlaps: checked on load) and a pass of integer comparisons. Limits are compared
in the raw (integer) domain, which is exact: a value on the DBC limit is never rejected
by a rounding error. Scaling is applied only here; callers see SI values.
"""

from __future__ import annotations

import functools
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, NamedTuple

import can
import cantools
import numpy as np
from numpy.typing import NDArray
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal

from controller.can import e2e
from controller.can.errors import (
    CrcError,
    DbcContractError,
    DlcError,
    FrameTypeError,
    NotFiniteError,
    SignalRangeError,
    SignalSetError,
    UnknownFrameError,
)

CONTROLLER_NODE = "REACHSTEER"
FRAME_LENGTH = 8
E2E_SIGNALS = ("crc", "counter")
_RAW_TOLERANCE = 1e-6  # raw LSBs; absorbs float error when a DBC limit is an exact multiple of the scale


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One payload signal. `raw_min`/`raw_max` are the DBC's physical limits in raw units."""

    name: str
    unit: str
    scale: float
    offset: float
    minimum: float
    maximum: float
    raw_min: int
    raw_max: int
    choices: Mapping[int, str]  # enumeration labels; empty when the signal is numeric
    is_integer: bool  # scale 1 and offset 0: decoded as int (flags, enumerations, counts)
    comment: str


@dataclass(frozen=True, slots=True)
class MessageSpec:
    name: str
    frame_id: int
    sender: str
    receivers: frozenset[str]
    cycle_time_s: float
    data_id: int
    signals: Mapping[str, SignalSpec]  # payload signals in DBC order, without crc and counter
    comment: str
    _dbc: DbcMessage = field(repr=False, compare=False)
    _crc_start: int = field(repr=False, compare=False)
    # (name, raw_min, raw_max, allowed raw set or None, scale, offset, is_integer) per signal
    _checks: tuple[tuple[str, int, int, frozenset[int] | None, float, float, bool], ...] = field(
        repr=False, compare=False
    )
    # (name, start bit, mask, sign bit or 0) per signal, crc and counter included, in DBC order
    _layout: tuple[tuple[str, int, int, int], ...] = field(repr=False, compare=False)
    # (start bit, mask) per payload signal, in the order of _checks
    _packing: tuple[tuple[int, int], ...] = field(repr=False, compare=False)


class RawFrame(NamedTuple):
    """A frame that passed the frame-type, DLC and CRC checks; signals still raw."""

    spec: MessageSpec
    counter: int
    raw: dict[str, int]


class DecodedFrame(NamedTuple):
    name: str
    counter: int
    values: dict[str, float]  # SI values of the payload signals (ints for integer signals)


def _signal_spec(message: DbcMessage, signal: DbcSignal) -> SignalSpec:
    where = f"{message.name}.{signal.name}"
    if signal.byte_order != "little_endian":
        raise DbcContractError(f"{where}: only Intel (little-endian) signals are supported")
    if signal.is_float:
        raise DbcContractError(f"{where}: IEEE float signals are not supported (integer raw values only)")
    if signal.is_multiplexer or signal.multiplexer_ids:
        raise DbcContractError(f"{where}: multiplexed signals are not supported")
    bits_min = -(1 << (signal.length - 1)) if signal.is_signed else 0
    bits_max = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
    scale, offset = float(signal.scale), float(signal.offset)
    if scale <= 0.0:
        raise DbcContractError(f"{where}: scale must be positive, got {scale}")
    if signal.minimum is None or signal.maximum is None:
        raise DbcContractError(f"{where}: the DBC must give a [min|max] range")
    minimum, maximum = float(signal.minimum), float(signal.maximum)
    raw_min = math.ceil((minimum - offset) / scale - _RAW_TOLERANCE)
    raw_max = math.floor((maximum - offset) / scale + _RAW_TOLERANCE)
    if not bits_min <= raw_min <= raw_max <= bits_max:
        raise DbcContractError(
            f"{where}: range [{minimum}, {maximum}] does not fit {signal.length} "
            f"{'signed' if signal.is_signed else 'unsigned'} bits at scale {scale}"
        )
    choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
    for raw in choices:
        if not raw_min <= raw <= raw_max:
            raise DbcContractError(f"{where}: enumeration value {raw} lies outside the range")
    return SignalSpec(
        name=signal.name,
        unit=signal.unit or "",
        scale=scale,
        offset=offset,
        minimum=minimum,
        maximum=maximum,
        raw_min=raw_min,
        raw_max=raw_max,
        choices=MappingProxyType(choices),
        is_integer=scale == 1.0 and offset == 0.0,
        comment=signal.comment or "",
    )


def _check_e2e_layout(message: DbcMessage) -> None:
    for name, start, length in (("crc", 0, 8), ("counter", e2e.COUNTER_SHIFT, 4)):
        try:
            s = message.get_signal_by_name(name)
        except KeyError:
            raise DbcContractError(f"{message.name}: E2E signal {name!r} missing") from None
        if (s.start, s.length, s.is_signed, s.scale, s.offset, s.byte_order) != (
            start, length, False, 1, 0, "little_endian"
        ):
            raise DbcContractError(f"{message.name}.{name}: must be unsigned Intel bits {start}..{start + length - 1}")


def _message_spec(message: DbcMessage, nodes: frozenset[str]) -> MessageSpec:
    name = message.name
    if message.is_extended_frame or message.is_fd or message.is_container:
        raise DbcContractError(f"{name}: only classic CAN frames with 11-bit IDs are supported")
    if message.length != FRAME_LENGTH:
        raise DbcContractError(f"{name}: length must be {FRAME_LENGTH} bytes, got {message.length}")
    if message.is_multiplexed():
        raise DbcContractError(f"{name}: multiplexed messages are not supported")
    if len(message.senders) != 1 or message.senders[0] not in nodes:
        raise DbcContractError(f"{name}: needs exactly one sender among the DBC nodes, got {message.senders}")
    if not message.cycle_time:
        raise DbcContractError(f"{name}: GenMsgCycleTime missing or 0")
    data_id_attr = message.dbc.attributes.get("E2E_DataID") if message.dbc else None
    if data_id_attr is None or not 0 < int(data_id_attr.value) <= 0xFFFF:
        raise DbcContractError(f"{name}: E2E_DataID attribute missing or not in 1..65535")
    _check_e2e_layout(message)
    signals = {
        s.name: _signal_spec(message, s) for s in message.signals if s.name not in E2E_SIGNALS
    }
    data_id = int(data_id_attr.value)
    return MessageSpec(
        name=name,
        frame_id=message.frame_id,
        sender=message.senders[0],
        receivers=frozenset(message.receivers),
        cycle_time_s=message.cycle_time / 1000.0,
        data_id=data_id,
        signals=MappingProxyType(signals),
        comment=message.comment or "",
        _dbc=message,
        _crc_start=e2e.crc_start(data_id),
        _checks=tuple(
            (s.name, s.raw_min, s.raw_max, frozenset(s.choices) if s.choices else None, s.scale, s.offset, s.is_integer)
            for s in signals.values()
        ),
        _layout=tuple(
            (s.name, s.start, (1 << s.length) - 1, 1 << (s.length - 1) if s.is_signed else 0) for s in message.signals
        ),
        _packing=tuple((s.start, (1 << s.length) - 1) for s in message.signals if s.name not in E2E_SIGNALS),
    )


@functools.lru_cache(maxsize=8)
def _load_contract(path: str, text: bytes) -> tuple[tuple[MessageSpec, ...], frozenset[str]]:
    """The checked message specs and node names of a DBC file. Parsed once per content, not per
    modification time and size (rsync -a, tar and cp -p keep the time; an edit may keep the
    size): a log replay builds a codec at every restart it finds, and a parse costs about
    10 ms, reading and comparing the file some microseconds. The specs are immutable, so
    codecs can share them."""
    string = io.TextIOWrapper(io.BytesIO(text), encoding="cp1252", errors="replace").read()  # as load_file opens a .dbc
    try:
        db = cantools.database.load_string(string, database_format="dbc", strict=True)
    except cantools.database.UnsupportedDatabaseFormatError as exc:
        raise DbcContractError(f"{path}: {exc}") from exc
    nodes = frozenset(n.name for n in db.nodes)
    specs = tuple(_message_spec(m, nodes) for m in db.messages)
    data_ids = [s.data_id for s in specs]
    if len(set(data_ids)) != len(data_ids):
        raise DbcContractError("E2E_DataID values must be unique per message")
    return specs, nodes


class CanCodec:
    """Decoder and encoder for every frame of the DBC contract.

    `tx_names`/`tx_ids` are the frames `node` (default: the controller) sends, taken
    from the DBC's senders; the controller transmits nothing else. Each codec instance
    keeps its own alive counter per message for `encode`.
    """

    def __init__(self, dbc_path: str | Path | None = None, node: str = CONTROLLER_NODE) -> None:
        if dbc_path is None:
            from controller.resources import dbc_path as default_dbc_path

            dbc_path = default_dbc_path()
        self.dbc_path = Path(dbc_path)
        try:
            text = self.dbc_path.read_bytes()
        except OSError as exc:
            raise DbcContractError(f"{self.dbc_path}: {exc}") from exc
        specs, nodes = _load_contract(str(self.dbc_path), text)
        if node not in nodes:
            raise DbcContractError(f"node {node!r} is not defined in {self.dbc_path} (nodes: {sorted(nodes)})")
        self.node = node
        self.messages: Mapping[str, MessageSpec] = MappingProxyType({s.name: s for s in specs})
        self._by_id: dict[int, MessageSpec] = {s.frame_id: s for s in specs}
        self.tx_names: frozenset[str] = frozenset(s.name for s in specs if s.sender == node)
        self.tx_ids: frozenset[int] = frozenset(s.frame_id for s in specs if s.sender == node)
        self.rx_names: frozenset[str] = frozenset(s.name for s in specs if node in s.receivers)
        self._tx_counter: dict[str, int] = {s.name: 0 for s in specs}

    # -- lookup -------------------------------------------------------------------------

    def lookup(self, arbitration_id: int) -> MessageSpec | None:
        """The message with this 11-bit ID, or None for an ID the DBC does not define."""
        return self._by_id.get(arbitration_id)

    def spec(self, name: str) -> MessageSpec:
        try:
            return self.messages[name]
        except KeyError:
            raise UnknownFrameError(f"no message {name!r} in {self.dbc_path.name}") from None

    # -- receive ------------------------------------------------------------------------

    def unpack(self, msg: can.Message) -> RawFrame:
        """Frame-type, DLC and CRC checks; raw signal values. Raises a CanFrameError subclass."""
        if msg.is_error_frame:
            raise FrameTypeError(f"0x{msg.arbitration_id:X}", "error frame")
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None:
            raise UnknownFrameError(f"ID 0x{msg.arbitration_id:X} is not in {self.dbc_path.name}")
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            kind = "extended-ID" if msg.is_extended_id else "remote" if msg.is_remote_frame else "CAN FD"
            raise FrameTypeError(spec.name, f"{kind} frame; the contract uses classic 11-bit data frames")
        data = msg.data
        if msg.dlc != FRAME_LENGTH or data is None or len(data) != FRAME_LENGTH:
            raise DlcError(spec.name, f"DLC {msg.dlc} with {0 if data is None else len(data)} data bytes, expected {FRAME_LENGTH}")
        expected = e2e.frame_crc(spec._crc_start, data)
        if data[e2e.CRC_BYTE] != expected:
            raise CrcError(spec.name, f"CRC 0x{data[e2e.CRC_BYTE]:02X}, expected 0x{expected:02X}", "crc")
        word = int.from_bytes(data, "little")
        raw: dict[str, int] = {}
        for sig_name, start, mask, sign in spec._layout:
            r = (word >> start) & mask
            raw[sig_name] = r - ((r & sign) << 1)  # two's complement of a signed signal
        return RawFrame(spec, raw["counter"], raw)

    @staticmethod
    def to_physical(frame: RawFrame) -> dict[str, float]:
        """Range/enumeration checks in the raw domain, then scaling to SI. Raises SignalRangeError."""
        raw = frame.raw
        values: dict[str, float] = {}
        for name, lo, hi, allowed, scale, offset, is_integer in frame.spec._checks:
            r = raw[name]
            if allowed is not None:
                if r not in allowed:
                    raise SignalRangeError(frame.spec.name, f"raw {r} is not a defined value {sorted(allowed)}", name)
            elif r < lo or r > hi:
                raise SignalRangeError(
                    frame.spec.name, f"raw {r} = {r * scale + offset:g} outside [{lo * scale + offset:g}, {hi * scale + offset:g}]", name
                )
            values[name] = r if is_integer else r * scale + offset
        return values

    def decode(self, msg: can.Message) -> DecodedFrame:
        """All stateless checks, then SI values. Raises UnknownFrameError or a CanFrameError subclass."""
        frame = self.unpack(msg)
        return DecodedFrame(frame.spec.name, frame.counter, self.to_physical(frame))

    def decode_many(
        self, name: str, frames: NDArray[np.uint8]
    ) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.bool_]]:
        """`decode` of N frames of message `name` at once, for logs: frames[N, 8] payloads whose
        frame type and DLC the caller checked. Returns the SI values of every payload signal
        (float64; meaningless where the frame fails) and which frames pass the checks `decode`
        makes (CRC, raw limits, enumerations). The same arithmetic as `decode`, so the same values."""
        spec = self.spec(name)
        data = np.ascontiguousarray(frames, dtype=np.uint8).reshape(-1, FRAME_LENGTH)
        ok = e2e.frame_crc_many(spec._crc_start, data) == data[:, e2e.CRC_BYTE]
        word = data.view("<u8")[:, 0]
        layout = {n: (start, mask, sign) for n, start, mask, sign in spec._layout}
        values: dict[str, NDArray[np.float64]] = {}
        for sig, lo, hi, allowed, scale, offset, is_integer in spec._checks:
            start, mask, sign = layout[sig]
            r = ((word >> np.uint64(start)) & np.uint64(mask)).astype(np.int64)
            if sign:
                r -= (r & sign) << 1  # two's complement
            ok &= np.isin(r, sorted(allowed)) if allowed is not None else (r >= lo) & (r <= hi)
            values[sig] = r.astype(np.float64) if is_integer else r * scale + offset
        return values, ok

    # -- transmit -----------------------------------------------------------------------

    def encode(
        self,
        name: str,
        values: Mapping[str, float],
        *,
        counter: int | None = None,
        saturate: bool = False,
    ) -> can.Message:
        """Frame `name` from SI `values` (exactly its payload signals), with alive counter and CRC.

        The counter is this codec's next one for the message unless `counter` is given
        (fault injection in the simulator); an explicit counter leaves the sequence alone.
        Out-of-range values raise SignalRangeError unless `saturate` (telemetry only) clips
        them to the DBC range; NaN/Inf always raise NotFiniteError.
        """
        spec = self.spec(name)
        if values.keys() != spec.signals.keys():
            missing = sorted(spec.signals.keys() - values.keys())
            unknown = sorted(values.keys() - spec.signals.keys())
            raise SignalSetError(f"{name}: missing signals {missing}, unknown signals {unknown}")
        sequenced = counter is None
        if sequenced:
            counter = self._tx_counter[name]
        elif not (isinstance(counter, int) and 0 <= counter < e2e.COUNTER_MODULO):
            raise ValueError(f"{name}: alive counter must be an int in 0..15, got {counter!r}")
        word = counter << e2e.COUNTER_SHIFT  # the CRC byte stays 0 until computed below
        for (sig_name, lo, hi, allowed, scale, offset, _), (start, mask) in zip(spec._checks, spec._packing):
            value = values[sig_name]
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise SignalRangeError(name, f"{value!r} is not a number", sig_name) from None
            if not math.isfinite(value):
                raise NotFiniteError(name, f"{value} is not finite", sig_name)
            r = round((value - offset) / scale)
            if allowed is not None:
                if r not in allowed:
                    raise SignalRangeError(name, f"{value:g} is not a defined value {sorted(allowed)}", sig_name)
            elif r < lo or r > hi:
                if not saturate:
                    raise SignalRangeError(
                        name, f"{value:g} outside [{lo * scale + offset:g}, {hi * scale + offset:g}]", sig_name
                    )
                r = lo if r < lo else hi
            word |= (r & mask) << start  # every raw value fits its bits (range-checked)
        data = bytearray(word.to_bytes(FRAME_LENGTH, "little"))
        data[e2e.CRC_BYTE] = e2e.frame_crc(spec._crc_start, data)
        if sequenced:  # only a frame actually produced consumes a counter value
            self._tx_counter[name] = e2e.next_counter(counter)
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, dlc=FRAME_LENGTH, data=data)
