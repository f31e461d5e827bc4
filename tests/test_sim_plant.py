"""The plant: motor lag and limits, capstan gain, backlash, hysteresis, anisotropy, roll."""

import copy
import math

import numpy as np
import pytest

from continuum_servo.kinematics import TendonSection, tendons_from_bending
from continuum_servo.sim import Environment, SimulatedCatheter, load_environment
from continuum_servo.sim.plant import PlayHysteresis, motor_substep

NO_FRICTION = {"mu": 0.0, "backlash_mm": 0.0, "hysteresis_mm": 0.0, "backlash_spread": 0.0}


def _sim(**keys) -> SimulatedCatheter:
    """An ideal plant (no friction, roll, hunting or noise) but for the given keys."""
    keys.setdefault("friction", NO_FRICTION)
    keys["robot"] = {"hunting_mm": 0.0, **keys.get("robot", {})}
    keys.setdefault("roll_deg", 0.0)
    keys.setdefault("roll_drift_deg_per_s", 0.0)
    keys.setdefault("noise_std", 0.0)
    return SimulatedCatheter(Environment(**keys), seed=0)


def test_motor_lag_is_first_order_at_any_substep_count():
    """Below the rate limit, one frame gives q* (1 - exp(-T / tau)) exactly."""
    for substeps in (1, 10, 37):
        sim = _sim(robot={"substeps": substeps})
        target = np.array([0.05, -0.02, 0.0, 0.01])
        sim.step(target)
        expected = target * -math.expm1(-(1 / 30) / 0.03)
        np.testing.assert_allclose(sim.q_motor_mm, expected, rtol=1e-12, atol=1e-15)
        assert sim.t_s == pytest.approx(1 / 30)


def test_motor_rate_and_position_limits():
    sim = _sim()
    sim.step([1.0, 0.0, -1.0, 0.0])  # far step: rate limited through the whole frame
    np.testing.assert_allclose(sim.q_motor_mm, [4.0 / 30, 0, -4.0 / 30, 0], rtol=1e-12)
    for _ in range(90):
        sim.step([5.0, 0.0, -5.0, 0.3])
    np.testing.assert_allclose(sim.q_motor_mm, [1.0, 0.0, -1.0, 0.3], atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        sim.step([0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        sim.step([np.nan, 0, 0, 0])


def test_motor_substep_without_lag_is_rate_limited_only():
    q = motor_substep(np.zeros(2), np.array([1.0, -0.001]), 0.01, 0.0, 2.0)
    np.testing.assert_allclose(q, [0.02, -0.001])


def test_capstan_gain_scales_the_bending():
    """b = exp(-mu W) A^+ q with W the residual plus bend wrap."""
    section = TendonSection()
    sim = _sim(bends=[{"angle_deg": 90, "radius_mm": 30}], friction={**NO_FRICTION, "mu": 0.3})
    b_cmd = np.array([0.2, -0.1])
    q = tendons_from_bending(b_cmd, section)
    for _ in range(60):
        sim.step(q)
    wrap = math.radians(20 + 90)
    np.testing.assert_allclose(sim.bending_rad, math.exp(-0.3 * wrap) * b_cmd, rtol=1e-9)


def test_backlash_holds_the_tip_for_its_width_after_a_reversal():
    op = PlayHysteresis(1, backlash_mm=0.1, hysteresis_mm=0.0)
    out = [op(np.array([x]))[0] for x in (0.3, 0.25, 0.2, 0.15, 0.1)]
    # Up to 0.3: lags by half the band. Back 0.1 mm of travel: still. Then follows.
    np.testing.assert_allclose(out, [0.25, 0.25, 0.25, 0.2, 0.15], atol=1e-15)


def test_hysteresis_loop_width_and_onset():
    backlash, hyst = 0.04, 0.1
    op = PlayHysteresis(1, backlash_mm=backlash, hysteresis_mm=hyst, n_elements=8)
    xs_up = np.linspace(0.0, 0.5, 501)
    up = np.array([op(np.array([x]))[0] for x in xs_up])
    xs_down = np.linspace(0.5, 0.0, 501)
    down = np.array([op(np.array([x]))[0] for x in xs_down])
    travel = 0.5 - xs_down
    # Still for the backlash, moving but slower than the input within the hysteresis,
    # then following with slope 1 at a lag of (backlash + hysteresis / 2) below the rise.
    assert np.all(down[travel <= backlash] == down[0])
    ramp = (travel > backlash + 1e-9) & (travel < backlash + hyst - 1e-9)
    assert np.all(np.diff(down)[ramp[1:]] > -0.001 - 1e-12)
    assert down[np.searchsorted(travel, backlash + hyst) + 5] < down[0]
    # (the rising branch is fully developed above backlash / 2 + hysteresis / 2)
    full = (travel > backlash + hyst + 1e-9) & (xs_down > (backlash + hyst) / 2 + 1e-9)
    width = np.interp(xs_down[full], xs_up, up) - down[full]
    np.testing.assert_allclose(width, -(backlash + hyst / 2), atol=1e-12)


def test_friction_delays_the_tip_after_a_reversal_in_the_sim():
    """A tendon pair reversed by less than the backlash does not move the tip."""
    sim = _sim(friction={**NO_FRICTION, "backlash_mm": 0.1})
    for _ in range(60):
        sim.step([0.3, 0.0, -0.3, 0.0])
    b_before = sim.bending_rad
    for _ in range(60):
        sim.step([0.22, 0.0, -0.22, 0.0])
    np.testing.assert_allclose(sim.bending_rad, b_before, atol=1e-12)
    for _ in range(60):
        sim.step([0.1, 0.0, -0.1, 0.0])
    np.testing.assert_allclose(sim.bending_rad, [(0.1 + 0.05) / 0.8, 0.0], atol=1e-12)


def test_anisotropy_is_a_shear_between_the_pairs():
    sim = _sim(anisotropy=0.25)
    b_cmd = np.array([0.1, 0.1])
    for _ in range(60):
        sim.step(tendons_from_bending(b_cmd, sim.section))
    np.testing.assert_allclose(sim.bending_rad, [0.125, 0.075], rtol=1e-9)


def test_roll_rotates_the_bending_and_creeps():
    sim = _sim(roll_deg=30.0, roll_drift_deg_per_s=10.0)
    b_cmd = np.array([0.2, 0.0])
    for _ in range(30):
        sim.step(tendons_from_bending(b_cmd, sim.section))
    assert sim.t_s == pytest.approx(1.0)
    assert math.degrees(sim.true_roll_rad) == pytest.approx(40.0)
    # At t = 1 s the motors have settled, so the bending is R(40 deg) b.
    angle = math.degrees(math.atan2(sim.bending_rad[1], sim.bending_rad[0]))
    assert angle == pytest.approx(40.0, abs=1e-6)
    assert np.hypot(*sim.bending_rad) == pytest.approx(0.2, rel=1e-9)


def test_a_frames_substeps_in_one_call_equal_one_call_each():
    """``substeps(n)`` is ``n`` calls of ``substep``, bit for bit, hunting and slack included."""
    sim = SimulatedCatheter(load_environment("two-bend"), seed=4)
    one, many = copy.deepcopy(sim._plant), copy.deepcopy(sim._plant)
    assert one._hunting is not None and one._friction._state.shape[1] > 1
    rng = np.random.default_rng(1)
    for k in range(300):  # 300 frames: the hunting refills its block of draws
        target = one.clip_setpoint(rng.normal(0.0, 0.7, 4))
        count, dt = int(rng.integers(0, 12)), float(rng.choice([1 / 300, 0.001]))
        if k == 150:
            one.set_slack(2)
            many.set_slack(2)
        for _ in range(count):
            one.substep(target, dt)
        many.substeps(target, dt, count)
        assert one.t_s == many.t_s
        for name in ("q_motor_mm", "q_distal_mm"):
            assert np.array_equal(getattr(one, name), getattr(many, name)), (k, name)


def test_play_operator_follows_a_path_as_one_call_per_step():
    """``follow`` on (T, n) inputs equals T calls, bit for bit, monotone paths or not."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        n, steps = int(rng.integers(1, 5)), int(rng.integers(1, 12))
        one = PlayHysteresis(n, rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.6))
        one.set_tendon_scale(rng.uniform(0.5, 1.5, n))
        path_op = copy.deepcopy(one)
        for kind in ("monotone", "random", "flat"):
            start = rng.normal(0.0, 0.5, (1, n))
            if kind == "monotone":  # each tendon one way, some up, some down
                moves = np.abs(rng.normal(0.0, 0.1, (steps, n))) * rng.choice([-1.0, 1.0], n)
            elif kind == "random":
                moves = rng.normal(0.0, 0.1, (steps, n))
            else:
                moves = np.zeros((steps, n))
            path = start + np.cumsum(moves, axis=0)
            for x in path:
                out_one = one(x)
            out_path = path_op.follow(path)
            assert out_path.tobytes() == out_one.tobytes(), kind
            assert path_op._state.tobytes() == one._state.tobytes(), kind
