"""The camera stream's JPEG compression (``[camera] jpeg_quality``)."""

import cv2
import numpy as np
import pytest

from continuum_servo.sim import PRESETS, SimulatedCatheter
from continuum_servo.vision import make_marker_detector


def _frames(quality: int | None, n: int = 3) -> list[np.ndarray]:
    env = PRESETS["one-bend"]
    env = env.model_copy(update={"camera": env.camera.model_copy(update={"jpeg_quality": quality})})
    sim = SimulatedCatheter(env, seed=4)
    frames = [sim.reset(seed=4)]
    q = np.array([0.3, 0.0, -0.3, 0.0])
    frames += [sim.step(q) for _ in range(n - 1)]
    return frames


@pytest.mark.parametrize("quality", [20, 75])
def test_jpeg_frames_are_the_raw_frames_through_a_jpeg_round_trip(quality):
    for raw, jpeg in zip(_frames(None), _frames(quality), strict=True):
        _, code = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert np.array_equal(jpeg, cv2.imdecode(code, cv2.IMREAD_UNCHANGED))
        assert jpeg.shape == raw.shape and jpeg.dtype == np.uint8


def test_lower_quality_loses_more_and_the_marker_survives():
    raw = _frames(None, 1)[0].astype(np.float64)
    err = {q: np.sqrt(np.mean((_frames(q, 1)[0] - raw) ** 2)) for q in (95, 60, 20)}
    assert 0.0 < err[95] < err[60] < err[20]
    detector = make_marker_detector("aruco")
    found = [detector.detect(f) for f in (_frames(None, 1)[0], _frames(20, 1)[0])]
    assert found[0] is not None and found[1] is not None
    assert np.hypot(*(found[0] - found[1])) < 1.0
