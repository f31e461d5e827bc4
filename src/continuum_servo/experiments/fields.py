"""The fields of a run that a trial, a trial spec and a study share: one declaration each.

:class:`~continuum_servo.experiments.trial.TrialConfig` (what one trial runs),
:class:`~continuum_servo.experiments.specs.TrialSpec` (one trial as the user names it)
and :class:`~continuum_servo.experiments.specs.StudyConfig` (the grid) each hold the
task, its dwell and motion, the target, the duration, the estimator's parameters and
the environment's texture, faults and plant. Each field's type, bounds, validator and
default are declared here once, as an annotated type, and each model lists the fields
it holds in its own order.

Why types and not one base model the three extend: pydantic puts a base model's fields
first, and the order of a model's fields is the key order of ``study.json``, of each
trial's ``config`` in ``trials/<id>.json`` and of a recording's ``meta.json`` (outputs
that stay as they are); the shared fields sit between each model's own (``seed``
between ``motion`` and ``seconds`` in a spec, ``seeds`` and ``first_seed`` in a study),
so a base model would reorder those files' keys.

This module is light (no OpenCV): :mod:`~continuum_servo.experiments.specs`, which the
CLI reads at start-up, uses it; the target and motion validators import their parsers
when first called.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field

__all__ = [
    "DEFAULT_MOTION_TEXT",
    "DwellS",
    "EstimatorParams",
    "FaultsText",
    "MotionText",
    "Plant",
    "Seconds",
    "TargetText",
    "Task",
    "TextureText",
]


def _target_syntax(v: str) -> str:
    """A ``target`` that parses (:func:`continuum_servo.vision.patch.checked_target`)."""
    from continuum_servo.vision.patch import checked_target

    return checked_target(v)


def _motion_syntax(v: str) -> str:
    """A ``motion`` that parses (:func:`continuum_servo.tasks.checked_motion`)."""
    from continuum_servo.tasks import checked_motion

    return checked_motion(v)


DEFAULT_MOTION_TEXT = "sine:40:0.25:0"
"""The track task's motion, :data:`continuum_servo.tasks.DEFAULT_MOTION` (a test keeps
the two equal; ``tasks`` imports OpenCV, this module must not)."""

Task = Annotated[Literal["target", "sequence", "track"], Field("target")]
"""The task (:data:`continuum_servo.tasks.TASKS`), default ``target`` (the paper's)."""
DwellS = Annotated[float, Field(10.0, gt=0.0, le=3600.0)]
"""Time on each target of a sequence, s."""
MotionText = Annotated[str, AfterValidator(_motion_syntax), Field(DEFAULT_MOTION_TEXT)]
"""The track task's scene motion, ``sine:AMPLITUDE_PX:FREQ_HZ[:DIRECTION_DEG]``."""
TargetText = Annotated[str, AfterValidator(_target_syntax), Field("marker")]
"""``marker`` or a patch target ``patch:X,Y[,SIZE]`` / ``patch:auto[,SIZE]``."""
Seconds = Annotated[float, Field(gt=0.0, le=3600.0)]
"""Simulated duration of a trial, s (no default: a trial's and a study's differ)."""
EstimatorParams = Annotated[dict[str, Any], Field(default_factory=dict)]
"""The estimator's further parameters (``form``, ``angle``, the Kalman sigmas, ...)."""
TextureText = Annotated[str | None, Field(None)]
"""A texture image for the scene; None: the environment's."""
FaultsText = Annotated[str | None, Field(None)]
"""A fault spec or file (:func:`continuum_servo.sim.faults_from_spec`); None: the
environment's."""
Plant = Annotated[Literal["effects", "physics"] | None, Field(None)]
"""The plant, overriding the environment's; None: the environment's."""
