"""Vision on the simulator's rendered frames: marker centres against ground truth, tracking.

Ground truth comes from the simulator's projection of the fixture (``sim.project_px``,
``sim.marker_px()``), never from the vision code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.vision import (
    FeatureTracker,
    TrackerConfig,
    make_marker_detector,
    quad_centre,
)

N_FRAMES = 40


def random_walk(sim: SimulatedCatheter, seed: int, n: int = N_FRAMES):
    """Frames under a seeded random walk of tendon set-points (a wandering catheter)."""
    rng = np.random.default_rng(seed)
    q = np.zeros(sim.section.n_tendons)
    for _ in range(n):
        q = np.clip(q + rng.normal(0.0, 0.04, q.shape), -0.8, 0.8)
        yield sim.step(q)


def fully_in_view(px: np.ndarray, margin_px: float = 2.0) -> bool:
    return bool(
        np.all(np.isfinite(px))
        and px[..., 0].min() > margin_px
        and px[..., 0].max() < 399 - margin_px
        and px[..., 1].min() > margin_px
        and px[..., 1].max() < 379 - margin_px
    )


def marker_corners_px(sim: SimulatedCatheter) -> np.ndarray:
    """The projected outer corners of the ArUco marker's black square, shape (4, 2)."""
    h = sim.fixture.marker_size_mm / 2.0
    c = sim.marker_base_mm
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return sim.project_px(c + square)


def env_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "env.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("preset", "seed"), [("no-bend", 1), ("one-bend", 2), ("two-bend", 3)])
def test_aruco_centre_within_half_a_pixel_on_rendered_frames(preset: str, seed: int) -> None:
    env = load_environment(preset)
    sim = SimulatedCatheter(env, seed=seed)
    det = make_marker_detector("aruco", marker_id=env.scene.marker_id)
    hint = sim.marker_px()
    n_checked = 0
    for frame in random_walk(sim, seed):
        truth = sim.marker_px()
        found = det.detect(frame, roi_hint=hint)
        if fully_in_view(marker_corners_px(sim), margin_px=4.0):
            assert found is not None
            assert np.linalg.norm(found - truth) < 0.5
            n_checked += 1
        hint = found
    assert n_checked >= 10


def test_aruco_corners_with_distortion_blur_and_noise(tmp_path: Path) -> None:
    """Radial distortion bends the square's sides, so its centre is no longer where the
    diagonals cross; the refined corners themselves stay within half a pixel."""
    # The detector is under test, not the plant: no motor hunting or per-tendon backlash
    # spread, so the random walk visits the poses it was written for.
    text = "noise_std = 4.0\n[camera]\nk1 = -0.1\n[robot]\nhunting_mm = 0.0\n"
    env = load_environment(env_file(tmp_path, text + "[friction]\nbacklash_spread = 0.0\n"))
    sim = SimulatedCatheter(env, seed=4)
    det = make_marker_detector("aruco", marker_id=env.scene.marker_id)
    n_checked = 0
    for frame in random_walk(sim, 4):
        truth = marker_corners_px(sim)
        if not fully_in_view(truth, margin_px=4.0):
            continue
        found = det.corners(frame)
        assert found is not None
        d = np.linalg.norm(found[:, None] - truth[None], axis=2)
        assert d.min(axis=1).max() < 0.5
        assert np.linalg.norm(quad_centre(found) - quad_centre(truth)) < 0.5
        n_checked += 1
    assert n_checked >= 10


def _polygon_centroid(p: np.ndarray) -> np.ndarray:
    """Area centroid of a closed polygon, shape (2,) (shoelace formula)."""
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2.0
    return np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6.0 * area)


def test_dot_centre_is_the_centroid_of_its_image(tmp_path: Path) -> None:
    """Truth: the centroid of the projected dot outline. (Under perspective it differs
    from the image of the dot's centre, ``marker_px``; docs/vision.md.)"""
    env = load_environment(env_file(tmp_path, '[scene]\nmarker = "dot"\n'))
    sim = SimulatedCatheter(env, seed=5)
    frame = sim.reset(seed=5)
    assert frame.ndim == 3
    det = make_marker_detector("dot")
    r = sim.fixture.marker_size_mm / 2.0
    th = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]
    circle = np.stack([r * np.cos(th), r * np.sin(th), np.zeros_like(th)], axis=1)
    hint = None
    n_checked = 0
    for frame in random_walk(sim, 5):
        outline = sim.project_px(sim.marker_base_mm + circle)
        found = det.detect(frame, roi_hint=hint)
        if fully_in_view(outline):
            assert found is not None
            assert np.linalg.norm(found - _polygon_centroid(outline)) < 0.5
            n_checked += 1
        hint = found
    assert n_checked >= 10


@pytest.mark.parametrize(
    ("preset", "aggregation"), [("one-bend", "median"), ("two-bend", "similarity")]
)
def test_tracker_follows_the_rendered_scene(preset: str, aggregation: str) -> None:
    """Every frame measures, and the scene's motion agrees with the marker's (the marker
    is on the fixture; perspective makes them differ a little away from the centre)."""
    sim = SimulatedCatheter(load_environment(preset), seed=6)
    tracker = FeatureTracker(TrackerConfig(aggregation=aggregation))
    assert not tracker.update(sim.reset(seed=6)).valid
    last = sim.marker_px()
    n_compared = 0
    for frame in random_walk(sim, 6):
        m = tracker.update(frame)
        assert m.valid and 0.0 < m.quality <= 1.0 and np.all(np.isfinite(m.flow))
        now = sim.marker_px()
        if now is not None and last is not None and np.linalg.norm(now - last) > 2.0:
            dm = now - last
            angle = np.arctan2(dm[0] * m.flow[1] - dm[1] * m.flow[0], dm @ m.flow)
            assert abs(np.degrees(angle)) < 15.0
            assert abs(np.linalg.norm(m.flow) / np.linalg.norm(dm) - 1.0) < 0.3
            n_compared += 1
        last = now
    assert n_compared >= 10
