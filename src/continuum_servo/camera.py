"""Pinhole camera model shared by the controller (model Jacobian) and the simulator.

Camera frame: x right (image columns), y down (image rows), z forward along the
optical axis, millimetres. Pixel coordinates: origin at the top-left pixel's corner
convention of OpenCV (pixel centres at integer coordinates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PinholeCamera", "interaction_matrix"]


@dataclass(frozen=True)
class PinholeCamera:
    """Ideal pinhole intrinsics (distortion is applied by the renderer only).

    Parameters
    ----------
    width_px, height_px : int
        Image size; the paper's endoscope is 400 x 380 ("380x400").
    hfov_deg : float
        Horizontal field of view in degrees; endoscopes are wide (default 100).
    k1 : float
        Radial distortion coefficient used by the renderer (0: none).
    """

    width_px: int = 400
    height_px: int = 380
    hfov_deg: float = 100.0
    k1: float = 0.0

    def __post_init__(self) -> None:
        if self.width_px < 8 or self.height_px < 8:
            raise ValueError(
                f"camera size must be at least 8 x 8 px, got {self.width_px} x {self.height_px}"
            )
        if not 1.0 < self.hfov_deg < 170.0:
            raise ValueError(f"camera hfov_deg must be in (1, 170), got {self.hfov_deg}")

    @cached_property
    def focal_px(self) -> float:
        """Focal length in pixels, ``f = (w / 2) / tan(hfov / 2)`` (computed once: frozen)."""
        return 0.5 * self.width_px / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def centre_px(self) -> NDArray[np.float64]:
        """Principal point and control set-point ``((w - 1) / 2, (h - 1) / 2)``, shape (2,)."""
        return np.array([(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0])

    @property
    def matrix(self) -> NDArray[np.float64]:
        """Intrinsic matrix K, shape (3, 3)."""
        f = self.focal_px
        cx, cy = self.centre_px
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam_mm: ArrayLike) -> NDArray[np.float64]:
        r"""Project camera-frame points to pixels: :math:`u = f x / z + c_x, v = f y / z + c_y`.

        Parameters
        ----------
        points_cam_mm : array_like, shape (..., 3)
            Points in the camera frame, mm; z must be positive.

        Returns
        -------
        ndarray, shape (..., 2)
            Pixel coordinates ``(x, y)``.
        """
        p = np.asarray(points_cam_mm, dtype=np.float64)
        f = self.focal_px
        c = self.centre_px
        return f * p[..., :2] / p[..., 2:3] + c

    def backproject(self, pixels: ArrayLike, depth_mm: ArrayLike) -> NDArray[np.float64]:
        """Camera-frame point at depth ``z = depth_mm`` seen at ``pixels``, shape (..., 3)."""
        px = np.asarray(pixels, dtype=np.float64)
        z = np.asarray(depth_mm, dtype=np.float64)
        xy = (px - self.centre_px) / self.focal_px
        z_b = np.broadcast_to(z, xy.shape[:-1])
        return np.concatenate([xy * z_b[..., None], z_b[..., None]], axis=-1)


def interaction_matrix(
    pixel: ArrayLike, depth_mm: float, camera: PinholeCamera
) -> NDArray[np.float64]:
    r"""Image Jacobian of a static point with respect to the camera's body twist.

    For normalized coordinates :math:`(x, y)` at depth :math:`Z` and a camera twist
    :math:`(v, \omega)` expressed in the camera frame (Chaumette and Hutchinson 2006),

    .. math::
        \dot x = -\frac{v_x}{Z} + \frac{x v_z}{Z} + x y \omega_x - (1 + x^2)\omega_y + y\omega_z

        \dot y = -\frac{v_y}{Z} + \frac{y v_z}{Z} + (1 + y^2)\omega_x - x y \omega_y - x\omega_z

    and pixel velocity is ``f`` times that.

    Parameters
    ----------
    pixel : array_like, shape (2,)
        Pixel position of the point.
    depth_mm : float
        Depth Z of the point in the camera frame, mm (> 0).
    camera : PinholeCamera

    Returns
    -------
    ndarray, shape (2, 6)
        Maps ``(v_x, v_y, v_z [mm/s], w_x, w_y, w_z [rad/s])`` to pixel velocity.
    """
    f = camera.focal_px
    # Python floats: the same IEEE operations as on the arrays, without their overhead
    u, v = np.asarray(pixel, dtype=np.float64).reshape(2).tolist()
    cx, cy = camera.centre_px.tolist()
    x, y = (u - cx) / f, (v - cy) / f
    z = float(depth_mm)
    lm = [
        [-1.0 / z, 0.0, x / z, x * y, -(1.0 + x * x), y],
        [0.0, -1.0 / z, y / z, 1.0 + y * y, -x * y, -x],
    ]
    return f * np.array(lm)
