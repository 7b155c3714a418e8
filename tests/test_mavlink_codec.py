"""Sans-IO tests: the pymavlink codec wrapper, PX4 bytewise params, PX4 custom modes."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmgcs.mavlink import (
    MavlinkCodec,
    Px4Mode,
    custom_mode_parts,
    decode_custom_mode,
    decode_param_value,
    do_set_mode_params,
    encode_custom_mode,
    encode_param_value,
    is_armed,
    mavlink2,
    message_id,
    mode_name,
)
from swarmgcs.mavlink.codec import param_value_bytes

Msg = Any
INT32, REAL32 = mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32


def heartbeat() -> Msg:
    return mavlink2.MAVLink_heartbeat_message(2, 12, 29, Px4Mode.AUTO_LOITER.custom_mode, 3, 3)


def px4() -> MavlinkCodec:
    return MavlinkCodec(1, 1)


# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------
def test_round_trip_ids_sequence_and_fields() -> None:
    tx, rx = px4(), MavlinkCodec()
    frames = [tx.encode(heartbeat()) for _ in range(3)]
    msgs = rx.decode(b"".join(frames))  # several frames in one datagram
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] * 3
    assert [m.get_seq() for m in msgs] == [0, 1, 2]
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 1) for m in msgs)
    assert msgs[0].custom_mode == 50593792 and msgs[0].base_mode == 29
    assert frames[0][0] == 0xFD  # MAVLink 2
    assert rx.stats.rx_messages == 3 and rx.stats.rx_bad == 0
    assert tx.stats.tx_messages == 3 and tx.stats.tx_bytes == sum(map(len, frames))


def test_sequence_wraps_at_256() -> None:
    tx, rx = px4(), MavlinkCodec()
    seqs = [rx.decode(tx.encode(heartbeat()))[0].get_seq() for _ in range(258)]
    assert seqs[255:] == [255, 0, 1]


def _corrupt_crc(frame: bytes) -> bytes:
    return frame[:-1] + bytes([frame[-1] ^ 0xFF])


GARBAGE = {
    "random": bytes(range(7, 250, 3)),
    "magic-only": b"\xfd",
    "truncated": px4().encode(heartbeat())[:-4],
    "bad-crc": _corrupt_crc(px4().encode(heartbeat())),
    "bad-incompat-flags": b"\xfd\x09\x80" + px4().encode(heartbeat())[3:],
    "huge-length": b"\xfd\xff\x00\x00\x00\x01\x01\x00\x00\x00" + b"\x00" * 20,
    "v1-bad-crc": b"\xfe\x09\x00\x01\x01\x00" + b"\x00" * 9 + b"\x00\x00",
    "zeros": bytes(1000),
}


@pytest.mark.parametrize("junk", list(GARBAGE.values()), ids=list(GARBAGE))
def test_garbage_is_counted_never_raised_and_parser_recovers(junk: bytes) -> None:
    rx = MavlinkCodec()
    assert [m.get_type() for m in rx.decode(junk)] in ([], ["UNKNOWN_0"])
    assert rx.stats.rx_bad >= 1
    good = px4().encode(heartbeat())
    assert [m.get_type() for m in rx.decode(good)] == ["HEARTBEAT"]


def test_valid_frames_around_garbage_in_one_datagram_survive() -> None:
    tx, rx = px4(), MavlinkCodec()
    data = b"\x00\x01junk" + tx.encode(heartbeat()) + b"\x13\x37" + tx.encode(heartbeat())
    assert [m.get_type() for m in rx.decode(data)] == ["HEARTBEAT", "HEARTBEAT"]
    assert rx.stats.rx_bad == 2


def test_stream_mode_reassembles_frames_split_across_chunks() -> None:
    tx, rx = px4(), MavlinkCodec()
    data = tx.encode(heartbeat()) + tx.encode(heartbeat())
    got: list[Msg] = []
    for i in range(0, len(data), 5):
        got += rx.decode(data[i : i + 5], datagram=False)
    assert len(got) == 2 and rx.stats.rx_bad == 0
    # In datagram mode the same split is two truncated datagrams.
    rx2 = MavlinkCodec()
    assert rx2.decode(data[:7]) == [] and rx2.stats.rx_bad == 1


def test_unknown_message_id_is_counted_with_its_real_header() -> None:
    # PX4 v1.16 sends EVENT (410), which the common dialect does not define.
    payload = b"\x01\x02\x03\x04"
    frame = bytes([0xFD, len(payload), 0, 0, 7, 1, 1]) + (410).to_bytes(3, "little") + payload + b"\x00\x00"
    rx = MavlinkCodec()
    [msg] = rx.decode(frame)
    assert msg.get_type() == "UNKNOWN_410"
    assert message_id(msg) == 410 and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    assert rx.stats.unknown_by_id == {410: 1} and rx.stats.rx_bad == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_decode_never_raises_on_arbitrary_bytes(data: bytes) -> None:
    rx = MavlinkCodec()
    rx.decode(data)
    assert [m.get_type() for m in rx.decode(px4().encode(heartbeat()))] == ["HEARTBEAT"]
    stream, tx = MavlinkCodec(), px4()
    stream.decode(data, datagram=False)
    # A stream resynchronises within one maximum frame length (280 bytes) of good data.
    decoded = [m for _ in range(20) for m in stream.decode(tx.encode(heartbeat()), datagram=False)]
    assert len(decoded) >= 5


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 40), st.integers(0, 255))
def test_single_byte_corruption_never_raises(pos: int, value: int) -> None:
    frame = bytearray(px4().encode(heartbeat()))
    frame[pos % len(frame)] = value
    rx = MavlinkCodec()
    out = rx.decode(bytes(frame))
    assert len(out) + rx.stats.rx_bad >= 1  # either still valid, or counted


def test_signing_outgoing_and_verification() -> None:
    key = bytes(range(32))
    tx = MavlinkCodec(1, 1, signing_key=key)
    frame = tx.encode(heartbeat())
    assert frame[2] & 0x01 and len(frame) == 12 + 9 + 13  # header, payload, crc + signature
    strict = MavlinkCodec(signing_key=key, accept_unsigned=lambda msg_id: msg_id == 0)
    [msg] = strict.decode(frame)
    assert msg.get_signed()
    wrong = MavlinkCodec(signing_key=bytes(32), accept_unsigned=lambda msg_id: False)
    assert wrong.decode(tx.encode(heartbeat())) == [] and wrong.stats.rx_bad == 1
    # unsigned COMMAND_ACK rejected by a strict receiver, unsigned HEARTBEAT allowed by its policy
    plain = px4()
    assert strict.decode(plain.encode(mavlink2.MAVLink_command_ack_message(400, 0))) == []
    assert [m.get_type() for m in strict.decode(plain.encode(heartbeat()))] == ["HEARTBEAT"]
    # a receiver without a key accepts signed frames
    assert [m.get_type() for m in MavlinkCodec().decode(tx.encode(heartbeat()))] == ["HEARTBEAT"]
    with pytest.raises(ValueError, match="32 bytes"):
        MavlinkCodec(signing_key=b"short")


def test_codec_rejects_bad_ids() -> None:
    with pytest.raises(ValueError, match="system_id"):
        MavlinkCodec(0, 1)
    with pytest.raises(ValueError, match="component_id"):
        MavlinkCodec(1, 256)


# --------------------------------------------------------------------------------------------
# PX4 bytewise parameter encoding
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("value", "ptype"),
    [(1, INT32), (-1, INT32), (2**31 - 1, INT32), (0x7F800001, INT32), (2.5, REAL32), (-0.0, REAL32)],
    ids=["one", "minus-one", "int-max", "snan-bits", "float", "neg-zero"],
)
def test_param_value_bytewise_round_trip(value: float, ptype: int) -> None:
    raw = encode_param_value(value, ptype)
    assert len(raw) == 4
    assert decode_param_value(raw, ptype) == value


def test_int32_one_travels_as_denormal_float() -> None:
    # docs/px4.md: MAV_SYS_ID = 1 arrives as 1.4e-45 with param_type 6.
    raw = encode_param_value(1, INT32)
    assert struct.unpack("<f", raw)[0] == pytest.approx(1.4e-45, rel=0.01)


def test_param_set_frame_is_bit_exact_even_for_nan_patterns() -> None:
    tx, rx = MavlinkCodec(), MavlinkCodec()
    for value in (0x7F800001, 0x7FBFFFFF, -8388607, 7):
        [msg] = rx.decode(tx.encode_param_set(1, 1, "SOME_INT", value, INT32))
        assert msg.get_type() == "PARAM_SET" and msg.param_id == "SOME_INT"
        assert decode_param_value(param_value_bytes(msg), INT32) == value


@pytest.mark.parametrize(
    ("value", "ptype", "exc"),
    [(1.5, INT32, TypeError), (2**31, INT32, ValueError), (math.inf, REAL32, ValueError), (1, 42, ValueError)],
    ids=["fraction-as-int", "int-overflow", "inf", "unknown-type"],
)
def test_param_value_errors(value: float, ptype: int, exc: type[Exception]) -> None:
    with pytest.raises(exc):
        encode_param_value(value, ptype)


def test_param_name_validation() -> None:
    with pytest.raises(ValueError, match=r"1\.\.16"):
        MavlinkCodec().encode_param_set(1, 1, "X" * 17, 1, INT32)


# --------------------------------------------------------------------------------------------
# PX4 custom modes
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("mode", "custom_mode"),
    [
        (Px4Mode.AUTO_LOITER, 50593792),
        (Px4Mode.AUTO_TAKEOFF, 33816576),
        (Px4Mode.AUTO_LAND, 100925440),
        (Px4Mode.OFFBOARD, 393216),
        (Px4Mode.POSCTL, 196608),
        (Px4Mode.ALTCTL, 131072),
        (Px4Mode.MANUAL, 65536),
        (Px4Mode.AUTO_RTL, 84148224),
        (Px4Mode.AUTO_MISSION, 67371008),
        (Px4Mode.AUTO_READY, 17039360),
    ],
    ids=lambda v: v.name if isinstance(v, Px4Mode) else str(v),
)
def test_px4_mode_table(mode: Px4Mode, custom_mode: int) -> None:
    assert encode_custom_mode(mode) == custom_mode == mode.custom_mode
    assert decode_custom_mode(custom_mode) is mode
    assert Px4Mode.from_custom_mode(custom_mode) is mode


def test_every_mode_round_trips() -> None:
    for mode in Px4Mode:
        assert decode_custom_mode(encode_custom_mode(mode)) is mode
        assert custom_mode_parts(mode.custom_mode) == (mode.main_mode, mode.sub_mode)


def test_unknown_custom_mode_and_names() -> None:
    assert decode_custom_mode(4 << 16) is None  # AUTO with sub 0 is not a reported mode
    assert mode_name(0x07040000) == "Unknown(main=4, sub=7)"
    assert mode_name(50593792) == "Hold" and Px4Mode.OFFBOARD.label == "Offboard"
    assert decode_custom_mode(393216 | 0xFFFF) is Px4Mode.OFFBOARD  # reserved low bytes ignored


def test_armed_from_base_mode_bit_only() -> None:
    assert not is_armed(29) and is_armed(157) and is_armed(145) and is_armed(128)
    assert not is_armed(0xFF & ~128)


def test_do_set_mode_params() -> None:
    assert do_set_mode_params(Px4Mode.OFFBOARD) == (1.0, 6.0, 0.0)
    assert do_set_mode_params(Px4Mode.AUTO_LOITER) == (1.0, 4.0, 3.0)
