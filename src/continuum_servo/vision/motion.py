"""Robust global image motion from point tracks: the measurement ``v`` of the paper.

Each track is a pair ``(p_i, q_i)`` of pixel positions in the previous and current frame.
An aggregator turns the N displacements ``d_i = q_i - p_i`` into one image motion (px per
frame, x right, y down) plus the similarity ``q = s R(phi) (p - c) + c + t`` that explains
them, where ``c`` is the image centre. Two aggregators are registered in
:data:`AGGREGATORS`:

``"median"``
    ``flow`` = component-wise median of the displacements (the paper's aggregate optical
    flow, robust to up to half the tracks being wrong); ``rotation_rad`` and ``scale`` =
    medians over point pairs of the change of angle and log-length of the vector joining
    them (a Theil-Sen estimate of ``R(phi)`` and ``s``, no iteration).
``"similarity"``
    ``cv2.estimateAffinePartial2D`` with RANSAC for the inliers, then the closed-form
    least-squares similarity on them; ``flow`` = the fitted motion of the image centre,
    ``t``.

Reference: Verghese et al., "Model-free Visual Control for Continuum Robot Manipulators
via Orientation Adaptation", Sec. III (optical flow ``v`` from Lucas-Kanade tracks of
Shi-Tomasi corners).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "AGGREGATORS",
    "ImageMotion",
    "SimilarityFit",
    "fit_median",
    "fit_similarity_ransac",
    "inlier_tolerance_px",
    "invalid_motion",
    "motion_quality",
]

# Pairs whose joining vector is shorter than this carry too little angle information
# (a 0.05 px tracking error over 8 px is already 0.4 deg).
_MIN_PAIR_BASELINE_PX = 8.0
_EMPTY_POINTS = np.zeros((0, 2), dtype=np.float32)


def _median(x: NDArray, *, scratch: bool = False) -> NDArray[np.float64] | float:
    """Median along axis 0 (same value as ``np.median``, a fifth of its overhead on N ~ 100).

    ``scratch``: ``x`` is a temporary the caller drops, sorted where it lies (no copy).
    """
    s = x if scratch else x.copy()
    s.sort(axis=0)  # in place: np.sort's copy and sort without its wrapper
    n = len(s)
    if s.ndim == 1:  # the same float64 sum on Python floats (exact conversions)
        return 0.5 * (float(s[(n - 1) // 2]) + float(s[n // 2]))
    return 0.5 * (s[(n - 1) // 2].astype(np.float64) + s[n // 2])


@dataclass(frozen=True, slots=True, eq=False)
class ImageMotion:
    """One image-motion measurement between two frames.

    Attributes
    ----------
    flow : ndarray, shape (2,)
        Global image motion ``(v_x, v_y)`` in px per frame, x right, y down: the motion of
        the scene (and of the target marker on it) in the image. Zeros when invalid.
    points_prev, points_curr : ndarray of float32, shape (N, 2)
        The tracks that passed the checks (status, forward-backward, border), ``(x, y)`` px.
    ids : ndarray of int64, shape (N,)
        Stable track identities (the tracker never reuses one).
    inliers : ndarray of bool, shape (N,)
        Tracks consistent with the fitted similarity within ``inlier_px``.
    rotation_rad : float
        Angle ``phi`` of the fitted similarity; ``R(phi)`` turns +x toward +y (clockwise on
        screen since y points down). 0 when invalid.
    scale : float
        Scale ``s`` of the fitted similarity (> 1: the scene grows, e.g. the tip advances).
        1 when invalid.
    quality : float
        In [0, 1], see :func:`motion_quality`; exactly 0 when invalid.
    n_tracks : int
        N, the number of tracks that passed the checks.
    valid : bool
        Whether ``flow`` can be used.
    reason : str
        Why the measurement is invalid ("" when valid).
    """

    flow: NDArray[np.float64]
    points_prev: NDArray[np.float32]
    points_curr: NDArray[np.float32]
    ids: NDArray[np.int64]
    inliers: NDArray[np.bool_]
    rotation_rad: float
    scale: float
    quality: float
    n_tracks: int
    valid: bool
    reason: str = ""


def invalid_motion(
    reason: str,
    points_prev: NDArray[np.float32] = _EMPTY_POINTS,
    points_curr: NDArray[np.float32] = _EMPTY_POINTS,
    ids: NDArray[np.int64] | None = None,
    inliers: NDArray[np.bool_] | None = None,
) -> ImageMotion:
    """An invalid measurement: zero flow, zero rotation, unit scale, quality 0.

    The tracks, when given, are kept for diagnostics (plots, logs).
    """
    n = len(points_prev)
    return ImageMotion(
        flow=np.zeros(2),
        points_prev=points_prev,
        points_curr=points_curr,
        ids=np.zeros(0, dtype=np.int64) if ids is None else ids,
        inliers=np.zeros(n, dtype=bool) if inliers is None else inliers,
        rotation_rad=0.0,
        scale=1.0,
        quality=0.0,
        n_tracks=n,
        valid=False,
        reason=reason,
    )


class SimilarityFit(NamedTuple):
    """What an aggregator returns; ``None`` from an aggregator means no fit exists.

    flow : ndarray, shape (2,), px/frame; rotation_rad : float; scale : float;
    inliers : ndarray of bool, shape (N,).
    """

    flow: NDArray[np.float64]
    rotation_rad: float
    scale: float
    inliers: NDArray[np.bool_]


Aggregator = Callable[
    [NDArray[np.float32], NDArray[np.float32], NDArray[np.float64], float, float],
    SimilarityFit | None,
]


def inlier_tolerance_px(
    median_flow: NDArray[np.float64], inlier_px: float, inlier_rel: float
) -> float:
    r"""Residual below which a track agrees with the fit: :math:`\tau = \tau_0 + \rho |v|`.

    A wide-angle endoscope (100 deg) sees a flow field that is not a similarity: a camera
    rotation moves points at the edge of the view about 2.4 times faster than at the centre
    (:math:`1 + \tan^2 50^\circ`), and lens distortion adds to it, in proportion to the
    motion. The tolerance therefore grows with the median motion :math:`|v|`.
    """
    return inlier_px + inlier_rel * float(np.hypot(median_flow[0], median_flow[1]))


def fit_median(
    points_prev: NDArray[np.float32],
    points_curr: NDArray[np.float32],
    centre_px: NDArray[np.float64],
    inlier_px: float,
    inlier_rel: float = 0.0,
) -> SimilarityFit | None:
    r"""Median displacement, with a Theil-Sen similarity for rotation, scale and inliers.

    .. math::
        v = \operatorname{median}_i (q_i - p_i), \qquad
        \phi = \operatorname{median}_k \angle(p_{j_k} - p_{i_k},\, q_{j_k} - q_{i_k}), \qquad
        \log s = \operatorname{median}_k \log\frac{|q_{j_k} - q_{i_k}|}{|p_{j_k} - p_{i_k}|}

    over the disjoint pairs ``(i, i + ceil(N/2))`` at least 8 px apart. Track ``i`` is an inlier
    when :math:`|q_i - c - s R(\phi)(p_i - c) - t| < \tau` (:func:`inlier_tolerance_px`),
    ``t`` the median
    of the per-track translations, so a rotating scene does not turn tracks far from the
    centre into outliers. The reported ``flow`` is ``v`` (not ``t``): with pure translation
    both agree; with rotation ``v`` is the motion at the median track position.

    Parameters
    ----------
    points_prev, points_curr : ndarray of float32, shape (N, 2)
    centre_px : ndarray, shape (2,)
        Image centre ``c``.
    inlier_px, inlier_rel : float
        Tolerance :math:`\tau = ` ``inlier_px + inlier_rel * |v|``, px.

    Returns
    -------
    SimilarityFit or None
        None with fewer than 2 tracks.
    """
    n = len(points_prev)
    if n < 2:
        return None
    # points as complex numbers x + iy: rotation and scale become one complex factor
    zp = points_prev.astype(np.float64).view(np.complex128).ravel()
    zq = points_curr.astype(np.float64).view(np.complex128).ravel()
    flow = _median((zq - zp).view(np.float64).reshape(n, 2), scratch=True)
    k = n - n // 2  # disjoint pairs (i, i + k): independent samples, views without copies
    vp = zp[k:] - zp[: n - k]
    vq = zq[k:] - zq[: n - k]
    keep = np.abs(vp) >= _MIN_PAIR_BASELINE_PX
    vp_kept = vp[keep]
    if len(vp_kept):
        ratio = vq[keep] / vp_kept  # s e^{i phi} for each pair
        # the angle as np.angle takes it; each median sorts its temporary in place
        rotation = float(_median(np.arctan2(ratio.imag, ratio.real), scratch=True))
        scale = float(np.exp(_median(np.log(np.maximum(np.abs(ratio), 1e-12)), scratch=True)))
    else:  # all tracks within a few px of each other: no rotation information
        rotation, scale = 0.0, 1.0
    zc = complex(centre_px[0], centre_px[1])
    # per-track translation at the centre implied by the (s, phi) estimate
    t_i = (zq - zc) - scale * np.exp(1j * rotation) * (zp - zc)
    t_med = _median(t_i.view(np.float64).reshape(n, 2))
    res = t_i - complex(t_med[0], t_med[1])
    tol = inlier_tolerance_px(flow, inlier_px, inlier_rel)
    inliers = res.real * res.real + res.imag * res.imag < tol * tol
    return SimilarityFit(flow, rotation, scale, inliers)


def fit_similarity_ransac(
    points_prev: NDArray[np.float32],
    points_curr: NDArray[np.float32],
    centre_px: NDArray[np.float64],
    inlier_px: float,
    inlier_rel: float = 0.0,
) -> SimilarityFit | None:
    r"""RANSAC similarity, refined by least squares on its inliers; translation at the centre.

    ``cv2.estimateAffinePartial2D`` (RANSAC, without its Levenberg-Marquardt refinement)
    picks the inliers; on them, with points as complex numbers :math:`z = x + iy` and the
    map :math:`z_q = \alpha z_p + \beta`, :math:`\alpha = s e^{i\phi}`, the least-squares
    fit is closed-form (the model is linear in :math:`\alpha, \beta`, so this is the
    minimum OpenCV's iterative refinement converges to, at a fraction of its cost):

    .. math::
        \alpha = \frac{\sum_i (z_{q,i} - \bar z_q)\,\overline{(z_{p,i} - \bar z_p)}}
                       {\sum_i |z_{p,i} - \bar z_p|^2}, \qquad
        v = \alpha c + \beta - c = (\bar z_q - \bar z_p) + (\alpha - 1)(c - \bar z_p),

    :math:`s = |\alpha|`, :math:`\phi = \arg \alpha`. OpenCV's RANSAC draws its samples
    from an internal generator with a fixed seed, so the result is deterministic.

    Parameters
    ----------
    points_prev, points_curr : ndarray of float32, shape (N, 2)
    centre_px : ndarray, shape (2,)
        Image centre ``c``.
    inlier_px, inlier_rel : float
        RANSAC reprojection threshold ``inlier_px + inlier_rel * |median(q - p)|``, px
        (:func:`inlier_tolerance_px`).

    Returns
    -------
    SimilarityFit or None
        None with fewer than 2 tracks, when RANSAC finds no model, or when its inliers
        all sit at one point.
    """
    if len(points_prev) < 2:
        return None
    tol = inlier_px
    if inlier_rel > 0.0:
        tol = inlier_tolerance_px(_median(points_curr - points_prev), inlier_px, inlier_rel)
    a, mask = cv2.estimateAffinePartial2D(
        points_prev, points_curr, method=cv2.RANSAC, ransacReprojThreshold=tol, refineIters=0
    )
    if a is None:
        return None
    inliers = mask.ravel().astype(bool)
    p = points_prev[inliers].astype(np.float64)
    q = points_curr[inliers].astype(np.float64)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    dpx, dpy = (p - mp).T
    dqx, dqy = (q - mq).T
    # real arithmetic, so that identical point sets give alpha = 1 exactly (zero flow)
    den = float(np.sum(dpx * dpx + dpy * dpy))
    if not den > 0.0:
        return None
    alpha = complex(np.sum(dqx * dpx + dqy * dpy), np.sum(dqy * dpx - dqx * dpy)) / den
    v = complex(mq[0] - mp[0], mq[1] - mp[1]) + (alpha - 1.0) * complex(
        centre_px[0] - mp[0], centre_px[1] - mp[1]
    )
    flow = np.array([v.real, v.imag])
    return SimilarityFit(flow, float(np.angle(alpha)), abs(alpha), inliers)


AGGREGATORS: dict[str, Aggregator] = {"median": fit_median, "similarity": fit_similarity_ransac}
"""Aggregators by name: ``f(points_prev, points_curr, centre_px, inlier_px, inlier_rel)``."""


def motion_quality(
    n_inliers: int,
    n_tracks: int,
    n_full: int,
    fb_errors_px: NDArray[np.float32] | None,
    fb_max_px: float | None,
) -> float:
    r"""Measurement quality in [0, 1] from inliers, track count and forward-backward error.

    .. math::
        Q = \frac{n_{in}}{N} \cdot \min\left(1, \frac{n_{in}}{n_{full}}\right)
            \cdot \max\left(0, 1 - \frac{e_{fb}}{e_{fb,max}}\right)

    The first factor is the agreement between tracks, the second how many tracks back the
    measurement (``n_full``: the count at which it is fully trusted, the tracker's
    ``min_tracks``), the third how well tracks retrace their path (1 without the check).

    Parameters
    ----------
    n_inliers, n_tracks : int
        Inlier and total track counts (``n_inliers <= n_tracks``).
    n_full : int
        Inlier count at which the second factor reaches 1 (>= 1).
    fb_errors_px : ndarray, shape (n_inliers,), or None
        Forward-backward errors of the inliers, px; :math:`e_{fb}` is their median.
        None when the check is off.
    fb_max_px : float or None
        The forward-backward gate :math:`e_{fb,max}`; None when the check is off.
    """
    if n_tracks <= 0 or n_inliers <= 0:
        return 0.0
    q = (n_inliers / n_tracks) * min(1.0, n_inliers / max(n_full, 1))
    if fb_errors_px is not None and fb_max_px is not None and len(fb_errors_px):
        q *= max(0.0, 1.0 - float(_median(fb_errors_px)) / fb_max_px)
    return float(min(1.0, max(0.0, q)))
