"""Planar angle helpers: wrapping, signed angles between 2-vectors, rotations.

Conventions (docs/conventions.md): image vectors are ``(x, y)`` pixels with x to the
right and y down. ``R(theta) = [[cos, -sin], [sin, cos]]`` acting on such a vector turns
+x toward +y for ``theta > 0``, which looks *clockwise* on screen because y points down.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "all_finite",
    "angle_of",
    "polar_parts",
    "rotate",
    "rotation_matrix",
    "signed_angle",
    "unsigned_angle",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi


def all_finite(a: NDArray[np.float64]) -> bool:
    """Whether every element of a small float array is finite (``np.isfinite(a).all()``).

    On Python floats: a quarter of the cost of the two NumPy calls for a few elements.
    """
    return all(map(math.isfinite, a.ravel().tolist()))


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    r"""Wrap an angle to the half-open interval :math:`[-\pi, \pi)`.

    .. math:: \operatorname{wrap}(a) = \operatorname{mod}(a + \pi, 2\pi) - \pi

    Parameters
    ----------
    angle_rad : float or array_like
        Angle(s) in radians, any shape. Non-finite values stay non-finite (NaN).

    Returns
    -------
    float or ndarray
        Wrapped angle(s), same shape as the input; a Python float for scalar input.
    """
    if isinstance(angle_rad, float | int):
        # Python's float % is np.mod's floor modulo, bit for bit, without array overhead
        w = (angle_rad + math.pi) % _TWO_PI - math.pi
        return float(w - _TWO_PI if w >= math.pi else w)
    a = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(a + math.pi, _TWO_PI) - math.pi
    # np.mod can return exactly 2*pi for tiny negative inputs through rounding.
    wrapped = np.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)
    if wrapped.ndim == 0:
        return float(wrapped)
    return wrapped


def _as_vec2(v: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape[-1:] != (2,):
        raise ValueError(f"{name} must have shape (..., 2), got {arr.shape}")
    return arr


def _scaled(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``v / max(|v_x|, |v_y|)``: same direction, so products neither overflow nor underflow.

    Zero vectors stay zero; a non-finite component gives NaN.
    """
    m = np.max(np.abs(v), axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        return np.where(m > 0, v / np.where(m > 0, m, 1.0), v)


def _scaled_floats(x: float, y: float) -> tuple[float, float]:
    """:func:`_scaled` of one finite vector on Python floats (the same IEEE divisions)."""
    m = max(abs(x), abs(y))
    return (x / m, y / m) if m > 0 else (x, y)


def signed_angle(from_vec: ArrayLike, to_vec: ArrayLike) -> NDArray[np.float64] | float:
    r"""Signed angle that rotates ``from_vec`` onto ``to_vec``.

    .. math:: \theta = \operatorname{atan2}(a \times b,\; a \cdot b),
              \quad a \times b = a_x b_y - a_y b_x

    so that ``R(theta) @ a`` is parallel to ``b``. The result lies in
    :math:`[-\pi, \pi)`. A zero vector gives 0. Each vector is first divided by its
    largest component, so any finite vectors work (1e300 or 1e-300 px alike); a
    non-finite component gives NaN.

    Parameters
    ----------
    from_vec, to_vec : array_like, shape (..., 2)
        Image vectors ``(x, y)``; broadcast against each other.

    Returns
    -------
    float or ndarray
        Angle in radians, shape ``(...)``.

    See Also
    --------
    unsigned_angle : the paper's ``acos`` form (eq. 9 of Verghese et al.), no sign.
    """
    a = _as_vec2(from_vec, "from_vec")
    b = _as_vec2(to_vec, "to_vec")
    if a.shape == (2,) and b.shape == (2,):  # one pair (the per-frame case)
        ax, ay = a.tolist()
        bx, by = b.tolist()
        if all(map(math.isfinite, (ax, ay, bx, by))):
            ax, ay = _scaled_floats(ax, ay)
            bx, by = _scaled_floats(bx, by)
            return wrap_angle(np.arctan2(ax * by - ay * bx, ax * bx + ay * by))
    a, b = _scaled(a), _scaled(b)
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]
    return wrap_angle(np.arctan2(cross, dot))


def unsigned_angle(from_vec: ArrayLike, to_vec: ArrayLike) -> NDArray[np.float64] | float:
    r"""The paper's angle between two vectors: ``acos`` of the normalized dot product.

    .. math:: \theta = \cos^{-1}\!\left(\frac{a \cdot b}{\|a\|\,\|b\|}\right) \in [0, \pi]

    Kept for comparison only: it has no sign, so a mismatch of -60 degrees reads as
    +60 degrees and a correction built on it doubles the error (tests show it).
    A zero vector gives 0; scaled as :func:`signed_angle`.

    Parameters
    ----------
    from_vec, to_vec : array_like, shape (..., 2)

    Returns
    -------
    float or ndarray
        Angle in radians in ``[0, pi]``, shape ``(...)``.
    """
    a = _scaled(_as_vec2(from_vec, "from_vec"))
    b = _scaled(_as_vec2(to_vec, "to_vec"))
    na = np.hypot(a[..., 0], a[..., 1])
    nb = np.hypot(b[..., 0], b[..., 1])
    denom = na * nb
    dot = a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(denom > 0, dot / np.where(denom > 0, denom, 1.0), 1.0)
    out = np.arccos(np.clip(cos, -1.0, 1.0))
    return float(out) if np.ndim(out) == 0 else out


def angle_of(vec: ArrayLike) -> NDArray[np.float64] | float:
    """Direction of an image vector, ``atan2(y, x)`` in radians, in ``[-pi, pi)``."""
    v = _as_vec2(vec, "vec")
    return wrap_angle(np.arctan2(v[..., 1], v[..., 0]))


def rotation_matrix(theta_rad: float) -> NDArray[np.float64]:
    r"""Planar rotation matrix (eq. 4 of Verghese et al.).

    .. math:: R(\theta) = \begin{bmatrix}\cos\theta & -\sin\theta\\
                                         \sin\theta & \cos\theta\end{bmatrix}

    Parameters
    ----------
    theta_rad : float
        Angle in radians. Positive turns +x toward +y (clockwise on screen, y down).

    Returns
    -------
    ndarray, shape (2, 2)
    """
    c = math.cos(theta_rad)
    s = math.sin(theta_rad)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def rotate(vec: ArrayLike, theta_rad: float) -> NDArray[np.float64]:
    """Rotate image vector(s) of shape ``(..., 2)`` by ``theta_rad``: ``R(theta) @ v``."""
    v = _as_vec2(vec, "vec")
    return v @ rotation_matrix(theta_rad).T


def polar_parts(matrix: ArrayLike) -> tuple[float, float, float]:
    r"""Rotation angle, scale and anisotropy of a 2 x 2 matrix by its polar decomposition.

    ``M = R(phi) S`` with ``S`` symmetric positive semi-definite; from the SVD
    ``M = U diag(s_1, s_2) V^T``, ``R = U D V^T`` with ``D = diag(1, det(U V^T))`` (the
    nearest rotation, also for a reflecting ``M``), ``scale = sqrt(s_1 s_2)`` (the
    geometric mean of the gains) and ``anisotropy = s_1 / s_2 >= 1``.

    Parameters
    ----------
    matrix : array_like, shape (2, 2)

    Returns
    -------
    (float, float, float)
        ``phi`` (rad, in [-pi, pi)), ``scale`` and ``anisotropy`` (inf for a singular M).
    """
    m = np.asarray(matrix, dtype=np.float64).reshape(2, 2)
    u, s, vt = np.linalg.svd(m)
    d = np.diag([1.0, float(np.sign(np.linalg.det(u @ vt))) or 1.0])
    r = u @ d @ vt
    phi = float(wrap_angle(math.atan2(r[1, 0], r[0, 0])))
    aniso = float(s[0] / s[1]) if s[1] > 0 else math.inf
    return phi, float(math.sqrt(s[0] * s[1])), aniso
