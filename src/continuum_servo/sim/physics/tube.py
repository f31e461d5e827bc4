r"""The tube: its centreline from the environment's bends, and the closest point on it.

The tube is built backwards from its exit, which is the origin of the base frame (z
along the exit tangent, the bends in the x-z plane): the last ``straight`` run, then the
last bend, a straight run, the bend before, ..., and a straight lead-in back to the
proximal end of the modelled rod. Consecutive bends turn in opposite senses (two bends
make the paper's S). Each piece is a straight segment or a circular arc; the closest
point of a point ``X`` on an arc of centre ``C``, radius ``R``, start direction ``u_0``
and start tangent ``w`` is at the angle

.. math:: \varphi = \operatorname{clip}\big(\operatorname{atan2}((X-C)\cdot w,
          (X-C)\cdot u_0),\ 0,\ \alpha\big)

and on a segment at ``clip((X - P) . t, 0, l)``.

numba's on-disk cache keys each kernel by its own file only, and
:func:`~continuum_servo.sim.physics.mechanics.advance` compiles these kernels into itself:
after editing this file, clear ``__pycache__/*.nbi`` (or touch ``mechanics.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from continuum_servo.errors import InputError

__all__ = ["Tube", "build_tube", "closest_on_tube", "piece_at", "point_at"]

# Piece row layout: kind, P(3), T(3), C(3), U0(3), radius, extent (length or angle).
_KIND, _P, _T, _C, _U, _R, _EXT = 0, 1, 4, 7, 10, 13, 14
_ROW = 15


@dataclass(frozen=True)
class Tube:
    """Centreline pieces of the tube, in the base (exit) frame, metres.

    Attributes
    ----------
    pieces : ndarray, shape (m, 15)
        One row per straight segment or arc (layout in the module source).
    length_m : float
        Centreline length from the proximal end of the modelled rod to the exit.
    start_m, start_tangent : ndarray, shape (3,)
        Proximal end of the centreline and its tangent.
    """

    pieces: NDArray[np.float64]
    length_m: float
    start_m: NDArray[np.float64]
    start_tangent: NDArray[np.float64]

    def centreline(self, n: int) -> NDArray[np.float64]:
        """``n`` points evenly spaced in arc length from the start to the exit, (n, 3) m."""
        return np.array([point_at(self.pieces, s) for s in np.linspace(0, self.length_m, n)])


def build_tube(
    bends: list[tuple[float, float]], *, length_m: float, straight_m: float, bore_m: float
) -> Tube:
    """The tube of the given bends ``[(angle_rad, radius_m), ...]``, ending at the origin.

    Raises
    ------
    InputError
        A bend tighter than the bore (the tube would fold onto itself; field
        ``bends.radius_mm``) or bends and straights longer than the modelled rod inside
        the tube (field ``bends``).
    """
    for j, (_, radius) in enumerate(bends):
        if radius <= bore_m:
            raise InputError(
                f"field 'bends.{j}.radius_mm': {1e3 * radius:g} mm is not larger than the "
                f"{1e3 * bore_m:g} mm bore (the tube would fold onto itself)"
            )
    used = sum(a * r for a, r in bends) + straight_m * len(bends)
    lead = length_m - used
    if bends and lead < 0.0:
        raise InputError(
            f"field 'bends': the bends and straights need {1e3 * used:.0f} mm of tube, more "
            f"than the {1e3 * length_m:.0f} mm of modelled rod inside it "
            "(raise physics.modelled_length_mm)"
        )
    # Forward from an arbitrary start, then moved so the exit is the origin, tangent +z.
    rows: list[list[float]] = []
    p = np.zeros(3)
    t = np.array([0.0, 0.0, 1.0])
    runs = [("s", lead)] if bends else [("s", length_m)]
    for j, (angle, radius) in enumerate(bends):
        runs += [("a", angle, radius, 1.0 if j % 2 == 0 else -1.0), ("s", straight_m)]
    for run in runs:
        if run[0] == "s":
            if run[1] > 0:
                rows.append(_straight_row(p, t, run[1]))
                p = p + run[1] * t
        else:
            _, angle, radius, sense = run
            row, p, t = _arc_row(p, t, angle, radius, sense)
            rows.append(row)
    pieces = np.array(rows)
    # Exit frame: z' = exit tangent, y' = y (bends in x-z), x' = y' x z'.
    z = t
    y = np.array([0.0, 1.0, 0.0])
    x = np.cross(y, z)
    rot = np.stack([x, y, z])  # rows: exit axes in the construction frame
    for k in range(len(pieces)):
        for col in (_P, _C):
            pieces[k, col : col + 3] = rot @ (pieces[k, col : col + 3] - p)
        for col in (_T, _U):
            pieces[k, col : col + 3] = rot @ pieces[k, col : col + 3]
    return Tube(pieces, length_m, pieces[0, _P : _P + 3].copy(), pieces[0, _T : _T + 3].copy())


def _straight_row(p: NDArray[np.float64], t: NDArray[np.float64], length: float) -> list[float]:
    row = [0.0] * _ROW
    row[_P : _P + 3], row[_T : _T + 3], row[_EXT] = list(p), list(t), length
    return row


def _arc_row(
    p: NDArray[np.float64], t: NDArray[np.float64], angle: float, radius: float, sense: float
) -> tuple[list[float], NDArray[np.float64], NDArray[np.float64]]:
    """An arc turning ``t`` toward ``sense * n`` (n in the x-z plane), its end and tangent."""
    n = sense * np.cross(np.array([0.0, 1.0, 0.0]), t)  # in-plane normal
    c = p + radius * n
    u0 = -n
    row = [0.0] * _ROW
    row[_KIND] = 1.0
    row[_P : _P + 3], row[_T : _T + 3], row[_C : _C + 3] = list(p), list(t), list(c)
    row[_U : _U + 3], row[_R], row[_EXT] = list(u0), radius, angle
    end = c + radius * (math.cos(angle) * u0 + math.sin(angle) * t)
    tangent = -math.sin(angle) * u0 + math.cos(angle) * t
    return row, end, tangent


def piece_at(pieces: NDArray[np.float64], s: float) -> int:
    """Index of the piece holding arc length ``s`` from the start."""
    for k, row in enumerate(pieces):
        length = row[_EXT] * (row[_R] if row[_KIND] == 1.0 else 1.0)
        if s <= length:
            return k
        s -= length
    return len(pieces) - 1


def point_at(pieces: NDArray[np.float64], s: float) -> NDArray[np.float64]:
    """The centreline point at arc length ``s`` from the start, (3,) m."""
    for row in pieces:
        length = row[_EXT] * (row[_R] if row[_KIND] == 1.0 else 1.0)
        if s <= length or row is pieces[-1]:
            s = min(s, length)
            if row[_KIND] == 0.0:
                return row[_P : _P + 3] + s * row[_T : _T + 3]
            phi = s / row[_R]
            u, w = row[_U : _U + 3], row[_T : _T + 3]
            return row[_C : _C + 3] + row[_R] * (math.cos(phi) * u + math.sin(phi) * w)
        s -= length
    raise AssertionError("unreachable")


@numba.njit(cache=True)
def closest_on_tube(
    pieces: NDArray[np.float64], x: NDArray[np.float64], first: int = 0, last: int = 1 << 30
) -> tuple[float, float, float, float, float, float]:
    """Closest centreline point ``c`` to ``x`` (3,) and the tangent ``t`` there: ``(c, t)``.

    Only pieces ``first`` to ``last - 1`` (clipped to the tube) are searched: a point's
    neighbourhood along the tube, since the rod slides along it by millimetres only.
    """
    best = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    best_d2 = 1e300
    for k in range(max(first, 0), min(last, pieces.shape[0])):
        row = pieces[k]
        px, py, pz = row[1], row[2], row[3]
        tx, ty, tz = row[4], row[5], row[6]
        if row[0] == 0.0:
            s = (x[0] - px) * tx + (x[1] - py) * ty + (x[2] - pz) * tz
            s = min(max(s, 0.0), row[14])
            cx, cy, cz = px + s * tx, py + s * ty, pz + s * tz
            ux, uy, uz = tx, ty, tz
        else:
            r = row[13]
            dx, dy, dz = x[0] - row[7], x[1] - row[8], x[2] - row[9]
            a = dx * row[10] + dy * row[11] + dz * row[12]
            b = dx * tx + dy * ty + dz * tz
            phi = math.atan2(b, a) % (2.0 * math.pi)
            if phi > row[14]:  # past the end: the nearer end in angle
                phi = row[14] if phi - row[14] < 2.0 * math.pi - phi else 0.0
            cp, sp = math.cos(phi), math.sin(phi)
            cx = row[7] + r * (cp * row[10] + sp * tx)
            cy = row[8] + r * (cp * row[11] + sp * ty)
            cz = row[9] + r * (cp * row[12] + sp * tz)
            ux, uy, uz = -sp * row[10] + cp * tx, -sp * row[11] + cp * ty, -sp * row[12] + cp * tz
        d2 = (x[0] - cx) ** 2 + (x[1] - cy) ** 2 + (x[2] - cz) ** 2
        if d2 < best_d2:
            best_d2 = d2
            best = (cx, cy, cz, ux, uy, uz)
    return best
