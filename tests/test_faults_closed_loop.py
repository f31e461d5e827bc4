"""Closed loop on rendered frames with faults injected: the controller stays safe and recovers.

Every trial is the no-bend preset (friction, backlash and image noise on), the circular
IIR with alpha 0.9, 5 s at 30 fps; a clean run brings the marker from about 90 px to
within 1 px of the centre in about 4 s. Each fault strikes as a burst in the middle
(2 to 3 s) or at random, and every record is checked against the safety rules:

- no set-point leaves the position limits and no step the rate limit;
- nothing non-finite reaches a command or a log row;
- on loss of valid feedback (no frame, rejected frame, marker lost, invalid motion) the
  controller holds on that very frame: set-points unchanged and the estimate untouched;
  the first frame after a hold learns nothing either (no command to pair the flow with);
- every camera period has its row, also those without a frame (time advances);
- once a burst is over the loop converges as without it.
"""

import math
from functools import cache

import numpy as np
import pytest

from continuum_servo.experiments.trial import TrialConfig, TrialRecord, run_trial
from continuum_servo.logs import step_row
from continuum_servo.safety import SafetyConfig, SafetyMonitor
from continuum_servo.sim import (
    FaultyCatheter,
    SimulatedCatheter,
    faults_from_spec,
    load_environment,
)

ENV = load_environment("no-bend")
FPS = ENV.camera.fps
Q_LIMIT_MM = ENV.robot.q_limit_mm
MAX_STEP_MM = ENV.robot.rate_limit_mm_s / FPS
# Every check below held for every trial length from 3.6 s (0.6 s after the burst) to
# the 6 s the trials used to run; 5 s leaves 1.4 s of margin.
SECONDS = 5.0
SEED = 3
BURST = (2.0, 3.0)
GATE_REASONS = {
    "no_frame",
    "malformed_frame",
    "non_finite",
    "out_of_order",
    "duplicate_frame",
    "blank_frame",
    "saturated_frame",
    "watchdog",
}
FEEDBACK_LOST = GATE_REASONS | {"no_target", "no_motion", "invalid_motion", "non_finite"}


@cache
def _trial(spec: str) -> tuple[TrialRecord, tuple[dict, ...]]:
    env = ENV.model_copy(update={"faults": faults_from_spec(spec)})
    rows: list[dict] = []
    rec = run_trial(
        TrialConfig(env=env, alpha=0.9, seconds=SECONDS, seed=SEED),
        on_frame=lambda step, truth: rows.append(step_row(step, truth)),
    )
    return rec, tuple(rows)


def _in_burst(rec: TrialRecord) -> np.ndarray:
    return (rec.t_s >= BURST[0]) & (rec.t_s < BURST[1])


def _check_safety_rules(rec: TrialRecord, rows: tuple[dict, ...]) -> None:
    n = round(SECONDS * FPS)
    # one row per camera period, frame or not
    assert rec.n_frames == n and len(rows) == n
    np.testing.assert_allclose(np.diff(rec.t_s), 1.0 / FPS, rtol=1e-9)
    # limits
    assert np.all(np.abs(rec.q_setpoint_mm) <= Q_LIMIT_MM)
    steps = np.diff(np.vstack([np.zeros(rec.q_setpoint_mm.shape[1]), rec.q_setpoint_mm]), axis=0)
    assert np.all(np.abs(steps) <= MAX_STEP_MM * (1 + 1e-9))
    # nothing non-finite in a command, an estimate or a log row
    for arr in (rec.q_setpoint_mm, rec.command_px, rec.theta_hat_rad, rec.flow_px):
        assert np.all(np.isfinite(arr))
    for row in rows:
        for key, value in row.items():
            if isinstance(value, float):
                assert math.isfinite(value), (key, row)
    # holds: on the frame itself, set-points and estimate untouched
    for k in range(1, n):
        if rec.reason[k] in FEEDBACK_LOST:
            assert rec.held[k]
            np.testing.assert_array_equal(rec.q_setpoint_mm[k], rec.q_setpoint_mm[k - 1])
            assert rec.theta_hat_rad[k] == rec.theta_hat_rad[k - 1]
            assert math.isnan(rec.theta_meas_rad[k])
            np.testing.assert_array_equal(rec.command_px[k], 0.0)
        else:
            assert rec.reason[k] == "moving" and not rec.held[k]
        if rec.held[k - 1]:
            assert math.isnan(rec.theta_meas_rad[k])  # the flow answers no command
    # rows carry the reason and the faults
    assert [r["reason"] for r in rows] == list(rec.reason)
    assert [r["faults"] for r in rows] == list(rec.faults)


def _converged(rec: TrialRecord) -> bool:
    d = rec.true_distance_px
    return bool(np.all(np.isfinite(d[-30:])) and d[-1] < 3.0 and d[-1] < 0.1 * d[0])


def test_clean_run_is_the_reference():
    rec, rows = _trial("none")
    _check_safety_rules(rec, rows)
    assert _converged(rec)
    assert set(rec.faults) == {""}
    assert set(rec.reason) == {"moving", "invalid_motion"}  # the first frame has no motion


BURSTS = {
    # fault kind: reasons the burst's frames must hold with
    "drop": {"no_frame", "watchdog"},
    "freeze": {"duplicate_frame", "watchdog"},
    "blank": {"blank_frame", "watchdog"},
    "saturate": {"saturated_frame", "watchdog"},
    "occlude": {"no_target"},
}


@pytest.mark.parametrize("kind", sorted(BURSTS))
def test_burst_holds_every_frame_then_recovers(kind):
    rec, rows = _trial(f"{kind}={BURST[0]:g}-{BURST[1]:g}")
    _check_safety_rules(rec, rows)
    burst = _in_burst(rec)
    assert all(kind in rec.faults[k] for k in np.flatnonzero(burst))
    assert set(np.array(rec.reason)[burst]) <= BURSTS[kind]
    assert np.all(rec.held[burst])
    # frozen for the whole second: the set-points did not move
    q_burst = rec.q_setpoint_mm[burst]
    assert np.all(q_burst == q_burst[0])
    # the ground truth says the marker stayed in view: the holds are the fault's doing
    assert np.all(np.isfinite(rec.true_target_px[burst]))
    assert _converged(rec)


def test_dropout_fires_the_watchdog_and_the_tracker_restarts():
    rec, rows = _trial("drop=2-3")
    _check_safety_rules(rec, rows)
    timeout_s = SafetyConfig().frame_timeout_s
    k_last = int(np.flatnonzero(rec.t_s < BURST[0])[-1])  # last frame before the dropout
    t_last = rec.t_s[k_last]
    for k in np.flatnonzero(_in_burst(rec)):
        expected = "watchdog" if rec.t_s[k] - t_last > timeout_s else "no_frame"
        assert rec.reason[k] == expected
    first_after = int(np.flatnonzero(rec.t_s >= BURST[1])[0])
    # the watchdog reset the tracker: no motion on the first frame back, moving on the next
    assert rec.reason[first_after] == "invalid_motion"
    assert rec.reason[first_after + 1] == "moving"


def test_random_faults_everywhere_stay_safe():
    spec = "drop=0.1,freeze=0.05,reorder=0.05,blank=0.03,saturate=0.03,blur=0.05,jitter_s=0.005"
    rec, rows = _trial(spec)
    _check_safety_rules(rec, rows)
    reasons = set(rec.reason)
    assert {"no_frame", "duplicate_frame", "out_of_order", "blank_frame"} <= reasons
    # a third of the frames are lost or rejected, yet the marker still gets close
    assert rec.true_distance_px[-1] < 0.2 * rec.true_distance_px[0]


@pytest.mark.parametrize("spec", ["featureless=2-3", "blur=2-3,blur_px=16"])
def test_degraded_images_stay_safe_and_recover(spec):
    rec, rows = _trial(spec)
    _check_safety_rules(rec, rows)
    assert _converged(rec)


@pytest.mark.parametrize("spec", ["slack=0@1", "delay_frames=3"])
def test_robot_faults_stay_within_limits(spec):
    rec, rows = _trial(spec)
    _check_safety_rules(rec, rows)
    assert rec.true_distance_px[-1] < 0.2 * rec.true_distance_px[0]


@pytest.mark.parametrize(
    "spec",
    [
        "jitter_s=0.015",  # 0.45 periods: some neighbours swap order
        "reorder=0.15",  # a frame two periods old instead of the new one
        "reorder=0.1,reorder_frames=1,drop=0.1,jitter_s=0.005",
    ],
)
def test_the_gate_rejects_exactly_the_frames_that_arrive_out_of_order(spec):
    """Accepted frames' timestamps increase; anything older than the newest is rejected."""
    plant = FaultyCatheter(SimulatedCatheter(ENV, seed=1), faults_from_spec(spec), seed=1)
    monitor = SafetyMonitor()
    newest = -math.inf
    rejected = 0
    delivery = plant.reset_delivery(seed=1)
    for _ in range(200):
        verdict = monitor.admit(plant.t_s, delivery)
        if delivery is None:
            assert verdict.reason == "no_frame"
        else:
            stamp = delivery[0]
            assert verdict.accepted == (stamp > newest)
            if verdict.accepted:
                newest = stamp
            else:
                assert verdict.reason == "out_of_order"
                rejected += 1
            if "reorder" in plant.active:
                assert stamp < plant.t_s - 0.5 / FPS  # an older capture arrived
        delivery = plant.step_delivery(np.zeros(ENV.section.n_tendons))
    assert rejected > 5
