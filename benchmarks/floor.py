"""The OpenCV floor of a frame: the cv2 calls a trial makes, replayed on its own inputs.

:func:`capture_cv2_calls` wraps, for the duration of a ``with`` block, the three OpenCV
calls that a simulated frame cannot do without (the renderer's ``cv2.warpPerspective``,
the tracker's ``cv2.calcOpticalFlowPyrLK`` and the marker detector's
``ArucoDetector.detectMarkers`` on the window it searches), and keeps a copy of every
call's arguments. :func:`replay_floor_s` then makes exactly those calls again, with the
same arguments, and returns the best of ``repeats`` total times: the cost of the frame's
OpenCV work alone, measured on the same machine in the same run as the frame itself.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

__all__ = ["CallLog", "capture_cv2_calls", "replay_floor_s"]


_LARGE_BYTES = 1 << 20  # the texture: read-only, kept by reference


def _copy(value: Any, store: dict[tuple, np.ndarray]) -> Any:
    """A private copy of an array argument (one copy per distinct content)."""
    if not isinstance(value, np.ndarray) or value.nbytes >= _LARGE_BYTES:
        return value
    key = (value.shape, value.dtype.str, zlib.crc32(np.ascontiguousarray(value)))
    return store.setdefault(key, value.copy())


@dataclass
class CallLog:
    """The recorded calls: ``(function, args, kwargs)`` per call, by name."""

    calls: dict[str, list[tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]]] = field(
        default_factory=dict
    )
    _arrays: dict[tuple, np.ndarray] = field(default_factory=dict)

    def add(self, name: str, fn: Callable[..., Any], args: tuple, kwargs: dict) -> None:
        """Record one call (array arguments copied; ``dst`` becomes a private buffer)."""
        dst = kwargs.get("dst")
        kwargs = {k: _copy(v, self._arrays) for k, v in kwargs.items() if k != "dst"}
        if isinstance(dst, np.ndarray):
            kwargs["dst"] = self._arrays.setdefault(("dst", dst.shape), np.empty_like(dst))
        args = tuple(_copy(a, self._arrays) for a in args)
        self.calls.setdefault(name, []).append((fn, args, kwargs))

    def count(self, name: str) -> int:
        """Number of recorded calls of ``name``."""
        return len(self.calls.get(name, []))


class _DetectorProxy:
    """Stands for a ``cv2.aruco.ArucoDetector`` and records its ``detectMarkers`` calls."""

    def __init__(self, real: Any, log: CallLog) -> None:
        self._real = real
        self._log = log

    def detectMarkers(self, image: np.ndarray, *args: Any, **kwargs: Any) -> Any:
        self._log.add("detectMarkers", self._real.detectMarkers, (image, *args), kwargs)
        return self._real.detectMarkers(image, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)


@contextmanager
def capture_cv2_calls() -> Iterator[CallLog]:
    """Record the floor's cv2 calls made inside the block (module attributes restored after)."""
    log = CallLog()
    warp, lk, detector_cls = cv2.warpPerspective, cv2.calcOpticalFlowPyrLK, cv2.aruco.ArucoDetector

    def warp_logged(*args: Any, **kwargs: Any) -> Any:
        log.add("warpPerspective", warp, args, kwargs)
        return warp(*args, **kwargs)

    def lk_logged(*args: Any, **kwargs: Any) -> Any:
        log.add("calcOpticalFlowPyrLK", lk, args, kwargs)
        return lk(*args, **kwargs)

    cv2.warpPerspective = warp_logged
    cv2.calcOpticalFlowPyrLK = lk_logged
    cv2.aruco.ArucoDetector = lambda *a, **k: _DetectorProxy(detector_cls(*a, **k), log)
    try:
        yield log
    finally:
        cv2.warpPerspective, cv2.calcOpticalFlowPyrLK = warp, lk
        cv2.aruco.ArucoDetector = detector_cls


def replay_floor_s(
    log: CallLog, repeats: int = 5, clock: Callable[[], float] = time.perf_counter
) -> dict[str, float]:
    """Best-of-``repeats`` time of replaying every recorded call, per call name, s.

    ``clock`` is wall time by default; ``time.process_time`` gives CPU time, which the
    other processes of a shared machine do not inflate as much.
    """
    best: dict[str, float] = {}
    for name, calls in log.calls.items():
        times = []
        for _ in range(repeats):
            start = clock()
            for fn, args, kwargs in calls:
                fn(*args, **kwargs)
            times.append(clock() - start)
        best[name] = min(times)
    return best
