"""Marker detection on photographs with markers pasted through known homographies."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from continuum_servo.errors import InputError
from continuum_servo.loop import MarkerTarget
from continuum_servo.vision import (
    ArucoMarkerDetector,
    DotMarkerDetector,
    MarkerSearch,
    make_marker_detector,
    quad_centre,
)
from continuum_servo.vision.markers import _aruco_parameters
from continuum_servo.vision.markers import _roi as search_window
from test_vision_motion import H, W, crop, photo

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
SIDE, QUIET = 60, 12  # marker side and white quiet zone in the source image, px


def paste_aruco(background: np.ndarray, marker_id: int, quad_px: np.ndarray):
    """Paste marker ``marker_id`` so that its outer corners land on ``quad_px`` (4, 2).

    Returns the image and the exact centre: the homography image of the marker's centre.
    In the source image the marker's pixels are QUIET .. QUIET + SIDE - 1, so its outer
    edges lie half a pixel outside them (OpenCV: pixel centres at integers).
    """
    n = SIDE + 2 * QUIET
    src = np.full((n, n), 255, np.uint8)
    src[QUIET : QUIET + SIDE, QUIET : QUIET + SIDE] = cv2.aruco.generateImageMarker(
        DICT, marker_id, SIDE
    )
    lo, hi = QUIET - 0.5, QUIET + SIDE - 0.5
    corners = np.float32([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    hmg = cv2.getPerspectiveTransform(corners, np.float32(quad_px))
    warped = cv2.warpPerspective(src, hmg, (W, H), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.full_like(src, 255), hmg, (W, H), flags=cv2.INTER_NEAREST)
    out = np.where(inside > 0, warped, background).astype(np.uint8)
    c = (lo + hi) / 2.0
    centre = cv2.perspectiveTransform(np.float64([[[c, c]]]), hmg).reshape(2)
    return out, centre


def random_quad(rng: np.random.Generator, tilt: float) -> np.ndarray:
    """A perspective view of a square: random centre, size, roll and corner jitter."""
    centre = rng.uniform([90.0, 90.0], [W - 90.0, H - 90.0])
    half = rng.uniform(28.0, 45.0)
    roll = rng.uniform(-np.pi, np.pi)
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * half
    rot = np.array([[np.cos(roll), -np.sin(roll)], [np.sin(roll), np.cos(roll)]])
    return centre + sq @ rot.T + rng.uniform(-tilt, tilt, (4, 2)) * half


def test_quad_centre_is_the_projective_centre() -> None:
    rng = np.random.default_rng(0)
    unit = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    for _ in range(20):
        hmg = np.eye(3) + rng.normal(0, 0.2, (3, 3))
        hmg[2, :2] *= 0.5
        pts = cv2.perspectiveTransform(unit[None], hmg)[0]
        truth = cv2.perspectiveTransform(np.array([[[0.5, 0.5]]]), hmg).reshape(2)
        assert np.allclose(quad_centre(pts), truth, atol=1e-9)
    # a parallelogram's mean and diagonal crossing coincide; degenerate: falls back to the mean
    para = np.array([[0.0, 0.0], [4.0, 1.0], [6.0, 4.0], [2.0, 3.0]])
    assert np.allclose(quad_centre(para), para.mean(axis=0))
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    assert np.allclose(quad_centre(line), line.mean(axis=0))


@pytest.mark.parametrize(("name", "seed"), [("camera", 1), ("astronaut", 2), ("brick", 3)])
def test_aruco_centre_within_half_a_pixel_under_perspective(name: str, seed: int) -> None:
    bg = crop(photo(name))
    rng = np.random.default_rng(seed)
    det = make_marker_detector("aruco", marker_id=7)
    for _ in range(6):
        img, truth = paste_aruco(bg, 7, random_quad(rng, tilt=0.15))
        found = det.detect(img)
        assert found is not None
        assert np.linalg.norm(found - truth) < 0.5
        # a hint near the marker searches a window first and gives the same centre
        near = det.detect(img, roi_hint=truth + rng.uniform(-10, 10, 2))
        assert near is not None and np.linalg.norm(near - truth) < 0.5
        # a hint far away falls back to the whole frame
        far = det.detect(img, roi_hint=(W - 1 - truth[0], H - 1 - truth[1]))
        assert far is not None and np.linalg.norm(far - truth) < 0.5


def test_aruco_not_visible_or_other_id_gives_none() -> None:
    bg = crop(photo("coffee"))
    det = ArucoMarkerDetector(marker_id=3)
    assert det.detect(bg) is None
    img, _ = paste_aruco(bg, 4, random_quad(np.random.default_rng(1), 0.05))
    assert det.detect(img) is None
    assert ArucoMarkerDetector(marker_id=4).detect(img) is not None
    # half off the frame: not detected rather than a wrong centre
    img2, _ = paste_aruco(bg, 3, np.array([[-40.0, 100], [20, 100], [20, 160], [-40, 160]]))
    assert det.detect(img2) is None


def _paste_dot(img: np.ndarray, centre: np.ndarray, radius: float, colour) -> np.ndarray:
    shift = 4  # sub-pixel centre and radius in 1/16 px
    c = np.round(centre * (1 << shift)).astype(int)
    out = img.copy()
    cv2.circle(out, (int(c[0]), int(c[1])), round(radius * (1 << shift)), colour, -1,
               cv2.LINE_AA, shift)  # fmt: skip
    return out


def test_dot_centre_in_colour_and_gray() -> None:
    rng = np.random.default_rng(9)
    gray_bg = crop(photo("camera"))
    bgr_bg = cv2.cvtColor(gray_bg, cv2.COLOR_GRAY2BGR)  # colourless scene: only the dot is red
    bright_bg = (64 + gray_bg.astype(np.uint16) * 191 // 255).astype(np.uint8)  # all >= 64
    det = DotMarkerDetector()
    for _ in range(8):
        centre = rng.uniform([60.0, 60.0], [W - 60.0, H - 60.0])
        radius = rng.uniform(5.0, 14.0)
        img = _paste_dot(bgr_bg, centre, radius, (40, 40, 210))
        found = det.detect(img)
        assert found is not None and np.linalg.norm(found - centre) < 0.5
        hinted = det.detect(img, roi_hint=centre + 5.0)
        assert hinted is not None and np.linalg.norm(hinted - centre) < 0.5
        dark = _paste_dot(bright_bg, centre, radius, 10)
        found = det.detect(dark)
        assert found is not None and np.linalg.norm(found - centre) < 0.5
    assert det.detect(bgr_bg) is None  # no red anywhere
    assert det.detect(bright_bg) is None  # nothing below the threshold
    tiny = _paste_dot(bgr_bg, np.array([100.0, 100.0]), 1.0, (40, 40, 210))
    assert det.detect(tiny) is None  # smaller than min_area_px


def test_dot_hue_range_without_wrap() -> None:
    bgr = cv2.cvtColor(crop(photo("brick")), cv2.COLOR_GRAY2BGR)
    centre = np.array([123.4, 234.6])
    img = _paste_dot(bgr, centre, 9.0, (200, 60, 20))  # blue: hue about 110
    det = make_marker_detector("dot", hsv_low=(100, 120, 70), hsv_high=(130, 255, 255))
    found = det.detect(img)
    assert found is not None and np.linalg.norm(found - centre) < 0.5
    assert DotMarkerDetector().detect(img) is None  # the red default does not see it


def test_bad_marker_options_raise_input_error() -> None:
    with pytest.raises(InputError, match="marker kind"):
        make_marker_detector("qr")
    with pytest.raises(InputError, match="dictionary"):
        make_marker_detector("aruco", dictionary="DICT_NOPE")
    with pytest.raises(InputError, match="marker_id"):
        make_marker_detector("aruco", marker_id=50)
    with pytest.raises(InputError, match="hsv_low"):
        make_marker_detector("dot", hsv_low=(200, 0, 0))
    with pytest.raises(InputError, match="options"):
        make_marker_detector("dot", colour="red")
    with pytest.raises(ValueError):
        ArucoMarkerDetector().detect(np.zeros((H, W), np.float32))


def test_dot_cut_by_the_search_window_falls_back_to_the_whole_frame() -> None:
    bgr = cv2.cvtColor(crop(photo("camera")), cv2.COLOR_GRAY2BGR)
    centre = np.array([200.3, 180.7])
    img = _paste_dot(bgr, centre, 45.0, (40, 40, 210))  # wider than the 121 px window
    det = DotMarkerDetector(roi_half_px=60)
    for offset in ((40.0, 0.0), (0.0, -45.0), (0.0, 0.0)):
        hint = centre + np.array(offset)
        found = det.detect(img, roi_hint=hint)
        assert found is not None and np.linalg.norm(found - centre) < 0.5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_window_search_finds_the_same_corners_as_the_full_threshold_sweep(seed: int) -> None:
    """The window's one threshold scale finds what the full sweep finds there (0.05 px)."""
    rng = np.random.default_rng(seed)
    det = ArucoMarkerDetector()
    sweep = cv2.aruco.ArucoDetector(DICT, _aruco_parameters())  # windows 3, 13, 23 px
    found = 0
    for name in ("astronaut", "camera", "coffee"):
        for _ in range(4):
            image, centre = paste_aruco(crop(photo(name)), 0, random_quad(rng, 0.1))
            x0, y0, x1, y1 = search_window(image.shape, centre, det.roi_half_px)
            sub = np.ascontiguousarray(image[y0:y1, x0:x1])
            reference = det.corners(sub, sweep)
            single = det.corners(sub, det._roi_detector)
            if reference is None:  # the marker sticks out of the window: both miss it
                assert single is None
                continue
            found += 1
            assert single is not None
            np.testing.assert_allclose(single, reference, atol=0.05)
            assert np.linalg.norm(det.detect(image, roi_hint=centre) - centre) < 0.5
    assert found >= 8


def test_roi_threshold_option_is_validated() -> None:
    for bad in (2, 12, 1):
        with pytest.raises(InputError, match="roi_threshold_px"):
            ArucoMarkerDetector(roi_threshold_px=bad)
    with pytest.raises(InputError, match="min_perimeter_px"):
        make_marker_detector("aruco", min_perimeter_px=3)


def test_short_contours_are_dropped_from_the_window_and_the_lost_search_only() -> None:
    """A marker 16 px wide (64 contour points < 80): the full sweep finds it, they do not."""
    background = crop(photo("camera"))
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    image, centre = paste_aruco(background, 0, np.array([W / 2, H / 2]) + 8.0 * square)
    det = ArucoMarkerDetector()
    assert np.linalg.norm(det.detect(image) - centre) < 0.5
    assert det.detect(image, sweep=False) is None
    x0, y0, x1, y1 = search_window(image.shape, centre, det.roi_half_px)
    assert det.corners(image[y0:y1, x0:x1], det._roi_detector) is None
    # the window misses it and the full sweep after it finds it
    assert np.linalg.norm(det.detect(image, roi_hint=centre) - centre) < 0.5
    # with a lower bound both find it
    low = ArucoMarkerDetector(min_perimeter_px=32)
    assert np.linalg.norm(low.detect(image, sweep=False) - centre) < 0.5
    assert low.corners(image[y0:y1, x0:x1], low._roi_detector) is not None


@pytest.mark.parametrize("seed", [0, 1])
def test_cheap_whole_frame_search_finds_the_full_sweeps_centre(seed: int) -> None:
    """``sweep=False`` (windows 3 and 13 px) on markers 56-90 px wide: the same centre."""
    rng = np.random.default_rng(seed)
    det = ArucoMarkerDetector()
    for name in ("astronaut", "camera", "coffee", "brick"):
        background = crop(photo(name))
        assert det.detect(background, sweep=False) is None
        for _ in range(3):
            image, centre = paste_aruco(background, 0, random_quad(rng, 0.1))
            full, cheap = det.detect(image), det.detect(image, sweep=False)
            assert full is not None and cheap is not None
            np.testing.assert_allclose(cheap, full, atol=0.05)
            # a hint far away: the window misses, the cheap whole-frame search finds it
            far = det.detect(image, roi_hint=(W - 1 - centre[0], H - 1 - centre[1]), sweep=False)
            assert far is not None and np.linalg.norm(far - centre) < 0.5


class ScriptedDetector:
    """A detector that finds the marker on the frames a script says and records each call."""

    def __init__(self, found: list[bool]) -> None:
        self.found = found
        self.calls: list[tuple[object, bool]] = []

    def detect(self, frame, roi_hint=None, *, sweep=True):
        hint = None if roi_hint is None else tuple(np.asarray(roi_hint).tolist())
        self.calls.append((hint, sweep))
        k = len(self.calls) - 1
        return np.array([float(k), 2.0 * k]) if self.found[k] else None


def test_marker_search_sweeps_in_full_without_a_fix_and_on_every_tenth_lost_frame() -> None:
    # frames 0-1 without the marker (no fix yet), found on 2, lost on 3-25, found on 26,
    # lost on 27-28, then reset and lost again
    script = [False, False, True] + [False] * 23 + [True, False, False, False, False]
    det = ScriptedDetector(script)
    search = MarkerSearch(det, full_sweep_every=10)
    frame = np.zeros((H, W), np.uint8)
    for k in range(29):
        found = search.find(frame)
        assert (found is not None) == script[k]
    search.reset()
    assert search.last_px is None
    for _ in range(2):
        search.find(frame)
    hints = [hint for hint, _ in det.calls]
    sweeps = [sweep for _, sweep in det.calls]
    # the hint is the last fix (frame 2's, then frame 26's), none before a fix or after reset
    assert hints[:3] == [None, None, None]
    assert hints[3:27] == [(2.0, 4.0)] * 24
    assert hints[27:29] == [(26.0, 52.0)] * 2
    assert hints[29:] == [None, None]
    # full sweeps: no fix yet (0-2), lost frames 1, 11, 21 after a fix (3, 13, 23; not 26,
    # lost frame 24, where it is found again), the first lost frame after the new fix (27),
    # and after reset
    full = [k for k, sweep in enumerate(sweeps) if sweep]
    assert full == [0, 1, 2, 3, 13, 23, 27, 29, 30]
    every = ScriptedDetector([True] + [False] * 5)
    search = MarkerSearch(every, full_sweep_every=1)
    for _ in range(6):
        search.find(frame)
    assert all(sweep for _, sweep in every.calls)
    with pytest.raises(InputError, match="full_sweep_every"):
        MarkerSearch(every, full_sweep_every=0)


def test_marker_target_searches_through_marker_search() -> None:
    det = ScriptedDetector([True, False, False, True, False])
    target = MarkerTarget(det)
    frame = np.zeros((H, W), np.uint8)
    fixes = [target.locate(frame, 0.0).px for _ in range(3)]
    target.reset()
    fixes += [target.locate(frame, 0.0).px for _ in range(2)]
    assert [fix is not None for fix in fixes] == [True, False, False, True, False]
    # lost frame 2 searches cheaply; after reset the whole frame in full
    assert det.calls == [(None, True), ((0.0, 0.0), True), ((0.0, 0.0), False), (None, True),
                         ((3.0, 6.0), True)]  # fmt: skip


def test_a_marker_only_the_full_sweep_finds_is_found_within_ten_lost_frames() -> None:
    background = crop(photo("astronaut"))
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    first, _ = paste_aruco(background, 0, np.array([100.0, 100.0]) + 30.0 * square)
    small, centre = paste_aruco(background, 0, np.array([W / 2, H / 2]) + 9.0 * square)
    det = ArucoMarkerDetector()
    # the premise: this 18 px marker is found by the full sweep only
    assert det.detect(small, sweep=False) is None
    assert np.linalg.norm(det.detect(small) - centre) < 0.5
    search = MarkerSearch(det)
    assert search.find(first) is not None
    assert search.find(background) is None  # lost frame 1: a full sweep, nothing there
    # lost frames 2-10 search cheaply and miss it; lost frame 11 sweeps in full
    found = [search.find(small) is not None for _ in range(10)]
    assert found == [False] * 9 + [True]
    assert np.linalg.norm(search.last_px - centre) < 0.5
