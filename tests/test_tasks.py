"""Tasks beyond one target: the sequence scene, its target provider, and the metrics.

The metrics are checked against synthetic target paths with known answers (a straight
approach, a right-angle one, jitter that the 6 Hz sampling does not count); the scene
holds five detectable markers, each at least 80 px from the previous one; and a closed
loop visits all five in an ideal environment, reusing what it learnt.
"""

import math

import numpy as np
import pytest

from continuum_servo.experiments.plots import plot_sequence_paths
from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.sim import Environment, FrictionConfig, SimulatedCatheter
from continuum_servo.tasks import (
    SEQUENCE_LAYOUT_PX,
    SequenceTarget,
    path_efficiency,
    target_metrics,
)

CENTRE = np.array([199.5, 189.5])


def test_straight_approach_has_efficiency_one():
    t = np.arange(31) / 30.0
    path = CENTRE + np.outer(1.0 - t, [90.0, 0.0])
    assert path_efficiency(path, 0, 30) == pytest.approx(1.0)


def test_right_angle_path_has_efficiency_one_over_root_two():
    # 60 px along x, then 60 px along y, 5 frames per 10 px: samples fall on the corner
    xs = np.linspace(0.0, 60.0, 31)
    leg1 = np.stack([xs, np.zeros_like(xs)], 1)
    leg2 = np.stack([np.full(30, 60.0), xs[1:]], 1)
    path = np.concatenate([leg1, leg2])
    assert path_efficiency(path, 0, 60) == pytest.approx(math.sqrt(2.0) / 2.0)


def test_jitter_between_samples_is_not_path():
    n = 61
    path = CENTRE + np.outer(np.linspace(1.0, 0.0, n), [80.0, 0.0])
    jitter = np.zeros((n, 2))
    jitter[1::5, 1] = 3.0  # off the samples taken every 5th frame
    assert path_efficiency(path + jitter, 0, n - 1) == pytest.approx(1.0)
    # sampled every frame, the same jitter would count: each of the 12 excursions
    # turns two steps of dx = 4/3 px into two of sqrt(dx^2 + 3^2)
    dx = 80.0 / 60.0
    length = 80.0 + 12 * (2 * math.hypot(dx, 3.0) - 2 * dx)
    assert path_efficiency(path + jitter, 0, n - 1, every=1) == pytest.approx(80.0 / length)


def test_target_metrics_of_a_synthetic_sequence():
    # target 0 approaches straight and arrives at frame 20; target 1 never arrives
    t = np.arange(60) / 30.0
    index = np.repeat([0, 1], 30)
    path = np.empty((60, 2))
    path[:30] = CENTRE + np.outer(np.clip(1.0 - np.arange(30) / 20.0, 0, 1), [0.0, 50.0])
    path[30:] = CENTRE + np.array([100.0, 0.0])
    first, second = target_metrics(t, path, CENTRE, index)
    assert first["index"] == 0 and first["converged"] is True
    # within 10 px first at frame 16 (50 (1 - 16/20) = 10)
    assert first["time_to_converge_s"] == pytest.approx(16 / 30.0)
    assert first["path_efficiency"] == pytest.approx(1.0)
    assert second == {
        "index": 1,
        "converged": False,
        "time_to_converge_s": None,
        "path_efficiency": None,
    }


def test_layout_has_five_targets_each_80_px_from_the_previous():
    pts = np.array(SEQUENCE_LAYOUT_PX)
    assert len(pts) >= 5
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.all(steps >= 80.0)


def _ideal(roll_deg):
    return Environment(
        name="ideal",
        roll_deg=roll_deg,
        roll_drift_deg_per_s=0.0,
        friction=FrictionConfig(mu=0.0, backlash_mm=0.0, hysteresis_mm=0.0),
        robot={"hunting_mm": 0.0},
    )


def test_sequence_scene_shows_every_marker_where_it_was_placed():
    cfg = TrialConfig(env=_ideal(0.0), task="sequence")
    env = cfg.environment()
    sim = SimulatedCatheter(env, seed=3)
    frame = sim.reset(seed=3)
    provider = SequenceTarget(5, 1.0)
    for i, offset in enumerate(SEQUENCE_LAYOUT_PX):
        fix = provider.locate(frame, float(i))
        assert fix.index == i and fix.px is not None
        np.testing.assert_allclose(fix.px, CENTRE + np.array(offset), atol=1.5)
        sim.set_target_marker(i)
        np.testing.assert_allclose(sim.target_px(), fix.px, atol=0.5)


def test_sequence_closed_loop_visits_all_targets(tmp_path):
    rec = run_trial(
        TrialConfig(
            env=_ideal(120.0), estimator="vector", task="sequence", dwell_s=3.0, seconds=15.0
        )
    )
    targets = target_metrics(rec.t_s, rec.true_target_px, rec.centre_px, rec.target_index)
    assert [t["index"] for t in targets] == [0, 1, 2, 3, 4]
    assert all(t["converged"] for t in targets)
    # the later targets reuse the learnt correction: near-straight approaches
    assert min(t["path_efficiency"] for t in targets[1:]) > 0.85
    figure = plot_sequence_paths([rec], tmp_path / "paths.png")
    assert figure is not None and figure.stat().st_size > 5000
