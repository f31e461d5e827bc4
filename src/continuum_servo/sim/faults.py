"""Fault injection for the simulated camera and robot (docs/faults.md).

A :class:`FaultConfig` (all faults off by default) comes from the ``[faults]`` table of an
environment file (``Environment.faults``) or from the CLI's ``--faults`` option
(:func:`faults_from_spec`), and :class:`FaultyCatheter` applies it around a
:class:`~continuum_servo.sim.SimulatedCatheter`:

- camera delivery: dropped frames, repeated (frozen) frames, out-of-order frames (an older
  frame, with its older timestamp, delivered after a newer one), timestamp jitter;
- camera content: blank (dark) and saturated frames, marker occlusion, a feature-poor
  scene (the texture flattened around the marker), motion-blur bursts (camera shake);
- robot: a slack tendon that stops transmitting from a given time, and set-points applied
  ``delay_frames`` frames late.

Every per-frame fault is a :class:`FaultSchedule`: active in given periods of simulated
time (s) and/or at random with a per-frame probability. Each fault kind draws from its own
generator spawned from the seed, so switching one fault on does not change when another
one strikes.

Inline grammar of ``--faults`` (docs/faults.md)::

    spec     := "none" | item ("," item)*
    item     := key "=" value
    schedule := term ("+" term)*           term := probability | start "-" end
    slack    := tendon "@" time ("+" tendon "@" time)*

for example ``drop=0.05,freeze=0.02,blank=10-11,occlude=20-25+40-41,slack=2@30``.
"""

from __future__ import annotations

import math
import re
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, field_validator, model_validator

from continuum_servo.config import FrozenModel, load_toml, model_from_mapping
from continuum_servo.errors import InputError

if TYPE_CHECKING:
    from continuum_servo.sim.catheter import SimulatedCatheter
    from continuum_servo.sim.environment import Environment

__all__ = [
    "CAMERA_FAULTS",
    "FaultConfig",
    "FaultSchedule",
    "FaultyCatheter",
    "SlackTendon",
    "environment_with_faults",
    "faults_from_spec",
]

CAMERA_FAULTS = (
    "drop",
    "freeze",
    "reorder",
    "blank",
    "saturate",
    "occlude",
    "featureless",
    "blur",
)
"""The per-frame (camera) fault kinds, each a :class:`FaultSchedule` field of FaultConfig."""

Delivery = tuple[float, NDArray[np.uint8]]
"""``(timestamp_s, frame)``: what reaches the controller for one camera period."""

_PERIOD = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*-\s*([0-9]*\.?[0-9]+)\s*$")
_SLACK = re.compile(r"^\s*([0-9]+)\s*@\s*([0-9]*\.?[0-9]+)\s*$")
_DELIVERY_FAULTS = ("drop", "reorder", "freeze")
_FAULT_STREAM = 0xFA17  # separates the fault generators from the simulator's own streams
_OCCLUDER_LEVEL = 70.0  # a dark, smooth occluder (blood, a tissue flap, a bubble's rim)
_OCCLUDER_SCALE = 1.3  # the occluder covers the marker and its quiet zone with a margin
_FLATTEN_SIGMA_PX = 8.0  # removes corners and edges at the tracker's scales
_QUIET_ZONE = 1.0 + 2.0 / 6.0  # the ArUco quiet zone is one module of six on each side


class FaultSchedule(FrozenModel):
    """When one per-frame fault strikes: in fixed periods and/or at random.

    A fault is active on the frame captured at time ``t`` if ``start <= t < end`` for a
    period, or with probability ``rate`` (an independent draw per frame).

    In files and at the CLI a schedule may also be written as a number (the rate), a list
    of ``[start, end]`` pairs, or a string of ``+``-separated terms, each a rate or a
    period ``start-end`` (``"0.01+10-11"``).

    Attributes
    ----------
    rate : float
        Per-frame probability in [0, 1].
    periods_s : tuple of (float, float)
        ``(start_s, end_s)`` periods of simulated time, ``0 <= start < end``.
    """

    rate: float = Field(0.0, ge=0.0, le=1.0)
    periods_s: tuple[tuple[float, float], ...] = ()

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, value: Any) -> Any:
        if isinstance(value, bool):
            raise ValueError("expected a rate, periods or a table, not a boolean")
        if isinstance(value, int | float):
            return {"rate": value}
        if isinstance(value, str):
            return _parse_schedule(value)
        if isinstance(value, list | tuple):
            return {"periods_s": value}
        return value

    @field_validator("periods_s")
    @classmethod
    def _ordered(cls, periods: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for start, end in periods:
            if not (math.isfinite(start) and math.isfinite(end) and 0.0 <= start < end):
                raise ValueError(f"a period needs 0 <= start < end (finite), got {start}-{end}")
        return periods

    @property
    def enabled(self) -> bool:
        """Whether this fault can strike at all."""
        return self.rate > 0.0 or bool(self.periods_s)

    def in_period(self, t_s: float) -> bool:
        """Whether ``t_s`` lies in one of the periods."""
        return any(start <= t_s < end for start, end in self.periods_s)

    def spec(self) -> str:
        """The inline form (``"0.05+10-11"``); empty when disabled."""
        terms = [f"{self.rate:g}"] if self.rate > 0 else []
        terms += [f"{a:g}-{b:g}" for a, b in self.periods_s]
        return "+".join(terms)


class SlackTendon(FrozenModel):
    """Tendon ``tendon`` stops transmitting at simulated time ``at_s``.

    Written ``"2@30"`` (tendon 2 at 30 s) in files and at the CLI.
    """

    tendon: int = Field(ge=0, le=15)
    at_s: float = Field(ge=0.0, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, value: Any) -> Any:
        if isinstance(value, str):
            m = _SLACK.match(value)
            if m is None:
                raise ValueError(f"expected tendon@time_s such as '2@30', got {value!r}")
            return {"tendon": int(m.group(1)), "at_s": float(m.group(2))}
        return value


class FaultConfig(FrozenModel):
    """Which faults to inject and when (all off by default; docs/faults.md).

    Attributes
    ----------
    drop : FaultSchedule
        No frame arrives for the camera period.
    freeze : FaultSchedule
        The previous delivered frame arrives again, bit for bit, with a new timestamp.
    reorder : FaultSchedule
        Instead of the new frame, the one captured ``reorder_frames`` periods earlier
        arrives, with its own (older) timestamp.
    blank, saturate : FaultSchedule
        The frame is dark (LED off, lens covered; sensor noise remains) or saturated
        (glare: 255 everywhere, the full well clips the noise).
    occlude : FaultSchedule
        The active target (the marker and its quiet zone, or a patch target's square) is
        covered by a dark occluder.
    featureless : FaultSchedule
        The scene's texture is flattened (Gaussian blur, sigma 8 px) except the target.
    blur : FaultSchedule
        The frame is smeared over ``blur_px`` px in a random direction (camera shake).
    jitter_s : float
        Standard deviation of Gaussian noise on every frame's timestamp, s.
    reorder_frames : int
        How old an out-of-order frame is, in camera periods.
    blur_px : float
        Length of the motion-blur smear, px.
    slack : tuple of SlackTendon
        Tendons that go slack: from ``at_s`` on, the distal displacement stays where it
        was and no longer follows the motor.
    delay_frames : int
        Set-points reach the motors this many camera periods late.
    """

    drop: FaultSchedule = FaultSchedule()
    freeze: FaultSchedule = FaultSchedule()
    reorder: FaultSchedule = FaultSchedule()
    blank: FaultSchedule = FaultSchedule()
    saturate: FaultSchedule = FaultSchedule()
    occlude: FaultSchedule = FaultSchedule()
    featureless: FaultSchedule = FaultSchedule()
    blur: FaultSchedule = FaultSchedule()
    jitter_s: float = Field(0.0, ge=0.0, le=1.0)
    reorder_frames: int = Field(2, ge=1, le=30)
    blur_px: float = Field(12.0, ge=2.0, le=100.0)
    slack: tuple[SlackTendon, ...] = ()
    delay_frames: int = Field(0, ge=0, le=100)

    @field_validator("slack", mode="before")
    @classmethod
    def _slack_shorthand(cls, value: Any) -> Any:
        if isinstance(value, str):
            return tuple(term for term in value.split("+"))
        return value

    @property
    def enabled(self) -> bool:
        """Whether any fault is switched on."""
        return (
            any(getattr(self, kind).enabled for kind in CAMERA_FAULTS)
            or self.jitter_s > 0.0
            or bool(self.slack)
            or self.delay_frames > 0
        )

    def spec(self) -> str:
        """The inline ``--faults`` form of this configuration (``"none"`` when all off).

        ``faults_from_spec(config.spec()) == config`` (up to float formatting, ``%g``).
        """
        items = [f"{kind}={getattr(self, kind).spec()}" for kind in CAMERA_FAULTS]
        items = [item for item in items if not item.endswith("=")]
        defaults = FaultConfig()
        for key in ("jitter_s", "reorder_frames", "blur_px", "delay_frames"):
            if getattr(self, key) != getattr(defaults, key):
                items.append(f"{key}={getattr(self, key):g}")
        if self.slack:
            items.append("slack=" + "+".join(f"{s.tendon}@{s.at_s:g}" for s in self.slack))
        return ",".join(items) if items else "none"


def _parse_schedule(text: str) -> dict[str, Any]:
    """``"0.01+10-11+20-25"`` -> ``{"rate": 0.01, "periods_s": [(10, 11), (20, 25)]}``."""
    out: dict[str, Any] = {}
    periods = []
    for term in text.split("+"):
        m = _PERIOD.match(term)
        if m is not None:
            periods.append((float(m.group(1)), float(m.group(2))))
            continue
        try:
            rate = float(term)
        except ValueError:
            raise ValueError(
                f"expected a probability or a period start-end in seconds, got {term.strip()!r}"
            ) from None
        if "rate" in out:
            raise ValueError(f"two probabilities in {text!r}")
        out["rate"] = rate
    if periods:
        out["periods_s"] = periods
    return out


def _parse_inline(spec: str) -> dict[str, str]:
    data: dict[str, str] = {}
    for item in spec.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise InputError(f"--faults: expected key=value, got {item.strip()!r}")
        if key in data:
            raise InputError(f"--faults: field '{key}': given twice")
        data[key] = value.strip()
    return data


def faults_from_spec(spec: str, base: FaultConfig | None = None) -> FaultConfig:
    """The faults of the CLI's ``--faults`` option, on top of ``base``.

    Parameters
    ----------
    spec : str
        ``"none"`` (no faults at all, ``base`` ignored), the path of a TOML file whose
        top-level keys (or ``[faults]`` table) are fault keys, or an inline spec such as
        ``"drop=0.05,freeze=0.02,blank=10-11,occlude=20-25,slack=2@30"`` (grammar in the
        module docstring and docs/faults.md).
    base : FaultConfig, optional
        Faults already configured (the environment's); the spec's keys replace them.

    Returns
    -------
    FaultConfig

    Raises
    ------
    InputError
        One line naming ``--faults`` (and the file) and the field.
    """
    text = spec.strip()
    if not text:
        raise InputError("--faults: empty (give key=value pairs, a TOML file, or 'none')")
    if text.lower() == "none":
        return FaultConfig()
    path = Path(text)
    if path.suffix == ".toml" or (path.is_file() and "=" not in text):
        source = f"--faults {path}"
        try:
            data: dict[str, Any] = load_toml(path)
        except InputError as exc:
            raise InputError(f"--faults: {exc}") from None
        if set(data) == {"faults"} and isinstance(data["faults"], dict):
            data = data["faults"]
    else:
        source = "--faults"
        data = _parse_inline(text)
    model_from_mapping(FaultConfig, data, source)  # name the field as the user wrote it
    merged = (base or FaultConfig()).model_dump() | data
    return model_from_mapping(FaultConfig, merged, source)


def _missing_slack_tendon(faults: FaultConfig, n_tendons: int) -> str | None:
    """Why a slack tendon of ``faults`` is not one of ``n_tendons``, or None."""
    for slack in faults.slack:
        if slack.tendon >= n_tendons:
            return (
                f"tendon {slack.tendon} does not exist "
                f"(the robot has {n_tendons} tendons, 0 to {n_tendons - 1})"
            )
    return None


def environment_with_faults(
    env: Environment, faults: FaultConfig, *, source: str = "--faults"
) -> Environment:
    """``env`` with its faults replaced by ``faults``, checked against its robot.

    ``env.model_copy(update={"faults": ...})`` alone skips the check that a slack tendon
    exists, which an environment file gets at load.

    Parameters
    ----------
    env : Environment
    faults : FaultConfig
        E.g. ``faults_from_spec(spec, env.faults)``.
    source : str
        The input to name in an error.

    Raises
    ------
    InputError
        ``"--faults: field 'slack': tendon 5 does not exist (...)"``.
    """
    problem = _missing_slack_tendon(faults, env.robot.n_tendons)
    if problem is not None:
        raise InputError(f"{source}: field 'slack': {problem}")
    return env.model_copy(update={"faults": faults})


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

    Notes
    -----
    Per :meth:`step`: the set-point enters a delay line of ``delay_frames`` periods; a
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

    def __init__(self, sim: SimulatedCatheter, faults: FaultConfig, seed: int = 0) -> None:
        problem = _missing_slack_tendon(faults, sim.section.n_tendons)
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
        self.reset(seed)

    # -- episode ----------------------------------------------------------------------
    def reset(self, seed: int = 0) -> Delivery | None:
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

    def step(self, q_setpoint_mm: ArrayLike) -> Delivery | None:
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
        active = [kind for kind in CAMERA_FAULTS if self._strikes(kind, t)]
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
        self.active = tuple(k for k in active if k not in _DELIVERY_FAULTS or k == delivered_by)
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
