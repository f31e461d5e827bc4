"""``auto`` after convergence: the dither's engagement holds, and its measurements teach.

The dither's amplitude loop holds each axis's excursion at ``E*`` (0.5 px), only a
little above the engagement test's floor (three times the lock-in's noise), so a test
without a lower release reads the loop's own regulation noise and flickers; ``auto``
releases at 1.5 times the floor. A dither measurement fitted on positions has its
signal above its noise at that size, where the per-frame flows' fit does not.
Plants here: each command axis through a play operator (the tendons' backlash) at a
gain, the tip's jitter white in position, from seeded generators.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.correction import MeasurementWindow
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.geometry import rotation_matrix, wrap_angle
from continuum_servo.sim.plant import PlayHysteresis


def _engaged_per_cycle(dither: Dither, seed: int, jitter_px: float = 0.5) -> np.ndarray:
    """``dither.engaged`` after each of 90 cycles about a set-point at 0, through a 16 px
    dead band at gain 0.7, the tip jittering ``jitter_px`` rms per axis (white)."""
    rng, play = np.random.default_rng(seed), PlayHysteresis(2, 16.0, 0.0)
    command, tip, flow, engaged = np.zeros(2), np.zeros(2), np.zeros(2), []
    period = dither.params.period_frames
    for k in range(90 * period):
        dither.observe(flow)
        command = command + dither.offset_step([0.0, 0.0], 0.7)
        new_tip = 0.7 * play(command) + jitter_px * rng.standard_normal(2)
        flow, tip = new_tip - tip, new_tip
        if (k + 1) % period == 0:
            engaged.append(dither.engaged)
    return np.array(engaged)


def _after_first_engagement(engaged: np.ndarray) -> np.ndarray:
    on = np.flatnonzero(engaged)
    assert len(on), "never engaged"
    return engaged[on[0] :].astype(int)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_dither_stays_engaged_once_past_the_dead_band(seed):
    engaged = _after_first_engagement(_engaged_per_cycle(make_estimator("auto").dither, seed))
    assert engaged.mean() >= 0.6
    assert np.count_nonzero(np.diff(engaged)) <= 4


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_without_a_release_the_engagement_test_flickers(seed):
    # the cause, shown: the same plant and seed, the test at one factor only
    engaged = _after_first_engagement(_engaged_per_cycle(Dither(DitherParams()), seed))
    assert engaged.mean() <= 0.4
    assert np.count_nonzero(np.diff(engaged)) >= 8


def test_release_factor_above_the_engaging_one_is_refused():
    with pytest.raises(ValueError, match="release_noise_factor"):
        DitherParams(engage_noise_factor=2.0, release_noise_factor=2.5)


def test_position_fit_recovers_the_map_beside_an_offset_and_a_drift():
    # P_k = M D_k + b + delta k exactly: the fit returns M (to rounding)
    m = np.array([[0.03, -0.02], [0.01, 0.04]])
    win = MeasurementWindow(frames=4, dither_frames=60, dither_fit="position")
    d_prev, p_prev, pairs = np.zeros(2), np.array([0.3, -0.2]), []
    for k in range(1, 61):
        phi = 2 * math.pi * k / 30
        d = 10.0 * np.array([math.cos(phi), (1 if k <= 30 else -1) * math.sin(phi)])
        p = m @ d + np.array([0.3, -0.2]) + 0.01 * k * np.array([1.0, 0.5])
        pairs += win.add(d - d_prev, p - p_prev, True)
        d_prev, p_prev = d, p
    assert len(pairs) == 2
    c = np.array([w.command_px for w in pairs]).T
    v = np.array([w.flow_px for w in pairs]).T
    np.testing.assert_allclose(v @ np.linalg.inv(c), m, atol=1e-9)
    assert pairs[0].noise_px2 == pytest.approx(0.0, abs=1e-12)


def _dither_angle_errors_deg(fit: str, seed: int, n: int = 40) -> np.ndarray:
    """Angle errors of ``n`` dither measurements of a 0.5 px circle in 0.3 px jitter."""
    m = (0.5 / 10.0) * rotation_matrix(0.8)
    rng, out = np.random.default_rng(seed), []
    win = MeasurementWindow(frames=4, dither_frames=60, dither_fit=fit)
    for _ in range(n):
        d_prev, p_prev, pairs = np.zeros(2), np.zeros(2), []
        for k in range(1, 61):
            phi = 2 * math.pi * k / 30
            d = 10.0 * np.array([math.cos(phi), (1 if k <= 30 else -1) * math.sin(phi)])
            p = m @ d + 0.5 * rng.standard_normal(2)
            pairs += win.add(d - d_prev, p - p_prev, True)
            d_prev, p_prev = d, p
        c = sum(complex(*w.command_px).conjugate() * complex(*w.flow_px) for w in pairs)
        out.append(math.degrees(wrap_angle(np.angle(c) - 0.8)))
    return np.array(out)


def test_position_fit_reads_a_half_px_dither_the_flow_fit_cannot():
    pos = _dither_angle_errors_deg("position", seed=4)
    flow = _dither_angle_errors_deg("flow", seed=4)
    assert np.sqrt(np.mean(pos**2)) < 15.0  # ~ 0.5 / (0.5 sqrt 30) rad
    assert np.sqrt(np.mean(flow**2)) > 2.0 * np.sqrt(np.mean(pos**2))


@pytest.mark.parametrize("seed", [0, 1])
def test_auto_follows_a_creeping_roll_at_the_set_point(seed):
    # closed loop at the target: 10 px dead bands, gain 0.6, 0.3 px jitter, the roll
    # creeping 0.1 deg/s for 200 s; after the dither engages the estimate follows it
    rng, play = np.random.default_rng(seed), PlayHysteresis(2, 10.0, 0.0)
    est, fps = make_estimator("auto"), 30
    psi0, rate = 0.6, math.radians(0.1) / fps
    command, tip, flow, errors = np.zeros(2), np.zeros(2), np.zeros(2), []
    theta0 = None
    for k in range(200 * fps):
        psi = psi0 + rate * k
        c = est.correct(-0.05 * tip)
        est.update(command_px=c, flow_px=flow)
        command = command + c
        new_tip = 0.6 * rotation_matrix(psi) @ play(command) + 0.3 * rng.standard_normal(2)
        flow, tip = new_tip - tip, new_tip
        if k == 60 * fps:
            theta0 = est.theta_hat_rad
        errors.append(math.degrees(wrap_angle(est.theta_hat_rad + psi)))
    # the roll moved 14 deg after 60 s; the estimate moved with it
    assert abs(math.degrees(wrap_angle(est.theta_hat_rad - theta0))) > 7.0
    assert abs(errors[-1]) < 7.0


def test_fitted_dither_columns_read_the_maps_polar_rotation():
    # a dither map shrunk 5:1 along one command axis by its dead band, rotated 0.7 rad,
    # measured with unequal amplitudes: the pairs handed on read R(0.7) exactly
    from continuum_servo.correction import WindowPair

    m_d = 0.05 * rotation_matrix(0.7) @ np.diag([1.0, 0.2])
    est = make_estimator("auto", dither_columns="fitted")
    pairs = [
        WindowPair(c, m_d @ c, 10.0, True, 30, 0.02, 0.1)
        for c in (np.array([40.0, 0.0]), np.array([0.0, 9.0]))
    ]
    out = est._dither_directions(pairs)
    assert len(out) == 2 and all(w.dithered for w in out)
    ratio = sum(complex(*w.command_px).conjugate() * complex(*w.flow_px) for w in out)
    assert np.angle(ratio) == pytest.approx(0.7, abs=1e-12)
    total = sum(float(w.command_px @ w.command_px) for w in out)
    assert total == pytest.approx(40.0**2 + 9.0**2)
