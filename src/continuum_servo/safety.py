"""Controller-side safety: a frame gate and a watchdog in front of the visual servo.

Every camera period the loop hands :meth:`SafetyMonitor.admit` what arrived (a
``(timestamp_s, frame)`` pair, or None) and the current time. A frame reaches the tracker,
the marker detector and the controller only if the :class:`FrameGate` accepts it:

===================  ===============================================================
reason               rejected when
===================  ===============================================================
``no_frame``         nothing arrived in the period
``malformed_frame``  not a uint8 ``(H, W)`` or ``(H, W, 3)`` array of the first frame's shape
``non_finite``       a float frame with NaN or inf, or a NaN or infinite timestamp
``out_of_order``     timestamp not later than the last accepted frame's
``saturated_frame``  at least ``max_saturated_fraction`` of the pixels at 255 (glare)
``blank_frame``      intensity standard deviation below ``min_contrast``: no image content
                     (dark: LED off, lens covered; or uniform)
``duplicate_frame``  bit-for-bit equal to one of the last ``duplicate_window`` accepted
                     frames (a real sensor never repeats its noise: a frozen camera)
===================  ===============================================================

The checks run in this order and the first that fails names the reason.

On a rejected frame the loop holds (:func:`hold_without_frame`): the set-points stay, the
controller forgets its last command so that no later flow is paired with it, and the
estimator learns nothing. The :class:`Watchdog` adds the time
rule: when no frame was accepted for ``frame_timeout_s`` the hold reason becomes
``watchdog``, and the first frame accepted after it is flagged ``resumed``: the loop
resets its tracker too, since the previous frame is too old to measure motion against.

The measurement itself (marker lost, invalid or non-finite motion) is checked by the
controller, which holds with its own reasons (:data:`~continuum_servo.control.HoldReason`).
This module knows nothing of the simulator (docs/faults.md).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections import Counter, deque
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from continuum_servo.config import FrozenModel
from continuum_servo.control import ControlOutput, ServoController
from continuum_servo.vision.image import CONTRAST_ROW_STRIDE

__all__ = [
    "Admission",
    "FrameGate",
    "GateReason",
    "SafetyConfig",
    "SafetyMonitor",
    "Watchdog",
    "hold_without_frame",
]

GateReason = Literal[
    "no_frame",
    "malformed_frame",
    "non_finite",
    "out_of_order",
    "duplicate_frame",
    "blank_frame",
    "saturated_frame",
    "watchdog",
]

# The duplicate check's digest reads every 32nd row (12 of a 400 x 380 frame's): about
# 2.5 us of crc32 against 7 us for every 8th row and 41 us for the whole frame. It only
# picks the candidates (a new frame's sensor noise changes every row); the full
# comparison decides, so a coarser digest changes no verdict.
_DIGEST_ROW_STRIDE = 32


class SafetyConfig(FrozenModel):
    """Thresholds of the frame gate and the watchdog.

    Parameters
    ----------
    frame_timeout_s : float
        Watchdog timeout: hold as ``watchdog`` when no frame was accepted for this long
        (default 0.25 s, 7.5 periods at 30 fps).
    min_contrast : float
        Frames whose intensity standard deviation is below this (grey levels) are blank
        (default 4, as the tracker's ``min_contrast``; a dark frame with the endoscope's
        3-level noise clipped at 0 has about 1.8, a rendered view about 35).
    max_saturated_fraction : float
        Frames with at least this fraction of pixels at 255 are saturated (glare;
        default 0.5).
    duplicate_window : int
        How many recently accepted frames a new one is compared with, bit for bit.
    """

    frame_timeout_s: float = Field(0.25, gt=0.0, le=60.0, allow_inf_nan=False)
    min_contrast: float = Field(4.0, ge=0.0, le=128.0)
    max_saturated_fraction: float = Field(0.5, gt=0.0, le=1.0)
    duplicate_window: int = Field(8, ge=1, le=1000)


class FrameGate:
    """Accepts or rejects each delivered frame (the table of the module docstring).

    Parameters
    ----------
    config : SafetyConfig, optional
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = SafetyConfig() if config is None else config
        self.reset()

    def reset(self) -> None:
        """Forget the accepted frames (shape, timestamps, contents)."""
        self._shape: tuple[int, ...] | None = None
        self._last_timestamp_s = -math.inf
        # the last accepted grey frame's intensity std on every CONTRAST_ROW_STRIDE-th row
        self.contrast: float | None = None
        # the gate's copy of the last accepted frame (see :attr:`kept_frame`)
        self._kept: NDArray[np.uint8] | None = None
        self._recent: deque[tuple[int, NDArray[np.uint8]]] = deque(
            maxlen=self.config.duplicate_window
        )

    def check(self, frame: object, timestamp_s: float) -> GateReason | None:
        """Check one delivered frame; remember it if accepted.

        Parameters
        ----------
        frame : ndarray, shape (H, W) or (H, W, 3)
            The frame as delivered (anything else is rejected, not raised on).
        timestamp_s : float
            Its capture time, s.

        Returns
        -------
        str or None
            None if accepted, else the reason (module docstring).
        """
        if not isinstance(frame, np.ndarray) or not (
            frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)
        ):
            return "malformed_frame"
        if frame.dtype != np.uint8:
            if np.issubdtype(frame.dtype, np.floating) and not np.all(np.isfinite(frame)):
                return "non_finite"
            return "malformed_frame"
        if min(frame.shape[:2]) < 8 or (self._shape is not None and frame.shape != self._shape):
            return "malformed_frame"
        try:
            t = float(timestamp_s)
        except (TypeError, ValueError):
            return "non_finite"
        if not math.isfinite(t):
            return "non_finite"
        if t <= self._last_timestamp_s:
            return "out_of_order"
        exposure, contrast = _exposure_reason(frame, self.config)
        if exposure is not None:
            return exposure
        # a grey frame's contrast is the tracker's too (the same rows); a colour frame's
        # rows were converted here, so the tracker takes its own
        accepted_contrast = contrast if frame.ndim == 2 else None
        frame = np.ascontiguousarray(frame)
        # A digest of every _DIGEST_ROW_STRIDE-th row finds the candidates; the full
        # comparison decides, so the verdict is exact.
        digest = zlib.crc32(np.ascontiguousarray(frame[::_DIGEST_ROW_STRIDE]).data)
        for d, f in self._recent:  # a loop, not any(genexpr): no generator per frame
            if d == digest and np.array_equal(f, frame):
                return "duplicate_frame"
        self._shape = frame.shape
        self._last_timestamp_s = t
        self.contrast = accepted_contrast
        recent = self._recent
        if len(recent) == recent.maxlen:  # the oldest copy's buffer takes the new one
            _, kept = recent.popleft()
            np.copyto(kept, frame)
        else:
            kept = frame.copy()
        recent.append((digest, kept))
        self._kept = kept
        return None

    @property
    def kept_frame(self) -> NDArray[np.uint8] | None:
        """The gate's own copy of the last accepted frame, when it stays unwritten until
        the next frame is accepted; else None.

        The gate keeps its last ``duplicate_window`` copies and writes a new one into the
        buffer of the oldest, so with a window of 2 or more the copy of the last accepted
        frame is still intact while the next one is checked: the tracker may keep it as
        its previous frame instead of copying the frame again.
        """
        return self._kept if self.config.duplicate_window >= 2 else None


def _exposure_reason(
    frame: NDArray[np.uint8], config: SafetyConfig
) -> tuple[GateReason | None, float]:
    """``saturated_frame`` or ``blank_frame`` from every 4th row, None if exposed; and the
    intensity std of those rows (:data:`~continuum_servo.vision.image.CONTRAST_ROW_STRIDE`)."""
    rows = frame[::CONTRAST_ROW_STRIDE]
    if rows.ndim == 3:
        rows = cv2.cvtColor(np.ascontiguousarray(rows), cv2.COLOR_BGR2GRAY)
    mean, std = cv2.meanStdDev(rows)
    # A fraction f of the pixels at 255 makes the mean at least 255 f: below that (the
    # margin absorbs rounding) there is nothing to count.
    fraction = config.max_saturated_fraction
    contrast = float(std[0, 0])
    if float(mean[0, 0]) >= 255.0 * fraction - 1e-6 and (
        np.count_nonzero(rows == 255) >= fraction * rows.size
    ):
        return "saturated_frame", contrast
    if contrast < config.min_contrast:
        return "blank_frame", contrast
    return None, contrast


class Watchdog:
    """Fires when no frame was accepted for ``timeout_s``.

    Parameters
    ----------
    timeout_s : float
        Longest gap between accepted frames, s (of whatever clock the loop uses:
        simulated time in a trial, ``time.monotonic()`` on hardware).
    """

    def __init__(self, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._last_s: float | None = None

    def feed(self, now_s: float) -> None:
        """An acceptable frame arrived at ``now_s`` (also arms a new watchdog)."""
        self._last_s = float(now_s)

    def expired(self, now_s: float) -> bool:
        """Whether more than ``timeout_s`` passed since the last :meth:`feed`.

        An unfed watchdog (no frame ever accepted) is not expired: the loop has nothing
        to hold against yet, and holds anyway for want of a frame.
        """
        return self._last_s is not None and now_s - self._last_s > self.timeout_s

    def reset(self) -> None:
        """Unarm (as constructed)."""
        self._last_s = None


@dataclass(frozen=True)
class Admission:
    """The monitor's verdict on one camera period.

    Attributes
    ----------
    accepted : bool
        The frame may go to the tracker, the detector and the controller.
    reason : str
        ``""`` when accepted, else a :data:`GateReason` (``watchdog`` once the timeout
        has passed, whatever the gate said).
    resumed : bool
        Accepted after the watchdog fired: the loop resets its tracker and controller.
    contrast : float or None
        An accepted grey frame's intensity std on every
        :data:`~continuum_servo.vision.image.CONTRAST_ROW_STRIDE`-th row, which the gate
        measured and the tracker's texture check needs (None otherwise).
    kept_frame : ndarray or None
        An accepted frame's copy that the gate keeps unwritten until the next frame is
        accepted (:attr:`FrameGate.kept_frame`), the same pixels as the frame: the
        tracker keeps it without a copy of its own. None otherwise.
    """

    accepted: bool
    reason: GateReason | Literal[""]
    resumed: bool = False
    contrast: float | None = None
    kept_frame: NDArray[np.uint8] | None = None


class SafetyMonitor:
    """The frame gate and the watchdog together: what a control loop calls per period.

    Parameters
    ----------
    config : SafetyConfig, optional

    Examples
    --------
    >>> monitor = SafetyMonitor(SafetyConfig(frame_timeout_s=0.25))
    >>> verdict = monitor.admit(now_s, delivery)  # doctest: +SKIP
    >>> if not verdict.accepted:  # doctest: +SKIP
    ...     out = hold_without_frame(controller, q_mm, verdict.reason)
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = SafetyConfig() if config is None else config
        self.gate = FrameGate(self.config)
        self.watchdog = Watchdog(self.config.frame_timeout_s)
        self.counts: Counter[str] = Counter()
        self._fired = False

    def reset(self) -> None:
        """Forget every frame and unarm the watchdog."""
        self.gate.reset()
        self.watchdog.reset()
        self.counts.clear()
        self._fired = False

    def admit(self, now_s: float, delivery: tuple[float, object] | None) -> Admission:
        """Judge what arrived in one period.

        Parameters
        ----------
        now_s : float
            The loop's clock now, s (not the frame's timestamp, which may be wrong).
        delivery : (float, ndarray) or None
            ``(timestamp_s, frame)`` as delivered, or None if nothing arrived.

        Returns
        -------
        Admission
        """
        reason = "no_frame" if delivery is None else self.gate.check(delivery[1], delivery[0])
        if reason is None:
            # Resumed: the watchdog fired on an earlier period, or this frame ends a gap
            # longer than the timeout that no earlier call saw (a loop blocked in a read).
            resumed = self._fired or self.watchdog.expired(now_s)
            self._fired = False
            self.watchdog.feed(now_s)
            return Admission(True, "", resumed, self.gate.contrast, self.gate.kept_frame)
        if self.watchdog.expired(now_s):
            self._fired = True
            reason = "watchdog"
        self.counts[reason] += 1
        return Admission(False, reason)


def hold_without_frame(
    controller: ServoController, q_setpoint_now_mm: ArrayLike, reason: str
) -> ControlOutput:
    """The controller's hold for a period without an acceptable frame, labelled ``reason``.

    The controller is stepped with neither target nor motion, so it holds as it does for
    a lost target: the set-points stay, nothing is learnt, and the last command is
    forgotten (the next flow pairs with no command).

    Parameters
    ----------
    controller : ServoController
    q_setpoint_now_mm : array_like, shape (n,)
        Set-points currently applied.
    reason : str
        The :class:`SafetyMonitor`'s reason (or the loop's, ``robot_lost``), recorded as
        the output's ``reason``.

    Returns
    -------
    ControlOutput
        ``held`` True, zero step and command.
    """
    return dataclasses.replace(controller.step(None, None, q_setpoint_now_mm), reason=reason)
