"""One closed-loop trial: simulated catheter -> tracker and marker detector -> controller.

:func:`run_trial` wires the pieces exactly as on the rig: the controller sees only the
rendered frames (through :class:`~continuum_servo.vision.FeatureTracker` and a marker
detector) and sends only tendon set-points; the simulator's ground truth (true roll,
true marker position, motor positions) is recorded for evaluation and never reaches the
controller. Every frame's signals land in a :class:`TrialRecord`.

Faults (docs/faults.md): the environment's ``faults`` are injected by
:class:`~continuum_servo.sim.FaultyCatheter`, and every camera period passes the
controller-side :class:`~continuum_servo.safety.SafetyMonitor` (frame gate and watchdog)
first. A period without an acceptable frame (none arrived, frozen, out of order, blank,
saturated, ...) still gives a record row: time advances, the controller holds, and the
row's ``reason`` says why.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from continuum_servo.adaptation import (
    DEFAULT_ALPHA,
    EstimatorName,
    KalmanEstimator,
    OrientationEstimator,
    kalman_steady_state,
    make_estimator,
)
from continuum_servo.config import FrozenModel, model_from_mapping
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.correction import CORRECTION_NAMES
from continuum_servo.errors import InputError
from continuum_servo.experiments.fields import (
    DwellS,
    EstimatorParams,
    MotionText,
    Seconds,
    TargetText,
    Task,
)
from continuum_servo.geometry import all_finite, polar_parts, wrap_angle
from continuum_servo.hardware.rig import controller_for
from continuum_servo.jacobians import BroydenJacobian, JacobianProvider, ModelJacobian
from continuum_servo.kinematics import image_jacobian
from continuum_servo.logs import FrameTruth
from continuum_servo.loop import LoopConfig, LoopStep, ServoLoop, make_target
from continuum_servo.safety import SafetyConfig
from continuum_servo.sim import Environment, FaultyCatheter, SimulatedCatheter, load_environment
from continuum_servo.sim.environment import SceneConfig
from continuum_servo.sim.truth import probe_true_matrix
from continuum_servo.tasks import SEQUENCE_LAYOUT_PX, SequenceTarget, parse_motion
from continuum_servo.vision import TrackerConfig
from continuum_servo.vision.patch import PatchTracker, parse_target

__all__ = [
    "FrameCallback",
    "Trial",
    "TrialConfig",
    "TrialRecord",
    "check_target",
    "run_trial",
]

FrameCallback = Callable[[LoopStep, FrameTruth], None]
"""``on_frame(step, truth)``, called after each camera period of a trial.

``step`` is the loop's :class:`~continuum_servo.loop.LoopStep` (every signal of the
period; ``step.frame`` is what arrived, None when nothing did), ``truth`` the
simulator's :class:`~continuum_servo.logs.FrameTruth`. The period's log row is
:func:`continuum_servo.logs.step_row(step, truth) <continuum_servo.logs.step_row>`.
"""


class TrialConfig(FrozenModel):
    """What one trial runs (validated, immutable; saved next to its results).

    Parameters
    ----------
    env : str or Environment
        Preset name, path to an environment TOML file, or an :class:`Environment`.
    estimator : {"none", "iir", "kalman", "vector", "affine", "auto"}
    alpha : float, optional
        The IIR filter's alpha (default :data:`~continuum_servo.adaptation.DEFAULT_ALPHA`,
        0.95); only for ``estimator="iir"``.
    estimator_params : dict
        Further estimator parameters (``form``, ``angle``, ``min_flow_px``, the Kalman
        sigmas, ...), see :mod:`continuum_servo.adaptation` and
        :mod:`continuum_servo.correction`.
    jacobian : {"model", "broyden"}
        Constant-curvature model, or Broyden's update started from the model at the
        straight configuration.
    broyden_eta : float
        Gain of the Broyden update.
    seconds : float
        Simulated duration.
    seed : int
        Seed of the simulator (scene, marker placement, image noise).
    controller : ControllerConfig, optional
        Default: the :class:`ControllerConfig` defaults with the robot's tendon limits
        and the camera's frame period.
    tracker : TrackerConfig
        Default the :class:`~continuum_servo.loop.LoopConfig`'s: up to 150 corners
        (re-detect below 75), 11 px LK window, 2 pyramid levels, no forward-backward check.
        The median flow's angle noise falls with the number of tracks (with the tracker's
        default 100 corners the final ``theta_hat`` error over 24 ideal-environment trials
        reached 3.3 deg at worst). The window and the single LK call keep the study and the
        sweeps cheap at no measured cost in accuracy (``benchmarks/tracker_choice.py``, 30
        trials of 10 s: the flow's error against the true image motion 0.107 px rms and
        1.55 deg against 0.105 px and 1.51 deg with a 15 px window and the check, the same
        verdicts and times to converge, 0.58 x the CPU per frame). Frame motion stays below
        ~5 px (the controller's 4 px step plus jitter), well inside what an 11 px window on
        2 levels tracks (about 20 px).
    model_depth_mm : float, optional
        Nominal scene depth of the model Jacobian; default the fixture distance.
    safety : SafetyConfig
        Frame gate and watchdog thresholds (:mod:`continuum_servo.safety`); default the
        :class:`~continuum_servo.loop.LoopConfig`'s (0.25 s watchdog on simulated time).
    target : str
        ``marker`` (the scene's marker) or a patch target ``patch:X,Y[,SIZE]`` /
        ``patch:auto[,SIZE]`` (:mod:`continuum_servo.vision.patch`): the scene is then
        rendered without its marker, and the true target is the fixture point under the
        patch's centre in the first frame.
    truth_every_frames : int
        Probe the plant's small-signal ``M`` every this many frames (30: 1 Hz at 30
        fps, the rate the issue asks for at least; each probe costs about a frame's
        tracking, so 6 Hz made it a tenth of a trial's time; 0: never),
        :func:`continuum_servo.sim.truth.probe_true_matrix`. Ground truth
        for the logs only; it never reaches the controller.
    task : {"target", "sequence", "track"}
        ``target``: the scene's marker (the paper's task); ``sequence``: five ArUco
        markers (:data:`continuum_servo.tasks.SEQUENCE_LAYOUT_PX`), marker ``i`` the
        target from ``i * dwell_s`` on (:class:`~continuum_servo.tasks.SequenceTarget`);
        ``track``: the scene's target, with the whole fixture moving by ``motion``.
    dwell_s : float
        Time on each target of a sequence, s.
    motion : str
        The track task's scene motion, ``sine:AMPLITUDE_PX:FREQ_HZ[:DIRECTION_DEG]``
        (:func:`continuum_servo.tasks.parse_motion`); the other tasks ignore it.
    """

    env: str | Environment = "one-bend"
    estimator: EstimatorName = "iir"
    alpha: float | None = Field(None, ge=0.0, le=1.0)
    estimator_params: EstimatorParams
    jacobian: Literal["model", "broyden"] = "model"
    broyden_eta: float = Field(0.5, gt=0.0, le=1.0)
    seconds: Seconds = 20.0
    seed: int = Field(0, ge=0)
    controller: ControllerConfig | None = None
    tracker: TrackerConfig = LoopConfig().tracker
    model_depth_mm: float | None = Field(None, gt=0.0, allow_inf_nan=False)
    safety: SafetyConfig = LoopConfig().safety
    target: TargetText
    truth_every_frames: int = Field(30, ge=0, le=30)
    task: Task
    dwell_s: DwellS
    motion: MotionText

    @model_validator(mode="after")
    def _alpha_only_for_iir(self) -> TrialConfig:
        if self.alpha is not None and self.estimator != "iir":
            raise ValueError(f"alpha applies to estimator 'iir' only, not {self.estimator!r}")
        if "alpha" in self.estimator_params:
            raise ValueError("give alpha as the 'alpha' field, not in estimator_params")
        if self.task == "sequence" and self.target != "marker":
            raise ValueError("task 'sequence' runs on the scene's markers: target must be 'marker'")
        return self

    def environment(self) -> Environment:
        """The :class:`Environment` (loading a preset or file; bad input: InputError).

        With a patch target the scene has no marker (``scene.marker = "none"``).
        """
        env = self.env if isinstance(self.env, Environment) else load_environment(self.env)
        if parse_target(self.target).is_patch:
            env = env.model_copy(update={"scene": env.scene.model_copy(update={"marker": "none"})})
        if self.task == "sequence":
            if env.scene.marker != "aruco":
                raise InputError(
                    f"needs ArUco markers, not {env.scene.marker!r}", field="task", value="sequence"
                )
            layout = {"marker_offset_px": SEQUENCE_LAYOUT_PX[0]}
            layout["sequence_offsets_px"] = SEQUENCE_LAYOUT_PX[1:]
            scene = model_from_mapping(
                SceneConfig, {**env.scene.model_dump(), **layout}, field="task", value="sequence"
            )
            env = env.model_copy(update={"scene": scene})
        return env

    def make_estimator(self) -> OrientationEstimator:
        """The configured estimator (bad parameters: InputError naming the field)."""
        params = dict(self.estimator_params)
        if self.estimator == "iir":
            params["alpha"] = DEFAULT_ALPHA if self.alpha is None else self.alpha
        return make_estimator(self.estimator, **params)

    @property
    def loop(self) -> LoopConfig:
        """The :class:`~continuum_servo.loop.LoopConfig` (tracker and safety) of the trial."""
        return LoopConfig(tracker=self.tracker, safety=self.safety)


@dataclass(frozen=True)
class TrialRecord:
    """Every frame's signals of one trial; ``T`` frames, ``n`` tendons.

    The one in-memory result of a trial: what the study's summaries and figures read
    (:mod:`continuum_servo.experiments.summary`, :mod:`continuum_servo.experiments.plots`).
    Missing values (marker not seen, no accepted measurement, a column a CSV read back
    did not have) are NaN here; the CSV writer turns them into empty cells.

    Attributes
    ----------
    config : TrialConfig
    env_name : str
    alpha : float
        Effective alpha: the IIR's, 1 for ``none``, ``1 - K_inf`` for ``kalman``.
    centre_px : ndarray, shape (2,)
    t_s : ndarray, shape (T,)
        Time of each frame.
    target_px : ndarray, shape (T, 2)
        Detected marker centre (NaN where not seen).
    distance_px : ndarray, shape (T,)
        ``|target - centre|`` from the detection (NaN where not seen).
    true_target_px : ndarray, shape (T, 2)
        Ground-truth marker centre from the simulator (NaN when out of view).
    theta_hat_rad, theta_meas_rad : ndarray, shape (T,)
        Correction used on the frame, and the measurement accepted on it (NaN if none).
    flow_px : ndarray, shape (T, 2)
        Image motion measured between frames k-1 and k.
    flow_valid : ndarray of bool, shape (T,)
    flow_quality : ndarray, shape (T,)
    command_px : ndarray, shape (T, 2)
        ``c = J dq`` sent after frame k.
    q_setpoint_mm, q_motor_mm : ndarray, shape (T, n)
        Set-points sent after frame k, and the motors' positions at frame k.
    true_roll_rad : ndarray, shape (T,)
        The simulator's actuation roll ``psi`` at frame k (``theta_hat`` should reach
        ``-psi``).
    held : ndarray of bool, shape (T,)
    reason : tuple of str, length T
        ``moving``, or why the frame held: the safety monitor's reason when no acceptable
        frame arrived (``no_frame``, ``duplicate_frame``, ``watchdog``, ...), else the
        controller's (``no_target``, ``invalid_motion``, ...).
    faults : tuple of str, length T
        Injected faults that struck each frame, joined by ``+`` ("" for none).
    wall_s : float
        Wall-clock time of the whole loop (rendering, tracking, detection, control).
    stage_s : dict of str to float
        Wall-clock time spent in each stage: ``render`` (simulator step, rendering and
        fault injection), ``safety`` (frame gate and watchdog), ``detect`` (marker),
        ``track`` (KLT and image motion), ``control``.
    image_size_px : tuple of int
        ``(width, height)`` of the camera.
    scale_hat, anisotropy_hat : ndarray, shape (T,), or None
        The estimator's learned gain and anisotropy (1 for the rotation estimators).
    true_matrix : ndarray, shape (T, 2, 2), or None
        The latest probe of the plant's small-signal ``M`` at frame k (NaN before the
        first probe or without probes).
    target_index : ndarray of int, shape (T,), or None
        The active target of the task (0 for the single-target task).
    """

    config: TrialConfig
    env_name: str
    alpha: float
    centre_px: NDArray[np.float64]
    t_s: NDArray[np.float64]
    target_px: NDArray[np.float64]
    distance_px: NDArray[np.float64]
    true_target_px: NDArray[np.float64]
    theta_hat_rad: NDArray[np.float64]
    theta_meas_rad: NDArray[np.float64]
    flow_px: NDArray[np.float64]
    flow_valid: NDArray[np.bool_]
    flow_quality: NDArray[np.float64]
    command_px: NDArray[np.float64]
    q_setpoint_mm: NDArray[np.float64]
    q_motor_mm: NDArray[np.float64]
    true_roll_rad: NDArray[np.float64]
    held: NDArray[np.bool_]
    reason: tuple[str, ...]
    faults: tuple[str, ...]
    wall_s: float
    stage_s: dict[str, float]
    image_size_px: tuple[int, int] = (400, 380)
    scale_hat: NDArray[np.float64] | None = None
    anisotropy_hat: NDArray[np.float64] | None = None
    true_matrix: NDArray[np.float64] | None = None
    target_index: NDArray[np.int64] | None = None

    @property
    def env(self) -> str:
        """The environment's name (the figures' panel)."""
        return self.env_name

    @property
    def estimator(self) -> str:
        """``iir``, ``none``, ``kalman``, or ``broyden`` (the Broyden Jacobian)."""
        return "broyden" if self.config.jacobian == "broyden" else self.config.estimator

    @property
    def seed(self) -> int:
        """The simulator's seed."""
        return self.config.seed

    @property
    def label(self) -> str:
        """Legend label: ``alpha = 0.95`` for the paper's IIR, else the estimator name too."""
        if self.estimator == "iir":
            return f"alpha = {self.alpha:g}"
        if self.estimator == "none":
            return "none (alpha = 1)"
        if self.estimator in CORRECTION_NAMES:  # no alpha: they correct gain too
            return self.estimator
        return f"{self.estimator} (alpha = {self.alpha:g})"

    @property
    def theta_hat_deg(self) -> NDArray[np.float64]:
        """``theta_hat`` per frame, degrees, shape (T,)."""
        return np.degrees(self.theta_hat_rad)

    @property
    def true_correction_deg(self) -> NDArray[np.float64]:
        """What ``theta_hat`` should reach, ``wrap(-psi)``, degrees, shape (T,)."""
        return np.degrees(wrap_angle(-self.true_roll_rad))

    @property
    def true_rotation_rad(self) -> NDArray[np.float64]:
        """Rotation ``phi`` of the polar decomposition of the probed ``M`` per frame, (T,).

        The correction an estimator should reach is ``-phi`` (NaN before a probe).
        """
        out = np.full(self.n_frames, np.nan)
        for k, m in enumerate(() if self.true_matrix is None else self.true_matrix):
            if np.all(np.isfinite(m)):
                out[k] = polar_parts(m)[0]
        return out

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.t_s.shape[0])

    @property
    def true_distance_px(self) -> NDArray[np.float64]:
        """``|true target - centre|`` per frame, shape (T,)."""
        return np.linalg.norm(self.true_target_px - self.centre_px, axis=1)

    @property
    def ms_per_frame(self) -> float:
        """Mean wall-clock cost of one frame, ms."""
        return 1e3 * self.wall_s / max(self.n_frames, 1)

    def stage_ms_per_frame(self) -> dict[str, float]:
        """Mean wall-clock cost of each stage per frame, ms."""
        return {k: 1e3 * v / max(self.n_frames, 1) for k, v in self.stage_s.items()}


def _effective_alpha(estimator: OrientationEstimator) -> float:
    params = estimator.params
    if isinstance(estimator, KalmanEstimator):
        return 1.0 - kalman_steady_state(params.sigma_w_rad, params.sigma_v_rad)[1]
    return float(getattr(params, "alpha", 1.0))


def _jacobian(cfg: TrialConfig, env: Environment) -> JacobianProvider:
    depth = env.fixture_distance_mm if cfg.model_depth_mm is None else cfg.model_depth_mm
    camera, section = env.pinhole_camera, env.section
    if cfg.jacobian == "broyden":
        initial = image_jacobian(np.zeros(section.n_tendons), section, camera, depth_mm=depth)
        return BroydenJacobian(initial, eta=cfg.broyden_eta)
    return ModelJacobian(section, camera, depth)


def _controller_config(cfg: TrialConfig, env: Environment) -> ControllerConfig:
    """The configured controller, or the environment's limits and frame period."""
    return controller_for(env) if cfg.controller is None else cfg.controller


class Trial:
    """One trial being run: the loop, the simulator and every period so far.

    :attr:`steps` keeps every period's :class:`~continuum_servo.loop.LoopStep` without
    its frame (``frame=None``); the frame goes to ``on_frame`` while its period runs.

    :func:`run_trial` is ``Trial(config).run(on_frame)``; a caller that may be
    interrupted (the study, on Ctrl-C or SIGTERM) keeps the :class:`Trial` and takes
    :meth:`record` of the periods that ran.

    Parameters
    ----------
    config : TrialConfig
    """

    def __init__(self, config: TrialConfig) -> None:
        env = config.environment()
        self.config, self.env = config, env
        self.estimator = config.make_estimator()
        controller = ServoController(
            _controller_config(config, env),
            _jacobian(config, env),
            self.estimator,
            camera=env.pinhole_camera,
        )
        self.target: Any = make_target(config.target, env.scene.marker, seed=config.seed)
        if config.task == "sequence":
            n_targets = 1 + len(env.scene.sequence_offsets_px)
            self.target = SequenceTarget(n_targets, config.dwell_s, env.scene.marker_id)
        self.loop = ServoLoop(controller, self.target, config.loop)
        motion = parse_motion(config.motion).offset_px if config.task == "track" else None
        # no reset here: run() resets with the trial's seed first (two renders fewer)
        self.sim = FaultyCatheter(
            SimulatedCatheter(env, seed=config.seed, motion=motion, reset_now=False),
            env.faults,
            seed=config.seed,
            reset_now=False,
        )
        self.n_frames = max(1, round(config.seconds * env.camera.fps))
        self.steps: list[LoopStep] = []
        self.truths: list[FrameTruth] = []
        self.wall_s = 0.0
        self.render_s = 0.0

    @property
    def last_probe_frame(self) -> int:
        """The last frame on which the plant's ``M`` is probed (0 without probes).

        The probe at frame ``k`` reads the plant's state and changes nothing
        (:func:`~continuum_servo.sim.truth.probe_true_matrix` steps a copy), so a trial
        that needs only the final truth (a sweep's row) can probe from here on alone.
        """
        every = self.config.truth_every_frames
        return (self.n_frames - 1) // every * every if every else 0

    def run(
        self,
        on_frame: FrameCallback | None = None,
        *,
        stop: Callable[[], bool] | None = None,
        truth_from_frame: int = 0,
    ) -> TrialRecord:
        """Run every period (see :func:`run_trial`); returns :meth:`record`.

        ``stop()`` (e.g. :func:`continuum_servo.signals.stop_on_signals`'s) is asked after
        each period's ``on_frame``: True ends the trial there, at a period boundary, so
        that the record and whatever ``on_frame`` wrote hold the same periods.
        ``truth_from_frame`` skips the probes of the true ``M`` before that frame (their
        rows hold NaN, and no signal of the loop changes): :attr:`last_probe_frame` keeps
        only the last probe, which is all that the summary's final truth reads.
        """
        sim, clock = self.sim, time.perf_counter
        q = np.zeros(self.env.section.n_tendons)
        start = clock()
        try:
            delivery = sim.reset_delivery(seed=self.config.seed)
            self.render_s += clock() - start
            every = self.config.truth_every_frames
            true_m: NDArray[np.float64] | None = None
            true_polar: tuple[float, float, float] | None = None
            for k in range(self.n_frames):
                step = self.loop.step(sim.t_s, delivery, q)
                q = step.q_setpoint_mm
                _patch_truth(self.target, sim)
                if isinstance(self.target, SequenceTarget):  # the truth follows the task
                    sim.sim.set_target_marker(self.target.index_at(step.t_s))
                if every and k % every == 0 and k >= truth_from_frame:
                    jac = self.loop.controller.jacobian.matrix(q, step.target_px)
                    true_m = probe_true_matrix(sim.sim, jac)
                    # once per probe, not once per logged frame (step_row reads them);
                    # a non-finite M is left to step_row, as before
                    true_polar = None
                    if true_m is not None and all_finite(true_m):
                        true_polar = polar_parts(true_m)
                truth = FrameTruth(
                    true_roll_rad=sim.true_roll_rad,
                    true_target_px=sim.target_px(),
                    q_motor_mm=np.asarray(sim.q_motor_mm, dtype=np.float64),  # a copy already
                    faults="+".join(sim.active),
                    true_matrix=true_m,
                    true_polar=true_polar,
                )
                # kept without its frame: a 70 s trial's frames would hold 320 MB (960 in
                # colour), and the fresh pages of each new frame cost the kernel time
                self.steps.append(step.without_frame())
                self.truths.append(truth)
                if on_frame is not None:
                    on_frame(step, truth)
                if stop is not None and stop():
                    break
                if k + 1 < self.n_frames:
                    t_render = clock()
                    delivery = sim.step_delivery(q)
                    self.render_s += clock() - t_render
        finally:
            self.wall_s += clock() - start
        return self.record()

    def _target_index(self, t_s: float) -> int:
        """The task's active target at ``t_s`` (its schedule, also on held periods)."""
        return self.target.index_at(t_s) if isinstance(self.target, SequenceTarget) else 0

    def frame_of(self, step: LoopStep) -> NDArray[np.uint8]:
        """The period's frame as a camera image: what arrived, or black if none did."""
        frame = step.frame
        if isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim in (2, 3):
            return frame
        return np.zeros(self.sim.frame_shape, np.uint8)

    def record(self) -> TrialRecord:
        """The :class:`TrialRecord` of the periods run so far."""
        steps, truths = self.steps, self.truths
        camera = self.env.pinhole_camera
        centre = camera.centre_px
        target = _stack([s.target_px for s in steps], 2)
        return TrialRecord(
            config=self.config,
            env_name=self.env.name,
            alpha=_effective_alpha(self.estimator),
            centre_px=centre,
            t_s=np.array([s.t_s for s in steps], dtype=np.float64),
            target_px=target,
            distance_px=np.linalg.norm(target - centre, axis=1),
            true_target_px=_stack([t.true_target_px for t in truths], 2),
            theta_hat_rad=np.array([s.theta_hat_rad for s in steps], dtype=np.float64),
            theta_meas_rad=_stack([s.theta_meas_rad for s in steps], None),
            flow_px=_stack([s.motion.flow for s in steps], 2),
            flow_valid=np.array([s.motion.valid for s in steps], dtype=bool),
            flow_quality=np.array([s.motion.quality for s in steps], dtype=np.float64),
            command_px=_stack([s.command_px for s in steps], 2),
            q_setpoint_mm=_stack([s.q_setpoint_mm for s in steps], self.env.section.n_tendons),
            q_motor_mm=_stack([t.q_motor_mm for t in truths], self.env.section.n_tendons),
            true_roll_rad=np.array([t.true_roll_rad for t in truths], dtype=np.float64),
            held=np.array([s.held for s in steps], dtype=bool),
            reason=tuple(s.reason for s in steps),
            faults=tuple(t.faults for t in truths),
            wall_s=self.wall_s,
            stage_s={"render": self.render_s, **self.loop.stage_s},
            scale_hat=np.array([s.output.scale_hat for s in steps], dtype=np.float64),
            anisotropy_hat=np.array([s.output.anisotropy_hat for s in steps], dtype=np.float64),
            true_matrix=np.array(
                [_nan_if_none(t.true_matrix, (2, 2)) for t in truths], dtype=np.float64
            ).reshape(-1, 2, 2),
            target_index=np.array([self._target_index(s.t_s) for s in steps], dtype=np.int64),
            image_size_px=(camera.width_px, camera.height_px),
        )


def _nan_if_none(value: NDArray[np.float64] | None, shape: tuple[int, ...]) -> Any:
    return np.full(shape, np.nan) if value is None else value


def _stack(values: list[Any], width: int | None) -> NDArray[np.float64]:
    """Rows of ``values`` as a float array, shape (T, width) or (T,); None -> NaN."""
    shape = () if width is None else (width,)
    rows = [np.full(shape, np.nan) if v is None else v for v in values]
    return np.array(rows, dtype=np.float64).reshape(len(rows), *shape)


def check_target(config: TrialConfig) -> None:
    """Take a patch target's template from the trial's first frame, so a bad one fails early.

    Raises
    ------
    InputError
        The patch leaves the image, is too small or featureless (naming ``--target``).
    """
    if not parse_target(config.target).is_patch:
        return
    env = config.environment()
    frame = SimulatedCatheter(env, seed=config.seed).reset(seed=config.seed)
    make_target(config.target, env.scene.marker, seed=config.seed).locate(frame, 0.0)


def _patch_truth(target: object, sim: FaultyCatheter) -> None:
    """Once a patch target has its template, make the fixture point under it the truth."""
    if isinstance(target, PatchTracker) and target.centre_px is not None:
        if not sim.sim.has_target_point:
            sim.sim.set_target_point(target.centre_px, target.spec.size_px)


def run_trial(config: TrialConfig, on_frame: FrameCallback | None = None) -> TrialRecord:
    """Run one closed-loop trial on rendered frames and record every frame.

    Per camera period ``k``: the project's one loop (:class:`~continuum_servo.loop.
    ServoLoop`) admits what the camera delivered through the safety gate, detects the
    marker (searching around the last detection first), tracks features, and lets the
    controller step (it learns from the flow, then commands); the set-points go to the
    simulator, which renders frame ``k + 1``. The first frame gives no motion, so the
    controller holds on it.

    Parameters
    ----------
    config : TrialConfig
    on_frame : callable, optional
        ``on_frame(step, truth)`` after each period (a CSV log, a video writer), see
        :data:`FrameCallback`.

    Returns
    -------
    TrialRecord
    """
    return Trial(config).run(on_frame)
