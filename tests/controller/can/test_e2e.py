import pytest
from hypothesis import given, strategies as st

from controller.can import CanCodec, e2e
from tests.controller.can.frames import crc8_sae_j1850_bitwise


def test_check_value():
    assert e2e.crc8_sae_j1850(b"123456789") == 0x4B


# Test vectors of CRC-8 SAE J1850 from the AUTOSAR CRC library specification.
@pytest.mark.parametrize(
    ("data_hex", "crc"),
    [
        ("00000000", 0x59),
        ("F20183", 0x37),
        ("0FAA0055", 0x79),
        ("00FF5511", 0xB8),
        ("332255AABBCCDDEEFF", 0xCB),
        ("926B55", 0x8C),
        ("FFFFFFFF", 0x74),
    ],
)
def test_autosar_vectors(data_hex, crc):
    assert e2e.crc8_sae_j1850(bytes.fromhex(data_hex)) == crc


@given(st.binary(max_size=64))
def test_table_matches_bitwise_reference(data):
    assert e2e.crc8_sae_j1850(data) == crc8_sae_j1850_bitwise(data)


@given(st.integers(1, 0xFFFF), st.binary(min_size=8, max_size=8))
def test_frame_crc_covers_data_id_then_bytes_1_to_7(data_id, frame):
    reference = crc8_sae_j1850_bitwise(data_id.to_bytes(2, "little") + frame[1:])
    assert e2e.frame_crc(e2e.crc_start(data_id), frame) == reference


@given(st.integers(1, 0xFFFF), st.binary(min_size=8, max_size=8))
def test_every_single_bit_error_in_the_payload_is_detected(data_id, frame):
    start = e2e.crc_start(data_id)
    good = e2e.frame_crc(start, frame)
    for bit in range(8, 64):
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert e2e.frame_crc(start, flipped) != good


def test_dbc_data_ids_never_collide():
    """A frame that is intact but sent under another message's ID must fail the CRC, whatever
    the payload: CRC-8 is linear, so this holds iff the two data IDs give different CRCs on one payload."""
    specs = list(CanCodec().messages.values())
    for payload in (bytes(8), bytes(range(8)), b"\xff" * 8):
        crcs = {s.name: e2e.frame_crc(e2e.crc_start(s.data_id), payload) for s in specs}
        assert len(set(crcs.values())) == len(specs), crcs


def test_counter_wraps_mod_16():
    seq = [0]
    for _ in range(20):
        seq.append(e2e.next_counter(seq[-1]))
    assert seq[:17] == list(range(16)) + [0]


@pytest.mark.parametrize("bad", [-1, 0x10000])
def test_data_id_must_be_16_bit(bad):
    with pytest.raises(ValueError, match="16-bit"):
        e2e.crc_start(bad)


def test_crc_start_accepts_exactly_the_16_bit_data_ids():
    import pytest as _pytest

    from controller.can.e2e import crc_start

    assert crc_start(0) == crc8_update_reference(b"\x00\x00") and crc_start(0xFFFF) == crc8_update_reference(b"\xff\xff")
    for bad in (-1, 0x10000):
        with _pytest.raises(ValueError, match="16-bit"):
            crc_start(bad)


def crc8_update_reference(data: bytes) -> int:
    """The un-finalised register after `data` from init 0xFF, bit by bit (independent of the table)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def test_crc8_table_is_the_bitwise_polynomial_division():
    from controller.can import e2e as e

    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        assert e._TABLE[byte] == reg
    assert len(e._TABLE) == 256 and len(e._PAIRS) == 65536
