"""The one per-frame pipeline: safety gate -> target -> tracking -> controller step.

:class:`ServoLoop` is what every closed loop of the project runs once per camera period:
the simulated trial (:func:`~continuum_servo.experiments.trial.run_trial`), the rig
(:func:`~continuum_servo.hardware.servo.run_servo`) and teleoperation. Per period, in
order:

1. the :class:`~continuum_servo.safety.SafetyMonitor` judges what arrived (a
   ``(timestamp_s, frame)`` pair, or None); after a gap longer than the watchdog's
   timeout the tracker and the target provider restart;
2. a :class:`TargetProvider` says where the target is in the frame (:class:`TargetFix`;
   the marker detectors through :class:`MarkerTarget`, the patch tracker
   (:class:`~continuum_servo.vision.patch.PatchTracker`, ``--target patch:...``; see
   :func:`make_target`), an operator's virtual target in teleoperation, task schedules);
3. the :class:`~continuum_servo.vision.FeatureTracker` measures the image motion;
4. the :class:`~continuum_servo.control.ServoController` learns from the motion and
   steps (or holds).

A period the gate rejects, or one the caller holds (robot lost), is held with
:func:`~continuum_servo.safety.hold_without_frame`: the set-points stay, nothing is
learnt, and the last command is forgotten so that no later flow is paired with it. The
rig path used to call ``controller.reset()`` there instead; the controller state after
both is the same, and the loop now also returns the hold as a full :class:`LoopStep`.

Every signal of the period lands in one :class:`LoopStep` (internal units: s, px, mm,
rad); :func:`continuum_servo.logs.step_row` turns it into the log row of every CSV and
event the project writes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from continuum_servo.config import FrozenModel
from continuum_servo.control import ControlOutput, ServoController
from continuum_servo.safety import Admission, SafetyConfig, SafetyMonitor, hold_without_frame
from continuum_servo.vision import FeatureTracker, ImageMotion, TrackerConfig, make_marker_detector
from continuum_servo.vision.markers import MarkerDetector, MarkerSearch
from continuum_servo.vision.motion import invalid_motion
from continuum_servo.vision.patch import PatchTracker, parse_target
from continuum_servo.vision.target import TargetFix

__all__ = [
    "RIG_LOOP_CONFIG",
    "STAGES",
    "LoopConfig",
    "LoopStep",
    "MarkerTarget",
    "ServoLoop",
    "TargetFix",
    "TargetProvider",
    "make_target",
]

STAGES = ("safety", "detect", "track", "control")
"""The stages of :meth:`ServoLoop.step` whose wall-clock cost is measured."""

_LOST = TargetFix.lost()  # immutable: every held period shares it


class TargetProvider(Protocol):
    """Where the controller should drive from, frame by frame."""

    def locate(self, frame: NDArray[np.uint8], t_s: float) -> TargetFix:
        """The target in ``frame`` (uint8 ``(H, W)`` or ``(H, W, 3)``) captured at ``t_s``."""
        ...

    def reset(self) -> None:
        """Forget what the last frames showed (tracking restarts after a gap)."""
        ...


class MarkerTarget:
    """A marker detector as a :class:`TargetProvider`, searching near the last fix first.

    The search across frames is a :class:`~continuum_servo.vision.MarkerSearch` (cheaper
    whole-frame searches while the marker stays lost, a full one every tenth lost frame).

    Parameters
    ----------
    detector : MarkerDetector or str
        A detector, or its name for :func:`~continuum_servo.vision.make_marker_detector`
        (``"aruco"``, ``"dot"``).
    """

    def __init__(self, detector: MarkerDetector | str) -> None:
        self.detector = make_marker_detector(detector) if isinstance(detector, str) else detector
        self._search = MarkerSearch(self.detector)

    def locate(self, frame: NDArray[np.uint8], t_s: float) -> TargetFix:
        """Detect the marker (confidence 1 when found, a lost fix otherwise)."""
        found = self._search.find(frame)
        return TargetFix.lost() if found is None else TargetFix(found)

    def reset(self) -> None:
        """Search the whole next frame."""
        self._search.reset()


def make_target(target: str, marker: str = "aruco", *, seed: int = 0) -> TargetProvider:
    """The provider of a ``--target``: ``marker`` (the ``marker`` detector) or a patch.

    Parameters
    ----------
    target : str
        ``marker``, ``patch:X,Y[,SIZE]`` or ``patch:auto[,SIZE]``
        (:func:`~continuum_servo.vision.patch.parse_target`).
    marker : str
        The marker detector's kind for ``marker`` (``"aruco"``, ``"dot"``).
    seed : int
        Seed of ``patch:auto``'s choice.

    Raises
    ------
    InputError
        A malformed ``--target``.
    """
    spec = parse_target(target)
    return PatchTracker(spec, seed=seed) if spec.is_patch else MarkerTarget(marker)


class LoopConfig(FrozenModel):
    """What the loop itself needs besides the controller: tracker and safety thresholds.

    The defaults are the simulated trial's (:class:`~continuum_servo.experiments.trial.
    TrialConfig`): up to 150 corners, an 11 px LK window on 2 pyramid levels, one LK
    call per frame (no forward-backward check), and a 0.25 s watchdog on the loop's
    clock. The rig keeps :data:`RIG_LOOP_CONFIG`; why the two differ is said there.

    Parameters
    ----------
    tracker : TrackerConfig
    safety : SafetyConfig
    """

    tracker: TrackerConfig = TrackerConfig(
        max_features=150, min_tracks=75, window_px=11, pyramid_levels=2, fb_check=None
    )
    safety: SafetyConfig = SafetyConfig()


RIG_LOOP_CONFIG = LoopConfig(tracker=TrackerConfig(), safety=SafetyConfig(frame_timeout_s=0.5))
"""The rig's loop: the tracker's own defaults (100 corners, 21 px window, 3 levels) and a
0.5 s watchdog. A real endoscope's motion includes what the controller did not command
(hand, breathing, cable drag), which the larger window and deeper pyramid follow, and
its frames arrive with USB and network latency on the monotonic clock, so a 0.25 s gap
is not yet a fault. The simulator's motion is only the commanded one (below ~5 px per
frame) and its clock is exact, and the smaller tracker keeps the paper's reproduction
within its time budget (TrialConfig's docstring has the measured cost and accuracy)."""


@dataclass(frozen=True)
class LoopStep:
    """Every signal of one camera period, in internal units.

    Attributes
    ----------
    k : int
        Period index from 0.
    t_s : float
        Time of the period on the log's time base, s (simulated time in a trial, the
        frame's time on the rig).
    now_s : float
        The watchdog's clock at the period (equal to ``t_s`` unless the caller gave one).
    frame_t_s : float or None
        Timestamp the frame arrived with (None: nothing arrived).
    frame : object
        What arrived (normally uint8 ``(H, W)`` or ``(H, W, 3)``; anything when the gate
        rejected it as malformed), None if nothing did.
    admission : Admission
        The safety monitor's verdict (``accepted``, ``reason``, ``resumed``).
    target : TargetFix
        Where the target was (lost when the frame was rejected or the caller held).
    motion : ImageMotion
        The tracker's measurement over the interval ending at this frame (invalid when
        the frame was rejected).
    output : ControlOutput
        What the controller decided: set-points, command, ``theta_hat``, hold and reason.
    centre_px : ndarray, shape (2,)
        The controller's set-point in the image.
    stage_s : mapping of str to float
        Wall-clock seconds spent in each of :data:`STAGES` on this period.
    """

    k: int
    t_s: float
    now_s: float
    frame_t_s: float | None
    frame: object
    admission: Admission
    target: TargetFix
    motion: ImageMotion
    output: ControlOutput
    centre_px: NDArray[np.float64]
    stage_s: Mapping[str, float] = field(default_factory=dict)

    def without_frame(self) -> LoopStep:
        """This period without its frame (``frame=None``), what a trial keeps.

        ``dataclasses.replace``'s result, at a tenth of its cost: the fields are copied
        as they are, none re-validated (there is no validation to repeat).
        """
        twin = object.__new__(LoopStep)
        twin.__dict__.update(self.__dict__)
        twin.__dict__["frame"] = None
        return twin

    @property
    def target_px(self) -> NDArray[np.float64] | None:
        """The target, (2,) px, or None when lost."""
        return self.target.px

    @property
    def distance_px(self) -> float | None:
        """``|target - centre|`` px, None when lost."""
        px = self.target.px
        return None if px is None else math.hypot(*(px - self.centre_px))

    @property
    def q_setpoint_mm(self) -> NDArray[np.float64]:
        """Set-points after this period, (n,) mm."""
        return self.output.q_setpoint_mm

    @property
    def command_px(self) -> NDArray[np.float64]:
        """``c = J dq`` sent after this period, (2,) px (zeros when held)."""
        return self.output.command_px

    @property
    def theta_hat_rad(self) -> float:
        """Correction used on this period, rad."""
        return self.output.theta_hat_rad

    @property
    def theta_meas_rad(self) -> float | None:
        """Measurement accepted on this period, rad (None if none)."""
        return self.output.theta_meas_rad

    @property
    def held(self) -> bool:
        """Whether the set-points stayed."""
        return self.output.held

    @property
    def reason(self) -> str:
        """``moving``, or why it held (the gate's reason, the caller's, or the controller's)."""
        return self.output.reason


class ServoLoop:
    """The per-frame pipeline (module docstring); one :meth:`step` per camera period.

    Parameters
    ----------
    controller : ServoController
    target : TargetProvider
        Where to drive from (:class:`MarkerTarget` for the visual servo task).
    config : LoopConfig, optional
        Tracker and safety thresholds; default :class:`LoopConfig`.

    Attributes
    ----------
    tracker : FeatureTracker
    monitor : SafetyMonitor
    stage_s : dict of str to float
        Wall-clock seconds spent in each of :data:`STAGES` over all periods so far.
    """

    def __init__(
        self,
        controller: ServoController,
        target: TargetProvider,
        config: LoopConfig | None = None,
    ) -> None:
        self.config = LoopConfig() if config is None else config
        self.controller = controller
        self.target = target
        self.tracker = FeatureTracker(self.config.tracker)
        self.monitor = SafetyMonitor(self.config.safety)
        self.k = 0
        self.stage_s: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    def step(
        self,
        t_s: float,
        delivery: tuple[float, object] | None,
        q_now_mm: NDArray[np.float64],
        *,
        now_s: float | None = None,
        hold: str | None = None,
    ) -> LoopStep:
        """Run one camera period.

        Parameters
        ----------
        t_s : float
            Time of the period on the log's time base, s.
        delivery : (float, ndarray) or None
            ``(timestamp_s, frame)`` as delivered, or None when nothing arrived.
        q_now_mm : ndarray, shape (n,)
            Set-points applied now (the last output, or what the robot holds).
        now_s : float, optional
            The watchdog's clock (default ``t_s``); the rig in real time passes
            ``time.monotonic()``.
        hold : str, optional
            Hold this period with this reason whatever the frame shows (``robot_lost``);
            an accepted frame is still tracked, so the next flow is fresh.

        Returns
        -------
        LoopStep
        """
        clock = time.perf_counter
        now = t_s if now_s is None else now_s
        start = clock()
        verdict = self.monitor.admit(now, delivery)
        t_gate = clock()
        fix, motion = _LOST, None
        t_fix = t_gate
        if verdict.accepted:
            assert delivery is not None
            frame = delivery[1]
            if verdict.resumed:  # the last accepted frame is too old to track from
                self.tracker.reset()
                self.target.reset()
            if hold is None:
                fix = self.target.locate(frame, t_s)  # type: ignore[arg-type]
            t_fix = clock()
            # the gate's contrast of the same rows (the tracker's texture check needs it),
            # and its kept copy of the frame, which the tracker keeps without a copy
            kept = verdict.kept_frame
            motion = self.tracker.update(
                frame if kept is None else kept,  # type: ignore[arg-type]
                contrast=verdict.contrast,
                owned=kept is not None,
            )
        t_track = clock()
        if motion is not None and hold is None:
            out = self.controller.step(fix.px, motion, q_now_mm)
        else:
            out = hold_without_frame(self.controller, q_now_mm, hold or verdict.reason)
        end = clock()
        stage = dict(
            zip(
                STAGES,
                (t_gate - start, t_fix - t_gate, t_track - t_fix, end - t_track),
                strict=True,
            )
        )
        for name, cost in stage.items():
            self.stage_s[name] += cost
        result = LoopStep(
            k=self.k,
            t_s=float(t_s),
            now_s=float(now),
            frame_t_s=None if delivery is None else _timestamp(delivery[0]),
            frame=None if delivery is None else delivery[1],
            admission=verdict,
            target=fix,
            motion=motion if motion is not None else invalid_motion(hold or verdict.reason),
            output=out,
            centre_px=self.controller.centre_px,
            stage_s=stage,
        )
        self.k += 1
        return result


def _timestamp(value: object) -> float:
    """A delivered timestamp as a float (NaN for one the gate found unreadable)."""
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
