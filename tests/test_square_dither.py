"""The ``square`` dither (an option; ``auto``'s default is the circle): schedule, fit, bound.

The schedule and the measurement have known answers: the offset visits the corners of
a rectangle one axis at a time, no faster than ``max_step_px``; through a plant
``tip = M P(set-point)`` with a play operator ``P`` of a different dead band on each
axis, the measured columns point along ``M``'s, whatever the dead bands. The bound is
checked in a closed loop without rendering (a proportional loop, the plant above, the
observed tip with white jitter, the true tip without): the true tip stays within 1 px of
where the loop rests it, on the first run and on a restart with the amplitude kept.
"""

import math

import numpy as np
import pytest

from benchmark_module import load_benchmark
from continuum_servo.adaptation import make_estimator
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.geometry import rotation_matrix
from continuum_servo.sim.plant import PlayHysteresis

SQUARE = DitherParams(shape="square", period_frames=48)
BOUND = load_benchmark("dither_bound")


def test_square_visits_the_corners_one_axis_at_a_time():
    prm = DitherParams(shape="square", period_frames=16, settle_frames=1, start_px=3.0)
    dither = Dither(prm)
    offsets = np.cumsum([dither.offset_step([0.0, 0.0]) for _ in range(16)], axis=0)
    holds = offsets[3::4]  # the last frame of each hold of 4
    np.testing.assert_allclose(holds, [[3, 3], [-3, 3], [-3, -3], [3, -3]])
    flips = np.diff(holds, axis=0)
    assert np.all(np.sum(np.abs(flips) > 0, axis=1) == 1)  # one axis flips at a time


def test_square_flips_no_faster_than_its_step_limit():
    prm = DitherParams(shape="square", period_frames=40, max_step_px=4.0, start_px=9.0)
    dither = Dither(prm)
    steps = np.array([dither.offset_step([0.0, 0.0]) for _ in range(40)])
    assert np.max(np.abs(steps)) <= 4.0 + 1e-12
    assert np.max(np.abs(np.cumsum(steps, axis=0))) == pytest.approx(9.0)  # corners reached


def test_stopping_takes_the_square_offset_back():
    dither = Dither(DitherParams(shape="square", period_frames=16, settle_frames=1))
    total = sum(dither.offset_step([0.0, 0.0]) for _ in range(7))
    total = total + dither.offset_step([1.0, 0.0])  # |u| above on_below_px: stop
    np.testing.assert_allclose(total, 0.0, atol=1e-12)
    assert not dither.active


def _open_loop_columns(m, dead_bands_px, jitter_px, frames=48 * 40, seed=0):
    """Columns of the last square measurement through ``tip = M P(set-point)``."""
    rng = np.random.default_rng(seed)
    play = PlayHysteresis(2, 1.0, 0.0)
    play.set_tendon_scale(np.asarray(dead_bands_px))
    dither, setpoint, seen, meas = Dither(SQUARE), np.zeros(2), None, []
    for _ in range(frames):
        observed = m @ play(setpoint) + jitter_px * rng.standard_normal(2)
        if seen is not None:
            dither.observe(observed - seen)
        seen = observed
        setpoint = setpoint + dither.offset_step([0.0, 0.0], 0.6, m)
        got = dither.take_measurement()
        if got is not None and dither.engaged:
            meas.append(got)
    return meas


@pytest.mark.parametrize("dead_bands_px", [(8.0, 30.0)])
def test_square_measures_the_plants_column_directions_past_any_dead_band(dead_bands_px):
    # a sheared plant: columns 70 deg apart, gains 0.7 and 0.5
    m = rotation_matrix(1.9) @ np.array([[0.7, 0.5 * math.cos(1.22)], [0.0, 0.5 * math.sin(1.22)]])
    meas = _open_loop_columns(m, dead_bands_px, jitter_px=0.3)[5:]
    assert len(meas) >= 20
    for j in range(2):
        truth = math.atan2(m[1, j], m[0, j])
        angles = np.array([math.atan2(x.columns[1, j], x.columns[0, j]) for x in meas])
        err = np.degrees(np.angle(np.exp(1j * (angles - truth))))
        # each measurement's own variance says how far off it is ...
        sd = np.degrees([math.sqrt(x.variance[j]) / np.linalg.norm(x.columns[:, j]) for x in meas])
        rms_sd = float(np.sqrt(np.mean(sd**2)))
        assert np.sqrt(np.mean(err**2)) < 1.5 * rms_sd
        # ... and the dead bands do not bias them (3 standard errors of the mean)
        assert abs(np.mean(err)) < 3.0 * rms_sd / math.sqrt(len(meas))


@pytest.mark.parametrize(
    ("widths_px", "hysteresis_px", "gain"),
    [((24.0, 30.0), 13.0, 0.68), ((40.0, 52.0), 21.0, 0.5)],
)
@pytest.mark.parametrize("seed", [0])
def test_square_keeps_the_true_tip_within_one_px(widths_px, hysteresis_px, gain, seed):
    # one-bend's and two-bend's dead bands and hysteresis ramps in px of command, the
    # observed tip jittering 0.35 px per axis as the hunting makes it (without a dead
    # band, gain 0.9, the loop's own answer to the jitter takes it to 1.3 px: not met)
    # the loop: benchmarks/dither_bound.py's toy_loop (a proportional loop through
    # gain * P(set-point), a first target and, later, a second: a restart)
    worst, dither = BOUND.toy_loop(widths_px, hysteresis_px, gain, SQUARE, seed, jitter_px=0.35)
    assert np.all(np.isfinite(worst))  # both targets reached within 0.5 px
    assert max(worst) <= 1.0
    assert dither.engaged  # and it does move the tip past the dead bands


def test_auto_ignores_a_dither_measurement_its_noise_does_not_explain():
    est = make_estimator("auto", theta0_rad=0.3, dither_gate=3.0)
    est._var_psi = 1e-4
    m = 0.6 * rotation_matrix(-1.5)  # 100 deg away from the estimate
    pairs = est._square_pairs(_measurement(m, variance=1e-4))
    assert not any(est._fuse(p) for p in est._grouped(est._dither_directions(pairs)))
    assert est.theta_hat_rad == pytest.approx(0.3)
    near = 0.6 * rotation_matrix(-0.35)
    pairs = est._square_pairs(_measurement(near, variance=1e-4))
    assert any(est._fuse(p) for p in est._grouped(est._dither_directions(pairs)))
    assert est.theta_hat_rad != pytest.approx(0.3)


def _measurement(m, variance):
    from continuum_servo.excitation import SquareMeasurement

    return SquareMeasurement(0.05 * m, np.full(2, variance * 0.05**2), 0.1, 8.0, 60, 80.0)


def test_the_square_dither_is_an_option_the_circle_the_default():
    est = make_estimator("auto", dither={"shape": "square", "period_frames": 48})
    assert isinstance(est.dither, Dither) and est.dither.params.shape == "square"
    assert make_estimator("auto").params.dither.shape == "circle"
    with pytest.raises(Exception, match="settle_frames"):
        make_estimator("auto", dither={"shape": "square", "period_frames": 16})
