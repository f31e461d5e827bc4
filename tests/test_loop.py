"""The one per-frame pipeline (``continuum_servo.loop.ServoLoop``) and its API traps.

Frames are simulator frames (a marker on a textured fixture), so the marker, the flow
and the holds are the loop's real ones.
"""

import dataclasses
import math

import numpy as np
import pytest

from continuum_servo.adaptation import ESTIMATOR_NAMES, make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.geometry import rotate
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.logs import FrameTruth, step_row, trial_csv_columns
from continuum_servo.loop import LoopConfig, MarkerTarget, ServoLoop, TargetFix
from continuum_servo.sim import SimulatedCatheter, load_environment


@pytest.fixture(scope="module")
def env():
    return load_environment("no-bend")


def _loop(env, estimator="iir"):
    camera = env.pinhole_camera
    controller = ServoController(
        ControllerConfig(dt_s=1.0 / env.camera.fps),
        ModelJacobian(env.section, camera, env.fixture_distance_mm),
        make_estimator(estimator),
        camera=camera,
    )
    return ServoLoop(controller, MarkerTarget(env.scene.marker), LoopConfig())


def test_loop_holds_without_frame_and_tracks_through_a_caller_hold(env):
    sim = SimulatedCatheter(env, seed=1)
    loop = _loop(env)
    q = np.zeros(env.section.n_tendons)
    first = loop.step(sim.t_s, (sim.t_s, sim.reset(seed=1)), q)
    # The first frame has no motion yet: held, but the marker is found.
    assert first.held and first.reason == "invalid_motion"
    assert first.target.px is not None and first.target.confidence == 1.0
    assert np.linalg.norm(first.target.px - sim.marker_px()) < 1.0
    nothing = loop.step(sim.t_s + 1 / 30, None, q)
    assert nothing.held and nothing.reason == "no_frame"
    assert nothing.target == TargetFix.lost() and not nothing.motion.valid
    frame = sim.step(q)
    lost = loop.step(sim.t_s, (sim.t_s, frame), q, hold="robot_lost")
    assert lost.held and lost.reason == "robot_lost" and lost.target.px is None
    assert lost.motion.valid  # the frame was tracked, so the next flow is fresh
    frame = sim.step(q)
    moving = loop.step(sim.t_s, (sim.t_s, frame), q)
    assert moving.reason == "moving" and not moving.held
    # The step taken is the saturated proportional step toward the centre, rotated by 0.
    u = moving.output.u_px
    assert np.linalg.norm(u) == pytest.approx(min(4.0, 0.05 * moving.distance_px))
    assert [s.k for s in (first, nothing, lost, moving)] == [0, 1, 2, 3]
    assert set(loop.stage_s) == {"safety", "detect", "track", "control"}
    kept = moving.without_frame()  # what a trial keeps: every field but the frame
    assert kept == dataclasses.replace(moving, frame=None) and moving.frame is frame


def test_step_row_has_exactly_the_log_columns(env):
    sim = SimulatedCatheter(env, seed=0)
    loop = _loop(env)
    q = np.zeros(env.section.n_tendons)
    step = loop.step(0.0, (0.0, sim.reset(seed=0)), q)
    truth = FrameTruth(0.25, sim.marker_px(), sim.q_motor_mm, "drop")
    row = step_row(step, truth)
    expected = trial_csv_columns(4, ("held", "reason", "flow_valid", "flow_quality", "faults"))
    assert set(expected) <= set(row)
    assert row["true_roll_deg"] == pytest.approx(math.degrees(0.25))
    assert row["distance_px"] == pytest.approx(step.distance_px)
    assert row["faults"] == "drop" and row["reason"] == "invalid_motion"
    assert step_row(step)["true_roll_deg"] is None  # the rig has no ground truth


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_estimator_update_is_keyword_only_and_correct_rotates(name):
    est = make_estimator(name)
    with pytest.raises(TypeError):
        est.update([4.0, 0.0], [0.0, 2.0])  # type: ignore[misc]
    assert est.update(command_px=[4.0, 0.0], flow_px=rotate([4.0, 0.0], -0.5))
    u = np.array([3.0, -1.0])
    np.testing.assert_allclose(est.correct(u), rotate(u, est.theta_hat_rad))


def test_controller_needs_an_explicit_centre():
    jac = ModelJacobian(load_environment("no-bend").section, PinholeCamera())
    with pytest.raises(ValueError, match="centre_px or camera"):
        ServoController(ControllerConfig(), jac, make_estimator("none"))
    cam = PinholeCamera(200, 100)
    ctrl = ServoController(ControllerConfig(), jac, make_estimator("none"), camera=cam)
    np.testing.assert_array_equal(ctrl.centre_px, [99.5, 49.5])


def test_the_gate_hands_the_trackers_contrast_on():
    """An accepted grey frame's Admission carries the contrast that the tracker's texture
    check computes itself (the same rows, the same number); a colour frame's does not."""
    from continuum_servo.safety import SafetyMonitor
    from continuum_servo.vision import FeatureTracker, texture_stats

    env = load_environment("one-bend")
    sim = SimulatedCatheter(env, seed=4)
    monitor = SafetyMonitor()
    grey = [sim.reset(seed=4)] + [sim.step(np.full(4, 0.01 * k)) for k in range(1, 4)]
    handed, own = FeatureTracker(), FeatureTracker()
    for k, frame in enumerate(grey):
        verdict = monitor.admit(k / 30.0, (k / 30.0, frame))
        assert verdict.accepted and verdict.contrast == texture_stats(frame)[0]
        a, b = handed.update(frame, contrast=verdict.contrast), own.update(frame)
        assert a.valid == b.valid and np.array_equal(a.flow, b.flow)
    colour = np.repeat(grey[-1][..., None], 3, axis=2)
    assert SafetyMonitor().admit(0.0, (0.0, colour)).contrast is None


def test_the_tracker_keeps_the_gates_copy_and_tracks_the_same():
    """The gate's kept copy of an accepted frame (the same pixels) goes to the tracker,
    which keeps it without a copy of its own: the same motions as a tracker that copies
    every frame, while the caller writes over its array after each call. A window of 1
    (the copy is overwritten by the next frame's) hands none."""
    from continuum_servo.safety import SafetyConfig, SafetyMonitor
    from continuum_servo.vision import FeatureTracker

    env = load_environment("one-bend")
    sim = SimulatedCatheter(env, seed=6)
    frames = [sim.reset(seed=6)] + [sim.step(np.full(4, 0.02 * k)) for k in range(1, 12)]
    monitor = SafetyMonitor()
    keeps, copies = FeatureTracker(), FeatureTracker()
    scratch = np.empty_like(frames[0])  # the caller's one array, rewritten every frame
    for k, frame in enumerate(frames):
        np.copyto(scratch, frame)
        verdict = monitor.admit(k / 30.0, (k / 30.0, scratch))
        kept = verdict.kept_frame
        assert kept is not None and kept is not scratch and np.array_equal(kept, frame)
        a = keeps.update(kept, contrast=verdict.contrast, owned=True)
        b = copies.update(scratch)
        assert a.valid == b.valid and np.array_equal(a.flow, b.flow) and a.quality == b.quality
        assert keeps._prev is kept  # no copy
        scratch.fill(0)  # the caller reuses its array: the copying tracker is unaffected
    assert a.valid
    one = SafetyMonitor(SafetyConfig(duplicate_window=1))
    assert one.admit(0.0, (0.0, frames[0])).kept_frame is None
