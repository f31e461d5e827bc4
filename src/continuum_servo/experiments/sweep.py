"""Robustness sweeps: trials over a design of environment parameters (``continuum-servo sweep``).

A design crosses environment points with estimators (and IIR alphas), tasks and seeds.
The points come from parameter specifications (``--param`` or a TOML file):

- ``NAME=LO:HI:STEP``: a grid. Angles (``roll_deg``) are half-open, ``LO, LO + STEP, ...
  < HI`` (``-180:180:15`` gives -180, -165, ..., 165); other parameters include ``HI``
  when the steps reach it (``0.1:0.4:0.1`` gives 0.1, 0.2, 0.3, 0.4);
- ``NAME=A,B,C`` or ``NAME=A``: listed values (a texture is a file name);
- ``NAME=LO:HI``: a range, sampled with the other ranges by a seeded Latin hypercube of
  ``samples`` points: each range is cut into ``samples`` equal strata and every stratum
  holds exactly one point, in an independent random order per parameter.

Grid values and the hypercube's points are crossed (every grid point with every sample),
or, with ``cross = false``, each grid point gets samples of its own from one larger
hypercube (a roll grid with every trial at different physical parameters).
Trials are numbered in the design's ``order``: ``"point"`` (each environment point with
every estimator in turn) or ``"estimator"`` (every trial of the first estimator variant,
then the next; within one, sample by sample, each sample with every grid point), so
that a sweep cut short holds whole estimators, each with its grid points balanced.
Every trial runs :func:`~continuum_servo.experiments.trial.run_trial` in the environment
``env`` with the parameters set, and gives one row of the table (:data:`RESULT_COLUMNS`).

Layout of an output folder::

    sweep.json      the design and its fingerprint (``--resume`` checks it)
    rows.jsonl      one JSON row per finished trial, appended and fsynced as each ends
    sweep.parquet   the table (pyarrow), sweep.csv the same as CSV
    summary.md      success rates and regions of convergence (sweep_report)
    fig_success_vs_roll.png, fig_map_<estimator>.png
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator

from continuum_servo.config import FrozenModel, load_toml, model_from_mapping
from continuum_servo.errors import InputError, mention
from continuum_servo.experiments.executor import Executor
from continuum_servo.experiments.pool import Interrupted, sigterm_raises
from continuum_servo.experiments.specs import STUDY_ESTIMATORS, TrialSpec, trial_config
from continuum_servo.experiments.study import _progress
from continuum_servo.experiments.summary import trial_summary
from continuum_servo.geometry import wrap_angle
from continuum_servo.logs import atomic_write_json, atomic_write_text
from continuum_servo.sim import Environment, load_environment

if typing.TYPE_CHECKING:
    from continuum_servo.experiments.trial import TrialConfig

__all__ = [
    "ESTIMATOR_CHOICES",
    "PARAMETERS",
    "RESULT_COLUMNS",
    "TASK_CHOICES",
    "ParamSpec",
    "SweepDesign",
    "SweepResult",
    "SweepTrial",
    "design_from_file",
    "latin_hypercube",
    "parse_param",
    "run_sweep",
    "run_sweep_trial",
    "sweep_points",
    "sweep_trial_config",
    "sweep_trials",
]

ESTIMATOR_CHOICES: tuple[str, ...] = STUDY_ESTIMATORS
"""The study's estimators (``iir`` with its alphas, ``none`` = alpha 1, and the others)."""
TASK_CHOICES: tuple[str, ...] = typing.get_args(TrialSpec.model_fields["task"].annotation)
"""The study's tasks (``target``: the paper's single target; ``sequence``, ...)."""


@dataclass(frozen=True)
class SweepParameter:
    """A sweepable environment parameter.

    Attributes
    ----------
    name : str
        Its name in ``--param`` and in the table.
    field : tuple of str
        Where it sits in :class:`~continuum_servo.sim.Environment`.
    kind : {"float", "int", "text"}
    angle : bool
        Degrees on the circle: half-open grids, values wrapped into [-180, 180).
    effective : callable
        ``effective(env)``: the value a trial runs with (derived when not set).
    """

    name: str
    field: tuple[str, ...]
    kind: str
    effective: Callable[[Environment], Any]
    angle: bool = False


def _wrap_deg(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


PARAMETERS: Mapping[str, SweepParameter] = MappingProxyType(
    {
        p.name: p
        for p in (
            SweepParameter(
                "roll_deg",
                ("roll_deg",),
                "float",
                lambda e: _wrap_deg(math.degrees(e.effects.roll_rad)),
                angle=True,
            ),
            SweepParameter(
                "roll_drift_deg_per_s",
                ("roll_drift_deg_per_s",),
                "float",
                lambda e: math.degrees(e.effects.roll_drift_rad_per_s),
            ),
            SweepParameter("mu", ("friction", "mu"), "float", lambda e: e.effects.mu),
            SweepParameter(
                "backlash_mm", ("friction", "backlash_mm"), "float", lambda e: e.effects.backlash_mm
            ),
            SweepParameter(
                "hysteresis_mm",
                ("friction", "hysteresis_mm"),
                "float",
                lambda e: e.effects.hysteresis_mm,
            ),
            SweepParameter("anisotropy", ("anisotropy",), "float", lambda e: e.effects.anisotropy),
            SweepParameter(
                "hunting_mm", ("robot", "hunting_mm"), "float", lambda e: e.effects.hunting_mm
            ),
            SweepParameter("noise_std", ("noise_std",), "float", lambda e: e.effects.noise_std),
            SweepParameter(
                "jpeg_quality", ("camera", "jpeg_quality"), "int", lambda e: e.camera.jpeg_quality
            ),
            SweepParameter("texture", ("scene", "texture"), "text", lambda e: e.scene.texture),
        )
    }
)
"""Every sweepable parameter by name; each is a column of the table."""

RESULT_COLUMNS = (
    "trial_id",
    "env",
    *PARAMETERS,
    "estimator",
    "alpha",
    "task",
    "seed",
    "seconds",
    "converged",
    "outcome",
    "time_to_converge_s",
    "final_distance_px",
    "theta_hat_error_final_deg",
    "path_efficiency_mean",
    "tracking_error_rms_px",
    "wall_s",
)
"""The columns of ``sweep.parquet`` and ``sweep.csv``, in order."""


# --------------------------------------------------------------------------- the design


class ParamSpec(FrozenModel):
    """One parameter's values: listed (``values``) or a range ``[low, high)`` to sample."""

    values: tuple[float | str, ...] | None = None
    low: float | None = None
    high: float | None = None

    @property
    def is_range(self) -> bool:
        """True for a range sampled by the hypercube."""
        return self.values is None


class _SpecError(ValueError):
    """Values of a parameter that do not parse (the caller names the input)."""


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _SpecError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise _SpecError(f"{text!r} is not a finite number")
    return value


def _grid(low: float, high: float, step: float, angle: bool) -> tuple[float, ...]:
    """Grid values ``low + k step``: below ``high`` for angles, up to it otherwise."""
    if step <= 0:
        raise _SpecError(f"the step must be > 0, got {step:g}")
    if high < low or (angle and high == low):
        raise _SpecError(f"the range {low:g}:{high:g} holds no values")
    span = (high - low) / step
    n = math.ceil(span - 1e-9) if angle else math.floor(span + 1e-9) + 1
    if n > 100_000:
        raise _SpecError(f"{n} grid values is too many")
    return tuple(round(low + k * step, 12) for k in range(n))


def parse_param(text: str) -> tuple[str, ParamSpec]:
    """Parse one ``--param NAME=SPEC`` (module docstring); bad input: InputError naming
    the field ``params`` and ``text``."""
    name, sep, spec = text.partition("=")
    name, spec = name.strip(), spec.strip()
    if name not in PARAMETERS:
        known = ", ".join(PARAMETERS)
        raise InputError(f"unknown parameter {name!r} (known: {known})", field="params")
    try:
        if not sep or not spec:
            raise _SpecError("no values (NAME=LO:HI:STEP, NAME=LO:HI or NAME=A,B)")
        return name, _spec_from_text(name, spec)
    except _SpecError as exc:
        raise InputError(str(exc), field="params", value=text) from None


def _spec_from_text(name: str, spec: str) -> ParamSpec:
    """The values ``spec`` gives parameter ``name``; bad input: :class:`_SpecError`."""
    param = PARAMETERS[name]
    if param.kind == "text":
        values = tuple(v.strip() for v in spec.split(","))
        if any(not v for v in values):
            raise _SpecError("an empty value")
        return ParamSpec(values=values)
    if ":" in spec:
        parts = spec.split(":")
        if len(parts) not in (2, 3) or any(not p.strip() for p in parts):
            raise _SpecError("expected LO:HI or LO:HI:STEP")
        low, high = (_number(p) for p in parts[:2])
        if len(parts) == 3:
            return ParamSpec(values=_grid(low, high, _number(parts[2]), param.angle))
        if not high > low:
            raise _SpecError(f"the range {low:g}:{high:g} holds no values")
        return ParamSpec(low=low, high=high)
    return ParamSpec(values=tuple(_number(v) for v in spec.split(",")))


def latin_hypercube(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points of a Latin hypercube in ``[0, 1)^d``, shape (n, d).

    Column ``j`` is ``(pi_j(i) + u_ij) / n`` with ``pi_j`` a random permutation of
    ``0..n-1`` and ``u_ij ~ U[0, 1)``: each of the ``n`` strata ``[k/n, (k+1)/n)`` of every
    dimension holds exactly one point.
    """
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1) if d else np.zeros((n, 0))
    return (strata + rng.random((n, d))) / n


class SweepDesign(FrozenModel):
    """A sweep: environment points x estimators (x alphas) x tasks x seeds.

    ``params`` maps a parameter name (:data:`PARAMETERS`) to its values or range;
    ``samples`` is the number of Latin-hypercube points over the ranges (required when a
    range is given); ``design_seed`` seeds the hypercube; ``cross`` crosses the grid
    with the samples, or gives each grid point samples of its own (:func:`sweep_points`);
    ``order`` numbers the trials (:func:`sweep_trials`); ``plant`` simulates every trial
    with that plant (None: the environment's).
    """

    env: str = "one-bend"
    params: dict[str, ParamSpec] = Field(default_factory=dict)
    samples: int | None = Field(None, ge=1, le=100_000)
    design_seed: int = Field(0, ge=0)
    estimators: tuple[str, ...] = ("iir",)
    alphas: tuple[float, ...] = (0.95,)
    tasks: tuple[str, ...] = ("target",)
    seeds: int = Field(1, ge=1, le=1000)
    first_seed: int = Field(0, ge=0)
    seconds: float = Field(15.0, gt=0.0, le=3600.0)
    order: Literal["point", "estimator"] = "point"
    cross: bool = True
    plant: Literal["effects", "physics"] | None = None

    @field_validator("params")
    @classmethod
    def _known_params(cls, v: dict[str, ParamSpec]) -> dict[str, ParamSpec]:
        for name in v:
            if name not in PARAMETERS:
                raise ValueError(f"unknown parameter {name!r} (known: {', '.join(PARAMETERS)})")
        return v

    @field_validator("estimators")
    @classmethod
    def _known_estimators(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for name in v:
            if name not in ESTIMATOR_CHOICES:
                raise ValueError(f"{name!r} is not one of {', '.join(ESTIMATOR_CHOICES)}")
        if not v:
            raise ValueError("at least one estimator")
        return v

    @field_validator("alphas")
    @classmethod
    def _alphas_in_range(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        bad = [a for a in v if not 0.0 <= a <= 1.0]
        if bad or not v:
            raise ValueError(f"alpha must be in [0, 1], got {bad[0] if bad else 'none'}")
        return v

    @field_validator("tasks")
    @classmethod
    def _known_tasks(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for name in v:
            if name not in TASK_CHOICES:
                raise ValueError(f"{name!r} is not one of {', '.join(TASK_CHOICES)}")
        if not v:
            raise ValueError("at least one task")
        return v

    def swept(self) -> list[str]:
        """Parameters that take more than one value (in :data:`PARAMETERS` order)."""
        return [
            n
            for n in PARAMETERS
            if n in self.params
            and (self.params[n].is_range or len(set(self.params[n].values or ())) > 1)
        ]


def design_from_options(data: dict[str, Any], source: str = "") -> SweepDesign:
    """Validate design fields; an error names the field (and ``source``, a file, if given)."""
    from pydantic import ValidationError

    try:
        return SweepDesign.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = str(first["loc"][0]) if first.get("loc") else ""
        msg = "unknown key" if first.get("type") == "extra_forbidden" else first.get("msg", "")
        if source:
            raise InputError(f"{source}: field '{field}': {msg}") from None
        raise InputError(msg, field=field) from None


def design_from_file(path: str | Path) -> dict[str, Any]:
    """The design fields of a TOML sweep file (``[params]`` values as in ``--param``).

    A ``[params]`` value is a string (``"-180:180:15"``, ``"0.1:0.4"``, ``"a,b"``), a
    number, or a list of values. Returns the fields, to be merged with the command line's.
    """
    data = load_toml(path)
    params = data.pop("params", {})
    if not isinstance(params, dict):
        raise InputError(f"{path}: field 'params': expected a table")
    parsed: dict[str, ParamSpec] = {}
    for name, value in params.items():
        option = f"{path}: field 'params.{name}'"
        if name not in PARAMETERS:
            raise InputError(f"{option}: unknown parameter (known: {', '.join(PARAMETERS)})")
        if isinstance(value, list):
            value = ",".join(str(v) for v in value)
        if not isinstance(value, str | int | float) or isinstance(value, bool) or value == "":
            raise InputError(f"{option}: expected LO:HI:STEP, LO:HI, a value or a list")
        try:
            parsed[name] = _spec_from_text(name, str(value))
        except _SpecError as exc:
            raise InputError(f"{option}: {exc}") from None
    data["params"] = parsed
    return data


def sweep_points(design: SweepDesign) -> list[dict[str, Any]]:
    """The design's environment points: grid values with the hypercube's samples.

    ``cross=True``: every grid point with every one of the ``samples`` points.
    ``cross=False``: each grid point with its own ``samples`` points, all drawn from one
    hypercube of ``samples x (grid points)`` points (the ``j``-th point of grid point
    ``c`` is the hypercube's row ``j C + c``), so that no two trials of a variant share
    the ranges' values.
    """
    names = [n for n in PARAMETERS if n in design.params]
    grid = [n for n in names if not design.params[n].is_range]
    ranges = [n for n in names if design.params[n].is_range]
    if ranges and design.samples is None:
        raise InputError(f"required to sample the range of {ranges[0]}", field="samples")
    grids = [[_typed(n, v) for v in design.params[n].values or ()] for n in grid]
    combos = [dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grids)]
    samples: list[dict[str, Any]] = [{}]
    if ranges:
        assert design.samples is not None
        n_points = design.samples * (1 if design.cross else len(combos))
        if n_points > 100_000:
            raise InputError(f"{n_points} hypercube points is too many", field="samples")
        rng = np.random.default_rng(design.design_seed)
        unit = latin_hypercube(n_points, len(ranges), rng)
        samples = []
        for row in unit:
            point: dict[str, Any] = {}
            for name, u in zip(ranges, row, strict=True):
                spec = design.params[name]
                assert spec.low is not None and spec.high is not None
                point[name] = _typed(name, spec.low + float(u) * (spec.high - spec.low))
            samples.append(point)
    if ranges and not design.cross:
        c_n, s_n = len(combos), design.samples or 1
        pairs = [(j, c) for j in range(s_n) for c in range(c_n)]
        if design.order != "estimator":
            pairs.sort(key=lambda jc: (jc[1], jc[0]))
        return [{**combos[c], **samples[j * c_n + c]} for j, c in pairs]
    if design.order == "estimator":  # sample-major: a cut-short sweep stays grid-balanced
        return [{**c, **s} for s in samples for c in combos]
    return [{**c, **s} for c in combos for s in samples]


def _typed(name: str, value: float | str) -> Any:
    param = PARAMETERS[name]
    if param.kind == "text":
        return str(value)
    if param.kind == "int":
        return round(float(value))
    return float(value)


# --------------------------------------------------------------------------- trials


class SweepTrial(FrozenModel):
    """One trial of a sweep: an environment point with an estimator, a task and a seed."""

    trial_id: str
    env: str
    point: dict[str, float | int | str]
    estimator: str
    alpha: float
    task: str = "target"
    seed: int = 0
    seconds: float = 15.0
    plant: Literal["effects", "physics"] | None = None

    def spec(self) -> TrialSpec:
        """The study's :class:`TrialSpec` (estimator, alpha, seed, duration, plant)."""
        return TrialSpec(
            env=self.env,
            estimator=self.estimator,
            alpha=self.alpha,
            task=self.task,
            seed=self.seed,
            seconds=self.seconds,
            plant=self.plant,
        )


def sweep_trials(design: SweepDesign) -> list[SweepTrial]:
    """All trials of a design in a stable order.

    ``order="point"``: point, estimator, alpha, task, seed; ``order="estimator"``:
    estimator, alpha, point (sample-major, :func:`sweep_points`), task, seed.
    """
    variants = [
        (e, a) for e in design.estimators for a in (design.alphas if e == "iir" else (1.0,))
    ]
    env = design.env
    if env.endswith(".toml"):
        env = str(Path(env).resolve())  # workers may start elsewhere
    points = sweep_points(design)
    if design.order == "estimator":
        combos = ((p, v) for v in variants for p in points)
    else:
        combos = ((p, v) for p in points for v in variants)
    trials = []
    for point, (estimator, alpha) in combos:
        for task, k in itertools.product(design.tasks, range(design.seeds)):
            trials.append(
                SweepTrial(
                    trial_id=f"{len(trials):06d}",
                    env=env,
                    point=point,
                    estimator=estimator,
                    alpha=alpha,
                    task=task,
                    seed=design.first_seed + k,
                    seconds=design.seconds,
                    plant=design.plant,
                )
            )
    return trials


def environment_for(env: str, point: Mapping[str, Any], plant: str | None = None) -> Environment:
    """``env`` (preset or file) with the point's parameters set, simulated by ``plant``
    (None: the environment's own); bad value: InputError."""
    base = load_environment(env)
    data = base.model_dump()
    texture = None
    values: list[tuple[str, SweepParameter, Any]] = []
    for name, value in point.items():
        param = PARAMETERS[name]
        if param.kind == "text":
            texture = str(value)
            continue
        if param.angle:  # the environment holds (-180, 180]
            value = 180.0 if _wrap_deg(value) == -180.0 else _wrap_deg(value)
        values.append((name, param, value))
    for _, param, value in values:
        _set(data, param.field, value)
    try:
        out = Environment.model_validate(data)
    except ValidationError:
        # Name the culprit: the first parameter whose value, set on top of those before
        # it, fails. No validator ties two swept fields, so the point is valid exactly
        # when each of these steps is: one validation per parameter, on failure only.
        partial = base.model_dump()
        for name, param, value in values:
            one = json.loads(json.dumps(partial))
            _set(one, param.field, value)
            model_from_mapping(Environment, one, field="params", value=name)
            _set(partial, param.field, value)
        out = model_from_mapping(Environment, data, field="params")
    if texture is not None and texture != "generated":
        try:
            out = out.with_texture(Path(texture).resolve())
        except InputError as exc:  # the field texture of the environment: the parameter's
            raise InputError(exc.detail, field="params", value="texture") from None
    return out.with_plant(plant)


def _set(data: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def sweep_trial_config(trial: SweepTrial) -> tuple[TrialSpec, TrialConfig]:
    """The study's spec of a sweep trial and the config that runs it: the spec's, in the
    environment with the point's parameters and the trial's plant."""
    env = environment_for(trial.env, trial.point, trial.plant)
    spec = trial.spec()
    return spec, trial_config(spec).model_copy(update={"env": env})


def run_sweep_trial(trial: SweepTrial) -> dict[str, Any]:
    """Run one sweep trial and return its row (:data:`RESULT_COLUMNS`).

    The trial is the study's (:func:`~continuum_servo.experiments.study.trial_summary`
    classifies it), in the environment with the point's parameters.
    ``theta_hat_error_final_deg`` is the signed wrapped ``theta_hat - (-psi)`` on the
    last frame. The plant's true ``M`` is probed on the last probe frame only: the row
    reads no other (:attr:`~continuum_servo.experiments.trial.Trial.last_probe_frame`).
    """
    from continuum_servo.experiments.trial import Trial

    started = time.perf_counter()
    spec, cfg = sweep_trial_config(trial)
    env = cfg.env
    run = Trial(cfg)
    record = run.run(truth_from_frame=run.last_probe_frame)  # the row reads the last probe
    summary = trial_summary(spec, record, env.camera.fps)
    error = summary.get("theta_hat_error_final_deg")
    if error is None and summary["theta_hat_final_deg"] is not None:
        diff = summary["theta_hat_final_deg"] - summary["true_correction_deg"]
        error = math.degrees(float(wrap_angle(math.radians(diff))))
    row: dict[str, Any] = {"trial_id": trial.trial_id, "env": Path(trial.env).stem}
    row.update({name: p.effective(env) for name, p in PARAMETERS.items()})
    row.update(
        estimator=trial.estimator,
        alpha=spec.effective_alpha,
        task=trial.task,
        seed=trial.seed,
        seconds=trial.seconds,
        converged=bool(summary["converged"]),
        outcome=summary["outcome"],
        time_to_converge_s=summary["time_to_converge_s"],
        final_distance_px=summary["final_distance_px"],
        theta_hat_error_final_deg=error,
        path_efficiency_mean=summary.get("path_efficiency_mean"),
        tracking_error_rms_px=summary.get("tracking_error_rms_px"),
        wall_s=time.perf_counter() - started,
    )
    return row


# --------------------------------------------------------------------------- the run


def design_fingerprint(trials: Sequence[SweepTrial]) -> str:
    """SHA-256 of the trials' canonical JSON: two designs with the same trials match.

    A trial without a ``plant`` is written without the key, as before the plant existed,
    so that folders of those sweeps still resume.
    """
    dumps = [
        t.model_dump(mode="json", exclude={"plant"} if t.plant is None else None) for t in trials
    ]
    blob = json.dumps(dumps, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def read_rows(out: Path) -> dict[str, dict[str, Any]]:
    """Rows of ``rows.jsonl`` by trial id (the first of each; a torn last line skipped)."""
    rows: dict[str, dict[str, Any]] = {}
    path = out / "rows.jsonl"
    if not path.is_file():
        return rows
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a line cut by a crash: its trial runs again
        if isinstance(row, dict) and "trial_id" in row:
            rows.setdefault(str(row["trial_id"]), row)
    return rows


class _RowLog:
    """Appends rows to ``rows.jsonl``, one fsynced line each, never one id twice."""

    def __init__(self, path: Path, seen: set[str]) -> None:
        self._fh = path.open("a", encoding="utf-8")
        self._seen = set(seen)

    def append(self, row: dict[str, Any]) -> bool:
        if row["trial_id"] in self._seen:
            return False
        self._fh.write(json.dumps(row, allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._seen.add(row["trial_id"])
        return True

    def close(self) -> None:
        self._fh.close()


def write_tables(out: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """``sweep.parquet`` and ``sweep.csv`` (atomically) from rows, sorted by trial id."""
    import csv
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    ordered = sorted(rows, key=lambda r: str(r["trial_id"]))
    types = {"text": pa.string(), "int": pa.int64(), "float": pa.float64()}
    schema = pa.schema(
        [
            ("trial_id", pa.string()),
            ("env", pa.string()),
            *((n, types[p.kind]) for n, p in PARAMETERS.items()),
            ("estimator", pa.string()),
            ("alpha", pa.float64()),
            ("task", pa.string()),
            ("seed", pa.int64()),
            ("seconds", pa.float64()),
            ("converged", pa.bool_()),
            ("outcome", pa.string()),
            *((c, pa.float64()) for c in RESULT_COLUMNS[RESULT_COLUMNS.index("outcome") + 1 :]),
        ]
    )
    table = pa.Table.from_pylist([{c: r.get(c) for c in RESULT_COLUMNS} for r in ordered], schema)
    tmp = out / ".sweep.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "sweep.parquet")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(RESULT_COLUMNS)
    for r in ordered:
        writer.writerow(["" if r.get(c) is None else r.get(c) for c in RESULT_COLUMNS])
    atomic_write_text(out / "sweep.csv", buf.getvalue())


class SweepResult(FrozenModel):
    """What :func:`run_sweep` did."""

    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    errors: dict[str, str]
    retried: int
    interrupted: bool
    files: list[str]
    wall_s: float


def _prepare(design: SweepDesign, out: Path, resume: bool) -> list[SweepTrial]:
    """Trials of the design, every environment checked, the folder checked or created."""
    trials = sweep_trials(design)
    for point in {json.dumps(t.point, sort_keys=True): t.point for t in trials}.values():
        environment_for(trials[0].env, point, design.plant)
    fingerprint = design_fingerprint(trials)
    saved = out / "sweep.json"
    if resume:
        if not saved.is_file():
            raise InputError(f"{out} holds no sweep.json (not a sweep folder)", field="resume")
        try:
            old = json.loads(saved.read_text(encoding="utf-8")).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            raise InputError(f"{saved} is unreadable", field="resume") from None
        if old != fingerprint:
            raise InputError(
                f"{out} holds a sweep of another design (use its design or a new {mention('out')})",
                field="resume",
            )
    elif saved.exists():
        raise InputError(
            f"{out} already holds a sweep (add {mention('resume')} to continue it)", field="out"
        )
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(
            saved,
            {
                "design": design.model_dump(mode="json"),
                "fingerprint": fingerprint,
                "trials": len(trials),
            },
        )
    return trials


def load_design(out: str | Path) -> SweepDesign:
    """The design saved in ``out/sweep.json`` (``--resume`` without a design)."""
    path = Path(out) / "sweep.json"
    if not path.is_file():
        raise InputError(f"{out} holds no sweep.json (not a sweep folder)", field="resume")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))["design"]
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(f"{path} is unreadable", field="resume") from None
    return model_from_mapping(SweepDesign, data, str(path))


def _only(trials: Sequence[SweepTrial], names: Sequence[str]) -> list[SweepTrial]:
    """The trials ``--only-estimator`` picks (by name or label); an unknown one: InputError."""
    from continuum_servo.experiments.sweep_report import estimator_label

    labels = [estimator_label({"estimator": t.estimator, "alpha": t.alpha}) for t in trials]
    known = {t.estimator for t in trials} | set(labels)
    for name in names:
        if name not in known:
            listed = ", ".join(sorted(known))
            raise InputError(f"{name!r} is not in the design ({listed})", field="only_estimator")
    return [t for t, lb in zip(trials, labels, strict=True) if t.estimator in names or lb in names]


def run_sweep(
    design: SweepDesign,
    out_dir: str | Path,
    executor: Executor,
    *,
    resume: bool = False,
    only_estimators: Sequence[str] | None = None,
    max_trials: int | None = None,
    show_progress: bool = True,
    report: bool = True,
    figures: bool = True,
) -> SweepResult:
    """Run a sweep into ``out_dir``: rows, tables, summary and figures.

    Parameters
    ----------
    design : SweepDesign
    out_dir : path
        New folder, or (``resume``) one holding a sweep of the same design.
    executor : Executor
        Where the trials run (:func:`~continuum_servo.experiments.executor.make_executor`).
    resume : bool
        Run only the trials without a row.
    only_estimators : sequence of str, optional
        Run only the trials of these estimators of the design now (``--only-estimator``),
        each a name (``iir``: every alpha) or a variant's label (``iir_a0.95``); the
        others' trials stay without a row for a later ``--resume``. None: every trial.
    max_trials : int, optional
        Run at most this many of the trials without a row now, the first in the design's
        order (``--max-trials``). None: all.
    show_progress : bool
        A progress bar over the trials' frames.
    report : bool
        Write ``summary.md`` and the figures at the end.
    figures : bool
        With ``report``, draw the figures too (``--no-figures``: False, ``summary.md``
        only; matplotlib is never imported).

    Returns
    -------
    SweepResult
        Ctrl-C or SIGTERM stop it with ``interrupted=True``: the trials under way are
        dropped (``--resume`` runs them), the rows so far are kept and the tables
        written either way.
    """
    out = Path(out_dir)
    if max_trials is not None and max_trials < 1:
        raise InputError(f"must be >= 1, got {max_trials}", field="max_trials")
    keep = None  # checked before the folder is touched
    if only_estimators:
        keep = {t.trial_id for t in _only(sweep_trials(design), only_estimators)}
    trials = _prepare(design, out, resume)
    done = {k: v for k, v in read_rows(out).items() if k in {t.trial_id for t in trials}}
    todo = [t for t in trials if t.trial_id not in done and (keep is None or t.trial_id in keep)]
    todo = todo[:max_trials]
    log = _RowLog(out / "rows.jsonl", set(done))
    started = time.perf_counter()
    errors: dict[str, str] = {}
    ran = retried = 0
    interrupted = False
    frames = {t.trial_id: round(t.seconds * 30.0) for t in todo}
    try:
        with _progress(show_progress, sum(frames.values()), len(todo)) as advance:
            results: Iterator[Any] = executor.imap_unordered(run_sweep_trial, todo)
            try:
                with sigterm_raises():  # SIGTERM stops it as Ctrl-C does
                    for item in results:
                        trial = todo[item.index]
                        retried += max(0, item.attempts - 1)
                        if item.error is not None:
                            errors[trial.trial_id] = item.error
                        elif log.append(item.value):
                            ran += 1
                        advance(frames[trial.trial_id])
            except (KeyboardInterrupt, Interrupted):
                interrupted = True
            finally:
                close = getattr(results, "close", None)
                if close is not None:
                    close()
    finally:
        log.close()
    rows = list(read_rows(out).values())
    rows = [r for r in rows if r["trial_id"] in {t.trial_id for t in trials}]
    write_tables(out, rows)
    files = [str(out / "sweep.parquet"), str(out / "sweep.csv")]
    if report:
        from continuum_servo.experiments.sweep_report import write_report

        missing = len(trials) - len(rows)
        files += [str(p) for p in write_report(out, rows, design, missing=missing, figures=figures)]
    return SweepResult(
        rows=rows,
        ran=ran,
        skipped=len(done),
        errors=errors,
        retried=retried,
        interrupted=interrupted,
        files=files,
        wall_s=time.perf_counter() - started,
    )
