"""The simulated catheter: the robot the controller steers, seen through its tip camera.

The controller sees only frames and sends only tendon set-points; everything else here
(tip pose, roll, marker position) is ground truth for logs and tests.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.camera import PinholeCamera
from continuum_servo.geometry import all_finite
from continuum_servo.kinematics import TendonSection
from continuum_servo.sim.environment import Environment
from continuum_servo.sim.plant import TendonPlant
from continuum_servo.sim.render import (
    EndoscopeRenderer,
    distort_normalized,
    undistort_normalized,
)
from continuum_servo.sim.scene import Fixture, cached_fixture

if TYPE_CHECKING:
    from continuum_servo.sim.physics.plant import PhysicsPlant

__all__ = ["SimulatedCatheter", "project_from_pose"]


def project_from_pose(
    tip2base: NDArray[np.float64], points_base_mm: ArrayLike, camera: PinholeCamera
) -> NDArray[np.float64]:
    """Image position of base-frame points seen from a tip pose (distortion included).

    Parameters
    ----------
    tip2base : ndarray, shape (4, 4)
        Camera (tip) pose in the base frame, mm.
    points_base_mm : array_like, shape (..., 3)
    camera : PinholeCamera

    Returns
    -------
    ndarray, shape (..., 2)
        Pixels ``(x, y)``; NaN for points behind the camera.
    """
    p = np.asarray(points_base_mm, dtype=np.float64)
    p_cam = (p - tip2base[:3, 3]) @ tip2base[:3, :3]
    if p_cam.ndim == 1:  # one point (the per-frame truth): the same divisions on floats
        x, y, z = p_cam.tolist()
        if camera.k1 == 0.0:  # and the same products and sums: f x / z + c_x, f y / z + c_y
            if not z > 1e-9:
                return np.full(2, np.nan)
            f = camera.focal_px
            cx, cy = camera.centre_px.tolist()
            return np.array([f * (x / z) + cx, f * (y / z) + cy])
        xy = np.array([x / z, y / z]) if z > 1e-9 else np.full(2, np.nan)
    else:
        z = p_cam[..., 2:3]
        # divided only in front of the camera (no warnings to silence), NaN behind it
        xy = np.divide(p_cam[..., :2], z, out=np.full(p_cam[..., :2].shape, np.nan), where=z > 1e-9)
    if camera.k1 != 0.0:
        xy = distort_normalized(xy, camera.k1)
    return camera.focal_px * xy + camera.centre_px


class SimulatedCatheter:
    """A tendon-driven bending section at the end of a tortuous path, with its camera.

    Parameters
    ----------
    env : Environment
        Path effects, scene, camera and robot (:func:`load_environment`).
    seed : int or None
        Seed of the generator behind every random draw (texture, marker placement,
        sensor noise and LED flicker, per-tendon backlash factors and motor hunting).
        The constructor resets with it.
    motion : callable, optional
        ``motion(t_s) -> (2,)``: the scene's own motion in image px at the view at rest
        (:class:`continuum_servo.tasks.SineMotion`, the track task). The fixture, texture
        and target together, shifts in its plane by ``o(t) D / f`` mm (``D`` the fixture
        distance, ``f`` the focal length; at rest the camera's x and y are the plane's),
        taken at each frame's time (one shift over a blurred frame's exposure).
    reset_now : bool
        Reset (and render the frame at rest) in the constructor, as by default. False
        leaves it to the caller's first :meth:`reset`, which must come before any
        :meth:`step`: a caller that resets with its own seed anyway (a trial) saves the
        construction's render.

    Notes
    -----
    Each :meth:`step` integrates ``1 / fps`` s in ``env.robot.substeps`` physics
    sub-steps (:class:`~continuum_servo.sim.plant.TendonPlant`), then renders the view
    from the true tip pose (:class:`~continuum_servo.sim.render.EndoscopeRenderer`).
    Same seed and same set-points give identical frames.

    Examples
    --------
    >>> from continuum_servo.sim import load_environment
    >>> sim = SimulatedCatheter(load_environment("one-bend"), seed=0)
    >>> frame = sim.reset(seed=0)
    >>> frame = sim.step(np.zeros(sim.section.n_tendons))
    """

    def __init__(
        self,
        env: Environment,
        seed: int | None = 0,
        motion: Callable[[float], NDArray[np.float64]] | None = None,
        *,
        reset_now: bool = True,
    ) -> None:
        self.env = env
        self.motion = motion
        self.shift_mm = np.zeros(2)
        self.effects = env.effects
        self.camera: PinholeCamera = env.pinhole_camera
        self.section: TendonSection = env.section
        self.fps: float = env.camera.fps
        self.dt_s: float = 1.0 / self.fps
        self.q_limit_mm: float = env.robot.q_limit_mm
        self.rate_limit_mm_s: float = env.robot.rate_limit_mm_s
        self.fixture_distance_mm: float = env.fixture_distance_mm
        self.plane_z_mm: float = env.robot.length_mm + env.fixture_distance_mm
        fx = self.effects
        self._plant: TendonPlant | PhysicsPlant = TendonPlant(
            self.section,
            roll_rad=fx.roll_rad,
            roll_drift_rad_per_s=fx.roll_drift_rad_per_s,
            gain=fx.gain,
            anisotropy=fx.anisotropy,
            backlash_mm=fx.backlash_mm,
            hysteresis_mm=fx.hysteresis_mm,
            q_limit_mm=self.q_limit_mm,
            rate_limit_mm_s=self.rate_limit_mm_s,
            motor_tau_s=env.robot.motor_tau_s,
            backlash_spread=fx.backlash_spread,
            hunting_mm=fx.hunting_mm,
            hunting_tau_s=fx.hunting_tau_s,
        )
        if env.plant == "physics":  # the Cosserat rod in the tube (docs/physics.md)
            from continuum_servo.sim.physics.plant import PhysicsPlant

            self._plant = PhysicsPlant(env)
        self._seeds = np.random.default_rng(seed)
        self._fixture_cache: tuple[int, Fixture] | None = None
        self._renderer_cache: tuple[int, EndoscopeRenderer] | None = None
        self._frames = 0
        self._poses: list[NDArray[np.float64]] = []
        if reset_now:
            self.reset(seed=seed)

    # -- episode ----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> NDArray[np.uint8]:
        """Straighten the section, rebuild the scene and return the frame at rest.

        Parameters
        ----------
        seed : int or None
            New seed; ``None`` draws the next one from the constructor's generator.

        Returns
        -------
        ndarray, shape (H, W) uint8, or (H, W, 3) BGR for a dot marker
        """
        if seed is None:
            seed = int(self._seeds.integers(0, 2**63))
        # Children 0 and 1 are those of spawn(2): the later streams changed no scene or noise.
        scene_seq, noise_seq, plant_seq, flicker_seq = np.random.SeedSequence(seed).spawn(4)
        if self._fixture_cache is None or self._fixture_cache[0] != seed:
            self._fixture_cache = (seed, cached_fixture(self.env.scene, self.camera, scene_seq))
        self.fixture = self._fixture_cache[1]
        if self._renderer_cache is not None and self._renderer_cache[0] == seed:
            self._renderer = self._renderer_cache[1]
            self._renderer.rewind()  # as new: the same noise pool and draws
        else:
            self._renderer = self._new_renderer(noise_seq, flicker_seq)
            self._renderer_cache = (seed, self._renderer)
        self._plant.reset(np.random.default_rng(plant_seq))
        self._target: tuple[NDArray[np.float64], float] | None = None  # None: the marker
        self._frames = 0
        self._move_scene()
        pose = self.tip2base
        self._poses = [pose]
        return self._renderer.render([pose])

    def _move_scene(self) -> None:
        """Shift the fixture to where the scene's motion has it at :attr:`t_s`."""
        if self.motion is None:
            return
        offset_px = np.asarray(self.motion(self.t_s), dtype=np.float64)
        self.shift_mm = offset_px * self.fixture_distance_mm / self.camera.focal_px
        self._renderer.shift_mm = self.shift_mm

    def _new_renderer(
        self, noise_seq: np.random.SeedSequence, flicker_seq: np.random.SeedSequence
    ) -> EndoscopeRenderer:
        return EndoscopeRenderer(
            self.camera,
            self.fixture,
            plane_z_mm=self.plane_z_mm,
            rest_distance_mm=self.fixture_distance_mm,
            rng=np.random.default_rng(noise_seq),
            noise_std=self.effects.noise_std,
            falloff_power=self.env.camera.falloff_power,
            border_level=self.env.camera.border_level,
            auto_exposure=self.env.camera.auto_exposure,
            flicker_std=self.effects.flicker_std,
            flicker_rng=np.random.default_rng(flicker_seq),
            jpeg_quality=self.env.camera.jpeg_quality,
        )

    def step(self, q_setpoint_mm: ArrayLike) -> NDArray[np.uint8]:
        """Command tendon set-points, advance one camera frame (``1 / fps`` s), return it.

        Parameters
        ----------
        q_setpoint_mm : array_like, shape (n,)
            Tendon set-points, mm, pull positive; clipped to ``+-q_limit_mm``.

        Returns
        -------
        ndarray, shape (H, W) uint8, or (H, W, 3) BGR for a dot marker

        Raises
        ------
        ValueError
            Wrong shape or non-finite set-points (a programming error, not user input).
        """
        target = self._plant.clip_setpoint(q_setpoint_mm)
        n_sub = self.env.robot.substeps
        dt = self.dt_s / n_sub
        cam = self.env.camera
        keep: set[int] = set()
        if cam.exposure_s > 0:
            # Poses at sub-steps spread over the exposure (the frame's last exposure_s).
            n_exposed = min(n_sub, max(1, round(cam.exposure_s / dt)))
            picks = np.linspace(n_sub - n_exposed, n_sub - 1, cam.blur_samples)
            keep = {int(i) for i in picks.round()}
        poses = []
        done = 0  # runs of sub-steps up to each pose the exposure keeps (one run: one call)
        for i in sorted(keep):
            self._plant.substeps(target, dt, i + 1 - done)
            poses.append(self.tip2base)
            done = i + 1
        self._plant.substeps(target, dt, n_sub - done)
        self._frames += 1
        self._move_scene()
        if not poses:
            poses = [self.tip2base]
        self._poses = poses
        return self._renderer.render(poses)

    def set_slack(self, tendon: int) -> None:
        """From now until the next reset, tendon ``tendon`` no longer moves the tip (a fault)."""
        self._plant.set_slack(tendon)

    def render(self) -> NDArray[np.uint8]:
        """Render the current state again (new sensor noise), without advancing time."""
        return self._renderer.render(self._poses)

    # -- ground truth -----------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Simulated time since reset, s (frames / fps)."""
        return self._frames / self.fps

    @property
    def q_motor_mm(self) -> NDArray[np.float64]:
        """Motor (proximal tendon) positions, shape (n,), mm."""
        return self._plant.q_motor_mm.copy()

    @property
    def q_distal_mm(self) -> NDArray[np.float64]:
        """Distal tendon displacements after friction, shape (n,), mm."""
        return self._plant.q_distal_mm.copy()

    @property
    def true_roll_rad(self) -> float:
        """True actuation roll ``psi(t)`` in [-pi, pi) (the controller should find -psi)."""
        return self._plant.roll_rad

    @property
    def bending_rad(self) -> NDArray[np.float64]:
        """True bending vector ``kappa L (cos phi, sin phi)``, shape (2,), rad."""
        return self._plant.bending_rad

    @property
    def tip2base(self) -> NDArray[np.float64]:
        """True tip (camera) pose in the base frame, shape (4, 4), mm."""
        return self._plant.tip2base

    @property
    def marker_base_mm(self) -> NDArray[np.float64]:
        """Marker centre in the base frame, shape (3,), mm (where the scene's motion has it)."""
        (x, y), (dx, dy) = self.fixture.marker_centre_mm.tolist(), self.shift_mm.tolist()
        return np.array([x + dx, y + dy, self.plane_z_mm])  # the sums on floats, as on arrays

    def project_px(self, points_base_mm: ArrayLike) -> NDArray[np.float64]:
        """Image position of base-frame points in the current view (distortion included).

        Parameters
        ----------
        points_base_mm : array_like, shape (..., 3)

        Returns
        -------
        ndarray, shape (..., 2)
            Pixels ``(x, y)``; NaN for points behind the camera.
        """
        return project_from_pose(self.tip2base, points_base_mm, self.camera)

    def marker_px(self) -> NDArray[np.float64] | None:
        """Marker centre in the image, shape (2,), or None when it is out of view."""
        return self._in_view(self.project_px(self.marker_base_mm))

    # -- the target: the marker, or a point of the fixture (a patch target) -----------
    def fixture_point_mm(self, px: ArrayLike) -> NDArray[np.float64]:
        r"""The fixture point seen at image pixel ``px`` in the current view, base frame.

        The ray :math:`R\,(x, y, 1)^\top` through the undistorted normalized pixel, from
        the tip position ``t``, meets the plane ``z = plane_z_mm`` at
        :math:`t + s R (x, y, 1)^\top`, :math:`s = (z_p - t_z) / (R (x, y, 1)^\top)_z`.

        Parameters
        ----------
        px : array_like, shape (2,)

        Returns
        -------
        ndarray, shape (3,), mm

        Raises
        ------
        ValueError
            The ray misses the plane.
        """
        xy = (np.asarray(px, dtype=np.float64) - self.camera.centre_px) / self.camera.focal_px
        if self.camera.k1 != 0.0:
            xy = undistort_normalized(xy, self.camera.k1)
        pose = self.tip2base
        ray = pose[:3, :3] @ np.array([xy[0], xy[1], 1.0])
        depth = (self.plane_z_mm - pose[2, 3]) / ray[2] if ray[2] > 1e-9 else np.nan
        if not np.isfinite(depth) or depth <= 0:
            raise ValueError(f"pixel {px} does not see the fixture")
        return pose[:3, 3] + depth * ray

    def set_target_point(self, px: ArrayLike, size_px: float) -> None:
        """Make the fixture point now seen at ``px`` the target (until the next reset).

        ``size_px`` (the patch's side in this view) sets :attr:`target_size_mm`, which
        the occlusion fault covers.
        """
        point = self.fixture_point_mm(px)
        point[:2] -= self.shift_mm  # kept in the fixture's own frame: it moves with it
        mm_per_px = (self.plane_z_mm - self.tip2base[2, 3]) / self.camera.focal_px
        self._target = (point, float(size_px) * mm_per_px)

    def set_target_marker(self, index: int) -> None:
        """Make marker ``index`` of the scene the target: 0 the marker, ``k`` the k-th of
        ``scene.sequence_offsets_px`` (the sequence task's active target)."""
        if index == 0:
            self._target = None
            return
        x, y = self.fixture.sequence_centres_mm[index - 1]
        self._target = (np.array([x, y, self.plane_z_mm]), self.fixture.marker_size_mm)

    @property
    def has_target_point(self) -> bool:
        """Whether :meth:`set_target_point` chose the target (else it is the marker)."""
        return self._target is not None

    @property
    def target_base_mm(self) -> NDArray[np.float64]:
        """The target in the base frame, shape (3,), mm: the marker unless a point was set."""
        if self._target is None:
            return self.marker_base_mm
        point = self._target[0].copy()
        point[:2] += self.shift_mm
        return point

    @property
    def target_size_mm(self) -> float:
        """Side of the target on the fixture, mm (the marker's, or the patch's)."""
        return self.fixture.marker_size_mm if self._target is None else self._target[1]

    def target_px(self) -> NDArray[np.float64] | None:
        """The target in the image, shape (2,), or None when it is out of view."""
        return self._in_view(self.project_px(self.target_base_mm))

    def _in_view(self, px: NDArray[np.float64]) -> NDArray[np.float64] | None:
        if not all_finite(px):
            return None
        w, h = self.camera.width_px, self.camera.height_px
        x, y = px.tolist()
        if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
            return None
        return px
