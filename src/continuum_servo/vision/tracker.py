"""KLT feature tracker: Shi-Tomasi corners tracked by pyramidal Lucas-Kanade.

Per frame (``FeatureTracker.update``), DESIGN.md section 1, steps 1 and 2:

1. reject frames without usable texture (blank, saturated, pure noise; see
   :func:`~continuum_servo.vision.image.texture_stats`);
2. track the current features from the previous frame (``cv2.calcOpticalFlowPyrLK``) and,
   with ``fb_check``, back again; drop tracks that OpenCV loses, that do not return within
   ``fb_check`` px of where they started, or that end within ``border_px`` of the edge;
3. aggregate the surviving displacements into one :class:`ImageMotion` (``"median"`` or
   ``"similarity"``, see :mod:`continuum_servo.vision.motion`);
4. only if fewer than ``min_tracks`` tracks survive, detect new corners
   (``cv2.goodFeaturesToTrack``) at least ``min_distance_px`` from every survivor and outside
   the border and the excluded regions (the target marker), up to ``max_features``.

Survivors keep their ids; new corners get new ids, never reused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from continuum_servo.config import FrozenModel
from continuum_servo.vision.image import as_gray, texture_stats
from continuum_servo.vision.motion import (
    AGGREGATORS,
    ImageMotion,
    invalid_motion,
    motion_quality,
)

__all__ = ["Exclusion", "FeatureTracker", "TrackerConfig", "measure_motion"]

Exclusion = NDArray[np.bool_] | NDArray[np.uint8] | Sequence[tuple[ArrayLike, float]]
"""No-detection regions: a (H, W) mask (nonzero: excluded) or ``(centre_px, radius_px)`` circles."""


class TrackerConfig(FrozenModel):
    """Tracker parameters (validated, immutable; loadable from TOML).

    Attributes
    ----------
    max_features : int
        Most corners tracked at once (default 100).
    quality_level : float
        Shi-Tomasi acceptance: minimum eigenvalue at least this fraction of the best
        corner's (``cv2.goodFeaturesToTrack`` ``qualityLevel``, default 0.01).
    min_distance_px : float
        Least distance between corners, new ones included against survivors (default 8).
    block_size_px : int
        Shi-Tomasi gradient averaging window (default 7).
    window_px : int
        Lucas-Kanade window side at each pyramid level (default 21).
    pyramid_levels : int
        Pyramid levels above the full image (``maxLevel``, default 3: motions up to about
        ``window_px / 2 * 2**3`` px).
    lk_max_iterations, lk_epsilon_px : int, float
        Lucas-Kanade stopping criteria per level (default 30 iterations or 0.01 px step).
    min_tracks : int
        Re-detect when fewer tracks survive (default 50); also the inlier count at which
        the quality's track-count factor reaches 1.
    fb_check : float or None
        Largest forward-backward error of a kept track, px (default 1.0); None: no
        backward pass (one LK call per frame instead of two).
    border_px : int
        Width of the image border where no corner is detected and tracks are dropped
        (default 8).
    aggregation : {"median", "similarity"}
        How tracks become one image motion (default "median").
    inlier_px, inlier_rel : float
        A track agrees with the fitted motion when its residual is below
        ``inlier_px + inlier_rel * |median motion|`` (defaults 1.0 px and 0.25): the
        wide-angle view's flow departs from a similarity in proportion to the motion.
    min_inliers : int
        Fewest agreeing tracks for a valid measurement (default 8).
    min_inlier_fraction : float
        Smallest inlier share of the tracks for a valid measurement (default 0.5).
    min_contrast : float
        Frames whose intensity standard deviation is below this are blank or saturated
        (default 4 grey levels).
    min_neighbour_correlation : float
        Frames whose adjacent-pixel correlation is below this are noise (default 0.3).
    """

    max_features: int = Field(100, ge=1)
    quality_level: float = Field(0.01, gt=0.0, lt=1.0)
    min_distance_px: float = Field(8.0, ge=0.0)
    block_size_px: int = Field(7, ge=3)
    window_px: int = Field(21, ge=5)
    pyramid_levels: int = Field(3, ge=0, le=8)
    lk_max_iterations: int = Field(30, ge=1)
    lk_epsilon_px: float = Field(0.01, gt=0.0)
    min_tracks: int = Field(50, ge=1)
    fb_check: float | None = Field(1.0, gt=0.0)
    border_px: int = Field(8, ge=0)
    aggregation: Literal["median", "similarity"] = "median"
    inlier_px: float = Field(1.0, gt=0.0)
    inlier_rel: float = Field(0.25, ge=0.0, le=1.0)
    min_inliers: int = Field(8, ge=2)
    min_inlier_fraction: float = Field(0.5, gt=0.0, le=1.0)
    min_contrast: float = Field(4.0, ge=0.0)
    min_neighbour_correlation: float = Field(0.3, ge=-1.0, le=1.0)

    @model_validator(mode="after")
    def _counts_consistent(self) -> TrackerConfig:
        if self.min_tracks > self.max_features:
            raise ValueError(
                f"min_tracks ({self.min_tracks}) must be <= max_features ({self.max_features})"
            )
        return self

    def lk_params(self) -> dict[str, object]:
        """Keyword arguments of ``cv2.calcOpticalFlowPyrLK`` for this configuration:
        ``winSize``, ``maxLevel`` and the termination ``criteria`` (iterations, px)."""
        return {
            "winSize": (self.window_px, self.window_px),
            "maxLevel": self.pyramid_levels,
            "criteria": (
                cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                self.lk_max_iterations,
                self.lk_epsilon_px,
            ),
        }


class FeatureTracker:
    """Shi-Tomasi / pyramidal Lucas-Kanade tracker with sparse re-detection.

    Parameters
    ----------
    config : TrackerConfig, optional
        Defaults to ``TrackerConfig()``.

    Examples
    --------
    >>> tracker = FeatureTracker(TrackerConfig(aggregation="similarity"))
    >>> for t_s, frame in source:  # doctest: +SKIP
    ...     motion = tracker.update(frame, exclude=[(marker_px, 20.0)])
    ...     if motion.valid:
    ...         use(motion.flow)
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = TrackerConfig() if config is None else config
        c = self.config
        # cached once: the per-frame path reads plain attributes, not the pydantic model
        self._lk = c.lk_params()
        self._aggregate = AGGREGATORS[c.aggregation]
        r = c.min_distance_px + 0.75  # + half a pixel diagonal: survivors are rounded
        k = math.ceil(r)
        yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
        self._survivor_kernel = (xx * xx + yy * yy <= r * r).astype(np.uint8)
        self._shape: tuple[int, int] | None = None
        self._buffers: list[NDArray[np.uint8]] = []
        self.n_frames = 0
        self.n_redetections = 0
        self._next_id = 0
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous frame and all tracks (ids keep counting up)."""
        self._prev: NDArray[np.uint8] | None = None
        self._points = np.zeros((0, 1, 2), dtype=np.float32)
        self._ids = np.zeros(0, dtype=np.int64)

    @property
    def points(self) -> NDArray[np.float32]:
        """Current feature positions in the last frame, shape (N, 2), px (a copy)."""
        return self._points.reshape(-1, 2).copy()

    @property
    def ids(self) -> NDArray[np.int64]:
        """Ids of :attr:`points`, shape (N,) (a copy)."""
        return self._ids.copy()

    # -- per frame ------------------------------------------------------------------------
    def update(
        self,
        frame: NDArray[np.uint8],
        exclude: Exclusion | None = None,
        *,
        contrast: float | None = None,
        owned: bool = False,
    ) -> ImageMotion:
        """Track into ``frame`` and measure the image motion since the previous frame.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
            Grayscale or BGR frame, same size as the previous one.
        exclude : ndarray, shape (H, W), or sequence of (centre_px, radius_px), optional
            Regions where no new corners are detected (e.g. the target marker): a mask
            whose nonzero pixels are excluded, or circles ``((x, y), r)`` in px.
        contrast : float, optional
            The grey frame's intensity std on every
            :data:`~continuum_servo.vision.image.CONTRAST_ROW_STRIDE`-th row, when the
            caller measured it (the safety gate's :class:`~continuum_servo.safety.
            Admission`); None: the tracker measures it (:func:`texture_stats`).
        owned : bool
            The caller leaves ``frame`` unwritten until the next call (the safety gate's
            kept copy, :attr:`~continuum_servo.safety.Admission.kept_frame`): the
            tracker keeps it as its previous frame without copying it. False (default):
            the tracker copies a grey frame, so the caller may reuse its array.

        Returns
        -------
        ImageMotion
            Invalid (quality 0, zero flow) on the first frame, after a rejected frame, and
            when too few tracks agree; never NaN.

        Raises
        ------
        ValueError
            Bad dtype or shape, a size change, or a malformed ``exclude``.
        """
        gray = as_gray(frame)
        if self._prev is not None and gray.shape != self._prev.shape:
            raise ValueError(f"frame shape changed from {self._prev.shape} to {gray.shape}")
        self.n_frames += 1
        c = self.config
        contrast, rho = texture_stats(gray, contrast)
        if contrast < c.min_contrast:
            self.reset()
            return invalid_motion(f"low contrast ({contrast:.1f} grey levels): blank or saturated")
        if rho < c.min_neighbour_correlation:
            self.reset()
            return invalid_motion(f"noise-like frame (neighbour correlation {rho:.2f})")
        if not owned:
            gray = self._own(gray, frame)
        if self._prev is None:
            self._setup(gray.shape)
            self._redetect(gray, exclude)
            self._prev = gray
            return invalid_motion("first frame")

        motion = self._track(self._prev, gray)
        if len(self._points) < c.min_tracks:
            self._redetect(gray, exclude)
        self._prev = gray
        return motion

    def _own(self, gray: NDArray[np.uint8], frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Copy a caller's grayscale array into one of two ping-pong buffers.

        The tracker keeps the previous frame; a caller may reuse its array for the next one.
        """
        if gray is not frame:
            return gray  # already a fresh conversion
        if not self._buffers or self._buffers[0].shape != gray.shape:
            self._buffers = [np.empty_like(gray), np.empty_like(gray)]
        buf = self._buffers[0] if self._buffers[0] is not self._prev else self._buffers[1]
        np.copyto(buf, gray)
        return buf

    def _setup(self, shape: tuple[int, int]) -> None:
        if shape == self._shape:
            return
        self._shape = shape
        h, w = shape
        b = self.config.border_px
        self._lo = float(b)
        # (x, y); whole numbers, exact in float32: the float32 points compare without a cast
        self._hi = np.array([w - 1 - b, h - 1 - b], dtype=np.float32)
        self._centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        self._border_mask = np.zeros(shape, dtype=np.uint8)
        self._border_mask[b : h - b, b : w - b] = 255
        self._dots = np.zeros(shape, dtype=np.uint8)

    def _track(self, prev: NDArray[np.uint8], curr: NDArray[np.uint8]) -> ImageMotion:
        c = self.config
        p0 = self._points
        if len(p0) == 0:
            return invalid_motion("no features to track")
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, curr, p0, None, **self._lk)
        good = status.ravel() == 1
        if c.fb_check is not None:
            p0_back, status_back, _ = cv2.calcOpticalFlowPyrLK(curr, prev, p1, None, **self._lk)
            d = (p0_back - p0).reshape(-1, 2)
            fb_err = np.hypot(d[:, 0], d[:, 1])
            good &= (status_back.ravel() == 1) & (fb_err < c.fb_check)
        pc = p1.reshape(-1, 2)
        inside = (pc >= self._lo) & (pc <= self._hi)  # inside the border, per coordinate
        good &= inside[:, 0]  # both columns: .all(axis=1)'s verdict without its dispatch
        good &= inside[:, 1]
        pp, ids = p0.reshape(-1, 2), self._ids
        fb_good = fb_err if c.fb_check is not None else None
        if not good.all():  # most frames keep every track: no copies then
            pp, pc, ids = pp[good], pc[good], ids[good]
            fb_good = fb_good[good] if fb_good is not None else None
        motion = self._measure(pp, pc, ids, fb_good)
        # keep what agrees with a valid fit; without one, agreement means nothing
        keep = motion.inliers if motion.valid else slice(None)
        self._points = pc[keep].reshape(-1, 1, 2)
        self._ids = ids[keep]
        return motion

    def _measure(
        self,
        pp: NDArray[np.float32],
        pc: NDArray[np.float32],
        ids: NDArray[np.int64],
        fb_err: NDArray[np.float32] | None,
    ) -> ImageMotion:
        c = self.config
        n = len(pp)
        if n < c.min_inliers:
            return invalid_motion(f"too few tracks ({n} < {c.min_inliers})", pp, pc, ids)
        fit = self._aggregate(pp, pc, self._centre, c.inlier_px, c.inlier_rel)
        if fit is None:
            return invalid_motion("no motion fit", pp, pc, ids)
        n_in = int(np.count_nonzero(fit.inliers))
        if n_in < c.min_inliers:
            return invalid_motion(
                f"too few inliers ({n_in} < {c.min_inliers})", pp, pc, ids, fit.inliers
            )
        if n_in < c.min_inlier_fraction * n:
            return invalid_motion(
                f"inconsistent flow ({n_in} of {n} tracks agree)", pp, pc, ids, fit.inliers
            )
        fb_in = fb_err[fit.inliers] if fb_err is not None else None
        quality = motion_quality(n_in, n, c.min_tracks, fb_in, c.fb_check)
        return ImageMotion(
            flow=np.asarray(fit.flow, dtype=np.float64),
            points_prev=pp,
            points_curr=pc,
            ids=ids,
            inliers=fit.inliers,
            rotation_rad=fit.rotation_rad,
            scale=fit.scale,
            quality=quality,
            n_tracks=n,
            valid=True,
        )

    def _redetect(self, gray: NDArray[np.uint8], exclude: Exclusion | None) -> None:
        """Add corners up to ``max_features``, at least ``min_distance_px`` from survivors."""
        c = self.config
        n_keep = len(self._points)
        wanted = c.max_features - n_keep
        if wanted <= 0:
            return
        mask = self._border_mask.copy()
        if exclude is not None:
            _apply_exclusion(mask, exclude)
        if n_keep:
            # one dilation of the survivors' pixels blocks a disc around each of them
            h, w = gray.shape
            r = np.rint(self._points.reshape(-1, 2)).astype(np.intp)
            np.clip(r[:, 0], 0, w - 1, out=r[:, 0])
            np.clip(r[:, 1], 0, h - 1, out=r[:, 1])
            self._dots.fill(0)
            self._dots[r[:, 1], r[:, 0]] = 255
            mask[cv2.dilate(self._dots, self._survivor_kernel) != 0] = 0
        corners = cv2.goodFeaturesToTrack(
            gray,
            maxCorners=wanted,
            qualityLevel=c.quality_level,
            minDistance=c.min_distance_px,
            mask=mask,
            blockSize=c.block_size_px,
        )
        self.n_redetections += 1
        if corners is None:
            return
        corners = corners.astype(np.float32).reshape(-1, 1, 2)
        new_ids = np.arange(self._next_id, self._next_id + len(corners), dtype=np.int64)
        self._next_id += len(corners)
        self._points = np.concatenate([self._points, corners])
        self._ids = np.concatenate([self._ids, new_ids])


def _apply_exclusion(mask: NDArray[np.uint8], exclude: Exclusion) -> None:
    """Zero the excluded pixels of a detection mask (in place)."""
    if isinstance(exclude, np.ndarray):
        if exclude.shape != mask.shape:
            raise ValueError(f"exclude mask must have shape {mask.shape}, got {exclude.shape}")
        mask[exclude.astype(bool)] = 0
        return
    for item in exclude:
        try:
            centre, radius = item
            cx, cy = (float(v) for v in np.asarray(centre, dtype=np.float64).reshape(2))
            rad = float(radius)
        except (TypeError, ValueError):
            raise ValueError(f"exclude circles must be ((x, y), radius_px), got {item!r}") from None
        if not (math.isfinite(cx) and math.isfinite(cy) and rad >= 0):
            raise ValueError(f"exclude circle needs a finite centre and radius >= 0, got {item!r}")
        cv2.circle(mask, (round(cx), round(cy)), math.ceil(rad), 0, thickness=-1)


def measure_motion(
    reference_image: NDArray[np.uint8],
    moving_image: NDArray[np.uint8],
    *,
    method: Literal["median", "similarity"] = "median",
    config: TrackerConfig | None = None,
    exclude: Exclusion | None = None,
) -> ImageMotion:
    """Image motion from ``reference_image`` to ``moving_image`` (two frames).

    Detects corners in the reference image and tracks them exactly as
    :meth:`FeatureTracker.update` does, with the aggregator ``method``.

    Parameters
    ----------
    reference_image, moving_image : ndarray of uint8, shape (H, W) or (H, W, 3)
        The earlier and the later frame (same size).
    method : {"median", "similarity"}
        Aggregator (overrides ``config.aggregation``).
    config : TrackerConfig, optional
        Detection, tracking and validity parameters.
    exclude : mask or circles, optional
        Regions of the reference image where no corners are detected.

    Returns
    -------
    ImageMotion
        ``flow`` is the motion of the scene from the reference to the moving image, px.
    """
    base = TrackerConfig() if config is None else config
    if method not in AGGREGATORS:
        raise ValueError(f"method must be one of {sorted(AGGREGATORS)}, got {method!r}")
    tracker = FeatureTracker(base.model_copy(update={"aggregation": method}))
    first = tracker.update(reference_image, exclude=exclude)
    if first.reason != "first frame":
        return first  # the reference itself was rejected
    return tracker.update(moving_image)
