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

``--task track`` moves the scene as tissue moves with breathing or heartbeat: the
fixture (texture and target together) shifts in its own plane by :class:`SineMotion`,
``A sin(2 pi f t) (cos d, sin d)`` in image px at the view at rest (``--motion
sine:A:F[:D]``, :func:`parse_motion`), so the image motion is ``M c`` plus the scene's
own. Its metric (:func:`tracking_error_rms`) is the rms distance of the true target
from the image centre after the first ``settle_s`` (5 s):

.. math:: e_{rms} = \\sqrt{\\frac{1}{|K|} \\sum_{k \\in K} |p_k - c|^2}, \\qquad
          K = \\{k : t_k \\ge t_0 + 5\\,\\mathrm{s}\\}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError, checked_by
from continuum_servo.vision.markers import ArucoMarkerDetector, MarkerSearch

__all__ = [
    "DEFAULT_MOTION",
    "SEQUENCE_LAYOUT_PX",
    "TASKS",
    "SequenceTarget",
    "SineMotion",
    "checked_motion",
    "parse_motion",
    "path_efficiency",
    "target_metrics",
    "tracking_error_rms",
]

TASKS = ("target", "sequence", "track")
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
        self._search = MarkerSearch(self.detectors[0])

    def index_at(self, t_s: float) -> int:
        """Index of the active target at time ``t_s``."""
        return int(min(max(t_s // self.dwell_s, 0), len(self.detectors) - 1))

    def locate(self, frame: NDArray[np.uint8], t_s: float) -> Any:
        """The active marker's centre (a lost fix when it is not seen)."""
        from continuum_servo.loop import TargetFix

        index = self.index_at(t_s)
        if index != self._index:  # search the whole frame for the next marker
            self._index, self._search = index, MarkerSearch(self.detectors[index])
        found = self._search.find(frame)
        if found is None:
            return TargetFix(None, index=index, confidence=0.0)
        return TargetFix(found, index=index)

    def reset(self) -> None:
        """Search the whole next frame."""
        self._search.reset()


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


DEFAULT_MOTION = "sine:40:0.25:0"
"""``--motion`` of the track task: 40 px at 0.25 Hz (a breath every 4 s) along image x."""
_MOTION_FIELD = "motion"  # the library field; the CLI names it --motion


@dataclass(frozen=True)
class SineMotion:
    r"""The scene's own motion, in image px at the view at rest.

    .. math:: o(t) = A \sin(2 \pi f t)\,(\cos d, \sin d)

    Attributes
    ----------
    amplitude_px : float
        ``A``, px (at the view at rest: the fixture moves ``A D / f`` mm in its plane).
    freq_hz : float
        ``f``, Hz.
    direction_deg : float
        ``d``, degrees from image x toward image y (y down).
    """

    amplitude_px: float
    freq_hz: float
    direction_deg: float = 0.0

    def offset_px(self, t_s: float) -> NDArray[np.float64]:
        """``o(t)``, shape (2,), px."""
        d = math.radians(self.direction_deg)
        a = self.amplitude_px * math.sin(2.0 * math.pi * self.freq_hz * t_s)
        return np.array([a * math.cos(d), a * math.sin(d)])


def parse_motion(text: str) -> SineMotion:
    """Parse ``sine:AMPLITUDE_PX:FREQ_HZ[:DIRECTION_DEG]`` (``--motion``).

    Raises
    ------
    InputError
        Not that form, a value not a finite number, a negative amplitude, a frequency
        not positive or above 15 Hz (half the 30 fps frame rate), naming the field
        ``motion`` (the CLI prints ``--motion``).
    """
    parts = str(text).strip().split(":")
    if parts[0] != "sine" or len(parts) not in (3, 4):
        raise InputError(
            f"expected sine:AMPLITUDE_PX:FREQ_HZ[:DIRECTION_DEG], got {text!r}",
            field=_MOTION_FIELD,
        )
    try:
        values = [float(v) for v in parts[1:]]
    except ValueError:
        raise InputError(f"not a number in {text!r}", field=_MOTION_FIELD) from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"values must be finite, got {text!r}", field=_MOTION_FIELD)
    amplitude, freq = values[0], values[1]
    if amplitude < 0.0:
        raise InputError(f"amplitude must be >= 0 px, got {amplitude:g}", field=_MOTION_FIELD)
    if not 0.0 < freq <= 15.0:
        raise InputError(f"frequency must be in (0, 15] Hz, got {freq:g}", field=_MOTION_FIELD)
    return SineMotion(amplitude, freq, values[2] if len(values) == 3 else 0.0)


checked_motion = checked_by(parse_motion)
"""``text`` if it parses as a ``--motion``, else ValueError (a pydantic field validator)."""


def tracking_error_rms(
    t_s: ArrayLike, true_px: ArrayLike, centre_px: ArrayLike, *, settle_s: float = 5.0
) -> float | None:
    """Rms distance of the true target from the centre after ``settle_s`` (module docstring).

    Parameters
    ----------
    t_s : array_like, shape (T,)
    true_px : array_like, shape (T, 2)
        The true target per frame, px; NaN where out of view.
    centre_px : array_like, shape (2,)
    settle_s : float
        Frames before ``t_0 + settle_s`` do not count, s.

    Returns
    -------
    float or None
        The rms over the frames that count and see the target, px; None when none does.
        (A trial's ``converged`` also asks that the target stays in view on all of them.)
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(true_px, dtype=np.float64).reshape(-1, 2)
    if t.size == 0:
        return None
    dist = np.linalg.norm(p[t >= t[0] + settle_s] - np.asarray(centre_px, np.float64), axis=1)
    dist = dist[np.isfinite(dist)]
    return float(np.sqrt(np.mean(dist**2))) if dist.size else None
