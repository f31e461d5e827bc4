"""Classify a trial from its pixel-distance record: converged, orbiting, stalled, diverged.

The rules (docs/results.md repeats them for readers of ``summary.json``):

1. **converged**: every observed distance to the image centre is at most ``tol_px``
   (10 px) from some time to the end of the trial, the target is never unseen for
   longer than ``hold_s`` in that stretch (nor at its end), and the stretch lasts at
   least ``hold_s`` (3 s). Frames without an observation (dropped, blank, frozen,
   marker not found) neither confirm nor break convergence; only a target unseen for
   longer than ``hold_s`` does. ``time_to_converge_s`` is the first observation of the
   stretch.
2. **diverged**: not converged, and the marker is lost (out of view) over the last
   ``hold_s``, or the final distance exceeds the initial one by more than ``tol_px``
   (the loop pushed the target away).
3. **orbiting**: not converged nor diverged, and over the last ``window_s`` (10 s) the
   target's bearing about the centre turned by at least ``orbit_sweep_deg`` (90 deg)
   net, on an orbit whose radius (the median observed distance in the window) is above
   ``tol_px``: the mismatch turns the motion around the target instead of toward it.
   The bearing of a target within the tolerance of the centre sweeps with pixel noise
   and is no orbit.
4. **stalled**: anything else: the target stays off centre and the loop no longer
   closes in on it (friction ate the command, or convergence is too slow to finish).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["OUTCOMES", "OutcomeRules", "TrialOutcome", "classify_trial"]

OUTCOMES = ("converged", "orbiting", "stalled", "diverged")


@dataclass(frozen=True)
class OutcomeRules:
    """Thresholds of the outcome rules (module docstring)."""

    tol_px: float = 10.0
    hold_s: float = 3.0
    window_s: float = 10.0
    orbit_sweep_deg: float = 90.0


@dataclass(frozen=True)
class TrialOutcome:
    """What :func:`classify_trial` concludes.

    Attributes
    ----------
    outcome : str
        One of :data:`OUTCOMES`.
    converged : bool
    time_to_converge_s : float or None
        Start of the final stretch within tolerance; None if not converged.
    final_distance_px : float or None
        Last finite distance; None if the marker was never seen.
    """

    outcome: str
    converged: bool
    time_to_converge_s: float | None
    final_distance_px: float | None


def classify_trial(
    t_s: ArrayLike,
    target_px: ArrayLike,
    centre_px: ArrayLike,
    rules: OutcomeRules | None = None,
) -> TrialOutcome:
    """Apply the outcome rules to one trial.

    Parameters
    ----------
    t_s : array_like, shape (T,)
        Frame times in seconds, increasing.
    target_px : array_like, shape (T, 2)
        Marker centre per frame in px; NaN rows where the marker was not seen.
    centre_px : array_like, shape (2,)
        Image centre (the set-point).
    rules : OutcomeRules, optional

    Returns
    -------
    TrialOutcome
    """
    rules = rules or OutcomeRules()
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(target_px, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] != t.shape[0]:
        raise ValueError(f"target_px must have shape ({t.shape[0]}, 2), got {xy.shape}")
    rel = xy - np.asarray(centre_px, dtype=np.float64)
    dist = np.hypot(rel[:, 0], rel[:, 1])
    seen = np.isfinite(dist)
    if t.size == 0 or not seen.any():
        return TrialOutcome("diverged", False, None, None)
    final = float(dist[seen][-1])
    end = t[-1]

    # 1. Converged: a final stretch of observations within tolerance, with no gap longer
    #    than hold_s, lasting hold_s.
    start = _converged_since(t[seen], dist[seen], end, rules)
    if start is not None:
        return TrialOutcome("converged", True, start, final)

    # 2. Diverged: lost at the end, or pushed away.
    tail = t >= end - rules.hold_s
    initial = float(dist[seen][0])
    if not seen[tail].any() or final > initial + rules.tol_px:
        return TrialOutcome("diverged", False, None, final)

    # 3. Orbiting: bearing swept in the last window, around an orbit wider than the
    #    tolerance.
    window = (t >= end - rules.window_s) & seen
    if np.count_nonzero(window) >= 3 and float(np.median(dist[window])) > rules.tol_px:
        # Net (signed) sweep, so detection jitter around a stalled target adds nothing.
        bearing = np.unwrap(np.arctan2(rel[window, 1], rel[window, 0]))
        sweep = abs(float(bearing[-1] - bearing[0]))
        if sweep >= math.radians(rules.orbit_sweep_deg):
            return TrialOutcome("orbiting", False, None, final)
    return TrialOutcome("stalled", False, None, final)


def _converged_since(
    t_seen: NDArray[np.float64], dist_seen: NDArray[np.float64], end_s: float, rules: OutcomeRules
) -> float | None:
    """Start of the final converged stretch (rule 1), or None.

    Parameters
    ----------
    t_seen, dist_seen : ndarray, shape (S,)
        Times (s) and distances (px) of the frames where the target was observed.
    end_s : float
        Time of the trial's last frame (observed or not).
    """
    eps = 1e-9
    if end_s - t_seen[-1] > rules.hold_s + eps:
        return None  # unseen for longer than hold_s at the end
    # The stretch begins after the last observation outside the tolerance and after the
    # last gap between observations longer than hold_s.
    breaks = np.flatnonzero(dist_seen > rules.tol_px)
    gaps = np.flatnonzero(np.diff(t_seen) > rules.hold_s + eps) + 1
    first = max(int(breaks[-1]) + 1 if breaks.size else 0, int(gaps[-1]) if gaps.size else 0)
    if first >= t_seen.size or end_s - t_seen[first] < rules.hold_s - eps:
        return None
    return float(t_seen[first])
