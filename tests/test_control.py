"""The visual-servo step: order of operations, limits, holds, and a vector-level loop.

The loop tests here use a linear plant ``v = s R(psi) c`` (no camera) to check the
controller's algebra; the closed loop on rendered frames is tests/test_closed_loop.py.
"""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import (
    ControllerConfig,
    ServoController,
    damped_pseudo_inverse,
    saturate,
)
from continuum_servo.geometry import rotate, signed_angle
from continuum_servo.jacobians import BroydenJacobian, ModelJacobian
from continuum_servo.kinematics import TendonSection, image_jacobian

DEG = math.pi / 180.0
SECTION = TendonSection()
CAMERA = PinholeCamera()
CENTRE = CAMERA.centre_px


@dataclass(frozen=True)
class Motion:
    flow: np.ndarray
    valid: bool = True
    quality: float = 1.0


def _controller(estimator="iir", config=None, jacobian=None, **params):
    est = make_estimator(estimator, **params)
    jac = jacobian or ModelJacobian(SECTION, CAMERA)
    return ServoController(config or ControllerConfig(), jac, est, CENTRE)


def test_damped_pseudo_inverse_closed_forms():
    rng = np.random.default_rng(0)
    for _ in range(20):
        j = rng.normal(size=(2, 4)) * 100.0
        lam = rng.uniform(0.0, 50.0)
        expected = j.T @ np.linalg.inv(j @ j.T + lam**2 * np.eye(2))
        np.testing.assert_allclose(damped_pseudo_inverse(j, lam), expected, rtol=1e-10)
        np.testing.assert_allclose(damped_pseudo_inverse(j, 0.0), np.linalg.pinv(j), rtol=1e-10)
    rank1 = np.outer([1.0, 2.0], [1.0, 0.0, -1.0, 0.0])
    np.testing.assert_allclose(damped_pseudo_inverse(rank1, 0.0), np.linalg.pinv(rank1))
    assert np.all(damped_pseudo_inverse(np.zeros((2, 4)), 0.0) == 0.0)


def test_saturate_keeps_direction():
    np.testing.assert_allclose(saturate([30.0, 40.0], 5.0), [3.0, 4.0])
    np.testing.assert_allclose(saturate([3.0, 4.0], 5.0), [3.0, 4.0])


def test_first_frame_with_invalid_motion_holds():
    ctrl = _controller()
    q = np.array([0.1, 0.0, -0.1, 0.0])
    out = ctrl.step([300.0, 100.0], Motion(np.zeros(2), valid=False), q)
    assert out.held and out.reason == "invalid_motion"
    np.testing.assert_array_equal(out.q_setpoint_mm, q)
    np.testing.assert_array_equal(out.dq_mm, np.zeros(4))
    np.testing.assert_allclose(out.error_px, CENTRE - [300.0, 100.0])


def test_step_closed_form_without_limits():
    # lambda = 0 and loose limits: c = J J^+ R(theta) u = R(theta) u exactly.
    cfg = ControllerConfig(damping_px_per_mm=0.0, rate_limit_mm_s=1e3, gain_per_frame=0.1)
    ctrl = _controller(config=cfg, theta0_rad=0.4)
    target = CENTRE + np.array([30.0, -20.0])
    q = np.array([0.2, 0.1, -0.2, -0.1])
    out = ctrl.step(target, Motion(np.zeros(2)), q)
    u = 0.1 * (CENTRE - target)
    np.testing.assert_allclose(out.u_px, u)
    np.testing.assert_allclose(out.command_px, rotate(u, 0.4), atol=1e-10)
    jac = image_jacobian(q, SECTION, CAMERA, pixel=target)
    np.testing.assert_allclose(out.dq_mm, np.linalg.pinv(jac) @ rotate(u, 0.4), atol=1e-12)
    np.testing.assert_allclose(out.q_setpoint_mm, q + out.dq_mm)
    assert not out.held and out.reason == "moving"
    assert out.theta_hat_rad == pytest.approx(0.4)


def test_estimator_sees_the_previous_command_and_the_new_flow():
    alpha, psi = 0.9, 1.1
    ctrl = _controller(alpha=alpha)
    target = CENTRE + np.array([-60.0, 25.0])
    q = np.zeros(4)
    out0 = ctrl.step(target, Motion(np.zeros(2)), q)  # nothing sent before: no update
    assert out0.theta_meas_rad is None and out0.theta_hat_rad == 0.0
    flow = 0.8 * rotate(out0.command_px, psi)  # what the plant made of command 0
    out1 = ctrl.step(target + flow, Motion(flow), out0.q_setpoint_mm)
    assert out1.theta_meas_rad == pytest.approx(-psi, abs=1e-12)
    assert out1.theta_hat_rad == pytest.approx((1.0 - alpha) * -psi, abs=1e-12)
    # This frame's command already uses the updated correction.
    assert signed_angle(out1.u_px, out1.command_px) == pytest.approx(out1.theta_hat_rad, abs=1e-3)


def test_saturation_and_rate_limit_keep_the_direction():
    cfg = ControllerConfig(gain_per_frame=1.0, max_step_px=8.0, rate_limit_mm_s=0.3)
    ctrl = _controller(config=cfg)
    target = CENTRE + np.array([150.0, 90.0])
    q = np.zeros(4)
    out = ctrl.step(target, Motion(np.zeros(2)), q)
    assert np.linalg.norm(out.u_px) == pytest.approx(8.0)
    assert np.max(np.abs(out.dq_mm)) == pytest.approx(0.3 * cfg.dt_s)
    unlimited = (
        damped_pseudo_inverse(
            image_jacobian(q, SECTION, CAMERA, pixel=target), cfg.damping_px_per_mm
        )
        @ out.u_px
    )
    cos = out.dq_mm @ unlimited / (np.linalg.norm(out.dq_mm) * np.linalg.norm(unlimited))
    assert cos == pytest.approx(1.0, abs=1e-12)
    jac = image_jacobian(q, SECTION, CAMERA, pixel=target)
    np.testing.assert_allclose(out.command_px, jac @ out.dq_mm, atol=1e-12)


def test_position_limit_clips_and_command_is_what_was_sent():
    cfg = ControllerConfig(q_limit_mm=0.5, rate_limit_mm_s=30.0)
    ctrl = _controller(config=cfg)
    q = np.array([0.49, 0.0, -0.49, 0.0])
    target = CENTRE + np.array([120.0, 60.0])  # asks to pull tendon 0 further
    out = ctrl.step(target, Motion(np.zeros(2)), q)
    assert np.all(np.abs(out.q_setpoint_mm) <= 0.5 + 1e-15)
    np.testing.assert_allclose(out.dq_mm, out.q_setpoint_mm - q)
    jac = image_jacobian(q, SECTION, CAMERA, pixel=target)
    np.testing.assert_allclose(out.command_px, jac @ out.dq_mm, atol=1e-12)


@pytest.mark.parametrize(
    ("target", "motion", "reason"),
    [
        (None, Motion(np.array([3.0, 1.0])), "no_target"),
        ([250.0, 150.0], None, "no_motion"),
        ([250.0, 150.0], Motion(np.array([3.0, 1.0]), valid=False), "invalid_motion"),
        ([250.0, 150.0], Motion(np.array([np.nan, 1.0])), "non_finite"),
        ([np.inf, 150.0], Motion(np.array([3.0, 1.0])), "non_finite"),
        ([250.0, 150.0], Motion(np.array([3.0, 1.0]), quality=float("nan")), "non_finite"),
    ],
)
def test_hold_sends_nothing_and_learns_nothing(target, motion, reason):
    ctrl = _controller(alpha=0.5)
    q0 = np.zeros(4)
    first = ctrl.step([300.0, 120.0], Motion(np.zeros(2)), q0)
    assert not first.held
    out = ctrl.step(target, motion, first.q_setpoint_mm)
    assert out.held and out.reason == reason
    np.testing.assert_array_equal(out.q_setpoint_mm, first.q_setpoint_mm)
    np.testing.assert_array_equal(out.dq_mm, np.zeros(4))
    np.testing.assert_array_equal(out.command_px, np.zeros(2))
    assert ctrl.estimator.theta_hat_rad == 0.0 and ctrl.estimator.last_measurement_rad is None
    # After a hold nothing was sent, so the next flow is not read against a stale command.
    after = ctrl.step([300.0, 120.0], Motion(rotate(first.command_px, 1.0)), out.q_setpoint_mm)
    assert after.theta_meas_rad is None and not after.held


def test_non_finite_set_point_is_an_error():
    with pytest.raises(ValueError, match="q_setpoint_now_mm"):
        _controller().step([300.0, 120.0], Motion(np.zeros(2)), [0.0, np.nan, 0.0, 0.0])


def test_fuzzed_inputs_never_leak_nan():
    rng = np.random.default_rng(4)
    ctrl = _controller("kalman", adaptive_variance=True)
    q = np.zeros(4)
    specials = [np.nan, np.inf, -np.inf, 1e12]
    for _ in range(300):
        target = CENTRE + rng.normal(size=2) * 100.0
        flow = rng.normal(size=2) * 5.0
        if rng.random() < 0.2:
            flow[rng.integers(2)] = specials[rng.integers(len(specials))]
        if rng.random() < 0.1:
            target[rng.integers(2)] = specials[rng.integers(len(specials))]
        t = None if rng.random() < 0.1 else target
        out = ctrl.step(t, Motion(flow, bool(rng.random() < 0.9), float(rng.random())), q)
        for arr in (out.q_setpoint_mm, out.dq_mm, out.command_px, out.u_px, out.error_px):
            assert np.all(np.isfinite(arr))
        assert math.isfinite(out.theta_hat_rad)
        assert np.all(np.abs(out.q_setpoint_mm) <= ctrl.config.q_limit_mm)
        q = out.q_setpoint_mm


def _vector_loop(ctrl, psi_rad, frames=400, start=(330.0, 80.0)):
    """Plant ``J_* = 0.8 R(psi) J``: the target moves by ``J_* dq`` per frame."""
    target = np.array(start)
    q = np.zeros(4)
    motion = Motion(np.zeros(2), valid=False)
    dist = []
    for _ in range(frames):
        out = ctrl.step(target, motion, q)
        j_model = image_jacobian(q, SECTION, CAMERA, pixel=target)
        q = out.q_setpoint_mm
        flow = 0.8 * rotate(j_model @ out.dq_mm, psi_rad)
        target = target + flow
        motion = Motion(flow)
        dist.append(float(np.linalg.norm(target - CENTRE)))
    return np.array(dist)


@pytest.mark.parametrize("psi_deg", [-170.0, -120.0, -60.0, 60.0, 120.0, 170.0])
def test_vector_loop_iir_converges_for_any_roll(psi_deg):
    ctrl = _controller(alpha=0.9)
    dist = _vector_loop(ctrl, psi_deg * DEG)
    assert dist[-1] < 0.5
    assert abs(ctrl.estimator.theta_hat_rad + psi_deg * DEG) < 1.0 * DEG


@pytest.mark.parametrize("psi_deg", [-120.0, 100.0, 170.0])
def test_vector_loop_without_correction_fails_beyond_90_degrees(psi_deg):
    # e . M e < 0 for |psi| > 90 deg: the uncorrected loop pushes the target away.
    dist = _vector_loop(_controller("none"), psi_deg * DEG, frames=200)
    assert dist[-1] > dist[0]


@pytest.mark.parametrize("psi_deg", [60.0, 170.0, -150.0])
def test_vector_loop_broyden_learns_the_rolled_plant(psi_deg):
    # No rotation correction: the rank-1 updates alone absorb the roll.
    j0 = image_jacobian(np.zeros(4), SECTION, CAMERA)
    ctrl = _controller("none", jacobian=BroydenJacobian(j0, eta=0.5))
    dist = _vector_loop(ctrl, psi_deg * DEG, frames=400)
    assert dist[-1] < 0.5


def test_damped_pseudo_inverse_of_a_2_by_n_matrix_matches_its_svd_form():
    """The closed-form 2 x 2 path agrees with V diag(s / (s^2 + l^2)) U^T (1e-12)."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(2, 7))
        j = rng.normal(0.0, 10.0 ** rng.uniform(-2, 3), (2, n))
        lam = float(rng.choice([0.0, 0.1, 5.0]))
        u, s, vt = np.linalg.svd(j, full_matrices=False)
        expected = (vt.T * (s / (s * s + lam * lam))) @ u.T
        got = damped_pseudo_inverse(j, lam)
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
