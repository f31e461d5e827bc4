"""The physics plant: closed forms, PyElastica's step, bore containment, determinism, input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from continuum_servo.errors import InputError
from continuum_servo.sim import SimulatedCatheter, load_environment

pytest.importorskip("numba", reason="the physics plant needs the physics extra (numba)")

from continuum_servo.sim.physics import mechanics as mech
from continuum_servo.sim.physics.plant import PhysicsPlant, build_rod_model
from continuum_servo.sim.physics.rod import (
    RodArrays,
    dynamic_update,
    internal_loads,
    kinematic_half_step,
)
from continuum_servo.sim.physics.tube import closest_on_tube

DATA = Path(__file__).parent / "data"
WHIP_M_S = 0.2  # ramped pull to the limits: 0.069 m/s at most; the same step unramped, 1.9


def _physics(env_name: str, **physics: object):
    env = load_environment(env_name).with_plant("physics")
    if physics:
        env = env.model_copy(update={"physics": env.physics.model_copy(update=physics)})
    return env


@pytest.fixture(scope="module")
def one_bend_plant() -> PhysicsPlant:
    return PhysicsPlant(_physics("one-bend"))


def _clamped_rod_run(rod: RodArrays, tip_torque: np.ndarray, steps: int, dt: float, damp: float):
    """A straight rod along z, node 0 and element 0 clamped, a material torque on the tip."""
    n = rod.n_elements
    x = np.zeros((3, n + 1))
    x[2] = np.r_[0.0, np.cumsum(rod.rest_lengths)]
    v = np.zeros_like(x)
    q = np.tile(np.eye(3)[:, :, None], (1, 1, n))
    w = np.zeros((3, n))
    dil = np.empty(n)
    x0, q0 = x[:, 0].copy(), q[:, :, 0].copy()
    for _ in range(steps):
        kinematic_half_step(x, v, q, w, 0.5 * dt)
        x[:, 0], q[:, :, 0] = x0, q0
        forces = np.zeros((3, n + 1))
        torques = np.zeros((3, n))
        internal_loads(
            x, v, q, w, rod.rest_lengths, rod.rest_voronoi, rod.shear, rod.bend, rod.inertia,
            forces, torques, dil,
        )  # fmt: skip
        torques[:, -1] += tip_torque
        dynamic_update(v, w, forces, torques, rod.mass, rod.inertia, dil, dt, damp, damp)
        v[:, 0], w[:, 0] = 0.0, 0.0
        kinematic_half_step(x, v, q, w, 0.5 * dt)
        x[:, 0], q[:, :, 0] = x0, q0
    return x, q


def test_cantilever_under_a_tip_moment_bends_at_m_over_ei():
    # A 20 mm section (E 15 MPa, 2.2 mm) under a moment that bends it by 40 deg.
    lengths = np.full(12, 20e-3 / 12)
    youngs = np.full(12, 15e6)
    rod = RodArrays(
        lengths, youngs, youngs / 2.9, radius_m=1.1e-3, density_kg_m3=1200.0,
        inertia_scale=100.0, axial_scale=np.ones(12), torsion_scale=np.ones(12),
    )  # fmt: skip
    ei = 15e6 * math.pi * 1.1e-3**4 / 4
    moment = ei * math.radians(40.0) / 20e-3
    x, q = _clamped_rod_run(rod, np.array([0.0, moment, 0.0]), 8000, 1e-5, math.exp(-400 * 1e-5))
    # Element 0 is clamped: the rest, L - l_0 long, bends by M (L - l_0) / EI.
    bent_m = 20e-3 - lengths[0]
    tip_angle = math.atan2(q[2, 0, -1], q[2, 2, -1])
    assert tip_angle / bent_m == pytest.approx(moment / ei, rel=1e-3)
    # Discretely the curvature lives between element centres: half an element straight,
    # an arc of curvature M / EI over L - l_0, half an element along the tip tangent.
    kappa, half, theta = moment / ei, 0.5 * lengths[0], tip_angle
    arc_tip = np.array(
        [
            (1 - math.cos(theta)) / kappa + half * math.sin(theta),
            0.0,
            half + math.sin(theta) / kappa + half * math.cos(theta),
        ]
    )
    np.testing.assert_allclose(x[:, -1], arc_tip, atol=2e-3 * bent_m)


def test_fused_step_matches_pyelastica_on_the_same_graded_rod():
    # PyElastica 1.0's PositionVerlet / OneEndFixedBC on this rod, stored by
    # benchmarks/pyelastica_reference.py (which reruns it and compares: its kernels take
    # some 25 s of CPU to compile in a fresh process, too long for every test run).
    ref = np.load(DATA / "pyelastica_graded_rod.npz")
    ones = np.ones(ref["youngs_pa"].size)
    rod = RodArrays(
        ref["rest_lengths"], ref["youngs_pa"], ref["shear_pa"], radius_m=float(ref["radius_m"]),
        density_kg_m3=float(ref["density_kg_m3"]), inertia_scale=float(ref["inertia_scale"]),
        axial_scale=ones, torsion_scale=ones,
    )  # fmt: skip
    assert rod.n_elements == 18 and np.unique(ref["youngs_pa"]).size == 2  # graded
    x, q = _clamped_rod_run(rod, ref["tip_torque"], int(ref["steps"]), float(ref["dt_s"]), 1.0)
    scale = np.abs(ref["position"][:2]).max()
    assert scale > 1e-6  # it moved
    np.testing.assert_allclose(x, ref["position"], atol=1e-9 * scale + 1e-15)
    np.testing.assert_allclose(q, ref["directors"], atol=1e-9)


def _tendon_state(model, x, q, t_motor: float, tension_n: float):
    """Chain state of every tendon, all its segments at ``tension_n``, the motor at ``t_motor``."""
    n_t = model.betas.size
    n_pre, m, c_n = mech.chain_size(q.shape[2], model.first)
    return (
        np.full(n_t, t_motor), np.zeros((n_t, n_pre)), np.zeros((n_t, m)), np.zeros(n_t),
        model.anchors(x, q, 0.0, tension_n), np.zeros((n_t, c_n)), np.zeros((n_t, c_n)),
    )  # fmt: skip


@pytest.fixture(scope="module")
def one_bend_coil_plant() -> PhysicsPlant:
    return PhysicsPlant(_physics("one-bend", tendon_routing="coil"))


@pytest.mark.parametrize(("routing", "stick"), [("lumen", 1e9), ("coil", 1e9), ("lumen", None)])
def test_monotonic_pull_obeys_the_capstan_law(
    routing: str, stick: float | None, request: pytest.FixtureRequest
):
    # The rod settled in one bend and held still; every tendon loaded from slack to 1 N at
    # the motor, slowly (50 steps), with friction springs stiff enough that the stretch
    # carries every point past its pre-sliding distance (gross slip everywhere): each
    # point slips toward the motor at the capstan ratio. In coil routing the sheath's
    # wrap (the shaft's 90 deg) acts at its end, on the section's base node, whose spring
    # (P_K_SHEATH, N/m) is set as stiff. At the default k_s (2e6, None here) the lumen
    # tendons do so too: that is why it is the default (at session 5's 1e5 the tip kept
    # 0.90 of the tension for the law's 0.68). (The coil default's sheath end, 3e4 N/m, a
    # window of some 13 um at 1 N, is not slipped by the section's stretch of about 1 um
    # alone: the test below pulls.)
    name = "one_bend_plant" if routing == "lumen" else "one_bend_coil_plant"
    plant: PhysicsPlant = request.getfixturevalue(name)
    plant.reset()
    model = plant.model
    x, q = plant.state[0], plant.state[2]
    n_t = model.betas.size
    tens = _tendon_state(model, x, q, 0.0, 0.0)
    par = model.params.copy()
    par[mech.P_TENSION_CONTROL] = 1.0
    if stick is not None:
        par[mech.P_K_STICK] = stick  # N/m per metre: pre-sliding distances of nanometres
        par[mech.P_K_SHEATH] = stick  # N/m: a nanometre at 1 N (read in coil routing only)
    forces, torques = np.zeros_like(x), np.zeros((3, q.shape[2]))
    work = mech.tendon_workspace(n_t, q.shape[2], model.first, tens[1].shape[1])
    for k in range(50):
        forces[:], torques[:] = 0.0, 0.0
        tens[0][:] = (k + 1) / 50
        mech.tendon_step(
            x, q, model.rod.rest_lengths, model.rod.mass, model.betas, np.zeros(n_t), 0.0,
            par, forces,
            torques, tens, np.zeros(n_t), work,
        )  # fmt: skip
    pre_t, seg_t, mode = tens[1], tens[2], tens[5]
    assert np.all(mode[:, 1:] == mech.SLIP_IN)
    # Independently of the kernel: the turning angles of each tendon's polyline,
    # T_tip = exp(-mu W).
    turns = model.tendon_turns(x, q)
    for i in range(n_t):
        wrap = par[mech.P_W0] + turns[i]
        assert seg_t[i, -1] == pytest.approx(math.exp(-par[mech.P_MU_T] * wrap), rel=1e-9)
    if routing == "coil":  # the sheath's 90 deg, and its end takes the sheath's side
        assert turns.min() > math.radians(90.0)
        np.testing.assert_allclose(forces.sum(axis=1), 0.0, atol=1e-9)
        return
    # The bend costs the tendons on its inside and outside alike: 110 deg of wrap or more.
    assert seg_t[:, -1].max() < math.exp(-0.2 * math.radians(110.0))
    # The loads on the rod are internal to it but for the motor's pull on the entry.
    np.testing.assert_allclose(forces.sum(axis=1), -n_t * pre_t[0, 0] * q[2, :, 0], atol=1e-9)


@pytest.mark.parametrize("sheath", [None, 2e6 * 0.25 * 0.02 / 12])
def test_the_coil_sheath_end_obeys_the_capstan_law_while_pulling(sheath: float | None):
    # Tendon 0 pulled alone (0.8 mm at the motor's 4 mm/s) in coil routing, one bend,
    # the sheath's end tied by the default spring, 3e4 N/m (None here: a window of some
    # 13 um at 1 N, far below the tendon's travel there as the section bends): at frame
    # 5, while the motor still reels in, every point slips toward the motor, so the tip
    # keeps the law's share exp(-mu (W_0 + W)) of the motor's tension, the sheath's wrap
    # included (RodModel.tendon_turns, from the geometry alone; the chain was solved on
    # the step's half-step geometry, hence 1e-4, not rounding). At the end spring that was
    # the default until session 9, the rod's half of its segment (k_s l / 2 = 2e6 x 1/4
    # of a 20 mm / 12 element, 833 N/m: a window of about 0.5 mm at 1 N), the sheath's
    # end is still stuck and the tip keeps more than the law.
    from continuum_servo.sim.physics.probe import quiet_copy, step_frames

    update = {} if sheath is None else {"sheath_stick_n_per_m": sheath}
    env = _physics("one-bend", tendon_routing="coil", **update)
    sim = quiet_copy(SimulatedCatheter(env, seed=0))
    plant = sim._plant
    step_frames(sim, np.array([0.8, 0.0, 0.0, 0.0]), 5)
    assert plant.q_motor_mm[0] < 0.79  # still pulling
    par = plant.model.params
    wrap = par[mech.P_W0] + plant.model.tendon_turns(plant.state[0], plant.state[2])[0]
    share = plant.tension_n[0] / plant.motor_tension_n[0]
    law = math.exp(-par[mech.P_MU_T] * wrap)
    if sheath is not None:
        assert plant.state[13][0, 2] == mech.STICK  # the sheath's end
        assert share > 1.05 * law
        return
    assert np.all(plant.state[13][0, 1:] == mech.SLIP_IN)
    assert share == pytest.approx(law, rel=1e-4)


def _chain_cycle(amplitude_m: float, steps: int = 400):
    """A 6-segment tendon held at the motor, segment 3's length cycled once (sine).

    Returns the work the tendon does on its surroundings, ``-sum T dl`` (midpoint rule,
    exact for a linear elastic chain), the tensions' largest change, and the point states.
    """
    lam0 = np.array([0.35, 0.35, 0.006, 0.006, 0.006, 0.006])
    g = np.exp(0.2 * np.array([0.0, 0.35, 0.3, 0.2, 0.3, 0.1]))
    par = np.zeros(mech.N_PARAMS)
    par[mech.P_COMPLIANCE] = 6e-5
    kf = np.r_[0.0, 5e5 * 0.5 * (lam0[1:] + lam0[:-1])]
    # Every segment at 1 N, the friction springs relaxed, the motor holding its end.
    anchor = np.cumsum((lam0 * (1.0 - 6e-5 * 1.0))[::-1])[::-1].copy()
    mode, slack = np.zeros(6), np.zeros(6)
    a, t = np.empty(6), np.empty(6)
    mech.tendon_chain(lam0, g, kf, anchor, mode, slack, -1.0, 1.0, par, a, t)
    t0 = t.copy()
    work, lam_prev, t_prev = 0.0, lam0.copy(), t.copy()
    for k in range(1, steps + 1):
        lam = lam0.copy()
        lam[3] += amplitude_m * math.sin(2 * math.pi * k / steps)
        mech.tendon_chain(lam, g, kf, anchor, mode, slack, -1.0, t[-1], par, a, t)
        work -= 0.5 * (t + t_prev) @ (lam - lam_prev)
        lam_prev, t_prev = lam, t.copy()
    return work, np.abs(t - t0).max(), t0, mode


def test_a_stuck_tendon_does_no_work_over_a_closed_cycle():
    # Small enough that no point slips: the tendon is elastic, its work over the cycle 0
    # (a tension held while the length changes would do T * 0 = 0 here too, but it would
    # not return: the tensions end where they started only if the material is conserved).
    work, drift, t0, mode = _chain_cycle(2e-7)
    np.testing.assert_allclose(t0, 1.0, rtol=1e-9)
    assert np.all(mode == mech.STICK)
    assert abs(work) < 1e-6 * t0.max() * 2e-7
    assert drift < 1e-9
    # A larger cycle slips: the tendon only takes energy (friction), never gives it.
    work_slip, drift_slip, _, _ = _chain_cycle(5e-5)
    assert work_slip < -1e-9
    assert drift_slip > 1e-3  # and the slips leave the tensions changed: memory


def test_a_slip_that_reverses_sticks_in_the_same_step():
    # Two segments, one point (capstan ratio g), the motor holding T_0 = 1 N. Pulled, the
    # point slips away from the motor at T_1 = g T_0; the distal segment then shortened
    # by d: the point sticks at once, its friction spring k_f in series with the segment
    # (k_1 = 1 / (c' l_1) before, k_1' after): from the anchor the slip left,
    # T_1 = k_1' k_f / (k_1' + k_f) (g T_0 (1 / k_1 + 1 / k_f) - d), about
    # g T_0 - d k_1 k_f / (k_1 + k_f). (Kept slipping for
    # that step, the point held T_1 = g T_0 and its anchor slid back: energy from nowhere,
    # which kept coil routing's rod chattering under a held tension.)
    comp, g1, kf1 = 6e-5, math.exp(0.2 * 0.35), 5e4
    lam = np.array([0.35, 0.6])
    g, kf = np.array([1.0, g1]), np.array([0.0, kf1])
    par = np.zeros(mech.N_PARAMS)
    par[mech.P_COMPLIANCE] = comp
    anchor = np.array([0.95, 0.6 * (1.0 - comp)])  # the distal segment at 1 N
    mode, slack = np.zeros(2), np.zeros(2)
    a, t = np.empty(2), np.full(2, 1.0)
    for k in range(20):  # pulled by 1 um a step: slips past its 4 um pre-sliding window
        lam[1] = 0.6 + 1e-6 * k
        mech.tendon_chain(lam, g, kf, anchor, mode, slack, 1.0, t[-1], par, a, t)
    assert mode[1] == mech.SLIP_OUT
    assert t[1] == pytest.approx(g1, rel=1e-9)
    d, k1 = 3e-7, 1.0 / (comp * lam[1])
    lam[1] -= d
    mech.tendon_chain(lam, g, kf, anchor, mode, slack, 1.0, t[-1], par, a, t)
    k1_after = 1.0 / (comp * lam[1])
    expected = k1_after * kf1 / (k1_after + kf1) * (g1 * (1.0 / k1 + 1.0 / kf1) - d)
    assert mode[1] == mech.STICK
    assert t[1] == pytest.approx(expected, rel=1e-9)
    assert g1 - t[1] > 0.9 * d * k1 * kf1 / (k1 + kf1)  # it dropped: 5.4 mN, not 0


def test_coil_routing_is_at_rest_after_the_settle():
    # One bend, tendons in coil sheaths, the motors held at 0 after the settle: the rod
    # stays at rest. (Measured before the fix: the section's base nodes chattered at
    # about 6 kHz and 1.9 m/s, from the slip reversal above during the settle and the
    # tendons' explicit damper on the section's light nodes after it.)
    plant = PhysicsPlant(_physics("one-bend", tendon_routing="coil"))
    model, state = plant.model, plant.state
    zeros = np.zeros(model.betas.size)
    worst = 0.0
    for _ in range(40):  # 4000 steps, 56 ms
        model.run(state, zeros, zeros, 100)
        worst = max(worst, float(np.linalg.norm(state[1], axis=0).max()))
    assert worst < 1e-3  # m/s: the settle's last creep, no chatter


def _fastest_node_m_s(plant: PhysicsPlant, target, *, rate_limit_mm_s: float, tau_s: float):
    """The largest node speed over one camera frame (ten sub-steps of 1/300 s) toward
    ``target`` with these motors, from a copy.

    One frame, not the 0.4 s of the ramped pull: a step set-point whips the tip at once
    (1.9 m/s in its first sub-step), and the motors' ramp keeps it at 0.069 m/s over the
    frame as over the pull (measured), so the frame tells the two apart as the pull does.
    """
    import copy

    twin = copy.copy(plant)
    twin.state = tuple(a.copy() for a in plant.state)
    twin.rate_limit_mm_s, twin.motor_tau_s = rate_limit_mm_s, tau_s
    twin.reset()
    fastest = 0.0
    for _ in range(10):
        twin.substep(twin.clip_setpoint(target), 1 / 300)
        fastest = max(fastest, float(np.linalg.norm(twin.state[1], axis=0).max()))
    return fastest


def test_rod_stays_in_the_bore_while_pulled(one_bend_plant: PhysicsPlant):
    plant = one_bend_plant
    plant.reset()
    target = np.array([1.0, 0.6, -1.0, -0.6])
    q_prev, fastest = plant.q_motor_mm.copy(), 0.0
    for _ in range(10 * 12):  # 0.4 s: the motors reach the limit at 4 mm/s
        plant.substep(plant.clip_setpoint(target), 1 / 300)
        # The step set-point is ramped (rate limit), so the tip never whips.
        assert np.abs(plant.q_motor_mm - q_prev).max() <= plant.rate_limit_mm_s / 300 + 1e-12
        q_prev = plant.q_motor_mm.copy()
        fastest = max(fastest, float(np.linalg.norm(plant.state[1], axis=0).max()))
    assert fastest < WHIP_M_S
    # (The bound can fail: the same step set-point without the motors' ramp whips the tip.)
    assert _fastest_node_m_s(plant, target, rate_limit_mm_s=1e6, tau_s=0.0) > WHIP_M_S
    x = plant.state[0]
    model = plant.model
    gap = model.params[mech.P_GAP]
    worst = 0.0
    for k in range(model.n_shaft):
        centre = 0.5 * (x[:, k] + x[:, k + 1])
        c = np.array(closest_on_tube(model.tube.pieces, centre, 0, len(model.tube.pieces)))
        d = centre - c[:3]
        d -= (d @ c[3:]) * c[3:]
        worst = max(worst, np.linalg.norm(d) - gap)
    assert worst < 0.1 * gap  # at most 40 um into the 3.0 mm bore's wall
    assert plant.bending_rad @ plant.bending_rad > 0.3**2  # and it did bend
    plant.reset()


@pytest.mark.parametrize("dt_s", [1.35e-5, 1.4e-5, 1e-5, 1 / 300 / 250])
def test_a_frame_integrates_exactly_one_frame_of_rod_time(dt_s: float):
    # The rod's step is the largest one not above physics.dt_s that divides the motor
    # sub-step: 1 / (30 fps x 10 sub-steps) = 3.333 ms is 247 steps of 13.495 us at the
    # default 13.5 us (round(3.333 ms / 13.5 us) steps of 13.5 us would integrate 3.3345).
    env = _physics("no-bend")
    env = env.model_copy(update={"physics": env.physics.model_copy(update={"dt_s": dt_s})})
    model = build_rod_model(env)
    sub_s = 1.0 / (env.camera.fps * env.robot.substeps)
    steps = sub_s / model.dt_s
    assert model.dt_s <= dt_s and steps == pytest.approx(round(steps), abs=1e-9)
    assert round(steps) == math.ceil(sub_s / dt_s - 1e-9)
    assert model.params[mech.P_DT] == model.dt_s


def test_same_seed_same_frames():
    env = _physics("one-bend")
    frames = []
    for _ in range(2):
        sim = SimulatedCatheter(env, seed=3)
        sim.reset(seed=3)
        for _ in range(3):
            frame = sim.step(np.array([0.4, -0.2, -0.4, 0.2]))
        frames.append((frame, sim.tip2base))
    np.testing.assert_array_equal(frames[0][0], frames[1][0])
    np.testing.assert_array_equal(frames[0][1], frames[1][1])


def test_a_frame_is_one_call_of_the_fused_kernel(monkeypatch):
    # The ten motor sub-steps of a frame run in one numba call, and give exactly what ten
    # sub-step calls give (the motors, the hunting and the rod's ramps are the same
    # operations).
    env = _physics("one-bend")
    stepped, framed = PhysicsPlant(env), PhysicsPlant(env)
    rng = np.random.default_rng(0)
    stepped.reset(np.random.default_rng(5))
    framed.reset(np.random.default_rng(5))
    calls = []
    kernel = mech.advance
    monkeypatch.setattr(mech, "advance", lambda *args: calls.append(1) or kernel(*args))
    n_sub, dt = env.robot.substeps, 1.0 / env.camera.fps / env.robot.substeps
    for _ in range(2):
        target = stepped.clip_setpoint(rng.uniform(-0.6, 0.6, 4))
        for _ in range(n_sub):
            stepped.substep(target, dt)
        calls.clear()
        framed.substeps(target, dt, n_sub)
        assert len(calls) == 1
    for a, b in zip(stepped.state, framed.state, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(stepped.q_motor_mm, framed.q_motor_mm)
    assert stepped.t_s == framed.t_s


@pytest.mark.parametrize(
    ("update", "field"),
    [
        ({"shaft_diameter_mm": 3.0}, "physics.shaft_diameter_mm"),
        ({"dt_s": 1e-3}, "physics.dt_s"),
        ({"modelled_length_mm": 100.0}, "bends"),
        # A coil sheath's end spring of 1.83e5 N/m on each of the four tendons puts the
        # section's base node (17.5 mg) past 13.5 us: dt < 2 / sqrt((4 K + k) / m), 9.4 us.
        ({"tendon_routing": "coil", "sheath_stick_n_per_m": 1.83e5}, "physics.dt_s"),
    ],
)
def test_bad_physics_input_names_the_field(update: dict, field: str):
    env = load_environment("two-bend")
    env = env.model_copy(update={"physics": env.physics.model_copy(update=update)})
    with pytest.raises(InputError, match=f"field '{field}"):
        env.with_plant("physics")


def test_a_section_of_fewer_than_11_elements_is_refused(tmp_path):
    # Fewer elements in the 20 mm section make the tendons bowstring between their lumen
    # points (issue 17): the file is refused, naming the field.
    toml = tmp_path / "coarse.toml"
    toml.write_text("[physics]\nsection_elements = 10\n")
    with pytest.raises(InputError, match=r"physics\.section_elements") as exc:
        load_environment(toml)
    assert "\n" not in str(exc.value)
    toml.write_text("[physics]\nsection_elements = 11\n")
    assert load_environment(toml).physics.section_elements == 11


@pytest.mark.parametrize(("shaft", "factor"), [("polymer", 1.0), ("braided", 10.0), (4.5, 4.5)])
def test_shaft_sets_the_proximal_twist_spring(shaft: str | float, factor: float):
    # The straight proximal shaft's torsional spring is factor G J / L_p (docs/physics.md).
    env = _physics("one-bend", shaft=shaft)
    model = build_rod_model(env)
    cfg = env.physics
    radius = 0.5e-3 * cfg.shaft_diameter_mm
    g = cfg.shaft_modulus_mpa * 1e6 / (2 * (1 + cfg.poisson))
    l_p = 1e-3 * (cfg.catheter_length_mm - cfg.modelled_length_mm)
    expected = factor * g * math.pi * radius**4 / 2 / l_p
    assert model.params[mech.P_K_TW] == pytest.approx(expected, rel=1e-12)
    # ... and the modelled shaft in the tube twists as stiffly; the section does not.
    # (Couples on the Voronoi domains between elements k and k + 1: n_shaft - 1 of them
    # inside the shaft, one across its end.)
    polymer = build_rod_model(_physics("one-bend")).rod.bend
    n = model.n_shaft
    scaled = factor * polymer[2, : n - 1]
    np.testing.assert_allclose(model.rod.bend[2, : n - 1], scaled, rtol=1e-12)
    np.testing.assert_array_equal(model.rod.bend[2, n:], polymer[2, n:])
    np.testing.assert_array_equal(model.rod.bend[:2], polymer[:2])


def test_cli_rejects_a_tube_tighter_than_the_bore(tmp_path, capsys):
    from continuum_servo.cli import main

    toml = tmp_path / "tight.toml"
    toml.write_text('plant = "physics"\n[[bends]]\nangle_deg = 90\nradius_mm = 2\n')
    with pytest.raises(SystemExit) as exc:
        main(["snapshot", "--env", str(toml), "--out", str(tmp_path / "x.png")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bends.0.radius_mm" in err[0]


def test_probe_recovers_a_known_rotation_gain_and_anisotropy(tmp_path):
    from continuum_servo.sim.physics.probe import small_signal_map

    # Effect plant without play: M = g R(psi) diag(1 + a, 1 - a) near the straight pose.
    toml = tmp_path / "known.toml"
    toml.write_text(
        "roll_deg = 30.0\nroll_drift_deg_per_s = 0.0\nanisotropy = 0.2\n"
        "[friction]\nmu = 0.3\nbacklash_mm = 0.0\nhysteresis_mm = 0.0\n"
    )
    sim = SimulatedCatheter(load_environment(toml), seed=0)
    gain = sim.effects.gain
    for m in small_signal_map(sim, delta_mm=0.01, take_up_mm=0.01).values():
        assert m.rotation_deg == pytest.approx(30.0, abs=0.5)
        assert m.scale == pytest.approx(gain * math.sqrt(1.2 * 0.8), rel=0.02)
        assert m.anisotropy == pytest.approx(1.2 / 0.8, rel=0.02)


def test_snapshot_with_plant_physics_renders_the_rod_tip_view(tmp_path):
    import cv2

    from continuum_servo.cli import main

    out = tmp_path / "view.png"
    with pytest.raises(SystemExit) as exc:
        main(["snapshot", "--env", "one-bend", "--plant", "physics", "--out", str(out)])
    assert exc.value.code == 0
    view = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    effects = SimulatedCatheter(load_environment("one-bend"), seed=0).reset(seed=0)
    assert view.shape == effects.shape and view.std() > 10  # a textured scene, in view


def test_run_rejects_an_unknown_plant(capsys):
    from continuum_servo.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["run", "--env", "no-bend", "--plant", "rigid", "--seconds", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plant" in err[0]


@pytest.mark.parametrize("command", ["run", "reproduce", "sweep", "fake-robot", "snapshot"])
def test_plant_physics_checks_its_input_before_any_trial(command: str, tmp_path, capsys):
    # A bend tighter than the bore is fine for the effect model and impossible for the rod:
    # every command that takes --plant refuses it in one line naming the field, exit 2,
    # before a trial (or a server, or a frame) starts.
    from continuum_servo.cli import main

    toml = tmp_path / "tight.toml"
    toml.write_text("[[bends]]\nangle_deg = 90\nradius_mm = 2\n")
    out = tmp_path / "out"
    env, once = ["--env", str(toml)], ["--seconds", "1", "--no-progress"]
    argv = {
        "run": ["run", *env, *once, "--out", str(out)],
        "reproduce": ["reproduce", *env, *once, "--jobs", "1", "--out", str(out)],
        "sweep": [
            "sweep",
            *env,
            *once,
            "--param",
            "roll_deg=0,60",
            "--jobs",
            "1",
            "--out",
            str(out),
        ],
        "fake-robot": ["fake-robot", "--listen", "127.0.0.1:0", *env, "--seconds", "1"],
        "snapshot": ["snapshot", *env, "--out", str(tmp_path / "view.png")],
    }[command]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--plant", "physics"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bends.0.radius_mm" in err[0]
    written = [p for p in tmp_path.rglob("*") if p.suffix in (".csv", ".jsonl", ".png")]
    assert written == []
    # The effect model takes the same file.
    assert load_environment(toml).with_plant("effects").bends[0].radius_mm == 2.0


def test_run_with_plant_physics_closes_the_loop_one_frame_per_step(tmp_path):
    # `run --plant physics`: the servo on the rod, one row per camera frame at exactly
    # k / 30 s of simulated time, the tendons moved by the controller.
    import csv
    import json

    from continuum_servo.cli import main

    out = tmp_path / "run"
    argv = ["run", "--env", "one-bend", "--plant", "physics", "--seconds", "0.5"]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--no-progress", "--no-figures", "--out", str(out)])
    assert exc.value.code == 0
    assert json.loads((out / "study.json").read_text())["plant"] == "physics"
    (trial,) = (out / "trials").glob("*.csv")
    with trial.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 15  # 0.5 s: frame 0 and 14 steps of 1/30 s
    np.testing.assert_allclose([float(r["t_s"]) for r in rows], np.arange(15) / 30, atol=1e-6)
    assert max(abs(float(r["q1_motor_mm"])) for r in rows) > 0.01
    assert float(rows[0]["true_roll_deg"]) == pytest.approx(60.0, abs=0.5)  # the mount's
