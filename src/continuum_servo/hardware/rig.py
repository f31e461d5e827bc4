"""The nominal model of a rig (``--rig`` TOML file): what the controller assumes."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field

from continuum_servo.camera import PinholeCamera
from continuum_servo.config import FrozenModel, load_toml, model_from_mapping
from continuum_servo.control import ControllerConfig
from continuum_servo.hardware.dynamixel import DynamixelRig
from continuum_servo.kinematics import TendonSection
from continuum_servo.loop import RIG_LOOP_CONFIG, LoopConfig
from continuum_servo.safety import SafetyConfig
from continuum_servo.vision import TrackerConfig

if TYPE_CHECKING:
    from continuum_servo.sim import Environment

__all__ = ["RigConfig", "controller_for", "load_rig", "rig_from_environment"]


class RigConfig(FrozenModel):
    """The nominal model of a rig: what the controller assumes (loadable from TOML).

    The defaults are the simulator's default robot and camera, so ``servo`` against
    ``fake-robot`` needs no file.

    Parameters
    ----------
    length_mm, tendon_radius_mm, n_tendons : float, float, int
        Bending section (constant-curvature model).
    hfov_deg : float
        Endoscope horizontal field of view; the image size comes from the frames.
    k1 : float
        Radial distortion of the endoscope (:class:`~continuum_servo.camera.PinholeCamera`).
    depth_mm : float
        Nominal distance of the scene along the optical axis, mm.
    marker : {"aruco", "dot"}
        Target marker detector.
    controller : ControllerConfig
        Gains and tendon limits (mm, mm/s) of the controller; ``dt_s`` is the frame period.
    tracker : TrackerConfig
        Default :data:`~continuum_servo.loop.RIG_LOOP_CONFIG`'s (which says why it is
        not the simulated trial's).
    safety : SafetyConfig
        Frame gate and watchdog; default a 0.5 s watchdog (``RIG_LOOP_CONFIG``).
    dynamixel : DynamixelRig or None
        Which Dynamixel motor drives which tendon (``--robot dynamixel://...``);
        None: tendon ``i`` on the URL's ``ids[i]``.
    """

    length_mm: float = Field(20.0, gt=0.0, allow_inf_nan=False)
    tendon_radius_mm: float = Field(0.8, gt=0.0, allow_inf_nan=False)
    n_tendons: int = Field(4, ge=3, le=16)
    hfov_deg: float = Field(100.0, gt=1.0, lt=170.0)
    k1: float = Field(0.0, allow_inf_nan=False)
    depth_mm: float = Field(15.0, gt=0.0, allow_inf_nan=False)
    marker: Literal["aruco", "dot"] = "aruco"
    controller: ControllerConfig = ControllerConfig(q_limit_mm=1.0, rate_limit_mm_s=4.0)
    tracker: TrackerConfig = RIG_LOOP_CONFIG.tracker
    safety: SafetyConfig = RIG_LOOP_CONFIG.safety
    dynamixel: DynamixelRig | None = None

    @property
    def section(self) -> TendonSection:
        """The nominal :class:`TendonSection`."""
        return TendonSection(self.length_mm, self.tendon_radius_mm, self.n_tendons)

    @property
    def loop(self) -> LoopConfig:
        """The :class:`~continuum_servo.loop.LoopConfig` (tracker, safety) of the rig."""
        return LoopConfig(tracker=self.tracker, safety=self.safety)

    def camera(self, width_px: int, height_px: int) -> PinholeCamera:
        """The nominal camera for frames of this size."""
        return PinholeCamera(width_px, height_px, self.hfov_deg, self.k1)


def load_rig(path: str | None) -> RigConfig:
    """The rig file's :class:`RigConfig`, or the defaults for ``None``; errors name the file."""
    if path is None:
        return RigConfig()
    return model_from_mapping(RigConfig, load_toml(path), str(path))


def controller_for(env: Environment) -> ControllerConfig:
    """The controller defaults with the environment's tendon limits and frame period."""
    return ControllerConfig(
        q_limit_mm=env.robot.q_limit_mm,
        rate_limit_mm_s=env.robot.rate_limit_mm_s,
        dt_s=1.0 / env.camera.fps,
    )


def rig_from_environment(
    env: Environment, *, loop: LoopConfig | None = None, depth_mm: float | None = None
) -> RigConfig:
    """The rig a simulator environment is: its nominal model, limits and frame period.

    What :func:`~continuum_servo.experiments.trial.run_trial` assumes about ``env``, as a
    :class:`RigConfig`, so the rig path can be run against the simulator (``fake-robot``)
    with exactly the trial's controller.

    Parameters
    ----------
    env : Environment
    loop : LoopConfig, optional
        Tracker and safety; default :data:`~continuum_servo.loop.RIG_LOOP_CONFIG`.
    depth_mm : float, optional
        Nominal scene depth; default the fixture distance.
    """
    loop = RIG_LOOP_CONFIG if loop is None else loop
    section, camera = env.section, env.pinhole_camera
    return RigConfig(
        length_mm=section.length_mm,
        tendon_radius_mm=section.tendon_radius_mm,
        n_tendons=section.n_tendons,
        hfov_deg=camera.hfov_deg,
        k1=camera.k1,
        depth_mm=env.fixture_distance_mm if depth_mm is None else depth_mm,
        marker=env.scene.marker,
        controller=controller_for(env),
        tracker=loop.tracker,
        safety=loop.safety,
    )
