"""Environments: a tortuous path (its bends) and the effects it has on the catheter.

An environment file describes the path by its bends (angle, radius). The effects the
controller has to live with are *derived* from those bends through the physical model
below (docs/simulator.md explains each one), and every effect can be overridden by an
explicit key:

- actuation roll ``psi``: ``roll_deg = base_roll + roll_per_bend * sum|theta_j|``
  (torsion picked up in the bends), creeping at
  ``roll_drift = creep * sum|theta_j| * (r_shaft / R_j)`` (viscoelastic relaxation of the
  jacket, driven by its bending strain ``r_shaft / R``);
- capstan friction: tendon gain ``exp(-mu * (W_0 + k_g sum|theta_j|))``, with ``k_g = 1``
  (the tip's displacement follows the tension through the total wrap
  ``W = W_0 + sum|theta_j|``) in the published table;
- backlash ``b_0 + 2 c W`` (a tendon crosses its lumen's clearance ``c`` on every reversal,
  which changes its path length by ``2 c`` per radian of wrap);
- hysteresis ``h_per_loss * (1 - exp(-mu W))`` (the tension lost to friction, times the
  tendon's compliance, is the stretch to reverse before the tip follows fully);
- per-tendon backlash spread: each tendon's backlash and hysteresis scaled by a seeded
  factor in ``[1 - s, 1 + s]`` (lumens and terminations are never identical);
- motor hunting: each motor's PD loop with Coulomb friction hunts about its set-point
  (stationary std ``h_m``, correlation time ``tau_h``); the taut tendon passes it to the
  tip elastically, times the capstan gain;
- LED flicker: the light ring's output changes from frame to frame (relative std ``f``).

All the coefficients sit in one table, :data:`PHYSICS`, so they are easy to tune; the
presets use it. :data:`PHYSICS_FIT` is the same model re-fitted to the physics plant's
measurements (docs/physics.md), used by an environment with ``effects_fit = "physics"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationInfo, field_validator, model_validator

from continuum_servo.camera import PinholeCamera
from continuum_servo.config import FrozenModel, load_toml, model_from_mapping
from continuum_servo.errors import InputError
from continuum_servo.kinematics import TendonSection
from continuum_servo.sim.fault_config import FaultConfig
from continuum_servo.sim.physics.config import PhysicsConfig

__all__ = [
    "PHYSICS",
    "PHYSICS_FIT",
    "PRESETS",
    "Bend",
    "CameraConfig",
    "Effects",
    "Environment",
    "FrictionConfig",
    "PathPhysics",
    "RobotConfig",
    "SceneConfig",
    "load_environment",
    "read_texture",
]


@dataclass(frozen=True)
class PathPhysics:
    """Coefficients of the path model: the one table to tune the presets by.

    Attributes
    ----------
    base_roll_deg : float
        Roll present without any bend: the endoscope is mounted on the tip with an
        unknown roll relative to the tendon lumens, and the distal section is pre-twisted.
    roll_per_bend_deg_per_deg : float
        Torsion picked up per degree of bend: tendon tension in a curved lumen that is not
        in the bend plane presses the shaft sideways, and the wall friction holds the twist.
    creep_deg_per_s : float
        Roll creep per unit of ``sum|theta_j| * r_shaft / R_j`` (rad): the polymer jacket
        relaxes at a rate set by its bending strain ``r_shaft / R``.
    shaft_radius_mm : float
        Outer radius of the catheter (2.2 mm diameter).
    mu : float
        Coulomb friction coefficient of steel tendon in its lumen (capstan law).
    displacement_wrap_per_bend : float
        ``k_g``: the fraction of the bends' wrap that costs the tip displacement (the
        gain ``exp(-mu (W_0 + k_g sum|theta_j|))``). 1 when the displacement follows the
        tension (a tendon far more compliant than the section); the tension's loss, which
        sets the hysteresis, always takes the whole wrap ``W``.
    residual_wrap_deg : float
        Wrap of a "straight" path: a 1 m shaft is never perfectly straight.
    backlash_base_mm : float
        Slack in the drive (pulley, termination) in a straight path.
    lumen_clearance_mm : float
        Radial clearance ``c`` of a tendon in its lumen; a reversal moves it across.
    hysteresis_per_loss_mm : float
        Tendon stretch per unit of relative tension lost to friction (tension times the
        compliance of 1 m of 0.1 mm steel wire, about 2 N * 0.06 mm/N).
    noise_std : float
        Sensor noise of the endoscope, grey levels (of 255).
    backlash_spread : float
        Half-range ``s`` of the per-tendon factor ``U[1 - s, 1 + s]`` on backlash and
        hysteresis: lumen clearances and crimped terminations vary from tendon to tendon.
    hunting_mm : float
        Stationary std of each motor's hunting about its set-point: a PD loop against
        Coulomb friction in the gearbox cannot settle closer than the friction over the
        proportional gain, and the asynchronous kHz loop looks random at 30 fps.
    hunting_tau_s : float
        Correlation time of the hunting (a few periods of the PD loop's limit cycle).
    flicker_std : float
        Relative std of the LED ring's light from frame to frame (PWM dimming beating
        with the sensor's exposure, the auto-exposure's gain steps).
    """

    base_roll_deg: float = 60.0
    roll_per_bend_deg_per_deg: float = 20.0 / 90.0
    creep_deg_per_s: float = 1.0
    shaft_radius_mm: float = 1.1
    mu: float = 0.2
    displacement_wrap_per_bend: float = 1.0
    residual_wrap_deg: float = 20.0
    backlash_base_mm: float = 0.01
    lumen_clearance_mm: float = 0.015
    hysteresis_per_loss_mm: float = 0.12
    noise_std: float = 3.0
    backlash_spread: float = 0.3
    hunting_mm: float = 0.002
    hunting_tau_s: float = 0.01
    flicker_std: float = 0.01


PHYSICS = PathPhysics()
"""The published coefficients: the presets and every environment by default."""

PHYSICS_FIT = replace(
    PHYSICS,
    roll_per_bend_deg_per_deg=0.0,
    displacement_wrap_per_bend=0.0,
    backlash_base_mm=0.0,
    lumen_clearance_mm=0.005,
    hysteresis_per_loss_mm=0.02,
)
"""The path model re-fitted to the physics plant (tendons in coil sheaths, position
control; ``benchmarks/effects_fit.py`` on session 9's plant, the coil sheath's end spring
3e4 N/m, docs/physics.md): no roll from the bends (the rotation of ``M`` at rest is the
mount roll in every fixture), no displacement lost to the bends (the scale of ``M`` at
rest does not fall with them: 0.919, 0.929, 0.930 in no, one, two bends), and the loops'
widths and dead bands (a clearance backlash ``2 c W``, c = 0.005 mm, growing with the
wrap as the physics' loops do, and a small hysteresis). Creep, noise, hunting and
flicker are not what the physics plant models: unchanged. Used by ``effects_fit = "physics"``."""


class Bend(FrozenModel):
    """One bend of the path (a length of tubing bent to a circular arc)."""

    angle_deg: float = Field(gt=0.0, le=360.0, description="bend angle, degrees")
    radius_mm: float = Field(gt=0.0, le=10_000.0, description="bend radius, mm")


class FrictionConfig(FrozenModel):
    """Overrides of the tendon friction; ``None`` means derived from the bends."""

    mu: float | None = Field(default=None, ge=0.0, le=2.0)
    backlash_mm: float | None = Field(default=None, ge=0.0, le=2.0)
    hysteresis_mm: float | None = Field(default=None, ge=0.0, le=2.0)
    backlash_spread: float | None = Field(default=None, ge=0.0, le=0.9)


class SceneConfig(FrozenModel):
    """The test fixture in front of the tip."""

    fixture_distance_mm: float = Field(default=15.0, gt=1.0, le=200.0)
    texture: str = Field(default="generated", min_length=1)
    extent_mm: float = Field(default=120.0, gt=10.0, le=1000.0)
    px_per_mm: float = Field(default=12.0, gt=1.0, le=50.0)
    marker: Literal["aruco", "dot", "none"] = "aruco"  # none: markerless (patch targets)
    marker_id: int = Field(default=0, ge=0, le=49)
    marker_size_mm: float = Field(default=6.0, gt=0.5, le=50.0)
    marker_offset_px: tuple[float, float] | None = None
    marker_offset_min_px: float = Field(default=80.0, ge=0.0, le=1000.0)
    marker_offset_max_px: float = Field(default=130.0, ge=0.0, le=1000.0)
    # Further ArUco markers (ids marker_id + 1, + 2, ...) at these offsets from the image
    # centre in the view at rest: the sequence task's targets after the first.
    sequence_offsets_px: tuple[tuple[float, float], ...] = ()

    @model_validator(mode="after")
    def _offset_range(self) -> SceneConfig:
        if self.marker_offset_max_px < self.marker_offset_min_px:
            raise ValueError("marker_offset_max_px must be >= marker_offset_min_px")
        if self.sequence_offsets_px and self.marker != "aruco":
            raise ValueError("sequence_offsets_px needs marker = 'aruco'")
        if self.marker_id + len(self.sequence_offsets_px) > 49:
            raise ValueError("marker_id + len(sequence_offsets_px) must be <= 49")
        return self


class CameraConfig(FrozenModel):
    """The endoscope: pinhole intrinsics and image formation."""

    width_px: int = Field(default=400, ge=16, le=4096)
    height_px: int = Field(default=380, ge=16, le=4096)
    hfov_deg: float = Field(default=100.0, gt=10.0, lt=160.0)
    k1: float = Field(default=0.0, ge=-0.5, le=0.5)
    fps: float = Field(default=30.0, gt=0.0, le=1000.0)
    falloff_power: float = Field(default=3.0, ge=0.0, le=10.0)
    auto_exposure: bool = True
    exposure_s: float = Field(default=0.0, ge=0.0, le=1.0)
    blur_samples: int = Field(default=4, ge=2, le=32)
    border_level: int = Field(default=25, ge=0, le=255)
    flicker_std: float | None = Field(default=None, ge=0.0, le=0.2)
    jpeg_quality: int | None = Field(default=None, ge=1, le=100)

    @property
    def pinhole(self) -> PinholeCamera:
        """The :class:`PinholeCamera` (also the controller's nominal camera)."""
        return PinholeCamera(self.width_px, self.height_px, self.hfov_deg, self.k1)


class RobotConfig(FrozenModel):
    """The bending section and its motors."""

    length_mm: float = Field(default=20.0, gt=1.0, le=500.0)
    tendon_radius_mm: float = Field(default=0.8, gt=0.01, le=50.0)
    n_tendons: int = Field(default=4, ge=3, le=16)
    q_limit_mm: float = Field(default=1.0, gt=0.0, le=50.0)
    rate_limit_mm_s: float = Field(default=4.0, gt=0.0, le=1000.0)
    motor_tau_s: float = Field(default=0.03, ge=0.0, le=5.0)
    substeps: int = Field(default=10, ge=1, le=1000)
    hunting_mm: float | None = Field(default=None, ge=0.0, le=0.1)
    hunting_tau_s: float | None = Field(default=None, gt=0.0, le=1.0)

    @property
    def section(self) -> TendonSection:
        """The :class:`TendonSection` (also the controller's nominal model)."""
        return TendonSection(self.length_mm, self.tendon_radius_mm, self.n_tendons)


@dataclass(frozen=True)
class Effects:
    """Effective parameters of an environment (derived, or overridden by the file).

    Attributes
    ----------
    wrap_rad : float
        Total wrap angle ``W`` of the tendons in the path.
    roll_rad, roll_drift_rad_per_s : float
        Actuation roll ``psi(0)`` in (-pi, pi] and its creep rate.
    mu, gain : float
        Friction coefficient and capstan gain ``exp(-mu W)`` of the distal displacement.
    backlash_mm, hysteresis_mm : float
        Motor travel after a reversal before the tip starts to follow (backlash) and,
        beyond that, before it follows fully (hysteresis).
    anisotropy : float
        Relative gain difference ``a`` between the antagonistic pairs.
    noise_std : float
        Image noise, grey levels.
    backlash_spread : float
        Half-range of the seeded per-tendon factor on backlash and hysteresis.
    hunting_mm, hunting_tau_s : float
        Motor hunting: stationary std (at the motor) and correlation time.
    flicker_std : float
        Relative frame-to-frame std of the LED light.
    """

    wrap_rad: float
    roll_rad: float
    roll_drift_rad_per_s: float
    mu: float
    gain: float
    backlash_mm: float
    hysteresis_mm: float
    anisotropy: float
    noise_std: float
    backlash_spread: float
    hunting_mm: float
    hunting_tau_s: float
    flicker_std: float

    def summary(self) -> dict[str, str]:
        """The effects in user units (degrees), formatted for display."""
        return {
            "wrap": f"{math.degrees(self.wrap_rad):.0f} deg",
            "roll": f"{math.degrees(self.roll_rad):.1f} deg",
            "roll drift": f"{math.degrees(self.roll_drift_rad_per_s):.3f} deg/s",
            "mu": f"{self.mu:.3f}",
            "gain": f"{self.gain:.3f}",
            "backlash": f"{self.backlash_mm:.3f} mm",
            "hysteresis": f"{self.hysteresis_mm:.3f} mm",
            "anisotropy": f"{self.anisotropy:.3f}",
            "noise": f"{self.noise_std:.1f} grey levels",
            "spread": f"+-{100 * self.backlash_spread:.0f} % per tendon",
            "hunting": f"{1000 * self.hunting_mm:.1f} um, {1000 * self.hunting_tau_s:.0f} ms",
            "flicker": f"{100 * self.flicker_std:.1f} %",
        }


class Environment(FrozenModel):
    """A tortuous path, the scene at its exit, the endoscope and the robot.

    Effect keys left out (``None``) are derived from ``bends`` (see :attr:`effects`),
    through :data:`PHYSICS` or, with ``effects_fit = "physics"``, :data:`PHYSICS_FIT`.
    ``faults`` (none by default) are injected by
    :class:`~continuum_servo.sim.faults.FaultyCatheter` (docs/faults.md).
    """

    name: str = Field(default="custom", min_length=1)
    description: str = ""
    bends: tuple[Bend, ...] = ()
    roll_deg: float | None = Field(default=None, gt=-180.0, le=180.0)
    roll_drift_deg_per_s: float | None = Field(default=None, ge=-10.0, le=10.0)
    anisotropy: float = Field(default=0.0, ge=-0.9, le=0.9)
    noise_std: float | None = Field(default=None, ge=0.0, le=64.0)
    friction: FrictionConfig = FrictionConfig()
    camera: CameraConfig = CameraConfig()
    scene: SceneConfig = SceneConfig()
    robot: RobotConfig = RobotConfig()
    faults: FaultConfig = FaultConfig()
    plant: Literal["effects", "physics"] = "effects"
    physics: PhysicsConfig = PhysicsConfig()
    effects_fit: Literal["paper", "physics"] = "paper"

    @field_validator("faults")
    @classmethod
    def _slack_tendons_exist(cls, faults: FaultConfig, info: ValidationInfo) -> FaultConfig:
        """A slack tendon must be one of the robot's (docs/faults.md)."""
        robot = info.data.get("robot")
        if robot is None:  # the robot table failed validation: reported on its own
            return faults
        for slack in faults.slack:
            if slack.tendon >= robot.n_tendons:
                raise ValueError(
                    f"slack tendon {slack.tendon} does not exist (the robot has "
                    f"{robot.n_tendons} tendons, 0 to {robot.n_tendons - 1})"
                )
        return faults

    @field_validator("scene")
    @classmethod
    def _marker_on_fixture(cls, scene: SceneConfig, info: ValidationInfo) -> SceneConfig:
        """The marker (with its quiet zone) must lie on the fixture wherever it is placed."""
        camera = info.data.get("camera")
        if camera is None:  # the camera table failed validation: reported on its own
            return scene
        mm_per_px = scene.fixture_distance_mm / camera.pinhole.focal_px
        if scene.marker_offset_px is None:
            reach_px = scene.marker_offset_max_px
        else:
            reach_px = max(abs(scene.marker_offset_px[0]), abs(scene.marker_offset_px[1]))
        # Quiet zone: one module of six around the marker; one texel for rounding.
        reach_mm = reach_px * mm_per_px + 0.5 * scene.marker_size_mm * (1 + 2 / 6)
        if reach_mm + 1.0 / scene.px_per_mm > 0.5 * scene.extent_mm:
            raise ValueError(
                f"the marker reaches {reach_mm:.1f} mm from the centre, off the "
                f"{scene.extent_mm:g} mm fixture (reduce marker_offset_px or enlarge extent_mm)"
            )
        return scene

    @property
    def effects(self) -> Effects:
        """Effective parameters: explicit keys where given, else derived from the bends."""
        return derive_effects(self)

    @property
    def fixture_distance_mm(self) -> float:
        """Ground-truth depth of the fixture plane in front of the straight tip, mm."""
        return self.scene.fixture_distance_mm

    @property
    def pinhole_camera(self) -> PinholeCamera:
        """The camera the renderer uses; also the controller's nominal camera."""
        return self.camera.pinhole

    @property
    def section(self) -> TendonSection:
        """The bending section the plant uses; also the controller's nominal model."""
        return self.robot.section

    def with_plant(self, plant: str | None, *, source: str | None = None) -> Environment:
        """A copy simulated by ``plant`` (``effects`` or ``physics``; None: unchanged).

        The physics plant's tube, bore and step are checked here, before any trial starts
        (InputError naming ``source``, or else the field ``plant``).
        """
        if plant is None:
            return self
        if plant not in ("effects", "physics"):
            raise _bad_input(f"'{plant}' is not one of effects, physics", source, "plant")
        env = self.model_copy(update={"plant": plant})
        if plant == "physics":
            check_physics_input(env, source=source)
        return env

    def with_texture(self, texture: str | Path, *, source: str | None = None) -> Environment:
        """A copy that renders ``texture`` (an image file); unreadable: InputError naming it
        and ``source`` (or else the field ``texture``)."""
        path = str(texture)
        read_texture(path, source=source)
        return self.model_copy(update={"scene": self.scene.model_copy(update={"texture": path})})


def derive_effects(env: Environment, physics: PathPhysics | None = None) -> Effects:
    r"""Effects of the path's bends through the model of the module docstring.

    .. math::
        W = W_0 + \sum_j |\theta_j|, \quad
        g = e^{-\mu (W_0 + k_g \sum_j |\theta_j|)}, \quad
        \psi = \psi_0 + k_\psi \sum_j |\theta_j|, \quad
        \dot\psi = k_c \sum_j |\theta_j| \frac{r_s}{R_j}

    with backlash ``b_0 + 2 c W`` and hysteresis ``h (1 - e^{-mu W})`` (``h (1 - g)`` when
    ``k_g = 1``); backlash spread, motor hunting and LED flicker are properties of the
    robot and camera. ``physics``: the coefficients (default :data:`PHYSICS`, or
    :data:`PHYSICS_FIT` for ``env.effects_fit == "physics"``).
    """
    if physics is None:
        physics = PHYSICS_FIT if env.effects_fit == "physics" else PHYSICS
    bend_sum_rad = sum(math.radians(b.angle_deg) for b in env.bends)
    strain_sum_rad = sum(
        math.radians(b.angle_deg) * physics.shaft_radius_mm / b.radius_mm for b in env.bends
    )
    wrap_rad = math.radians(physics.residual_wrap_deg) + bend_sum_rad
    fr = env.friction
    mu = physics.mu if fr.mu is None else fr.mu
    residual_rad = math.radians(physics.residual_wrap_deg)
    gain = math.exp(-mu * (residual_rad + physics.displacement_wrap_per_bend * bend_sum_rad))
    backlash = (
        physics.backlash_base_mm + 2.0 * physics.lumen_clearance_mm * wrap_rad
        if fr.backlash_mm is None
        else fr.backlash_mm
    )
    hysteresis = (
        physics.hysteresis_per_loss_mm * (1.0 - math.exp(-mu * wrap_rad))
        if fr.hysteresis_mm is None
        else fr.hysteresis_mm
    )
    if env.roll_deg is None:
        roll_deg = physics.base_roll_deg + physics.roll_per_bend_deg_per_deg * math.degrees(
            bend_sum_rad
        )
        roll_deg = (roll_deg + 180.0) % 360.0 - 180.0
        roll_deg = 180.0 if roll_deg == -180.0 else roll_deg
    else:
        roll_deg = env.roll_deg
    drift = (
        physics.creep_deg_per_s * strain_sum_rad
        if env.roll_drift_deg_per_s is None
        else env.roll_drift_deg_per_s
    )
    return Effects(
        wrap_rad=wrap_rad,
        roll_rad=math.radians(roll_deg),
        roll_drift_rad_per_s=math.radians(drift),
        mu=mu,
        gain=gain,
        backlash_mm=backlash,
        hysteresis_mm=hysteresis,
        anisotropy=env.anisotropy,
        noise_std=physics.noise_std if env.noise_std is None else env.noise_std,
        backlash_spread=_given(fr.backlash_spread, physics.backlash_spread),
        hunting_mm=_given(env.robot.hunting_mm, physics.hunting_mm),
        hunting_tau_s=_given(env.robot.hunting_tau_s, physics.hunting_tau_s),
        flicker_std=_given(env.camera.flicker_std, physics.flicker_std),
    )


def _given(value: float | None, default: float) -> float:
    """An explicit key's value, or the PHYSICS default when the key was left out."""
    return default if value is None else value


def _bad_input(detail: str, source: str | None, field: str) -> InputError:
    """The error naming ``source`` (a file, as the user wrote it) or else the library field."""
    return InputError(detail, field=field) if source is None else InputError(f"{source}: {detail}")


def check_physics_input(env: Environment, *, source: str | None = None) -> None:
    """Build the physics plant's rod and tube once; bad input: InputError naming ``source``
    (or else the field ``plant``).

    Needs the ``physics`` extra (numba); without it the InputError says so.
    """
    try:
        from continuum_servo.sim.physics.plant import build_rod_model
    except ImportError as exc:
        raise _bad_input(
            "plant 'physics' needs the physics extra "
            f"(pip install 'continuum-servo[physics]'): {exc}",
            source,
            "plant",
        ) from None
    try:
        build_rod_model(env)
    except InputError as exc:
        raise _bad_input(str(exc), source, "plant") from None


def read_texture(path: str | Path, *, source: str | None = None) -> NDArray[np.uint8]:
    """Read a texture image (BGR, uint8); unreadable: InputError naming it and ``source``
    (or else the field ``texture``)."""
    p = Path(path)
    if not p.is_file():
        raise _bad_input(f"texture '{p}' not found", source, "texture")
    image = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if image is None:
        raise _bad_input(f"texture '{p}' is not a readable image", source, "texture")
    return image


def _preset(name: str, description: str, bends: tuple[tuple[float, float], ...]) -> Environment:
    return Environment(
        name=name,
        description=description,
        bends=tuple(Bend(angle_deg=a, radius_mm=r) for a, r in bends),
    )


PRESETS: MappingProxyType[str, Environment] = MappingProxyType(
    {
        env.name: env
        for env in (
            _preset("no-bend", "straight nylon tube (the paper's 'no bend')", ()),
            _preset("one-bend", "one 90 deg bend of radius 30 mm", ((90.0, 30.0),)),
            _preset(
                "two-bend", "two 90 deg bends of radius 30 mm (an S)", ((90.0, 30.0), (90.0, 30.0))
            ),
        )
    }
)
"""The paper's three fixtures (zero, one and two bends of nylon tubing), by name."""


def load_environment(source: str | Path) -> Environment:
    """An environment from a preset name or a TOML file.

    Parameters
    ----------
    source : str or Path
        A key of :data:`PRESETS` or the path of a TOML file with the keys of
        :class:`Environment` (docs/simulator.md). A relative ``scene.texture`` path is
        taken relative to the file.

    Raises
    ------
    InputError
        Unknown preset, unreadable file, TOML syntax, unknown key, wrong type, value out
        of range or unreadable texture: one line naming the file and the field.
    """
    text = str(source)
    if text in PRESETS:
        return PRESETS[text]
    path = Path(text)
    if not path.suffix == ".toml" and not path.exists():
        names = ", ".join(PRESETS)
        raise InputError(f"unknown environment '{text}' (presets: {names}; or a .toml file)")
    data = load_toml(path)
    data.setdefault("name", path.stem)
    env = model_from_mapping(Environment, data, str(path))
    if env.plant == "physics":
        check_physics_input(env, source=str(path))
    texture = env.scene.texture
    if texture != "generated":
        tex_path = Path(texture)
        if not tex_path.is_absolute():
            tex_path = path.parent / tex_path
        env = env.with_texture(tex_path, source=f"{path}: field 'scene.texture'")
    return env
