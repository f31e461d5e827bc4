"""Closed loop of the gain-compensating estimators on rendered frames, ideal environments.

No friction, backlash, roll creep or motor hunting (image noise kept), so what is tested
is the method: for rolls across the whole circle every new estimator centres the target
and learns the correction the simulator's probe measures (the rotation of the polar
decomposition of the true ``M``); ``affine`` also learns a gain of 0.5 (and the loop
then runs at its designed pace, faster than the rotation-only IIR filter, which the
gain slows down) and an anisotropy of 2:1; the dither, on by default, keeps the tip
within 1 px of where it rests.
"""

import math
from functools import cache

import numpy as np
import pytest

from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.trial import TrialConfig, TrialRecord, run_trial
from continuum_servo.sim import PHYSICS, Environment, FrictionConfig


def ideal_environment(roll_deg: float, *, gain: float = 1.0, anisotropy: float = 0.0):
    """No friction effects, hunting or creep; ``gain`` by the capstan's ``mu``."""
    mu = -math.log(gain) / math.radians(PHYSICS.residual_wrap_deg)
    return Environment(
        name=f"ideal-roll{roll_deg:g}",
        roll_deg=roll_deg,
        roll_drift_deg_per_s=0.0,
        anisotropy=anisotropy,
        friction=FrictionConfig(mu=mu, backlash_mm=0.0, hysteresis_mm=0.0),
        robot={"hunting_mm": 0.0},
    )


# A trial's length only sets its number of frames: a shorter trial is, bit for bit, the
# first frames of a longer one. Each test's trials run the shortest length from which
# every one of its assertions held at every longer prefix up to 10 s (measured), plus a
# margin of 1.4 s or more. With the 11 px single-call tracker: converged and learnt
# from 5.03 s on (worst roll: auto at 170 deg; 6.5 s), the dither's 3 s tail from
# 6.43 s (8 s; the converging test reuses those three trials). With the tracker before
# it: the affine-vs-IIR pace under half gain from 7.2 s (9 s; 6.0 s at -60 deg with
# this one), the anisotropy from 3.0 s (4.5 s).
CONVERGE_SECONDS = 6.5
SECONDS = 8.0
HALF_GAIN_SECONDS = 9.0
ANISOTROPY_SECONDS = 4.5


@cache
def _trial(
    estimator: str,
    roll_deg: float,
    gain: float = 1.0,
    anisotropy: float = 0.0,
    seconds: float = SECONDS,
) -> TrialRecord:
    env = ideal_environment(roll_deg, gain=gain, anisotropy=anisotropy)
    return run_trial(
        TrialConfig(
            env=env,
            estimator=estimator,
            alpha=0.95 if estimator == "iir" else None,
            seconds=seconds,
            seed=int(abs(roll_deg)) + 17,
        )
    )


def _final_error_deg(rec: TrialRecord) -> float:
    """Signed, wrapped ``theta_hat - (-true rotation)`` at the last frame, degrees."""
    err = rec.theta_hat_rad[-1] + rec.true_rotation_rad[-1]
    return math.degrees((err + math.pi) % (2 * math.pi) - math.pi)


def _true_polar(rec: TrialRecord) -> tuple[float, float]:
    s = np.linalg.svd(rec.true_matrix[-1], compute_uv=False)
    return float(math.sqrt(s[0] * s[1])), float(s[0] / s[1])


ROLLS = {
    "vector": (-170.0, -60.0, 75.0, 150.0),
    "affine": (-120.0, 20.0, 110.0, 175.0),
    "auto": (-150.0, -30.0, 45.0, 170.0),
}


@pytest.mark.parametrize(
    ("estimator", "roll_deg"), [(e, r) for e, rolls in ROLLS.items() for r in rolls]
)
def test_converges_and_learns_the_true_correction(estimator, roll_deg):
    # the dither test's roll: its longer trial, computed once for both tests
    seconds = SECONDS if roll_deg == ROLLS[estimator][1] else CONVERGE_SECONDS
    rec = _trial(estimator, roll_deg, seconds=seconds)
    outcome = classify_trial(rec.t_s, rec.target_px, rec.centre_px)
    assert outcome.outcome == "converged"
    assert rec.true_distance_px[-1] < 3.0
    assert abs(_final_error_deg(rec)) < 8.0
    scale, _ = _true_polar(rec)
    assert rec.scale_hat[-1] == pytest.approx(scale, rel=0.25)


@pytest.mark.parametrize("roll_deg", [-60.0, 140.0])
def test_affine_undoes_a_gain_of_one_half(roll_deg):
    rec = _trial("affine", roll_deg, gain=0.5, seconds=HALF_GAIN_SECONDS)
    iir = _trial("iir", roll_deg, gain=0.5, seconds=HALF_GAIN_SECONDS)
    scale, _ = _true_polar(rec)
    assert scale == pytest.approx(0.5, rel=0.1)  # the probe sees the capstan gain
    assert rec.scale_hat[-1] == pytest.approx(scale, rel=0.1)
    assert abs(_final_error_deg(rec)) < 8.0
    t_affine = classify_trial(rec.t_s, rec.target_px, rec.centre_px).time_to_converge_s
    t_iir = classify_trial(iir.t_s, iir.target_px, iir.centre_px).time_to_converge_s
    # the rotation-only loop runs at half speed; the gain-compensated one does not
    assert t_affine is not None and t_iir is not None
    assert t_affine < 0.75 * t_iir


@pytest.mark.parametrize("roll_deg", [-60.0, 140.0])
def test_affine_learns_an_anisotropy_of_two(roll_deg):
    # tendon gains 1 + a cos 2 beta with a = 1/3: the pairs differ by 2:1
    rec = _trial("affine", roll_deg, anisotropy=1.0 / 3.0, seconds=ANISOTROPY_SECONDS)
    _, aniso = _true_polar(rec)
    assert aniso == pytest.approx(2.0, rel=0.1)
    assert rec.anisotropy_hat[-1] > 1.5
    assert rec.true_distance_px[-1] < 3.0
    assert abs(_final_error_deg(rec)) < 8.0


@pytest.mark.parametrize("estimator", ["vector", "affine", "auto"])
def test_dither_keeps_the_resting_tip_within_one_px(estimator):
    rec = _trial(estimator, ROLLS[estimator][1], seconds=SECONDS)
    tail = rec.t_s > rec.t_s[-1] - 3.0
    true = rec.true_target_px[tail]
    rest = np.median(true, axis=0)
    assert np.max(np.linalg.norm(true - rest, axis=1)) <= 1.0
    # and it does excite: the command keeps moving after convergence
    assert np.median(np.linalg.norm(rec.command_px[tail], axis=1)) > 0.05
