"""The circle's amplitude searched through a dead band with the lock-in's noise taken out.

Inside a band the tip does not move, and the excursion the amplitude is adapted from is
the tracker's noise: white noise of rms ``sigma`` per axis gives the lock-in amplitude
an rms of ``n = 2 sigma / sqrt(N)`` (0.22 px for 0.6 px of jitter over 30 frames),
which reads between ``E* / 3`` and ``E*`` in many cycles, where the amplitude takes the
Newton step ``(E* - E) / (2 s)`` instead of the growth step. With ``debias_noise`` the
amplitude is adapted from ``sqrt(max(E^2 - n^2, 0))``. Plant: a proportional loop
through a sharp play per axis (half-width 10 px of command, gain 0.68), the observed
tip jittering, the true tip not; the loop settles first, then the dither runs
(`dither_loop.py`). Without jitter the amplitude grows from ``E* / s = 0.74`` px by
``min(A / 5, 1)`` a cycle (16 steps to 10 px) and reaches the band's edge after 18
cycles, with ``debias_noise`` or without (measured; ``n`` is then the loop's own
residual, near 0). With 0.6 px of jitter it did not within 45 cycles as read (seeds 0
to 2), and after 22 to 36 debiased.
"""

from __future__ import annotations

import numpy as np
import pytest

from continuum_servo.correction import AutoParams
from dither_loop import settled_dither_loop

# auto's dither with the session 11 options off (each test names the ones it turns on)
OFF = {"centre_circle": False, "start_band_fraction": None, "debias_noise": False}
GAIN = 0.68
HALF_WIDTH_PX = 10.0
TARGET_PX = np.array([30.0, 24.0])
SETTLED = 300
CYCLES = 45


def _cycles_to_band_edge(seed: int, jitter_px: float, **options: object) -> int | None:
    """Cycles of the dither until both amplitudes reach the band's half-width (None:
    not within ``CYCLES``)."""
    params = AutoParams().dither.model_copy(update={**OFF, **options})
    loop = settled_dither_loop(
        params, SETTLED + CYCLES * params.period_frames, gain=GAIN,
        half_width_px=HALF_WIDTH_PX, target_px=TARGET_PX, settled=SETTLED,
        jitter_px=jitter_px, seed=seed,
    )  # fmt: skip
    for k, _, dither in loop:
        done = k >= SETTLED and (k - SETTLED + 1) % params.period_frames == 0
        if done and np.min(dither.amplitude_px) >= HALF_WIDTH_PX:
            return (k - SETTLED + 1) // params.period_frames
    return None


def test_without_jitter_the_search_takes_the_growth_steps_either_way():
    assert _cycles_to_band_edge(0, 0.0) == 18
    assert _cycles_to_band_edge(0, 0.0, debias_noise=True) == 18


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_debiased_the_search_through_a_band_is_not_held_by_the_jitter(seed):
    debiased = _cycles_to_band_edge(seed, 0.6, debias_noise=True)
    as_read = _cycles_to_band_edge(seed, 0.6)
    assert debiased is not None and debiased <= 40
    assert as_read is None or as_read > debiased + 10
