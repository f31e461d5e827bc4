"""The rig's servo loop (``run_servo``) at the edges: no frames, a gap and the tracker's
restart, a robot that holds or is stopped, hold/resume events, and frame getters that
never block the loop."""

import threading
import time

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.hardware.frames import source_frames
from continuum_servo.hardware.link import Channel, NetworkRobotLink
from continuum_servo.hardware.protocol import Setpoint, State, StateFlags
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.hardware.servo import run_servo
from continuum_servo.hardware.transport import Endpoint, UdpTransport
from continuum_servo.sim import SimulatedCatheter, load_environment

FPS = 30.0


def _sim_frames(n: int, seed: int = 1) -> list[np.ndarray]:
    sim = SimulatedCatheter(load_environment("no-bend"), seed=seed)
    frames = [sim.reset(seed=seed)]
    frames += [sim.step(np.full(4, 0.01 * k)) for k in range(1, n)]  # the view drifts
    return frames


def test_no_frame_holds_then_the_tracker_restarts_after_a_gap():
    """Frames 0-9, nothing for longer than the watchdog's timeout, frames 10-19."""
    rig = RigConfig()
    frames = _sim_frames(20)
    gap_calls = 3  # each None is one watchdog timeout without a frame
    script = [(k / FPS, f) for k, f in enumerate(frames[:10])] + [None] * gap_calls
    script += [((k + 30) / FPS, f) for k, f in enumerate(frames[10:], start=10)]
    it = iter(script)
    gap_started = []

    def next_frame(timeout_s: float):
        item = next(it)
        if item is None:
            gap_started.append(time.monotonic())
            time.sleep(timeout_s)  # what a real getter does when nothing comes
        return item

    steps, events = [], []
    summary = run_servo(
        rig, make_estimator("iir", alpha=0.9), next_frame, None, dry_run=True,
        on_step=steps.append, on_event=events.append,
    )  # fmt: skip
    reasons = [s.reason for s in steps]
    assert len(steps) == 23 and summary.frames == 20
    gap = reasons[10:13]
    assert set(gap) <= {"no_frame", "watchdog"} and "watchdog" in gap
    assert all(not s.sent and s.step.frame is None for s in steps[10:13])
    # First frame after the gap: the gate lets it in as a restart, the tracker starts
    # afresh (no flow over the gap), so it holds; tracking then continues.
    after = steps[13]
    assert after.step.admission.accepted and after.step.admission.resumed
    assert not after.motion.valid and after.output.held
    assert steps[14].motion.valid
    # The events: hold at the gap, resume once moving again, in order.
    kinds = [(e["event"], e.get("reason")) for e in events]
    i = kinds.index(("hold", reasons[10]))
    assert ("resume", None) in kinds[i + 1 :]
    assert all(e["t_s"] >= events[0]["t_s"] for e in events)


def _wait(fn, seconds: float = 5.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if out := fn():
            return out
    raise AssertionError("timed out on 127.0.0.1")


@pytest.mark.parametrize("flags", [StateFlags.HOLDING, StateFlags.HOLDING | StateFlags.ESTOP])
def test_servo_continues_from_where_a_holding_or_stopped_robot_holds(flags):
    """A robot end on 127.0.0.1 that reports HOLDING (or ESTOP) at q_hold every tick."""
    server = UdpTransport(("127.0.0.1", 0))
    host, port = server.local_address
    robot = Channel(server)
    link = NetworkRobotLink(Channel(UdpTransport.client(Endpoint("udp", host=host, port=port))))
    rig = RigConfig()
    q_hold = np.array([0.3, -0.3, 0.1, -0.1])  # far from 0 compared to one rate-limited step
    step_mm = rig.controller.rate_limit_mm_s * rig.controller.dt_s
    frames = iter(enumerate(_sim_frames(8)))
    received = []

    def next_frame(timeout_s: float):
        # The robot's tick: take what the servo sent, report holding at q_hold.
        received.extend(p for p, _ in robot.receive(0.0))
        robot.send(State(q_hold, q_hold, flags))
        _wait(lambda: link.poll(0.02) * 0 or link.state is not None)
        k, frame = next(frames)
        return k / FPS, frame

    try:
        link.heartbeat()
        _, source = _wait(lambda: robot.receive(0.02))[0]
        server.accept_peer(source)
        steps = []
        run_servo(rig, make_estimator("iir", alpha=0.9), next_frame, link, on_step=steps.append)
        _wait(lambda: received.extend(p for p, _ in robot.receive(0.05)) or True)
    finally:
        link.channel.close()
        robot.close()
    assert link.state.flags == flags
    sent = [s for s in steps if s.sent]
    assert sent, [s.reason for s in steps]
    for s in sent:  # every set-point is one rate-limited step away from the held position
        assert np.max(np.abs(s.step.q_setpoint_mm - q_hold)) <= step_mm + 1e-12
    assert abs(sent[0].step.q_setpoint_mm[0]) >= 0.3 - step_mm - 1e-12  # not from zero
    got = [p.body.q_mm for p in received if isinstance(p.body, Setpoint)]
    assert len(got) == len(sent)
    np.testing.assert_array_equal(got[0], sent[0].step.q_setpoint_mm)


def test_source_frames_waits_at_most_its_timeout_and_ends_with_the_source():
    release = threading.Event()
    frame = np.zeros((4, 4), np.uint8)

    def stalling():
        yield 0.0, frame
        release.wait(10.0)  # a camera that stops delivering
        yield 1.0, frame

    get = source_frames(stalling(), lambda: None)
    assert get(1.0)[0] == 0.0
    started = time.monotonic()
    assert get(0.05) is None  # the loop holds instead of blocking
    assert time.monotonic() - started < 5.0
    release.set()
    assert get(5.0)[0] == 1.0
    with pytest.raises(StopIteration):
        get(5.0)
    with pytest.raises(StopIteration):
        get(5.0)


def test_source_frames_raises_the_sources_error_in_the_caller():
    def broken():
        yield 0.0, np.zeros((4, 4), np.uint8)
        raise ValueError("frame 1 unreadable")

    get = source_frames(broken(), lambda: None)
    assert get(5.0) is not None
    with pytest.raises(ValueError, match="unreadable"):
        get(5.0)
