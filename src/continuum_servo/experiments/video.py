"""The camera view with the controller's overlays, written as a video.

Overlays per frame: the detected marker (circle), the tracked flow vectors (scaled
lines from each track's previous to current position), the command arrow ``c`` from
the image centre, the set-point cross, and a text line with time and theta_hat.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError

__all__ = ["OverlayVideoWriter", "draw_overlay"]

_GREEN = (60, 220, 60)
_YELLOW = (0, 220, 255)
_RED = (40, 40, 255)
_WHITE = (255, 255, 255)


def _pt(xy: ArrayLike) -> tuple[int, int]:
    x, y = np.asarray(xy, dtype=np.float64)
    return round(x), round(y)


def draw_overlay(
    frame: NDArray[np.uint8],
    *,
    centre_px: ArrayLike,
    target_px: ArrayLike | None,
    points_prev: ArrayLike | None = None,
    points_curr: ArrayLike | None = None,
    command_px: ArrayLike | None = None,
    theta_hat_rad: float | None = None,
    t_s: float | None = None,
    flow_scale: float = 4.0,
    command_scale: float = 10.0,
) -> NDArray[np.uint8]:
    """Return a BGR copy of ``frame`` with the overlays drawn.

    Parameters
    ----------
    frame : ndarray, shape (H, W) or (H, W, 3), uint8
    centre_px : array_like, shape (2,)
        Set-point (image centre).
    target_px : array_like, shape (2,), or None
        Detected marker centre.
    points_prev, points_curr : array_like, shape (N, 2), optional
        Tracks of the last flow measurement; drawn ``flow_scale`` times longer.
    command_px : array_like, shape (2,), optional
        Image-space command ``c`` (px/frame), drawn ``command_scale`` times longer.
    theta_hat_rad, t_s : float, optional
        Printed in the corner.
    """
    img = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    c = np.asarray(centre_px, dtype=np.float64)
    cv2.drawMarker(img, _pt(c), _WHITE, cv2.MARKER_CROSS, 14, 1)
    if points_prev is not None and points_curr is not None:
        p0 = np.asarray(points_prev, dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(points_curr, dtype=np.float64).reshape(-1, 2)
        ends = p1 + (p1 - p0) * (flow_scale - 1.0)
        ok = np.all(np.isfinite(ends), axis=1) & np.all(np.isfinite(p1), axis=1)
        for a, b in zip(p1[ok], ends[ok], strict=True):
            cv2.line(img, _pt(a), _pt(b), _GREEN, 1, cv2.LINE_AA)
    if command_px is not None and np.all(np.isfinite(command_px)):
        tip = c + command_scale * np.asarray(command_px, dtype=np.float64)
        if np.hypot(*(tip - c)) >= 1.0:
            cv2.arrowedLine(img, _pt(c), _pt(tip), _YELLOW, 2, cv2.LINE_AA, tipLength=0.25)
    if target_px is not None and np.all(np.isfinite(target_px)):
        cv2.circle(img, _pt(target_px), 10, _RED, 2, cv2.LINE_AA)
    parts = []
    if t_s is not None:
        parts.append(f"t={t_s:5.1f}s")
    if theta_hat_rad is not None and math.isfinite(theta_hat_rad):
        parts.append(f"theta_hat={math.degrees(theta_hat_rad):+6.1f}deg")
    if parts:
        cv2.putText(
            img, "  ".join(parts), (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _WHITE, 1, cv2.LINE_AA
        )
    return img


class OverlayVideoWriter:
    """Write BGR frames to a video file (``.mp4`` with the mp4v codec, ``.avi`` with MJPG).

    Raises
    ------
    InputError
        If the file cannot be opened for writing (names the path).
    """

    def __init__(self, path: str | Path, fps: float, size_px: tuple[int, int]) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".mp4", ".avi"):
            raise InputError(
                "expected a .mp4 or .avi file name", field="video", value=str(self.path)
            )
        fourcc = cv2.VideoWriter_fourcc(*("mp4v" if suffix == ".mp4" else "MJPG"))
        self._writer = cv2.VideoWriter(str(self.path), fourcc, float(fps), size_px)
        if not self._writer.isOpened():
            raise InputError("cannot open for writing", field="video", value=str(self.path))
        self.frames = 0

    def write(self, bgr: NDArray[np.uint8]) -> None:
        """Append one BGR frame of the configured size."""
        self._writer.write(bgr)
        self.frames += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> OverlayVideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
