"""Robot links on 127.0.0.1 and pyserial loop:// / a pty: messages, rejection, heartbeat holds."""

import os
import socket
import time

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from continuum_servo.errors import InputError
from continuum_servo.hardware.link import (
    Channel,
    NetworkRobotLink,
    RobotReceiver,
    Watchdog,
)
from continuum_servo.hardware.protocol import (
    Busy,
    FrameEncoding,
    Setpoint,
    StateFlags,
    decode_packet,
    encode_packet,
)
from continuum_servo.hardware.transport import (
    Endpoint,
    SerialTransport,
    UdpTransport,
    cobs_decode,
    cobs_encode,
    parse_endpoint,
)


class _Clock:
    """A manual monotonic clock so watchdog tests need no sleeping."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zero_bytes(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data
    # Overhead: one byte per started 254-byte block at most.
    assert len(enc) <= len(data) + 1 + len(data) // 254


@pytest.mark.parametrize("n", [253, 254, 255, 508])
def test_cobs_block_boundaries(n):
    for data in (bytes([1]) * n, bytes(n)):
        assert cobs_decode(cobs_encode(data)) == data


def test_cobs_malformed_raises():
    for bad in (b"\x05ab", b"\x00", b"\x03a\x00"):
        with pytest.raises(ValueError, match="COBS"):
            cobs_decode(bad)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udp://127.0.0.1:9870", Endpoint("udp", host="127.0.0.1", port=9870)),
        ("127.0.0.1:5000", Endpoint("udp", host="127.0.0.1", port=5000)),
        ("udp://localhost:1", Endpoint("udp", host="localhost", port=1)),
        ("udp://[::1]:9870", Endpoint("udp", host="::1", port=9870)),
        ("serial:///dev/ttyUSB0?baud=57600", Endpoint("serial", device="/dev/ttyUSB0", baud=57600)),
        ("serial://COM3", Endpoint("serial", device="COM3", baud=115200)),
        ("serial://loop://", Endpoint("serial", device="loop://", baud=115200)),
    ],
)
def test_parse_endpoint_accepts(text, expected):
    assert parse_endpoint(text) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("udp://127.0.0.1", "HOST:PORT"),
        ("udp://:9870", "host is missing"),
        ("udp://127.0.0.1:0", "port"),
        ("udp://127.0.0.1:70000", "port"),
        ("udp://127.0.0.1:abc", "port"),
        ("tcp://127.0.0.1:9870", "scheme 'tcp'"),
        ("serial://", "device is missing"),
        ("serial:///dev/ttyS0?baud=fast", "baud"),
        ("serial:///dev/ttyS0?parity=N", "unknown query field 'parity'"),
        ("udp://192.168.1.20:9870", "pass allow_remote"),  # the CLI: --allow-remote
        ("udp://example.org:9870", "pass allow_remote"),
    ],
)
def test_parse_endpoint_rejects_with_one_line(text, message):
    with pytest.raises(InputError, match=message) as info:
        parse_endpoint(text)
    assert "\n" not in str(info.value) and info.value.field == "robot"
    assert str(info.value).startswith("robot: ")


def test_remote_host_only_when_allowed():
    ep = parse_endpoint("udp://192.168.1.20:9870", allow_remote=True)
    assert (ep.host, ep.port) == ("192.168.1.20", 9870)


@pytest.fixture
def udp_pair():
    """A robot receiver and a controller link on 127.0.0.1, free port; always closed."""
    server = UdpTransport(("127.0.0.1", 0))
    host, port = server.local_address
    robot = RobotReceiver(Channel(server), n_tendons=4, q_limit_mm=2.0, heartbeat_timeout_s=0.3)
    client = UdpTransport.client(Endpoint("udp", host=host, port=port))
    link = NetworkRobotLink(Channel(client), state_timeout_s=0.3)
    yield robot, link, (host, port)
    link.close()
    robot.channel.close()


def _poll_until(fn, *, seconds=2.0):
    """Call ``fn`` until it returns truthy, bounded in time (loopback is fast)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out = fn()
        if out:
            return out
    raise AssertionError("timed out on 127.0.0.1")


def test_udp_setpoint_state_and_frame_round_trip(udp_pair):
    robot, link, _ = udp_pair
    q = np.array([0.5, -0.25, 1.0, 3.0])  # last one beyond the 2 mm limit
    link.send_setpoints(q)
    _poll_until(lambda: robot.poll(0.05))
    target = robot.target_mm(np.zeros(4))
    np.testing.assert_array_equal(target, [0.5, -0.25, 1.0, 2.0])
    image = (np.arange(380 * 400) % 251).astype(np.uint8).reshape(380, 400)
    robot.send_state(np.full(4, 0.1), target)
    robot.send_frame(image, capture_t_s=12.0, encoding=FrameEncoding.RAW)
    frames = []
    _poll_until(lambda: frames.extend(link.poll(0.05)) or len(frames) == 1)
    np.testing.assert_array_equal(frames[0][0], image)
    assert link.state.flags == StateFlags.LIMITED
    np.testing.assert_array_equal(link.state.q_applied_mm, [0.5, -0.25, 1.0, 2.0])
    assert link.state.last_setpoint_seq == 1
    assert link.robot_alive()
    assert robot.limited == 1
    assert robot.counters()["accepted"] == {"SETPOINT": 1}


def test_udp_garbage_replay_and_stale_are_counted_never_applied(udp_pair):
    robot, link, addr = udp_pair
    link.send_setpoints([0.1, 0.1, 0.1, 0.1])
    _poll_until(lambda: robot.poll(0.05))
    np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), np.full(4, 0.1))
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    try:
        raw.sendto(b"not a packet at all, definitely", addr)
        good = encode_packet(Setpoint(np.full(4, 1.5)), session=77, seq=1, t_s=time.time())
        corrupted = bytearray(good)
        corrupted[30] ^= 1
        raw.sendto(bytes(corrupted), addr)
        old = encode_packet(Setpoint(np.full(4, 1.5)), session=77, seq=2, t_s=time.time() - 5)
        raw.sendto(old, addr)
        fresh = encode_packet(Setpoint(np.full(4, 1.5)), session=77, seq=3, t_s=time.time())
        raw.sendto(fresh, addr)  # valid, but another controller owns the link: busy
        raw.sendto(fresh, addr)  # replay of the same datagram
        cut = encode_packet(Setpoint(np.zeros(4)), session=77, seq=4, t_s=time.time())
        raw.sendto(cut[:-4], addr)  # truncated: shorter than its length field says
        _poll_until(lambda: robot.poll(0.05) * 0 or robot.rejected_total >= 6)
        raw.settimeout(2.0)
        reply = decode_packet(raw.recv(2048))  # the refused sender hears why
    finally:
        raw.close()
    rejected = robot.counters()["rejected"]
    assert rejected == {
        "magic": 1, "crc": 1, "stale": 1, "out_of_order": 1, "length": 1, "busy": 1
    }  # fmt: skip
    assert isinstance(reply.body, Busy) and reply.session == robot.channel.session
    # Nothing from the other socket was applied: the owner's set-point stands.
    np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), np.full(4, 0.1))
    assert robot.counters()["accepted"] == {"SETPOINT": 1}


def test_robot_holds_on_heartbeat_loss_and_resumes_only_on_new_setpoint():
    clock = _Clock()
    server = UdpTransport(("127.0.0.1", 0))
    host, port = server.local_address
    robot = RobotReceiver(
        Channel(server), n_tendons=4, q_limit_mm=2.0, heartbeat_timeout_s=0.3, clock=clock
    )
    link = NetworkRobotLink(
        Channel(UdpTransport.client(Endpoint("udp", host=host, port=port))),
        heartbeat_period_s=0.1,
        clock=clock,
    )
    try:
        assert robot.holding()  # no controller yet
        np.testing.assert_array_equal(robot.target_mm(np.full(4, 0.05)), np.full(4, 0.05))
        link.send_setpoints([1.0, 0.0, -1.0, 0.0])
        _poll_until(lambda: robot.poll(0.05))
        np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), [1.0, 0.0, -1.0, 0.0])
        for _ in range(3):  # heartbeats keep it alive well past the timeout
            clock.t += 0.2
            link.keepalive()
            _poll_until(lambda: robot.poll(0.05))
            assert not robot.holding()
        clock.t += 0.31  # the controller went silent
        q_motor = np.array([0.7, 0.0, -0.6, 0.01])
        assert robot.holding()
        np.testing.assert_array_equal(robot.target_mm(q_motor), q_motor)
        robot.send_state(q_motor, robot.target_mm(q_motor))
        _poll_until(lambda: link.poll(0.05) or link.state)
        assert link.state.flags & StateFlags.HOLDING
        link.heartbeat()  # a heartbeat alone does not replay the old set-point
        _poll_until(lambda: robot.poll(0.05))
        np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), q_motor)
        link.send_setpoints([0.2, 0.0, 0.0, 0.0])
        _poll_until(lambda: robot.poll(0.05))
        np.testing.assert_array_equal(robot.target_mm(q_motor), [0.2, 0.0, 0.0, 0.0])
        counters = robot.counters()
        assert counters["holds"] == {"no_controller": 1, "heartbeat_lost": 1}
        assert counters["heartbeat_lost"] == 1
    finally:
        link.channel.close()
        robot.channel.close()


def test_controller_detects_robot_loss():
    clock = _Clock()
    watchdog = Watchdog(0.5, clock)
    assert watchdog.expired()  # never fed
    watchdog.feed()
    clock.t += 0.49
    assert not watchdog.expired()
    clock.t += 0.02
    assert watchdog.expired() and watchdog.expired()
    assert watchdog.expirations == 1  # one loss, counted once


def test_hold_and_latched_estop(udp_pair):
    robot, link, _ = udp_pair
    link.send_setpoints([0.3, 0.0, 0.0, 0.0])
    _poll_until(lambda: robot.poll(0.05))
    np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), [0.3, 0.0, 0.0, 0.0])
    link.hold()
    _poll_until(lambda: robot.poll(0.05))
    np.testing.assert_array_equal(robot.target_mm(np.full(4, 0.2)), np.full(4, 0.2))
    link.send_setpoints([0.4, 0.0, 0.0, 0.0])
    _poll_until(lambda: robot.poll(0.05))
    np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), [0.4, 0.0, 0.0, 0.0])
    link.estop()
    _poll_until(lambda: robot.poll(0.05))
    np.testing.assert_array_equal(robot.target_mm(np.full(4, 0.35)), np.full(4, 0.35))
    link.send_setpoints([1.0, 1.0, 1.0, 1.0])
    _poll_until(lambda: robot.poll(0.05) or robot.rejected["estopped"])
    np.testing.assert_array_equal(robot.target_mm(np.zeros(4)), np.full(4, 0.35))
    assert robot.flags() & StateFlags.ESTOP
    assert robot.counters()["holds"] == {"hold_message": 1, "estop": 1}
    assert robot.rejected["estopped"] == 1


def test_wrong_tendon_count_rejected_and_not_accepted(udp_pair):
    robot, link, _ = udp_pair
    link.send_setpoints([0.3, 0.0, 0.0])
    _poll_until(lambda: robot.poll(0.05) * 0 or robot.rejected_total)
    assert robot.holding()
    counters = robot.counters()
    assert counters["rejected"] == {"tendon_count": 1}
    assert counters["accepted"] == {} and counters["owners"] == 0  # it claimed nothing


def test_serial_loop_round_trip_with_garbage_on_the_line():
    port = serial.serial_for_url("loop://", timeout=0)
    transport = SerialTransport(port)
    channel = Channel(transport)
    try:
        port.write(b"\x13\x37line noise\x00")  # not COBS: framing error
        port.write(cobs_encode(b"CSRV too short") + b"\x00")  # valid frame, bad packet
        channel.send(Setpoint(np.array([0.5, -0.5, 0.0, 0.25])))
        packets = _poll_until(lambda: channel.receive(0.05))
        ((packet, source),) = packets
        assert source is None
        np.testing.assert_array_equal(packet.body.q_mm, [0.5, -0.5, 0.0, 0.25])
        assert transport.framing_errors == 1
        # Framing errors reach the channel's counters (and so STATE's rejected_total).
        assert channel.counters()["rejected"] == {"short": 1, "framing": 1}
        assert channel.rejected_total == 2
    finally:
        channel.close()


def test_serial_pty_both_ends():
    """Controller and robot on the two ends of a pseudo-terminal, as on a real serial line."""
    master_fd, slave_fd = os.openpty()
    robot_port = serial.Serial(os.ttyname(slave_fd), 115200, timeout=0)
    master = _FdPort(master_fd)
    robot = RobotReceiver(Channel(SerialTransport(robot_port)), n_tendons=4, q_limit_mm=2.0)
    link = NetworkRobotLink(Channel(SerialTransport(master)))
    try:
        link.send_setpoints([0.1, 0.2, 0.3, 0.4])
        _poll_until(lambda: robot.poll(0.05))
        target = robot.target_mm(np.zeros(4))
        np.testing.assert_array_equal(target, [0.1, 0.2, 0.3, 0.4])
        robot.send_state(np.zeros(4), target)
        _poll_until(lambda: link.poll(0.05) or link.state)
        np.testing.assert_array_equal(link.state.q_applied_mm, target)
    finally:
        robot_port.close()
        os.close(master_fd)
        os.close(slave_fd)


class _FdPort:
    """The pty master as a minimal pyserial-like port (read/write/in_waiting/close)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)

    @property
    def in_waiting(self) -> int:
        try:
            self._pending = os.read(self.fd, 65536)
        except BlockingIOError:
            self._pending = b""
        return len(self._pending)

    def read(self, n: int) -> bytes:
        return self._pending[:n]

    def write(self, data: bytes) -> int:
        return os.write(self.fd, data)

    def close(self) -> None:
        """The test closes the descriptor itself."""
