"""The controller-side frame gate and watchdog (continuum_servo.safety), on real frames.

Frames are a photograph (skimage's camera) with seeded sensor noise, as a real camera
delivers: two captures of the same scene are never bit-for-bit equal.
"""

import math

import numpy as np
import pytest
from skimage import data

from continuum_servo.safety import FrameGate, SafetyConfig, SafetyMonitor, Watchdog

RNG = np.random.default_rng(12)
SCENE = data.camera()[100:480:1, 50:450].astype(np.float64)  # (380, 400)


def capture(rng=RNG) -> np.ndarray:
    """The scene with 3 grey levels of sensor noise, uint8 (380, 400)."""
    return np.clip(np.rint(SCENE + rng.normal(0.0, 3.0, SCENE.shape)), 0, 255).astype(np.uint8)


def test_accepts_a_live_stream():
    gate = FrameGate()
    for k in range(10):
        assert gate.check(capture(), k / 30.0) is None
    colour = np.repeat(capture()[..., None], 3, axis=2)
    assert FrameGate().check(colour, 0.0) is None


def test_duplicates_are_rejected_bit_for_bit():
    gate = FrameGate(SafetyConfig(duplicate_window=4))
    frames = [capture() for _ in range(6)]
    for k, f in enumerate(frames[:4]):
        assert gate.check(f, k) is None
    assert gate.check(frames[3].copy(), 10.0) == "duplicate_frame"  # frozen camera
    assert gate.check(frames[0].copy(), 11.0) == "duplicate_frame"  # an older buffer again
    nudged = frames[3].copy()
    nudged[200, 200] ^= 1  # one bit differs: a new capture
    assert gate.check(nudged, 12.0) is None
    # only the last 4 accepted frames are remembered: frames[0] has left the window
    assert gate.check(frames[0].copy(), 13.0) is None
    # the copies live on in the buffers the window reuses: both are still known
    assert gate.check(nudged.copy(), 14.0) == "duplicate_frame"
    assert gate.check(frames[0].copy(), 15.0) == "duplicate_frame"


def test_timestamps_must_increase():
    gate = FrameGate()
    assert gate.check(capture(), 1.0) is None
    assert gate.check(capture(), 1.0) == "out_of_order"
    assert gate.check(capture(), 0.9) == "out_of_order"
    assert gate.check(capture(), 1.01) is None
    # a rejected frame does not move the reference time
    assert gate.check(capture(), 1.005) == "out_of_order"


@pytest.mark.parametrize("stamp", [math.nan, math.inf, -math.inf, "soon", None])
def test_non_finite_timestamps(stamp):
    assert FrameGate().check(capture(), stamp) == "non_finite"


def test_blank_and_saturated_frames():
    gate = FrameGate()
    dark = np.clip(np.rint(RNG.normal(0.0, 3.0, SCENE.shape)), 0, 255).astype(np.uint8)
    assert gate.check(dark, 0.0) == "blank_frame"
    grey = np.full(SCENE.shape, 128, np.uint8)
    assert gate.check(grey, 0.1) == "blank_frame"  # uniform: no content either
    assert gate.check(np.full(SCENE.shape, 255, np.uint8), 0.2) == "saturated_frame"
    glare = capture()
    glare[: glare.shape[0] * 6 // 10] = 255  # 60 % of the frame blown out
    assert gate.check(glare, 0.3) == "saturated_frame"
    small_glare = capture()
    small_glare[:40] = 255  # a highlight, not saturation
    assert gate.check(small_glare, 0.4) is None


def test_malformed_and_non_finite_frames():
    gate = FrameGate()
    assert gate.check(capture(), 0.0) is None
    nan_frame = capture().astype(np.float32)
    nan_frame[5, 5] = np.nan
    assert gate.check(nan_frame, 0.1) == "non_finite"
    inf_frame = capture().astype(np.float64)
    inf_frame[0, 0] = np.inf
    assert gate.check(inf_frame, 0.2) == "non_finite"
    assert gate.check(capture().astype(np.float32), 0.3) == "malformed_frame"
    assert gate.check(capture()[:200], 0.4) == "malformed_frame"  # size changed
    assert gate.check(capture()[..., None], 0.5) == "malformed_frame"
    assert gate.check(np.zeros((4, 4), np.uint8), 0.6) == "malformed_frame"
    assert gate.check([[1, 2], [3, 4]], 0.7) == "malformed_frame"
    assert gate.check(None, 0.8) == "malformed_frame"
    assert gate.check(capture(), 0.9) is None  # and the stream goes on


def test_watchdog():
    dog = Watchdog(0.25)
    assert not dog.expired(100.0)  # never fed: nothing to time out yet
    dog.feed(1.0)
    assert not dog.expired(1.25)
    assert dog.expired(1.2501)
    dog.feed(1.3)
    assert not dog.expired(1.5)
    with pytest.raises(ValueError):
        Watchdog(0.0)
    with pytest.raises(ValueError):
        Watchdog(math.nan)


def test_monitor_holds_then_fires_the_watchdog_then_resumes():
    dt = 1.0 / 30.0
    monitor = SafetyMonitor(SafetyConfig(frame_timeout_s=0.1))  # 3 periods
    verdicts = []
    frozen = capture()
    for k in range(12):
        now = k * dt
        if k in (0, 1):
            delivery = (now, frozen if k == 1 else capture())
        elif 2 <= k < 8:
            delivery = None if k % 2 else (now, frozen)  # gaps and a frozen camera
        else:
            delivery = (now, capture())
        verdicts.append(monitor.admit(now, delivery))
    reasons = [v.reason for v in verdicts]
    assert [v.accepted for v in verdicts] == [True, True] + [False] * 6 + [True] * 4
    # last accepted at k = 1 (t = 1/30): the watchdog fires once 0.1 s have passed
    assert reasons[2:8] == [
        "duplicate_frame",
        "no_frame",
        "duplicate_frame",
        "watchdog",
        "watchdog",
        "watchdog",
    ]
    assert [v.resumed for v in verdicts[8:]] == [True, False, False, False]
    assert monitor.counts == {"duplicate_frame": 2, "no_frame": 1, "watchdog": 3}


def test_a_long_gap_between_two_calls_counts_as_resumed():
    monitor = SafetyMonitor(SafetyConfig(frame_timeout_s=0.2))
    assert not monitor.admit(0.0, (0.0, capture())).resumed
    assert not monitor.admit(0.1, (0.1, capture())).resumed
    # the loop was blocked for 0.5 s in a read: no call saw the watchdog expire
    assert monitor.admit(0.6, (0.6, capture())).resumed
    assert not monitor.admit(0.633, (0.633, capture())).resumed
