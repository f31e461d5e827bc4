"""The fault configuration: which faults strike when (all off by default; docs/faults.md).

A :class:`FaultConfig` comes from the ``[faults]`` table of an environment file
(``Environment.faults``) or from the CLI's ``--faults`` option
(:func:`~continuum_servo.sim.fault_spec.faults_from_spec`);
:class:`~continuum_servo.sim.faults.FaultyCatheter` applies it. Every per-frame fault is
a :class:`FaultSchedule`: active in given periods of simulated time (s) and/or at random
with a per-frame probability.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from pydantic import Field, field_validator, model_validator

from continuum_servo.config import FrozenModel
from continuum_servo.errors import InputError
from continuum_servo.sim.fault_spec import parse_schedule, parse_slack

if TYPE_CHECKING:
    from continuum_servo.sim.environment import Environment

__all__ = [
    "CAMERA_FAULTS",
    "FaultConfig",
    "FaultSchedule",
    "SlackTendon",
    "environment_with_faults",
    "missing_slack_tendon",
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
            return parse_schedule(value)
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
            return parse_slack(value)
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

        ``faults_from_spec(config.spec()) == config`` (up to float formatting, ``%g``;
        :func:`~continuum_servo.sim.fault_spec.faults_from_spec`).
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


def missing_slack_tendon(faults: FaultConfig, n_tendons: int) -> str | None:
    """Why a slack tendon of ``faults`` is not one of ``n_tendons``, or None."""
    for slack in faults.slack:
        if slack.tendon >= n_tendons:
            return (
                f"tendon {slack.tendon} does not exist "
                f"(the robot has {n_tendons} tendons, 0 to {n_tendons - 1})"
            )
    return None


def environment_with_faults(
    env: Environment, faults: FaultConfig, *, source: str | None = None
) -> Environment:
    """``env`` with its faults replaced by ``faults``, checked against its robot.

    ``env.model_copy(update={"faults": ...})`` alone skips the check that a slack tendon
    exists, which an environment file gets at load.

    Parameters
    ----------
    env : Environment
    faults : FaultConfig
        E.g. ``faults_from_spec(spec, env.faults)``.
    source : str, optional
        The input (a file) to name in an error; None: the field ``faults``.

    Raises
    ------
    InputError
        ``"faults: field 'slack': tendon 5 does not exist (...)"`` (field ``faults``).
    """
    problem = missing_slack_tendon(faults, env.robot.n_tendons)
    if problem is not None:
        if source is not None:
            raise InputError(f"{source}: field 'slack': {problem}")
        raise InputError(f"field 'slack': {problem}", field="faults")
    return env.model_copy(update={"faults": faults})
