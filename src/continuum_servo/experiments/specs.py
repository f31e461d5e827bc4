"""The study's grid: trial specifications, the study configuration and its file.

This module is light (the CLI reads its choices at start-up): the trial machinery is
imported where a spec becomes a trial.

A :class:`TrialSpec` is one trial as the user names it (environment, estimator, alpha,
seed, texture, faults); :func:`trial_config` turns it into the
:class:`~continuum_servo.experiments.trial.TrialConfig` that runs. A :class:`StudyConfig`
is the grid (saved as ``study.json``), :func:`trial_specs` its trials.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from pydantic import Field, field_validator

from continuum_servo.adaptation import ALL_ESTIMATOR_NAMES, DEFAULT_ALPHA
from continuum_servo.config import FrozenModel, model_from_mapping
from continuum_servo.correction import CorrectionName
from continuum_servo.errors import InputError
from continuum_servo.experiments.fields import (
    DwellS,
    EstimatorParams,
    FaultsText,
    MotionText,
    Plant,
    Seconds,
    TargetText,
    Task,
    TextureText,
)

if TYPE_CHECKING:
    from continuum_servo.experiments.trial import TrialConfig

__all__ = [
    "EXTRA_ESTIMATORS",
    "PAPER_ALPHAS",
    "PAPER_ENVS",
    "STUDY_ESTIMATORS",
    "ExtraEstimator",
    "StudyConfig",
    "StudyEstimator",
    "TrialSpec",
    "load_study",
    "trial_config",
    "trial_specs",
    "validate_specs",
]

PAPER_ENVS = ("no-bend", "one-bend", "two-bend")
PAPER_ALPHAS = (1.0, 0.95, 0.75, 0.5)
StudyEstimator = Literal["iir", "none", "kalman", "broyden", CorrectionName]
"""What a trial of the study runs: the paper's IIR, none, the Kalman filter, Broyden, or
one of the gain-compensating estimators (:mod:`continuum_servo.correction`)."""
ExtraEstimator = Literal["kalman", "broyden", CorrectionName]
"""The variants a study may add beside the paper's IIR (``reproduce --estimator``)."""
STUDY_ESTIMATORS: tuple[str, ...] = get_args(StudyEstimator)
EXTRA_ESTIMATORS: tuple[str, ...] = get_args(ExtraEstimator)


class TrialSpec(FrozenModel):
    """One trial of a study.

    ``estimator`` is ``iir`` (the paper's filter; alpha 1 is no correction),
    ``kalman`` (full Kalman filter with the model Jacobian), ``broyden`` (model-less
    Broyden Jacobian, no rotation estimate: the baseline), or one of the
    gain-compensating ``vector``, ``affine``, ``auto`` (:mod:`continuum_servo.correction`);
    ``estimator_params`` are the estimator's further parameters (``--estimator-param``).
    """

    # The shared fields' types, bounds and defaults: experiments.fields (the order here
    # is the key order of the trial's config in its files).
    env: str
    estimator: StudyEstimator = "iir"
    alpha: float = Field(DEFAULT_ALPHA, ge=0.0, le=1.0)
    estimator_params: EstimatorParams
    task: Task
    dwell_s: DwellS
    motion: MotionText
    seed: int = Field(0, ge=0)
    seconds: Seconds = 70.0
    texture: TextureText
    faults: FaultsText
    plant: Plant
    target: TargetText

    @property
    def effective_alpha(self) -> float | None:
        """The IIR's alpha; 1 for ``none`` (the paper's no correction); None for the others."""
        return {"iir": self.alpha, "none": 1.0}.get(self.estimator)

    @property
    def trial_id(self) -> str:
        """File-name-safe identifier, e.g. ``one-bend_iir_a0.95_s0``."""
        env = Path(self.env).stem if self.env.endswith(".toml") else self.env
        alpha = f"_a{self.alpha:g}" if self.estimator == "iir" else ""
        task = "" if self.task == "target" else f"_{self.task}"
        return f"{env}_{self.estimator}{alpha}{task}_s{self.seed}"


class StudyConfig(FrozenModel):
    """The study's grid: every env x alpha (IIR), plus each extra estimator per env, x seeds."""

    # The shared fields as in TrialSpec (the order here is the key order of study.json).
    envs: tuple[str, ...] = PAPER_ENVS
    alphas: tuple[float, ...] = PAPER_ALPHAS
    estimators: tuple[ExtraEstimator, ...] = ()
    estimator_params: EstimatorParams
    task: Task
    dwell_s: DwellS
    motion: MotionText
    seeds: int = Field(1, ge=1, le=1000)
    first_seed: int = Field(0, ge=0)
    seconds: Seconds = 70.0
    texture: TextureText
    faults: FaultsText
    plant: Plant
    target: TargetText

    @field_validator("alphas")
    @classmethod
    def _alphas_in_range(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        bad = [a for a in v if not 0.0 <= a <= 1.0]
        if bad:
            raise ValueError(f"alpha must be in [0, 1], got {bad[0]}")
        return v


def trial_specs(cfg: StudyConfig) -> list[TrialSpec]:
    """All trials of a study, in a stable order (env, estimator, alpha, seed)."""
    common = {
        "seconds": cfg.seconds,
        "texture": cfg.texture,
        "faults": cfg.faults,
        "target": cfg.target,
        "plant": cfg.plant,
        "task": cfg.task,
        "dwell_s": cfg.dwell_s,
        "motion": cfg.motion,
    }
    specs: list[TrialSpec] = []
    for env in cfg.envs:
        for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
            specs += [TrialSpec(env=env, alpha=a, seed=seed, **common) for a in cfg.alphas]
            specs += [
                TrialSpec(
                    env=env,
                    estimator=e,
                    alpha=1.0,
                    seed=seed,
                    estimator_params=cfg.estimator_params if e != "broyden" else {},
                    **common,
                )
                for e in cfg.estimators
            ]
    return specs


def load_study(out_dir: str | Path) -> StudyConfig:
    """The :class:`StudyConfig` saved in ``out_dir/study.json`` (for ``--resume``)."""
    path = Path(out_dir) / "study.json"
    if not path.is_file():
        raise InputError(f"{out_dir}: no study.json there (not a results folder)", field="resume")

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable: {exc}") from None
    return model_from_mapping(StudyConfig, data, str(path))


def trial_config(spec: TrialSpec) -> TrialConfig:
    """The :class:`~continuum_servo.experiments.trial.TrialConfig` of a spec."""
    from continuum_servo.experiments.trial import TrialConfig
    from continuum_servo.sim import load_environment

    env = load_environment(spec.env).with_plant(spec.plant)
    if spec.texture is not None:
        env = env.with_texture(spec.texture)
    if spec.faults is not None:
        from continuum_servo.sim import environment_with_faults, faults_from_spec

        env = environment_with_faults(env, faults_from_spec(spec.faults, env.faults))
    kw: dict[str, Any] = {
        "env": env,
        "seconds": spec.seconds,
        "seed": spec.seed,
        "target": spec.target,
        "task": spec.task,
        "dwell_s": spec.dwell_s,
        "motion": spec.motion,
    }
    if spec.estimator == "iir":
        kw.update(estimator="iir", alpha=spec.alpha, estimator_params=spec.estimator_params)
    elif spec.estimator in ALL_ESTIMATOR_NAMES:
        kw.update(estimator=spec.estimator, estimator_params=spec.estimator_params)
    else:
        kw.update(estimator="none", jacobian="broyden")
    return TrialConfig(**kw)


def validate_specs(specs: Sequence[TrialSpec]) -> None:
    """Load every environment, texture and fault spec once, so bad input fails before any run.

    A patch target is also taken from each scene's first frame (a featureless patch or
    one outside the image fails here, naming ``--target``).
    """
    from continuum_servo.experiments.trial import check_target

    for spec in {(s.env, s.texture, s.faults, s.plant): s for s in specs}.values():
        trial_config(spec)
    patches = {(s.env, s.texture, s.target, s.seed): s for s in specs if s.target != "marker"}
    for spec in patches.values():
        check_target(trial_config(spec))
