"""The dither's warm-up (``DitherParams.warm_up_cycles``): no measurement spans it.

A dither measurement is fitted with the plays in their periodic state; the first run's
first cycles are not in it: the amplitude, not adapted yet (wide with
``start_band_fraction``), steps out from the set-point and takes the plays up. On
``tests/test_take_up.py``'s loop (a play per tendon with one-bend's unequal tendons, the
observed tip jittering 0.35 px, 12 s) session 11's candidate (the early, centred,
debiased start and the rate taught by the readings) fuses one measurement in 12 s, at
4.8 s, over the run's first two cycles, read 10 deg off with a fit claiming 2.7; it sets
the estimate 4 deg off and teaches a rate of 0.19 deg/s, which carries it to -5.35 deg at
roll -150 (docs/results.md, "Session 12"). With the first measurement's two cycles as the
warm-up, none is fused over them.
"""

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.excitation import Dither, DitherParams
from test_take_up import BENDS, _Pairs, _servo

# session 11's candidate: the early, centred, debiased start, the rate taught by readings
CANDIDATE = {"centre_circle": True, "start_band_fraction": 0.4, "debias_noise": True}
ROLLS_DEG = (-150.0, -60.0, 30.0, 120.0, 170.0)


def _steady_per_cycle(params: DitherParams, cycles: int, stop_after: int | None = None):
    """``Dither.steady`` after each cycle of a dither run about a still tip (the run
    interrupted for one frame after ``stop_after`` cycles)."""
    dither, out = Dither(params), []
    period = params.period_frames
    for k in range(cycles * period):
        if stop_after is not None and k == stop_after * period:
            dither.offset_step([10.0, 0.0], 0.7)  # |u| above on_below_px: the run stops
        dither.observe([0.0, 0.0])
        dither.offset_step([0.0, 0.0], 0.7)
        if (k + 1) % period == 0:
            out.append(dither.steady)
    return out


def test_steady_after_the_warm_up_and_the_measurement_that_follows_it():
    # warm-up 2: the measurement over cycles 1-2 is not steady, the one over 3-4 is
    assert _steady_per_cycle(DitherParams(warm_up_cycles=2), 6) == [False] * 3 + [True] * 3
    assert _steady_per_cycle(DitherParams(), 3) == [True] * 3  # 0: always


def test_a_later_run_keeps_the_adapted_amplitude_and_needs_no_warm_up():
    steady = _steady_per_cycle(DitherParams(warm_up_cycles=2), 8, stop_after=5)
    assert steady[3:] == [True] * 5  # the second run, from cycle 6 on, stays steady


def _error_deg(bend: str, roll_deg: float, seed: int, **dither: object) -> float:
    widths, ramp, gain = BENDS[bend]
    est = make_estimator("auto", dither_rate=True, dither={**CANDIDATE, **dither})
    return _servo(est, _Pairs(math.radians(roll_deg), gain, widths, ramp), seed)


def test_without_the_warm_up_the_first_measurement_sets_the_candidate_back():
    # the cause, shown: roll -150 on one-bend's tendons, 12 s
    assert abs(_error_deg("one-bend", -150.0, 0)) > 5.0


@pytest.mark.parametrize("bend", sorted(BENDS))
def test_with_the_warm_up_the_candidate_learns_past_the_dead_bands(bend):
    # test_take_up.py's property (within 4 deg at five rolls), for the candidate
    errors = [_error_deg(bend, r, seed, warm_up_cycles=2) for seed, r in enumerate(ROLLS_DEG)]
    assert np.max(np.abs(errors)) <= 4.0


def test_warm_up_cycles_is_validated():
    with pytest.raises(ValueError, match="warm_up_cycles"):
        DitherParams(warm_up_cycles=-1)
