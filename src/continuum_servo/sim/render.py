r"""The endoscope renderer: the fixture plane seen from the true tip pose.

A plane seen by a pinhole camera is a homography of its texture. With the tip pose
``tip2base = (R, t)``, intrinsics ``K`` and the texel-to-plane map ``M``
(:meth:`Fixture.plane_from_texture`),

.. math:: x_{img} \sim H\,(u, v, 1)^\top, \qquad H = K R^\top (M - t\,e_3^\top)

and ``cv2.warpPerspective`` renders it. Then, per frame and without float images:

- LED-ring fall-off: a point source at the lens lights a fronto-parallel plane with
  irradiance :math:`\propto \cos^3\alpha` (inverse square of the distance
  :math:`Z/\cos\alpha` times the incidence cosine); the exponent is ``falloff_power``.
  It is precomputed as a uint8 map and applied by one ``cv2.multiply``. Without auto
  exposure the multiply's scale also carries the overall :math:`\cos\alpha_0 (D / d)^2`
  change of the light reaching the plane along the optical axis as the tip moves (``d``
  the distance along the axis, ``alpha_0`` the incidence there); with it (the default,
  as USB endoscopes do) the camera's gain holds the level of the view at rest;
- sensor noise: rounded Gaussian noise drawn once per reset from the seeded generator
  into a pool of several frames, split in its positive and negative parts (two uint8
  arrays); each frame adds and subtracts (saturating) a window of the pools that starts
  at a random offset. A window is a shifted copy of the pool, but offsets jump by
  thousands of pixels from frame to frame, so the noise has no coherent motion;
- LED flicker: the light ring's output is scaled by ``1 + f xi`` per frame
  (``xi ~ N(0, 1)``, clipped at 0): PWM dimming beats with the exposure, and the
  auto-exposure's gain moves in steps. It rides on the fall-off multiply's scale, free;
- optional motion blur: the mean of warps at several poses over the exposure;
- optional MJPEG compression (USB endoscopes stream MJPEG): the finished frame goes
  through a JPEG encode and decode at ``jpeg_quality`` (1 to 100), blocking and ringing
  included;
- optional radial distortion ``x_d = x_u (1 + k1 |x_u|^2)`` (normalized coordinates):
  a precomputed undistortion of every output pixel, the homography applied to it, and
  ``cv2.remap``.

Rays that miss the plane (beyond its horizon, at large bending) see the dark tube,
``border_level``, as does the view past the fixture's edge.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from continuum_servo.camera import PinholeCamera
from continuum_servo.sim.scene import Fixture

__all__ = ["EndoscopeRenderer", "distort_normalized", "undistort_normalized"]

_NOISE_POOL_FRAMES = 8
_MAX_LIGHT_GAIN = 4.0
# Noise draws kept per process (_standard_normals): 8 frames of 400 x 380 are 9.7 MB each.
_NORMALS_CACHE_SIZE = 2
_NORMALS: OrderedDict[tuple[Any, ...], tuple[NDArray[np.float64], dict[str, Any]]] = OrderedDict()


def distort_normalized(xy: NDArray[np.float64], k1: float) -> NDArray[np.float64]:
    """Radial distortion of normalized coordinates, ``x_d = x_u (1 + k1 r_u^2)``, (..., 2)."""
    r2 = np.sum(xy * xy, axis=-1, keepdims=True)
    return xy * (1.0 + k1 * r2)


def undistort_normalized(
    xy_d: NDArray[np.float64], k1: float, *, iterations: int = 20
) -> NDArray[np.float64]:
    r"""Invert :func:`distort_normalized`; NaN where no undistorted ray maps there.

    Newton's method on the radius, :math:`k_1 r_u^3 + r_u - r_d = 0`, from
    :math:`r_u = r_d`: monotone for :math:`k_1 > 0` (convex) and, for :math:`k_1 < 0`
    (barrel), from below inside the lens' image circle
    :math:`r_d \le 	frac{2}{3} / \sqrt{-3 k_1}`; outside it the lens shows nothing.
    """
    xy_d = np.asarray(xy_d, dtype=np.float64)
    r_d = np.hypot(xy_d[..., 0], xy_d[..., 1])
    r_u = r_d.copy()
    for _ in range(iterations):
        r_u = r_u - (k1 * r_u**3 + r_u - r_d) / (3.0 * k1 * r_u**2 + 1.0)
    if k1 < 0:
        r_u = np.where(r_d <= 2.0 / 3.0 / np.sqrt(-3.0 * k1), r_u, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(r_d > 0, r_u / np.where(r_d > 0, r_d, 1.0), 1.0)
    return xy_d * scale[..., None]


@functools.lru_cache(maxsize=4)
def _pixel_maps(
    camera: PinholeCamera, falloff_power: float, channels: int
) -> tuple[NDArray[np.float64] | None, NDArray[np.float32] | None, NDArray[np.uint8]]:
    """Per-pixel maps of a camera, computed once per process (read-only).

    Returns the undistorted normalized coordinates of every pixel ``(H, W, 2)`` and the
    same as float32 rays ``(H W, 1, 2)`` (both None without distortion), and the
    fall-off ``round(255 cos^p alpha)`` as uint8, ``(H, W)`` or ``(H, W, channels)``.
    """
    w, h = camera.width_px, camera.height_px
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1).astype(np.float64)
    xy_d = (grid - camera.centre_px) / camera.focal_px
    xy_u = rays_u = None
    if camera.k1 != 0.0:
        xy_u = undistort_normalized(xy_d, camera.k1)
        rays = np.nan_to_num(xy_u, nan=0.0).astype(np.float32)
        rays_u = np.ascontiguousarray(rays.reshape(-1, 1, 2))
    xy = xy_d if xy_u is None else xy_u
    cos_alpha = np.nan_to_num(1.0 / np.sqrt(1.0 + np.sum(xy * xy, axis=-1)))
    falloff = np.round(255.0 * cos_alpha**falloff_power).astype(np.uint8)
    if channels > 1:
        falloff = np.repeat(falloff[..., None], channels, 2)
    for a in (xy_u, rays_u, falloff):
        if a is not None:
            a.flags.writeable = False
    return xy_u, rays_u, falloff


def _standard_normals(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """``rng.standard_normal(n)`` (read-only), drawn once per process per generator state.

    A hit sets ``rng`` to the state the draw leaves, so the generator goes on exactly as
    if it had drawn. ``noise_std * z`` is bit for bit ``rng.normal(0.0, noise_std, n)``
    (NumPy computes ``loc + scale * z``), the costly part of a renderer's construction.
    """
    state = rng.bit_generator.state
    key = (repr(state), n)
    if key in _NORMALS:
        _NORMALS.move_to_end(key)
        z, after = _NORMALS[key]
        rng.bit_generator.state = after
        return z
    z = rng.standard_normal(n)
    z.flags.writeable = False
    _NORMALS[key] = (z, rng.bit_generator.state)
    while len(_NORMALS) > _NORMALS_CACHE_SIZE:
        _NORMALS.popitem(last=False)
    return z


def _noise_parts(
    z: NDArray[np.float64], noise_std: float
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The positive and negative parts of the rounded noise ``rint(noise_std * z)``, uint8.

    ``clip(rint(s z), 0, 255)`` and ``clip(-rint(s z), 0, 255)`` in one saturating
    conversion each: OpenCV rounds the product ``z s`` half to even, as ``np.rint`` does,
    and ``rint(-x) = -rint(x)``, so the parts are the same bytes for about a tenth of
    NumPy's CPU time (1.2 against 13.8 ms for a grey pool of 8 frames of 400 x 380: the
    largest share of a renderer's construction, once per trial).
    """
    s = float(noise_std)
    pos = cv2.multiply(z, s, dtype=cv2.CV_8U).reshape(-1)
    neg = cv2.multiply(z, -s, dtype=cv2.CV_8U).reshape(-1)
    return pos, neg


class EndoscopeRenderer:
    """Renders camera frames of a :class:`Fixture` from tip poses.

    Parameters
    ----------
    camera : PinholeCamera
        Intrinsics; ``camera.k1`` switches radial distortion on.
    fixture : Fixture
    plane_z_mm : float
        Base-frame z of the fixture plane (section length plus fixture distance).
    rest_distance_mm : float
        Distance ``D`` of the plane from the straight tip: the light level at rest.
    rng : numpy.random.Generator
        Draws the noise pool now and the per-frame offsets later.
    noise_std : float
        Sensor noise standard deviation, grey levels.
    falloff_power : float
        Exponent ``p`` of the ``cos^p`` illumination fall-off.
    border_level : int
        Grey level of what is not the fixture.
    auto_exposure : bool
        Hold the overall level (camera gain) instead of following the light on the axis.
    flicker_std : float
        Relative std ``f`` of the light from frame to frame (0: steady).
    flicker_rng : numpy.random.Generator, optional
        Draws the flicker (its own stream, so the noise does not depend on it); default
        ``rng``.
    jpeg_quality : int, optional
        JPEG quality of the camera stream (1 to 100); None: uncompressed frames.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        fixture: Fixture,
        *,
        plane_z_mm: float,
        rest_distance_mm: float,
        rng: np.random.Generator,
        noise_std: float,
        falloff_power: float,
        border_level: int,
        auto_exposure: bool,
        flicker_std: float = 0.0,
        flicker_rng: np.random.Generator | None = None,
        jpeg_quality: int | None = None,
    ) -> None:
        self.camera = camera
        self.fixture = fixture
        self.plane_z_mm = plane_z_mm
        self.rest_distance_mm = rest_distance_mm
        self._rng = rng
        self.auto_exposure = auto_exposure
        self.flicker_std = flicker_std
        self._flicker_rng = rng if flicker_rng is None else flicker_rng
        self._jpeg = None if jpeg_quality is None else [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
        self._k = camera.matrix
        self._k_inv = np.linalg.inv(self._k)
        self._plane_from_tex = fixture.plane_from_texture(plane_z_mm)
        w, h = camera.width_px, camera.height_px
        self._size = (w, h)
        channels = fixture.texture.shape[2] if fixture.texture.ndim == 3 else 1
        self._shape = (h, w) if channels == 1 else (h, w, channels)
        self._border = (border_level,) * channels if channels > 1 else border_level
        self._xy_u, self._rays_u, self._falloff = _pixel_maps(camera, falloff_power, channels)
        self._frame_len = int(np.prod(self._shape))
        if noise_std > 0:
            z = _standard_normals(rng, _NOISE_POOL_FRAMES * self._frame_len)
            self._noise_pos, self._noise_neg = _noise_parts(z, noise_std)
        else:
            self._noise_pos = self._noise_neg = None
        self._warped = np.empty(self._shape, np.uint8)
        self._corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
        # the corners' largest normalized |x| and |y| (_mask_beyond_horizon's quick test)
        cx, cy = camera.centre_px.tolist()
        f = camera.focal_px
        self._corner_reach = (max(cx, w - 1 - cx) / f, max(cy, h - 1 - cy) / f)
        self._start = (self._rng.bit_generator.state, self._flicker_rng.bit_generator.state)
        # The fixture's shift in its own plane, (X, Y) mm: the track task's scene motion.
        self.shift_mm = np.zeros(2)

    def rewind(self) -> None:
        """Restart the per-frame draws (noise offsets, flicker) from where they began.

        The renderer then gives exactly the frames a new one built with the same
        generators would, without drawing its noise pool again (the costly part of
        construction; :meth:`SimulatedCatheter.reset` with an unchanged seed uses it).
        """
        self._rng.bit_generator.state = self._start[0]
        self._flicker_rng.bit_generator.state = self._start[1]

    def homography(self, tip2base: NDArray[np.float64]) -> NDArray[np.float64]:
        """``H`` (3 x 3) from texture pixels to undistorted image pixels (module docstring).

        The fixture shifted by :attr:`shift_mm` in its plane adds it to ``M``'s last column.
        """
        rot = tip2base[:3, :3]
        t = tip2base[:3, 3]
        plane = self._plane_from_tex.copy()
        plane[:2, 2] += self.shift_mm
        plane[:, 2] -= t
        return self._k @ rot.T @ plane

    def light_gain(self, tip2base: NDArray[np.float64]) -> float:
        """Light on the plane along the optical axis relative to rest, ``cos a (D / d)^2``.

        1 with auto exposure (the camera's gain compensates).
        """
        if self.auto_exposure:
            return 1.0
        axis = tip2base[:3, 2]
        height = self.plane_z_mm - tip2base[2, 3]
        cos_a = axis[2]
        if cos_a <= 1e-6:
            return 0.0
        d = height / cos_a
        return min(_MAX_LIGHT_GAIN, cos_a * (self.rest_distance_mm / d) ** 2)

    def render(self, poses: list[NDArray[np.float64]]) -> NDArray[np.uint8]:
        """One frame: the mean view over ``poses`` (one pose: no blur), lit and noisy.

        Parameters
        ----------
        poses : list of ndarray, shape (4, 4)
            Tip poses ``tip2base`` over the exposure; the last is the frame's pose.

        Returns
        -------
        ndarray, shape (H, W) or (H, W, 3), uint8
        """
        if len(poses) == 1:
            view = self._view(poses[0], self._warped)
        else:
            acc = np.zeros(self._shape, np.float32)
            for pose in poses:
                cv2.accumulate(self._view(pose, self._warped), acc)
            view = cv2.convertScaleAbs(acc, alpha=1.0 / len(poses))
        gain = self.light_gain(poses[-1])
        if self.flicker_std > 0:
            gain *= max(0.0, 1.0 + self.flicker_std * float(self._flicker_rng.standard_normal()))
        frame = cv2.multiply(view, self._falloff, scale=gain / 255.0)
        if self._noise_pos is not None:
            start = int(self._rng.integers(0, (_NOISE_POOL_FRAMES - 1) * self._frame_len))
            window = slice(start, start + self._frame_len)
            cv2.add(frame, self._noise_pos[window].reshape(self._shape), dst=frame)
            cv2.subtract(frame, self._noise_neg[window].reshape(self._shape), dst=frame)
        if self._jpeg is not None:  # the stream's compression, after the sensor's noise
            frame = cv2.imdecode(cv2.imencode(".jpg", frame, self._jpeg)[1], cv2.IMREAD_UNCHANGED)
        return frame

    def _view(self, tip2base: NDArray[np.float64], out: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The unlit fixture seen from ``tip2base`` into ``out``."""
        hom = self.homography(tip2base)
        tex = self.fixture.texture
        if self._xy_u is None:
            cv2.warpPerspective(
                tex, hom, self._size, dst=out, flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=self._border,
            )  # fmt: skip
            self._mask_beyond_horizon(tip2base, out)
            return out
        # Distorted: map every output pixel's undistorted ray through H^-1 to the texture;
        # rays outside the lens' image circle or missing the plane see the border.
        tex_from_norm = np.linalg.inv(hom) @ self._k
        maps = cv2.perspectiveTransform(self._rays_u, tex_from_norm).reshape(*self._size[::-1], 2)
        hits = self._ray_depth_sign(tip2base, self._xy_u) > 0  # NaN (no ray) compares False
        np.copyto(maps, np.float32(-1e6), where=~hits[..., None])
        cv2.remap(
            tex, maps, None, cv2.INTER_LINEAR, dst=out,
            borderMode=cv2.BORDER_CONSTANT, borderValue=self._border,
        )  # fmt: skip
        return out

    def _ray_depth_sign(
        self, tip2base: NDArray[np.float64], xy_norm: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``e_z . R (x, y, 1)``: positive where the ray through ``xy_norm`` meets the plane."""
        n = tip2base[2, :3]  # e_z^T R: the plane normal in the camera frame
        return n[0] * xy_norm[..., 0] + n[1] * xy_norm[..., 1] + n[2]

    def _mask_beyond_horizon(self, tip2base: NDArray[np.float64], out: NDArray[np.uint8]) -> None:
        """Fill the image half-plane whose rays miss the fixture plane (none near rest).

        With ``n = e_z^T R`` (the plane normal in the camera frame), a corner's ray
        ``(x, y, 1)`` meets the plane where ``n_x x + n_y y + n_z > 0``; that holds at
        every corner when ``n_z - |n_x| max|x| - |n_y| max|y|`` exceeds 1e-6, far
        beyond the rounding of the exact test below (about 1e-15), which would then
        find every corner inside as well: the same verdict without its array calls.
        """
        nx, ny, nz = tip2base[2, :3].tolist()
        rx, ry = self._corner_reach
        if nz - abs(nx) * rx - abs(ny) * ry > 1e-6:
            return
        line = tip2base[2, :3] @ self._k_inv  # (a, b, c): a x + b y + c > 0 meets the plane
        corners = self._corners
        side = corners @ line[:2] + line[2]
        if (side > 0).all():
            return
        polygon = _clip_polygon(corners, line)
        if len(polygon) >= 3:
            cv2.fillConvexPoly(out, np.round(polygon).astype(np.int32), self._border)


def _clip_polygon(polygon: NDArray[np.float64], line: NDArray[np.float64]) -> NDArray[np.float64]:
    """Part of a convex polygon where ``a x + b y + c <= 0`` (Sutherland-Hodgman, one edge)."""
    out = []
    vals = polygon @ line[:2] + line[2]
    n = len(polygon)
    for i in range(n):
        p, q = polygon[i], polygon[(i + 1) % n]
        vp, vq = vals[i], vals[(i + 1) % n]
        if vp <= 0:
            out.append(p)
        if (vp <= 0) != (vq <= 0):
            out.append(p + (q - p) * (vp / (vp - vq)))
    return np.array(out) if out else np.zeros((0, 2))
