"""The gain-compensating estimators (vector, affine, auto), their windows and the dither.

Open loop against closed forms: a noiseless similarity or affine map is recovered
exactly (to rounding) from any excitation, ``correct`` inverts it, the window sums and
the dither's lock-in have known answers. Properties (hypothesis): no input, however
huge, tiny or non-finite, puts a NaN or inf in an estimate or a command.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from continuum_servo.adaptation import ALL_ESTIMATOR_NAMES, make_estimator
from continuum_servo.correction import CORRECTION_NAMES, MeasurementWindow
from continuum_servo.errors import InputError
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.geometry import polar_parts, rotation_matrix, wrap_angle
from continuum_servo.sim.plant import PlayHysteresis

OPEN_LOOP = {"excitation": False, "window_frames": 1}


def _feed(est, matrix, rng, n=200, noise_px=0.0, step_px=3.0):
    for _ in range(n):
        c = step_px * rng.standard_normal(2)
        v = matrix @ c + noise_px * rng.standard_normal(2)
        est.update(command_px=c, flow_px=v)


def test_names_are_registered():
    from continuum_servo import adaptation, correction

    assert set(CORRECTION_NAMES) == {"vector", "affine", "auto"}
    assert ALL_ESTIMATOR_NAMES == ("none", "iir", "kalman", "vector", "affine", "auto")
    # Each registry is keyed by exactly its names, in their order.
    assert tuple(adaptation._REGISTRY) == adaptation.ESTIMATOR_NAMES
    assert tuple(correction._REGISTRY) == CORRECTION_NAMES
    registry = {**adaptation._REGISTRY, **correction._REGISTRY}
    assert [type(make_estimator(n)) for n in ALL_ESTIMATOR_NAMES] == [
        registry[n][1] for n in ALL_ESTIMATOR_NAMES
    ]


_NAMES_SEEN = """
import importlib, json, sys
from typing import get_args
for module in sys.argv[1:]:
    importlib.import_module(module)
from continuum_servo.adaptation import ALL_ESTIMATOR_NAMES
from continuum_servo.experiments.specs import STUDY_ESTIMATORS
from continuum_servo.experiments.trial import TrialConfig
trial = get_args(TrialConfig.model_fields["estimator"].annotation)
print(json.dumps([ALL_ESTIMATOR_NAMES, trial, STUDY_ESTIMATORS]))
"""


@pytest.mark.parametrize(
    "first",
    [
        ["continuum_servo.correction"],
        ["continuum_servo.cli"],
        ["continuum_servo.experiments.specs", "continuum_servo.estimate_file"],
    ],
)
def test_estimator_names_do_not_depend_on_import_order(first):
    # A fresh interpreter importing the package in another order sees the same names:
    # they are fixed in adaptation and correction, not gathered as modules import.
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _NAMES_SEEN, *first], capture_output=True, text=True, check=True
    )
    names, trial, study = json.loads(out.stdout)
    assert names == trial == ["none", "iir", "kalman", "vector", "affine", "auto"]
    assert study == ["iir", "none", "kalman", "broyden", "vector", "affine", "auto"]


@pytest.mark.parametrize("name", CORRECTION_NAMES)
@pytest.mark.parametrize("psi_deg", [-170.0, -90.0, 0.0, 45.0, 135.0, 179.0])
def test_similarity_recovered_and_undone(name, psi_deg):
    psi = math.radians(psi_deg)
    matrix = 0.6 * rotation_matrix(psi)
    est = make_estimator(name, **OPEN_LOOP)
    # 400 frames: ~1500 px of travel forget the priors (exp(-5) of their weight)
    _feed(est, matrix, np.random.default_rng(3), n=400)
    assert abs(wrap_angle(est.theta_hat_rad + psi)) < 1e-3
    assert est.scale == pytest.approx(0.6, rel=2e-3)
    u = np.array([2.0, -1.0])
    # the corrected command, sent through the plant, gives the wanted motion
    np.testing.assert_allclose(matrix @ est.correct(u), u, atol=5e-3)


def test_affine_recovers_anisotropy_and_inverts():
    # M = R(psi) S with S = diag(1, 0.5) in axes turned by 30 deg: anisotropy 2
    axes = rotation_matrix(math.radians(30.0))
    sym = axes @ np.diag([1.0, 0.5]) @ axes.T
    matrix = rotation_matrix(math.radians(-120.0)) @ sym
    est = make_estimator("affine", **OPEN_LOOP)
    # 800 frames, ~3000 px of travel: the priors (the anisotropy's weighs 100 px^2)
    # are forgotten to exp(-10) of their weight
    _feed(est, matrix, np.random.default_rng(4), n=800)
    np.testing.assert_allclose(est.matrix, matrix, atol=1e-5)
    assert est.anisotropy == pytest.approx(2.0, rel=1e-3)
    assert est.scale == pytest.approx(math.sqrt(0.5), rel=1e-3)
    assert abs(wrap_angle(est.theta_hat_rad - math.radians(120.0))) < 1e-3
    u = np.array([1.0, 3.0])
    # regularised inverse: delta^2 = 4e-4 against singular values 0.5 and 1
    np.testing.assert_allclose(matrix @ est.correct(u), u, rtol=2e-3, atol=2e-3)


def test_affine_condition_number_bounded():
    matrix = np.array([[1.0, 0.0], [0.0, 0.01]])  # condition 100
    est = make_estimator("affine", max_condition=4.0, scale_min=0.001, **OPEN_LOOP)
    _feed(est, matrix, np.random.default_rng(5))
    s = np.linalg.svd(est.matrix, compute_uv=False)
    assert s[0] / s[1] == pytest.approx(4.0, rel=1e-9)


@pytest.mark.parametrize("name", ["vector", "auto"])
def test_gain_bounded(name):
    # min_gain 0: a 0.05 plant would otherwise read as a dead band and teach nothing
    est = make_estimator(name, scale_min=0.4, scale_max=2.5, min_gain=0.0, **OPEN_LOOP)
    _feed(est, 0.05 * np.eye(2), np.random.default_rng(6))
    assert est.scale == pytest.approx(0.4)
    assert np.linalg.norm(est.correct([1.0, 0.0])) == pytest.approx(2.5)


def test_vector_forgets_per_px_of_travel_not_per_frame():
    est = make_estimator("vector", travel_px=50.0, **OPEN_LOOP)
    rng = np.random.default_rng(7)
    _feed(est, rotation_matrix(0.5), rng, n=100)
    before = est.theta_hat_rad
    # a thousand frames of commands below the gate move nothing, forget nothing
    for _ in range(1000):
        est.update(command_px=[0.1, 0.0], flow_px=[0.0, 0.3])
    assert est.theta_hat_rad == before
    # 200 px of travel at the new rotation outweigh the old sums by exp(200 / 50)
    _feed(est, rotation_matrix(-0.5), rng, n=60, step_px=3.0)
    assert abs(wrap_angle(est.theta_hat_rad - 0.5)) < 0.05


def test_polar_parts_of_rotation_scale_and_reflection():
    phi, scale, aniso = polar_parts(3.0 * rotation_matrix(2.0))
    assert (phi, scale, aniso) == pytest.approx((2.0, 3.0, 1.0))
    # a reflection's nearest rotation still has a finite angle
    phi, scale, aniso = polar_parts(np.diag([1.0, -2.0]))
    assert math.isfinite(phi) and scale == pytest.approx(math.sqrt(2.0))
    assert aniso == pytest.approx(2.0)


def test_window_sums_and_closes_at_reversal():
    win = MeasurementWindow(frames=3, dither_frames=4)
    c, v = np.array([1.0, 0.0]), np.array([0.0, 0.5])
    assert win.add(c, v, False) == [] and win.add(c, v, False) == []
    (pair,) = win.add(c, v, False)
    np.testing.assert_allclose(pair.command_px, [3.0, 0.0])
    np.testing.assert_allclose(pair.flow_px, [0.0, 1.5])
    assert pair.travel_px == pytest.approx(3.0) and pair.frames == 3
    win.add(c, v, False)
    (closed,) = win.add(-c, v, False)  # the reversal closes the open window first
    np.testing.assert_allclose(closed.command_px, [1.0, 0.0])


def test_dither_window_is_least_squares_over_both_senses():
    win = MeasurementWindow(frames=3, dither_frames=6)
    m = np.array([[0.2, -0.1], [0.05, 0.3]])
    rng = np.random.default_rng(8)
    pairs, commands = [], []
    for _ in range(6):
        c = rng.standard_normal(2)
        commands.append(c)
        pairs += win.add(c, m @ c + 0.01 * rng.standard_normal(2), True)
    assert len(pairs) == 2 and all(p.dithered for p in pairs)
    # the two equivalent pairs carry the sums B = sum c c^T and the fitted map
    b = sum(np.outer(c, c) for c in commands)
    np.testing.assert_allclose(sum(np.outer(p.command_px, p.command_px) for p in pairs), b)
    fitted = sum(np.outer(p.flow_px, p.command_px) for p in pairs) @ np.linalg.inv(b)
    np.testing.assert_allclose(fitted, m, atol=0.05)
    assert pairs[0].gain == pytest.approx(math.sqrt(abs(np.linalg.det(fitted))))


def test_dither_window_carries_its_fits_residual_variance():
    # v = M c + white noise of sigma per axis: the fit's residual variance, over
    # 2 n - 4 degrees of freedom, is sigma^2 (and exactly 0 without noise)
    m, sigma, n = np.array([[0.2, -0.1], [0.05, 0.3]]), 0.6, 4000
    rng = np.random.default_rng(3)
    for noise, want, rel in ((0.0, 0.0, 0.0), (sigma, sigma**2, 0.05)):
        win = MeasurementWindow(frames=3, dither_frames=n)
        pairs = []
        for _ in range(n):
            c = 3.0 * rng.standard_normal(2)
            pairs += win.add(c, m @ c + noise * rng.standard_normal(2), True)
        assert len(pairs) == 2 and pairs[0].noise_px2 == pairs[1].noise_px2
        assert pairs[0].noise_px2 == pytest.approx(want, rel=rel, abs=1e-12)


def _auto_dither_pair(v_px2: float, noise_px2: float, angle_rad: float = 0.4):
    from continuum_servo.correction import WindowPair

    c = np.array([10.0, 0.0])
    v = math.sqrt(v_px2) * np.array([math.cos(angle_rad), math.sin(angle_rad)])
    return WindowPair(c, v, 10.0, True, 60, 0.05, noise_px2)


def test_auto_weighs_a_dither_fit_by_its_own_noise():
    # R = sigma^2 / (|V|^2 - 2 sigma^2): the posterior variance is p R / (p + R)
    est = make_estimator("auto", q0_per_frame=1e-10, q_min_per_frame=1e-10)
    p = est._var_psi + 60 * 1e-10
    assert est._fuse(_auto_dither_pair(v_px2=1.0, noise_px2=0.1))
    r = 0.1 / (1.0 - 0.2)
    assert est._var_psi == pytest.approx(p * r / (p + r))
    assert est._psi == pytest.approx(0.4 * p / (p + r))


def test_auto_learns_nothing_from_a_dither_fit_within_its_noise():
    # |V|^2 <= 2 sigma^2: what the fit calls signal is its noise's own length
    est = make_estimator("auto", theta0_rad=0.3)
    assert not est._fuse(_auto_dither_pair(v_px2=0.19, noise_px2=0.1))
    assert est.theta_hat_rad == pytest.approx(0.3)
    matched = make_estimator("auto", theta0_rad=0.3, dither_noise="matched")
    assert matched._fuse(_auto_dither_pair(v_px2=0.19, noise_px2=0.1))  # r_d / |V|^2
    assert matched.theta_hat_rad != pytest.approx(0.3)


def _jittered_windows(est, m, rng, n, command_px, jitter_px):
    """``n`` windows of moves along ``command_px``, the flow ``m c`` plus the jitter a
    window's summed flow carries (white per axis)."""
    c = np.asarray(command_px, dtype=float)
    for _ in range(n):
        est.update(command_px=c, flow_px=m @ c + jitter_px * rng.standard_normal(2))


def test_auto_gain_is_not_lengthened_by_the_jitter():
    # 1 px windows answered by 0.67 px of motion plus 0.8 px of jitter per axis:
    # |V| / |C| reads about 1.6 times the gain; the projection on the learned
    # direction does not
    m = 0.67 * rotation_matrix(0.5)
    got = {}
    for measure in ("projection", "length"):
        est = make_estimator(
            "auto", **OPEN_LOOP, theta0_rad=-0.5, scale0=0.67, gain_measure=measure
        )
        _jittered_windows(est, m, np.random.default_rng(4), 3000, [1.0, 0.0], 0.8)
        got[measure] = est.scale
    assert got["projection"] == pytest.approx(0.67, rel=0.1)
    assert got["length"] > 1.3 * 0.67


def test_auto_weighs_a_window_by_its_predicted_length():
    # the same window, once with a flow lengthened by jitter: with the predicted
    # length both weigh the same; with the measured one the jitter buys weight
    for weight, same in (("predicted", True), ("measured", False)):
        var = []
        for flow in ([0.5, 0.0], [0.5, 2.0]):
            est = make_estimator("auto", **OPEN_LOOP, scale0=0.5, angle_weight=weight)
            est.update(command_px=[1.0, 0.0], flow_px=flow)
            var.append(est.noise["p_rad2"])
        assert (var[0] == pytest.approx(var[1])) is same


def test_settle_skips_travel_after_a_reversal():
    win = MeasurementWindow(frames=1, dither_frames=4, settle_px=2.5)
    c, v = np.array([1.0, 0.0]), np.array([0.5, 0.0])
    got = [len(win.add(c, v, False)) for _ in range(4)]
    assert got == [0, 0, 1, 1]  # 1, 2 px skipped; 3 px and on measured
    got = [len(win.add(-c, v, False)) for _ in range(4)]
    assert got == [0, 0, 1, 1]


def test_excursion_lock_in_of_a_known_circle_and_trend():
    n = 30
    k = np.arange(n + 1)
    circle = 0.7 * np.stack([np.cos(2 * np.pi * k / n), -np.sin(2 * np.pi * k / n)], axis=1)
    trend = np.outer(k / n, [5.0, -3.0])  # a slow approach along a line
    assert Dither.excursion_px(circle - circle[0] + trend, n) == pytest.approx(0.7)


def test_dither_offset_is_a_closed_circle_of_alternating_sense():
    dither = Dither(DitherParams(period_frames=8, start_px=2.0))
    steps = np.array([dither.offset_step([0.0, 0.0]) for _ in range(16)])
    offsets = np.cumsum(steps, axis=0)
    radii = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(radii, 2.0)
    # first cycle turns +x toward +y, the second the other way
    assert offsets[1, 1] > 0 and offsets[9, 1] < 0
    # stopping takes the offset back to the set-point
    back = dither.offset_step([1.0, 0.0])
    np.testing.assert_allclose(offsets[-1] + back, 0.0, atol=1e-12)


def _dithered_tip(dither, play, gain: float, prm) -> np.ndarray:
    """The tip (image px) over the last 20 of 90 dither periods about a set-point at 0,
    the command through ``play`` at ``gain``, the dither fed the tip's own motion."""
    command, tip, flow, tips = np.zeros(2), np.zeros(2), np.zeros(2), []
    for _ in range(90 * prm.period_frames):
        dither.observe(flow)
        command = command + dither.offset_step([0.0, 0.0], gain)
        new_tip = gain * play(command)
        flow, tip = new_tip - tip, new_tip
        tips.append(tip)
    return np.array(tips[-20 * prm.period_frames :])


@pytest.mark.parametrize("dead_band_px", [0.0, 10.0, 28.0])
def test_dither_keeps_the_tip_within_one_px_past_any_dead_band(dead_band_px):
    # each image axis through a play operator of full width dead_band_px, gain 0.7
    gain, prm = 0.7, DitherParams(period_frames=30)
    dither, play = Dither(prm), PlayHysteresis(2, dead_band_px, 0.0)
    last = _dithered_tip(dither, play, gain, prm)
    rest = last.mean(axis=0)
    assert np.max(np.linalg.norm(last - rest, axis=1)) <= 1.0
    # and it does move the tip: the dead band is taken up
    assert np.max(np.linalg.norm(last - rest, axis=1)) >= prm.target_px / 3.0


def test_dither_takes_up_each_axis_dead_band_separately():
    # x's dead band 6 px, y's 26 px of command: one radius for both would leave y still
    gain, prm = 0.7, DitherParams(period_frames=30)
    dither, play = Dither(prm), PlayHysteresis(2, 16.0, 0.0)
    play.set_tendon_scale([6.0 / 16.0, 26.0 / 16.0])
    last = _dithered_tip(dither, play, gain, prm)
    span = last.max(axis=0) - last.min(axis=0)
    assert np.all(span >= prm.target_px / 3.0)  # both axes move the tip
    assert np.max(np.linalg.norm(last - last.mean(axis=0), axis=1)) <= 1.0
    assert dither.engaged
    assert dither.amplitude_px[1] > dither.amplitude_px[0] + 5.0  # y needs ~10 px more


@pytest.mark.parametrize("name", CORRECTION_NAMES)
def test_windows_the_dead_band_ate_teach_nothing(name):
    # 16 px of command answered by 0.2 px, sideways (the start's take-up): not the map
    est = make_estimator(name, excitation=False, window_frames=1, theta0_rad=0.2)
    assert not est.update(command_px=[16.0, 0.0], flow_px=[0.0, 0.2])
    assert est.theta_hat_rad == pytest.approx(0.2) and est.scale == pytest.approx(1.0)
    # an engaged window (half the learned gain) is learnt from
    assert est.update(command_px=[16.0, 0.0], flow_px=[0.0, 8.0])
    assert est.theta_hat_rad != pytest.approx(0.2)


@pytest.mark.parametrize("name", CORRECTION_NAMES)
def test_dither_measurements_wait_until_both_axes_are_engaged(name):
    # the tip never leaves the dead band, only the tracker's noise moves: the dither runs
    # and grows, but nothing is learnt from its noise
    est, rng = make_estimator(name, theta0_rad=0.3), np.random.default_rng(5)
    for _ in range(300):
        c = est.correct([0.0, 0.0])
        est.update(command_px=c, flow_px=0.05 * rng.standard_normal(2))
        assert not est.dither.engaged
    assert est.theta_hat_rad == pytest.approx(0.3)


def test_dither_map_keeps_the_plants_directions_not_the_dead_bands_lengths():
    # M_d = M D: D, diagonal in the command axes, is the dead bands' engagement of each
    # pair; the map handed on is M's own up to a gain, so its polar rotation is M's
    m = 0.6 * rotation_matrix(1.2) @ np.array([[1.3, 0.2], [0.2, 0.8]])
    est = make_estimator("affine", matrix0=m.tolist())
    win = MeasurementWindow(frames=4, dither_frames=4)
    md = m @ np.diag([0.05, 0.4])
    rng = np.random.default_rng(2)
    pairs = []
    for _ in range(4):
        c = rng.standard_normal(2)
        pairs += win.add(c, md @ c, True)
    out = est._dither_directions(pairs)
    c = np.array([w.command_px for w in out]).T
    v = np.array([w.flow_px for w in out]).T
    fitted = v @ np.linalg.inv(c)
    assert polar_parts(fitted)[0] == pytest.approx(polar_parts(m)[0], abs=1e-9)
    assert polar_parts(md)[0] != pytest.approx(polar_parts(m)[0], abs=0.05)  # raw: biased
    assert polar_parts(fitted)[1] == pytest.approx(polar_parts(md)[1])  # raw map's gain


@pytest.mark.parametrize("name", CORRECTION_NAMES)
def test_bad_parameters_name_the_field(name):
    with pytest.raises(InputError, match="window_frames"):
        make_estimator(name, window_frames=0)
    with pytest.raises(InputError, match="no_such_key"):
        make_estimator(name, no_such_key=1)
    with pytest.raises(InputError, match=r"dither\.period_frames"):
        make_estimator(name, dither={"period_frames": 1})


# -- properties -------------------------------------------------------------------------
anything = st.floats(allow_nan=True, allow_infinity=True)
huge_or_tiny = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False)
frames = st.lists(
    st.tuples(
        st.tuples(huge_or_tiny | anything, huge_or_tiny | anything),
        st.tuples(huge_or_tiny | anything, huge_or_tiny | anything),
        st.booleans(),
        anything,
    ),
    min_size=1,
    max_size=40,
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(CORRECTION_NAMES), frames, st.booleans(), st.integers(1, 4))
def test_estimates_and_commands_stay_finite(name, sequence, excitation, window):
    est = make_estimator(name, excitation=excitation, window_frames=window)
    for command, flow, valid, quality in sequence:
        est.update(command_px=command, flow_px=flow, valid=valid, quality=quality)
        assert math.isfinite(est.theta_hat_rad) and -math.pi <= est.theta_hat_rad < math.pi
        assert math.isfinite(est.scale) and est.scale > 0
        assert math.isfinite(est.anisotropy) and est.anisotropy >= 1.0
        assert np.all(np.isfinite(est.matrix))
        assert np.all(np.isfinite(est.correct([1.0, -2.0])))
