"""Patch targets on the rig path: ``servo --target`` and teleop's centre key."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.cli import main
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.loop import ServoLoop
from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.teleop import KeyboardOperator, OperatorTarget, parse_keys
from continuum_servo.vision.patch import PatchTracker, pick_patch

CENTRE = np.array([199.5, 189.5])


def _markerless_sim(seed: int) -> SimulatedCatheter:
    env = load_environment("no-bend")
    env = env.model_copy(update={"scene": env.scene.model_copy(update={"marker": "none"})})
    return SimulatedCatheter(env, seed=seed)


@pytest.fixture(scope="module")
def patch_clip(tmp_path_factory):
    """16 markerless frames of a moving view as a folder, and the true patch per frame."""
    sim = _markerless_sim(5)
    folder = tmp_path_factory.mktemp("patch_frames")
    frame = sim.reset(seed=5)
    centre = pick_patch(frame, np.random.default_rng(0))  # what make_target's auto picks
    sim.set_target_point(centre, 48)
    truth = []
    for k in range(16):
        assert cv2.imwrite(str(folder / f"{k:03d}.png"), frame)
        truth.append(sim.target_px())
        frame = sim.step(np.array([0.03, 0.0, -0.03, 0.01]) * k)
    return folder, np.array(truth)


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return info.value.code, out, err


def test_servo_tracks_a_patch_target_on_real_frames(patch_clip, capsys):
    folder, truth = patch_clip
    argv = ["servo", "--camera", folder, "--dry-run", "--target", "patch:auto"]
    code, out, _ = _cli(argv, capsys)
    assert code == 0
    steps = [e for e in map(json.loads, out.splitlines()) if e["event"] == "step"]
    assert len(steps) == 16
    got = np.array([s["target_px"] for s in steps], dtype=float)
    assert np.linalg.norm(truth[-1] - truth[0]) > 10.0  # the view moved
    np.testing.assert_allclose(got, truth, atol=1.0)  # up to 7 px/frame, open loop


@pytest.mark.parametrize(
    ("target", "needle"), [("patch:3,3", "not inside"), ("patch:", "expected 'marker'")]
)
def test_servo_bad_target_exits_2_with_one_line(patch_clip, capsys, target, needle):
    folder, _ = patch_clip
    code, _, err = _cli(["servo", "--camera", folder, "--dry-run", "--target", target], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --target: ") and needle in lines[0]


def test_parse_keys_centre():
    assert parse_keys(b"\x1b[Cc \x1b[A") == ["right", "centre", "stop", "up"]


def test_centre_key_holds_the_feature_at_the_centre():
    """Push the view for 1 s, press c, let go: the servo keeps that feature centred."""
    sim = _markerless_sim(4)  # textured where the push leaves the centre
    env = sim.env
    config = ControllerConfig(
        q_limit_mm=env.robot.q_limit_mm, rate_limit_mm_s=env.robot.rate_limit_mm_s
    )
    camera = env.pinhole_camera
    jac = ModelJacobian(env.section, camera, env.fixture_distance_mm, at_target=False)
    k = [0]
    pressed = [False]

    def push():
        return np.array([2.0, 1.0]) if k[0] < 30 else None

    def centre():
        if k[0] == 30 and not pressed[0]:
            pressed[0] = True
            return True
        return False

    errors: list[str] = []
    target = OperatorTarget(push, config.gain_per_frame, centre=centre, on_error=errors.append)
    loop = ServoLoop(ServoController(config, jac, make_estimator("none"), camera=camera), target)
    q = np.zeros(4)
    frame = sim.reset(seed=4)
    seen = []
    for k[0] in range(90):
        step = loop.step(sim.t_s, (sim.t_s, frame), q)
        q = step.q_setpoint_mm
        if k[0] == 30:
            assert not errors
            np.testing.assert_allclose(step.target_px, CENTRE)  # taken at the image centre
            sim.set_target_point(CENTRE, 48)  # the truth: the fixture point under it
        if k[0] >= 30:
            seen.append(sim.target_px())
        frame = sim.step(q)
    assert np.linalg.norm(q) > 0.05  # the push moved the tip away from rest
    drift = np.linalg.norm(np.array(seen) - CENTRE, axis=1)
    assert drift.max() < 3.0  # held there through the preset's noise, flicker and hunting


def test_centre_key_on_a_featureless_centre_reports_and_keeps_control():
    sim = _markerless_sim(0)  # this scene's centre is paper grain only
    errors = []
    target = OperatorTarget(lambda: None, 0.05, centre=lambda: True, on_error=errors.append)
    fix = target.locate(sim.reset(seed=0), 0.0)
    assert fix.px is None and target.hold is None
    assert len(errors) == 1 and errors[0].startswith("target: ") and "featureless" in errors[0]


def test_centre_key_on_a_terminal_takes_the_centre_patch(patch_clip, monkeypatch):
    folder, _ = patch_clip
    frame = cv2.imread(str(folder / "000.png"), cv2.IMREAD_GRAYSCALE)
    primary, secondary = os.openpty()
    try:
        with os.fdopen(secondary, "rb", buffering=0, closefd=False) as tty_in:
            monkeypatch.setattr(sys, "stdin", tty_in)
            operator = KeyboardOperator()
            target = OperatorTarget(operator.poll, 0.05, centre=operator.take_centre)
            with operator.terminal():
                os.write(primary, b"\x1b[C")
                assert target.locate(frame, 0.0).px[0] < CENTRE[0]  # pushing right
                os.write(primary, b"c")
                fix = target.locate(frame, 0.0)
                np.testing.assert_allclose(fix.px, CENTRE)
                assert isinstance(target.hold, PatchTracker)
                os.write(primary, b"\x1b[A")  # an arrow releases the patch
                assert target.locate(frame, 0.0).px[1] > CENTRE[1] and target.hold is None
    finally:
        os.close(secondary)
        os.close(primary)


def test_teleop_holds_its_target_option_on_a_terminal(patch_clip):
    folder, truth = patch_clip
    primary, secondary = os.openpty()  # teleop reads its keys from a terminal
    try:
        argv = ["teleop", "--camera", folder, "--dry-run", "--target", "patch:auto"]
        proc = subprocess.run(
            [sys.executable, "-m", "continuum_servo.cli", *map(str, argv)],
            stdin=secondary,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        os.close(secondary)
        os.close(primary)
    assert proc.returncode == 0, proc.stderr
    steps = [e for e in map(json.loads, proc.stdout.splitlines()) if e["event"] == "step"]
    got = np.array([s["target_px"] for s in steps], dtype=float)
    np.testing.assert_allclose(got, truth, atol=1.0)  # no key pressed: the patch is held


def test_teleop_bad_target_exits_2_before_the_terminal(patch_clip, capsys):
    folder, _ = patch_clip
    code, _, err = _cli(["teleop", "--camera", folder, "--dry-run", "--target", "patch:1"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --target: expected")
