"""Fault injection around the simulated catheter: :class:`FaultyCatheter` (docs/faults.md).

It applies a :class:`~continuum_servo.sim.fault_config.FaultConfig` (parsed from
``--faults`` by :mod:`continuum_servo.sim.fault_spec`) around a
:class:`~continuum_servo.sim.SimulatedCatheter`:

- camera delivery: dropped frames, repeated (frozen) frames, out-of-order frames (an older
  frame, with its older timestamp, delivered after a newer one), timestamp jitter;
- camera content: blank (dark) and saturated frames, marker occlusion, a feature-poor
  scene (the texture flattened around the marker), motion-blur bursts (camera shake);
- robot: a slack tendon that stops transmitting from a given time, and set-points applied
  ``delay_frames`` frames late.

Each fault kind draws from its own generator spawned from the seed, so switching one
fault on does not change when another one strikes.

Its interface is the simulator's with one difference, in the method names: a camera that
may deliver nothing (or a stale frame) returns a *delivery*, ``(timestamp_s, frame)`` or
None, from :meth:`FaultyCatheter.reset_delivery` and :meth:`FaultyCatheter.step_delivery`
where the simulator's ``reset`` and ``step`` return a frame.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.sim.fault_config import (
    CAMERA_FAULTS,
    FaultConfig,
    FaultSchedule,
    missing_slack_tendon,
)

if TYPE_CHECKING:
    from continuum_servo.sim.catheter import SimulatedCatheter

__all__ = ["Delivery", "FaultyCatheter"]

Delivery = tuple[float, NDArray[np.uint8]]
"""``(timestamp_s, frame)``: what reaches the controller for one camera period."""

_DELIVERY_FAULTS = ("drop", "reorder", "freeze")
_FAULT_STREAM = 0xFA17  # separates the fault generators from the simulator's own streams
_OCCLUDER_LEVEL = 70.0  # a dark, smooth occluder (blood, a tissue flap, a bubble's rim)
_OCCLUDER_SCALE = 1.3  # the occluder covers the marker and its quiet zone with a margin
_FLATTEN_SIGMA_PX = 8.0  # removes corners and edges at the tracker's scales
_QUIET_ZONE = 1.0 + 2.0 / 6.0  # the ArUco quiet zone is one module of six on each side


def _line_kernel(length_px: float, angle_rad: float) -> NDArray[np.float32]:
    """A normalized linear smear kernel of ``length_px`` along ``angle_rad``."""
    size = 2 * math.ceil(0.5 * length_px) + 1
    kernel = np.zeros((size, size), np.float32)
    c = (size - 1) / 2.0
    d = 0.5 * (length_px - 1.0) * np.array([math.cos(angle_rad), math.sin(angle_rad)])
    p0 = np.round((c - d) * 16).astype(int)
    p1 = np.round((c + d) * 16).astype(int)
    cv2.line(kernel, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), 1.0, 1, cv2.LINE_AA, 4)
    return kernel / kernel.sum()


class FaultyCatheter:
    """A :class:`~continuum_servo.sim.SimulatedCatheter` with faults injected.

    Parameters
    ----------
    sim : SimulatedCatheter
        The plant and camera; the wrapper resets it.
    faults : FaultConfig
    seed : int
        Seed of the simulator (its reset) and of the fault generators (one per fault
        kind, one for the noise of injected image content, one for the timestamp jitter);
        the same seed and set-points give the same faults.
    reset_now : bool
        Reset in the constructor (:meth:`reset_delivery` with ``seed``), as by default.
        False leaves it to the caller's first :meth:`reset_delivery`, which must come
        before any :meth:`step_delivery` (and before :attr:`frame_shape` exists).

    Notes
    -----
    Per :meth:`step_delivery`: the set-point enters a delay line of ``delay_frames`` periods; a
    tendon whose slack time has come goes slack; the simulator advances one period and
    renders; content faults change the fresh frame (featureless, occlude, blur, then
    saturate and blank, the last one wins); delivery faults decide what arrives (drop,
    else reorder, else freeze, else the frame), and the timestamp gets its jitter.

    Ground truth for logs (never for the controller) passes through: :attr:`t_s`,
    :attr:`q_motor_mm`, :attr:`true_roll_rad`, :meth:`marker_px`, and the whole
    simulator as :attr:`sim`. :attr:`active` names the faults that struck the last
    frame; :attr:`counts` counts them per kind; :attr:`frame_shape` is the shape of the
    simulator's frames.

    Raises
    ------
    InputError
        A slack tendon the robot does not have.
    """

    def __init__(
        self, sim: SimulatedCatheter, faults: FaultConfig, seed: int = 0, *, reset_now: bool = True
    ) -> None:
        problem = missing_slack_tendon(faults, sim.section.n_tendons)
        if problem is not None:
            raise InputError(f"faults: field 'slack': {problem}")
        self.sim = sim
        self.faults = faults
        self.camera = sim.camera
        self.section = sim.section
        self.fps = sim.fps
        self.env = sim.env
        self.counts: dict[str, int] = {}
        self.active: tuple[str, ...] = ()
        # the faults that can strike at all: the others cost nothing per frame
        self._live = tuple(k for k in CAMERA_FAULTS if getattr(faults, k).enabled)
        if reset_now:
            self.reset_delivery(seed)

    # -- episode ----------------------------------------------------------------------
    def reset_delivery(self, seed: int = 0) -> Delivery | None:
        """Reset the simulator (with ``seed``) and the faults; the delivery at rest.

        Returns
        -------
        (timestamp_s, frame) or None
            As :meth:`step`; None if the frame at rest is dropped.
        """
        *streams, image_seq, time_seq = np.random.SeedSequence([_FAULT_STREAM, seed]).spawn(
            len(CAMERA_FAULTS) + 2
        )
        self._rngs = {
            k: np.random.default_rng(s) for k, s in zip(CAMERA_FAULTS, streams, strict=True)
        }
        self._rng_image = np.random.default_rng(image_seq)
        self._rng_time = np.random.default_rng(time_seq)
        n = self.section.n_tendons
        self._pending = deque(np.zeros(n) for _ in range(self.faults.delay_frames))
        self._slack_done: set[int] = set()
        self._captured: deque[Delivery] = deque(maxlen=self.faults.reorder_frames + 1)
        self._last_delivered: NDArray[np.uint8] | None = None
        self.q_applied_mm = np.zeros(n)
        self.counts = dict.fromkeys((*CAMERA_FAULTS, "slack", "delay"), 0)
        frame = self.sim.reset(seed=seed)
        self.frame_shape: tuple[int, ...] = frame.shape
        return self._deliver(frame)

    def step_delivery(self, q_setpoint_mm: ArrayLike) -> Delivery | None:
        """Send set-points and advance one camera period; what arrives from the camera.

        Parameters
        ----------
        q_setpoint_mm : array_like, shape (n,)
            Tendon set-points, mm (applied ``delay_frames`` periods later).

        Returns
        -------
        (timestamp_s, frame) or None
            The frame that arrives (uint8, shape (H, W) or (H, W, 3)) and its timestamp,
            s; None if none arrives this period.
        """
        q = np.asarray(q_setpoint_mm, dtype=np.float64)
        if self.faults.delay_frames:
            self._pending.append(q.copy())
            q = self._pending.popleft()
            self.counts["delay"] += 1
        for slack in self.faults.slack:
            if slack.tendon not in self._slack_done and self.sim.t_s >= slack.at_s:
                self.sim.set_slack(slack.tendon)
                self._slack_done.add(slack.tendon)
                self.counts["slack"] += 1
        self.q_applied_mm = q
        frame = self.sim.step(q)
        return self._deliver(frame)

    # -- ground truth -----------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Simulated time of the last captured frame, s."""
        return self.sim.t_s

    @property
    def q_motor_mm(self) -> NDArray[np.float64]:
        """Motor positions, shape (n,), mm."""
        return self.sim.q_motor_mm

    @property
    def true_roll_rad(self) -> float:
        """The actuation roll ``psi(t)``, rad."""
        return self.sim.true_roll_rad

    def marker_px(self) -> NDArray[np.float64] | None:
        """True marker centre in the image (2,) or None (occluded or not, it is there)."""
        return self.sim.marker_px()

    def target_px(self) -> NDArray[np.float64] | None:
        """True target (marker or patch point) in the image (2,) or None when out of view."""
        return self.sim.target_px()

    # -- faults -----------------------------------------------------------------------
    def _strikes(self, kind: str, t_s: float) -> bool:
        schedule: FaultSchedule = getattr(self.faults, kind)
        hit = schedule.in_period(t_s)
        if schedule.rate > 0.0:
            hit = bool(self._rngs[kind].random() < schedule.rate) or hit
        return hit

    def _deliver(self, frame: NDArray[np.uint8]) -> Delivery | None:
        t = self.sim.t_s
        active = [kind for kind in self._live if self._strikes(kind, t)]
        frame = self._corrupt(frame, active)
        stamp = t
        if self.faults.jitter_s > 0.0:
            stamp += float(self._rng_time.normal(0.0, self.faults.jitter_s))
        self._captured.append((stamp, frame))
        delivered_by: str | None = None  # the delivery fault that decided what arrives
        if "drop" in active:
            delivery, delivered_by = None, "drop"
        elif "reorder" in active and len(self._captured) == self._captured.maxlen:
            delivery, delivered_by = self._captured[0], "reorder"
        elif "freeze" in active and self._last_delivered is not None:
            delivery, delivered_by = (stamp, self._last_delivered.copy()), "freeze"
        else:
            delivery = (stamp, frame)
        self.active = (
            tuple(k for k in active if k not in _DELIVERY_FAULTS or k == delivered_by)
            if active
            else ()
        )
        for kind in self.active:
            self.counts[kind] += 1
        if delivery is not None:
            self._last_delivered = delivery[1]
        return delivery

    def _corrupt(self, frame: NDArray[np.uint8], active: list[str]) -> NDArray[np.uint8]:
        if "featureless" in active:
            flat = cv2.GaussianBlur(frame, (0, 0), _FLATTEN_SIGMA_PX)
            flat = self._noisy(flat)
            keep = self._marker_mask(frame.shape[:2], _QUIET_ZONE)
            np.copyto(flat, frame, where=keep if frame.ndim == 2 else keep[..., None])
            frame = flat
        if "occlude" in active:
            cover = self._marker_mask(frame.shape[:2], _QUIET_ZONE * _OCCLUDER_SCALE)
            blob = self._noisy(np.full_like(frame, round(_OCCLUDER_LEVEL)))
            frame = frame.copy()
            np.copyto(frame, blob, where=cover if frame.ndim == 2 else cover[..., None])
        if "blur" in active:
            angle = float(self._rngs["blur"].uniform(-math.pi, math.pi))
            frame = cv2.filter2D(frame, -1, _line_kernel(self.faults.blur_px, angle))
        if "saturate" in active:
            frame = np.full_like(frame, 255)  # the full well clips the noise too
        if "blank" in active:
            frame = self._noisy(np.zeros_like(frame))
        return frame

    def _noisy(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """``image`` plus the simulator's sensor noise, saturating at 0 and 255."""
        sigma = self.sim.effects.noise_std
        if sigma <= 0:
            return image.copy()
        noise = self._rng_image.standard_normal(image.shape, dtype=np.float32)
        # float32 draws and cv2's rounding, saturating sum: far cheaper than float64 numpy
        return cv2.add(image.astype(np.float32), noise * np.float32(sigma), dtype=cv2.CV_8U)

    def _marker_mask(self, shape: tuple[int, ...], scale: float) -> NDArray[np.bool_]:
        """Pixels of the target's square (the marker, or the patch) scaled by ``scale``, (H, W)."""
        mask = np.zeros(shape[:2], np.uint8)
        half = 0.5 * scale * self.sim.target_size_mm
        centre = self.sim.target_base_mm
        corners = centre + np.array(
            [[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]
        )
        px = self.sim.project_px(corners)
        if np.all(np.isfinite(px)) and np.all(np.abs(px) < 1e5):
            cv2.fillConvexPoly(mask, np.round(px * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        return mask.astype(bool)
