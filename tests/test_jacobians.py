"""Jacobian providers: the constant-curvature model and the Broyden estimate."""

import numpy as np
import pytest

from continuum_servo.camera import PinholeCamera
from continuum_servo.jacobians import BroydenJacobian, JacobianProvider, ModelJacobian
from continuum_servo.kinematics import TendonSection, image_jacobian

SECTION = TendonSection()
CAMERA = PinholeCamera()


def test_model_jacobian_is_the_kinematic_model_at_the_target():
    model = ModelJacobian(SECTION, CAMERA, depth_mm=12.0)
    q = np.array([0.3, -0.1, -0.3, 0.1])
    target = np.array([310.0, 95.0])
    expected = image_jacobian(q, SECTION, CAMERA, pixel=target, depth_mm=12.0)
    np.testing.assert_array_equal(model.matrix(q, target), expected)
    centre = ModelJacobian(SECTION, CAMERA, depth_mm=12.0, at_target=False)
    np.testing.assert_array_equal(
        centre.matrix(q, target), image_jacobian(q, SECTION, CAMERA, depth_mm=12.0)
    )
    model.observe(np.ones(4), np.ones(2))  # the model does not learn
    np.testing.assert_array_equal(model.matrix(q, target), expected)
    assert isinstance(model, JacobianProvider)


def test_model_jacobian_rejects_bad_depth():
    with pytest.raises(ValueError, match="depth_mm"):
        ModelJacobian(SECTION, CAMERA, depth_mm=0.0)


def test_broyden_secant_condition_and_minimal_change():
    rng = np.random.default_rng(0)
    j0 = rng.normal(size=(2, 4)) * 100.0
    est = BroydenJacobian(j0, eta=1.0)
    dq = rng.normal(size=4) * 0.05
    v = rng.normal(size=2) * 5.0
    est.observe(dq, v)
    j1 = est.matrix(np.zeros(4), None)
    np.testing.assert_allclose(j1 @ dq, v, atol=1e-12)  # explains the observation
    ortho = rng.normal(size=4)
    ortho -= (ortho @ dq) / (dq @ dq) * dq
    np.testing.assert_allclose(j1 @ ortho, j0 @ ortho, atol=1e-10)  # unchanged elsewhere
    assert isinstance(est, JacobianProvider)


@pytest.mark.parametrize("eta", [1.0, 0.5])
def test_broyden_converges_to_a_fixed_true_jacobian(eta):
    rng = np.random.default_rng(1)
    j0 = image_jacobian(np.zeros(4), SECTION, CAMERA)
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])  # true actuation rolled by 90 degrees
    j_true = 0.6 * rot @ j0
    est = BroydenJacobian(j0, eta=eta)
    for _ in range(400):
        dq = rng.normal(size=4) * 0.02
        est.observe(dq, j_true @ dq)
    err = np.linalg.norm(est.matrix(np.zeros(4), None) - j_true) / np.linalg.norm(j_true)
    assert err < 1e-6
    assert est.n_updates == 400


def test_broyden_ignores_short_and_non_finite_steps_and_resets():
    j0 = np.arange(8.0).reshape(2, 4)
    est = BroydenJacobian(j0, min_step_mm=1e-3)
    est.observe(np.full(4, 1e-4), np.array([5.0, 5.0]))  # |dq| = 2e-4 mm < 1e-3
    est.observe(np.array([0.1, 0.0, np.nan, 0.0]), np.array([5.0, 5.0]))
    est.observe(np.array([0.1, 0.0, 0.0, 0.0]), np.array([np.inf, 5.0]))
    np.testing.assert_array_equal(est.matrix(None, None), j0)
    est.observe(np.array([0.1, 0.0, 0.0, 0.0]), np.array([5.0, 5.0]))
    assert est.n_updates == 1
    est.reset()
    np.testing.assert_array_equal(est.matrix(None, None), j0)
    assert est.n_updates == 0


def test_broyden_checks_its_inputs():
    with pytest.raises(ValueError, match="initial"):
        BroydenJacobian(np.ones((3, 4)))
    with pytest.raises(ValueError, match="initial"):
        BroydenJacobian(np.full((2, 4), np.nan))
    with pytest.raises(ValueError, match="eta"):
        BroydenJacobian(np.ones((2, 4)), eta=0.0)
    with pytest.raises(ValueError, match="dq_mm"):
        BroydenJacobian(np.ones((2, 4))).observe(np.ones(3), np.ones(2))
