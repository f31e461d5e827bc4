"""The test fixture: a textured plane with trackable features and an optical marker.

The fixture plane is perpendicular to the base axis, ``fixture_distance_mm`` in front of
the straight tip. Plane coordinates ``(X, Y)`` (mm) are base-frame x and y; texture
pixel ``(u, v)`` shows the point ``X = (u - c_u) / s, Y = (v - c_v) / s`` with ``s``
texture pixels per mm and ``(c_u, c_v)`` the texture's centre (pixel centres at integer
coordinates, as in OpenCV). The paper "manually added" features to track; the generated
texture does the same: a faint paper grain with dark printed shapes scattered over it.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from continuum_servo.camera import PinholeCamera
from continuum_servo.errors import InputError
from continuum_servo.sim.environment import SceneConfig, read_texture

__all__ = ["Fixture", "build_fixture", "cached_fixture", "generate_texture"]

_ARUCO_DICT = cv2.aruco.DICT_4X4_50
_ARUCO_MODULES = 6  # 4 x 4 data bits plus a one-module black border
_DOT_BGR = (40, 40, 210)  # a red dot on a beige fixture
_FEATURES_PER_MM2 = 0.03
# Fixtures kept per process (cached_fixture): a grey 2048 x 2048 texture is 4 MB, a BGR 12.
_FIXTURE_CACHE_SIZE = 4
_FIXTURES: OrderedDict[tuple[Any, ...], Fixture] = OrderedDict()


@dataclass(frozen=True)
class Fixture:
    """A rendered fixture texture and where its marker sits (would sit, for marker "none").

    Attributes
    ----------
    texture : ndarray, shape (Ht, Wt) or (Ht, Wt, 3), uint8
        Grey (ArUco marker) or BGR (dot marker) texture.
    px_per_mm : float
        Texture pixels per mm of the plane, ``s``.
    marker_centre_mm : ndarray, shape (2,)
        Marker centre ``(X, Y)`` on the plane, mm.
    marker_size_mm : float
        Side of the ArUco marker's black square as drawn (whole texels) or the dot's
        diameter, mm.
    sequence_centres_mm : tuple of ndarray, shape (2,) each
        Centres of the further ArUco markers (``scene.sequence_offsets_px``), mm.
    """

    texture: NDArray[np.uint8]
    px_per_mm: float
    marker_centre_mm: NDArray[np.float64]
    marker_size_mm: float
    sequence_centres_mm: tuple[NDArray[np.float64], ...] = ()

    @property
    def centre_px(self) -> NDArray[np.float64]:
        """Texture pixel ``(c_u, c_v)`` that shows the plane origin, shape (2,)."""
        h, w = self.texture.shape[:2]
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    def plane_from_texture(self, plane_z_mm: float) -> NDArray[np.float64]:
        """``M`` (3 x 3) with ``M (u, v, 1) = (X, Y, Z)``, the base-frame point of a texel."""
        s = self.px_per_mm
        cu, cv = self.centre_px
        return np.array([[1.0 / s, 0.0, -cu / s], [0.0, 1.0 / s, -cv / s], [0.0, 0.0, plane_z_mm]])


def generate_texture(rng: np.random.Generator, size_px: int, px_per_mm: float) -> NDArray[np.uint8]:
    """A seeded grey fixture texture: smooth shading, paper grain, dark printed shapes.

    Parameters
    ----------
    rng : numpy.random.Generator
    size_px : int
        Side of the square texture.
    px_per_mm : float
        Scale, used to size the shapes (0.6 to 2.5 mm) and their density (0.03 per mm^2).

    Returns
    -------
    ndarray, shape (size_px, size_px), uint8
    """
    shading = cv2.resize(
        rng.standard_normal((12, 12), dtype=np.float32),
        (size_px, size_px),
        interpolation=cv2.INTER_CUBIC,
    )
    grain = cv2.GaussianBlur(rng.standard_normal((size_px, size_px), dtype=np.float32), (0, 0), 1.2)
    # Float32 keeps generation fast; the levels stay far from 0 and 255 before the shapes.
    tex = cv2.convertScaleAbs(190.0 + 14.0 * shading + 12.0 * grain)
    area_mm2 = (size_px / px_per_mm) ** 2
    for _ in range(int(_FEATURES_PER_MM2 * area_mm2)):
        _draw_feature(tex, rng, px_per_mm)
    return cv2.GaussianBlur(tex, (0, 0), 0.6)


def _draw_feature(tex: NDArray[np.uint8], rng: np.random.Generator, px_per_mm: float) -> None:
    """One dark printed shape (disc, rotated square, triangle or cross) at a random place."""
    h, w = tex.shape
    centre = rng.uniform([0.0, 0.0], [w, h])
    radius = rng.uniform(0.3, 1.25) * px_per_mm
    level = int(rng.integers(15, 95))
    kind = int(rng.integers(4))
    shift = 4  # sub-pixel vertices
    scale = 1 << shift
    if kind == 0:
        cv2.circle(
            tex, tuple((centre * scale).astype(int)), int(radius * scale), level, -1,
            cv2.LINE_AA, shift,
        )  # fmt: skip
        return
    angle = rng.uniform(0.0, 2.0 * math.pi)
    if kind == 3:
        _draw_cross(tex, centre, radius, angle, level)
        return
    n_vertices = 4 if kind == 1 else 3
    t = angle + 2.0 * math.pi * np.arange(n_vertices) / n_vertices
    pts = centre + radius * np.stack([np.cos(t), np.sin(t)], axis=1)
    cv2.fillPoly(tex, [np.round(pts * scale).astype(np.int32)], level, cv2.LINE_AA, shift)


def _draw_cross(
    tex: NDArray[np.uint8], centre: NDArray[np.float64], radius: float, angle: float, level: int
) -> None:
    """Two crossing bars of length ``2 radius`` and width ``radius / 2``."""
    for a in (angle, angle + math.pi / 2):
        d = np.array([math.cos(a), math.sin(a)])
        n = np.array([-d[1], d[0]])
        hw = 0.25 * radius
        pts = np.array(
            [
                centre + radius * d + hw * n,
                centre + radius * d - hw * n,
                centre - radius * d - hw * n,
                centre - radius * d + hw * n,
            ]
        )
        cv2.fillPoly(tex, [np.round(pts * 16).astype(np.int32)], level, cv2.LINE_AA, 4)


def _fixture_texture(
    scene: SceneConfig, rng: np.random.Generator, colour: bool
) -> NDArray[np.uint8]:
    size_px = round(scene.extent_mm * scene.px_per_mm)
    if scene.texture == "generated":
        grey = generate_texture(rng, size_px, scene.px_per_mm)
        if not colour:
            return grey
        # A warm beige print: scale B and G below R.
        tint = np.array([0.86, 0.95, 1.0])
        return np.clip(grey[..., None] * tint, 0, 255).astype(np.uint8)
    image = read_texture(scene.texture, source="scene.texture")
    h, w = image.shape[:2]
    # The image's width spans the fixture; its height keeps the aspect ratio.
    size = (size_px, max(16, round(size_px * h / w)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image if colour else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def build_fixture(scene: SceneConfig, camera: PinholeCamera, rng: np.random.Generator) -> Fixture:
    """The fixture of an environment: texture plus marker, from a seeded generator.

    The marker centre sits ``marker_offset_px`` from the image centre in the view at
    rest (straight tip): ``X = o_x D / f``, ``Y = o_y D / f`` with ``D`` the fixture
    distance and ``f`` the focal length. Without an explicit offset, the offset has a
    uniformly random direction and a length uniform in
    ``[marker_offset_min_px, marker_offset_max_px]``.

    Raises
    ------
    InputError
        The texture cannot be read.
    """
    colour = scene.marker == "dot"
    tex = _fixture_texture(scene, rng, colour)
    s = scene.px_per_mm
    if scene.marker_offset_px is None:
        angle = rng.uniform(-math.pi, math.pi)
        radius = rng.uniform(scene.marker_offset_min_px, scene.marker_offset_max_px)
        offset_px = radius * np.array([math.cos(angle), math.sin(angle)])
    else:
        offset_px = np.asarray(scene.marker_offset_px, dtype=np.float64)
    wanted_mm = offset_px * scene.fixture_distance_mm / camera.focal_px
    h, w = tex.shape[:2]
    centre_tex = np.array([(w - 1) / 2.0, (h - 1) / 2.0]) + wanted_mm * s
    half = 0.5 * scene.marker_size_mm * s * (1.0 + 2.0 / _ARUCO_MODULES)
    if (
        np.any(centre_tex - half < 0)
        or centre_tex[0] + half > w - 1
        or centre_tex[1] + half > h - 1
    ):
        raise ValueError("the marker falls off the fixture (Environment validates this)")
    if scene.marker == "none":  # markerless: the placement is drawn, nothing is pasted
        size_px = scene.marker_size_mm * s
    elif colour:
        centre_tex, size_px = _draw_dot(tex, centre_tex, 0.5 * scene.marker_size_mm * s)
    else:
        centre_tex, size_px = _draw_aruco(
            tex, centre_tex, scene.marker_size_mm * s, scene.marker_id
        )
    origin = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    marker_mm = (centre_tex - origin) / s
    sequence = []
    for i, offset in enumerate(scene.sequence_offsets_px, start=1):
        at = origin + np.asarray(offset, float) * scene.fixture_distance_mm / camera.focal_px * s
        if np.any(at - half < 0) or at[0] + half > w - 1 or at[1] + half > h - 1:
            raise InputError(f"scene.sequence_offsets_px: marker {i} falls off the fixture")
        centre, _ = _draw_aruco(tex, at, scene.marker_size_mm * s, scene.marker_id + i)
        sequence.append((centre - origin) / s)
    return Fixture(tex, s, marker_mm, size_px / s, tuple(sequence))


def _draw_aruco(
    tex: NDArray[np.uint8], centre_px: NDArray[np.float64], side_px: float, marker_id: int
) -> tuple[NDArray[np.float64], float]:
    """Paste an ArUco marker with a white quiet zone; returns its exact centre and side (texels)."""
    module = max(1, round(side_px / _ARUCO_MODULES))
    side = module * _ARUCO_MODULES
    dictionary = cv2.aruco.getPredefinedDictionary(_ARUCO_DICT)
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side, borderBits=1)
    u0, v0 = np.round(centre_px - (side - 1) / 2.0).astype(int)
    tex[v0 - module : v0 + side + module, u0 - module : u0 + side + module] = 255
    tex[v0 : v0 + side, u0 : u0 + side] = marker
    return np.array([u0 + (side - 1) / 2.0, v0 + (side - 1) / 2.0]), float(side)


def _draw_dot(
    tex: NDArray[np.uint8], centre_px: NDArray[np.float64], radius_px: float
) -> tuple[NDArray[np.float64], float]:
    """Draw the coloured dot (anti-aliased, sub-pixel centre); returns centre and diameter."""
    shift = 4
    c = np.round(centre_px * (1 << shift)).astype(int)
    cv2.circle(tex, (int(c[0]), int(c[1])), round(radius_px * (1 << shift)), _DOT_BGR, -1,
               cv2.LINE_AA, shift)  # fmt: skip
    return c / float(1 << shift), 2.0 * radius_px


def cached_fixture(
    scene: SceneConfig, camera: PinholeCamera, seed: np.random.SeedSequence
) -> Fixture:
    """:func:`build_fixture` from ``default_rng(seed)``, built once per process per input.

    Sweeps and studies run many trials of one scene and seed in a worker process, and
    the texture is most of a trial's set-up (about 60 ms of 2048 x 2048 texels): the
    last few fixtures are kept, keyed by the scene, the camera, the seed sequence and,
    for an image texture, a digest of the file's bytes, so an edited file is read again.
    The cached texture is read-only (every trial shares it).

    Raises
    ------
    InputError
        The texture cannot be read.
    """
    key = _fixture_key(scene, camera, seed)
    if key is not None and key in _FIXTURES:
        _FIXTURES.move_to_end(key)
        return _FIXTURES[key]
    fixture = build_fixture(scene, camera, np.random.default_rng(seed))
    fixture.texture.flags.writeable = False
    if key is not None:
        _FIXTURES[key] = fixture
        while len(_FIXTURES) > _FIXTURE_CACHE_SIZE:
            _FIXTURES.popitem(last=False)
    return fixture


def _fixture_key(
    scene: SceneConfig, camera: PinholeCamera, seed: np.random.SeedSequence
) -> tuple[Any, ...] | None:
    """What a fixture depends on; None (not cached) for an image file that cannot be read."""
    content = b""
    if scene.texture != "generated":
        try:  # the file's digest: an image rewritten in place is read again
            content = hashlib.blake2b(Path(scene.texture).read_bytes(), digest_size=16).digest()
        except OSError:
            return None
    return (scene, camera, seed.entropy, seed.spawn_key, seed.pool_size, content)
