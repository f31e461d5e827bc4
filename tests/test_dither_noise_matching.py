"""``auto`` matches its dither measurements' noise to their innovations.

A dither measurement brings its own angle variance from its fit (``R_fit``), which
counts only what the fit's residuals see; ``auto`` scales it, ``R = lambda R_fit``,
``lambda >= 1`` by covariance matching of the innovations (``dither_noise_memory``).
Fed measurements of a still angle whose true noise is twice the standard deviation the
fit claims, ``lambda`` settles near 4; with an honest fit it stays near its floor of 1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from continuum_servo.correction import WindowPair, make_correction_estimator
from continuum_servo.errors import InputError


def _dither_run(sd_true_deg: float, sd_fit_deg: float, seed: int, **params):
    """250 dither measurements of a still angle of 40 deg, one every 30 frames, noise
    ``sd_true_deg`` against a fitted ``sd_fit_deg``; the mean ``lambda`` over the last
    150."""
    rng = np.random.default_rng(seed)
    est = make_correction_estimator("auto", excitation=False, **params)
    psi = math.radians(40.0)
    scales = []
    for _ in range(250):
        for _ in range(30):  # the frames between two measurements (the rate's clock)
            est.update(command_px=[0.0, 0.0], flow_px=[0.0, 0.0])
        angle = psi + math.radians(sd_true_deg) * rng.standard_normal()
        pair = WindowPair(
            np.array([2.0, 0.0]),
            np.array([0.1, 0.0]),
            4.0,
            True,
            30,
            0.05,
            0.01,
            angle_rad=angle,
            angle_var_rad2=math.radians(sd_fit_deg) ** 2,
        )
        est._fuse(pair)
        scales.append(est.noise["dither_noise_scale"])
    return float(np.mean(scales[100:]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dither_noise_scale_matches_an_overconfident_fit(seed):
    assert 2.5 < _dither_run(12.0, 6.0, seed) < 5.5  # (12 / 6)^2 = 4
    assert _dither_run(12.0, 6.0, seed, dither_noise_memory=None) == 1.0


@pytest.mark.parametrize("seed", [0, 1])
def test_dither_noise_scale_stays_near_one_for_an_honest_fit(seed):
    assert 1.0 <= _dither_run(6.0, 6.0, seed) < 1.5


@pytest.mark.parametrize(
    ("key", "value"), [("dither_noise_memory", 0), ("dither_noise_scale_max", 0.5)]
)
def test_dither_noise_parameters_are_validated(key, value):
    with pytest.raises(InputError, match=key):
        make_correction_estimator("auto", **{key: value})
