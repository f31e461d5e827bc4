"""Teleoperation: virtual target, keys, scripted tour, and the measured correction benefit."""

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.geometry import signed_angle
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.hardware.servo import run_servo
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.kinematics import TendonSection
from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.teleop import (
    OperatorTarget,
    ScriptedOperator,
    measure_teleop,
    parse_keys,
    virtual_target,
)
from continuum_servo.vision.motion import invalid_motion


class _StillMotion:
    """A valid zero image motion (nothing moved yet)."""

    flow = np.zeros(2)
    valid = True
    quality = 1.0


def test_virtual_target_makes_the_proportional_step_the_push():
    camera = PinholeCamera()
    config = ControllerConfig()
    ctrl = ServoController(
        config,
        ModelJacobian(TendonSection(), camera, 15.0, at_target=False),
        make_estimator("none"),
        camera.centre_px,
    )
    push = np.array([2.0, -1.5])
    out = ctrl.step(
        virtual_target(push, camera.centre_px, config.gain_per_frame), _StillMotion(), np.zeros(4)
    )
    np.testing.assert_allclose(out.u_px, push, atol=1e-12)
    # With no correction and a regular J, the command sent is (nearly) the push itself.
    assert abs(signed_angle(push, out.command_px)) < math.radians(1.0)
    assert ctrl.step(None, invalid_motion("x"), np.zeros(4)).held


def test_parse_keys():
    assert parse_keys(b"\x1b[A\x1b[Dx \x1b[Cq") == ["up", "left", "stop", "right", "quit"]
    assert parse_keys(b"\x03") == ["quit"]


def test_scripted_tour_returns_to_the_start():
    op = ScriptedOperator()
    total = sum(op.push(k) for k in range(op.frames_per_leg * len(op.directions_deg)))
    np.testing.assert_allclose(total, 0.0, atol=1e-9)
    np.testing.assert_allclose(op.push(0), [3.0, 0.0])
    np.testing.assert_allclose(op.push(op.frames_per_leg), [0.0, 3.0], atol=1e-12)


def test_run_servo_with_an_operator_commands_the_push_direction():
    sim = SimulatedCatheter(load_environment("no-bend"), seed=1)
    frames = [sim.reset(seed=1)] + [sim.step(np.zeros(4)) for _ in range(5)]
    it = iter(enumerate(frames))

    def next_frame(timeout_s):
        k, f = next(it)
        return k / 30.0, f

    push = np.array([0.0, 3.0])
    steps = []
    summary = run_servo(
        RigConfig(),
        make_estimator("none"),
        next_frame,
        None,
        dry_run=True,
        target=OperatorTarget(lambda: push, RigConfig().controller.gain_per_frame),
        jacobian_at_target=False,
        on_step=steps.append,
    )
    moving = [s for s in steps if s.reason == "moving"]
    assert summary.frames == 6 and len(moving) == 5  # the first frame has no motion
    for s in moving:
        np.testing.assert_allclose(s.output.u_px, push, atol=1e-12)
        assert abs(signed_angle(push, s.output.command_px)) < math.radians(1.0)


def test_correction_makes_the_view_move_where_the_operator_pushes(tmp_path):
    # The no-bend preset without the motors' hunting: its zero-mean jitter of the view
    # (docs/simulator.md) spreads the per-frame angles, which moves their median a few
    # degrees off the roll; this test is about the rotation.
    path = tmp_path / "no-bend-steady.toml"
    path.write_text("[robot]\nhunting_mm = 0.0\n")
    env = load_environment(str(path))
    assert env.bends == load_environment("no-bend").bends
    roll_deg = math.degrees(env.effects.roll_rad)
    assert abs(roll_deg) > 30  # the preset rotates the actuation: there is something to fix
    without = measure_teleop(str(path), make_estimator("none"), label="none", seconds=6.0)
    with_corr = measure_teleop(
        str(path), make_estimator("iir", alpha=0.9), label="iir", seconds=6.0
    )
    a0 = np.degrees(np.abs(without.angle_rad))
    a1 = np.degrees(np.abs(with_corr.angle_rad))
    # Without correction the view moves rotated by the path's roll (plus friction effects).
    assert np.median(a0) == pytest.approx(abs(roll_deg), abs=5.0)
    # With it, the typical error is a fraction of that.
    assert np.median(a1) < 0.35 * np.median(a0)
    assert abs(math.degrees(with_corr.theta_hat_rad) + roll_deg) < 15.0


def test_teleop_measure_cli_prints_the_table(capsys):
    from continuum_servo.cli import main

    with pytest.raises(SystemExit) as info:
        main(["teleop", "--measure", "--env", "no-bend", "--seconds", "5"])
    assert info.value.code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| env | estimator | median_abs_deg")
    assert [ln.split("|")[2].strip() for ln in lines[2:]] == ["none", "iir alpha=0.95"]
