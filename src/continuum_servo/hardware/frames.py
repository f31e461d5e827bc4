"""Frame getters for the rig's loop: FRAME messages from the robot, or a frame source.

A getter is ``next_frame(timeout_s) -> (t_s, frame) or None``: it waits at most
``timeout_s`` for the next frame; raising StopIteration ends the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
from numpy.typing import NDArray

from continuum_servo.hardware.link import RobotLink

__all__ = ["Frame", "FrameGetter", "link_frames", "source_frames"]

Frame = tuple[float, NDArray[np.uint8]]
FrameGetter = Callable[[float], Frame | None]


def link_frames(link: RobotLink) -> FrameGetter:
    """A frame getter reading FRAME messages from ``link`` (the ``--camera robot`` case).

    The getter waits at most ``timeout_s`` for the next complete frame; frames that
    arrived together are served in order, the time is the robot's capture time minus
    the first frame's.
    """
    queue: list[tuple[NDArray[np.uint8], float]] = []
    t0: list[float] = []

    def get(timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + timeout_s
        while not queue:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            queue.extend(link.poll(min(left, 0.01)))
            link.keepalive()
        image, capture_t_s = queue.pop(0)
        if not t0:
            t0.append(capture_t_s)
        return capture_t_s - t0[0], image

    return get


def source_frames(
    frames: Iterator[Frame], raw: Callable[[], NDArray[np.uint8] | None]
) -> FrameGetter:
    """A frame getter over a :class:`~continuum_servo.vision.sources.FrameSource` iterator.

    ``raw()`` returns the source's raw (BGR or gray) last frame, which the marker
    detector needs for a coloured dot. The end of a file source ends the run.
    """

    def get(timeout_s: float) -> Frame | None:
        t_s, gray = next(frames)
        image = raw()
        return t_s, gray if image is None else image

    return get
