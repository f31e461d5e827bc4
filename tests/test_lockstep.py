"""One loop, two paths: a simulated trial and the rig path against a fake-robot process.

The same configuration runs through :func:`run_trial` and through the hardware path
(``run_servo`` over the UDP loopback against ``continuum-servo fake-robot --lockstep``,
a separate process that advances its simulator one frame per set-point and stamps
frames with simulated time). Both drive the same :class:`ServoLoop`, so every frame's
set-points and ``theta_hat`` agree exactly.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.hardware.frames import link_frames
from continuum_servo.hardware.link import Channel, NetworkRobotLink
from continuum_servo.hardware.rig import rig_from_environment
from continuum_servo.hardware.servo import run_servo
from continuum_servo.hardware.transport import open_transport, parse_endpoint


@pytest.fixture
def lockstep_robot():
    started = []

    def start(env: str, seed: int) -> str:
        args = ["fake-robot", "--lockstep", "--listen", "127.0.0.1:0", "--env", env]
        proc = subprocess.Popen(
            [sys.executable, "-m", "continuum_servo.cli", *args, "--seed", str(seed)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        started.append(proc)
        event = json.loads(proc.stdout.readline())
        assert event["event"] == "listening" and event["address"].startswith("udp://127.0.0.1:")
        return event["address"]

    yield start
    for proc in started:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def test_trial_and_rig_paths_agree_frame_by_frame(lockstep_robot):
    config = TrialConfig(env="one-bend", estimator="iir", alpha=0.9, seconds=2.0, seed=3)
    record = run_trial(config)
    env = config.environment()
    rig = rig_from_environment(env, loop=config.loop)
    address = lockstep_robot("one-bend", 3)
    link = NetworkRobotLink(Channel(open_transport(parse_endpoint(address), server=False)))
    steps = []
    try:
        summary = run_servo(
            rig,
            config.make_estimator(),
            link_frames(link),
            link,
            lockstep=True,
            seconds=60.0,  # a bound only: it stops after the trial's frame count
            on_step=steps.append,
            stop=lambda: len(steps) >= record.n_frames,
        )
    finally:
        link.close()
    assert len(steps) == record.n_frames == 60
    assert summary.setpoints_sent == 60  # lockstep: every period, held ones too
    assert [s.reason for s in steps] == list(record.reason)
    assert sum(r == "moving" for r in record.reason) > 50  # it did servo
    np.testing.assert_array_equal([s.t_s for s in steps], record.t_s)
    np.testing.assert_array_equal([s.output.q_setpoint_mm for s in steps], record.q_setpoint_mm)
    np.testing.assert_array_equal([s.output.theta_hat_rad for s in steps], record.theta_hat_rad)
    assert abs(record.theta_hat_rad[-1]) > 0.05  # the estimate moved, so this compares something
