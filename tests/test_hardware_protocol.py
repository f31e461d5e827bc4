"""Wire protocol: reference packets byte for byte, round trips, authentication, strict
rejection of malformed packets, stale/replay filter."""

import hashlib
import hmac
import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage import data as skdata

from continuum_servo.hardware.protocol import (
    HEADER,
    MAGIC,
    MAX_PACKET_BYTES,
    TAG_BYTES,
    VERSION,
    Busy,
    Estop,
    FrameAssembler,
    FrameEncoding,
    Heartbeat,
    Hold,
    MessageType,
    PacketFilter,
    ProtocolError,
    Setpoint,
    State,
    StateFlags,
    decode_packet,
    encode_packet,
    frame_chunks,
    sequence_newer,
)


def _raw_packet(mtype: int, payload: bytes, *, magic=MAGIC, version=VERSION, length=None, t_s=1.0):
    """A packet with a *valid* CRC but arbitrary header fields, to reach each check."""
    n = len(payload) if length is None else length
    head = HEADER.pack(magic, version, mtype, n, 7, 1, t_s)
    body = head + payload
    return body + struct.pack("<I", zlib.crc32(body))


_SP = MessageType.SETPOINT
_FR = MessageType.FRAME
_FRAME_HEAD = "<IHHHHBBd"  # id, chunk index, chunk count, width, height, channels, encoding, t


def _endoscope_image() -> np.ndarray:
    """A real photograph at the paper's 400 x 380 endoscope size."""
    return cv2.resize(skdata.camera(), (400, 380), interpolation=cv2.INTER_AREA)


@settings(max_examples=60, deadline=None)
@given(
    q=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=1, max_size=16),
    seq=st.integers(0, 2**32 - 1),
    session=st.integers(0, 2**32 - 1),
)
def test_setpoint_round_trip_is_exact(q, seq, session):
    data = encode_packet(Setpoint(np.array(q)), session=session, seq=seq, t_s=123.25)
    packet = decode_packet(data)
    assert packet.type is MessageType.SETPOINT
    assert (packet.session, packet.seq, packet.t_s) == (session, seq, 123.25)
    np.testing.assert_array_equal(packet.body.q_mm, np.array(q))
    # header 24 + uint16 n + 8 bytes per tendon + CRC 4
    assert len(data) == 24 + 2 + 8 * len(q) + 4


def test_empty_messages_and_state_round_trip():
    for body, mtype in [
        (Heartbeat(), MessageType.HEARTBEAT),
        (Hold(), MessageType.HOLD),
        (Estop(), MessageType.ESTOP),
    ]:
        packet = decode_packet(encode_packet(body, session=1, seq=2, t_s=3.0))
        assert packet.type is mtype and packet.body == body
    state = State(
        np.array([0.1, -0.2, 0.3, -0.4]),
        np.array([1.0, 2.0, -3.0, 0.0]),
        StateFlags.HOLDING | StateFlags.LIMITED,
        last_setpoint_seq=2**32 - 1,
        rejected_total=42,
    )
    got = decode_packet(encode_packet(state, session=1, seq=2, t_s=3.0)).body
    np.testing.assert_array_equal(got.q_motor_mm, state.q_motor_mm)
    np.testing.assert_array_equal(got.q_applied_mm, state.q_applied_mm)
    assert got.flags == StateFlags.HOLDING | StateFlags.LIMITED
    assert (got.last_setpoint_seq, got.rejected_total) == (2**32 - 1, 42)


def test_every_single_byte_corruption_is_rejected():
    # CRC-32 detects every burst error up to 32 bits, so no corrupted byte may pass.
    good = encode_packet(Setpoint(np.array([0.5, -0.5, 0.25, 0.0])), session=3, seq=9, t_s=5.0)
    for i in range(len(good)):
        bad = bytearray(good)
        bad[i] ^= 0x5A
        with pytest.raises(ProtocolError):
            decode_packet(bytes(bad))


@pytest.mark.parametrize(
    ("packet", "reason"),
    [
        (b"CSRV\x01", "short"),
        (_raw_packet(MessageType.HEARTBEAT, b"", magic=b"XXXX"), "magic"),
        (_raw_packet(MessageType.HEARTBEAT, b"", version=1), "version"),  # the old protocol
        (_raw_packet(MessageType.HEARTBEAT | 0x80, b""), "auth"),  # tagged, but no key here
        (_raw_packet(99, b""), "type"),
        (_raw_packet(MessageType.HEARTBEAT, b"", length=3), "length"),
        (_raw_packet(MessageType.HEARTBEAT, b"\x00"), "length"),
        (_raw_packet(_SP, struct.pack("<H3d", 4, 0.0, 0.0, 0.0)), "length"),
        (_raw_packet(_SP, struct.pack("<H", 0)), "payload"),
        (_raw_packet(_SP, struct.pack("<H17d", 17, *([0.0] * 17))), "payload"),
        (_raw_packet(_SP, struct.pack("<H2d", 2, 0.0, float("nan"))), "non_finite"),
        (_raw_packet(_SP, struct.pack("<H2d", 2, float("inf"), 0.0)), "non_finite"),
        (_raw_packet(MessageType.HEARTBEAT, b"", t_s=float("nan")), "non_finite"),
        (_raw_packet(MessageType.STATE, struct.pack("<HHII2d", 1, 8, 0, 0, 0.0, 0.0)), "payload"),
        (_raw_packet(_FR, struct.pack(_FRAME_HEAD, 1, 2, 2, 4, 4, 1, 0, 0.0)), "payload"),
        (_raw_packet(_FR, struct.pack(_FRAME_HEAD, 1, 0, 1, 4, 4, 2, 0, 0.0)), "payload"),
        (_raw_packet(_FR, struct.pack(_FRAME_HEAD, 1, 0, 1, 4, 4, 1, 9, 0.0)), "payload"),
    ],
)  # fmt: skip
def test_malformed_packets_rejected_with_reason(packet, reason):
    with pytest.raises(ProtocolError) as info:
        decode_packet(packet)
    assert info.value.reason == reason


def test_sender_refuses_non_finite_or_misshaped_setpoints():
    with pytest.raises(ValueError, match="finite"):
        encode_packet(Setpoint(np.array([0.0, np.nan])), session=0, seq=0, t_s=0.0)
    with pytest.raises(ValueError, match="shape"):
        encode_packet(Setpoint(np.zeros((2, 2))), session=0, seq=0, t_s=0.0)


def test_sequence_newer_serial_arithmetic_with_wrap():
    assert sequence_newer(1, 0)
    assert not sequence_newer(0, 0)
    assert not sequence_newer(0, 1)
    assert sequence_newer(0, 2**32 - 1)  # wrap-around
    assert sequence_newer(5, 2**32 - 10)
    assert not sequence_newer(2**32 - 10, 5)
    assert sequence_newer(2**31 - 1, 0) and not sequence_newer(2**31, 0)


class _Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _decoded(seq, t_s, session=1, body=None):
    return decode_packet(encode_packet(body or Heartbeat(), session=session, seq=seq, t_s=t_s))


def test_filter_rejects_stale_future_out_of_order_and_counts():
    clock = _Clock(1000.0)
    filt = PacketFilter(max_age_s=0.5, max_future_s=0.05, clock=clock)
    assert filt.check(_decoded(10, 1000.0)) is None
    assert filt.check(_decoded(11, 999.4)) == "stale"
    assert filt.check(_decoded(12, 1000.2)) == "future"
    assert filt.check(_decoded(10, 1000.0)) == "out_of_order"  # replay
    assert filt.check(_decoded(9, 1000.0)) == "out_of_order"  # late
    assert filt.check(_decoded(13, 999.6)) is None  # a gap is fine: UDP loses packets
    assert dict(filt.rejected) == {"stale": 1, "future": 1, "out_of_order": 2}


def test_filter_sequence_wraps_and_replays_are_rejected_per_session_without_clock():
    filt = PacketFilter(max_age_s=None, clock=_Clock(50.0))
    assert filt.check(_decoded(2**32 - 1, 0.0)) is None  # no age check without a clock
    assert filt.check(_decoded(0, 0.0)) is None  # wrapped
    assert filt.check(_decoded(2**32 - 1, 0.0)) == "out_of_order"
    # Another sender session starts its own sequence at 1.
    assert filt.check(_decoded(1, 0.0, session=2)) is None
    assert filt.check(_decoded(2, 0.0, session=2)) is None
    # Session 1's packets recorded earlier and sent again are still replays, even though
    # session 2 spoke since and no clock check runs (--max-age 0).
    assert filt.check(_decoded(0, 0.0, session=1)) == "out_of_order"
    assert filt.check(_decoded(2**32 - 1, 0.0, session=1)) == "out_of_order"
    assert filt.check(_decoded(1, 0.0, session=2)) == "out_of_order"
    assert filt.check(_decoded(1, 0.0, session=1)) is None  # newer in session 1: fresh
    assert filt.rejected == {"out_of_order": 4}


def test_filter_remembers_a_bounded_number_of_sessions():
    filt = PacketFilter(max_age_s=None, max_sessions=3)
    for session in (1, 2, 3, 4):  # session 1 is the least recently heard: forgotten
        assert filt.check(_decoded(5, 0.0, session=session)) is None
    assert [filt.check(_decoded(5, 0.0, session=s)) for s in (2, 3, 4)] == ["out_of_order"] * 3
    assert filt.check(_decoded(5, 0.0, session=1)) is None


@pytest.mark.parametrize("encoding", [FrameEncoding.RAW, FrameEncoding.PNG])
def test_lossless_frame_chunks_reassemble_exactly_in_any_order(encoding):
    image = _endoscope_image()
    chunks = frame_chunks(image, frame_id=7, capture_t_s=2.5, encoding=encoding)
    if encoding is FrameEncoding.RAW:
        assert len(chunks) == 3  # 152000 bytes in chunks of at most ~60 kB
    for c in chunks:
        packet = encode_packet(c, session=1, seq=c.chunk_index + 1, t_s=0.0)
        assert len(packet) <= MAX_PACKET_BYTES
    asm = FrameAssembler()
    results = [asm.add(c) for c in reversed(chunks)]
    assert all(r is None for r in results[:-1])
    got, t_s = results[-1]
    np.testing.assert_array_equal(got, image)
    assert t_s == 2.5


def test_jpeg_frames_are_close_and_colour_frames_work():
    image = _endoscope_image()
    (chunk,) = frame_chunks(image, frame_id=1, capture_t_s=0.0, encoding=FrameEncoding.JPEG)
    got, _ = FrameAssembler().add(chunk)
    assert np.mean(np.abs(got.astype(float) - image)) < 3.0
    bgr = np.dstack([image, image[::-1], image[:, ::-1]])
    chunks = frame_chunks(bgr, frame_id=1, capture_t_s=0.0, encoding=FrameEncoding.RAW)
    asm = FrameAssembler()
    out = [asm.add(c) for c in chunks][-1]
    np.testing.assert_array_equal(out[0], bgr)


def test_lost_chunk_drops_the_frame_and_late_chunks_are_dropped():
    image = _endoscope_image()
    asm = FrameAssembler()
    first = frame_chunks(image, frame_id=1, capture_t_s=0.0, encoding=FrameEncoding.RAW)
    second = frame_chunks(image, frame_id=2, capture_t_s=0.1, encoding=FrameEncoding.RAW)
    assert asm.add(first[0]) is None and asm.add(first[1]) is None  # chunk 2 lost
    done = [asm.add(c) for c in second]
    assert done[-1] is not None
    assert asm.dropped["incomplete"] == 1
    assert asm.add(first[2]) is None  # arrives after frame 2 completed
    assert asm.dropped["late"] == 1
    assert asm.completed == 1


# Test vectors: docs/hardware.md lists reference packets for firmware authors; each one is
# rebuilt here field by field with struct, zlib and hmac (not with the code's own header),
# compared byte for byte with the document, then decoded by the code.
_DOC = Path(__file__).resolve().parents[1] / "docs" / "hardware.md"
_VECTOR_KEY = bytes(range(32))  # the key of the vectors: 00 01 02 ... 1f
_Q_SET = (0.5, -0.25, 1.0, 0.0)
_Q_MOTOR = (0.25, 0.0, -0.25, 0.0)


def _reference(mtype: int, payload: bytes, session: int, seq: int, t_s: float, key=None):
    type_byte = mtype | (0x80 if key is not None else 0)
    head = b"CSRV" + bytes([2, type_byte]) + struct.pack("<H", len(payload))
    head += struct.pack("<I", session) + struct.pack("<I", seq) + struct.pack("<d", t_s)
    data = head + payload
    data += struct.pack("<I", zlib.crc32(data))
    if key is not None:
        data += hmac.new(key, data, hashlib.sha256).digest()[:16]
    return data


_SETPOINT_PAYLOAD = struct.pack("<H", 4) + struct.pack("<4d", *_Q_SET)
_STATE_PAYLOAD = struct.pack("<HHII", 4, 1 | 4, 2, 3) + struct.pack("<8d", *_Q_MOTOR, *_Q_SET)
_VECTORS = {
    "heartbeat, no key": (_reference(2, b"", 0x01020304, 1, 1700000000.0), Heartbeat(), None),
    "setpoint, no key": (
        _reference(1, _SETPOINT_PAYLOAD, 0x01020304, 2, 1700000000.03125),
        Setpoint(np.array(_Q_SET)),
        None,
    ),
    "setpoint, key": (
        _reference(1, _SETPOINT_PAYLOAD, 0x01020304, 2, 1700000000.03125, _VECTOR_KEY),
        Setpoint(np.array(_Q_SET)),
        _VECTOR_KEY,
    ),
    "state, key": (
        _reference(3, _STATE_PAYLOAD, 0xA0B0C0D0, 7, 1700000000.0625, _VECTOR_KEY),
        State(np.array(_Q_MOTOR), np.array(_Q_SET), StateFlags.HOLDING | StateFlags.LIMITED, 2, 3),
        _VECTOR_KEY,
    ),
    "busy, key": (
        _reference(7, b"", 0xA0B0C0D0, 8, 1700000000.125, _VECTOR_KEY),
        Busy(),
        _VECTOR_KEY,
    ),
}


def _document_vectors() -> dict[str, bytes]:
    """The ``text`` block after "### Test vectors": a name line, then indented hex lines."""
    text = _DOC.read_text(encoding="utf-8")
    section = text[text.index("### Test vectors") :]
    block = re.search(r"```text\n(.*?)```", section, re.S).group(1)
    vectors: dict[str, str] = {}
    name = ""
    for line in block.splitlines():
        if line.startswith("  "):
            vectors[name] += line.replace(" ", "")
        elif line.strip():
            name = line.strip()
            vectors[name] = ""
    return {k: bytes.fromhex(v) for k, v in vectors.items()}


def test_document_test_vectors_byte_for_byte():
    documented = _document_vectors()
    assert set(documented) == set(_VECTORS)
    assert "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f" in (
        _DOC.read_text(encoding="utf-8")
    )
    for name, (reference, body, key) in _VECTORS.items():
        assert documented[name] == reference, name
        packet = decode_packet(reference, key)
        assert (
            encode_packet(body, session=packet.session, seq=packet.seq, t_s=packet.t_s, key=key)
            == reference
        ), name
        assert packet.type.name == type(body).__name__.upper()


def test_reference_packets_decode_to_their_fields():
    packet = decode_packet(_VECTORS["state, key"][0], _VECTOR_KEY)
    assert (packet.session, packet.seq, packet.t_s) == (0xA0B0C0D0, 7, 1700000000.0625)
    np.testing.assert_array_equal(packet.body.q_motor_mm, _Q_MOTOR)
    np.testing.assert_array_equal(packet.body.q_applied_mm, _Q_SET)
    assert packet.body.flags == StateFlags.HOLDING | StateFlags.LIMITED
    assert (packet.body.last_setpoint_seq, packet.body.rejected_total) == (2, 3)
    assert VERSION == 2 and TAG_BYTES == 16


def test_keyed_link_rejects_every_forgery_before_parsing():
    good, _, key = _VECTORS["setpoint, key"]
    # Any single-byte change, anywhere (header included), fails the tag: "auth", not "crc".
    for i in range(len(good)):
        bad = bytearray(good)
        bad[i] ^= 0x5A
        with pytest.raises(ProtocolError) as info:
            decode_packet(bytes(bad), key)
        assert info.value.reason == "auth", i
    untagged = _VECTORS["setpoint, no key"][0]
    other_key = bytes(32)
    for data, with_key in ((untagged, key), (good, other_key), (good, None), (good[:-1], key)):
        with pytest.raises(ProtocolError) as info:
            decode_packet(data, with_key)
        assert info.value.reason == "auth"
    # The tag is checked first: garbage with a valid tag gets past it to the header checks.
    garbage = b"XXXX" + bytes([2, 0x82, 0, 0]) + bytes(20)
    forged = garbage + hmac.new(key, garbage, hashlib.sha256).digest()[:16]
    with pytest.raises(ProtocolError) as info:
        decode_packet(forged, key)
    assert info.value.reason == "magic"
    # A tag without the tag bit is refused too (the bit is inside the authenticated bytes).
    plain = _VECTORS["heartbeat, no key"][0]
    with pytest.raises(ProtocolError) as info:
        decode_packet(plain + hmac.new(key, plain, hashlib.sha256).digest()[:16], key)
    assert info.value.reason == "auth"
