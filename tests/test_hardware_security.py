"""Who may drive the robot: one controller at a time, HOLD/ESTOP from anyone, keys,
replays, guards against remote addresses, bounded receive and blocked serial writes.

Every socket here is on 127.0.0.1; guards against remote addresses are tested by their
refusal before any socket or port is opened.
"""

import os
import socket
import sys
import time

import numpy as np
import pytest
import serial

from continuum_servo.cli import main
from continuum_servo.errors import InputError
from continuum_servo.hardware.keys import load_key, write_new_key
from continuum_servo.hardware.link import Channel, NetworkRobotLink, RobotBusy, RobotReceiver
from continuum_servo.hardware.protocol import (
    Busy,
    Estop,
    Heartbeat,
    Hold,
    Setpoint,
    State,
    StateFlags,
    encode_packet,
    frame_chunks,
)
from continuum_servo.hardware.transport import (
    Endpoint,
    LinkDown,
    SerialTransport,
    UdpTransport,
    cobs_decode,
    parse_endpoint,
)

KEY = bytes(range(32))


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _poll_until(fn, *, seconds=5.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out = fn()
        if out:
            return out
    raise AssertionError("timed out on 127.0.0.1")


class _Robot:
    """A robot receiver on 127.0.0.1 with a manual watchdog clock."""

    def __init__(self, *, key=None, max_age_s=0.5) -> None:
        self.clock = _Clock()
        server = UdpTransport(("127.0.0.1", 0))
        self.address = server.local_address
        self.rx = RobotReceiver(
            Channel(server, key=key, max_age_s=max_age_s),
            n_tendons=4,
            q_limit_mm=2.0,
            heartbeat_timeout_s=0.3,
            clock=self.clock,
        )
        self.endpoint = Endpoint("udp", host=self.address[0], port=self.address[1])

    def controller(self, *, key=None) -> NetworkRobotLink:
        return NetworkRobotLink(Channel(UdpTransport.client(self.endpoint), key=key))

    def handled(self) -> int:
        """Packets the robot accepted or rejected so far."""
        return self.rx.rejected_total + sum(self.rx.channel.accepted.values())

    def settle(self, seconds: float = 5.0) -> None:
        """Poll until the robot handled one more packet (accepted or rejected)."""
        before = self.handled()
        _poll_until(lambda: self.rx.poll(0.02) * 0 or self.handled() > before, seconds=seconds)

    def target(self, q_motor=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
        return self.rx.target_mm(np.asarray(q_motor, dtype=float))


@pytest.fixture
def robot():
    r = _Robot()
    yield r
    r.rx.channel.close()


def test_second_controller_is_refused_with_busy_and_the_first_keeps_driving(robot):
    first, second = robot.controller(), robot.controller()
    try:
        first.send_setpoints([0.5, 0.0, 0.0, 0.0])
        robot.settle()
        second.send_setpoints([-1.0, 0.0, 0.0, 0.0])
        robot.settle()
        second.heartbeat()
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.5, 0.0, 0.0, 0.0])
        # The refused one hears BUSY (once per 0.1 s of the robot's clock) and says so.
        with pytest.raises(RobotBusy, match="in use by another controller"):
            _poll_until(lambda: second.poll(0.02) or False)
        assert second.refused
        robot.rx.send_state(np.zeros(4), robot.target())
        _poll_until(lambda: first.poll(0.02) or first.state)  # STATE goes to the owner
        assert not first.refused and first.robot_alive()
        first.send_setpoints([0.6, 0.0, 0.0, 0.0])
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.6, 0.0, 0.0, 0.0])
        counters = robot.rx.counters()
        assert counters["rejected"] == {"busy": 2}
        assert counters["accepted"] == {"SETPOINT": 2}
        assert counters["sent"] == {"BUSY": 1, "STATE": 1} and counters["owners"] == 1
    finally:
        second.close()  # refused: sends no HOLD on the way out
        first.channel.close()
    with pytest.raises(AssertionError):  # nothing more arrived: no HOLD from the refused one
        robot.settle(seconds=0.3)


def test_hold_and_estop_from_anyone_but_only_the_owner_moves_the_robot(robot):
    owner, other = robot.controller(), robot.controller()
    try:
        owner.send_setpoints([0.5, 0.0, 0.0, 0.0])
        robot.settle()
        other.hold()  # stopping must always be possible
        robot.settle()
        np.testing.assert_array_equal(robot.target([0.4, 0, 0, 0]), [0.4, 0, 0, 0])
        other.send_setpoints([1.0, 1.0, 1.0, 1.0])  # still not the owner
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.4, 0, 0, 0])
        owner.send_setpoints([0.7, 0.0, 0.0, 0.0])  # the owner resumes
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.7, 0, 0, 0])
        other.estop()
        robot.settle()
        owner.send_setpoints([0.8, 0.0, 0.0, 0.0])
        robot.settle()
        np.testing.assert_array_equal(robot.target([0.65, 0, 0, 0]), [0.65, 0, 0, 0])
        assert robot.rx.flags() & StateFlags.ESTOP
        assert robot.rx.counters()["holds"] == {"hold_message": 1, "estop": 1}
        assert robot.rx.rejected == {"busy": 1, "estopped": 1}
    finally:
        owner.channel.close()
        other.channel.close()


def test_link_is_free_after_the_owners_hold_or_its_heartbeat_loss(robot):
    a, b, c = robot.controller(), robot.controller(), robot.controller()
    try:
        a.heartbeat()
        robot.settle()
        a.hold()  # the owner's goodbye
        robot.settle()
        b.send_setpoints([0.2, 0.0, 0.0, 0.0])  # the first new session to speak owns it
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.2, 0, 0, 0])
        c.heartbeat()
        robot.settle()
        assert robot.rx.rejected == {"busy": 1}
        robot.clock.t += 0.31  # b went silent for longer than the heartbeat timeout
        c.send_setpoints([0.3, 0.0, 0.0, 0.0])
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.3, 0, 0, 0])
        assert robot.rx.owners == 3
    finally:
        for link in (a, b, c):
            link.channel.close()


def test_owner_session_from_another_address_is_refused(robot):
    owner = robot.controller()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    try:
        owner.send_setpoints([0.5, 0.0, 0.0, 0.0])
        robot.settle()
        forged = encode_packet(
            Setpoint(np.full(4, 2.0)), session=owner.channel.session, seq=99, t_s=time.time()
        )
        raw.sendto(forged, robot.address)
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.5, 0, 0, 0])
        assert robot.rx.rejected == {"busy": 1}
    finally:
        raw.close()
        owner.channel.close()


def test_controller_takes_state_and_frames_from_its_robot_only(robot):
    link = robot.controller()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    try:
        link.heartbeat()
        robot.settle()
        local = link.channel.transport.local_address
        forged = State(np.full(4, 9.0), np.full(4, 9.0), StateFlags.NONE, 0, 0)
        raw.sendto(encode_packet(forged, session=5, seq=1, t_s=time.time()), local)
        raw.sendto(encode_packet(Busy(), session=5, seq=2, t_s=time.time()), local)
        robot.rx.send_state(np.zeros(4), np.zeros(4))
        _poll_until(lambda: link.poll(0.02) or link.state)
        np.testing.assert_array_equal(link.state.q_motor_mm, np.zeros(4))
        assert not link.refused
        assert link.counters()["rejected"] == {"foreign": 2}
    finally:
        raw.close()
        link.channel.close()


def test_robot_restart_resets_the_frame_reassembler_and_old_session_is_rejected():
    server = UdpTransport(("127.0.0.1", 0))
    host, port = server.local_address
    link = NetworkRobotLink(Channel(UdpTransport.client(Endpoint("udp", host=host, port=port))))
    image = (np.arange(48 * 64) % 251).astype(np.uint8).reshape(48, 64)
    try:
        old = Channel(server, session=1)
        link.heartbeat()
        _poll_until(lambda: server.recv(0.02))
        server.accept_peer(link.channel.transport.local_address)
        for frame_id in (500, 501):
            for chunk in frame_chunks(image, frame_id=frame_id, capture_t_s=1.0):
                old.send(chunk)
        frames = []
        _poll_until(lambda: frames.extend(link.poll(0.02)) or len(frames) == 2)
        new = Channel(server, session=2)  # same address, new session: a restarted robot
        for chunk in frame_chunks(image, frame_id=1, capture_t_s=2.0):
            new.send(chunk)
        _poll_until(lambda: frames.extend(link.poll(0.02)) or len(frames) == 3)
        assert frames[-1][1] == 2.0  # frame 1 of the new robot, not dropped as late
        old.send(State(np.zeros(4), np.zeros(4)))  # late packet of the replaced robot
        _poll_until(lambda: link.poll(0.02) or link.counters()["rejected"])
        counters = link.counters()
        assert counters["robot_restarts"] == 1 and counters["frames_dropped"] == {}
        assert counters["rejected"] == {"old_session": 1} and link.state is None
    finally:
        link.channel.close()
        server.close()


def test_keyed_link_round_trip_and_unkeyed_or_wrongly_keyed_peers_rejected():
    robot = _Robot(key=KEY)
    good = robot.controller(key=KEY)
    unkeyed, wrong = robot.controller(), robot.controller(key=bytes(32))
    try:
        unkeyed.send_setpoints([1.0, 0.0, 0.0, 0.0])
        robot.settle()
        wrong.estop()  # not even ESTOP without the key
        robot.settle()
        good.send_setpoints([0.5, 0.0, 0.0, 0.0])
        robot.settle()
        np.testing.assert_array_equal(robot.target(), [0.5, 0, 0, 0])
        robot.rx.send_state(np.zeros(4), robot.target())
        _poll_until(lambda: good.poll(0.02) or good.state)
        assert robot.rx.rejected_total == 2 and robot.rx.counters()["rejected"] == {"auth": 2}
        assert not robot.rx.estopped
        assert good.channel.counters()["accepted"] == {"STATE": 1}
    finally:
        for link in (good, unkeyed, wrong):
            link.channel.close()
        robot.rx.channel.close()


def test_replayed_packets_rejected_with_the_clock_check_off():
    """An attacker who recorded keyed packets replays them (the robot runs --max-age 0)."""
    robot = _Robot(key=KEY, max_age_s=None)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    recorded = [
        encode_packet(Setpoint(np.full(4, 0.25 * k)), session=9, seq=k, t_s=1.0, key=KEY)
        for k in (1, 2, 3)
    ]
    try:
        for data in recorded:
            sender.sendto(data, robot.address)
            robot.settle()
        np.testing.assert_array_equal(robot.target(), np.full(4, 0.75))
        sender.sendto(encode_packet(Hold(), session=9, seq=4, t_s=1.0, key=KEY), robot.address)
        robot.settle()  # the owner's HOLD: the link is free, the robot holds
        for data in recorded:  # from the very socket that sent them, years later
            sender.sendto(data, robot.address)
            robot.settle()
        np.testing.assert_array_equal(robot.target(np.full(4, 0.25)), np.full(4, 0.25))
        assert robot.rx.counters()["rejected"] == {"out_of_order": 3}
    finally:
        sender.close()
        robot.rx.channel.close()


def test_keygen_writes_an_owner_only_key_and_refuses_to_overwrite(tmp_path):
    path = tmp_path / "robot.key"
    with pytest.raises(SystemExit) as info:
        main(["keygen", "--out", str(path)])
    assert info.value.code == 0
    assert (path.stat().st_mode & 0o777) == 0o600
    key = load_key(path)
    assert len(key) == 32
    with pytest.raises(InputError, match="exists"):
        write_new_key(path)
    assert load_key(path) == key  # not replaced
    other = write_new_key(tmp_path / "other.key")
    assert load_key(other) != key  # random
    os.chmod(path, 0o644)
    with pytest.raises(InputError, match="chmod 600"):
        load_key(path)
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    short.chmod(0o600)
    with pytest.raises(InputError, match="at least 16"):
        load_key(short)
    short.write_text("not hex at all\n")
    with pytest.raises(InputError, match="hexadecimal"):
        load_key(short)


@pytest.mark.parametrize(
    "url",
    [
        "serial://socket://192.168.1.20:7000",
        "serial://rfc2217://10.0.0.1:2217",
        "serial://socket://example.org:7000",
        "serial://spy://socket://127.0.0.1:7000",  # a wrapper could hide any URL
        "serial://hwgrep://.*",
    ],
)
def test_serial_urls_that_may_leave_the_machine_need_allow_remote(url):
    with pytest.raises(InputError, match="pass allow_remote") as info:  # CLI: --allow-remote
        parse_endpoint(url)
    assert "\n" not in str(info.value)
    assert not parse_endpoint(url, allow_remote=True).local


def test_local_serial_devices_and_loopback_urls_are_local():
    for url in ("serial:///dev/ttyUSB0", "serial://COM3", "serial://loop://"):
        assert parse_endpoint(url).local
    assert parse_endpoint("serial://socket://127.0.0.1:7000").local
    assert parse_endpoint("udp://127.0.0.1:9870").local
    assert not parse_endpoint("udp://192.168.1.20:9870", allow_remote=True).local


def _no_network(monkeypatch):
    """Make any socket creation or serial URL opening fail the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("a socket or port was opened")

    monkeypatch.setattr(socket, "socket", refuse)
    monkeypatch.setattr(serial, "serial_for_url", refuse)


@pytest.mark.parametrize(
    "args",
    [
        ["servo", "--camera", "robot", "--robot", "serial://socket://192.168.1.20:7000"],
        ["servo", "--camera", "robot", "--robot", "serial://rfc2217://10.1.2.3:2217"],
        ["fake-robot", "--listen", "serial://socket://10.1.2.3:7000", "--seconds", "1"],
        # Allowed remote, but without a key: refused as well.
        ["servo", "--camera", "robot", "--robot", "udp://10.1.2.3:9870", "--allow-remote"],
        ["fake-robot", "--listen", "10.1.2.3:9870", "--allow-remote", "--seconds", "1"],
    ],
)
def test_remote_links_refused_before_any_socket_opens(monkeypatch, capsys, args):
    _no_network(monkeypatch)
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    assert "--allow-remote" in err or "--key" in err


def test_unresolvable_host_is_one_line(monkeypatch):
    def no_dns(*args, **kwargs):
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", no_dns)
    with pytest.raises(InputError, match=r"cannot resolve host 'nohost\.invalid'"):
        UdpTransport.client(Endpoint("udp", host="nohost.invalid", port=9870, local=False))


def test_receive_is_bounded_and_kernel_drops_are_counted():
    roomy = UdpTransport(("127.0.0.1", 0), max_packets=64)
    small = UdpTransport(("127.0.0.1", 0), rcvbuf_bytes=16384)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n_sent = 2000
    try:
        for k in range(200):
            sender.sendto(k.to_bytes(4, "little"), roomy.local_address)
        assert len(roomy.recv(0.5)) == 64  # one call never drains more than its bound
        for k in range(n_sent):
            sender.sendto(k.to_bytes(4, "little") * 64, small.local_address)
        total = 0
        while batch := small.recv(0.05):
            total += len(batch)
        # The kernel stamps its drop count on each datagram it queues: one more, after
        # the drops, carries the total.
        sender.sendto(b"last", small.local_address)
        assert [data for data, _ in small.recv(1.0)] == [b"last"]
        if sys.platform.startswith("linux"):
            # SO_RXQ_OVFL: every datagram was either read or counted as dropped.
            assert 0 < small.dropped["kernel"] < n_sent
            assert total + small.dropped["kernel"] == n_sent
    finally:
        sender.close()
        roomy.close()
        small.close()


def test_serial_write_timeout_holds_the_robot_and_the_line_resynchronises():
    master_fd, slave_fd = os.openpty()
    port = serial.Serial(os.ttyname(slave_fd), 115200, timeout=0, write_timeout=0.02)
    clock = _Clock()
    transport = SerialTransport(port, name="pty", clock=clock)
    rx = RobotReceiver(Channel(transport), n_tendons=4, q_limit_mm=2.0, clock=clock)
    try:
        state = State(np.zeros(4), np.zeros(4))
        # Nobody reads the master: the kernel's buffer fills and a write times out.
        sends = 0
        while transport.send(encode_packet(state, session=1, seq=sends + 1, t_s=0.0)):
            sends += 1
            assert sends < 100_000
        assert transport.stalled and transport.dropped["write_timeout"] == 1
        rx.send_state(np.zeros(4), np.zeros(4))  # skipped while stalled: returns at once
        assert transport.dropped["write_timeout"] == 2
        assert rx.holding() and rx.target_mm(np.full(4, 0.1)).tolist() == [0.1] * 4
        assert rx.counters()["holds"] == {"write_timeout": 1}
        # The peer reads again; after retry_s the next write goes out, behind a zero.
        os.set_blocking(master_fd, False)
        while True:
            try:
                os.read(master_fd, 65536)
            except BlockingIOError:
                break
        clock.t += transport.retry_s
        last = encode_packet(Heartbeat(), session=1, seq=10**6, t_s=0.0)
        assert transport.send(last) and not transport.stalled
        time.sleep(0.05)
        line = os.read(master_fd, 65536)
        assert line.startswith(b"\x00")  # ends whatever partial frame came before
        assert cobs_decode(line[1:-1]) == last
    finally:
        port.close()
        os.close(master_fd)
        os.close(slave_fd)


def test_serial_port_that_disappears_is_one_line():
    master_fd, slave_fd = os.openpty()
    port = serial.Serial(os.ttyname(slave_fd), 115200, timeout=0, write_timeout=0.02)
    transport = SerialTransport(port, name="pty")
    os.close(slave_fd)
    os.close(master_fd)  # the adapter is unplugged
    try:
        with pytest.raises(LinkDown, match="serial port 'pty' failed") as info:
            for _ in range(3):
                transport.recv(0.01)
                transport.send(encode_packet(Estop(), session=1, seq=1, t_s=0.0))
        assert "\n" not in str(info.value)
    finally:
        port.close()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["servo", "--camera", "robot", "--robot", "udp://127.0.0.1:9", "--max-age", "nan"],
         "--max-age"),
        (["servo", "--camera", "robot", "--robot", "udp://127.0.0.1:9", "--alpha", "2"],
         "--alpha"),
        (["teleop", "--measure", "--seconds", "-1"], "--seconds"),
        (["teleop", "--measure", "--alpha", "-0.5"], "--alpha"),
        (["servo", "--camera", "", "--dry-run", "--seconds", "1"], "''"),
        (["servo", "--camera", "robot", "--robot", "udp://127.0.0.1:9", "--key", "/nonexistent/k"],
         "--key"),
    ],
)  # fmt: skip
def test_small_input_errors_exit_2_naming_the_input(monkeypatch, capsys, args, needle):
    _no_network(monkeypatch)  # each is refused before anything opens
    with pytest.raises(SystemExit) as info:
        main(args)
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and err.startswith("error: ") and "\n" not in err
    assert needle in err, err
