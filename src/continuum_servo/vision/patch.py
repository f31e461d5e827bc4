r"""Markerless targets: a patch of the first frame, tracked from frame to frame.

``--target patch:X,Y[,SIZE]`` takes the ``SIZE`` x ``SIZE`` px square (default 48) of the
first frame centred at ``(X, Y)`` as the target; ``patch:auto`` picks a well-textured one
80 to 130 px from the image centre (:func:`pick_patch`). docs/vision.md describes the
method; in short, per frame (:meth:`PatchTracker.locate`):

1. **Predict** the patch's affine map ``A`` (template context -> frame) from the last
   one plus the last frame-to-frame translation of its centre.
2. **Align** the stored template to the frame: the template context, warped by the
   predicted ``A`` and scaled to the frame's mean level in the patch (a gain: LED
   fall-off and flicker), is tracked into the frame by pyramidal Lucas-Kanade at the
   template's Shi-Tomasi corners; an affine fit of the template corners to the found
   points (least squares, then again without the points whose residual exceeds
   ``max(3 median, 0.5 px)``) is the new ``A``. Every frame aligns the *stored* template
   (the anchor), so errors do not accumulate from frame to frame.
3. **Check**: the frame, warped back by ``A^-1`` onto the template, against the template
   by normalized cross-correlation ``rho = <a b> / (|a| |b|)`` (zero-mean ``a, b``); the
   fix's confidence is ``rho``. Too few inliers, ``rho`` below ``lost_ncc``, a degenerate
   map or a patch leaving the image: **lost** (``px`` None, confidence 0).
4. **Re-acquire** while lost: ``cv2.matchTemplate`` (normalized correlation) of the
   template, warped by the last ``A``'s linear part, in a window around the last centre,
   then over the whole frame; a peak of at least ``reacquire_ncc`` seeds step 2, and the
   patch is tracked again when that alignment also passes ``reacquire_ncc``.

The template's centre maps to the target: ``target = A (c_T)``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from continuum_servo.config import FrozenModel
from continuum_servo.errors import InputError, checked_by
from continuum_servo.vision.image import as_gray
from continuum_servo.vision.target import TargetFix

__all__ = [
    "PatchConfig",
    "PatchTracker",
    "TargetSpec",
    "checked_target",
    "parse_target",
    "patch_texture_eigenvalue",
    "pick_patch",
]

_FIELD = "target"  # the library field; the CLI names it --target
_NUMBER = r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)"
_PATCH = re.compile(rf"^patch:({_NUMBER}),({_NUMBER})(?:,([0-9]+))?$")


@dataclass(frozen=True)
class TargetSpec:
    """A parsed ``--target``: ``marker``, ``patch:X,Y[,SIZE]`` or ``patch:auto[,SIZE]``.

    Attributes
    ----------
    kind : {"marker", "patch"}
    centre_px : (float, float) or None
        Patch centre in the first frame, px; None for ``auto``.
    size_px : int
        Side of the square patch, px.
    """

    kind: Literal["marker", "patch"] = "marker"
    centre_px: tuple[float, float] | None = None
    size_px: int = 48

    @property
    def is_patch(self) -> bool:
        """Whether the target is a patch (markerless)."""
        return self.kind == "patch"

    def __str__(self) -> str:
        if self.kind == "marker":
            return "marker"
        where = "auto" if self.centre_px is None else f"{self.centre_px[0]:g},{self.centre_px[1]:g}"
        return f"patch:{where},{self.size_px}"


def parse_target(text: str, field: str = _FIELD) -> TargetSpec:
    """Parse ``marker``, ``patch:X,Y[,SIZE]`` or ``patch:auto[,SIZE]`` (SIZE px, default 48).

    Raises
    ------
    InputError
        Anything else, or a size below ``PatchConfig.min_size_px``: one line naming
        ``field`` (the CLI prints its option, ``--target``).
    """
    s = text.strip().replace(" ", "")
    if s == "marker":
        return TargetSpec()
    auto = re.match(r"^patch:auto(?:,([0-9]+))?$", s)
    m = _PATCH.match(s)
    if auto is None and m is None:
        raise InputError(
            f"expected 'marker', 'patch:X,Y[,SIZE]' or 'patch:auto[,SIZE]', got {text!r}",
            field=field,
        )
    size_text = auto.group(1) if auto is not None else m.group(3)  # type: ignore[union-attr]
    size = 48 if size_text is None else int(size_text)
    if size < PatchConfig().min_size_px:
        raise InputError(
            f"patch size {size} px is too small to track (at least {PatchConfig().min_size_px} px)",
            field=field,
        )
    if auto is not None:
        return TargetSpec("patch", None, size)
    assert m is not None
    return TargetSpec("patch", (float(m.group(1)), float(m.group(2))), size)


checked_target = checked_by(parse_target)
"""``text`` if it parses as a ``--target``, else ValueError (a pydantic field validator)."""


class PatchConfig(FrozenModel):
    """Patch tracker parameters (docs/vision.md).

    Attributes
    ----------
    max_points : int
        Most template corners aligned per frame.
    min_points : int
        Fewest template corners a trackable patch needs (else featureless).
    min_inliers : int
        Fewest corners that must agree with the affine fit in a frame (else lost).
    min_texture : float
        Least :func:`patch_texture_eigenvalue` of a trackable patch, grey levels^2 / px^2
        (the presets' sensor noise alone gives about 1); below it the patch is featureless.
    window_px, pyramid_levels : int
        Lucas-Kanade window and pyramid levels of the alignment.
    margin_px : int
        Context kept around the patch in the template (for the LK windows).
    refine_px : float
        When the alignment moved the centre this far from the prediction, it runs once
        more from its result.
    max_jump_px : float
        A fix farther than this from its prediction (the last centre plus the last
        motion) is lost, and the view it was tracked in is kept for re-acquisition: a
        patch moves a few px per frame, and a larger jump is its corners sliding onto
        something else (an occluder's edge) with a correlation that still passes.
    lost_ncc : float
        Below this correlation with the template the patch is lost.
    anchor_ncc : float
        Below this correlation (but tracked) the template is re-taken from the frame.
    reacquire_ncc : float
        Correlation needed to take the patch up again after it was lost.
    local_search_px : int
        Half-side of the window searched around the last centre when re-acquiring.
    full_search_every : int
        While lost, the whole frame is searched on every this many frames (the first
        included); the window around the last centre on every frame.
    min_size_px : int
        Smallest patch side.
    auto_min_px, auto_max_px : float
        Distance from the image centre of an automatically picked patch.
    auto_candidates : int
        Random candidate centres scored by :func:`pick_patch`.
    """

    max_points: int = Field(24, ge=4, le=200)
    min_points: int = Field(6, ge=3, le=100)
    min_inliers: int = Field(4, ge=3, le=100)
    min_texture: float = Field(5.0, gt=0.0)
    window_px: int = Field(15, ge=5, le=41)
    pyramid_levels: int = Field(1, ge=0, le=4)
    margin_px: int = Field(10, ge=2, le=64)
    refine_px: float = Field(1.5, gt=0.0)
    max_jump_px: float = Field(12.0, gt=0.0)
    lost_ncc: float = Field(0.45, gt=-1.0, lt=1.0)
    anchor_ncc: float = Field(0.85, gt=-1.0, lt=1.0)
    reacquire_ncc: float = Field(0.75, gt=-1.0, lt=1.0)
    local_search_px: int = Field(60, ge=8, le=1000)
    full_search_every: int = Field(5, ge=1, le=1000)
    min_size_px: int = Field(16, ge=8, le=256)
    auto_min_px: float = Field(80.0, ge=0.0)
    auto_max_px: float = Field(130.0, ge=0.0)
    auto_candidates: int = Field(64, ge=1, le=10_000)


_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)


def patch_texture_eigenvalue(
    gray: NDArray[np.uint8], centre_px: tuple[float, float], size_px: int
) -> float:
    r"""Minimum eigenvalue of the patch's mean structure tensor, grey levels^2 / px^2.

    .. math:: \lambda_{min}\Big(\frac{1}{N} \sum_{p} \nabla I(p) \nabla I(p)^\top\Big)

    over the ``size_px`` square at ``centre_px`` (``cv2.Sobel`` gradients / 8): how well
    the whole patch pins a translation (Shi and Tomasi's criterion, at the patch's scale).
    """
    return _texture(cv2.getRectSubPix(gray, (size_px, size_px), centre_px))


def _texture(patch: NDArray[np.uint8]) -> float:
    """:func:`patch_texture_eigenvalue` of a whole image."""
    f = patch.astype(np.float32)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)[1:-1, 1:-1] / 8.0
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)[1:-1, 1:-1] / 8.0
    a, b, c = float(np.mean(gx * gx)), float(np.mean(gx * gy)), float(np.mean(gy * gy))
    return 0.5 * (a + c) - math.sqrt(0.25 * (a - c) ** 2 + b * b)


def pick_patch(
    frame: NDArray[np.uint8],
    rng: np.random.Generator,
    size_px: int = 48,
    config: PatchConfig | None = None,
) -> tuple[float, float]:
    """A well-textured patch centre ``auto_min_px`` to ``auto_max_px`` from the image centre.

    ``auto_candidates`` centres are drawn uniformly in the annulus (angle uniform, radius
    uniform in the range), those whose patch leaves the image or is featureless are
    dropped, and the one with the largest :func:`patch_texture_eigenvalue` wins.

    Raises
    ------
    InputError
        No candidate is trackable (naming ``--target``).
    """
    cfg = config or PatchConfig()
    gray = as_gray(frame)
    h, w = gray.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    angle = rng.uniform(-math.pi, math.pi, cfg.auto_candidates)
    radius = rng.uniform(cfg.auto_min_px, cfg.auto_max_px, cfg.auto_candidates)
    best, best_score = None, -1.0
    for a, r in zip(angle, radius, strict=True):
        c = (float(centre[0] + r * math.cos(a)), float(centre[1] + r * math.sin(a)))
        if _outside(c, size_px + 2 * cfg.margin_px, w, h):
            continue
        score = patch_texture_eigenvalue(gray, c, size_px)
        if score > max(best_score, cfg.min_texture) and (
            len(_template_corners(gray, c, size_px, cfg)) >= cfg.min_points
        ):
            best, best_score = c, score
    if best is None:
        raise InputError(
            f"patch:auto found no textured patch {cfg.auto_min_px:g} to "
            f"{cfg.auto_max_px:g} px from the centre",
            field=_FIELD,
        )
    return best


def _outside(c: tuple[float, float], side: float, w: int, h: int) -> bool:
    """Whether the ``side`` square centred at ``c`` leaves the ``w`` x ``h`` image."""
    half = 0.5 * (side - 1)
    return c[0] - half < 0 or c[1] - half < 0 or c[0] + half > w - 1 or c[1] + half > h - 1


def _template_corners(
    gray: NDArray[np.uint8], centre: tuple[float, float], size: int, cfg: PatchConfig
) -> NDArray[np.float32]:
    """Shi-Tomasi corners of the patch, in the coordinates of its context crop, (K, 2)."""
    side = size + 2 * cfg.margin_px
    return _context_corners(cv2.getRectSubPix(gray, (side, side), centre), cfg)


def _context_corners(ctx: NDArray[np.uint8], cfg: PatchConfig) -> NDArray[np.float32]:
    """Shi-Tomasi corners inside the patch of a context crop, (K, 2)."""
    side = ctx.shape[0]
    mask = np.zeros_like(ctx)
    inset = cfg.margin_px + 2  # keep corners well inside the patch
    mask[inset : side - inset, inset : side - inset] = 255
    pts = cv2.goodFeaturesToTrack(
        ctx, cfg.max_points, qualityLevel=0.01, minDistance=4, mask=mask, blockSize=5
    )
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)


def _relight(
    warped: NDArray[np.uint8], roi: NDArray[np.uint8], box: tuple[int, int, int, int]
) -> NDArray[np.uint8]:
    r"""``warped`` times the gain plane that matches its light to ``roi``'s in ``box``.

    The gain ``g_q = mean(roi) / mean(warped)`` of each quadrant of ``box = (x0, y0, x1,
    y1)`` (the patch) sits at the quadrant's centre; the plane through them,
    :math:`g(x, y) = \bar g + g_x (x - x_c) + g_y (y - y_c)` (least squares: the mean
    and the right-minus-left, bottom-minus-top differences over the quadrant spacing),
    is applied over the whole image. It models a ``cos^3`` fall-off across the patch to
    first order: at 100 px from the centre of the presets' view the light changes by
    ~40 % across a 48 px patch, which a single gain leaves as an LK bias of pixels.
    """
    x0, y0, x1, y1 = box
    xm, ym = (x0 + x1) // 2, (y0 + y1) // 2
    g = np.empty((2, 2))
    for i, (ya, yb) in enumerate(((y0, ym), (ym, y1))):
        for j, (xa, xb) in enumerate(((x0, xm), (xm, x1))):
            g[i, j] = cv2.mean(roi[ya:yb, xa:xb])[0] / max(cv2.mean(warped[ya:yb, xa:xb])[0], 1.0)
    gx = 0.5 * (g[0, 1] + g[1, 1] - g[0, 0] - g[1, 0]) / max(0.5 * (x1 - x0), 1.0)
    gy = 0.5 * (g[1, 0] + g[1, 1] - g[0, 0] - g[0, 1]) / max(0.5 * (y1 - y0), 1.0)
    h, w = warped.shape
    xs = (np.arange(w, dtype=np.float32) - 0.5 * (x0 + x1 - 1)) * np.float32(gx)
    ys = (np.arange(h, dtype=np.float32) - 0.5 * (y0 + y1 - 1)) * np.float32(gy)
    gain = np.float32(g.mean()) + ys[:, None] + xs[None, :]
    return cv2.convertScaleAbs(cv2.multiply(warped, gain, dtype=cv2.CV_32F))


def _median(values: NDArray[np.float64]) -> float:
    """Median of a 1-D array (``np.partition``: a few microseconds on tens of values)."""
    n = len(values)
    part = np.partition(values, (n - 1) // 2 if n % 2 else [n // 2 - 1, n // 2])
    return float(part[(n - 1) // 2]) if n % 2 else 0.5 * float(part[n // 2 - 1] + part[n // 2])


def _solve_affine(x: NDArray[np.float64], dst: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least squares ``dst = x a``: ``a`` (3, 2) from the normal equations (Cholesky)."""
    _, a = cv2.solve(x.T @ x, x.T @ dst, flags=cv2.DECOMP_CHOLESKY)
    return a


def _fit_affine(
    x: NDArray[np.float64], start: NDArray[np.float64], dst: NDArray[np.float64]
) -> tuple[NDArray[np.float64], int]:
    r"""Robust least-squares affine ``dst = A [src; 1]`` of the LK corners.

    The template was warped by the prediction, so every corner's correction
    ``d = dst - start`` is nearly the same small shift: corners whose ``d`` is more than
    ``max(1 px, 3 MAD)`` from the median ``d`` are dropped (robust to up to half of
    them wrong); the normal equations :math:`A^\top = (X^\top X)^{-1} X^\top Y`
    (``X = [src, 1]``, (K, 3)) are solved on the rest, and once more without the corners
    whose residual exceeds ``max(3 median, 0.5 px)``. Returns ``A`` (2, 3) and the
    number of inliers (below 3: no fit, ``A`` is NaN).
    """
    d = dst - start
    dev = np.hypot(d[:, 0] - _median(d[:, 0]), d[:, 1] - _median(d[:, 1]))
    keep = dev <= max(1.0, 3.0 * _median(dev))
    for _ in range(2):
        if keep.sum() < 3:
            return np.full((2, 3), np.nan), int(keep.sum())
        a = _solve_affine(x[keep], dst[keep])
        r = x @ a - dst
        res = np.hypot(r[:, 0], r[:, 1])
        keep &= res <= max(3.0 * _median(res[keep]), 0.5)
    return a.T, int(keep.sum())


class PatchTracker:
    """A square patch of the first frame, tracked as a target (a TargetProvider).

    Parameters
    ----------
    spec : TargetSpec
        A patch target (``centre_px`` None: picked by :func:`pick_patch`).
    config : PatchConfig, optional
    seed : int
        Seed of the generator behind ``patch:auto``'s candidates.

    Notes
    -----
    The first :meth:`locate` takes the template; a patch that leaves the image, is
    smaller than ``min_size_px``, or is featureless (``patch_texture_eigenvalue`` below
    ``min_texture``, or fewer than ``min_points`` corners) raises :class:`InputError`
    naming ``--target``. Attributes after each call: :attr:`centre_px` (first-frame
    centre), :attr:`affine` (2, 3: template context px -> frame px), :attr:`lost`,
    :attr:`n_inliers`, :attr:`ncc`, :attr:`n_anchors` (templates re-taken).
    """

    def __init__(self, spec: TargetSpec, config: PatchConfig | None = None, seed: int = 0) -> None:
        if not spec.is_patch:
            raise ValueError("PatchTracker needs a patch target")
        self.spec = spec
        self.cfg = config or PatchConfig()
        if spec.size_px < self.cfg.min_size_px:
            raise InputError(
                f"patch size {spec.size_px} px is too small to track "
                f"(at least {self.cfg.min_size_px} px)",
                field=_FIELD,
            )
        self._rng = np.random.default_rng(seed)
        self.centre_px: tuple[float, float] | None = spec.centre_px
        self.affine: NDArray[np.float64] | None = None
        self.lost = False
        self.n_inliers = 0
        self.ncc = 0.0
        self.n_anchors = 0
        self._lost_frames = 0
        self._velocity = np.zeros(2)

    # -- TargetProvider -----------------------------------------------------------------
    def locate(self, frame: NDArray[np.uint8], t_s: float = 0.0) -> TargetFix:
        """The patch centre in ``frame``, its confidence (the NCC), or lost.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
        t_s : float
            Frame time, s (unused: the patch does not move on the fixture).
        """
        gray = as_gray(frame)
        if self.affine is None:
            return self._start(gray)
        if self.lost:
            return self._reacquire(gray)
        prev = self._centre()
        seen = self.affine.copy()
        guess = self.affine.copy()
        guess[:, 2] += self._velocity
        if not self._align(gray, guess, self.cfg.lost_ncc):
            return self._lose(seen)
        centre = self._centre()
        if np.hypot(*(centre - prev - self._velocity)) > self.cfg.refine_px:
            # A poor prediction also misplaced the light's quadrants: align once more.
            first = (self.affine.copy(), self.ncc, self.n_inliers)
            if not self._align(gray, self.affine.copy(), self.cfg.lost_ncc):
                self.affine, self.ncc, self.n_inliers = first
            centre = self._centre()
        if np.hypot(*(centre - prev - self._velocity)) > self.cfg.max_jump_px:
            return self._lose(seen)
        self._velocity = centre - prev
        confidence = max(0.0, self.ncc)
        if self.ncc < self.cfg.anchor_ncc:
            self._reanchor(gray)
        return TargetFix(centre, 0, confidence)

    def _lose(self, seen: NDArray[np.float64]) -> TargetFix:
        """Lost: re-acquisition starts from ``seen``, the map of the last good frame."""
        self.affine = seen
        self.lost = True
        self._velocity[:] = 0.0
        return TargetFix.lost()

    def reset(self) -> None:
        """Forget the motion prediction (tracking restarts after a gap); the template stays."""
        self._velocity[:] = 0.0

    # -- steps --------------------------------------------------------------------------
    def _start(self, gray: NDArray[np.uint8]) -> TargetFix:
        """Take the template from the first frame (validated: InputError naming --target)."""
        cfg, size = self.cfg, self.spec.size_px
        h, w = gray.shape
        if self.centre_px is None:
            self.centre_px = pick_patch(gray, self._rng, size, cfg)
        c = self.centre_px
        if _outside(c, size + 2 * cfg.margin_px, w, h):
            raise InputError(
                f"patch {size} px at ({c[0]:g}, {c[1]:g}) is not inside the "
                f"{w} x {h} image (keep {cfg.margin_px} px of context around it)",
                field=_FIELD,
            )
        pts = _template_corners(gray, c, size, cfg)
        texture = patch_texture_eigenvalue(gray, c, size)
        if texture < cfg.min_texture or len(pts) < cfg.min_points:
            raise InputError(
                f"patch at ({c[0]:g}, {c[1]:g}) is featureless (texture eigenvalue "
                f"{texture:.2g}, at least {cfg.min_texture:g}; {len(pts)} corners, "
                f"at least {cfg.min_points})",
                field=_FIELD,
            )
        side = size + 2 * cfg.margin_px
        self._set_template(cv2.getRectSubPix(gray, (side, side), c), pts)
        self._side = side
        self._quad = np.array([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]], float)
        half = 0.5 * (side - 1)
        self._ctx_centre = np.array([half, half])
        self.affine = np.array([[1.0, 0.0, c[0] - half], [0.0, 1.0, c[1] - half]])
        self.n_inliers, self.ncc, self.lost = len(pts), 1.0, False
        return TargetFix(np.array(c, dtype=np.float64), 0, 1.0)

    def _set_template(self, ctx: NDArray[np.uint8], pts: NDArray[np.float32]) -> None:
        """Take ``ctx`` (context crop) as the template, ``pts`` (K, 2) as its corners."""
        m, size = self.cfg.margin_px, self.spec.size_px
        self._ctx = ctx
        self._template = np.ascontiguousarray(ctx[m : m + size, m : m + size])
        self._template_texture = _texture(self._template)
        # Zero-mean, unit-norm template: the check's correlation is one dot product.
        t = self._template.astype(np.float32).ravel()
        t -= t.mean()
        self._template_unit = t / max(float(np.sqrt(t @ t)), 1e-6)
        self._x = np.hstack([pts.astype(np.float64), np.ones((len(pts), 1))])
        self._pts32 = np.ascontiguousarray(pts.reshape(-1, 1, 2))

    def _reanchor(self, gray: NDArray[np.uint8]) -> None:
        """Re-take the template from ``gray`` through the current map, if sharp enough.

        The frame warped back by ``A`` keeps the template coordinates (and the centre);
        only the appearance (foreshortening, zoom, lighting) is renewed. A blurred view
        (texture below half the template's) is not taken.
        """
        assert self.affine is not None
        side = self._side
        ctx = cv2.warpAffine(gray, self.affine, (side, side),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)  # fmt: skip
        m, size = self.cfg.margin_px, self.spec.size_px
        if _texture(ctx[m : m + size, m : m + size]) < 0.5 * self._template_texture:
            return
        pts = _context_corners(ctx, self.cfg)
        if len(pts) >= self.cfg.min_points:
            self._set_template(ctx, pts)
            self.n_anchors += 1

    def _centre(self) -> NDArray[np.float64]:
        assert self.affine is not None
        return self.affine[:, :2] @ self._ctx_centre + self.affine[:, 2]

    def _align(self, gray: NDArray[np.uint8], guess: NDArray[np.float64], accept: float) -> bool:
        """Align the template to ``gray`` from the map ``guess``; True when it passes ``accept``."""
        cfg = self.cfg
        h, w = gray.shape
        quad = self._quad @ guess[:, :2].T + guess[:, 2]
        lo, hi = quad.min(axis=0), quad.max(axis=0)
        pad = cfg.window_px // 2 + 2
        x0, y0 = max(int(lo[0]) - pad, 0), max(int(lo[1]) - pad, 0)
        x1, y1 = min(int(hi[0]) + pad + 2, w), min(int(hi[1]) + pad + 2, h)
        if x1 - x0 < self._side // 2 or y1 - y0 < self._side // 2:
            return False
        roi = gray[y0:y1, x0:x1]
        local = guess.copy()
        local[0, 2] -= x0
        local[1, 2] -= y0
        warped = cv2.warpAffine(self._ctx, local, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        # LED fall-off and flicker change the light between template and frame: a gain
        # plane over the predicted patch (the ROI's surroundings are not the template's).
        m = cfg.margin_px
        box = (max(int(lo[0]) + m - x0, 0), max(int(lo[1]) + m - y0, 0),
               max(int(hi[0]) - m - x0, 2), max(int(hi[1]) - m - y0, 2))  # fmt: skip
        warped = _relight(warped, roi, box)
        start = cv2.transform(self._pts32, local)
        found, status, _ = cv2.calcOpticalFlowPyrLK(
            warped, np.ascontiguousarray(roi), start, start.copy(),
            winSize=(cfg.window_px, cfg.window_px), maxLevel=cfg.pyramid_levels,
            criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )  # fmt: skip
        ok = status.ravel() == 1
        if int(ok.sum()) < cfg.min_inliers:
            return False
        shift = np.array([x0, y0], dtype=np.float64)
        dst = found.reshape(-1, 2)[ok].astype(np.float64) + shift
        begin = start.reshape(-1, 2)[ok].astype(np.float64) + shift
        affine, self.n_inliers = _fit_affine(self._x[ok], begin, dst)
        if self.n_inliers < cfg.min_inliers or not self._plausible(affine, w, h):
            return False
        self.ncc = self._check(gray, affine)
        if self.ncc < accept:
            return False
        self.affine = affine
        return True

    def _plausible(self, affine: NDArray[np.float64], w: int, h: int) -> bool:
        """Scale within [1/2, 2] and the whole patch inside the image."""
        scale = math.sqrt(abs(float(np.linalg.det(affine[:, :2]))))
        centre = affine[:, :2] @ self._ctx_centre + affine[:, 2]
        c = (float(centre[0]), float(centre[1]))
        return 0.5 < scale < 2.0 and not _outside(c, self.spec.size_px * scale, w, h)

    def _check(self, gray: NDArray[np.uint8], affine: NDArray[np.float64]) -> float:
        """NCC of the frame warped back onto the template (the patch itself, no context)."""
        m = self.cfg.margin_px
        size = self.spec.size_px
        shifted = affine.copy()
        shifted[:, 2] += affine[:, :2].sum(axis=1) * m  # output (0, 0) is the patch's corner
        back = cv2.warpAffine(gray, shifted, (size, size),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)  # fmt: skip
        b = back.astype(np.float32).ravel()
        b -= b.mean()
        norm = float(np.sqrt(b @ b))
        return float(b @ self._template_unit) / norm if norm > 0 else 0.0

    def _reacquire(self, gray: NDArray[np.uint8]) -> TargetFix:
        """Search around the last centre, then the whole frame; align on a strong peak."""
        assert self.affine is not None
        cfg, size = self.cfg, self.spec.size_px
        h, w = gray.shape
        lin = self.affine[:, :2]
        # The template as last seen (scale, foreshortening), centred in a size x size crop.
        look = np.hstack(
            [lin, (np.array([(size - 1) / 2.0] * 2) - lin @ self._ctx_centre)[:, None]]
        )
        templ = cv2.warpAffine(self._ctx, look, (size, size), flags=cv2.INTER_LINEAR)
        last = self._centre()
        r = cfg.local_search_px + size // 2
        cx, cy = round(float(last[0])), round(float(last[1]))
        windows = [(max(cx - r, 0), max(cy - r, 0), min(cx + r + 1, w), min(cy + r + 1, h))]
        self._lost_frames += 1
        if self._lost_frames % cfg.full_search_every == 1 or cfg.full_search_every == 1:
            windows.append((0, 0, w, h))  # the whole frame costs ~8x: not on every frame
        for x0, y0, x1, y1 in windows:
            if x1 - x0 <= size or y1 - y0 <= size:
                continue
            score = cv2.matchTemplate(gray[y0:y1, x0:x1], templ, cv2.TM_CCOEFF_NORMED)
            _, peak, _, (px, py) = cv2.minMaxLoc(score)
            if peak < cfg.reacquire_ncc:
                continue
            found = np.array([x0 + px + (size - 1) / 2.0, y0 + py + (size - 1) / 2.0])
            guess = self.affine.copy()
            guess[:, 2] += found - last
            if self._align(gray, guess, cfg.reacquire_ncc):
                self.lost = False
                self._lost_frames = 0
                self._velocity[:] = 0.0
                return TargetFix(self._centre(), 0, max(0.0, self.ncc))
        return TargetFix.lost()
