"""Target marker detection: the pixel position the controller drives to the image centre.

Two detectors share one interface, ``detect(frame, roi_hint=None) -> (2,) px or None``:

- :class:`ArucoMarkerDetector`: an ArUco square (``cv2.aruco.ArucoDetector``, sub-pixel
  corner refinement); the centre is where the diagonals of the four refined corners cross,
  the exact image of the square's centre under any perspective (a homography maps lines
  to lines), which the mean of the corners is only for affine views.
- :class:`DotMarkerDetector`: a coloured dot (HSV threshold, largest blob, centroid from
  image moments) for BGR frames, an intensity threshold on grayscale frames.

With ``roi_hint`` (e.g. the last centre) the search runs in a window around it first and
falls back to the whole frame, which keeps a 30 fps loop cheap. :class:`MarkerSearch` is
that search across frames: near the last fix first, and while the marker stays lost a
cheaper whole-frame search (``sweep=False``) between full ones.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.vision.image import as_gray

__all__ = [
    "ArucoMarkerDetector",
    "DotMarkerDetector",
    "MarkerDetector",
    "MarkerSearch",
    "make_marker_detector",
    "quad_centre",
]


class MarkerDetector(Protocol):
    """What the controller needs from a marker detector."""

    def detect(
        self, frame: NDArray[np.uint8], roi_hint: ArrayLike | None = None, *, sweep: bool = True
    ) -> NDArray[np.float64] | None:
        """Marker centre ``(x, y)`` px, shape (2,), or None when not visible.

        ``sweep=False`` allows a cheaper whole-frame search that may miss a marker the full
        one finds (:class:`MarkerSearch` uses it while the marker stays lost).
        """
        ...


def _roi(
    shape: tuple[int, ...], hint: ArrayLike | None, half_px: int
) -> tuple[int, int, int, int] | None:
    """Window ``(x0, y0, x1, y1)`` of half-side ``half_px`` around ``hint``, clipped, or None."""
    if hint is None:
        return None
    if not (isinstance(hint, np.ndarray) and hint.dtype == np.float64 and hint.shape == (2,)):
        hint = np.asarray(hint, dtype=np.float64).reshape(2)  # (the last fix already is)
    hx, hy = hint.tolist()
    if not (math.isfinite(hx) and math.isfinite(hy)):
        return None
    h, w = shape[:2]
    x0, y0 = max(0, round(hx) - half_px), max(0, round(hy) - half_px)
    x1, y1 = min(w, round(hx) + half_px + 1), min(h, round(hy) + half_px + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return x0, y0, x1, y1


def quad_centre(corners_px: ArrayLike) -> NDArray[np.float64]:
    r"""Crossing of the diagonals of a quadrilateral, the projective centre of a square.

    Solves :math:`c_0 + a (c_2 - c_0) = c_1 + b (c_3 - c_1)` for ``a`` and returns
    :math:`c_0 + a (c_2 - c_0)`; falls back to the mean of the corners when the diagonals
    are (numerically) parallel.

    Parameters
    ----------
    corners_px : array_like, shape (4, 2)
        Corners in order around the quadrilateral, px.

    Returns
    -------
    ndarray, shape (2,)
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    # Python floats: the same IEEE operations as on the array's elements, without their
    # overhead (the first frame-rate call of the detector)
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = c.tolist()
    d0x, d0y, d1x, d1y = x2 - x0, y2 - y0, x3 - x1, y3 - y1
    denom = d0x * d1y - d0y * d1x
    if abs(denom) < 1e-9 * ((d0x * d0x + d0y * d0y) + (d1x * d1x + d1y * d1y)):
        return c.mean(axis=0)
    a = ((x1 - x0) * d1y - (y1 - y0) * d1x) / denom
    return np.array([x0 + a * d0x, y0 + a * d0y])


def _aruco_parameters(
    threshold_px: int | None = None,
    max_threshold_px: int | None = None,
    min_perimeter_rate: float | None = None,
) -> cv2.aruco.DetectorParameters:
    """Sub-pixel corners and OpenCV's adaptive-threshold windows 3, 13, 23 px, or fewer.

    ``threshold_px`` fixes one window (odd px); ``max_threshold_px`` keeps the default
    windows up to it (13: 3 and 13 px); ``min_perimeter_rate`` is OpenCV's
    ``minMarkerPerimeterRate``: contours of fewer points than it times the searched
    image's longer side are dropped before they are decoded (OpenCV's default 0.03).
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    if threshold_px is not None:
        params.adaptiveThreshWinSizeMin = threshold_px
        params.adaptiveThreshWinSizeMax = threshold_px
    if max_threshold_px is not None:
        params.adaptiveThreshWinSizeMax = max_threshold_px
    if min_perimeter_rate is not None:
        params.minMarkerPerimeterRate = min_perimeter_rate
    return params


class ArucoMarkerDetector:
    """ArUco marker centre with sub-pixel corner refinement.

    Parameters
    ----------
    dictionary : str
        Name of a predefined ``cv2.aruco`` dictionary (default ``"DICT_4X4_50"``).
    marker_id : int
        Id of the target marker in that dictionary (default 0); other markers are ignored.
    roi_half_px : int
        Half-side of the window searched around ``roi_hint`` first (default 60 px); it must
        hold the whole marker.
    roi_threshold_px : int
        Adaptive-threshold window (odd, px) of the search around ``roi_hint``. The
        whole-frame search sweeps OpenCV's default windows 3, 13 and 23 px, which finds a
        marker of any size; the window search uses this one size only (default 13 px,
        about one bit cell of a 4x4 marker 60-80 px wide), 2-3 times cheaper with the same
        corners (docs/vision.md). A marker it misses is still found by the whole-frame
        search that follows.
    min_perimeter_px : int
        Shortest contour (its points, px) that the window search and the search of a
        lost marker (``detect(..., sweep=False)``) decode (default 80: about 4 x the side
        of a marker 20 px wide seen square-on, 2.8 x at 45 deg; the study's markers are
        55-90 px wide). Shorter contours, most of the texture's, are dropped before they
        are decoded, which halves the window search's cost with the same corners
        (docs/vision.md); the full sweep keeps OpenCV's 0.03 x the frame's longer side,
        so a smaller marker is still found there.

    Raises
    ------
    InputError
        Unknown dictionary, an id outside it, or a bad option.
    """

    def __init__(
        self,
        dictionary: str = "DICT_4X4_50",
        marker_id: int = 0,
        roi_half_px: int = 60,
        roi_threshold_px: int = 13,
        min_perimeter_px: int = 80,
    ) -> None:
        code = getattr(cv2.aruco, dictionary, None) if dictionary.startswith("DICT_") else None
        if not isinstance(code, int):
            raise InputError(f"marker option 'dictionary': unknown ArUco dictionary {dictionary!r}")
        self.dictionary = cv2.aruco.getPredefinedDictionary(code)
        n_markers = self.dictionary.bytesList.shape[0]
        if not 0 <= marker_id < n_markers:
            raise InputError(
                f"marker option 'marker_id': {marker_id} not in {dictionary} (0..{n_markers - 1})"
            )
        if roi_half_px < 8:
            raise InputError(f"marker option 'roi_half_px': must be >= 8, got {roi_half_px}")
        if roi_threshold_px < 3 or roi_threshold_px % 2 == 0:
            raise InputError(
                f"marker option 'roi_threshold_px': must be odd and >= 3, got {roi_threshold_px}"
            )
        if min_perimeter_px < 4:
            raise InputError(
                f"marker option 'min_perimeter_px': must be >= 4, got {min_perimeter_px}"
            )
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, _aruco_parameters())
        # The window search thresholds at one scale only (see roi_threshold_px): the
        # default sweep's 3 px window turns the texture into hundreds of candidate
        # contours, and filtering them, not the pixel count, is what a search costs; the
        # short ones go before they are decoded (min_perimeter_px over the window's side).
        self._roi_detector = cv2.aruco.ArucoDetector(
            self.dictionary,
            _aruco_parameters(
                roi_threshold_px, min_perimeter_rate=min_perimeter_px / (2 * roi_half_px + 1)
            ),
        )
        # detect(sweep=False), by the frame's longer side: the sweep without its 23 px
        # window and without short contours (MarkerSearch's search of a lost marker; on
        # lost frames it found what the full sweep found, docs/vision.md)
        self._lost_detectors: dict[int, cv2.aruco.ArucoDetector] = {}
        self.marker_id = marker_id
        self.roi_half_px = roi_half_px
        self.min_perimeter_px = min_perimeter_px

    def detect(
        self, frame: NDArray[np.uint8], roi_hint: ArrayLike | None = None, *, sweep: bool = True
    ) -> NDArray[np.float64] | None:
        """Centre of marker ``marker_id``, shape (2,) px, or None when it is not visible.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
        roi_hint : array_like, shape (2,), optional
            Where the marker probably is (last centre), px.
        sweep : bool
            Whether the whole-frame search (without a hint, or after the window's missed)
            sweeps OpenCV's adaptive-threshold windows 3, 13 and 23 px (True: a marker of
            any size), or 3 and 13 px only on contours of ``min_perimeter_px`` or more
            (False: about half the cost, and not bound to give the full sweep's result;
            on lost markers it did, docs/vision.md).
        """
        gray = as_gray(frame)
        window = _roi(gray.shape, roi_hint, self.roi_half_px)
        if window is not None:
            x0, y0, x1, y1 = window
            # a view: OpenCV reads the window's rows in place (its row stride is the frame's)
            found = self._find(gray[y0:y1, x0:x1], self._roi_detector)
            if found is not None:  # quad_centre's array is a new one: shifted in place
                found[0] += x0  # (element by element: no array made of the offsets)
                found[1] += y0
                return found
        return self._find(gray, self._detector if sweep else self._lost_detector(gray.shape))

    def _lost_detector(self, shape: tuple[int, ...]) -> cv2.aruco.ArucoDetector:
        """The search of a lost marker in a frame of ``shape`` (made once per longer side)."""
        side = max(shape[:2])
        detector = self._lost_detectors.get(side)
        if detector is None:
            params = _aruco_parameters(
                max_threshold_px=13, min_perimeter_rate=self.min_perimeter_px / side
            )
            detector = self._lost_detectors[side] = cv2.aruco.ArucoDetector(self.dictionary, params)
        return detector

    def corners(
        self, frame: NDArray[np.uint8], detector: cv2.aruco.ArucoDetector | None = None
    ) -> NDArray[np.float64] | None:
        """The four refined corners of marker ``marker_id``, shape (4, 2) px, or None.

        ``detector`` defaults to the whole-frame one (all threshold windows).
        """
        detector = self._detector if detector is None else detector
        return self._quad(as_gray(frame), detector)

    def _quad(
        self, gray: NDArray[np.uint8], detector: cv2.aruco.ArucoDetector
    ) -> NDArray[np.float64] | None:
        """:meth:`corners` of a grey image already checked (a window's view is passed as
        it is: OpenCV copies its rows into the detector's own image either way)."""
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None:
            return None
        found = ids.ravel().tolist()
        if self.marker_id not in found:
            return None
        return corners[found.index(self.marker_id)].astype(np.float64).reshape(4, 2)

    def _find(
        self, gray: NDArray[np.uint8], detector: cv2.aruco.ArucoDetector
    ) -> NDArray[np.float64] | None:
        quad = self._quad(gray, detector)
        return None if quad is None else quad_centre(quad)


class DotMarkerDetector:
    """Centroid of a coloured (BGR) or dark / bright (grayscale) dot.

    BGR frames: pixels whose HSV value lies in ``[hsv_low, hsv_high]`` (OpenCV ranges,
    H in [0, 180); a low hue above the high hue wraps through 0, for red); grayscale frames:
    pixels below (``gray_polarity="dark"``) or above (``"bright"``) ``gray_threshold``.
    The largest connected blob of at least ``min_area_px`` pixels is the dot; its centre is
    the centroid of the blob's pixels, :math:`(m_{10} / m_{00}, m_{01} / m_{00})`. A blob
    that the ``roi_hint`` window cuts is discarded for a whole-frame search; a dot cut by
    the frame edge still gives the centroid of its visible part.

    Parameters
    ----------
    hsv_low, hsv_high : tuple of 3 int
        HSV bounds (default a saturated red: ``(170, 120, 30)`` to ``(10, 255, 255)``; the low
        value bound is low because the LED fall-off darkens the edge of the view).
    gray_threshold : int
        Intensity threshold for grayscale frames (default 40).
    gray_polarity : {"dark", "bright"}
        Whether the dot is darker or brighter than the threshold.
    min_area_px : int
        Smallest blob accepted (default 12 px).
    roi_half_px : int
        Half-side of the window searched around ``roi_hint`` first (default 60 px).
    """

    def __init__(
        self,
        hsv_low: tuple[int, int, int] = (170, 120, 30),
        hsv_high: tuple[int, int, int] = (10, 255, 255),
        gray_threshold: int = 40,
        gray_polarity: Literal["dark", "bright"] = "dark",
        min_area_px: int = 12,
        roi_half_px: int = 60,
    ) -> None:
        for name, bound in (("hsv_low", hsv_low), ("hsv_high", hsv_high)):
            b = tuple(int(v) for v in bound)
            if len(b) != 3 or not (0 <= b[0] < 180 and 0 <= b[1] <= 255 and 0 <= b[2] <= 255):
                raise InputError(
                    f"marker option '{name}': expected (H in 0..179, S, V in 0..255), got {bound}"
                )
        if not 0 <= gray_threshold <= 255:
            raise InputError(
                f"marker option 'gray_threshold': must be in 0..255, got {gray_threshold}"
            )
        if gray_polarity not in ("dark", "bright"):
            raise InputError(
                f"marker option 'gray_polarity': expected 'dark' or 'bright', got {gray_polarity!r}"
            )
        if min_area_px < 1 or roi_half_px < 8:
            raise InputError("marker options 'min_area_px' >= 1 and 'roi_half_px' >= 8 required")
        self.hsv_low = np.array(hsv_low, dtype=np.uint8)
        self.hsv_high = np.array(hsv_high, dtype=np.uint8)
        self.gray_threshold = int(gray_threshold)
        self.gray_polarity = gray_polarity
        self.min_area_px = int(min_area_px)
        self.roi_half_px = int(roi_half_px)

    def detect(
        self, frame: NDArray[np.uint8], roi_hint: ArrayLike | None = None, *, sweep: bool = True
    ) -> NDArray[np.float64] | None:
        """Dot centre, shape (2,) px, or None when no blob is large enough.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
            BGR uses the HSV range, grayscale the intensity threshold.
        roi_hint : array_like, shape (2,), optional
            Where the dot probably is (last centre), px.
        sweep : bool
            The interface's (:class:`MarkerDetector`); a dot's whole-frame search is one
            threshold, the same either way.
        """
        as_gray(frame)  # validates dtype and shape
        h, w = frame.shape[:2]
        window = _roi(frame.shape, roi_hint, self.roi_half_px)
        if window is not None:
            x0, y0, x1, y1 = window
            found = self._find(frame[y0:y1, x0:x1])
            if found is not None:
                centre, (bx0, by0, bx1, by1) = found
                # a blob cut by a window edge inside the image is only part of the dot
                cut = (bx0 == 0 < x0) or (by0 == 0 < y0) or (bx1 == x1 - x0 and x1 < w)
                cut = cut or (by1 == y1 - y0 and y1 < h)
                if not cut:
                    return centre + np.array([x0, y0], dtype=np.float64)
        found = self._find(frame)
        return None if found is None else found[0]

    def mask(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Binary mask (0 / 255) of the pixels that belong to a dot, shape (H, W)."""
        if frame.ndim == 3:
            hsv = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_BGR2HSV)
            lo, hi = self.hsv_low, self.hsv_high
            if lo[0] <= hi[0]:
                return cv2.inRange(hsv, lo, hi)
            # hue range wraps through 0 (red): [lo_h, 179] or [0, hi_h]
            upper = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], dtype=np.uint8))
            lower = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], dtype=np.uint8), hi)
            return cv2.bitwise_or(upper, lower)
        mode = cv2.THRESH_BINARY_INV if self.gray_polarity == "dark" else cv2.THRESH_BINARY
        # THRESH_BINARY keeps > t; the dark dot wants < t, i.e. not (>= t) = not (> t - 1)
        t = self.gray_threshold - 1 if self.gray_polarity == "dark" else self.gray_threshold
        _, m = cv2.threshold(np.ascontiguousarray(frame), t, 255, mode)
        return m

    def _find(
        self, frame: NDArray[np.uint8]
    ) -> tuple[NDArray[np.float64], tuple[int, int, int, int]] | None:
        """Centroid of the largest blob and its bounding box ``(x0, y0, x1, y1)`` (exclusive)."""
        n, _, stats, centroids = cv2.connectedComponentsWithStats(self.mask(frame), connectivity=8)
        if n <= 1:
            return None
        areas = stats[1:, cv2.CC_STAT_AREA]
        best = int(np.argmax(areas))
        if areas[best] < self.min_area_px:
            return None
        x, y, bw, bh = (int(v) for v in stats[best + 1, :4])
        return np.asarray(centroids[best + 1], dtype=np.float64), (x, y, x + bw, y + bh)


class MarkerSearch:
    """A marker followed across frames: near its last fix first, cheaply while it is lost.

    Each frame is searched with :meth:`MarkerDetector.detect` around the last fix (the
    whole frame when there is none). While the marker stays lost, the whole-frame search
    after the window's is the detector's cheaper one (``sweep=False``, for ArUco two
    adaptive-threshold windows instead of three, and no short contours) except on the
    first lost frame and every ``full_sweep_every``-th after it (lost frames 1, 11, 21,
    ... by default), which sweep in full; a frame without a fix yet (the first, or after
    :meth:`reset`) always sweeps in full. A lost marker (a diverged trial) thus costs
    about half a full search a frame (docs/vision.md), and one the cheap search misses is
    found within ``full_sweep_every`` frames.

    Parameters
    ----------
    detector : MarkerDetector
    full_sweep_every : int
        Lost frames from one full sweep to the next (>= 1; 1 sweeps every frame in full).

    Raises
    ------
    InputError
        ``full_sweep_every`` below 1.
    """

    def __init__(self, detector: MarkerDetector, full_sweep_every: int = 10) -> None:
        if full_sweep_every < 1:
            raise InputError(
                f"marker search 'full_sweep_every': must be >= 1, got {full_sweep_every}"
            )
        self.detector = detector
        self.full_sweep_every = int(full_sweep_every)
        self._last_px: NDArray[np.float64] | None = None
        self._lost = 0

    @property
    def last_px(self) -> NDArray[np.float64] | None:
        """The last fix, shape (2,) px, or None (none yet, or since :meth:`reset`)."""
        return self._last_px

    def find(self, frame: NDArray[np.uint8]) -> NDArray[np.float64] | None:
        """The marker's centre in ``frame``, shape (2,) px, or None when it is not found.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
        """
        sweep = self._last_px is None or self._lost % self.full_sweep_every == 0
        found = self.detector.detect(frame, roi_hint=self._last_px, sweep=sweep)
        if found is None:
            if self._last_px is not None:
                self._lost += 1
            return None
        self._last_px, self._lost = found, 0
        return found

    def reset(self) -> None:
        """Forget the last fix: the next frame is searched whole, in full."""
        self._last_px, self._lost = None, 0


def make_marker_detector(kind: str, **options: object) -> ArucoMarkerDetector | DotMarkerDetector:
    """Marker detector by name: ``"aruco"`` or ``"dot"``, with its keyword options.

    Raises
    ------
    InputError
        Unknown kind or option.
    """
    classes = {"aruco": ArucoMarkerDetector, "dot": DotMarkerDetector}
    if kind not in classes:
        raise InputError(f"marker kind: expected one of {sorted(classes)}, got {kind!r}")
    try:
        return classes[kind](**options)  # type: ignore[arg-type]
    except TypeError as exc:
        raise InputError(f"marker options for {kind!r}: {exc}") from None
