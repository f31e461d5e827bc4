"""Frame getters for the rig's loop: FRAME messages from the robot, or a frame source.

A getter is ``next_frame(timeout_s) -> (t_s, frame) or None``: it waits at most
``timeout_s`` for the next frame; raising StopIteration ends the run.
"""

from __future__ import annotations

import queue
import threading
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
    detector needs for a coloured dot. A reader thread takes the frames from the source
    (at most two ahead, so a file source is still read in order, frame by frame), and
    the getter waits at most ``timeout_s`` for the next one: a source that stalls (a
    camera that stops delivering) returns None, and the loop holds, instead of blocking
    the loop and its heartbeats. The end of the source ends the run (StopIteration); an
    error while reading is raised in the caller.
    """
    ready: queue.Queue[Frame | BaseException | None] = queue.Queue(maxsize=2)

    def read() -> None:
        try:
            for t_s, gray in frames:
                image = raw()  # right after the frame, in this thread: the same frame
                ready.put((t_s, gray if image is None else image))
        except Exception as exc:  # handed to the caller, who reports it
            ready.put(exc)
        ready.put(None)

    threading.Thread(target=read, name="frame-source", daemon=True).start()
    ended = False

    def get(timeout_s: float) -> Frame | None:
        nonlocal ended
        if ended:
            raise StopIteration
        try:
            item = ready.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None
        if item is None:
            ended = True
            raise StopIteration
        if isinstance(item, BaseException):
            ended = True
            raise item
        return item

    return get
