"""Real processes on 127.0.0.1: a fake-robot and a servo against it.

Each process is started with ``python -m continuum_servo.cli``; its stdout is JSON lines
(events). Every process is killed in teardown, with timeouts, whatever happens.
"""

import csv
import json
import queue
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from continuum_servo.cli import main
from continuum_servo.recording import load_recording


class _Process:
    """A CLI process whose JSON stdout lines are collected by a reader thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "continuum_servo.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: list[dict] = []
        self._queue: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            event = json.loads(line)
            self.events.append(event)
            self._queue.put(event)

    def wait_event(self, name: str, timeout_s: float = 30.0, **match) -> dict:
        deadline = time.monotonic() + timeout_s
        for event in self.events:
            if event.get("event") == name and all(event.get(k) == v for k, v in match.items()):
                return event
        while (left := deadline - time.monotonic()) > 0:
            try:
                event = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if event.get("event") == name and all(event.get(k) == v for k, v in match.items()):
                return event
        raise AssertionError(f"no {name} event {match} within {timeout_s} s: {self.stderr_tail()}")

    def stderr_tail(self) -> str:
        if self.proc.poll() is None:
            return "(still running)"
        return self.proc.stderr.read()[-2000:]

    def finish(self, timeout_s: float = 20.0) -> int:
        """Wait for a normal exit (SIGTERM first if still running after the timeout)."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            return self.proc.wait(timeout=5)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)  # in case a test left it stopped
            self.proc.kill()
        self.proc.wait(timeout=5)
        self._reader.join(timeout=5)


@pytest.fixture
def processes():
    started: list[_Process] = []

    def start(*args: str) -> _Process:
        p = _Process(*args)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()


def _fake_robot(start, *extra: str) -> tuple[_Process, str]:
    robot = start("fake-robot", "--listen", "127.0.0.1:0", "--env", "no-bend", *extra)
    address = robot.wait_event("listening")["address"]
    assert address.startswith("udp://127.0.0.1:")
    return robot, address


def _stop(robot: _Process) -> dict:
    robot.proc.send_signal(signal.SIGTERM)
    assert robot.finish() == 0
    return robot.wait_event("summary")


def test_servo_drives_fake_robot_within_limits_and_records(processes, tmp_path):
    robot, address = _fake_robot(processes)
    port = int(address.rsplit(":", 1)[1])
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:  # garbage first: counted by the robot, never applied
        raw.sendto(b"hello robot", ("127.0.0.1", port))
        raw.sendto(b"CSRV" + bytes(40), ("127.0.0.1", port))
    finally:
        raw.close()
    servo = processes(
        "servo", "--camera", "robot", "--robot", address, "--alpha", "0.9",
        "--seconds", "3", "--record", str(tmp_path / "rec"),
    )  # fmt: skip
    assert servo.finish() == 0, servo.stderr_tail()
    s = servo.wait_event("summary")
    r = _stop(robot)
    # Closed loop on the rendered frames: the marker approaches the image centre.
    assert s["setpoints_sent"] > 30
    assert s["last_distance_px"] < 0.5 * s["first_distance_px"]
    # Limits: the controller's (1 mm by default) and the robot's.
    assert s["max_abs_setpoint_mm"] <= 1.0 + 1e-12
    assert r["max_abs_applied_mm"] <= r["q_limit_mm"] + 1e-12
    # Every set-point sent over loopback arrived and was applied; nothing was rejected.
    assert r["accepted"]["SETPOINT"] == s["setpoints_sent"]
    assert s["link"]["rejected"] == {}
    assert r["rejected"] == {"short": 1, "version": 1}  # 11 bytes; version byte 0
    # The robot held before a controller spoke, and on the servo's HOLD at exit.
    assert r["holds"] == {"no_controller": 1, "hold_message": 1}
    rec = load_recording(tmp_path / "rec")
    assert len(rec) == s["frames"] and rec.meta["alpha"] == 0.9
    # Replay the recording offline with two alphas.
    with pytest.raises(SystemExit) as info:
        main(["replay", str(tmp_path / "rec"), "--alpha", "0.5", "--alpha", "0.9"])
    assert info.value.code == 0
    with (tmp_path / "rec" / "replay" / "replay.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(rec)
    assert {"theta_hat_deg_iir_alpha0.5", "theta_hat_deg_iir_alpha0.9"} <= set(rows[0])
    assert (tmp_path / "rec" / "replay" / "replay.png").stat().st_size > 1000


# A frozen robot stops its frames before its STATE is overdue, so the hold that covers
# its loss may begin as no_frame or watchdog: hold events mark transitions, not reasons
# (the summary's robot_lost count says the loss itself was seen).
_LOSS_REASONS = {"robot_lost", "no_frame", "watchdog"}


def _resumed_after_robot_lost(events: list[dict], since: int = 0) -> bool:
    """Whether the servo reported a hold for the lost robot, then a resume, among the
    events from index ``since`` on."""
    kinds = [(e["event"], e.get("reason")) for e in list(events)[since:] if e["event"] != "step"]
    holds = [
        i for i, (event, reason) in enumerate(kinds) if event == "hold" and reason in _LOSS_REASONS
    ]
    return bool(holds) and ("resume", None) in kinds[holds[0] :]


def test_heartbeat_loss_makes_both_sides_hold(processes):
    robot, address = _fake_robot(processes)
    # The servo runs until told to stop: the scenario, not a fixed duration, sets the
    # test's length, and a loaded machine cannot end the run before the scenario does.
    servo = processes("servo", "--camera", "robot", "--robot", address, "--seconds", "600")
    robot.wait_event("resume", timeout_s=20)  # the servo is commanding
    time.sleep(0.5)
    servo.proc.send_signal(signal.SIGSTOP)  # the controller freezes: no heartbeats
    hold = robot.wait_event("hold", timeout_s=5, reason="heartbeat_lost")
    time.sleep(0.7)
    servo.proc.send_signal(signal.SIGCONT)
    # A new set-point after the loss resumes the robot (margin for a loaded machine).
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        resumes = [e for e in robot.events if e["event"] == "resume" and e["t_s"] > hold["t_s"]]
        if resumes:
            break
        time.sleep(0.05)
    assert resumes, "robot did not resume after the controller came back"
    time.sleep(0.5)
    before = len(servo.events)
    robot.proc.send_signal(signal.SIGSTOP)  # the robot freezes: no STATE, no frames
    time.sleep(1.2)
    robot.proc.send_signal(signal.SIGCONT)
    # The servo said so while it happened: a hold for the lost robot, then a resume.
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not _resumed_after_robot_lost(servo.events, before):
        time.sleep(0.05)
    time.sleep(0.5)  # a few frames under control again
    servo.proc.send_signal(signal.SIGTERM)
    assert servo.finish() == 0, servo.stderr_tail()
    s = servo.wait_event("summary")
    r = _stop(robot)
    assert _resumed_after_robot_lost(servo.events, before)
    assert s["holds"].get("robot_lost", 0) >= 1
    assert s["link"]["robot_lost"] >= 1
    # STATE and FRAME packets queued while the servo was stopped arrived too late.
    assert s["link"]["rejected"].get("stale", 0) >= 1
    assert r["holds"]["heartbeat_lost"] >= 1
    assert r["rejected"].get("stale", 0) >= 1  # the servo's backlog after the robot's stop


def test_dry_run_computes_commands_but_sends_no_setpoints(processes, tmp_path):
    import cv2
    import numpy as np

    from continuum_servo.sim import SimulatedCatheter, load_environment

    sim = SimulatedCatheter(load_environment("no-bend"), seed=3)
    folder = tmp_path / "frames"
    folder.mkdir()
    frame = sim.reset(seed=3)
    # 60 frames (2 s at 30 fps): the robot's first STATE can take several frame periods
    # to arrive (with 12, all of them were sometimes "robot_lost" on the quiet machine)
    for k in range(60):
        assert cv2.imwrite(str(folder / f"{k:03d}.png"), frame)
        frame = sim.step(np.zeros(4))
    robot, address = _fake_robot(processes, "--state-only")
    servo = processes(
        "servo", "--camera", str(folder), "--robot", address, "--dry-run", "--seconds", "20"
    )
    assert servo.finish() == 0, servo.stderr_tail()
    s = servo.wait_event("summary")
    r = _stop(robot)
    steps = [e for e in servo.events if e["event"] == "step"]
    assert len(steps) == s["frames"] == 60  # the folder ends the run
    moving = [e for e in steps if e["reason"] == "moving"]
    assert moving and all(not e["sent"] for e in steps)
    assert all(np.hypot(*e["command_px"]) > 0 for e in moving)
    assert s["setpoints_sent"] == 0 and "SETPOINT" not in s["link"]["sent"]
    # The robot heard heartbeats (and the final HOLD) but no set-point: it never moved.
    assert r["accepted"].get("HEARTBEAT", 0) >= 1 and "SETPOINT" not in r["accepted"]
    assert r["holds"] == {"no_controller": 1}
    assert r["max_abs_applied_mm"] == 0.0


def test_bad_addresses_exit_2_with_one_line(processes):
    # One as a real process: the interpreter's exit status and stderr, no traceback.
    p = processes("fake-robot", "--listen", "192.168.1.20:9870", "--seconds", "1")
    assert p.proc.wait(timeout=30) == 2
    err = p.proc.stderr.read().strip()
    assert err.startswith("error: ") and "\n" not in err, err


@pytest.mark.parametrize(
    "args",
    [
        ("servo", "--camera", "robot", "--robot", "udp://10.0.0.1:9870", "--seconds", "1"),
        ("servo", "--camera", "robot", "--seconds", "1"),
        ("servo", "--camera", "robot", "--robot", "127.0.0.1:9", "--rig", "missing.toml"),
        ("fake-robot", "--encoding", "gif", "--seconds", "1"),
    ],
)
def test_bad_inputs_exit_2_with_one_line_before_any_socket_opens(monkeypatch, capsys, args):
    """The same CLI entry point in-process (a process start-up each cost ~1.5 s of CPU)."""

    def refuse(*_args, **_kwargs):
        raise AssertionError("a socket was opened")

    monkeypatch.setattr(socket, "socket", refuse)
    with pytest.raises(SystemExit) as info:
        main(list(args))
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err


def test_second_controller_exits_2_and_the_first_runs_undisturbed(processes):
    """Issue 12's repro: a second servo on the same robot used to take the link over."""
    robot, address = _fake_robot(processes)
    # The first servo runs until it is told to stop, so that however long the second
    # one takes to start on a loaded machine, the first still owns the link then.
    first = processes("servo", "--camera", "robot", "--robot", address, "--seconds", "600")
    robot.wait_event("resume", timeout_s=30)  # the first servo is commanding
    time.sleep(1.0)
    second = processes(
        "servo", "--camera", "robot", "--robot", address, "--dry-run", "--seconds", "1.5"
    )
    assert second.proc.wait(timeout=60) == 2
    err = second.proc.stderr.read().strip()
    assert err.startswith("error: --robot") and "in use by another controller" in err, err
    assert "\n" not in err
    time.sleep(1.0)  # the first servo keeps control after the refusal
    first.proc.send_signal(signal.SIGTERM)
    assert first.finish() == 0, first.stderr_tail()
    s = first.wait_event("summary")
    r = _stop(robot)
    assert s["holds"].get("robot_lost", 0) == 0 and s["link"]["robot_lost"] == 0
    assert s["last_distance_px"] < 0.5 * s["first_distance_px"]
    assert r["rejected"]["busy"] >= 1 and r["sent"]["BUSY"] >= 1
    assert r["owners"] == 1  # nobody but the first servo ever owned the link
    # The refused servo sent no HOLD on its way out: only the first one's final HOLD.
    assert r["holds"] == {"no_controller": 1, "hold_message": 1}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_robot_restart_resumes_control_without_late_frames(processes):
    port = _free_udp_port()
    first = processes("fake-robot", "--listen", f"127.0.0.1:{port}", "--env", "no-bend")
    first.wait_event("listening")
    # Until told to stop (see the heartbeat test): a loaded machine cannot end the run
    # before the new robot is up.
    servo = processes(
        "servo", "--camera", "robot", "--robot", f"udp://127.0.0.1:{port}", "--seconds", "600"
    )
    first.wait_event("resume", timeout_s=30)
    time.sleep(1.5)  # the old robot numbered ~45 frames: the new one's must not be "late"
    first.proc.kill()
    first.proc.wait(timeout=5)
    time.sleep(1.0)  # a 1 s outage
    second = processes("fake-robot", "--listen", f"127.0.0.1:{port}", "--env", "no-bend")
    second.wait_event("listening")
    resume = second.wait_event("resume", timeout_s=20)
    time.sleep(3.0)  # twice the old robot's frames: none of the new ones may be "late"
    servo.proc.send_signal(signal.SIGTERM)
    assert servo.finish() == 0, servo.stderr_tail()
    s = servo.wait_event("summary")
    _stop(second)
    # Before issue 12 every frame of the new robot was "late" until its ids passed the
    # old robot's last one (3 s of frames here): the check that tells. It is commanded
    # again on its own clock (its ticks) within 0.5 s as specified (0.10 s measured,
    # docs/hardware.md); 1 s leaves room for a machine too loaded to run both on time.
    assert s["link"]["frames_dropped"].get("late", 0) == 0
    assert s["link"]["robot_restarts"] == 1
    assert resume["t_s"] <= 1.0, resume
    assert s["holds"]["robot_lost"] >= 1


def test_authenticated_link_end_to_end_and_unkeyed_servo_rejected(processes, tmp_path):
    key = tmp_path / "robot.key"
    with pytest.raises(SystemExit) as info:
        main(["keygen", "--out", str(key)])
    assert info.value.code == 0
    robot, address = _fake_robot(processes, "--key", str(key))
    assert robot.wait_event("listening")["authenticated"] is True
    unkeyed = processes(
        "servo", "--camera", "robot", "--robot", address, "--dry-run", "--seconds", "1"
    )
    assert unkeyed.finish() == 0, unkeyed.stderr_tail()
    u = unkeyed.wait_event("summary")
    assert u["link"]["accepted"] == {} and u["link"]["rejected"] == {}  # robot never answered
    # The keyed servo's frames come over the link itself, so it runs for its 3 s whatever
    # the machine's speed (a folder of frames could end before the first STATE arrived).
    keyed = processes(
        "servo", "--camera", "robot", "--robot", address, "--key", str(key),
        "--dry-run", "--seconds", "3",
    )  # fmt: skip
    assert keyed.finish() == 0, keyed.stderr_tail()
    k = keyed.wait_event("summary")
    r = _stop(robot)
    assert k["link"]["accepted"].get("STATE", 0) >= 1 and k["link"]["rejected"] == {}
    assert k["frames"] >= 30  # keyed FRAME chunks fit a packet with their tag
    assert r["rejected"]["auth"] >= 1  # every packet of the unkeyed servo
    assert r["accepted"].get("HEARTBEAT", 0) >= 1  # the keyed one's
