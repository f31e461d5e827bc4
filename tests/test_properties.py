"""Property-based tests (hypothesis): geometry, estimators and controller on any input.

The properties hold for arbitrary finite floats, huge and tiny ones included, and the
safety rules hold for non-finite ones: no exception where none is documented, no NaN or
inf in an estimate or a command, every command within the tendon position and rate
limits, and a hold (estimate untouched) whenever the input is unusable.
"""

import math
from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st

from continuum_servo.adaptation import make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.geometry import rotate, signed_angle, wrap_angle
from continuum_servo.jacobians import BroydenJacobian, ModelJacobian
from continuum_servo.kinematics import TendonSection, image_jacobian

PI = math.pi
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False)
anything = st.floats(allow_nan=True, allow_infinity=True)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
# Vectors whose rotation cannot overflow: components up to 1e300, down to subnormals.
components = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False)
vectors = st.tuples(components, components)
angles = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


def circular_distance(a: float, b: float) -> float:
    """|wrap(a - b)|, the distance on the circle."""
    return abs(float(wrap_angle(a - b)))


# -- geometry ---------------------------------------------------------------------------
@SETTINGS
@given(finite)
def test_wrap_angle_range(a):
    w = wrap_angle(a)
    assert isinstance(w, float)
    assert -PI <= w < PI


@SETTINGS
@given(st.floats(min_value=-1e9, max_value=1e9), st.integers(min_value=-1000, max_value=1000))
def test_wrap_angle_periodic(a, k):
    # a + 2 pi k is rounded to a multiple of ulp(a + 2 pi k): compare within that
    shifted = a + 2.0 * PI * k
    tol = 8.0 * (math.ulp(abs(a)) + math.ulp(abs(shifted))) + 1e-12
    assert circular_distance(wrap_angle(shifted), wrap_angle(a)) <= tol


@SETTINGS
@given(st.floats(min_value=-PI, max_value=PI, exclude_max=True))
def test_wrap_angle_is_identity_on_its_range(a):
    # mod(a + pi, 2 pi) - pi rounds a + pi: exact up to an ulp of pi, not of a
    # (just below pi, a + pi rounds to 2 pi and the result to -pi: the same angle)
    w = wrap_angle(a)
    assert -PI <= w < PI
    d = abs(w - a)
    assert min(d, 2.0 * PI - d) <= 2.0 * math.ulp(PI)


@SETTINGS
@given(non_finite)
def test_wrap_angle_non_finite_gives_nan(a):
    with np.errstate(invalid="ignore"):
        assert math.isnan(wrap_angle(a))


@SETTINGS
@given(vectors, vectors)
def test_signed_angle_antisymmetric_and_in_range(a, b):
    ab, ba = signed_angle(a, b), signed_angle(b, a)
    assert -PI <= ab < PI and -PI <= ba < PI
    assert circular_distance(ab, -ba) <= 1e-12


@SETTINGS
@given(vectors, angles)
def test_signed_angle_recovers_a_rotation(v, theta):
    # Below 1e-300 the rotated components round to a few subnormal ulps and the rotated
    # vector itself is wrong; above, any magnitude works.
    assume(max(abs(v[0]), abs(v[1])) > 1e-300)
    assert circular_distance(signed_angle(v, rotate(v, theta)), theta) <= 1e-9


@SETTINGS
@given(vectors, vectors, angles)
def test_signed_angle_invariant_under_common_rotation(a, b, theta):
    assume(min(max(map(abs, a)), max(map(abs, b))) > 1e-300)
    ra, rb = rotate(a, theta), rotate(b, theta)
    assert circular_distance(signed_angle(ra, rb), signed_angle(a, b)) <= 1e-9


@SETTINGS
@given(st.tuples(anything, anything), st.tuples(anything, anything))
def test_signed_angle_never_raises(a, b):
    with np.errstate(invalid="ignore", over="ignore"):
        out = signed_angle(a, b)
    assert isinstance(out, float)
    if all(math.isfinite(x) for x in (*a, *b)):
        assert -PI <= out < PI


# -- estimators -------------------------------------------------------------------------
ESTIMATORS = [
    ("none", {}),
    ("iir", {"alpha": 0.9}),
    ("iir", {"alpha": 0.5, "form": "paper"}),
    ("iir", {"alpha": 0.9, "angle": "acos"}),
    ("kalman", {}),
    ("kalman", {"adaptive_variance": True, "min_flow_px": 0.0, "min_command_px": 0.0}),
]

plausible = st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0))
update_inputs = st.tuples(
    st.one_of(plausible, vectors, st.tuples(anything, anything)),  # command
    st.one_of(plausible, vectors, st.tuples(anything, anything)),  # flow
    st.booleans(),  # valid
    st.one_of(st.floats(0.0, 1.0), anything),  # quality
)


@SETTINGS
@given(st.sampled_from(ESTIMATORS), st.lists(update_inputs, min_size=1, max_size=30))
# found by hypothesis: a tiny flow made the adaptive variance overflow (OverflowError)
@example(ESTIMATORS[-1], [((0.0, 1.0), (0.0, 3.930936064468232e-173), True, 0.0)])
def test_estimates_stay_finite_and_wrapped(estimator, updates):
    name, params = estimator
    est = make_estimator(name, **params)
    n_accepted = 0
    for command, flow, valid, quality in updates:
        before = est.theta_hat_rad
        accepted = est.update(command_px=command, flow_px=flow, valid=valid, quality=quality)
        theta = est.theta_hat_rad
        assert math.isfinite(theta) and -PI <= theta < PI
        usable = valid and all(math.isfinite(x) for x in (*command, *flow, quality))
        if not usable:
            assert not accepted and theta == before  # nothing learnt from bad input
        if accepted:
            assert math.isfinite(est.last_measurement_rad)
        n_accepted += accepted
    event(f"accepted {min(n_accepted, 3)}+ updates")


# -- controller -------------------------------------------------------------------------
@dataclass(frozen=True)
class Motion:
    flow: tuple[float, float]
    valid: bool
    quality: float


CAMERA = PinholeCamera()
SECTION = TendonSection(20.0, 0.8, 4)
CONFIG = ControllerConfig(q_limit_mm=1.0, rate_limit_mm_s=4.0)
MAX_STEP_MM = CONFIG.rate_limit_mm_s * CONFIG.dt_s

# Mostly plausible values (so that the controller moves), and anything else.
pixels = st.one_of(st.tuples(st.floats(-500.0, 900.0), st.floats(-500.0, 900.0)), vectors)
flows = st.one_of(st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0)), vectors)
qualities = st.one_of(st.floats(0.0, 1.0), anything)
maybe_target = st.one_of(st.none(), pixels, st.tuples(anything, anything))
maybe_motion = st.one_of(
    st.none(),
    st.builds(Motion, flows, st.just(True), qualities),
    st.builds(Motion, st.tuples(anything, anything), st.booleans(), anything),
)
q_start = st.lists(st.floats(min_value=-1.0, max_value=1.0), min_size=SECTION.n_tendons, max_size=4)


def _controller(kind: str) -> ServoController:
    if kind == "broyden":
        initial = image_jacobian(np.zeros(4), SECTION, CAMERA, depth_mm=15.0)
        jac = BroydenJacobian(initial)
    else:
        jac = ModelJacobian(SECTION, CAMERA, 15.0)
    return ServoController(CONFIG, jac, make_estimator("iir", alpha=0.9), CAMERA.centre_px)


@settings(SETTINGS, max_examples=300)
@given(
    st.sampled_from(["model", "broyden"]),
    q_start,
    st.lists(st.tuples(maybe_target, maybe_motion), min_size=1, max_size=25),
)
# Found by hypothesis: a target 4.7e39 px away made J J^T overflow the closed-form inverse.
@example("model", [0.0] * 4, [((0.0, 4.6888215059625653e39), Motion((0.0, 0.0), True, 0.0))])
def test_controller_commands_are_finite_and_within_limits(kind, q0, steps):
    ctrl = _controller(kind)
    q = np.array(q0)
    moved = 0
    for target, motion in steps:
        theta_before = ctrl.estimator.theta_hat_rad
        with np.errstate(all="ignore"):
            out = ctrl.step(target, motion, q)
        for arr in (out.q_setpoint_mm, out.dq_mm, out.command_px, out.u_px, out.error_px):
            assert np.all(np.isfinite(arr))
        assert math.isfinite(out.theta_hat_rad) and -PI <= out.theta_hat_rad < PI
        assert np.all(np.abs(out.q_setpoint_mm) <= CONFIG.q_limit_mm)
        assert np.all(np.abs(out.q_setpoint_mm - q) <= MAX_STEP_MM * (1 + 1e-12))
        np.testing.assert_allclose(out.dq_mm, out.q_setpoint_mm - q, atol=1e-15)
        usable = (
            target is not None
            and motion is not None
            and motion.valid
            and all(math.isfinite(x) for x in (*target, *motion.flow, motion.quality))
        )
        if not usable:
            # loss of valid feedback: hold on this very frame, learn nothing
            assert out.held
            np.testing.assert_array_equal(out.q_setpoint_mm, q)
            assert ctrl.estimator.theta_hat_rad == theta_before
            assert out.theta_meas_rad is None
        moved += not out.held
        q = out.q_setpoint_mm
    event(f"moved on {min(moved, 5)}+ frames")
