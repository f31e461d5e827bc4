"""Plant and camera realism: backlash limit cycle, per-tendon spread, motor hunting, flicker."""

import math

import numpy as np
import pytest

from continuum_servo.geometry import rotation_matrix
from continuum_servo.kinematics import image_jacobian
from continuum_servo.sim import PHYSICS, Environment, SimulatedCatheter, load_environment
from continuum_servo.sim.plant import MotorHunting, PlayHysteresis

NO_FRICTION = {"mu": 0.0, "backlash_mm": 0.0, "hysteresis_mm": 0.0, "backlash_spread": 0.0}


# -- backlash limit cycle in a reduced loop -------------------------------------------------
def _reduced_loop(psi_rad: float, half_width: float, start: list[float], frames: int = 20000):
    """Integrating P loop through per-axis play and a roll: ``m <- m - k g R(psi) P(m)``.

    The reduced model of the uncorrected servo: the set-points ``m`` (2 axes, one per
    antagonistic pair, in image units) integrate the error, the tip follows through the
    pairs' play and the roll. Returns the per-axis peak amplitude of ``m`` over the last
    quarter.
    """
    play = PlayHysteresis(2, backlash_mm=2 * half_width, hysteresis_mm=0.0)
    rot = 0.68 * rotation_matrix(psi_rad)
    m = np.array(start, dtype=np.float64)
    tail = []
    for k in range(frames):
        m = m - 0.05 * rot @ play(m)
        if k >= 3 * frames // 4:
            tail.append(m.copy())
    tail = np.array(tail)
    return float(np.mean(tail.max(axis=0) - tail.min(axis=0)) / 2)


def _describing_function(amplitude: float, half_width: float) -> tuple[float, float]:
    """Gain and phase lag (rad) of the play operator's fundamental (Gelb and Vander Velde)."""
    beta = 1.0 - 2.0 * half_width / amplitude
    in_phase = (math.pi / 2 + math.asin(beta) + beta * math.sqrt(1 - beta * beta)) / math.pi
    quadrature = 4.0 * half_width / math.pi * (1.0 - half_width / amplitude) / amplitude
    return math.hypot(in_phase, quadrature), math.atan2(quadrature, in_phase)


def _predicted_amplitude(psi_rad: float, half_width: float) -> float:
    """Amplitude where the play's lag turns the loop neutral (bisection).

    A discrete integrator ``m <- m - c e^{i psi'} m`` is neutral at ``cos psi' = c / 2``;
    the play adds its lag ``phi(A)`` to the roll and scales ``c = k g N(A)``.
    """

    def excess(a: float) -> float:
        gain, lag = _describing_function(a, half_width)
        return psi_rad + lag - math.acos(0.05 * 0.68 * gain / 2)

    lo, hi = half_width * (1 + 1e-9), 100 * half_width
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("psi_deg", [60.0, 80.0])
def test_backlash_holds_the_uncorrected_loop_on_a_limit_cycle(psi_deg):
    """Without play the loop spirals in (psi < 90 deg); with play it orbits at the
    describing-function amplitude, reached from inside and from outside."""
    psi = math.radians(psi_deg)
    assert _reduced_loop(psi, 0.0, [1.0, 0.3]) < 1e-9
    inside = _reduced_loop(psi, 0.03, [0.05, 0.0])
    outside = _reduced_loop(psi, 0.03, [1.0, 0.3])
    assert inside == pytest.approx(outside, rel=1e-3)
    assert inside == pytest.approx(_predicted_amplitude(psi, 0.03), rel=0.05)
    # The play is positively homogeneous, so the orbit scales with its width.
    assert _reduced_loop(psi, 0.06, [1.0, 0.3]) == pytest.approx(2 * outside, rel=0.02)


def test_corrected_loop_comes_to_rest_inside_the_dead_band():
    """psi = 0 (a perfect correction): the play's lag cannot reach 90 deg, no orbit."""
    assert _reduced_loop(0.0, 0.03, [1.0, 0.3]) < 1e-6


# -- per-tendon backlash spread ---------------------------------------------------------------
def test_per_tendon_spread_scales_each_dead_band():
    op = PlayHysteresis(2, backlash_mm=0.1, hysteresis_mm=0.0)
    op.set_tendon_scale([0.5, 1.5])
    op(np.array([0.3, 0.3]))
    # Back 0.06 mm: beyond tendon 0's 0.05 mm band, inside tendon 1's 0.15 mm band.
    out = op(np.array([0.24, 0.24]))
    np.testing.assert_allclose(out, [0.24 + 0.025, 0.3 - 0.075], atol=1e-15)
    with pytest.raises(ValueError, match="tendon_scale"):
        op.set_tendon_scale([1.0, -0.1])


def test_spread_bends_the_motion_after_a_reversal_and_is_seeded():
    """After a diagonal reversal each tendon follows past its own seeded band, so the
    motion is no longer diagonal (the closed form per tendon)."""
    env = Environment(
        roll_deg=0.0,
        roll_drift_deg_per_s=0.0,
        noise_std=0.0,
        friction={"mu": 0.0, "backlash_mm": 0.1, "hysteresis_mm": 0.0, "backlash_spread": 0.5},
        robot={"hunting_mm": 0.0},
    )
    sim = SimulatedCatheter(env, seed=4)
    scale = sim._plant.tendon_scale
    assert np.all((scale >= 0.5) & (scale <= 1.5)) and np.ptp(scale) > 0.05
    again = SimulatedCatheter(env, seed=4)._plant.tendon_scale
    np.testing.assert_array_equal(scale, again)
    assert not np.array_equal(scale, SimulatedCatheter(env, seed=5)._plant.tendon_scale)
    # Pull tendons 0 and 1 (bend toward +x and +y), then release them part way.
    for _ in range(60):
        sim.step([0.4, 0.4, -0.4, -0.4])
    b0 = sim.bending_rad
    for _ in range(60):
        sim.step([0.25, 0.25, -0.25, -0.25])
    moved = sim.bending_rad - b0
    # Each tendon follows once it has crossed its own band (0.1 mm times its factor);
    # b = A^+ q_d averages a pair: b_x = (q_0 - q_2) / 2r, b_y = (q_1 - q_3) / 2r.
    travel = np.maximum(0.0, 0.15 - 0.1 * scale)
    expected = -np.array([travel[0] + travel[2], travel[1] + travel[3]]) / (2 * 0.8)
    np.testing.assert_allclose(moved, expected, atol=1e-9)


# -- motor hunting ----------------------------------------------------------------------------
@pytest.mark.parametrize("dt_s", [1 / 300, 1 / 30])
def test_hunting_is_ornstein_uhlenbeck_at_any_substep(dt_s):
    """Stationary std sigma and correlation exp(-s / tau) at lag s, whatever the sub-step."""
    sigma, tau = 0.002, 0.01
    hunt = MotorHunting(4, sigma, tau, np.random.default_rng(7))
    h = np.array([hunt.advance(dt_s).copy() for _ in range(40000)])
    assert h.std() == pytest.approx(sigma, rel=0.03)
    assert abs(h.mean()) < 0.03 * sigma
    lag = 1
    corr = np.mean(h[lag:] * h[:-lag]) / np.mean(h * h)
    assert corr == pytest.approx(math.exp(-lag * dt_s / tau), abs=0.02)
    # Tendons hunt independently.
    assert abs(np.corrcoef(h[:, 0], h[:, 1])[0, 1]) < 0.03


def test_hunting_jitters_the_view_by_the_closed_form_amount():
    """At rest the marker's frame-to-frame motion has variance
    ``g^2 2 sigma^2 (1 - e^{-T/tau}) ||J||_F^2`` (J: model Jacobian at the marker)."""
    env = load_environment("one-bend")
    sim = SimulatedCatheter(env, seed=2)
    fx = sim.effects
    assert (fx.hunting_mm, fx.hunting_tau_s) == (PHYSICS.hunting_mm, PHYSICS.hunting_tau_s)
    q = np.zeros(4)
    marks = []
    for _ in range(2000):
        sim.step(q)
        marks.append(sim.marker_px())
    steps = np.diff(np.array(marks), axis=0)
    jac = image_jacobian(q, sim.section, sim.camera, pixel=np.mean(marks, axis=0))
    var = fx.gain**2 * 2 * fx.hunting_mm**2 * -math.expm1(-sim.dt_s / fx.hunting_tau_s)
    expected = var * np.sum(jac**2)
    assert np.sum(steps.var(axis=0)) == pytest.approx(expected, rel=0.08)
    assert np.all(np.abs(steps.mean(axis=0)) < 0.05)
    # "a fraction of a pixel to a pixel per frame"
    assert 0.2 < math.sqrt(expected / 2) < 1.0


def test_hunting_off_leaves_the_tip_still():
    env = Environment(friction=NO_FRICTION, robot={"hunting_mm": 0.0}, roll_drift_deg_per_s=0.0)
    sim = SimulatedCatheter(env, seed=0)
    start = sim.marker_px()
    for _ in range(30):
        sim.step(np.zeros(4))
    np.testing.assert_array_equal(sim.marker_px(), start)


# -- LED flicker ------------------------------------------------------------------------------
def test_flicker_scales_the_whole_frame_with_the_asked_spread():
    """Noise-free frames of a still tip differ only by a global gain of std f."""
    f = 0.02
    env = Environment(noise_std=0.0, robot={"hunting_mm": 0.0}, camera={"flicker_std": f})
    sim = SimulatedCatheter(env, seed=3)
    steady = SimulatedCatheter(env.model_copy(update={"camera": env.camera.model_copy(
        update={"flicker_std": 0.0})}), seed=3).render().astype(np.float64)  # fmt: skip
    bright = steady > 100
    ratios = []
    for _ in range(400):
        frame = sim.render().astype(np.float64)
        ratio = frame[bright] / steady[bright]
        # One gain for the whole frame (up to uint8 rounding).
        assert np.ptp(ratio) < 4 * 1.0 / 100
        ratios.append(np.median(ratio))
    assert np.std(ratios) == pytest.approx(f, rel=0.15)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.005)


def test_new_effects_come_from_physics_and_keys_override_them():
    fx = load_environment("two-bend").effects
    assert fx.backlash_spread == PHYSICS.backlash_spread
    assert fx.flicker_std == PHYSICS.flicker_std
    env = Environment(
        friction={"backlash_spread": 0.1},
        robot={"hunting_mm": 0.004, "hunting_tau_s": 0.05},
        camera={"flicker_std": 0.0},
    )
    fx = env.effects
    assert (fx.backlash_spread, fx.hunting_mm, fx.hunting_tau_s, fx.flicker_std) == (
        0.1,
        0.004,
        0.05,
        0.0,
    )
