"""The Dynamixel link: the real dynamixel-sdk against a simulated Protocol 2.0 bus on a pty."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk")

from dynamixel_sdk import Protocol2PacketHandler

from continuum_servo.adaptation import make_estimator
from continuum_servo.cli import main
from continuum_servo.errors import InputError
from continuum_servo.hardware.dynamixel import (
    ADDR_GOAL_POSITION,
    ADDR_OPERATING_MODE,
    ADDR_PROFILE_VELOCITY,
    EXTENDED_POSITION_MODE,
    DynamixelRig,
    MotorMap,
    TendonMotor,
    open_dynamixel_link,
    parse_dynamixel_url,
    profile_velocity_units,
)
from continuum_servo.hardware.dynamixel_sim import SimulatedServoBus, crc16
from continuum_servo.hardware.rig import RigConfig, load_rig
from continuum_servo.hardware.servo import run_servo
from continuum_servo.sim import SimulatedCatheter, load_environment

MM_PER_REV = 6.0
MM_PER_TICK = MM_PER_REV / 4096
POWER_ON = {1: 1000, 2: -2000, 3: 0, 4: 50_000}  # the servos' positions when the bus starts
ONE_PER_TENDON = DynamixelRig(tendons=tuple(TendonMotor(id=i) for i in (1, 2, 3, 4)))
PAIRS = DynamixelRig(
    tendons=(
        TendonMotor(id=1, sign=1, drive="pair"),
        TendonMotor(id=2, sign=1, drive="pair"),
        TendonMotor(id=1, sign=-1, drive="pair"),
        TendonMotor(id=2, sign=-1, drive="pair"),
    )
)


class ManualClock:
    """A monotonic clock the test advances."""

    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


@pytest.fixture(autouse=True)
def patient_sdk(monkeypatch):
    """The SDK's reply timeout is 2 x LATENCY_TIMER + 2 ms (34 ms for a U2D2's 16 ms).

    The bus thread here shares the interpreter with the SDK and a loaded 2-core machine
    with the rest of the suite; a 64 ms latency timer (130 ms timeout) keeps start-up
    from failing on a scheduling hiccup. What is tested is unchanged: a silent servo
    still times out, only later.
    """
    import dynamixel_sdk.port_handler

    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 64)


@pytest.fixture
def bus_factory():
    """Start simulated buses (catheter 'no-bend' behind them); stop them and their links."""
    started: list[tuple[SimulatedServoBus, list]] = []

    def make(rig: DynamixelRig = ONE_PER_TENDON, **faults) -> SimulatedServoBus:
        ids = tuple(dict.fromkeys(t.id for t in rig.tendons))
        truth = MotorMap.build(rig, MM_PER_REV, {i: POWER_ON[i] for i in ids})
        sim = SimulatedCatheter(load_environment("no-bend"), seed=0)
        bus = SimulatedServoBus(ids, sim, truth, seed=0, **faults).start()
        started.append((bus, []))
        return bus

    def connect(bus: SimulatedServoBus, rig: DynamixelRig | None = None, **options):
        ids = ",".join(str(i) for i in bus.motors.ids)
        url = f"dynamixel://{bus.device}?ids={ids}&baud=1000000&mm_per_rev={MM_PER_REV}"
        link = open_dynamixel_link(
            url, rig, n_tendons=4, q_limit_mm=1.0, rate_limit_mm_s=4.0, **options
        )
        next(links for b, links in started if b is bus).append(link)
        return link

    make.connect = connect  # type: ignore[attr-defined]
    yield make
    for bus, links in started:
        for link in links:
            if link.bus.port.is_open:
                link.close()
        bus.stop()


def _wait_until(condition, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.01)


def test_crc16_agrees_with_the_sdk():
    rng = np.random.default_rng(0)
    handler = Protocol2PacketHandler()
    for n in (1, 7, 64, 300):
        data = rng.integers(0, 256, n).tolist()
        assert crc16(bytes(data)) == handler.updateCRC(0, data, n)
    # The e-Manual's example: PING to id 1 ends in CRC 0x4E19.
    assert crc16(bytes.fromhex("FFFFFD0001030001")) == 0x4E19


def test_parse_url_and_its_errors():
    url = parse_dynamixel_url("dynamixel:///dev/ttyUSB0?ids=1,2,3,4&baud=1000000&mm_per_rev=6.28")
    assert (url.device, url.ids, url.baud, url.mm_per_rev) == (
        "/dev/ttyUSB0",
        (1, 2, 3, 4),
        1000000,
        6.28,
    )
    assert parse_dynamixel_url("dynamixel://COM3?ids=7&mm_per_rev=3").baud == 57600
    for text, field in [
        ("dynamixel:///dev/ttyUSB0?mm_per_rev=6", "'ids' is required"),
        ("dynamixel:///dev/ttyUSB0?ids=1,2", "'mm_per_rev' is required"),
        ("dynamixel:///dev/ttyUSB0?ids=1,x&mm_per_rev=6", "'ids' must be integers"),
        ("dynamixel:///dev/ttyUSB0?ids=1,1&mm_per_rev=6", "repeats"),
        ("dynamixel:///dev/ttyUSB0?ids=1&mm_per_rev=-2", "'mm_per_rev' must be"),
        ("dynamixel:///dev/ttyUSB0?ids=1&mm_per_rev=6&baud=fast", "'baud' must be"),
        ("dynamixel:///dev/ttyUSB0?ids=1&mm_per_rev=6&speed=3", "unknown query field 'speed'"),
        ("dynamixel://?ids=1&mm_per_rev=6", "device is missing"),
    ]:
        with pytest.raises(InputError, match=field) as info:
            parse_dynamixel_url(text)
        assert str(info.value).startswith("robot: ") and info.value.field == "robot"
        assert "\n" not in str(info.value)


def test_motor_map_unit_conversion_and_pair_least_squares():
    one = MotorMap.build(ONE_PER_TENDON, MM_PER_REV, POWER_ON)
    # One turn (4096 ticks) is mm_per_rev of tendon travel.
    ticks = one.ticks_from_tendons([MM_PER_REV, -MM_PER_REV / 2, 0.0, 1.5])
    np.testing.assert_array_equal(ticks - one.zero_ticks, [4096, -2048, 0, 1024])
    q = np.random.default_rng(1).uniform(-1, 1, 4)
    back = one.tendons_from_ticks(one.ticks_from_tendons(q))
    assert np.max(np.abs(back - q)) <= MM_PER_TICK / 2
    pair = MotorMap.build(PAIRS, MM_PER_REV, {1: 10, 2: -10})
    # Antagonistic set-points are reproduced; otherwise the motor takes the mean of s_i q_i.
    np.testing.assert_array_equal(
        pair.ticks_from_tendons([0.6, 0.3, -0.6, -0.3]), [10 + 410, -10 + 205]
    )
    np.testing.assert_array_equal(pair.ticks_from_tendons([0.6, 0.0, 0.0, 0.0]), [10 + 205, -10])
    np.testing.assert_allclose(
        pair.tendons_from_ticks([10 + 410, -10]), [410 * MM_PER_TICK, 0, -410 * MM_PER_TICK, 0]
    )


def test_profile_velocity_closed_form():
    # 4 mm/s on a 6 mm/turn pulley: 40 rev/min, 174.67 units of 0.229 rev/min, rounded down.
    assert profile_velocity_units(4.0, 6.0) == 174
    assert profile_velocity_units(1e-6, 6.0) == 1


def test_rig_table_is_validated():
    with pytest.raises(ValueError, match="opposite signs"):
        DynamixelRig(tendons=(TendonMotor(id=1, drive="pair"), TendonMotor(id=1, drive="pair")))
    with pytest.raises(ValueError, match="exactly two"):
        DynamixelRig(tendons=(TendonMotor(id=1, drive="pair"), TendonMotor(id=2)))
    with pytest.raises(ValueError, match="one 'tendon' drive"):
        DynamixelRig(tendons=(TendonMotor(id=1), TendonMotor(id=1, sign=-1)))


def test_open_sets_extended_mode_homes_at_start_and_enables_torque(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus)
    np.testing.assert_array_equal(link.motors.zero_ticks, [POWER_ON[i] for i in (1, 2, 3, 4)])
    for servo in bus.servos.values():
        assert servo.table[ADDR_OPERATING_MODE] == EXTENDED_POSITION_MODE
        assert servo.torque
        assert servo.get(ADDR_PROFILE_VELOCITY, 4) == profile_velocity_units(4.0, MM_PER_REV)
        assert servo.get(ADDR_GOAL_POSITION, 4) == POWER_ON[servo.id]  # torque on moved nothing
    link.poll()
    np.testing.assert_array_equal(link.state.q_motor_mm, np.zeros(4))


def test_stored_offset_zero(bus_factory):
    # The stored zero is one turn below the power-on position: the tendon reads +1 turn.
    rig = DynamixelRig(
        tendons=tuple(TendonMotor(id=i, zero=POWER_ON[i] - 4096) for i in (1, 2, 3, 4))
    )
    link = bus_factory.connect(bus_factory(), rig)
    link.poll()
    np.testing.assert_allclose(link.state.q_motor_mm, np.full(4, MM_PER_REV))


def test_setpoints_are_position_and_rate_limited_in_goal_ticks(bus_factory):
    bus = bus_factory()
    clock = ManualClock()
    link = bus_factory.connect(bus)
    link.clock = clock
    link.watchdog.clock = clock
    link.send_setpoints([0.1, 0.0, 0.0, 0.0])  # first: one heartbeat period (0.05 s) of travel
    clock.t_s += 0.1
    link.send_setpoints([5.0, -5.0, 0.05, 0.0])  # 0.1 s at 4 mm/s: at most 0.4 mm from 0.1
    _wait_until(lambda: bus.counts["sync_writes"] >= 3)
    goals = np.array([bus.servos[i].get(ADDR_GOAL_POSITION, 4) for i in (1, 2, 3, 4)])
    zero = np.array([POWER_ON[i] for i in (1, 2, 3, 4)])
    np.testing.assert_array_equal(
        goals - zero, np.rint(np.array([0.5, -0.4, 0.05, 0]) / MM_PER_TICK)
    )
    assert link.limited == 1
    clock.t_s += 10.0  # long enough for any step: now only the position limit acts
    link.send_setpoints([5.0, -5.0, 0.0, 0.0])
    _wait_until(lambda: bus.servos[1].get(ADDR_GOAL_POSITION, 4) != goals[0])
    assert bus.servos[1].get(ADDR_GOAL_POSITION, 4) - zero[0] == round(1.0 / MM_PER_TICK)
    assert bus.servos[2].get(ADDR_GOAL_POSITION, 4) - zero[1] == -round(1.0 / MM_PER_TICK)


def test_motors_reach_setpoints_and_pair_drive_moves_both_tendons(bus_factory):
    bus = bus_factory(PAIRS)
    link = bus_factory.connect(bus, PAIRS)
    q = np.array([0.3, -0.2, -0.3, 0.2])

    def arrived() -> bool:
        link.send_setpoints(q)
        link.poll()
        return np.max(np.abs(link.state.q_motor_mm - q)) < 0.003

    _wait_until(arrived)
    # The plant behind the bus: the catheter's tendons (antagonists share a pulley).
    np.testing.assert_allclose(bus.sim.q_motor_mm, q, atol=0.005)
    link.poll()
    np.testing.assert_allclose(link.state.q_motor_mm, bus.sim.q_motor_mm, atol=0.005)
    assert link.state.flags == 0


def test_reply_crc_errors_are_counted_never_applied(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus)
    bus.reply_crc_error_rate = 0.2
    readings = []
    for _ in range(150):
        link.poll()
        if link.state is not None:
            readings.append(tuple(np.rint(link.state.q_motor_mm / MM_PER_TICK).astype(int)))
    served = {tuple(np.array(p) - list(POWER_ON.values())) for p in bus.served_positions}
    assert bus.counts["reply_corrupted"] > 0
    assert 0 < link.errors["read_rx_corrupt"] <= bus.counts["reply_corrupted"]
    assert set(readings) <= served  # every accepted reading is one the servos sent
    assert link.robot_alive()


def test_request_crc_errors_lose_goals_not_the_robot(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus)
    bus.request_crc_error_rate = 0.3
    for _ in range(30):
        link.send_setpoints([0.0, 0.0, 0.0, 0.0])
        link.poll()
    assert bus.counts["request_crc_error"] == bus.counts["request_corrupted"] > 0
    assert bus.counts["sync_writes"] + bus.counts["sync_reads"] < bus.counts["requests"]
    assert link.robot_alive()


def test_servo_that_stops_answering_loses_the_robot(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus, state_timeout_s=0.2)
    link.poll()
    assert link.robot_alive()
    bus.silence(3)
    start = time.monotonic()
    while link.robot_alive():
        link.poll()
        assert time.monotonic() - start < 2.0
    assert link.errors["read_rx_timeout"] > 0
    assert link.counters()["robot_lost"] == 1


def test_servo_hardware_error_loses_the_robot_and_is_refused_at_start(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus, state_timeout_s=0.2)
    link.poll()
    bus.overload(2)  # the servo switches its torque off and flags every reply
    start = time.monotonic()
    while link.robot_alive():
        link.poll()
        assert time.monotonic() - start < 2.0
    assert link.errors["read_hardware_alert"] > 0
    assert not bus.servos[2].torque
    link.close()
    with pytest.raises(InputError, match=r"servo id 2 on .*: Hardware error occurred"):
        bus_factory.connect(bus)


def test_close_holds_and_release_switches_torque_off(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus)
    for _ in range(5):
        link.send_setpoints([0.2, 0.0, -0.2, 0.0])
        time.sleep(0.02)
    link.close()
    present = bus.present_ticks()
    goals = [bus.servos[i].get(ADDR_GOAL_POSITION, 4) for i in (1, 2, 3, 4)]
    # Held at the last present position read, torque still on (on_exit = "hold").
    assert max(abs(g - p) for g, p in zip(goals, present, strict=True)) <= round(0.1 / MM_PER_TICK)
    assert all(s.torque for s in bus.servos.values())
    release = DynamixelRig(tendons=ONE_PER_TENDON.tendons, on_exit="release")
    bus_factory.connect(bus, release).close()
    assert not any(s.torque for s in bus.servos.values())


def test_missing_device_and_silent_servo_are_one_line_errors(bus_factory, tmp_path):
    with pytest.raises(InputError, match="cannot open") as info:
        open_dynamixel_link(
            f"dynamixel://{tmp_path / 'ttyUSB9'}?ids=1&mm_per_rev=6",
            None, n_tendons=1, q_limit_mm=1.0, rate_limit_mm_s=4.0,
        )  # fmt: skip
    assert "\n" not in str(info.value)
    bus = bus_factory()
    with pytest.raises(InputError, match=r"servo id 9 .* does not answer") as info:
        open_dynamixel_link(
            f"dynamixel://{bus.device}?ids=1,2,3,9&baud=1000000&mm_per_rev=6",
            None, n_tendons=4, q_limit_mm=1.0, rate_limit_mm_s=4.0,
        )  # fmt: skip
    assert "\n" not in str(info.value)
    assert not any(s.torque for s in bus.servos.values())  # nothing was enabled
    with pytest.raises(InputError, match="2 ids for 4 tendons"):
        open_dynamixel_link(
            f"dynamixel://{bus.device}?ids=1,2&mm_per_rev=6",
            None, n_tendons=4, q_limit_mm=1.0, rate_limit_mm_s=4.0,
        )  # fmt: skip


def test_closed_loop_servo_through_the_bus_and_hold_when_a_servo_stops(bus_factory):
    bus = bus_factory()
    link = bus_factory.connect(bus, state_timeout_s=0.3)
    rig = RigConfig()
    summary = run_servo(rig, make_estimator("iir", alpha=0.9), bus.next_frame, link, seconds=3.0)
    # The marker approaches the image centre; the tendons stayed in the limits.
    assert summary.setpoints_sent > 30
    assert summary.last_distance_px < 0.5 * summary.first_distance_px
    assert np.max(np.abs(bus.sim.q_motor_mm)) <= rig.controller.q_limit_mm + MM_PER_TICK
    bus.silence(2)
    writes = bus.counts["sync_writes"]
    lost = run_servo(rig, make_estimator("iir", alpha=0.9), bus.next_frame, link, seconds=1.5)
    assert lost.holds["robot_lost"] > 0
    # At most the frames before the watchdog expired sent goals (0.3 s at 30 fps).
    assert bus.counts["sync_writes"] - writes <= 0.3 * 30 + 2


def test_rig_file_dynamixel_table(tmp_path):
    path = tmp_path / "rig.toml"
    rows = "\n".join(
        f"  {{ id = {i}, sign = {s}, drive = 'pair' }},"
        for i, s in ((1, 1), (2, 1), (1, -1), (2, -1))
    )
    path.write_text(f"[dynamixel]\non_exit = 'release'\ntendons = [\n{rows}\n]\n")
    rig = load_rig(str(path))
    assert rig.dynamixel == DynamixelRig(tendons=PAIRS.tendons, on_exit="release")
    path.write_text("[dynamixel]\ntendons = [{ id = 1, sign = 2 }]\n")
    with pytest.raises(InputError, match=r"rig.toml: field 'dynamixel.tendons.0.sign'"):
        load_rig(str(path))


def test_dynamixel_sim_process_serves_the_sdk(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "continuum_servo.cli",
            "dynamixel-sim",
            "--seed",
            "3",
            "--seconds",
            "30",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        listening = json.loads(proc.stdout.readline())
        assert listening["event"] == "listening"
        link = open_dynamixel_link(
            listening["robot"], None, n_tendons=4, q_limit_mm=1.0, rate_limit_mm_s=4.0
        )
        # Homing at start: the zeros are the seeded power-on positions.
        power_on = np.random.default_rng(3).integers(-4096, 4096, 4)
        np.testing.assert_array_equal(link.motors.zero_ticks, power_on)
        q = np.array([0.2, 0.0, -0.2, 0.0])

        def arrived() -> bool:
            link.send_setpoints(q)
            link.poll()
            return np.max(np.abs(link.state.q_motor_mm - q)) < 0.003

        _wait_until(arrived, timeout_s=5.0)
        link.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["event"] == "summary"
    np.testing.assert_allclose(summary["q_motor_mm"], q, atol=0.005)
    assert summary["counts"]["sync_writes"] >= link.sent["SETPOINT"]


def test_dynamixel_sim_servo_closes_the_loop_in_one_command(capsys):
    with pytest.raises(SystemExit) as info:
        main(["dynamixel-sim", "--servo", "--env", "one-bend", "--seconds", "3", "--seed", "1"])
    assert info.value.code == 0
    events = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [e["event"] for e in events] == ["listening", "servo", "summary"]
    servo, bus = events[1], events[2]
    assert servo["last_distance_px"] < 0.5 * servo["first_distance_px"]
    assert servo["link"]["robot_lost"] == 0
    # Every goal the servo sent was one SYNC_WRITE on the bus (plus one at start-up and
    # the hold at exit); no tendon left the limits.
    assert bus["counts"]["sync_writes"] == servo["link"]["sent"]["SETPOINT"] + 2
    assert max(abs(q) for q in bus["q_motor_mm"]) <= 1.0 + MM_PER_TICK


@pytest.fixture(scope="module")
def marker_frames(tmp_path_factory):
    """Forty rendered frames of the 'no-bend' scene as an image folder (the camera)."""
    sim = SimulatedCatheter(load_environment("no-bend"), seed=3)
    folder = tmp_path_factory.mktemp("frames")
    frame = sim.reset(seed=3)
    for k in range(40):
        assert cv2.imwrite(str(folder / f"{k:03d}.png"), frame)
        frame = sim.step(np.full(4, 0.005 * k))
    return folder


def _robot_url(bus: SimulatedServoBus) -> str:
    return f"dynamixel://{bus.device}?ids=1,2,3,4&baud=1000000&mm_per_rev={MM_PER_REV:g}"


def test_servo_cli_drives_the_bus_and_holds_at_exit(bus_factory, marker_frames, capsys):
    bus = bus_factory()
    argv = ["servo", "--camera", str(marker_frames), "--robot", _robot_url(bus), "--verbose"]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 0
    events = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    summary = events[-1]
    sent = summary["link"]["sent"]["SETPOINT"]
    assert sent == sum(e["sent"] for e in events if e["event"] == "step") > 0
    _wait_until(lambda: bus.counts["sync_writes"] == sent + 2)  # + start-up goals + hold
    # The last goals are the hold: the present positions read at exit, torque still on.
    goals = np.array([bus.servos[i].get(ADDR_GOAL_POSITION, 4) for i in (1, 2, 3, 4)])
    assert np.max(np.abs(goals - bus.present_ticks())) <= round(0.05 / MM_PER_TICK)
    assert all(s.torque for s in bus.servos.values())


def test_teleop_cli_on_the_bus(bus_factory, marker_frames):
    bus = bus_factory()
    primary, secondary = os.openpty()  # teleop reads arrow keys from a terminal
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "continuum_servo.cli", "teleop", "--camera",
             str(marker_frames), "--robot", _robot_url(bus), "--seconds", "30"],
            stdin=secondary, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        while proc.poll() is None:  # keys sent before teleop reads the terminal are flushed
            os.write(primary, b"\x1b[C")  # push right (latched)
            time.sleep(0.05)
        out, err = proc.communicate(timeout=10)
    finally:
        os.close(secondary)
        os.close(primary)
    assert proc.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["link"]["robot_lost"] == 0
    sent = summary["link"]["sent"]["SETPOINT"]
    assert sent > 0
    _wait_until(lambda: bus.counts["sync_writes"] == sent + 2)


@pytest.mark.parametrize(
    ("robot", "message"),
    [
        ("dynamixel:///dev/ttyNONE?ids=1,2,3,4&mm_per_rev=6", "--robot: cannot open"),
        ("dynamixel:///dev/ttyNONE?ids=1,2,3,4", "field 'mm_per_rev' is required"),
        ("BUS?ids=1,2,3,4&baud=1000000&mm_per_rev=6", "servo id 3 on /dev/"),  # silent
    ],
)
def test_servo_cli_bad_dynamixel_robot_exits_2_with_one_line(
    bus_factory, marker_frames, robot, message, capsys
):
    bus = bus_factory()
    bus.silence(3)
    robot = robot.replace("BUS", f"dynamixel://{bus.device}")
    with pytest.raises(SystemExit) as info:
        main(["servo", "--camera", str(marker_frames), "--robot", robot])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not any(s.torque for s in bus.servos.values())


def test_camera_robot_is_refused_on_a_dynamixel_bus(capsys):
    with pytest.raises(SystemExit) as info:
        main(["servo", "--camera", "robot", "--robot", "dynamixel:///dev/ttyUSB0?ids=1"])
    assert info.value.code == 2
    assert "a Dynamixel bus has none" in capsys.readouterr().err


def test_dynamixel_sim_servo_with_a_pair_drive_rig_file(tmp_path, capsys):
    rig = tmp_path / "pair.toml"
    rows = ", ".join(f"{{ id = {t.id}, sign = {t.sign}, drive = 'pair' }}" for t in PAIRS.tendons)
    rig.write_text(f"[dynamixel]\ntendons = [{rows}]\n")
    argv = ["dynamixel-sim", "--servo", "--rig", str(rig), "--ids", "1,2", "--seconds", "2"]
    with pytest.raises(SystemExit) as info:
        main([*argv, "--env", "one-bend"])
    assert info.value.code == 0
    _, servo, bus = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert servo["setpoints_sent"] > 0
    assert bus["counts"]["sync_writes"] == servo["link"]["sent"]["SETPOINT"] + 2
    assert len(bus["present_ticks"]) == 2  # two motors moved four tendons
    q = np.array(bus["q_motor_mm"])
    assert np.max(np.abs(q)) > 0.05
    np.testing.assert_allclose(q[:2], -q[2:], atol=0.01)  # antagonists on one pulley


def test_servo_cli_dry_run_never_moves_the_motors(bus_factory, marker_frames, capsys):
    bus = bus_factory()
    with pytest.raises(SystemExit) as info:
        main(["servo", "--camera", str(marker_frames), "--robot", _robot_url(bus), "--dry-run"])
    assert info.value.code == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["setpoints_sent"] == 0 and "SETPOINT" not in summary["link"]["sent"]
    _wait_until(lambda: bus.counts["sync_writes"] == 2)  # start-up goals, hold at exit
    goals = [bus.servos[i].get(ADDR_GOAL_POSITION, 4) for i in (1, 2, 3, 4)]
    assert goals == [POWER_ON[i] for i in (1, 2, 3, 4)]  # where they were found
