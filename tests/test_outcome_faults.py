"""Outcome rules under faults: unobserved frames neither confirm nor break convergence,
and an orbit needs a radius above the tolerance (synthetic tracks, and a recorded
faulty trial)."""

import csv
import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from continuum_servo.experiments.outcome import OutcomeRules, classify_trial

FPS = 30.0
CENTRE = np.array([199.5, 189.5])
# `continuum-servo run --env one-bend --alpha 0.95 --seconds 70 --seed 2
#  --faults "drop=0.1,blank=0.02,freeze=0.05"`: t_s, target columns and faults of its
# trial CSV (issue 12: it ended 0.6 px from the centre and was classified "orbiting").
FAULTY_TRIAL = Path(__file__).parent / "data" / "faulty_trial_one_bend_a095_seed2.csv.gz"


def _times(seconds):
    return np.arange(round(seconds * FPS)) / FPS


def _on_x_axis(d):
    return CENTRE + np.stack([d, np.zeros_like(d)], axis=1)


def _approach(seconds=20.0):
    t = _times(seconds)
    return t, _on_x_axis(100.0 * np.exp(-t / 2.0))  # crosses 10 px at t = 2 ln 10


def test_dropped_frames_neither_confirm_nor_break_convergence():
    t, target = _approach()
    rng = np.random.default_rng(3)
    faulty = target.copy()
    faulty[rng.random(t.size) < 0.3] = np.nan  # 30 % of the frames unobserved
    faulty[(t > 18.0) & (t < 19.5)] = np.nan  # and 1.5 s blank inside the last 3 s
    clean = classify_trial(t, target, CENTRE)
    out = classify_trial(t, faulty, CENTRE)
    assert clean.outcome == out.outcome == "converged"
    # The stretch starts at the first observation after the crossing at 2 ln 10 s.
    seen_after = t[np.isfinite(faulty[:, 0]) & (t > 2 * math.log(10))]
    assert out.time_to_converge_s == pytest.approx(seen_after[0])
    assert out.time_to_converge_s == pytest.approx(clean.time_to_converge_s, abs=0.2)


def test_only_a_target_unseen_for_longer_than_hold_breaks_convergence():
    t, target = _approach()
    gap = target.copy()
    gap[(t >= 10.0) & (t < 13.5)] = np.nan  # 3.5 s unseen > hold_s = 3 s
    out = classify_trial(t, gap, CENTRE)
    assert out.converged and out.time_to_converge_s == pytest.approx(13.5, abs=0.5 / FPS)
    short = target.copy()
    short[(t >= 10.0) & (t < 12.5)] = np.nan  # 2.5 s: not long enough to break it
    assert classify_trial(t, short, CENTRE).time_to_converge_s == pytest.approx(
        classify_trial(t, target, CENTRE).time_to_converge_s
    )
    lost_at_end = target.copy()
    lost_at_end[t > t[-1] - 3.5] = np.nan  # the last 3.5 s unseen
    assert classify_trial(t, lost_at_end, CENTRE).outcome == "diverged"
    late_gap = target.copy()
    late_gap[(t > 15.0) & (t < 18.5)] = np.nan  # leaves only 1.5 s observed after it
    assert classify_trial(t, late_gap, CENTRE).outcome == "stalled"


def test_bearing_sweep_within_the_tolerance_is_no_orbit():
    t = _times(20)
    ang = 0.5 * t  # 5 rad of bearing in the last 10 s
    circle = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    tiny = CENTRE + 0.6 * circle
    outlier = np.argmin(np.abs(t - (t[-1] - 1.0)))
    tiny[outlier] = CENTRE + np.array([30.0, 0.0])  # one bad frame 1 s before the end
    assert classify_trial(t, tiny, CENTRE).outcome == "stalled"
    assert classify_trial(t, CENTRE + 60.0 * circle, CENTRE).outcome == "orbiting"
    # The radius is the window's median distance: an orbit just outside tol is one.
    rules = OutcomeRules()
    ring = CENTRE + (rules.tol_px + 2.0) * circle
    assert classify_trial(t, ring, CENTRE, rules).outcome == "orbiting"


def _faulty_trial():
    with gzip.open(FAULTY_TRIAL, "rt", newline="") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t_s"]) for r in rows])
    xy = np.array(
        [[float(r[c]) if r[c] else np.nan for c in ("target_x_px", "target_y_px")] for r in rows]
    )
    return t, xy, [r["faults"] for r in rows]


def test_recorded_faulty_trial_is_converged():
    t, xy, faults = _faulty_trial()
    dist = np.hypot(*(xy - CENTRE).T)
    tail = t > t[-1] - 3.0
    # What broke the old rule: unobserved frames in the last 3 s, the target within 1 px.
    assert np.isnan(dist[tail]).sum() >= 5 and any(faults[i] for i in np.flatnonzero(tail))
    assert np.nanmax(dist[tail]) < 1.5
    out = classify_trial(t, xy, CENTRE)
    assert out.outcome == "converged"
    last_outside = t[np.flatnonzero(dist > 10.0)[-1]]
    assert last_outside < out.time_to_converge_s <= last_outside + 0.5
    assert out.final_distance_px == pytest.approx(0.631, abs=1e-3)
