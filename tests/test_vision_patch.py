"""Patch targets: the tracker on known warps of real photographs, bad input, the sim truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from skimage import data

from continuum_servo.errors import InputError
from continuum_servo.loop import MarkerTarget, make_target
from continuum_servo.sim import (
    FaultyCatheter,
    SimulatedCatheter,
    faults_from_spec,
    load_environment,
)
from continuum_servo.vision import make_marker_detector
from continuum_servo.vision.patch import (
    PatchTracker,
    TargetSpec,
    parse_target,
    patch_texture_eigenvalue,
    pick_patch,
)

W, H = 400, 380
CENTRE = np.array([(W - 1) / 2.0, (H - 1) / 2.0])


def _photo(name: str) -> np.ndarray:
    img = getattr(data, name)()
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return cv2.resize(gray, (1024, 1024), interpolation=cv2.INTER_CUBIC)


def _servo_clip(name: str, seed: int, n: int = 90, roll_deg: float = 5.0, zoom: float = 0.15):
    """Frames of a photograph under known affine maps that carry a patch to the centre.

    The texture point under the patch goes from ``c0`` (picked by ``pick_patch``) to the
    image centre over the first 80 % of the clip while the view rolls by ``roll_deg``,
    zooms by ``1 + zoom`` and brightens from 0.7 to 1 (sensor noise 3 grey levels).
    Returns frames, the true patch centre per frame (n, 2) and ``c0``.
    """
    tex = _photo(name)
    rng = np.random.default_rng(seed)
    t0 = np.array([-300.0, -300.0])
    first = cv2.warpAffine(tex, np.hstack([np.eye(2), t0[:, None]]), (W, H))
    c0 = np.array(pick_patch(first, np.random.default_rng(seed)))
    p_tex = c0 - t0
    frames, truth = [], []
    for i in range(n):
        u = min(1.0, i / (0.8 * n))
        a = math.radians(roll_deg) * u
        lin = (1 + zoom * u) * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        want = c0 + (CENTRE - c0) * u
        m = np.hstack([lin, (want - lin @ p_tex)[:, None]])
        f = cv2.warpAffine(tex, m, (W, H), flags=cv2.INTER_LINEAR)
        f = np.clip(f * (0.7 + 0.3 * u) + rng.normal(0.0, 3.0, f.shape), 0, 255)
        frames.append(f.astype(np.uint8))
        truth.append(want)
    return frames, np.array(truth), c0


def _track(tracker: PatchTracker, frames: list[np.ndarray]) -> np.ndarray:
    out = []
    for k, f in enumerate(frames):
        fix = tracker.locate(f, k / 30.0)
        out.append(np.full(2, np.nan) if fix.px is None else fix.px)
    return np.array(out)


@pytest.mark.parametrize(("photo", "seed"), [("camera", 0), ("astronaut", 1), ("brick", 0)])
def test_patch_follows_known_warp_of_photograph(photo: str, seed: int) -> None:
    frames, truth, c0 = _servo_clip(photo, seed)
    tracker = PatchTracker(TargetSpec("patch", None, 48), seed=seed)
    got = _track(tracker, frames)
    assert tracker.centre_px == pytest.approx(tuple(c0))
    assert np.all(np.isfinite(got)), "lost on a clean clip"
    err = np.linalg.norm(got - truth, axis=1)
    # The affine fit of ~20 LK corners is good to a few tenths of a pixel here.
    assert np.sqrt(np.mean(err**2)) < 0.3
    assert err.max() < 0.6


def test_auto_patch_is_textured_in_the_annulus_and_seeded() -> None:
    frame = cv2.warpAffine(_photo("astronaut"), np.float64([[1, 0, -300], [0, 1, -300]]), (W, H))
    picks = [pick_patch(frame, np.random.default_rng(s)) for s in (0, 0, 1)]
    assert picks[0] == picks[1]
    for c in picks:
        r = float(np.hypot(*(np.array(c) - CENTRE)))
        assert 80.0 <= r <= 130.0
    # Better textured than a typical patch of the annulus.
    rng = np.random.default_rng(5)
    angles = rng.uniform(-math.pi, math.pi, 40)
    others = [
        patch_texture_eigenvalue(
            frame, tuple(CENTRE + 105 * np.array([math.cos(a), math.sin(a)])), 48
        )
        for a in angles
    ]
    assert patch_texture_eigenvalue(frame, picks[0], 48) > np.median(others)


def test_occluded_patch_is_lost_then_reacquired_near_and_far() -> None:
    frames, truth, _ = _servo_clip("camera", 0, n=60)
    tracker = PatchTracker(TargetSpec("patch", None, 48), seed=0)
    _track(tracker, frames[:20])
    rng = np.random.default_rng(3)
    hidden = frames[20].copy()
    x, y = np.round(truth[20]).astype(int)
    hidden[y - 40 : y + 41, x - 40 : x + 41] = np.clip(70 + rng.normal(0, 3, (81, 81)), 0, 255)
    fix = tracker.locate(hidden, 0.0)
    assert fix.px is None and fix.confidence == 0.0 and tracker.lost
    fix = tracker.locate(frames[30], 0.0)  # it moved ~20 px meanwhile: the local search finds it
    assert fix.px is not None and np.linalg.norm(fix.px - truth[30]) < 0.6
    # A jump beyond the local window: found by the whole-frame search.
    tracker.locate(hidden, 0.0)
    shift = np.float64([[1, 0, -95], [0, 1, 70]])
    moved = cv2.warpAffine(frames[30], shift, (W, H), borderMode=cv2.BORDER_REFLECT)
    fix = tracker.locate(moved, 0.0)
    assert fix.px is not None
    assert np.linalg.norm(fix.px - (truth[30] + [-95, 70])) < 0.6


def test_patch_leaving_the_image_is_lost() -> None:
    frames, truth, _ = _servo_clip("astronaut", 0, n=5)
    tracker = PatchTracker(TargetSpec("patch", None, 48), seed=0)
    _track(tracker, frames)
    dx = float(W - truth[-1][0] - 10.0)  # the patch's centre 10 px from the right edge
    shift = np.float64([[1, 0, dx], [0, 1, 0]])
    assert tracker.locate(cv2.warpAffine(frames[-1], shift, (W, H)), 0.0).px is None


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("marker", TargetSpec()),
        ("patch:120,80", TargetSpec("patch", (120.0, 80.0), 48)),
        ("patch:120.5, 80,32", TargetSpec("patch", (120.5, 80.0), 32)),
        ("patch:auto", TargetSpec("patch", None, 48)),
        ("patch:auto,64", TargetSpec("patch", None, 64)),
    ],
)
def test_parse_target(text: str, expected: TargetSpec) -> None:
    assert parse_target(text) == expected
    assert parse_target(str(expected)) == expected


@pytest.mark.parametrize("text", ["patch", "patch:1", "patch:1,2,3,4", "dot", "patch:auto,x"])
def test_parse_target_rejects_malformed(text: str) -> None:
    with pytest.raises(InputError, match=r"^target: expected"):
        parse_target(text)


def test_bad_patches_name_target() -> None:
    frame = cv2.warpAffine(_photo("camera"), np.float64([[1, 0, -300], [0, 1, -300]]), (W, H))
    with pytest.raises(InputError, match=r"^target: patch size 8 px is too small") as err:
        parse_target("patch:200,190,8")
    assert err.value.field == "target"  # the library names its field; the CLI, --target
    with pytest.raises(InputError, match=r"^target: .* not inside the 400 x 380 image"):
        PatchTracker(parse_target("patch:390,190")).locate(frame, 0.0)
    flat = np.clip(120 + np.random.default_rng(0).normal(0, 3, (H, W)), 0, 255).astype(np.uint8)
    with pytest.raises(InputError, match=r"^target: patch at \(200, 190\) is featureless"):
        PatchTracker(parse_target("patch:200,190")).locate(flat, 0.0)
    with pytest.raises(InputError, match=r"^target: patch:auto found no textured patch"):
        PatchTracker(parse_target("patch:auto")).locate(flat, 0.0)


def test_make_target_picks_the_provider() -> None:
    assert isinstance(make_target("marker", "dot"), MarkerTarget)
    assert isinstance(make_target("patch:auto,32", seed=3), PatchTracker)
    with pytest.raises(InputError, match=r"^target"):
        make_target("patch:")


# -- simulator ground truth ---------------------------------------------------------


def _markerless(name: str = "one-bend"):
    env = load_environment(name)
    return env.model_copy(update={"scene": env.scene.model_copy(update={"marker": "none"})})


def test_markerless_scene_shows_no_marker_and_the_same_texture() -> None:
    sim = SimulatedCatheter(_markerless(), seed=4)
    frame = sim.reset(seed=4)
    assert make_marker_detector("aruco").detect(frame) is None
    marked = SimulatedCatheter(load_environment("one-bend"), seed=4).reset(seed=4)
    m = marked.astype(int) - frame.astype(int)
    centre = np.round(SimulatedCatheter(load_environment("one-bend"), seed=4).marker_px()).astype(
        int
    )
    far = np.ones_like(m, bool)
    far[centre[1] - 40 : centre[1] + 41, centre[0] - 40 : centre[0] + 41] = False
    # Outside the marker the views agree up to the sensor noise (same texture, new noise).
    assert np.abs(m[far]).mean() < 6.0


def test_fixture_point_projects_back_to_its_pixel_in_any_pose() -> None:
    sim = SimulatedCatheter(_markerless(), seed=1)
    px = np.array([250.3, 120.7])
    sim.set_target_point(px, 48)
    np.testing.assert_allclose(sim.target_px(), px, atol=1e-9)
    for _ in range(20):
        sim.step(np.array([0.4, 0.0, -0.4, 0.1]))
    seen = sim.target_px()
    assert seen is not None and np.linalg.norm(seen - px) > 20.0  # the view moved
    np.testing.assert_allclose(sim.fixture_point_mm(seen), sim.target_base_mm, atol=1e-9)
    assert sim.target_size_mm == pytest.approx(48 * sim.fixture_distance_mm / sim.camera.focal_px)


def test_occlude_fault_covers_the_patch_target() -> None:
    env = _markerless()
    sim = FaultyCatheter(SimulatedCatheter(env, seed=0), faults_from_spec("occlude=0-1"), seed=0)
    sim.reset_delivery(seed=0)
    px = np.array([270.0, 140.0])
    sim.sim.set_target_point(px, 48)
    _, covered = sim.step_delivery(np.zeros(4))
    x, y = np.round(sim.target_px()).astype(int)
    spot = covered[y - 24 : y + 25, x - 24 : x + 25].astype(float)
    assert abs(spot.mean() - 70.0) < 3.0 and spot.std() < 5.0  # the flat, dark occluder
