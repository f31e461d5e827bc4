"""Orientation estimators: measurement, gates, IIR (circular and paper), Kalman."""

import math

import numpy as np
import pytest

from continuum_servo.adaptation import (
    ESTIMATOR_NAMES,
    IIREstimator,
    IIRParams,
    KalmanEstimator,
    KalmanParams,
    NoCorrection,
    angle_from_flow,
    kalman_steady_state,
    make_estimator,
)
from continuum_servo.errors import InputError
from continuum_servo.geometry import rotate, wrap_angle

DEG = math.pi / 180.0


def _circ_diff(a: float, b: float) -> float:
    return abs(float(wrap_angle(a - b)))


def _run_plant(est, psi_rad, n, rng, *, scale=0.7, noise_rad=0.0):
    """Feed ``est`` the flow of the plant ``v = s R(psi) c`` with ``c = R(theta_hat) u``.

    ``noise_rad`` rotates each flow vector by a random angle (measurement noise).
    """
    for _ in range(n):
        u = rng.normal(size=2) * 5.0 + np.array([3.0, 0.0])
        c = rotate(u, est.theta_hat_rad)
        v = scale * rotate(c, psi_rad + noise_rad * rng.standard_normal())
        est.update(command_px=c, flow_px=v)
    return est


def test_signed_measurement_is_minus_the_roll():
    rng = np.random.default_rng(0)
    for psi in rng.uniform(-math.pi, math.pi, 50):
        c = rng.normal(size=2) * 4.0
        v = 0.3 * rotate(c, psi)
        assert _circ_diff(angle_from_flow(v, c), -psi) < 1e-12
        assert angle_from_flow(v, c, angle="acos") == pytest.approx(abs(psi), abs=1e-7)


def test_angle_kind_checked():
    with pytest.raises(ValueError, match="angle"):
        angle_from_flow([1.0, 0.0], [0.0, 1.0], angle="cos")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("command", "flow", "kwargs"),
    [
        ([5.0, 0.0], [0.2, 0.0], {}),  # flow below min_flow_px = 0.5
        ([0.1, 0.2], [5.0, 0.0], {}),  # command below min_command_px
        ([5.0, 0.0], [0.0, 5.0], {"valid": False}),
        ([5.0, 0.0], [0.0, 5.0], {"quality": 0.1}),  # below min_quality 0.5 (set below)
        ([5.0, 0.0], [np.nan, 5.0], {}),
        ([np.inf, 0.0], [0.0, 5.0], {}),
        ([5.0, 0.0], [0.0, 5.0], {"quality": float("nan")}),
    ],
)
@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_gates_reject_and_leave_state_unchanged(name, command, flow, kwargs):
    est = make_estimator(name, min_quality=0.5)
    assert est.update(command_px=command, flow_px=flow, **kwargs) is False
    assert est.theta_hat_rad == 0.0
    assert est.last_measurement_rad is None


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_accepted_measurement_is_recorded(name):
    est = make_estimator(name)
    assert est.update(command_px=[4.0, 0.0], flow_px=[0.0, 2.0]) is True
    # v = +y, c = +x: rotating v onto c is -90 degrees.
    assert est.last_measurement_rad == pytest.approx(-math.pi / 2)


def test_none_never_corrects_but_logs_the_measurement():
    est = make_estimator("none")
    assert isinstance(est, NoCorrection)
    _run_plant(est, 2.0, 30, np.random.default_rng(1))
    assert est.theta_hat_rad == 0.0
    assert est.last_measurement_rad == pytest.approx(-2.0)


def test_iir_constant_measurement_closed_form():
    # theta_k = z (1 - alpha^k) from theta_0 = 0 while no wrap is involved.
    alpha, z = 0.9, 1.2
    est = make_estimator("iir", alpha=alpha)
    c = np.array([3.0, 1.0])
    v = rotate(c, -z)
    for k in range(1, 40):
        est.update(command_px=c, flow_px=v)
        assert est.theta_hat_rad == pytest.approx(z * (1.0 - alpha**k), abs=1e-12)


def test_iir_paper_form_equals_circular_away_from_the_seam():
    rng = np.random.default_rng(2)
    circ = make_estimator("iir", alpha=0.75)
    paper = make_estimator("iir", alpha=0.75, form="paper")
    for _ in range(200):
        c = rng.normal(size=2) * 3.0
        v = rotate(c, rng.uniform(-1.0, 1.0))  # |z| < 1 rad: never near +-pi
        circ.update(command_px=c, flow_px=v)
        paper.update(command_px=c, flow_px=v)
        assert circ.theta_hat_rad == pytest.approx(paper.theta_hat_rad, abs=1e-12)


def test_paper_form_jumps_across_the_seam_circular_does_not():
    alpha = 0.9
    z = -179.0 * DEG
    c = np.array([4.0, 0.0])
    v = rotate(c, -z)
    circ = IIREstimator(IIRParams(alpha=alpha, theta0_rad=179.0 * DEG))
    paper = IIREstimator(IIRParams(alpha=alpha, theta0_rad=179.0 * DEG, form="paper"))
    circ.update(command_px=c, flow_px=v)
    paper.update(command_px=c, flow_px=v)
    # Circular: 179 + 0.1 * wrap(-179 - 179) = 179 + 0.1 * 2 = 179.2 degrees.
    assert circ.theta_hat_rad / DEG == pytest.approx(179.2, abs=1e-9)
    # Paper: 0.9 * 179 + 0.1 * (-179) = 143.2 degrees, a 35.8 degree jump toward 0.
    assert paper.theta_hat_rad / DEG == pytest.approx(143.2, abs=1e-9)


@pytest.mark.parametrize("psi_deg", [-170, -135, -90, -45, -5, 5, 45, 90, 135, 170, 179])
@pytest.mark.parametrize(("name", "params"), [("iir", {"alpha": 0.9}), ("kalman", {})])
def test_estimators_converge_to_minus_psi(name, params, psi_deg):
    rng = np.random.default_rng(psi_deg + 1000)
    est = _run_plant(make_estimator(name, **params), psi_deg * DEG, 400, rng, noise_rad=0.05)
    assert _circ_diff(est.theta_hat_rad, -psi_deg * DEG) < 2.0 * DEG


def test_paper_form_wanders_at_180_degrees():
    # Roll 180 deg: measurements straddle the seam, the literal average drags toward 0.
    rng = np.random.default_rng(5)
    paper = _run_plant(
        make_estimator("iir", alpha=0.9, form="paper"), math.pi, 400, rng, noise_rad=0.05
    )
    circ = _run_plant(make_estimator("iir", alpha=0.9), math.pi, 400, rng, noise_rad=0.05)
    errs = []
    for _ in range(200):
        _run_plant(paper, math.pi, 1, rng, noise_rad=0.05)
        errs.append(_circ_diff(paper.theta_hat_rad, math.pi))
    assert max(errs) > 20.0 * DEG
    assert _circ_diff(circ.theta_hat_rad, math.pi) < 2.0 * DEG


@pytest.mark.parametrize("psi_deg", [30.0, 60.0, 100.0])
def test_acos_doubles_positive_rolls_and_fixes_negative_ones(psi_deg):
    # With the measurement against the command, acos reads |psi| whatever theta_hat is,
    # so theta_hat -> +|psi|: right for psi < 0, and for psi > 0 the residual rotation
    # psi + theta_hat = 2 psi is twice the uncorrected mismatch.
    rng = np.random.default_rng(7)
    pos = _run_plant(make_estimator("iir", alpha=0.9, angle="acos"), psi_deg * DEG, 300, rng)
    neg = _run_plant(make_estimator("iir", alpha=0.9, angle="acos"), -psi_deg * DEG, 300, rng)
    assert pos.theta_hat_rad == pytest.approx(psi_deg * DEG, abs=1e-6)
    assert _circ_diff(psi_deg * DEG + pos.theta_hat_rad, 2.0 * psi_deg * DEG) < 1e-6
    assert neg.theta_hat_rad == pytest.approx(psi_deg * DEG, abs=1e-6)  # = -psi: correct


def test_kalman_first_update_uses_the_standard_gain():
    p = KalmanParams(sigma_theta0_rad=1.0, sigma_w_rad=0.1, sigma_v_rad=0.5)
    est = KalmanEstimator(p)
    z = 0.8
    c = np.array([3.0, 0.0])
    est.update(command_px=c, flow_px=rotate(c, -z))
    k1 = (1.0 + 0.01) / (1.0 + 0.01 + 0.25)
    assert est.last_gain == pytest.approx(k1, rel=1e-12)
    assert est.theta_hat_rad == pytest.approx(k1 * z, rel=1e-12)  # gain on the innovation
    assert est.variance_rad2 == pytest.approx((1.0 - k1) * 1.01, rel=1e-12)


@pytest.mark.parametrize(("sigma_w", "sigma_v"), [(0.01, 0.3), (0.05, 0.1), (0.002, 1.0)])
def test_kalman_steady_state_gain_and_iir_equivalence(sigma_w, sigma_v):
    m_inf, k_inf = kalman_steady_state(sigma_w, sigma_v)
    q, r = sigma_w**2, sigma_v**2
    assert m_inf * m_inf == pytest.approx(q * m_inf + q * r, rel=1e-12)  # Riccati fixed point
    rng = np.random.default_rng(11)
    kal = KalmanEstimator(KalmanParams(sigma_w_rad=sigma_w, sigma_v_rad=sigma_v))
    # The Riccati error contracts by about (1 - K_inf)^2 per step.
    _run_plant(kal, 0.7, int(15.0 / k_inf), rng, noise_rad=sigma_v)
    assert kal.last_gain == pytest.approx(k_inf, rel=1e-9)
    assert kal.variance_rad2 + q == pytest.approx(m_inf, rel=1e-9)
    iir = IIREstimator(IIRParams(alpha=1.0 - k_inf, theta0_rad=kal.theta_hat_rad))
    for _ in range(100):
        c = rng.normal(size=2) * 3.0 + 2.0
        v = rotate(c, -0.7 + sigma_v * rng.standard_normal())
        kal.update(command_px=c, flow_px=v)
        iir.update(command_px=c, flow_px=v)
        assert kal.theta_hat_rad == pytest.approx(iir.theta_hat_rad, abs=1e-9)


def test_kalman_innovation_is_wrapped():
    est = KalmanEstimator(KalmanParams(theta0_rad=179.0 * DEG, sigma_theta0_rad=0.1))
    c = np.array([4.0, 0.0])
    z = -179.0 * DEG
    est.update(command_px=c, flow_px=rotate(c, -z))
    k = est.last_gain
    expected = wrap_angle(179.0 * DEG + k * 2.0 * DEG)
    assert est.theta_hat_rad == pytest.approx(expected, abs=1e-12)


def test_kalman_adaptive_variance_from_flow_and_quality():
    p = KalmanParams(sigma_v_rad=0.2, adaptive_variance=True, ref_flow_px=2.0)
    est = KalmanEstimator(p)
    assert est.measurement_variance(2.0, 1.0) == pytest.approx(0.04)
    assert est.measurement_variance(4.0, 1.0) == pytest.approx(0.01)
    assert est.measurement_variance(2.0, 0.5) == pytest.approx(0.08)
    assert est.measurement_variance(2.0, 0.0) == pytest.approx(0.04 / p.min_quality_weight)
    # A long flow vector is trusted more: larger gain on the same prior.
    short, long_ = KalmanEstimator(p), KalmanEstimator(p)
    c = np.array([5.0, 0.0])
    assert short.update(command_px=c, flow_px=rotate(c, 0.3) * 0.2)  # |v| = 1 px
    assert long_.update(command_px=c, flow_px=rotate(c, 0.3) * 1.0)  # |v| = 5 px
    assert long_.last_gain > short.last_gain


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_garbage_never_makes_nan(name):
    rng = np.random.default_rng(13)
    est = make_estimator(name)
    specials = [np.nan, np.inf, -np.inf, 0.0, 1e300, -1e-300]
    for _ in range(500):
        c = rng.normal(size=2) * 10.0
        v = rng.normal(size=2) * 10.0
        if rng.random() < 0.3:
            v[rng.integers(2)] = specials[rng.integers(len(specials))]
        if rng.random() < 0.3:
            c[rng.integers(2)] = specials[rng.integers(len(specials))]
        quality = specials[rng.integers(len(specials))] if rng.random() < 0.2 else rng.random()
        est.update(command_px=c, flow_px=v, valid=bool(rng.random() < 0.9), quality=quality)
        th = est.theta_hat_rad
        assert math.isfinite(th) and -math.pi <= th < math.pi
        meas = est.last_measurement_rad
        assert meas is None or math.isfinite(meas)


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_reset_restores_the_initial_state(name):
    est = make_estimator(name)
    _run_plant(est, 1.0, 20, np.random.default_rng(3))
    est.reset()
    assert est.theta_hat_rad == 0.0
    assert est.last_measurement_rad is None
    if isinstance(est, KalmanEstimator):
        assert est.variance_rad2 == pytest.approx(math.pi**2)
        assert est.last_gain is None


def test_make_estimator_errors_name_the_field():
    with pytest.raises(InputError, match="unknown name 'lms'"):
        make_estimator("lms")
    with pytest.raises(InputError, match="field 'alpha'") as info:
        make_estimator("iir", alpha=1.5)
    assert "\n" not in str(info.value)
    with pytest.raises(InputError, match="field 'beta': unknown key"):
        make_estimator("iir", beta=0.1)
    with pytest.raises(InputError, match="field 'form'"):
        make_estimator("iir", form="linear")
    with pytest.raises(InputError, match="field 'sigma_v_rad'"):
        make_estimator("kalman", sigma_v_rad=0.0)
    with pytest.raises(InputError, match="field 'alpha': unknown key"):
        make_estimator("none", alpha=1.0)
