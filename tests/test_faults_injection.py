"""Fault injection around the simulated catheter: each fault kind does what it says.

Truths used: the simulator is deterministic (same seed and set-points, same frames) and
the fault generators are separate streams, so a faulty run can be compared pixel for
pixel and sample for sample with a clean run of the same seed.
"""

import math

import cv2
import numpy as np
import pytest

from continuum_servo.errors import InputError
from continuum_servo.sim import (
    CAMERA_FAULTS,
    FaultConfig,
    FaultyCatheter,
    SimulatedCatheter,
    faults_from_spec,
    load_environment,
)
from continuum_servo.vision import make_marker_detector

ENV = load_environment("no-bend")
N = ENV.section.n_tendons


def _faulty(spec: str, seed: int = 4, env=ENV) -> FaultyCatheter:
    return FaultyCatheter(SimulatedCatheter(env, seed=seed), faults_from_spec(spec), seed=seed)


def _sweep(n_frames: int) -> np.ndarray:
    """Set-points (n_frames, N) of a slow pull on tendon 0 and 1, within the limits."""
    t = np.arange(n_frames) / 30.0
    q = np.zeros((n_frames, N))
    q[:, 0] = 0.3 * np.sin(1.5 * t)
    q[:, 1] = 0.2 * np.sin(2.1 * t)
    return q


def test_no_faults_deliver_the_simulator_frames_exactly():
    plain = SimulatedCatheter(ENV, seed=4)
    faulty = _faulty("none")
    q = _sweep(20)
    first = faulty.reset_delivery(seed=4)
    assert first is not None and first[0] == 0.0
    np.testing.assert_array_equal(first[1], plain.reset(seed=4))
    for k in range(20):
        got = faulty.step_delivery(q[k])
        assert got is not None
        assert got[0] == pytest.approx((k + 1) / 30.0)
        np.testing.assert_array_equal(got[1], plain.step(q[k]))
        assert faulty.active == ()


def test_drop_rate_and_periods():
    faulty = _faulty("drop=0.3+2-3")
    n = 150
    dropped = []
    for _ in range(n):
        got = faulty.step_delivery(np.zeros(N))
        t = faulty.t_s
        assert (got is None) == ("drop" in faulty.active)
        if 2.0 <= t < 3.0:
            assert got is None
        else:
            dropped.append(got is None)
    # binomial(120, 0.3): mean 36, sd 5
    assert abs(sum(dropped) - 0.3 * len(dropped)) < 4 * math.sqrt(len(dropped) * 0.21)
    assert faulty.counts["drop"] == 30 + sum(dropped)


def test_freeze_repeats_the_last_delivered_frame_with_a_new_timestamp():
    faulty = _faulty("freeze=0.4")
    last = faulty.reset_delivery(seed=4)
    frozen = 0
    for q in _sweep(60):
        got = faulty.step_delivery(q)
        assert got is not None and got[0] > last[0]
        if "freeze" in faulty.active:
            frozen += 1
            np.testing.assert_array_equal(got[1], last[1])
        else:
            assert not np.array_equal(got[1], last[1])  # sensor noise: never repeats
        last = got
    assert frozen > 10


def test_reorder_delivers_an_older_frame_with_its_own_timestamp():
    plain = SimulatedCatheter(ENV, seed=4)
    faulty = _faulty("reorder=3-4,reorder_frames=2")
    clean = {0: plain.reset(seed=4)}
    faulty.reset_delivery(seed=4)
    prev_stamp = 0.0
    q = _sweep(150)
    for k in range(150):
        clean[k + 1] = plain.step(q[k])
        stamp, frame = faulty.step_delivery(q[k])
        if 3.0 <= faulty.t_s < 4.0:
            assert faulty.active == ("reorder",)
            # the frame captured two periods ago, bit for bit, with its older timestamp
            assert stamp == pytest.approx((k - 1) / 30.0)
            np.testing.assert_array_equal(frame, clean[k - 1])
            assert stamp < prev_stamp or 3.0 <= stamp + 2 / 30.0 < 4.0 + 1e-9
        else:
            np.testing.assert_array_equal(frame, clean[k + 1])
        prev_stamp = stamp


def test_timestamp_jitter_is_gaussian_around_the_capture_time():
    faulty = _faulty("jitter_s=0.004")
    errors = []
    for _ in range(400):
        stamp, _ = faulty.step_delivery(np.zeros(N))
        errors.append(stamp - faulty.t_s)
    errors = np.array(errors)
    assert abs(errors.mean()) < 4 * 0.004 / math.sqrt(400)
    assert errors.std() == pytest.approx(0.004, rel=0.15)


@pytest.mark.parametrize("kind", ["blank", "saturate"])
def test_blank_and_saturated_frames(kind):
    faulty = _faulty(f"{kind}=0-1")
    _, frame = faulty.step_delivery(np.zeros(N))
    assert faulty.active == (kind,)
    if kind == "blank":
        assert frame.mean() < 3.0 and 0.5 < frame.std() < 3.0  # dark, sensor noise only
    else:
        assert np.all(frame == 255)


def _clean_and_faulty_frame(spec: str, seed: int = 4):
    plain = SimulatedCatheter(ENV, seed=seed)
    plain.reset(seed=seed)
    faulty = _faulty(spec, seed)
    return plain.step(np.zeros(N)), faulty.step_delivery(np.zeros(N))[1], plain


def test_occlusion_hides_the_marker_and_nothing_else():
    clean, occluded, plain = _clean_and_faulty_frame("occlude=0-1")
    detector = make_marker_detector("aruco")
    seen = detector.detect(clean)
    assert seen is not None
    np.testing.assert_allclose(seen, plain.marker_px(), atol=0.5)
    assert detector.detect(occluded) is None
    changed = occluded != clean
    ys, xs = np.nonzero(changed)
    # every changed pixel lies within the occluder: the marker square with its quiet zone
    # (one module of six on each side), 1.3 times larger, seen from the fixture distance
    side_px = plain.fixture.marker_size_mm * plain.camera.focal_px / ENV.fixture_distance_mm
    half_diagonal_px = 0.5 * math.sqrt(2.0) * side_px * (8.0 / 6.0) * 1.3
    assert np.max(np.hypot(xs - seen[0], ys - seen[1])) < half_diagonal_px + 1.5
    assert changed.mean() < 0.15


def _corners_outside(frame, centre, radius_px):
    corners = cv2.goodFeaturesToTrack(frame, 200, 0.01, 8).reshape(-1, 2)
    return int(np.sum(np.hypot(*(corners - centre).T) > radius_px))


def test_featureless_scene_keeps_the_marker_and_loses_the_features():
    clean, flat, plain = _clean_and_faulty_frame("featureless=0-1")
    detector = make_marker_detector("aruco")
    np.testing.assert_allclose(detector.detect(flat), detector.detect(clean), atol=0.3)
    centre = plain.marker_px()
    before, after = _corners_outside(clean, centre, 60), _corners_outside(flat, centre, 60)
    assert before > 50
    assert after < 0.2 * before
    assert flat.std() > 4.0  # still a lit scene, not a blank frame


def test_motion_blur_smears_the_frame():
    clean, blurred, _ = _clean_and_faulty_frame("blur=0-1,blur_px=15")
    sharp = np.abs(cv2.Laplacian(clean.astype(np.float32), cv2.CV_32F, ksize=3)).mean()
    smeared = np.abs(cv2.Laplacian(blurred.astype(np.float32), cv2.CV_32F, ksize=3)).mean()
    assert smeared < 0.5 * sharp
    assert abs(float(blurred.mean()) - float(clean.mean())) < 1.0  # a smear keeps the light


def test_slack_tendon_stops_following_its_motor():
    faulty = _faulty("slack=0@1")
    q = np.zeros(N)
    distal0, motor0 = [], []
    for k in range(75):
        q[0] = 0.6 * min(1.0, k / 60.0)  # keeps pulling tendon 0 through the onset
        q[1] = 0.3 * min(1.0, k / 60.0)
        faulty.step_delivery(q)
        distal0.append(faulty.sim.q_distal_mm[0])
        motor0.append(faulty.q_motor_mm[0])
    onset = 30  # the step that starts at t = 1 s
    distal0, motor0 = np.array(distal0), np.array(motor0)
    assert np.all(np.diff(distal0[1 : onset - 1]) > 0)  # followed before
    assert np.all(distal0[onset:] == distal0[onset - 1])  # then stays where it was
    assert motor0[-1] > motor0[onset] + 0.1  # while its motor keeps moving
    assert faulty.sim.q_distal_mm[1] > 0.2  # the other tendons still follow
    assert faulty.counts["slack"] == 1


def test_slack_tendon_must_exist():
    with pytest.raises(InputError, match=r"^faults: field 'slack': tendon 7 does not exist"):
        FaultyCatheter(SimulatedCatheter(ENV, seed=0), faults_from_spec("slack=7@1"))


def test_delayed_commands_shift_the_motor_trajectory_exactly():
    plain = _faulty("none")
    late = _faulty("delay_frames=3")
    q = _sweep(40)
    m_plain, m_late = [], []
    for k in range(40):
        plain.step_delivery(q[k])
        late.step_delivery(q[k])
        m_plain.append(plain.q_motor_mm)
        m_late.append(late.q_motor_mm)
        if k >= 3:
            np.testing.assert_array_equal(late.q_applied_mm, q[k - 3])
    np.testing.assert_array_equal(np.array(m_late)[3:], np.array(m_plain)[:-3])
    np.testing.assert_array_equal(np.array(m_late)[:3], 0.0)


def test_same_seed_same_faults_and_kinds_are_independent():
    spec = "drop=0.2,freeze=0.2,blank=0.1,blur=0.1"
    runs = []
    for s in (spec, spec, "blank=0.1"):
        faulty = _faulty(s, seed=9)
        runs.append([(faulty.step_delivery(np.zeros(N)), faulty.active)[1] for _ in range(90)])
    assert runs[0] == runs[1]
    # built without its reset, then reset with the seed: the same deliveries and faults
    late = FaultyCatheter(
        SimulatedCatheter(ENV, seed=9, reset_now=False),
        faults_from_spec(spec),
        seed=9,
        reset_now=False,
    )
    early = _faulty(spec, seed=9)
    for a, b in [(early.reset_delivery(9), late.reset_delivery(9))] + [
        (early.step_delivery(np.zeros(N)), late.step_delivery(np.zeros(N))) for _ in range(60)
    ]:
        assert (a is None) == (b is None)
        if a is not None:
            assert a[0] == b[0] and np.array_equal(a[1], b[1])
        assert early.active == late.active
    # switching drop, freeze and blur on does not move the blank frames
    assert [("blank" in a) for a in runs[0]] == [("blank" in a) for a in runs[2]]
    assert any("drop" in a for a in runs[0]) and any("blank" in a for a in runs[2])


def test_every_camera_fault_kind_is_a_schedule_field():
    cfg = FaultConfig()
    for kind in CAMERA_FAULTS:
        assert not getattr(cfg, kind).enabled
