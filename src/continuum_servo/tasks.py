"""Tasks beyond one target: a sequence of markers, and the metrics of a task's targets.

``--task target`` is the paper's (one marker, the default). ``--task sequence`` puts
:data:`SEQUENCE_LAYOUT_PX` ArUco markers on the fixture (ids 0 to 4, each 118 px from
the previous one in the view at rest); :class:`SequenceTarget`, a
:class:`~continuum_servo.loop.TargetProvider`, makes marker ``i`` the active target
from ``i * dwell_s`` on. Targets 2 onward reuse what was learnt on the first.

Metrics (:func:`target_metrics`), from the target's true image position: a target
*converged* when it came within ``tol_px`` (10) of the image centre while active, after
``time_to_converge_s`` from its activation; its ``path_efficiency`` is the straight-line
distance divided by the path length of the true position sampled every 5th frame (6 Hz
at 30 fps, so the tip's jitter does not count as path), from the frame it becomes active
to the first frame within ``tol_px``:

.. math:: \\eta = \\frac{|p_{e} - p_{a}|}{\\sum_j |p_{s_{j+1}} - p_{s_j}|}, \\qquad
          s = a, a + 5, a + 10, \\dots, e

(1 for a straight approach, less for a curved one; None when it never converged).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.vision.markers import ArucoMarkerDetector

__all__ = [
    "SEQUENCE_LAYOUT_PX",
    "TASKS",
    "SequenceTarget",
    "path_efficiency",
    "target_metrics",
]

TASKS = ("target", "sequence")
"""The tasks a trial runs (``--task``)."""

# A regular pentagon of radius 100 px about the image centre, visited in order: every
# marker 117.6 px (2 * 100 * sin 36 deg) from the previous one, and the next marker in
# view while the tip centres the current one.
SEQUENCE_LAYOUT_PX: tuple[tuple[float, float], ...] = tuple(
    (
        round(100.0 * math.cos(math.radians(-90.0 + 72.0 * k)), 6),
        round(100.0 * math.sin(math.radians(-90.0 + 72.0 * k)), 6),
    )
    for k in range(5)
)


class SequenceTarget:
    """Marker ``i`` (ArUco id ``first_id + i``) is the target from ``i * dwell_s`` on.

    A :class:`~continuum_servo.loop.TargetProvider`: :meth:`locate` reports the active
    marker's centre and its index in :attr:`TargetFix.index`.

    Parameters
    ----------
    n_targets : int
    dwell_s : float
        Time on each target, s.
    first_id : int
        ArUco id of the first target.
    """

    def __init__(self, n_targets: int, dwell_s: float, first_id: int = 0) -> None:
        if n_targets < 1 or not dwell_s > 0:
            raise ValueError("need n_targets >= 1 and dwell_s > 0")
        self.dwell_s = float(dwell_s)
        self.detectors = [ArucoMarkerDetector(marker_id=first_id + i) for i in range(n_targets)]
        self._index = 0
        self._last_px: NDArray[np.float64] | None = None

    def index_at(self, t_s: float) -> int:
        """Index of the active target at time ``t_s``."""
        return int(min(max(t_s // self.dwell_s, 0), len(self.detectors) - 1))

    def locate(self, frame: NDArray[np.uint8], t_s: float) -> Any:
        """The active marker's centre (a lost fix when it is not seen)."""
        from continuum_servo.loop import TargetFix

        index = self.index_at(t_s)
        if index != self._index:
            self._index, self._last_px = index, None  # search the whole frame for it
        found = self.detectors[index].detect(frame, roi_hint=self._last_px)
        if found is None:
            return TargetFix(None, index=index, confidence=0.0)
        self._last_px = found
        return TargetFix(found, index=index)

    def reset(self) -> None:
        """Search the whole next frame."""
        self._last_px = None


def path_efficiency(true_px: ArrayLike, start: int, end: int, *, every: int = 5) -> float | None:
    """Straight-line distance over the path length sampled every ``every`` frames.

    Parameters
    ----------
    true_px : array_like, shape (T, 2)
        The target's true image position per frame, px (NaN where out of view).
    start, end : int
        Frames of activation and of the first arrival within tolerance (inclusive).
    every : int
        Sampling step, frames.

    Returns
    -------
    float or None
        In (0, 1]; 1 when the target did not move; None if a sample is not finite.
    """
    p = np.asarray(true_px, dtype=np.float64)
    idx = list(range(start, end + 1, every))
    if idx[-1] != end:
        idx.append(end)
    samples = p[idx]
    if not np.all(np.isfinite(samples)):
        return None
    length = float(np.sum(np.linalg.norm(np.diff(samples, axis=0), axis=1)))
    straight = float(np.linalg.norm(samples[-1] - samples[0]))
    return 1.0 if length == 0.0 else straight / length


def target_metrics(
    t_s: ArrayLike,
    true_px: ArrayLike,
    centre_px: ArrayLike,
    index: Sequence[int] | ArrayLike,
    *,
    tol_px: float = 10.0,
    every: int = 5,
) -> list[dict[str, Any]]:
    """Per target of a task: ``index``, ``converged``, ``time_to_converge_s``, ``path_efficiency``.

    Parameters
    ----------
    t_s : array_like, shape (T,)
    true_px : array_like, shape (T, 2)
        The active target's true image position per frame, px (NaN out of view).
    centre_px : array_like, shape (2,)
    index : array_like of int, shape (T,)
        The active target's index per frame.
    tol_px, every : float, int
        Arrival tolerance (px) and path sampling step (frames).
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(true_px, dtype=np.float64).reshape(-1, 2)
    active = np.asarray(index, dtype=int)
    dist = np.linalg.norm(p - np.asarray(centre_px, dtype=np.float64), axis=1)
    out: list[dict[str, Any]] = []
    for i in sorted(set(active.tolist())):
        frames = np.flatnonzero(active == i)
        start = int(frames[0])
        near = frames[np.nan_to_num(dist[frames], nan=np.inf) <= tol_px]
        if near.size == 0:
            out.append(
                {
                    "index": i,
                    "converged": False,
                    "time_to_converge_s": None,
                    "path_efficiency": None,
                }
            )
            continue
        end = int(near[0])
        out.append(
            {
                "index": i,
                "converged": True,
                "time_to_converge_s": float(t[end] - t[start]),
                "path_efficiency": path_efficiency(p, start, end, every=every),
            }
        )
    return out
