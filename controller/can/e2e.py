"""End-to-end protection of every frame: CRC-8 SAE J1850 and a 4-bit alive counter.

Layout (see the DBC's global comment): byte 0 is the CRC, bits 8..11 the alive counter.
The CRC runs over the message's 16-bit data ID (low byte, high byte) and then payload
bytes 1..7, so a frame that is intact but carries another message's ID fails the check.
Parameters are those of CRC-8/SAE-J1850 (AUTOSAR Crc_CalculateCRC8): poly 0x1D,
init 0xFF, final XOR 0xFF, check value 0x4B over b"123456789".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MODULO = 16
CRC_BYTE = 0
COUNTER_SHIFT = 8


def _crc8_table(poly: int) -> bytes:
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


_TABLE = _crc8_table(CRC8_POLY)
# Two bytes a step: _PAIRS[(crc ^ a) << 8 | b] = the register after a, then b. 64 KiB, built in
# a few ms; the 100 Hz loop checks or computes about ten frame CRCs a tick.
_PAIRS = bytes(_TABLE[_TABLE[x] ^ y] for x in range(256) for y in range(256))


def crc8_update(crc: int, data: bytes | bytearray | memoryview) -> int:
    """Feed `data` into a running (un-finalised) CRC register."""
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of `data`."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def crc_start(data_id: int) -> int:
    """Register state after the data ID; computed once per message, reused for every frame."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID must be a 16-bit value, got {data_id}")
    return crc8_update(CRC8_INIT, data_id.to_bytes(2, "little"))


def frame_crc(start: int, frame: bytes | bytearray) -> int:
    """CRC of an 8-byte frame (its byte 0 excluded), given the message's `crc_start`."""
    pairs = _PAIRS
    _, b1, b2, b3, b4, b5, b6, b7 = frame
    crc = pairs[(pairs[(pairs[(start ^ b1) << 8 | b2] ^ b3) << 8 | b4] ^ b5) << 8 | b6]
    return _TABLE[crc ^ b7] ^ CRC8_XOR_OUT


_TABLE_NP = np.frombuffer(_TABLE, dtype=np.uint8)


def frame_crc_many(start: int, frames: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """`frame_crc` of frames[N, 8] at once (the log replay's diff)."""
    crc = np.full(frames.shape[0], start, dtype=np.uint8)
    for k in range(1, 8):
        crc = _TABLE_NP[crc ^ frames[:, k]]
    return crc ^ np.uint8(CRC8_XOR_OUT)


def next_counter(counter: int) -> int:
    return (counter + 1) % COUNTER_MODULO
