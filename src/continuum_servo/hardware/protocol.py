"""The wire protocol between the controller and a motor controller (docs/hardware.md).

Every packet is one datagram (UDP) or one COBS frame (serial)::

    offset size  field
    0      4     magic b"CSRV"
    4      1     version (2)
    5      1     message type (MessageType); bit 0x80 set: the packet carries a tag
    6      2     payload length in bytes (uint16)
    8      4     session id (uint32, chosen by the sender when it starts)
    12     4     sequence number (uint32, +1 per packet sent, wraps at 2**32)
    16     8     timestamp: sender's wall clock, UNIX seconds (float64)
    24     n     payload (layout per message type, below)
    24+n   4     CRC-32 (zlib) of bytes [0, 24+n)
    28+n   16    authenticated links only: HMAC-SHA256(key, bytes [0, 28+n)), first 16 bytes

All fields are little-endian. :func:`decode_packet` checks the tag first (with a key,
before any other byte is interpreted), then layout, CRC and values, and raises
:class:`ProtocolError` with a ``reason`` (one of :data:`REJECT_REASONS`);
:class:`PacketFilter` then rejects stale packets and replays (a sequence number not
newer than the last one accepted from the same session). A rejected packet is counted
by reason and never applied. docs/hardware.md has the byte layout and test vectors.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import time
import zlib
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "HEADER",
    "MAGIC",
    "MAX_PACKET_BYTES",
    "MAX_TENDONS",
    "REJECT_REASONS",
    "TAG_BYTES",
    "VERSION",
    "Busy",
    "Estop",
    "FrameAssembler",
    "FrameChunk",
    "FrameEncoding",
    "Heartbeat",
    "Hold",
    "MessageType",
    "Packet",
    "PacketFilter",
    "ProtocolError",
    "Setpoint",
    "State",
    "StateFlags",
    "decode_packet",
    "encode_packet",
    "frame_chunks",
    "packet_tag",
    "sequence_newer",
]

MAGIC = b"CSRV"
VERSION = 2
HEADER = struct.Struct("<4sBBHIId")
_CRC = struct.Struct("<I")
# HMAC-SHA256 truncated to 128 bits (RFC 2104 section 5: at least half the hash length).
TAG_BYTES = 16
_TAGGED = 0x80  # bit of the type byte: an HMAC tag follows the CRC
MAX_TENDONS = 16
# One UDP datagram carries at most 65507 bytes over IPv4; keep well under it.
MAX_PACKET_BYTES = 60_000
_SEQ_MOD = 1 << 32

REJECT_REASONS = (
    "auth",  # keyed link: no valid tag (whatever else is wrong); unkeyed: a tagged packet
    "short",  # fewer bytes than header + CRC
    "magic",  # not our protocol
    "version",  # another protocol version
    "type",  # unknown message type
    "length",  # payload length field disagrees with the packet or the message layout
    "crc",  # corrupted in transit
    "payload",  # a field out of its valid range (tendon count, chunk index, size)
    "non_finite",  # NaN or inf in a float field
    "stale",  # timestamp older than the receiver's age limit
    "future",  # timestamp ahead of the receiver's clock beyond the tolerance
    "out_of_order",  # sequence number not newer than the last accepted one of its session
    "old_session",  # from a sender session that has been replaced by a newer one
)


class MessageType(IntEnum):
    """Message type byte (offset 5)."""

    SETPOINT = 1
    HEARTBEAT = 2
    STATE = 3
    FRAME = 4
    HOLD = 5
    ESTOP = 6
    BUSY = 7


class StateFlags(IntFlag):
    """Flags in a STATE message."""

    NONE = 0
    HOLDING = 1  # not applying set-points: heartbeat lost, HOLD received, or no controller yet
    ESTOP = 2  # emergency stop latched until the robot process restarts
    LIMITED = 4  # the last set-point was clipped to the position limits


class FrameEncoding(IntEnum):
    """How a FRAME's image bytes are encoded."""

    RAW = 0  # row-major uint8, height x width x channels
    PNG = 1  # lossless, cv2.imencode(".png")
    JPEG = 2  # lossy (it changes the optical flow slightly), cv2.imencode(".jpg")


class ProtocolError(ValueError):
    """A packet that must not be applied; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Setpoint:
    """Tendon set-points ``q`` (mm, pull positive), shape (n,). Payload: uint16 n, n float64."""

    q_mm: NDArray[np.float64]


@dataclass(frozen=True)
class Heartbeat:
    """The controller is alive. Empty payload."""


@dataclass(frozen=True)
class Hold:
    """Hold the current motor positions until the next SETPOINT. Empty payload."""


@dataclass(frozen=True)
class Estop:
    """Emergency stop: hold and ignore every SETPOINT until the robot restarts. Empty payload."""


@dataclass(frozen=True)
class Busy:
    """Robot to a refused controller: another controller owns the link. Empty payload."""


@dataclass(frozen=True)
class State:
    """Robot state, sent by the robot after every control tick.

    Payload: uint16 n, uint16 flags, uint32 sequence number of the last applied
    SETPOINT, uint32 packets rejected so far by the robot, n float64 motor positions (mm),
    n float64 set-point being applied (mm, after limits).
    """

    q_motor_mm: NDArray[np.float64]
    q_applied_mm: NDArray[np.float64]
    flags: StateFlags = StateFlags.NONE
    last_setpoint_seq: int = 0
    rejected_total: int = 0


@dataclass(frozen=True)
class FrameChunk:
    """One datagram of a camera frame.

    Payload: uint32 frame id, uint16 chunk index, uint16 chunk count, uint16 width,
    uint16 height, uint8 channels (1 or 3), uint8 encoding (FrameEncoding), float64
    capture time (sender's wall clock, s), then the chunk's bytes.
    """

    frame_id: int
    chunk_index: int
    chunk_count: int
    width_px: int
    height_px: int
    channels: int
    encoding: FrameEncoding
    capture_t_s: float
    data: bytes


Body = Setpoint | Heartbeat | Hold | Estop | Busy | State | FrameChunk

_SETPOINT_HEAD = struct.Struct("<H")
_STATE_HEAD = struct.Struct("<HHII")
_FRAME_HEAD = struct.Struct("<IHHHHBBd")
_TYPE_OF = {
    Setpoint: MessageType.SETPOINT,
    Heartbeat: MessageType.HEARTBEAT,
    Hold: MessageType.HOLD,
    Estop: MessageType.ESTOP,
    Busy: MessageType.BUSY,
    State: MessageType.STATE,
    FrameChunk: MessageType.FRAME,
}
_EMPTY = {
    MessageType.HEARTBEAT: Heartbeat,
    MessageType.HOLD: Hold,
    MessageType.ESTOP: Estop,
    MessageType.BUSY: Busy,
}


@dataclass(frozen=True)
class Packet:
    """A decoded packet: header fields and the message body."""

    type: MessageType
    session: int
    seq: int
    t_s: float
    body: Body


def _tendon_vector(q: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim != 1 or not 1 <= arr.size <= MAX_TENDONS:
        raise ValueError(
            f"{name} must have shape (n,) with 1 <= n <= {MAX_TENDONS}, got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def _encode_payload(body: Body) -> bytes:
    if isinstance(body, Setpoint):
        q = _tendon_vector(body.q_mm, "q_mm")
        return _SETPOINT_HEAD.pack(q.size) + q.astype("<f8").tobytes()
    if isinstance(body, State):
        qm = _tendon_vector(body.q_motor_mm, "q_motor_mm")
        qa = _tendon_vector(body.q_applied_mm, "q_applied_mm")
        if qa.size != qm.size:
            raise ValueError(f"q_applied_mm has {qa.size} tendons, q_motor_mm {qm.size}")
        head = _STATE_HEAD.pack(
            qm.size, int(body.flags), body.last_setpoint_seq % _SEQ_MOD, body.rejected_total
        )
        return head + qm.astype("<f8").tobytes() + qa.astype("<f8").tobytes()
    if isinstance(body, FrameChunk):
        head = _FRAME_HEAD.pack(
            body.frame_id % _SEQ_MOD,
            body.chunk_index,
            body.chunk_count,
            body.width_px,
            body.height_px,
            body.channels,
            int(body.encoding),
            body.capture_t_s,
        )
        return head + body.data
    return b""


def packet_tag(key: bytes, data: bytes) -> bytes:
    r"""The authentication tag of a packet: the first :data:`TAG_BYTES` of HMAC-SHA256.

    .. math:: \mathrm{tag} = \mathrm{HMAC\text{-}SHA256}(K, \mathrm{bytes}[0, 28 + n))_{[0, 16)}

    Parameters
    ----------
    key : bytes
        The pre-shared key (:func:`continuum_servo.hardware.keys.load_key`).
    data : bytes
        Header, payload and CRC.
    """
    return hmac.new(key, data, hashlib.sha256).digest()[:TAG_BYTES]


def encode_packet(
    body: Body, *, session: int, seq: int, t_s: float, key: bytes | None = None
) -> bytes:
    """Serialize one message into a packet (layout in the module docstring).

    Parameters
    ----------
    body : Setpoint, Heartbeat, Hold, Estop, Busy, State or FrameChunk
    session : int
        Sender session id, uint32.
    seq : int
        Sequence number; taken modulo 2**32.
    t_s : float
        Sender's wall-clock time, UNIX seconds.
    key : bytes, optional
        Pre-shared key: set bit 0x80 of the type byte and append the tag
        (:func:`packet_tag`) after the CRC.

    Returns
    -------
    bytes
        At most :data:`MAX_PACKET_BYTES` long.

    Raises
    ------
    ValueError
        On non-finite or mis-shaped values (the sender never emits a packet the receiver
        would reject as malformed).
    """
    payload = _encode_payload(body)
    tag_bytes = TAG_BYTES if key is not None else 0
    if HEADER.size + len(payload) + _CRC.size + tag_bytes > MAX_PACKET_BYTES:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PACKET_BYTES")
    if not math.isfinite(t_s):
        raise ValueError(f"timestamp must be finite, got {t_s}")
    head = HEADER.pack(
        MAGIC,
        VERSION,
        int(_TYPE_OF[type(body)]) | (_TAGGED if key is not None else 0),
        len(payload),
        session % _SEQ_MOD,
        seq % _SEQ_MOD,
        t_s,
    )
    data = head + payload
    data += _CRC.pack(zlib.crc32(data))
    return data if key is None else data + packet_tag(key, data)


def _decode_floats(payload: bytes, offset: int, n: int) -> NDArray[np.float64]:
    arr = np.frombuffer(payload, dtype="<f8", count=n, offset=offset).astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ProtocolError("non_finite", "NaN or inf tendon value")
    return arr


def _decode_payload(mtype: MessageType, payload: bytes) -> Body:
    if mtype in _EMPTY:
        if payload:
            raise ProtocolError("length", f"{mtype.name} must have an empty payload")
        return _EMPTY[mtype]()
    if mtype is MessageType.SETPOINT:
        if len(payload) < _SETPOINT_HEAD.size:
            raise ProtocolError("length", "SETPOINT payload too short")
        (n,) = _SETPOINT_HEAD.unpack_from(payload)
        if not 1 <= n <= MAX_TENDONS:
            raise ProtocolError("payload", f"SETPOINT tendon count {n} not in [1, {MAX_TENDONS}]")
        if len(payload) != _SETPOINT_HEAD.size + 8 * n:
            raise ProtocolError("length", f"SETPOINT with {n} tendons has {len(payload)} bytes")
        return Setpoint(_decode_floats(payload, _SETPOINT_HEAD.size, n))
    if mtype is MessageType.STATE:
        if len(payload) < _STATE_HEAD.size:
            raise ProtocolError("length", "STATE payload too short")
        n, flags, last_seq, rejected = _STATE_HEAD.unpack_from(payload)
        if not 1 <= n <= MAX_TENDONS:
            raise ProtocolError("payload", f"STATE tendon count {n} not in [1, {MAX_TENDONS}]")
        if len(payload) != _STATE_HEAD.size + 16 * n:
            raise ProtocolError("length", f"STATE with {n} tendons has {len(payload)} bytes")
        if flags & ~int(StateFlags.HOLDING | StateFlags.ESTOP | StateFlags.LIMITED):
            raise ProtocolError("payload", f"STATE has unknown flags {flags:#x}")
        qm = _decode_floats(payload, _STATE_HEAD.size, n)
        qa = _decode_floats(payload, _STATE_HEAD.size + 8 * n, n)
        return State(qm, qa, StateFlags(flags), last_seq, rejected)
    # FRAME
    if len(payload) < _FRAME_HEAD.size:
        raise ProtocolError("length", "FRAME payload too short")
    fid, idx, count, w, h, ch, enc, cap_t = _FRAME_HEAD.unpack_from(payload)
    if not (count >= 1 and idx < count and w >= 1 and h >= 1 and ch in (1, 3)):
        raise ProtocolError("payload", f"FRAME chunk {idx}/{count} of {w}x{h}x{ch}")
    if enc not in FrameEncoding._value2member_map_:
        raise ProtocolError("payload", f"FRAME encoding {enc} unknown")
    if not math.isfinite(cap_t):
        raise ProtocolError("non_finite", "FRAME capture time")
    return FrameChunk(
        fid, idx, count, w, h, ch, FrameEncoding(enc), cap_t, payload[_FRAME_HEAD.size :]
    )


def _check_tag(data: bytes, key: bytes | None) -> bytes:
    """``data`` without its tag; the tag is verified before anything else is read."""
    if key is None:
        if len(data) > 5 and data[5] & _TAGGED:
            raise ProtocolError("auth", "packet carries a tag but this link has no key")
        return data
    if len(data) < HEADER.size + _CRC.size + TAG_BYTES:
        # With a key nothing is read before the tag: too short to carry one is "auth".
        raise ProtocolError("auth", f"{len(data)} bytes: too short to carry a tag")
    body, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    # Constant time, so the comparison leaks nothing about a forged tag.
    if not hmac.compare_digest(packet_tag(key, body), tag) or not body[5] & _TAGGED:
        raise ProtocolError("auth", "tag missing or wrong")
    return body


def decode_packet(data: bytes, key: bytes | None = None) -> Packet:
    """Parse and validate one packet (tag, layout, CRC, values); no sequence/age checks.

    Parameters
    ----------
    data : bytes
        One datagram or one de-framed serial packet.
    key : bytes, optional
        Pre-shared key of an authenticated link: the tag is checked first, and a packet
        without a valid one is rejected ("auth") before its header is read. Without a
        key, a tagged packet is rejected ("auth") too.

    Returns
    -------
    Packet

    Raises
    ------
    ProtocolError
        ``reason`` in {"auth", "short", "magic", "version", "type", "length", "crc",
        "payload", "non_finite"}.
    """
    data = _check_tag(data, key)
    if len(data) < HEADER.size + _CRC.size:
        raise ProtocolError("short", f"{len(data)} bytes")
    magic, version, mtype, length, session, seq, t_s = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("magic", f"{magic!r}")
    if version != VERSION:
        raise ProtocolError("version", f"{version} (expected {VERSION})")
    if HEADER.size + length + _CRC.size != len(data):
        raise ProtocolError("length", f"payload length {length} in a {len(data)}-byte packet")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[: -_CRC.size]) != crc:
        raise ProtocolError("crc", "checksum mismatch")
    mtype &= ~_TAGGED
    if mtype not in MessageType._value2member_map_:
        raise ProtocolError("type", f"{mtype}")
    if not math.isfinite(t_s):
        raise ProtocolError("non_finite", "timestamp")
    payload = data[HEADER.size : HEADER.size + length]
    return Packet(
        MessageType(mtype), session, seq, t_s, _decode_payload(MessageType(mtype), payload)
    )


def sequence_newer(seq: int, last: int) -> bool:
    r"""Whether ``seq`` is newer than ``last`` in serial-number arithmetic (RFC 1982).

    .. math:: 0 < (s - l) \bmod 2^{32} < 2^{31}

    so that 0 is newer than 2**32 - 1 (wrap-around) and a repeat is not newer.
    """
    d = (seq - last) % _SEQ_MOD
    return 0 < d < (_SEQ_MOD >> 1)


@dataclass
class PacketFilter:
    """Reject stale, future and replayed packets from decoded ones, counting reasons.

    Parameters
    ----------
    max_age_s : float or None
        Reject a packet whose timestamp is older than ``clock() - max_age_s``. The two
        clocks must agree (same machine, or NTP/PTP); ``None`` disables the check for a
        peer without a synchronized clock (the replay check remains).
    max_future_s : float
        Tolerance for a timestamp ahead of ``clock()``.
    clock : callable
        Receiver wall clock, UNIX seconds (default :func:`time.time`).
    max_sessions : int
        How many sender sessions are remembered (least recently heard forgotten first).

    Notes
    -----
    The newest accepted sequence number is kept per sender session, for every session
    heard (not only the current one), so a packet recorded and sent again later is
    rejected as "out_of_order" whichever session it came from, with or without the clock
    check. Which sessions may drive a link is decided above the filter
    (:class:`~continuum_servo.hardware.link.RobotReceiver`, and
    :class:`~continuum_servo.hardware.link.NetworkRobotLink`).
    """

    max_age_s: float | None = 0.5
    max_future_s: float = 0.05
    clock: Callable[[], float] = time.time
    max_sessions: int = 64
    rejected: Counter[str] = field(default_factory=Counter)
    _last_seq: OrderedDict[int, int] = field(default_factory=OrderedDict)

    def check(self, packet: Packet) -> str | None:
        """Return the rejection reason for ``packet`` (counted), or ``None`` if it is fresh."""
        if self.max_age_s is not None:
            now = self.clock()
            if packet.t_s < now - self.max_age_s:
                return self.reject("stale")
            if packet.t_s > now + self.max_future_s:
                return self.reject("future")
        last = self._last_seq.get(packet.session)
        if last is not None and not sequence_newer(packet.seq, last):
            return self.reject("out_of_order")
        self._last_seq[packet.session] = packet.seq
        self._last_seq.move_to_end(packet.session)
        while len(self._last_seq) > self.max_sessions:
            self._last_seq.popitem(last=False)
        return None

    def reject(self, reason: str) -> str:
        """Count a rejected packet under ``reason`` and return the reason."""
        self.rejected[reason] += 1
        return reason


def frame_chunks(
    image: NDArray[np.uint8],
    *,
    frame_id: int,
    capture_t_s: float,
    encoding: FrameEncoding = FrameEncoding.RAW,
    # room for the authentication tag too: a keyed link's FRAME packets must fit as well
    max_chunk_bytes: int = MAX_PACKET_BYTES
    - HEADER.size
    - _FRAME_HEAD.size
    - _CRC.size
    - TAG_BYTES,
    jpeg_quality: int = 95,
) -> list[FrameChunk]:
    """Split a camera frame into FRAME chunks that each fit one packet.

    Parameters
    ----------
    image : ndarray of uint8, shape (H, W) gray or (H, W, 3) BGR
    frame_id : int
        Frame counter (uint32, wraps).
    capture_t_s : float
        Capture time, sender's wall clock (s).
    encoding : FrameEncoding
        RAW (400 x 380 gray: 152000 bytes, 3 chunks), PNG (lossless) or JPEG.
    max_chunk_bytes : int
        Image bytes per chunk.

    Returns
    -------
    list of FrameChunk
    """
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image must be uint8 (H, W) or (H, W, 3), got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else 3
    if encoding is FrameEncoding.RAW:
        data = img.tobytes()
    else:
        ext, params = (
            (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if encoding is FrameEncoding.PNG
            else (".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        )
        ok, buf = cv2.imencode(ext, img, params)
        if not ok:
            raise ValueError(f"cv2.imencode({ext}) failed")
        data = buf.tobytes()
    count = max(1, math.ceil(len(data) / max_chunk_bytes))
    if count > 0xFFFF:
        raise ValueError(f"frame of {len(data)} bytes needs too many chunks")
    return [
        FrameChunk(
            frame_id % _SEQ_MOD, i, count, w, h, channels, encoding, capture_t_s,
            data[i * max_chunk_bytes : (i + 1) * max_chunk_bytes],
        )
        for i in range(count)
    ]  # fmt: skip


@dataclass
class FrameAssembler:
    """Reassemble FRAME chunks into images; incomplete or undecodable frames are dropped.

    A frame completes when all its chunks arrived. Chunks of a frame older than the
    newest completed one are late and dropped; at most ``max_pending`` frames are kept
    incomplete at once (the oldest is evicted and counted).
    """

    max_pending: int = 4
    completed: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    _pending: dict[int, dict[int, FrameChunk]] = field(default_factory=dict)
    _last_done: int | None = None

    def reset(self) -> None:
        """Forget pending chunks and the last frame id (a new sender session numbers its
        frames from 1 again); the counts are kept."""
        self._pending.clear()
        self._last_done = None

    def add(self, chunk: FrameChunk) -> tuple[NDArray[np.uint8], float] | None:
        """Add a chunk; return ``(image, capture_t_s)`` when it completes a frame."""
        if self._last_done is not None and not sequence_newer(chunk.frame_id, self._last_done):
            self.dropped["late"] += 1
            return None
        parts = self._pending.setdefault(chunk.frame_id, {})
        first = next(iter(parts.values()), chunk)
        if (first.chunk_count, first.width_px, first.height_px, first.channels, first.encoding) != (
            chunk.chunk_count, chunk.width_px, chunk.height_px, chunk.channels, chunk.encoding,
        ):  # fmt: skip
            self.dropped["inconsistent"] += 1
            del self._pending[chunk.frame_id]
            return None
        parts[chunk.chunk_index] = chunk
        if len(parts) < chunk.chunk_count:
            while len(self._pending) > self.max_pending:
                oldest = next(iter(self._pending))
                del self._pending[oldest]
                self.dropped["incomplete"] += 1
            return None
        del self._pending[chunk.frame_id]
        # Older incomplete frames can no longer be shown: count and forget them.
        for fid in [f for f in self._pending if not sequence_newer(f, chunk.frame_id)]:
            del self._pending[fid]
            self.dropped["incomplete"] += 1
        self._last_done = chunk.frame_id
        data = b"".join(parts[i].data for i in range(chunk.chunk_count))
        image = _decode_image(data, chunk)
        if image is None:
            self.dropped["undecodable"] += 1
            return None
        self.completed += 1
        return image, chunk.capture_t_s


def _decode_image(data: bytes, chunk: FrameChunk) -> NDArray[np.uint8] | None:
    shape = (
        (chunk.height_px, chunk.width_px)
        if chunk.channels == 1
        else (chunk.height_px, chunk.width_px, 3)
    )
    if chunk.encoding is FrameEncoding.RAW:
        if len(data) != math.prod(shape):
            return None
        return np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()
    flag = cv2.IMREAD_GRAYSCALE if chunk.channels == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    if img is None or img.shape != shape:
        return None
    return img
