"""``auto``'s dither measurement with its lag fitted, and its roll rate.

A dither measurement's columns are the plant's directions shrunk by each tendon pair's
dead band; read as directions (``dither_direction_angle``) the better-excited pair
decides and the shrunk lengths do not enter. Fitted with the per-frame command beside
the positions (``dither_fit="position_lag"``) a lag of the tip behind the command is
not left in the map when the two cycles' amplitudes differ (the dither adapts them after
every cycle). A constant-velocity state follows a roll that creeps at a steady rate,
where the random walk alone lags.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.correction import MeasurementWindow, dither_direction_angle
from continuum_servo.geometry import polar_parts, rotation_matrix, wrap_angle


@pytest.mark.parametrize("psi_deg", [-170.0, -60.0, 0.0, 100.0])
def test_direction_angle_ignores_the_dead_bands_lengths(psi_deg):
    # M D with D = diag(0.02, 0.06): the columns keep M's directions; noise-free, the
    # angle is M's rotation exactly, the lag's columns agree, and the weight goes to the
    # better-excited column (variance 1 / sum of the two columns' signal-to-noise)
    psi = math.radians(psi_deg)
    m_d = 0.5 * rotation_matrix(psi) @ np.diag([0.02, 0.06])
    lag = -0.5 * rotation_matrix(psi) @ np.diag([0.03, 0.02])
    var = np.full(2, 1e-6)
    angle, angle_var = dither_direction_angle(m_d, var)
    assert abs(wrap_angle(angle - psi)) < 1e-9
    assert angle_var == pytest.approx(1.0 / (0.01**2 / 1e-6 + 0.03**2 / 1e-6 - 4.0))
    angle_q, _ = dither_direction_angle(m_d, var, lag, var)
    assert abs(wrap_angle(angle_q - psi)) < 1e-9


def test_direction_angle_drops_a_column_within_its_noise():
    # column 1 is noise (its power below its variance's share) pointing 95 deg off:
    # only column 2 counts, where the polar rotation of the same map is pulled off
    psi = math.radians(40.0)
    col2 = 0.05 * (rotation_matrix(psi) @ np.array([0.0, 1.0]))
    m_d = np.column_stack([[-0.003, 0.003], col2])
    var = np.array([1e-5, 1e-5])
    angle, angle_var = dither_direction_angle(m_d, var)
    assert abs(wrap_angle(angle - psi)) < 1e-9
    assert angle_var == pytest.approx(1.0 / (0.05**2 / 1e-5 - 2.0))
    assert abs(wrap_angle(polar_parts(m_d)[0] - psi)) > math.radians(4.0)
    assert dither_direction_angle(np.zeros((2, 2)), var) is None


def _dither_pairs(fit: str, amplitudes: tuple[float, float], tau_frames: float):
    """Two dither cycles of opposite sense, cycle amplitudes ``amplitudes``, through
    ``M = 0.4 R(30 deg)`` with a first-order lag of ``tau_frames``, an offset and a
    drift; the window's pairs."""
    m = 0.4 * rotation_matrix(math.radians(30.0))
    win = MeasurementWindow(frames=4, dither_frames=60, dither_fit=fit)
    lagged, d_prev, p_prev, pairs = np.zeros(2), np.zeros(2), np.zeros(2), []
    alpha = 1.0 - math.exp(-1.0 / tau_frames)
    for k in range(-59, 61):  # two cycles before the window: the lag's start transient
        phi = 2 * math.pi * k / 30
        amp, sense = (amplitudes[0], 1.0) if k <= 30 else (amplitudes[1], -1.0)
        sense = -sense if -29 <= k <= 0 else sense
        d = amp * np.array([math.cos(phi), sense * math.sin(phi)])
        lagged = lagged + alpha * (d - lagged)
        p = m @ lagged + np.array([0.3, -0.2]) + 0.01 * k * np.array([1.0, 0.5])
        if k >= 1:
            pairs += win.add(d - d_prev, p - p_prev, True)
        d_prev, p_prev = d, p
    assert len(pairs) == 2
    return pairs


def test_lag_fit_reads_the_rotation_where_the_cycles_amplitudes_differ():
    # a lag of 3 frames (32 deg of phase at 1 Hz) and cycles of 10 and 14 px: the
    # positions' fit without the lag reads the rotation 7.5 deg off, with it within
    # 0.4 deg (a first-order lag is more than its first derivative)
    psi = math.radians(30.0)
    plain = _dither_pairs("position", (10.0, 14.0), 3.0)
    c = np.array([w.command_px for w in plain]).T
    v = np.array([w.flow_px for w in plain]).T
    plain_err = abs(wrap_angle(polar_parts(v @ np.linalg.inv(c))[0] - psi))
    lag = _dither_pairs("position_lag", (10.0, 14.0), 3.0)
    assert lag[0].angle_rad is not None and lag[0].angle_var_rad2 is not None
    assert abs(wrap_angle(lag[0].angle_rad - psi)) < math.radians(0.5)
    assert plain_err > math.radians(5.0)
    # equal amplitudes: the senses cancel the lag, both fits read it
    same = _dither_pairs("position", (12.0, 12.0), 3.0)
    c = np.array([w.command_px for w in same]).T
    v = np.array([w.flow_px for w in same]).T
    assert abs(wrap_angle(polar_parts(v @ np.linalg.inv(c))[0] - psi)) < math.radians(0.2)


def _creeping_roll_error_deg(rate_deg_per_s: float, seed: int, **params) -> tuple[float, float]:
    """``auto`` on ``v = 0.6 R(psi(t)) c`` with ``psi`` creeping, open loop: a first
    approach of 60 frames of 3 px moves, then one 4-frame window of 1 px moves every 60
    frames (a dither measurement's rhythm), flow noise 0.1 px; its final error (deg) and
    learnt rate (deg/s at 30 fps)."""
    rng = np.random.default_rng(seed)
    est = make_estimator("auto", excitation=False, **params)
    psi0 = math.radians(50.0)
    frames = 70 * 30
    for k in range(frames):
        psi = psi0 + math.radians(rate_deg_per_s) * k / 30.0
        moving = k < 60 or k % 60 < 4
        direction = rng.standard_normal(2)
        step = (3.0 if k < 60 else 1.0) if moving else 0.0
        c = step * direction / np.linalg.norm(direction)
        v = 0.6 * rotation_matrix(psi) @ c + 0.1 * rng.standard_normal(2)
        est.update(command_px=c, flow_px=v)
    est.correct([0.0, 0.0])
    err = wrap_angle(est.theta_hat_rad + psi)
    return math.degrees(err), math.degrees(est.rate_rad_per_frame) * 30.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_follows_a_creeping_roll_by_its_rate(seed):
    # 0.5 deg/s for 70 s: with the rate state the final error is within 2 deg and the
    # learnt rate within 0.1 deg/s; the random walk alone (the same windows) lags by more
    err, rate = _creeping_roll_error_deg(0.5, seed)
    assert abs(err) < 2.0
    assert rate == pytest.approx(0.5, abs=0.1)
    err_walk, rate_walk = _creeping_roll_error_deg(0.5, seed, rate_p0_rad_per_frame=None)
    assert rate_walk == 0.0
    assert abs(err_walk) > abs(err) + 1.0


@pytest.mark.parametrize("seed", [0, 1])
def test_auto_learns_no_rate_from_a_still_roll(seed):
    err, rate = _creeping_roll_error_deg(0.0, seed)
    assert abs(err) < 2.0
    assert abs(rate) < 0.05
