"""Outcome rules and crash-safe logs."""

import csv
import json
import math

import numpy as np
import pytest

from continuum_servo.experiments.outcome import OutcomeRules, classify_trial
from continuum_servo.logs import (
    TrialCsvWriter,
    atomic_write_json,
    markdown_table,
    trial_csv_columns,
)

FPS = 30.0
CENTRE = np.array([199.5, 189.5])


def _times(seconds):
    return np.arange(int(seconds * FPS)) / FPS


def test_exponential_approach_converges_at_the_tolerance_crossing():
    t = _times(20)
    d = 100.0 * np.exp(-t / 2.0)  # crosses 10 px at t = 2 ln 10
    target = CENTRE + np.stack([d, np.zeros_like(d)], axis=1)
    out = classify_trial(t, target, CENTRE)
    assert out.outcome == "converged" and out.converged
    assert out.time_to_converge_s == pytest.approx(2 * math.log(10), abs=1 / FPS)
    assert out.final_distance_px == pytest.approx(d[-1])


def test_reaching_tolerance_less_than_hold_before_the_end_is_not_converged():
    t = _times(10)
    d = np.where(t < 8.0, 50.0, 5.0)  # within tolerance only for the last 2 s
    target = CENTRE + np.stack([d, np.zeros_like(d)], axis=1)
    out = classify_trial(t, target, CENTRE, OutcomeRules(hold_s=3.0))
    assert not out.converged and out.time_to_converge_s is None


def test_circle_at_constant_radius_is_orbiting():
    t = _times(20)
    ang = 0.5 * t  # 5 rad in the last 10 s
    target = CENTRE + 60.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert classify_trial(t, target, CENTRE).outcome == "orbiting"


def test_still_target_with_jitter_is_stalled():
    rng = np.random.default_rng(0)
    t = _times(20)
    target = CENTRE + np.array([40.0, 0.0]) + rng.normal(0, 0.2, size=(t.size, 2))
    assert classify_trial(t, target, CENTRE).outcome == "stalled"


def test_lost_or_pushed_away_is_diverged():
    t = _times(20)
    d = 50.0 + 5.0 * t
    target = CENTRE + np.stack([d, np.zeros_like(d)], axis=1)
    assert classify_trial(t, target, CENTRE).outcome == "diverged"
    lost = target.copy()
    lost[t > 15] = np.nan
    out = classify_trial(t, lost, CENTRE)
    assert out.outcome == "diverged"
    assert out.final_distance_px == pytest.approx(d[t <= 15][-1])


def test_csv_rows_are_on_disk_before_close_and_never_nan(tmp_path):
    path = tmp_path / "trial.csv"
    cols = trial_csv_columns(4, extra=("held",))
    w = TrialCsvWriter(path, cols)
    w.write({"t_s": 0.0, "target_x_px": float("nan"), "distance_px": float("inf"), "held": True})
    w.write({"t_s": 1 / 30, "target_x_px": 12.5, "q3_mm": -0.25})
    # Read while the writer is still open: rows are flushed as written.
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == 2
    assert rows[0]["target_x_px"] == "" and rows[0]["distance_px"] == "" and rows[0]["held"] == "1"
    assert rows[1]["q3_mm"] == "-0.25"
    with pytest.raises(ValueError, match="unknown log columns"):
        w.write({"bogus": 1})
    w.close()
    assert "nan" not in path.read_text().lower() and "inf" not in path.read_text().lower()


def test_atomic_json_replaces_whole_file_and_nulls_non_finite(tmp_path):
    path = tmp_path / "summary.json"
    atomic_write_json(path, {"trials": [{"x": float("nan"), "y": np.float64(2.0)}]})
    atomic_write_json(path, {"trials": [{"x": 1.0, "y": np.float64(float("inf"))}]})
    assert json.loads(path.read_text()) == {"trials": [{"x": 1.0, "y": None}]}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_markdown_table():
    text = markdown_table(
        [{"env": "no-bend", "alpha": 0.95, "converged": True, "d": 3.14159}],
        ["env", "alpha", "converged", "d", "missing"],
    )
    lines = text.splitlines()
    assert lines[0] == "| env | alpha | converged | d | missing |"
    assert lines[2] == "| no-bend | 0.95 | yes | 3.142 | - |"


def _series(env, alpha, estimator="iir", seed=0):
    from continuum_servo.experiments.trial import TrialConfig, TrialRecord

    t = _times(5)
    ang = t
    n = t.size
    target = CENTRE + (80 * np.exp(-t))[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    nan2, zeros = np.full((n, 2), np.nan), np.zeros(n)
    return TrialRecord(
        config=TrialConfig(env=env, estimator=estimator, seed=seed),
        env_name=env,
        alpha=alpha,
        centre_px=CENTRE,
        t_s=t,
        target_px=target,
        distance_px=np.hypot(*(target - CENTRE).T),
        true_target_px=target,
        theta_hat_rad=np.radians(-30 * (1 - np.exp(-t))),
        theta_meas_rad=zeros,
        flow_px=nan2,
        flow_valid=zeros > 0,
        flow_quality=zeros,
        command_px=nan2,
        q_setpoint_mm=np.zeros((n, 4)),
        q_motor_mm=np.zeros((n, 4)),
        true_roll_rad=np.full(n, np.radians(30.0)),
        held=zeros > 0,
        reason=("moving",) * n,
        faults=("",) * n,
        wall_s=0.0,
        stage_s={},
    )


def test_figures_are_written_as_png(tmp_path):
    import matplotlib

    from continuum_servo.experiments.plots import plot_distance, plot_target_path, plot_theta_hat

    backend = matplotlib.get_backend()

    series = [_series(e, a) for e in ("no-bend", "one-bend") for a in (1.0, 0.95)]
    for fn, name in (
        (plot_distance, "d.png"),
        (plot_theta_hat, "t.png"),
        (plot_target_path, "p.png"),
    ):
        out = fn(series, tmp_path / name)
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend() == backend  # the caller's backend is left alone
    assert plot_target_path(series, tmp_path / "x.png", env="two-bend") is None


def test_overlay_video_round_trip(tmp_path):
    import cv2

    from continuum_servo.experiments.video import OverlayVideoWriter, draw_overlay

    frame = np.full((380, 400), 90, np.uint8)
    img = draw_overlay(
        frame,
        centre_px=CENTRE,
        target_px=(300.0, 100.0),
        points_prev=[[50, 50]],
        points_curr=[[52, 50]],
        command_px=(3.0, -2.0),
        theta_hat_rad=0.3,
        t_s=1.0,
    )
    assert img.shape == (380, 400, 3)
    assert tuple(img[100, 290]) != (90, 90, 90)  # marker circle drawn left of the centre
    path = tmp_path / "v.mp4"
    with OverlayVideoWriter(path, 30, (400, 380)) as w:
        for _ in range(5):
            w.write(img)
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 5


def test_overlay_video_bad_name(tmp_path):
    from continuum_servo.cli import _user_message
    from continuum_servo.errors import InputError
    from continuum_servo.experiments.video import OverlayVideoWriter

    with pytest.raises(InputError) as err:
        OverlayVideoWriter(tmp_path / "v.gif", 30, (400, 380))
    assert (err.value.field, err.value.value) == ("video", str(tmp_path / "v.gif"))
    assert _user_message(err.value) == f"--video {tmp_path / 'v.gif'}: {err.value.detail}"
