"""Frame validation, grayscale conversion and the texture statistics behind frame rejection.

A frame is a ``uint8`` array of shape ``(H, W)`` (grayscale) or ``(H, W, 3)`` (BGR, OpenCV
order). Anything else is a programming error and raises :class:`ValueError`.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["CONTRAST_ROW_STRIDE", "as_gray", "texture_stats"]

CONTRAST_ROW_STRIDE = 4
"""Rows sampled by :func:`texture_stats` and by the safety gate's exposure check: every 4th
row keeps the statistic's cost near 10 us on a 400 x 380 frame while still averaging over
~38 000 horizontal neighbour pairs. The gate hands its contrast of these rows on to the
tracker (:class:`~continuum_servo.safety.Admission`), which then does not compute it again."""


def as_gray(frame: NDArray[np.uint8], name: str = "frame") -> NDArray[np.uint8]:
    """Check a frame and return it as a C-contiguous grayscale image.

    Parameters
    ----------
    frame : ndarray of uint8, shape (H, W) or (H, W, 3)
        Grayscale or BGR frame.
    name : str
        What to call the array in error messages.

    Returns
    -------
    ndarray of uint8, shape (H, W)
        The frame itself when it is already contiguous grayscale (no copy), else the
        ``cv2.COLOR_BGR2GRAY`` conversion.

    Raises
    ------
    ValueError
        Wrong type, dtype, number of dimensions or channels, or a frame smaller than 8 x 8.
    """
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8, got {frame.dtype}")
    if frame.ndim == 3 and frame.shape[2] == 3:
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    elif frame.ndim == 2:
        gray = frame if frame.flags.c_contiguous else np.ascontiguousarray(frame)
    else:
        raise ValueError(f"{name} must have shape (H, W) or (H, W, 3), got {frame.shape}")
    if gray.shape[0] < 8 or gray.shape[1] < 8:
        raise ValueError(f"{name} must be at least 8 x 8 px, got {gray.shape}")
    return gray


def texture_stats(gray: NDArray[np.uint8], contrast: float | None = None) -> tuple[float, float]:
    r"""Contrast and horizontal neighbour correlation of a grayscale frame.

    On every 4th row, with :math:`\sigma^2` the intensity variance and
    :math:`D = \langle (I(x+1, y) - I(x, y))^2 \rangle` the mean squared horizontal
    difference,

    .. math::
        \rho = 1 - \frac{D}{2 \sigma^2},

    the correlation coefficient of horizontally adjacent pixels (for a stationary image).
    Photographs and rendered scenes are smooth at the pixel scale (:math:`\rho` about 0.75
    for grass, above 0.95 for most scenes), while independent per-pixel noise gives
    :math:`\rho \approx 0` whatever its amplitude: this separates a real textured frame
    from a pure-noise frame without any threshold on intensity.

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
    contrast : float, optional
        :math:`\sigma` of these rows when the caller has it already (``cv2.meanStdDev``
        of ``gray[::CONTRAST_ROW_STRIDE]``, as the safety gate takes it); None computes it.

    Returns
    -------
    contrast : float
        Intensity standard deviation :math:`\sigma`, grey levels (0 for a blank or
        saturated frame).
    neighbour_correlation : float
        :math:`\rho` in [-1, 1]; 0 when the frame has no contrast.
    """
    rows = gray[::CONTRAST_ROW_STRIDE]  # a strided view; OpenCV reads it without a copy
    if contrast is None:
        _, std = cv2.meanStdDev(rows)
        contrast = float(std[0, 0])
    sigma = float(contrast)
    if sigma <= 0.0:
        return 0.0, 0.0
    n_pairs = rows.shape[0] * (rows.shape[1] - 1)
    d2 = cv2.norm(rows[:, 1:], rows[:, :-1], cv2.NORM_L2SQR) / n_pairs
    return sigma, 1.0 - 0.5 * d2 / (sigma * sigma)
