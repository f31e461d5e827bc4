"""Image motion from two frames: known warps of real photographs (scikit-image data)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data

from continuum_servo.vision import (
    AGGREGATORS,
    TrackerConfig,
    as_gray,
    measure_motion,
    texture_stats,
)

H, W = 380, 400
CENTRE = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
PHOTOS = ("camera", "astronaut", "brick", "grass", "coffee", "gravel")


def photo(name: str) -> np.ndarray:
    """A scikit-image photograph as uint8 grayscale, at least 400 x 380."""
    img = getattr(data, name)()
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.shape[0] < H + 40 or img.shape[1] < W + 40:
        img = cv2.resize(img, (W + 112, H + 112), interpolation=cv2.INTER_AREA)
    return img


def warp_crop(img: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Warp by the 2x3 map ``a`` (in crop coordinates) and crop the central 400 x 380 window.

    ``a`` maps a point of the reference crop to where it appears in the moving crop.
    """
    h, w = img.shape
    x0, y0 = (w - W) // 2, (h - H) // 2
    shift = np.array([x0, y0], dtype=np.float64)
    full = np.array(a, dtype=np.float64).copy()
    full[:, 2] += shift - full[:, :2] @ shift  # conjugate by the crop offset
    out = cv2.warpAffine(img, full, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(out[y0 : y0 + H, x0 : x0 + W])


def crop(img: np.ndarray) -> np.ndarray:
    return warp_crop(img, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))


def similarity(phi_rad: float, s: float, t: np.ndarray) -> np.ndarray:
    """Map ``q = s R(phi) (p - c) + c + t`` as a 2x3 matrix (c: the crop's centre)."""
    a = s * np.array([[np.cos(phi_rad), -np.sin(phi_rad)], [np.sin(phi_rad), np.cos(phi_rad)]])
    return np.hstack([a, (CENTRE - a @ CENTRE + t)[:, None]])


def _translations() -> list[tuple[float, float]]:
    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, 4)
    mag = rng.uniform(0.1, 8.0, 4)
    seeded = [(float(m * np.cos(a)), float(m * np.sin(a))) for m, a in zip(mag, ang, strict=True)]
    return [(0.25, -0.4), (8.0, 0.0), (0.0, -8.0), (-5.65, 5.65), *seeded]


@pytest.mark.parametrize("name", PHOTOS)
@pytest.mark.parametrize("method", sorted(AGGREGATORS))
def test_translation_error_below_a_tenth_of_a_pixel(name: str, method: str) -> None:
    img = photo(name)
    ref = crop(img)
    for t in _translations():
        moved = warp_crop(img, np.array([[1.0, 0.0, t[0]], [0.0, 1.0, t[1]]]))
        m = measure_motion(ref, moved, method=method)
        assert m.valid, (name, t, m.reason)
        assert np.linalg.norm(m.flow - t) < 0.1, (name, t, m.flow)
        # the tracks themselves: median per-track error
        err = np.linalg.norm(m.points_curr - m.points_prev - np.array(t), axis=1)
        assert np.median(err) < 0.1
        assert 0.5 < m.quality <= 1.0
        assert abs(m.rotation_rad) < np.radians(0.2) and abs(m.scale - 1.0) < 2e-3


@pytest.mark.parametrize("name", ["camera", "astronaut", "brick", "coffee"])
@pytest.mark.parametrize("method", sorted(AGGREGATORS))
def test_rotation_error_below_a_fifth_of_a_degree(name: str, method: str) -> None:
    img = photo(name)
    ref = crop(img)
    for angle_deg in (-3.0, -0.5, 0.3, 1.0, 3.0):
        # cv2's positive angle turns counter-clockwise on screen; ours turns +x toward +y
        a = cv2.getRotationMatrix2D((float(CENTRE[0]), float(CENTRE[1])), angle_deg, 1.0)
        m = measure_motion(ref, warp_crop(img, a), method=method)
        assert m.valid, (name, angle_deg, m.reason)
        assert abs(np.degrees(m.rotation_rad) + angle_deg) < 0.2, (angle_deg, m.rotation_rad)


@pytest.mark.parametrize("name", ["camera", "astronaut", "gravel"])
def test_similarity_recovers_rotation_scale_and_translation_at_the_centre(name: str) -> None:
    img = photo(name)
    ref = crop(img)
    rng = np.random.default_rng(11)
    for _ in range(3):
        phi = rng.uniform(-np.radians(2.0), np.radians(2.0))
        s = rng.uniform(0.98, 1.02)
        t = rng.uniform(-4.0, 4.0, 2)
        m = measure_motion(ref, warp_crop(img, similarity(phi, s, t)), method="similarity")
        assert m.valid, m.reason
        assert np.linalg.norm(m.flow - t) < 0.1
        assert abs(np.degrees(m.rotation_rad - phi)) < 0.2
        assert abs(m.scale - s) < 2e-3
        # the median aggregator gives the same rotation and scale (Theil-Sen over pairs)
        med = measure_motion(ref, warp_crop(img, similarity(phi, s, t)), method="median")
        assert abs(np.degrees(med.rotation_rad - phi)) < 0.2 and abs(med.scale - s) < 2e-3
        # and keeps the tracks far from the centre as inliers despite the rotation
        assert np.count_nonzero(med.inliers) >= 0.9 * med.n_tracks


@pytest.mark.parametrize("method", sorted(AGGREGATORS))
@pytest.mark.parametrize("name", ["camera", "grass"])
def test_identical_frames_give_exactly_zero_flow(method: str, name: str) -> None:
    ref = crop(photo(name))
    m = measure_motion(ref, ref.copy(), method=method)
    assert m.valid
    assert np.array_equal(m.flow, np.zeros(2))
    assert m.rotation_rad == 0.0 and m.scale == 1.0
    assert np.array_equal(m.points_prev, m.points_curr)


def _bad_frames(ref: np.ndarray) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {
        "blank": np.zeros_like(ref),
        "saturated": np.full_like(ref, 255),
        "grey": np.full_like(ref, 97),
        "uniform noise": rng.integers(0, 256, ref.shape, dtype=np.uint8),
        "faint noise": np.clip(128 + rng.normal(0, 5, ref.shape), 0, 255).astype(np.uint8),
        "strong noise": np.clip(128 + rng.normal(0, 60, ref.shape), 0, 255).astype(np.uint8),
    }


def _assert_invalid(m) -> None:
    assert not m.valid
    assert m.quality == 0.0
    assert np.array_equal(m.flow, np.zeros(2))
    assert m.rotation_rad == 0.0 and m.scale == 1.0
    assert m.reason


@pytest.mark.parametrize("method", sorted(AGGREGATORS))
def test_blank_saturated_and_noise_frames_are_invalid(method: str) -> None:
    ref = crop(photo("camera"))
    for bad in _bad_frames(ref).values():
        _assert_invalid(measure_motion(ref, bad, method=method))  # real -> bad
        _assert_invalid(measure_motion(bad, ref, method=method))  # bad -> real
        _assert_invalid(measure_motion(bad, bad.copy(), method=method))  # static bad frame


@pytest.mark.parametrize("method", sorted(AGGREGATORS))
def test_noise_is_rejected_by_track_consistency_even_without_the_frame_check(method: str) -> None:
    """Second line of defence: independent noise frames give tracks that disagree.

    Blurred noise is spatially smooth, so the frame check alone would let it through.
    """
    off = TrackerConfig(min_neighbour_correlation=-1.0)
    rng = np.random.default_rng(5)
    ref = crop(photo("brick"))
    n1, n2 = (rng.integers(0, 256, ref.shape, dtype=np.uint8) for _ in range(2))
    b1, b2 = (cv2.GaussianBlur(n, (0, 0), 1.5) for n in (n1, n2))
    assert texture_stats(b1)[1] > off.min_neighbour_correlation + 1.0  # smooth: passes a check
    for a, b in ((n1, n2), (b1, b2), (ref, b1), (b1, ref)):
        _assert_invalid(measure_motion(a, b, method=method, config=off))


def test_texture_statistic_separates_photos_from_noise() -> None:
    rng = np.random.default_rng(2)
    for name in PHOTOS:
        contrast, rho = texture_stats(crop(photo(name)))
        assert contrast > 10.0 and rho > 0.6, name
    for amplitude in (3.0, 20.0, 80.0):
        noise = np.clip(128 + rng.normal(0, amplitude, (H, W)), 0, 255).astype(np.uint8)
        assert abs(texture_stats(noise)[1]) < 0.05
    assert texture_stats(np.zeros((H, W), np.uint8)) == (0.0, 0.0)


def test_partly_blank_frames_still_measure() -> None:
    """Half the view dark (e.g. LED fall-off, a wall): the other half carries the motion."""
    img = photo("astronaut")
    ref, moved = crop(img), warp_crop(img, np.array([[1.0, 0.0, 3.2], [0.0, 1.0, 1.1]]))
    ref[:, : W // 2] = 0
    moved[:, : W // 2] = 0
    m = measure_motion(ref, moved, method="median")
    assert m.valid and np.linalg.norm(m.flow - (3.2, 1.1)) < 0.1


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((H, W), dtype=np.float32),
        np.zeros((H, W), dtype=np.uint16),
        np.zeros((H, W, 4), dtype=np.uint8),
        np.zeros((H, W, 1), dtype=np.uint8),
        np.zeros((H,), dtype=np.uint8),
        np.zeros((4, 4), dtype=np.uint8),
        [[0, 1], [2, 3]],
    ],
)
def test_bad_dtype_or_shape_raises_value_error(bad) -> None:
    ref = crop(photo("camera"))
    with pytest.raises(ValueError):
        measure_motion(bad, ref)
    with pytest.raises(ValueError):
        measure_motion(ref, bad)


def test_bgr_frames_are_converted_and_bad_options_rejected() -> None:
    rgb = data.astronaut()
    bgr = np.ascontiguousarray(rgb[:H, :W, ::-1])
    assert np.array_equal(as_gray(bgr), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    m = measure_motion(bgr, bgr.copy())
    assert m.valid and np.array_equal(m.flow, np.zeros(2))
    with pytest.raises(ValueError):
        measure_motion(bgr, bgr, method="mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        measure_motion(bgr[:200], bgr)
