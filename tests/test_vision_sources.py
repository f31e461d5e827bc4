"""Frame sources: image folders, video files, cameras that fail to open, simulators."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from continuum_servo.errors import InputError
from continuum_servo.vision import (
    CameraSource,
    FeatureTracker,
    ImageFolderSource,
    SimulatorSource,
    VideoFileSource,
    open_source,
)
from test_vision_motion import H, W, photo, warp_crop

STEP = np.array([1.5, -0.75])  # px per frame


def shifted_frames(n: int) -> list[np.ndarray]:
    img = photo("astronaut")
    return [
        warp_crop(img, np.array([[1.0, 0.0, k * STEP[0]], [0.0, 1.0, k * STEP[1]]]))
        for k in range(n)
    ]


def test_image_folder_in_name_order_with_timestamps(tmp_path: Path) -> None:
    frames = shifted_frames(5)
    for k, f in enumerate(frames):
        # mixed gray and colour files; a non-image file is ignored
        if k % 2:
            cv2.imwrite(str(tmp_path / f"frame_{k:03d}.png"), cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
        else:
            cv2.imwrite(str(tmp_path / f"frame_{k:03d}.png"), f)
    (tmp_path / "notes.txt").write_text("not an image")
    with open_source(str(tmp_path), fps=20.0) as src:
        assert isinstance(src, ImageFolderSource)
        got = list(src)
    assert [t for t, _ in got] == [k / 20.0 for k in range(5)]
    for (_, g), f in zip(got, frames, strict=True):
        assert g.dtype == np.uint8 and np.array_equal(g, f)  # PNG is lossless
    tracker = FeatureTracker()
    flows = [tracker.update(g) for _, g in got][1:]
    assert all(m.valid and np.linalg.norm(m.flow - STEP) < 0.1 for m in flows)


def test_video_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    frames = shifted_frames(8)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    src = open_source(path)
    assert isinstance(src, VideoFileSource) and src.fps == pytest.approx(30.0)
    got = list(src)
    src.close()
    assert len(got) == len(frames)
    assert [t for t, _ in got] == pytest.approx([k / 30.0 for k in range(8)])
    assert all(g.shape == (H, W) and g.dtype == np.uint8 for _, g in got)
    assert src.last_frame is not None and src.last_frame.shape == (H, W, 3)
    # JPEG is lossy: the frames are close to the originals and the motion survives it
    assert np.mean(np.abs(got[3][1].astype(float) - frames[3])) < 4.0
    tracker = FeatureTracker()
    flows = [tracker.update(g) for _, g in got][1:]
    assert all(m.valid and np.linalg.norm(m.flow - STEP) < 0.15 for m in flows)


def test_missing_or_unopenable_sources_raise_input_error_naming_them(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "clip.avi"
    with pytest.raises(InputError, match="nope"):
        open_source(str(missing))
    with pytest.raises(InputError, match=re.escape("clip.avi")):
        VideoFileSource(missing)
    with pytest.raises(InputError, match="nope"):
        ImageFolderSource(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"empty.*no images"):
        open_source(empty)
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(b"this is not a video")
    with pytest.raises(InputError, match=re.escape("garbage.avi")):
        open_source(garbage)
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    (bad_dir / "broken.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=re.escape("broken.png")):
        list(open_source(bad_dir))
    with pytest.raises(InputError, match="camera 97"):
        open_source(97)
    with pytest.raises(InputError, match="camera 98"):
        open_source("98")
    with pytest.raises(InputError, match=re.escape("rtsp://127.0.0.1:1/none")):
        CameraSource("rtsp://127.0.0.1:1/none")
    with pytest.raises(InputError, match="source"):
        open_source(3.5)  # type: ignore[arg-type]


class ShiftingScene:
    """A stand-in plant: the view of a photo shifts by the commanded q[:2] px."""

    def __init__(self) -> None:
        self.img = photo("camera")
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(4)
        self.commands: list[np.ndarray] = []
        self.seeds: list[int | None] = []

    def _render(self) -> np.ndarray:
        q = self.q_motor_mm
        return warp_crop(self.img, np.array([[1.0, 0.0, q[0]], [0.0, 1.0, q[1]]]))

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.seeds.append(seed)
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(4)
        return cv2.cvtColor(self._render(), cv2.COLOR_GRAY2BGR)

    def step(self, q_setpoint_mm) -> np.ndarray:
        self.commands.append(np.array(q_setpoint_mm))
        self.q_motor_mm = np.asarray(q_setpoint_mm, dtype=float)
        self.t_s += 1.0 / 30.0
        return cv2.cvtColor(self._render(), cv2.COLOR_GRAY2BGR)


def test_simulator_source_with_send_and_hold() -> None:
    sim = ShiftingScene()
    src = open_source(sim, seed=5, n_frames=4)
    assert isinstance(src, SimulatorSource)
    tracker = FeatureTracker()
    flows = []
    for k, (t_s, gray) in enumerate(src):
        assert t_s == pytest.approx(k / 30.0) and gray.shape == (H, W)
        assert src.last_frame is not None and src.last_frame.shape == (H, W, 3)
        flows.append(tracker.update(gray))
        if k == 0:
            src.send([2.0, 1.0, 0.0, 0.0])  # held for the later steps
    assert sim.seeds == [5]
    assert [c.tolist() for c in sim.commands] == [[2.0, 1.0, 0.0, 0.0]] * 3
    assert np.linalg.norm(flows[1].flow - (2.0, 1.0)) < 0.1
    assert np.linalg.norm(flows[2].flow) < 0.1  # command held: no motion


def test_simulator_source_with_callback() -> None:
    sim = ShiftingScene()
    seen: list[float] = []

    def command(t_s: float, gray: np.ndarray) -> np.ndarray:
        seen.append(t_s)
        return np.array([3.0 * len(seen), 0.0, 0.0, 0.0])

    got = list(SimulatorSource(sim, command=command, n_frames=3))
    assert len(got) == 3 and seen == pytest.approx([0.0, 1 / 30.0])
    assert [c[0] for c in sim.commands] == [3.0, 6.0]
    with pytest.raises(TypeError):
        SimulatorSource(object())  # type: ignore[arg-type]
