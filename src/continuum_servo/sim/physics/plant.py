"""The physics plant: motors, tendons and a Cosserat rod in the tube (docs/physics.md).

:class:`PhysicsPlant` presents :class:`~continuum_servo.sim.plant.TendonPlant`'s interface
to :class:`~continuum_servo.sim.catheter.SimulatedCatheter` (``reset``,
``clip_setpoint``, ``substep``, ``set_slack``, ``q_motor_mm``, ``q_distal_mm``,
``roll_rad``, ``bending_rad``, ``tip2base``), so everything downstream is unchanged. Each
camera frame advances exactly ``1 / fps`` s of simulated time, whatever the wall time.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.geometry import rotation_matrix, wrap_angle
from continuum_servo.sim.environment import PHYSICS, Environment
from continuum_servo.sim.physics import mechanics as mech
from continuum_servo.sim.physics.config import PhysicsConfig
from continuum_servo.sim.physics.rod import RodArrays
from continuum_servo.sim.physics.tube import Tube, build_tube, piece_at, point_at
from continuum_servo.sim.plant import MotorHunting, clip_setpoint, motor_substep

__all__ = ["PhysicsPlant", "RodModel", "build_rod_model", "stable_step_s"]

_MM = 1e-3
_SETTLED: dict[str, tuple[NDArray[np.float64], ...]] = {}  # settled rest states, by model


class RodModel:
    """Everything the fused step needs, built from an environment (SI units).

    Its step ``dt_s`` is the largest not above ``physics.dt_s`` that divides the motor
    sub-step ``1 / (fps substeps)`` exactly (13.495 us at the defaults' 13.5), so that a
    camera frame integrates exactly ``1 / fps`` s of the rod's time.
    """

    def __init__(self, env: Environment) -> None:
        cfg: PhysicsConfig = env.physics
        self.cfg = cfg
        check_physics(env)
        radius = 0.5 * cfg.shaft_diameter_mm * _MM
        section_m = env.robot.length_mm * _MM
        self.section_m = section_m
        self.exit_s_m = cfg.modelled_length_mm * _MM - section_m
        self.tube: Tube = build_tube(
            [(math.radians(b.angle_deg), b.radius_mm * _MM) for b in env.bends],
            length_m=self.exit_s_m,
            straight_m=cfg.straight_mm * _MM,
            bore_m=cfg.bore_mm * _MM,
        )
        n_shaft = max(1, math.ceil(self.exit_s_m / (cfg.shaft_element_mm * _MM)))
        n_sec = cfg.section_elements
        self.n_shaft = n_shaft
        lengths = np.r_[
            np.full(n_shaft, self.exit_s_m / n_shaft), np.full(n_sec, section_m / n_sec)
        ]
        in_section = np.r_[np.zeros(n_shaft, bool), np.ones(n_sec, bool)]
        youngs = np.where(in_section, cfg.tip_modulus_mpa, cfg.shaft_modulus_mpa) * 1e6
        shear = youngs / (2.0 * (1.0 + cfg.poisson))
        self.rod = RodArrays(
            lengths,
            youngs,
            shear,
            radius_m=radius,
            density_kg_m3=cfg.density_kg_m3,
            inertia_scale=cfg.inertia_scale,
            axial_scale=np.where(in_section, 1.0, cfg.shaft_axial_scale),
            torsion_scale=np.where(in_section, 1.0, cfg.shaft_torsion_factor),
        )
        self.rod.mass[-1] += cfg.tip_mass_g * 1e-3  # the camera head at the tip
        self.first = 0 if cfg.tendon_routing == "lumen" else n_shaft
        self.betas = np.asarray(env.section.tendon_angles_rad, dtype=np.float64).copy()
        self.mount_roll_rad = math.radians(
            PHYSICS.base_roll_deg if cfg.mount_roll_deg is None else cfg.mount_roll_deg
        )
        # The largest step not above dt_s that divides the motor sub-step exactly, so
        # that a camera frame integrates exactly 1 / fps s of the rod's time.
        sub_s = 1.0 / (env.camera.fps * env.robot.substeps)
        self.dt_s = sub_s / math.ceil(sub_s / cfg.dt_s * (1.0 - 1e-12))
        self.params = self._params(env, radius)
        centres = np.cumsum(lengths) - 0.5 * lengths
        self.hints = np.array([piece_at(self.tube.pieces, s) for s in centres[:n_shaft]])

    def _params(self, env: Environment, radius: float) -> NDArray[np.float64]:
        cfg = self.cfg
        par = np.zeros(mech.N_PARAMS)
        prox_m = (cfg.catheter_length_mm - cfg.modelled_length_mm) * _MM
        g_shaft = cfg.shaft_modulus_mpa * 1e6 / (2.0 * (1.0 + cfg.poisson))
        par[mech.P_DT] = self.dt_s
        par[mech.P_DAMP_V] = math.exp(-cfg.damping_per_s * self.dt_s)
        par[mech.P_DAMP_W] = math.exp(-cfg.rotational_damping_per_s * self.dt_s)
        par[mech.P_GAP] = 0.5 * cfg.bore_mm * _MM - radius
        par[mech.P_KN] = 2e6  # N/m per metre of rod: 40 um at 0.5 N on a 6 mm element
        par[mech.P_CN] = 100.0
        par[mech.P_KT] = 2e6
        par[mech.P_MU_W] = cfg.wall_friction
        par[mech.P_RADIUS] = radius
        par[mech.P_TENDON_R] = env.robot.tendon_radius_mm * _MM
        par[mech.P_MU_T] = env.effects.mu
        par[mech.P_COMPLIANCE] = cfg.tendon_compliance_mm_per_n / cfg.catheter_length_mm
        par[mech.P_LPROX] = prox_m
        par[mech.P_W0] = math.radians(PHYSICS.residual_wrap_deg)
        par[mech.P_K_AX] = cfg.shaft_modulus_mpa * 1e6 * math.pi * radius**2 / prox_m
        par[mech.P_K_TW] = cfg.shaft_torsion_factor * g_shaft * math.pi * radius**4 / 2 / prox_m
        par[mech.P_C_TENDON] = cfg.tendon_damping_n_s_per_m
        par[mech.P_LUMEN] = 1.0 if cfg.tendon_routing == "lumen" else 0.0
        par[mech.P_FIRST] = self.first
        par[mech.P_K_STICK] = cfg.tendon_stick_n_per_m2
        par[mech.P_K_SHEATH] = cfg.sheath_stick_n_per_m  # coil only (the sheath's end)
        par[mech.P_N_IN_TUBE] = self.n_shaft
        return par

    def initial_state(self, pretension_n: float) -> tuple[NDArray[np.float64], ...]:
        """The rod laid on the tube's centreline (then straight past the exit), at rest."""
        s_nodes = np.r_[0.0, np.cumsum(self.rod.rest_lengths)]
        x = np.empty((3, s_nodes.size))
        for j, s in enumerate(s_nodes):
            if s <= self.exit_s_m + 1e-12:
                x[:, j] = point_at(self.tube.pieces, s)
            else:
                x[:, j] = [0.0, 0.0, s - self.exit_s_m]
        n = self.rod.n_elements
        q = np.empty((3, 3, n))
        y = np.array([0.0, 1.0, 0.0])
        for k in range(n):
            t = x[:, k + 1] - x[:, k]
            t /= np.linalg.norm(t)
            d1 = np.cross(y, t)
            q[:, :, k] = np.stack([d1 / np.linalg.norm(d1), y, t])
        n_t = self.betas.size
        n_pre, m, c_n = mech.chain_size(n, self.first)
        base = np.zeros(10)
        base[0:3], base[3:6], base[6:9] = x[:, 0], q[2, :, 0], q[0, :, 0]
        return (
            x,
            np.zeros_like(x),
            q,
            np.zeros((3, n)),
            np.zeros((3, n)),
            np.full(n_t, pretension_n),
            np.full((n_t, n_pre), pretension_n),
            np.full((n_t, m), pretension_n),
            np.zeros(n),
            np.zeros(n_t),
            base,
            np.zeros(n_t),
            self.anchors(x, q, 0.0, pretension_n),
            np.zeros((n_t, c_n)),
            np.zeros((n_t, c_n)),
        )

    def chain_lengths(
        self, x: NDArray[np.float64], q: NDArray[np.float64], shift_m: float
    ) -> NDArray[np.float64]:
        """Each tendon's chain segment lengths at ``q_m = 0``, shape (n, C), m.

        The proximal shaft's two halves (the distal one less the axial shift in lumen
        routing, with the sheath in coil routing), then the segments in the rod.
        """
        half = 0.5 * self.params[mech.P_LPROX]
        lumen = self.cfg.tendon_routing == "lumen"
        n_t = self.betas.size
        distal = half - shift_m if lumen else half + self.rod.rest_lengths[: self.first].sum()
        pre = np.r_[half, distal]
        return np.concatenate([np.tile(pre, (n_t, 1)), self.segment_lengths(x, q)], axis=1)

    def anchors(
        self, x: NDArray[np.float64], q: NDArray[np.float64], shift_m: float, tension_n: float
    ) -> NDArray[np.float64]:
        """Material coordinates of each tendon's points, all at ``tension_n``, (n, C), m.

        Segment ``c`` holds ``s_c = l_c (1 - c' T)`` of material; ``a_c`` sums them from
        the tip, ``a_0`` is the whole tendon's. The friction springs start relaxed.
        """
        s = self.chain_lengths(x, q, shift_m) * (1.0 - self.params[mech.P_COMPLIANCE] * tension_n)
        return np.cumsum(s[:, ::-1], axis=1)[:, ::-1].copy()

    @property
    def rod_tuple(self) -> tuple[NDArray[np.float64], ...]:
        r = self.rod
        return (r.rest_lengths, r.rest_voronoi, r.mass, r.shear, r.bend, r.inertia)

    def run(
        self,
        state: tuple[NDArray[np.float64], ...],
        q_start_m: NDArray[np.float64],
        q_end_m: NDArray[np.float64],
        n_steps: int,
        *,
        tension_control: bool = False,
    ) -> None:
        """Advance ``state`` in place by ``n_steps`` fused steps (motors ramped, m)."""
        path = np.stack([q_start_m, q_end_m])
        self.run_path(state, path, n_steps, tension_control=tension_control)

    def run_path(
        self,
        state: tuple[NDArray[np.float64], ...],
        q_path_m: NDArray[np.float64],
        n_steps: int,
        *,
        tension_control: bool = False,
    ) -> None:
        """Advance ``state`` in place through ``len(q_path_m) - 1`` motor sub-steps.

        Sub-step ``k`` is ``n_steps`` fused steps with the motors ramped linearly from
        ``q_path_m[k]`` to ``q_path_m[k + 1]`` (m, shape (K + 1, n)), all in one call of
        the fused kernel.
        """
        self.params[mech.P_TENSION_CONTROL] = 1.0 if tension_control else 0.0
        mech.advance(
            state,
            self.rod_tuple,
            self.tube.pieces,
            self.hints,
            self.betas,
            self.params,
            np.ascontiguousarray(q_path_m, dtype=np.float64),
            n_steps,
        )

    def settled(self) -> tuple[NDArray[np.float64], ...]:
        """The rod settled in the tube under the pretension, the tendons' material fixed.

        Computed once per model and process (the settle takes ``settle_s`` of simulated
        time, the motors holding the pretension; in coil routing a further quarter of it
        held by the motors' position), then copied.
        """
        key = self.cfg.model_dump_json() + repr(self.tube.pieces.tobytes()) + repr(self.betas)
        key += repr(self.params.tobytes())
        if key not in _SETTLED:
            state = self.initial_state(self.cfg.pretension_n)
            zeros = np.zeros(self.betas.size)
            steps = round(self.cfg.settle_s / self.dt_s / 4)
            for _ in range(3):
                self.run(state, zeros, zeros, steps, tension_control=True)
                # Push the catheter in by what the pretension compressed it: the
                # section's base sits at the exit, the fixture at its distance.
                shortfall = self.section_m - state[0][2, -1]
                state[10][0:3] += shortfall * state[10][3:6]
            self.run(state, zeros, zeros, steps, tension_control=True)
            # From here on the motors hold the tendon's end (its material, anchor[:, 0]).
            shift = state[10][9] if self.cfg.tendon_routing == "lumen" else 0.0
            # The stretch at q = 0 (the damper's reference: no rate at the start).
            state[11][:] = state[9] + self.params[mech.P_LPROX] - shift
            if self.cfg.tendon_routing == "coil":
                # Under tension control (the tendons' damper off) the coil rod does not
                # come to rest with a stiff sheath end (3e4 N/m: node speeds of 0.8 m/s
                # in one bend, 1.6 in two at the settle's end, docs/physics.md); held by
                # the motors for a further quarter of settle_s it does.
                self.run(state, zeros, zeros, steps)
            _SETTLED[key] = state
        return tuple(a.copy() for a in _SETTLED[key])

    def segment_lengths(
        self, x: NDArray[np.float64], q: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Lengths of each tendon's segments along its route, shape (n, M), m."""
        pts = self.tendon_points(x, q)
        return np.linalg.norm(np.diff(pts, axis=2), axis=1)

    def tendon_points(self, x: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each tendon's lumen points (entry, element centres of its route, tip), (n, 3, M+1).

        The entry is node ``first``: node 0 in lumen routing, the section's base in coil
        routing (the sheath's end).
        """
        r = self.params[mech.P_TENDON_R]
        f = self.first
        mids = 0.5 * (x[:, :-1] + x[:, 1:])[:, f:]
        base = np.concatenate([x[:, f : f + 1], mids, x[:, -1:]], axis=1)
        d1 = np.concatenate([q[0, :, f : f + 1], q[0, :, f:], q[0, :, -1:]], axis=1)
        d2 = np.concatenate([q[1, :, f : f + 1], q[1, :, f:], q[1, :, -1:]], axis=1)
        c, s = np.cos(self.betas), np.sin(self.betas)
        return base[None] + r * (c[:, None, None] * d1[None] + s[:, None, None] * d2[None])

    def tendon_turns(self, x: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
        r"""Each tendon's total turning angle along its lumen points, (n,) rad.

        .. math:: W_i = \sum_k 2 \operatorname{atan2}(|t_{k-1} - t_k|, |t_{k-1} + t_k|)

        over the unit chords ``t_k`` of :meth:`tendon_points`, the first one turning from
        the rod's axis at the entry node (``d3`` of element ``first``), and in coil routing
        (``first > 0``) the sheath's wrap before it, the turning of the shaft's tangents
        ``d3`` from element 0 to element ``first`` (the same for every tendon): the wrap
        angle of the capstan law ``T_tip = T_0 exp(-mu (W_0 + W_i))``, computed from the
        geometry alone (no kernel state), so that tests and benchmarks check the tendon
        solve against it.
        """

        def turning(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
            return 2.0 * np.arctan2(
                np.linalg.norm(a - b, axis=-2), np.linalg.norm(a + b, axis=-2)
            ).sum(axis=-1)

        pts = self.tendon_points(x, q)
        u = np.diff(pts, axis=2)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        entry = np.broadcast_to(q[2, :, self.first][None, :, None], (u.shape[0], 3, 1))
        incoming = np.concatenate([entry, u[:, :, :-1]], axis=2)
        tangents = q[2, :, : self.first + 1]
        return turning(incoming, u) + turning(tangents[:, :-1], tangents[:, 1:])


def build_rod_model(env: Environment) -> RodModel:
    """The :class:`RodModel` of an environment (bad physics input: InputError)."""
    return RodModel(env)


def stable_step_s(env: Environment) -> float:
    r"""Largest stable step of the explicit integrator, estimated per element (s).

    The fastest of: the axial wave across an element with the tendons' friction springs
    at its nodes, :math:`2 / \sqrt{(4 s_a E A / \ell + n_t k_s \ell) / (\rho A \ell)}`
    (:math:`\ell \sqrt{\rho / (s_a E)}` without them); bending rotation of an element,
    :math:`\ell \sqrt{\rho s_J / E}`; shear rotation, :math:`a \sqrt{\rho s_J / (\alpha G)}`
    (``s_a`` the axial scale, ``s_J`` the inertia scale, ``a`` the radius); and the tip's
    mass (and the section's base) on the tendons' axial stiffness.
    """
    cfg = env.physics
    rho = cfg.density_kg_m3
    a = 0.5 * cfg.shaft_diameter_mm * _MM
    out = math.inf
    n_t = env.robot.n_tendons
    for e_mpa, ell_mm, s_ax in (
        (cfg.shaft_modulus_mpa, cfg.shaft_element_mm, cfg.shaft_axial_scale),
        (cfg.tip_modulus_mpa, env.robot.length_mm / cfg.section_elements, 1.0),
    ):
        e = e_mpa * 1e6
        g = e / (2.0 * (1.0 + cfg.poisson))
        ell = ell_mm * _MM
        area = math.pi * a**2
        # The alternating axial mode, 4 s_a E A / l, and every tendon's friction spring
        # k_s l at the node: dt < 2 / w (l sqrt(rho / (s_a E)) without the springs).
        k_node = 4.0 * s_ax * e * area / ell + n_t * cfg.tendon_stick_n_per_m2 * ell
        out = min(
            out,
            2.0 / math.sqrt(k_node / (rho * area * ell)),
            ell * math.sqrt(rho * cfg.inertia_scale / e),
            a * math.sqrt(rho * cfg.inertia_scale / (27 / 28 * g * s_ax)),
        )
    # The tendons in parallel (stiffness k) hold the tip's mass axially, and in coil
    # routing the section's base node, with the sheath's end springs (stuck, each ties
    # its tendon to the sheath there): dt < 2 / w. (Their damper is implicit in the step,
    # mechanics._tendon_damping: it does not lower the limit.)
    rho_a = rho * math.pi * a**2
    tip_m = cfg.tip_mass_g * 1e-3 + 0.5 * rho_a * ell
    base_m = 0.5 * rho_a * (ell + cfg.shaft_element_mm * _MM)
    k = env.robot.n_tendons / (cfg.tendon_compliance_mm_per_n * _MM)
    k_sheath = 0.0
    if cfg.tendon_routing == "coil":
        k_sheath = cfg.sheath_stick_n_per_m
    for m, k_m in ((tip_m, k), (base_m, k + n_t * k_sheath)):
        out = min(out, 2.0 / math.sqrt(k_m / m))
    return out


def check_physics(env: Environment) -> None:
    """Reject a rod that does not fit the bore or a step that cannot be stable (InputError).

    The tube itself is checked when it is built (:func:`~.tube.build_tube`).
    """
    cfg = env.physics
    if cfg.shaft_diameter_mm >= cfg.bore_mm:
        raise InputError(
            f"field 'physics.shaft_diameter_mm': the {cfg.shaft_diameter_mm:g} mm rod does not "
            f"fit the {cfg.bore_mm:g} mm bore (physics.bore_mm)"
        )
    if env.robot.length_mm >= cfg.modelled_length_mm:
        raise InputError(
            f"field 'physics.modelled_length_mm': {cfg.modelled_length_mm:g} mm must exceed the "
            f"{env.robot.length_mm:g} mm bending section"
        )
    if cfg.modelled_length_mm >= cfg.catheter_length_mm:
        raise InputError(
            "field 'physics.modelled_length_mm': must be shorter than physics.catheter_length_mm"
        )
    limit = stable_step_s(env)
    if cfg.dt_s > limit:
        raise InputError(
            f"field 'physics.dt_s': {cfg.dt_s:.3g} s is above the stable step {limit:.3g} s of "
            "this rod (lower dt_s, or raise inertia_scale)"
        )


class PhysicsPlant:
    """Motors and a Cosserat rod in the tube: tendon set-points in, tip pose out.

    Parameters
    ----------
    env : Environment
        ``env.physics`` the rod and tube, ``env.bends`` the path, ``env.robot`` the
        section and motors; motor hunting as in the effect model.
    """

    def __init__(self, env: Environment) -> None:
        self.model = build_rod_model(env)
        self.section = env.section
        robot = env.robot
        fx = env.effects
        self.q_limit_mm = robot.q_limit_mm
        self.rate_limit_mm_s = robot.rate_limit_mm_s
        self.motor_tau_s = robot.motor_tau_s
        self.hunting_mm, self.hunting_tau_s = fx.hunting_mm, fx.hunting_tau_s
        self._hunting: MotorHunting | None = None
        n = self.section.n_tendons
        self.q_motor_mm = np.zeros(n)
        self.slack = np.zeros(n, dtype=bool)
        self.t_s = 0.0
        self.reset()

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """The rod settled in the tube, motors at 0, ``t = 0``; ``rng`` seeds the hunting."""
        self.state = self.model.settled()
        n = self.section.n_tendons
        self._hunting = (
            MotorHunting(n, self.hunting_mm, self.hunting_tau_s, rng)
            if rng is not None and self.hunting_mm > 0
            else None
        )
        self.q_motor_mm = np.zeros(n)
        self._q_rod_m = np.zeros(n)
        self.slack[:] = False
        self.t_s = 0.0
        x, q = self.state[0], self.state[2]
        self._rest_section_len = self._section_lengths(x, q)

    def set_slack(self, tendon: int) -> None:
        """Tendon ``tendon`` slips at the motor: its length in the rod stays where it is."""
        self.slack[tendon] = True

    def clip_setpoint(self, q_setpoint_mm: ArrayLike) -> NDArray[np.float64]:
        """Check the shape and clip to the position limits, shape (n,)."""
        return clip_setpoint(q_setpoint_mm, self.section.n_tendons, self.q_limit_mm)

    def substep(self, target_mm: NDArray[np.float64], dt_s: float) -> None:
        """Motors one lag sub-step toward ``target_mm``, the rod ``dt_s`` behind them."""
        self.substeps(target_mm, dt_s, 1)

    def substeps(self, target_mm: NDArray[np.float64], dt_s: float, count: int) -> None:
        """``count`` sub-steps toward ``target_mm`` in one call of the fused kernel.

        The motors (and the hunting) advance sub-step by sub-step, as in ``count``
        :meth:`substep` calls, and the rod follows their path: the same operations, so
        the same result, with one numba call per camera frame instead of one per sub-step.
        """
        if count <= 0:
            return
        path = np.empty((count + 1, self.q_motor_mm.size))
        path[0] = self._q_rod_m
        for k in range(count):
            self.q_motor_mm = motor_substep(
                self.q_motor_mm, target_mm, dt_s, self.motor_tau_s, self.rate_limit_mm_s
            )
            q = self.q_motor_mm
            if self._hunting is not None:
                q = q + self._hunting.advance(dt_s)
            path[k + 1] = np.where(self.slack, path[k], q * _MM)
            self.t_s += dt_s
        n_steps = max(1, round(dt_s / self.model.dt_s))
        self.model.run_path(self.state, path, n_steps)
        if not np.all(np.isfinite(self.state[0])):
            raise FloatingPointError("the rod diverged (lower physics.dt_s)")
        self._q_rod_m = path[-1].copy()

    # -- outputs -----------------------------------------------------------------------
    def _section_lengths(
        self, x: NDArray[np.float64], q: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        seg = self.model.segment_lengths(x, q)  # from the entry at node `first`
        return seg[:, self.model.n_shaft - self.model.first + 1 :].sum(axis=1)

    @property
    def q_distal_mm(self) -> NDArray[np.float64]:
        """Shortening of each tendon's path along the bending section since rest, (n,) mm."""
        x, q = self.state[0], self.state[2]
        return (self._rest_section_len - self._section_lengths(x, q)) / _MM

    @property
    def tension_n(self) -> NDArray[np.float64]:
        """Each tendon's tension at the tip (its last segment), shape (n,), N."""
        return self.state[7][:, -1].copy()

    @property
    def motor_tension_n(self) -> NDArray[np.float64]:
        """Each tendon's tension at the motor, shape (n,), N."""
        return self.state[5].copy()

    @property
    def shaft_roll_rad(self) -> float:
        """Roll of the rod at the tube exit about the exit axis (first section element)."""
        d1 = self.state[2][0, :, self.model.n_shaft]
        return math.atan2(d1[1], d1[0])

    @property
    def roll_rad(self) -> float:
        """Camera mount roll plus the rod's roll at the exit, wrapped to [-pi, pi)."""
        return float(wrap_angle(self.model.mount_roll_rad + self.shaft_roll_rad))

    @property
    def bending_tendon_rad(self) -> NDArray[np.float64]:
        """Tip tangent from the section's base in the tendons' frame (d1, d2), shape (2,)."""
        q = self.state[2]
        d = q[:, :, self.model.n_shaft] @ q[2, :, -1]
        theta = math.acos(min(1.0, max(-1.0, d[2])))
        phi = math.atan2(d[1], d[0])
        return theta * np.array([math.cos(phi), math.sin(phi)])

    @property
    def bending_rad(self) -> NDArray[np.float64]:
        """Tip tangent from the section's base, ``theta (cos phi, sin phi)`` (camera axes)."""
        return rotation_matrix(self.model.mount_roll_rad) @ self.bending_tendon_rad

    @property
    def tip2base(self) -> NDArray[np.float64]:
        """Camera pose in the base (tube exit) frame, shape (4, 4), mm.

        The camera is the rod's tip frame turned by the mount roll ``psi_m`` about its
        axis: tendon 0's side ``d1`` is at ``psi_m`` in the image, as in the effect model.
        """
        x, q = self.state[0], self.state[2]
        d1, d2, d3 = q[0, :, -1], q[1, :, -1], q[2, :, -1]
        c, s = math.cos(self.model.mount_roll_rad), math.sin(self.model.mount_roll_rad)
        pose = np.eye(4)
        pose[:3, 0] = c * d1 - s * d2
        pose[:3, 1] = s * d1 + c * d2
        pose[:3, 2] = d3
        pose[:3, 3] = x[:, -1] / _MM
        return pose
