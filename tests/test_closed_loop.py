"""Closed loop on rendered frames: simulator -> KLT tracker and marker detector -> controller.

Every trial renders the endoscope view, tracks features and detects the marker in the
pixels; nothing hands the controller a vector shortcut. The ideal environment has no
friction, backlash, hysteresis, roll creep or motor hunting and a given actuation roll
``psi`` (image noise stays on), so what is tested is the method, not friction.

Outcomes checked against the theory (docs/method.md):

- with the circular IIR (alpha 0.9) ``theta_hat -> -psi`` for any roll and the target
  is centred;
- without correction the loop converges for ``|psi| < 90`` deg and fails beyond;
- the paper's unsigned ``acos`` converges to ``+|psi|``: right for ``psi < 0``, a
  doubled mismatch for ``psi > 0``;
- the paper's literal modular average fails near 180 deg, the circular form does not;
- once ``theta_hat`` has converged the distance to the centre decreases every frame;
- the Broyden Jacobian alone converges where the uncorrected model fails;
- the full Kalman filter (gain on the innovation) converges within a few frames.
"""

import math
from functools import cache

import numpy as np
import pytest

from continuum_servo.experiments.trial import TrialConfig, TrialRecord, run_trial
from continuum_servo.logs import step_row, trial_csv_columns
from continuum_servo.sim import Environment, FrictionConfig

DEG = math.pi / 180.0
# A trial's length only sets its number of frames, so a shorter trial is the first frames
# of a longer one. Every assertion below held for every prefix from 2.8 s (84 frames, the
# slowest: +170 deg) up to the 8 s the trials used to run; 4 s leaves 1.2 s of margin.
SECONDS = 4.0


def ideal_environment(roll_deg: float) -> Environment:
    """No friction, roll creep or motor hunting, a given actuation roll (image noise kept)."""
    return Environment(
        name=f"ideal-roll{roll_deg:g}",
        roll_deg=roll_deg,
        roll_drift_deg_per_s=0.0,
        friction=FrictionConfig(mu=0.0, backlash_mm=0.0, hysteresis_mm=0.0),
        robot={"hunting_mm": 0.0},
    )


@cache
def _trial(
    roll_deg: float,
    estimator: str = "iir",
    alpha: float | None = 0.9,
    seconds: float = SECONDS,
    jacobian: str = "model",
    form: str = "circular",
    angle: str = "signed",
) -> TrialRecord:
    params = {"form": form, "angle": angle} if estimator == "iir" else {}
    return run_trial(
        TrialConfig(
            env=ideal_environment(roll_deg),
            estimator=estimator,
            alpha=alpha if estimator == "iir" else None,
            estimator_params=params,
            jacobian=jacobian,
            seconds=seconds,
            seed=int(roll_deg) % 1000 + 17,
        )
    )


def _theta_error_rad(rec: TrialRecord) -> np.ndarray:
    """Per frame, the circular distance of ``theta_hat`` from the true correction ``-psi``."""
    return np.abs((rec.theta_hat_rad + rec.true_roll_rad + math.pi) % (2 * math.pi) - math.pi)


def _failed(rec: TrialRecord) -> bool:
    """Lost the marker for good, or ended farther from the centre than it started."""
    d = rec.true_distance_px
    lost = bool(np.all(rec.held[-30:]))
    return lost or not np.isfinite(d[-1]) or d[-1] > d[0]


ROLLS_DEG = (-170.0, -135.0, -100.0, -45.0, 30.0, 90.0, 135.0, 170.0)


@pytest.mark.parametrize("roll_deg", ROLLS_DEG)
def test_iir_learns_minus_the_roll_and_centres_the_target(roll_deg):
    rec = _trial(roll_deg)
    assert _theta_error_rad(rec)[-1] < 3.0 * DEG
    assert rec.true_distance_px[-1] < 5.0
    assert rec.distance_px[-1] < 5.0  # as the detector sees it
    assert rec.true_distance_px[0] > 60.0  # the marker started well off centre


@pytest.mark.parametrize("roll_deg", [-170.0, -100.0, 120.0])
def test_without_correction_the_loop_fails_beyond_90_degrees(roll_deg):
    # e . J_* J^+ e = s cos(psi) |e|^2 < 0: the target is pushed away.
    # It is already failing at 1 s and still at 5 s: 3 s shows it.
    rec = _trial(roll_deg, estimator="none", seconds=3.0)
    assert _failed(rec)
    assert np.all(rec.theta_hat_rad == 0.0)


@pytest.mark.parametrize("roll_deg", [-60.0, 45.0])
def test_without_correction_the_loop_converges_below_90_degrees(roll_deg):
    # Slower than with the correction (|cos psi| < 1): within 5 px from 4.8 s (-60 deg) on.
    rec = _trial(roll_deg, estimator="none", seconds=7.0)
    assert rec.true_distance_px[-1] < 5.0


def test_paper_acos_fails_for_positive_rolls_and_works_for_negative_ones():
    # Measured against the command, acos reads |psi| whatever theta_hat is.
    pos = _trial(60.0, angle="acos")
    assert abs(pos.theta_hat_rad[-1] - 60.0 * DEG) < 10.0 * DEG  # +|psi|, not -psi
    assert _failed(pos)  # residual rotation 2 psi = 120 deg > 90 deg
    neg = _trial(-60.0, angle="acos")
    assert _theta_error_rad(neg)[-1] < 3.0 * DEG  # +|psi| = -psi happens to be right
    assert neg.true_distance_px[-1] < 5.0


@pytest.mark.parametrize("roll_deg", [180.0, -178.0])
def test_paper_literal_wrap_fails_near_180_degrees_circular_does_not(roll_deg):
    paper = _trial(roll_deg, form="paper")
    assert _failed(paper)
    assert _theta_error_rad(paper)[-1] > 45.0 * DEG
    # Same trial with the circular form: it settles next to the seam and centres the
    # target (its 3 deg accuracy across rolls is the first test's business).
    circular = _trial(roll_deg)
    assert _theta_error_rad(circular)[-1] < 5.0 * DEG
    assert circular.true_distance_px[-1] < 5.0


@pytest.mark.parametrize("roll_deg", [-150.0, 120.0, 45.0])
def test_distance_decreases_every_frame_once_theta_has_converged(roll_deg):
    """The paper's Lyapunov argument, frame by frame.

    Convergence frame ``k_c``: from it on, ``theta_hat`` stays within 5 deg of ``-psi``.
    From ``k_c`` on, while the target is more than 1 px off centre (below that the
    command is under the estimator's flow threshold and image noise dominates):

    - the true distance strictly decreases every frame;
    - the detected distance never grows by more than 0.1 px (detection noise).
    """
    rec = _trial(roll_deg)
    ok = _theta_error_rad(rec) < 5.0 * DEG
    bad = np.flatnonzero(~ok)
    k_c = int(bad[-1]) + 1 if bad.size else 0
    d_true = rec.true_distance_px
    assert d_true[k_c] > 20.0  # converged with a long way still to go
    span = np.flatnonzero(d_true[k_c:-1] > 1.0) + k_c
    assert span.size > 30
    assert np.all(d_true[span + 1] < d_true[span])
    d_seen = rec.distance_px
    assert np.all(d_seen[span + 1] <= d_seen[span] + 0.1)
    if abs(roll_deg) > 90.0:
        # Before convergence the rolled commands pushed the target away at times:
        # the decrease is the correction's doing, not a property of any loop.
        assert np.max(np.diff(d_true[: k_c + 1])) > 0.5


# 0: the ideal environment proper; -150: a roll where the uncorrected model fails. From a
# model 120 deg off, Broyden diverged in 3 of 4 seeds (docs/method.md): a local secant
# method is not guaranteed to learn before the target leaves the view.
@pytest.mark.parametrize("roll_deg", [0.0, -150.0])
def test_broyden_alone_converges_in_an_ideal_environment(roll_deg):
    rec = _trial(roll_deg, estimator="none", jacobian="broyden")
    assert rec.true_distance_px[-1] < 5.0
    # Composed with the rotation estimate it still converges; the learnt Jacobian has
    # absorbed the roll, so the correction it measures ends near zero.
    both = _trial(roll_deg, jacobian="broyden")
    assert both.true_distance_px[-1] < 5.0
    assert abs(both.theta_hat_rad[-1]) < 10.0 * DEG


@pytest.mark.parametrize("adaptive", [False, True])
def test_kalman_converges_in_a_few_frames(adaptive):
    # sigma_theta(0) = pi: the first gain is ~1, so the estimate jumps to the first
    # measurement instead of creeping toward it (the paper's eq. 14 would do the reverse).
    rec = run_trial(
        TrialConfig(
            env=ideal_environment(-170.0),
            estimator="kalman",
            estimator_params={"adaptive_variance": adaptive},
            seconds=SECONDS,  # converged from 2 s on
            seed=3,
        )
    )
    first = int(np.flatnonzero(np.isfinite(rec.theta_meas_rad))[0])
    assert _theta_error_rad(rec)[first] < 20.0 * DEG
    assert _theta_error_rad(rec)[-1] < 5.0 * DEG
    assert rec.true_distance_px[-1] < 5.0


def test_trial_is_deterministic_and_records_every_frame():
    a = _trial(30.0)
    rows = []
    b = run_trial(a.config, on_frame=lambda step, truth: rows.append(step_row(step, truth)))
    np.testing.assert_array_equal(a.theta_hat_rad, b.theta_hat_rad)
    np.testing.assert_array_equal(a.q_setpoint_mm, b.q_setpoint_mm)
    # The callback's rows carry the log's columns, in degrees, None where nothing was seen.
    columns = trial_csv_columns(4, ("held", "reason", "flow_valid", "flow_quality"))
    assert len(rows) == a.n_frames and set(columns) <= set(rows[0])
    assert rows[0]["theta_meas_deg"] is None
    k = int(np.flatnonzero(np.isfinite(a.theta_meas_rad))[0])
    assert rows[k]["theta_meas_deg"] == pytest.approx(math.degrees(a.theta_meas_rad[k]))
    assert rows[-1]["theta_hat_deg"] == pytest.approx(math.degrees(a.theta_hat_rad[-1]))
    assert rows[-1]["q3_mm"] == a.q_setpoint_mm[-1, 3]
    assert rows[-1]["distance_px"] == pytest.approx(a.distance_px[-1])
    n = round(SECONDS * 30)
    assert a.n_frames == n and a.q_setpoint_mm.shape == (n, 4) and len(a.reason) == n
    np.testing.assert_allclose(a.t_s, np.arange(n) / 30.0)
    assert a.held[0] and a.reason[0] == "invalid_motion"  # the first frame has no motion
    assert np.all(np.abs(a.true_roll_rad - 30.0 * DEG) < 1e-12)
    assert a.alpha == 0.9
