"""Wire protocol: round trips, strict rejection of malformed packets, stale/out-of-order filter."""

import struct
import zlib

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
    VERSION,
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
        (_raw_packet(MessageType.HEARTBEAT, b"", version=2), "version"),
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
    assert filt.accepted["HEARTBEAT"] == 2


def test_filter_sequence_wraps_and_sessions_restart():
    clock = _Clock(50.0)
    filt = PacketFilter(max_age_s=None, clock=clock)
    assert filt.check(_decoded(2**32 - 1, 0.0)) is None  # no age check without a clock
    assert filt.check(_decoded(0, 0.0)) is None  # wrapped
    assert filt.check(_decoded(2**32 - 1, 0.0)) == "out_of_order"
    # The sender restarted: a new session starts a new sequence at 1.
    assert filt.check(_decoded(1, 0.0, session=2)) is None
    assert filt.session_changes == 1
    # A delayed packet of the replaced session must not switch back.
    assert filt.check(_decoded(5, 0.0, session=1)) == "old_session"
    assert filt.check(_decoded(2, 0.0, session=2)) is None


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
