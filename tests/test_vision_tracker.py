"""FeatureTracker: re-detection rules, stable ids, masks, resets, sequences of known warps."""

from __future__ import annotations

import numpy as np
import pytest

from continuum_servo.vision import FeatureTracker, TrackerConfig
from test_vision_motion import H, W, crop, photo, warp_crop


def shifted(img: np.ndarray, t) -> np.ndarray:
    return warp_crop(img, np.array([[1.0, 0.0, t[0]], [0.0, 1.0, t[1]]]))


def pairwise_min_distance(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(d.min())


def test_first_frame_detects_and_is_invalid() -> None:
    cfg = TrackerConfig(max_features=100, min_distance_px=9.0, border_px=12)
    tr = FeatureTracker(cfg)
    m = tr.update(crop(photo("camera")))
    assert not m.valid and m.quality == 0.0 and m.reason == "first frame"
    pts = tr.points
    assert len(pts) == 100 and tr.n_redetections == 1
    assert np.array_equal(tr.ids, np.arange(100))
    assert pts[:, 0].min() >= 12 and pts[:, 0].max() <= W - 1 - 12
    assert pts[:, 1].min() >= 12 and pts[:, 1].max() <= H - 1 - 12
    # goodFeaturesToTrack's minimum distance holds between all pairs
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 9.0


@pytest.mark.parametrize("aggregation", ["median", "similarity"])
def test_sequence_of_translations_with_stable_ids(aggregation: str) -> None:
    img = photo("astronaut")
    tr = FeatureTracker(TrackerConfig(aggregation=aggregation, min_tracks=40))
    rng = np.random.default_rng(1)
    offset = np.zeros(2)
    tr.update(shifted(img, offset))
    last = None
    for _ in range(12):
        step = rng.uniform(-3.0, 3.0, 2)
        offset = offset + step
        m = tr.update(shifted(img, offset))
        assert m.valid, m.reason
        assert np.linalg.norm(m.flow - step) < 0.1
        if last is not None:
            # a track keeps its id: where it ended last frame is where it starts now
            common, i_now, i_last = np.intersect1d(m.ids, last.ids, return_indices=True)
            assert len(common) >= 40
            assert np.array_equal(m.points_prev[i_now], last.points_curr[i_last])
        last = m
    assert tr.n_redetections == 1  # plenty survive small motions: never re-detected


def _half_flattened(img: np.ndarray, t) -> np.ndarray:
    frame = shifted(img, t)
    frame[:, : W // 2] = 128  # the left half loses its texture: those tracks die
    return frame


def test_redetection_keeps_survivors_and_adds_corners_away_from_them() -> None:
    img = photo("camera")
    cfg = TrackerConfig(max_features=100, min_tracks=80, min_distance_px=10.0)
    tr = FeatureTracker(cfg)
    tr.update(shifted(img, (0.0, 0.0)))
    before_pts, before_ids = tr.points, tr.ids
    m = tr.update(_half_flattened(img, (1.5, -0.5)))
    assert m.valid, m.reason
    survivors = m.ids[m.inliers]
    assert 10 < len(survivors) < cfg.min_tracks  # the case under test
    assert tr.n_redetections == 2
    ids, pts = tr.ids, tr.points
    k = len(survivors)
    # survivors first, same ids, same positions as measured; originals never renumbered
    assert np.array_equal(ids[:k], survivors)
    assert np.array_equal(pts[:k], m.points_curr[m.inliers])
    assert np.all(np.isin(survivors, before_ids))
    # survivors sit where the known shift puts them
    orig = before_pts[np.searchsorted(before_ids, survivors)]
    assert np.median(np.linalg.norm(pts[:k] - orig - (1.5, -0.5), axis=1)) < 0.1
    # new corners: new ids, at least min_distance from every survivor, total capped
    new_ids, new_pts = ids[k:], pts[k:]
    assert len(new_ids) > 0 and len(ids) <= cfg.max_features
    assert new_ids.min() > before_ids.max() and len(np.unique(ids)) == len(ids)
    assert pairwise_min_distance(new_pts, pts[:k]) >= cfg.min_distance_px
    # no corner in the flattened half (no texture there)
    assert new_pts[:, 0].min() > W // 2 - 2
    # the next frame measures with old and new tracks together
    m2 = tr.update(_half_flattened(img, (3.0, -1.0)))
    assert m2.valid and np.linalg.norm(m2.flow - (1.5, -0.5)) < 0.1


def test_no_redetection_while_enough_tracks_survive() -> None:
    img = photo("camera")
    tr = FeatureTracker(TrackerConfig(max_features=100, min_tracks=20))
    tr.update(shifted(img, (0.0, 0.0)))
    ids0 = tr.ids
    m = tr.update(_half_flattened(img, (1.0, 1.0)))
    assert m.valid and 20 <= np.count_nonzero(m.inliers) < 100
    assert tr.n_redetections == 1
    assert np.all(np.isin(tr.ids, ids0))  # nothing new was added


def test_excluded_circles_and_masks_get_no_corners() -> None:
    ref = crop(photo("camera"))
    centre, radius = (150.0, 160.0), 45.0
    tr = FeatureTracker(TrackerConfig(max_features=150, quality_level=0.001))
    tr.update(ref, exclude=[(centre, radius)])
    assert np.linalg.norm(tr.points - centre, axis=1).min() >= radius - 0.5
    mask = np.zeros((H, W), dtype=bool)
    mask[:, 200:] = True
    tr2 = FeatureTracker(TrackerConfig(max_features=150))
    tr2.update(ref, exclude=mask)
    assert tr2.points[:, 0].max() < 200
    with pytest.raises(ValueError):
        FeatureTracker().update(ref, exclude=np.zeros((10, 10), dtype=bool))
    with pytest.raises(ValueError):
        FeatureTracker().update(ref, exclude=[(1.0, 2.0, 3.0)])


def test_tracks_leaving_through_the_border_are_dropped() -> None:
    img = photo("brick")
    cfg = TrackerConfig(border_px=20, min_tracks=10)
    tr = FeatureTracker(cfg)
    tr.update(shifted(img, (0.0, 0.0)))
    m = tr.update(shifted(img, (7.0, 0.0)))
    assert m.valid
    assert m.points_curr[:, 0].max() <= W - 1 - 20
    # everything that started within 7 px of the right border limit has gone
    start = tr.points[:, 0] - 7.0
    assert np.all(start <= W - 1 - 20 - 7.0 + 0.1)


def test_a_bad_frame_resets_the_tracker() -> None:
    img = photo("coffee")
    tr = FeatureTracker()
    tr.update(shifted(img, (0.0, 0.0)))
    assert tr.update(shifted(img, (1.0, 0.0))).valid
    noise = np.random.default_rng(4).integers(0, 256, (H, W), dtype=np.uint8)
    m = tr.update(noise)
    assert not m.valid and m.quality == 0.0 and "noise" in m.reason
    assert len(tr.points) == 0
    m = tr.update(shifted(img, (2.0, 0.0)))
    assert not m.valid and m.reason == "first frame"
    ids_after = tr.ids
    assert ids_after.min() >= 100  # ids are never reused after a reset
    m = tr.update(shifted(img, (3.0, 0.5)))
    assert m.valid and np.linalg.norm(m.flow - (1.0, 0.5)) < 0.1


def test_caller_may_reuse_its_frame_buffer() -> None:
    img = photo("camera")
    tr = FeatureTracker()
    buf = np.empty((H, W), dtype=np.uint8)
    buf[:] = shifted(img, (0.0, 0.0))
    tr.update(buf)
    buf[:] = shifted(img, (2.0, -1.0))
    m = tr.update(buf)
    assert m.valid and np.linalg.norm(m.flow - (2.0, -1.0)) < 0.1


def test_without_forward_backward_check_one_pass_still_measures() -> None:
    img = photo("gravel")
    tr = FeatureTracker(TrackerConfig(fb_check=None))
    tr.update(shifted(img, (0.0, 0.0)))
    m = tr.update(shifted(img, (-2.5, 4.0)))
    assert m.valid and np.linalg.norm(m.flow - (-2.5, 4.0)) < 0.1


def test_quality_falls_with_disagreeing_tracks() -> None:
    """A second motion in part of the view lowers the inlier fraction and the quality."""
    img = photo("astronaut")
    ref = shifted(img, (0.0, 0.0))
    moved = shifted(img, (2.0, 0.0))
    other = shifted(img, (-3.0, 2.0))
    moved[:, 260:] = other[:, 260:]  # a strip moving differently
    tr = FeatureTracker(TrackerConfig(max_features=200, min_tracks=20))
    tr.update(ref)
    m = tr.update(moved)
    assert m.valid and np.linalg.norm(m.flow - (2.0, 0.0)) < 0.1
    inlier_fraction = np.count_nonzero(m.inliers) / m.n_tracks
    assert inlier_fraction < 0.9
    assert m.quality <= inlier_fraction  # the first factor of the quality
    tr2 = FeatureTracker(TrackerConfig(max_features=200, min_tracks=20))
    tr2.update(ref)
    clean = tr2.update(shifted(img, (2.0, 0.0)))
    assert clean.quality > m.quality


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        TrackerConfig(min_tracks=200, max_features=100)
    with pytest.raises(ValueError):
        TrackerConfig(aggregation="mean")
    with pytest.raises(ValueError):
        TrackerConfig(fb_check=-1.0)
