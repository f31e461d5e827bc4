"""Frame sources behind one interface: iterate to get ``(timestamp_s, gray_frame)``.

- :class:`CameraSource`: a camera device (``cv2.VideoCapture`` index) or a stream URL;
  timestamps from the monotonic clock since the first frame.
- :class:`VideoFileSource`: a video file; timestamps ``k / fps`` from the file's frame rate.
- :class:`ImageFolderSource`: the images of a folder in name order; timestamps ``k / fps``.
- :class:`SimulatorSource`: anything with ``reset(seed) -> frame``, ``step(q) -> frame``
  and ``t_s`` (the simulated catheter); tendon commands come from a callback or
  :meth:`SimulatorSource.send`.

:func:`open_source` picks one from a spec (int, digit string, URL, path or simulator). A
source that cannot be opened raises :class:`~continuum_servo.errors.InputError` naming it.
Every source keeps the last raw frame (BGR where the source gives colour) in
``last_frame`` for a colour marker detector.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.vision.image import as_gray

__all__ = [
    "IMAGE_SUFFIXES",
    "CameraSource",
    "FrameSource",
    "ImageFolderSource",
    "SimulatorLike",
    "SimulatorSource",
    "VideoFileSource",
    "open_source",
]

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"})
"""File name endings an image folder source reads (case-insensitive)."""

Frame = tuple[float, NDArray[np.uint8]]


class FrameSource(ABC):
    """Base of all sources: an iterable of ``(timestamp_s, gray frame)``, closable.

    ``last_frame`` holds the raw frame behind the last yielded one (BGR or gray).
    Sources are context managers; ``close`` releases devices and files.
    """

    name: str = ""

    def __init__(self) -> None:
        self.last_frame: NDArray[np.uint8] | None = None

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """Yield ``(timestamp_s, gray frame of shape (H, W), uint8)`` until the source ends."""

    def _emit(self, t_s: float, raw: NDArray[np.uint8]) -> Frame:
        self.last_frame = raw
        return float(t_s), as_gray(raw, name=f"frame from {self.name}")

    def close(self) -> None:  # noqa: B027 - sources without resources need no override
        """Release what the source holds (nothing by default)."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _CaptureSource(FrameSource):
    """Shared reading loop over a ``cv2.VideoCapture``."""

    def __init__(self, target: int | str, name: str) -> None:
        super().__init__()
        self.name = name
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            self._cap.release()
            raise InputError(f"{name}: cannot open")

    @abstractmethod
    def _timestamp(self, k: int) -> float:
        """Timestamp of the k-th frame read, s."""

    # How long reads may keep failing before the source ends: 0 for files (a failed
    # read is their end); a live camera retries (a dropped USB frame is not the end).
    give_up_s: float = 0.0

    def __iter__(self) -> Iterator[Frame]:
        k = 0
        failing_since: float | None = None
        while True:
            ok, raw = self._cap.read()
            if not ok or raw is None:
                now = time.monotonic()
                failing_since = now if failing_since is None else failing_since
                if now - failing_since >= self.give_up_s:
                    return
                time.sleep(0.01)
                continue
            failing_since = None
            yield self._emit(self._timestamp(k), raw)
            k += 1

    def close(self) -> None:
        self._cap.release()


class CameraSource(_CaptureSource):
    """Live camera: a device index (``0``: the first camera) or a stream URL.

    Parameters
    ----------
    device : int or str
        ``cv2.VideoCapture`` index or URL (``rtsp://...``, ``http://...``).

    Raises
    ------
    InputError
        The device or URL cannot be opened.
    """

    give_up_s = 5.0  # failed reads are retried for this long (the servo holds meanwhile)

    def __init__(self, device: int | str) -> None:
        label = f"camera {device}" if isinstance(device, int) else f"camera stream {device}"
        super().__init__(device, label)
        self._t0: float | None = None

    def _timestamp(self, k: int) -> float:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        return now - self._t0


class VideoFileSource(_CaptureSource):
    """Frames of a video file, timestamps ``k / fps``.

    Parameters
    ----------
    path : str or Path
    fps : float, optional
        Frame rate; defaults to the file's (``CAP_PROP_FPS``), or 30 when it has none.

    Raises
    ------
    InputError
        Missing file or a file OpenCV cannot decode.
    """

    def __init__(self, path: str | Path, fps: float | None = None) -> None:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: video file not found")
        super().__init__(str(p), str(p))
        file_fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if fps is not None else (file_fps if file_fps > 0 else 30.0)
        if not self.fps > 0:
            raise InputError(f"{p}: option 'fps' must be > 0, got {fps}")

    def _timestamp(self, k: int) -> float:
        return k / self.fps


class ImageFolderSource(FrameSource):
    """The images of a folder (suffixes in :data:`IMAGE_SUFFIXES`), sorted by name.

    Parameters
    ----------
    folder : str or Path
    fps : float
        Frame rate the timestamps ``k / fps`` assume (default 30).

    Raises
    ------
    InputError
        Missing folder, no images in it, or (while iterating) an image that cannot be read.
    """

    def __init__(self, folder: str | Path, fps: float = 30.0) -> None:
        super().__init__()
        p = Path(folder)
        self.name = str(p)
        if not p.is_dir():
            raise InputError(f"{p}: image folder not found")
        if not fps > 0:
            raise InputError(f"{p}: option 'fps' must be > 0, got {fps}")
        self.files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise InputError(f"{p}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in folder")
        self.fps = fps

    def __iter__(self) -> Iterator[Frame]:
        for k, f in enumerate(self.files):
            raw = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise InputError(f"{f}: cannot read image")
            if raw.dtype != np.uint8 or (raw.ndim == 3 and raw.shape[2] not in (3, 4)):
                raise InputError(
                    f"{f}: expected an 8-bit gray or colour image, got {raw.dtype} {raw.shape}"
                )
            if raw.ndim == 3 and raw.shape[2] == 4:
                raw = cv2.cvtColor(raw, cv2.COLOR_BGRA2BGR)
            yield self._emit(k / self.fps, raw)


@runtime_checkable
class SimulatorLike(Protocol):
    """What :class:`SimulatorSource` needs from a simulator."""

    t_s: float

    def reset(self, seed: int | None = None) -> NDArray[np.uint8]: ...

    def step(self, q_setpoint_mm: ArrayLike) -> NDArray[np.uint8]: ...


class SimulatorSource(FrameSource):
    """Frames from a simulator, driven by tendon commands.

    The first frame is ``sim.reset(seed)``; each next one is ``sim.step(q)`` with ``q`` the
    command given by ``command(t_s, gray_frame)`` when a callback is set, else the last
    value passed to :meth:`send` (held until the next ``send``), else ``q_initial_mm``.

    Parameters
    ----------
    sim : SimulatorLike
        E.g. ``continuum_servo.sim.SimulatedCatheter``.
    seed : int
        Passed to ``sim.reset``.
    command : callable, optional
        ``command(t_s, gray_frame) -> q_setpoint_mm``, called before every step.
    q_initial_mm : array_like, optional
        Command held before any ``send``; defaults to ``sim.q_motor_mm`` after reset.
    n_frames : int, optional
        Stop after this many frames (default: never).
    """

    def __init__(
        self,
        sim: SimulatorLike,
        *,
        seed: int = 0,
        command: Callable[[float, NDArray[np.uint8]], ArrayLike] | None = None,
        q_initial_mm: ArrayLike | None = None,
        n_frames: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(sim, SimulatorLike):
            raise TypeError(f"sim needs reset(seed), step(q) and t_s, got {type(sim).__name__}")
        if n_frames is not None and n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        self.sim = sim
        self.name = f"simulator {type(sim).__name__}"
        self.seed = seed
        self.command = command
        self.n_frames = n_frames
        self._q_initial = None if q_initial_mm is None else np.asarray(q_initial_mm, dtype=float)
        self._q: NDArray[np.float64] | None = None

    def send(self, q_setpoint_mm: ArrayLike) -> None:
        """Set the tendon command (mm) for the next and later steps."""
        self._q = np.array(q_setpoint_mm, dtype=np.float64)

    def __iter__(self) -> Iterator[Frame]:
        raw = self.sim.reset(seed=self.seed)
        if self._q is None:
            q0 = self._q_initial if self._q_initial is not None else _q_motor(self.sim)
            self._q = np.array(q0, dtype=np.float64)
        t_s, gray = self._emit(self.sim.t_s, raw)
        yield t_s, gray
        k = 1
        while self.n_frames is None or k < self.n_frames:
            if self.command is not None:
                self._q = np.asarray(self.command(t_s, gray), dtype=np.float64)
            raw = self.sim.step(self._q)
            t_s, gray = self._emit(self.sim.t_s, raw)
            yield t_s, gray
            k += 1


def _q_motor(sim: Any) -> NDArray[np.float64]:
    q = getattr(sim, "q_motor_mm", None)
    if q is None:
        raise ValueError("SimulatorSource needs q_initial_mm when the simulator has no q_motor_mm")
    return np.asarray(q, dtype=np.float64)


def open_source(spec: int | str | Path | SimulatorLike, **options: Any) -> FrameSource:
    """Open a frame source from a spec.

    Parameters
    ----------
    spec : int, str, Path or simulator
        An int or a digit string: camera index; a string with ``://``: stream URL; an
        existing folder: image folder; an existing file: video file; an object with
        ``reset``, ``step`` and ``t_s``: simulator.
    **options
        Passed to the source (``fps``, ``seed``, ``command``, ...).

    Raises
    ------
    InputError
        A path that does not exist, or a source that cannot be opened, named.
    """
    if isinstance(spec, SimulatorLike):
        return SimulatorSource(spec, **options)
    if isinstance(spec, bool) or (isinstance(spec, str) and not spec.strip()):
        # An empty string would otherwise open the current folder as an image folder.
        raise InputError(f"source: expected a camera index, URL, path or simulator, got {spec!r}")
    if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().isdigit()):
        return CameraSource(int(spec), **options)
    if isinstance(spec, str) and "://" in spec:
        return CameraSource(spec, **options)
    if isinstance(spec, str | Path):
        p = Path(spec)
        if p.is_dir():
            return ImageFolderSource(p, **options)
        if p.is_file():
            return VideoFileSource(p, **options)
        raise InputError(f"{p}: no such file or folder")
    raise InputError(
        f"source: expected a camera index, URL, path or simulator, got {type(spec).__name__}"
    )
