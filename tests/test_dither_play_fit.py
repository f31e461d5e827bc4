"""``auto``'s dither measurement through the tendons' dead bands: a play fit along the pairs.

Past the amplitude that just clears a tendon's dead band, the tip follows the dither's
command only near its extremes and holds between them: a play operator's response, not
a linear map with a lag. The amplitude loop changes each axis's amplitude after every
cycle, so a measurement's two cycles differ, and a linear fit with a lag then reads the
rotation degrees off (the sense alternation cancels the lag only for equal cycles);
fitted with the pairs' plays (``dither_fit="position_play"``) it does not. The fit runs
in the tendon pairs' coordinates (``dither_axes="tendons"``), so that each axis's play
is one pair's. Plants here: each pair through a play operator at a gain, the pairs'
image directions ``b_j`` not the image's axes, white jitter, seeded generators.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import damped_pseudo_inverse
from continuum_servo.correction import (
    MeasurementWindow,
    WindowPair,
    periodic_play,
    tendon_pair_axes,
)
from continuum_servo.errors import InputError
from continuum_servo.geometry import rotation_matrix, wrap_angle
from continuum_servo.kinematics import TendonSection, image_jacobian
from continuum_servo.sim.plant import PlayHysteresis


def test_a_command_along_a_pair_axis_moves_that_pair_alone():
    # at a bent pose the model J's pair directions are not the image axes; J^+ of each
    # axis moves tendons j and j + 2 antagonistically and the other pair not at all
    section, camera = TendonSection(), PinholeCamera()
    q = np.array([0.3, -0.2, -0.3, 0.2])
    jac = image_jacobian(q, section, camera, pixel=camera.centre_px + np.array([30.0, -20.0]))
    axes = tendon_pair_axes(jac)
    assert axes is not None
    assert np.allclose(np.linalg.norm(axes, axis=0), 1.0)
    for j in range(2):
        dq = damped_pseudo_inverse(jac, 0.0) @ axes[:, j]
        assert dq[j] == pytest.approx(-dq[j + 2], rel=1e-9)
        assert max(abs(dq[1 - j]), abs(dq[3 - j])) < 1e-9 * abs(dq[j])


def test_pair_axes_need_a_four_tendon_jacobian_with_distinct_pairs():
    assert tendon_pair_axes(None) is None
    assert tendon_pair_axes(np.ones((2, 3))) is None
    assert tendon_pair_axes(np.array([[1.0, 0, -1, 0], [0, np.nan, 0, -1]])) is None
    # both pairs along one image direction: no basis
    assert tendon_pair_axes(np.array([[1.0, 1.0, -1.0, -1.0], [0.0, 0.01, 0.0, -0.01]])) is None


def test_periodic_play_is_the_steady_state_of_a_drifting_periodic_input():
    # two periods of 20 cos + a drift, through a play of half-width 17: the same output
    # as a play that has run for five periods before the window
    k = np.arange(-150, 60)
    x = 20.0 * np.cos(2 * math.pi * k / 30) + 0.05 * k
    play, y_ref = PlayHysteresis(1, 34.0, 0.0), []
    for xk in x:
        y_ref.append(float(play(np.array([xk]))[0]))
    window = x[150:]
    assert np.allclose(periodic_play(window, 17.0), y_ref[150:], atol=1e-9)
    assert np.array_equal(periodic_play(window, 0.0), window)


def _dither_angle_errors(fit: str, seed: int, grow: float, frac: float) -> np.ndarray:
    """Each dither measurement's angle error (deg) through per-pair plays of half-width
    ``frac`` times the axis's amplitude, every other cycle ``1 + grow`` times larger;
    the pairs' directions at 0 and 96 deg, ``M = 0.5 R(40 deg)``, 0.1 px of jitter."""
    rng = np.random.default_rng(seed)
    psi, amp = math.radians(40.0), np.array([20.0, 24.0])
    b = np.column_stack([[1.0, 0.0], [math.cos(math.radians(96)), math.sin(math.radians(96))]])
    play = PlayHysteresis(2, 1.0, 0.0)
    play.half_widths_mm = (frac * amp)[:, None]
    win = MeasurementWindow(frames=4, dither_frames=60, dither_fit=fit)
    w_prev, tip_prev, errors = np.zeros(2), np.zeros(2), []
    for k in range(1, 60 * 20 + 1):
        phi = 2 * math.pi * k / 30
        cycle = (k - 1) // 30
        scale = 1.0 + grow * (cycle % 2)
        w = (
            scale
            * amp
            * np.array([math.cos(phi), (1.0 if cycle % 2 == 0 else -1.0) * math.sin(phi)])
        )
        tip = 0.5 * rotation_matrix(psi) @ b @ play(w) + 0.1 * rng.standard_normal(2)
        pairs = win.add(b @ (w - w_prev), tip - tip_prev, True, axes=b)
        w_prev, tip_prev = w, tip
        if pairs and k > 60:
            assert pairs[0].angle_rad is not None
            errors.append(math.degrees(wrap_angle(pairs[0].angle_rad - psi)))
    return np.array(errors)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(("grow", "frac"), [(0.05, 0.9), (-0.05, 0.9), (0.05, 0.95)])
def test_play_fit_reads_the_rotation_where_the_lag_fit_does_not(seed, grow, frac):
    # cycles 5 % apart through plays that pass the last 5 to 10 % of the amplitude:
    # the lag fit's mean error over 19 measurements is 2 to 6 deg, the play fit's
    # within 0.5 deg, and its scatter no larger
    lag = _dither_angle_errors("position_lag", seed, grow, frac)
    play = _dither_angle_errors("position_play", seed, grow, frac)
    assert len(lag) == len(play) == 19
    assert abs(lag.mean()) > 1.5
    assert abs(play.mean()) < 0.5
    assert play.std() <= lag.std()


def test_play_fit_keeps_a_linear_plant_linear():
    # no dead band (frac 0): the fit is the linear map's, within 0.3 deg
    err = _dither_angle_errors("position_play", 0, 0.05, 0.0)
    assert abs(err.mean()) < 0.3


def test_auto_fits_each_dithered_command_along_the_pairs_of_its_j():
    # the dither runs along the image axes; each dithered command's fit axes are the
    # pairs' directions of the J it was handed to (the image axes without a usable J)
    b1 = np.array([math.cos(math.radians(96)), math.sin(math.radians(96))])
    jac = 100.0 * np.column_stack([[1.0, 0.0], b1, [-1.0, 0.0], -b1])
    est = make_estimator("auto")
    assert (est.params.dither_fit, est.params.dither_axes) == ("position_play", "tendons")
    image = make_estimator("auto", dither_axes="image")
    c, c_image = est.correct(np.zeros(2), jacobian=jac), image.correct(np.zeros(2))
    assert np.array_equal(c, c_image)  # the same dither
    assert np.allclose(est._axes_last, np.column_stack([[1.0, 0.0], b1]))
    est.correct(np.zeros(2), jacobian=np.ones((2, 3)))
    assert np.array_equal(est._axes_last, np.eye(2))
    assert image._axes_last is None


@pytest.mark.parametrize("dither_rate", [True, False])
def test_dither_rate_false_leaves_the_rate_to_the_moves(dither_rate):
    # a dither measurement 0.3 rad off, 600 frames after the start: with dither_rate it
    # moves both psi and omega (the rate's prior makes a 20 s gap worth degrees),
    # without (the default) psi alone
    est = make_estimator("auto", excitation=False, dither_rate=dither_rate)
    pair = WindowPair(
        np.array([5.0, 0.0]),
        np.array([2.0, 1.0]),
        10.0,
        True,
        30,
        angle_rad=0.3,
        angle_var_rad2=1e-3,
    )
    for _ in range(600):  # frames that fuse nothing: the rate's clock runs
        est.update(command_px=np.zeros(2), flow_px=np.zeros(2))
    assert est._fuse(pair)
    assert (est.rate_rad_per_frame != 0.0) is dither_rate
    assert est.theta_hat_rad == pytest.approx(-0.3, abs=0.01)


def test_tendon_axes_need_a_fit_that_reads_directions():
    with pytest.raises(InputError, match="dither_axes"):
        make_estimator("auto", dither_axes="tendons", dither_fit="position")
    with pytest.raises(InputError, match="dither_axes"):
        make_estimator("vector", dither_axes="tendons")
