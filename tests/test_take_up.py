"""The dead band's take-up: ``PlayModel`` learns its width, ``auto`` is not bent by it.

Known answers: through a plant ``v = M dP(x)`` (``P`` a play operator of width ``w`` on
each command axis, ``x`` the summed command) the width that explains the flows best is
the true one; a single known width marks exactly the frames inside the band. Closed loop
without rendering (a proportional loop through ``tip = M P(set-point)`` with one-bend's
and two-bend's dead bands and hysteresis ramps in px of command, the observed tip
jittering 0.35 px per axis as the hunting makes it, two antagonistic pairs with their own
bands behind a motor lag): ``auto`` ends within 4 deg of the rotation of ``M`` for rolls
across the circle (without the take-up model it reaches 4.7 deg on two-bend's bands).
"""

import math

import numpy as np
import pytest

from continuum_servo.adaptation import make_estimator
from continuum_servo.control import saturate
from continuum_servo.correction import TAKE_UP_WIDTHS_PX, MeasurementWindow, PlayModel
from continuum_servo.geometry import rotation_matrix, wrap_angle
from continuum_servo.sim.plant import PlayHysteresis


def _play(widths_px, hysteresis_px=0.0):
    """A 2-axis play operator of full widths ``widths_px`` (backlash plus the ramp)."""
    widths = np.asarray(widths_px, dtype=np.float64)
    mean = float(np.mean(widths))
    if mean == 0.0:
        return PlayHysteresis(2, 0.0, 0.0)
    backlash = 1.0 - hysteresis_px / mean
    play = PlayHysteresis(2, backlash, hysteresis_px / mean)
    play.set_tendon_scale(widths)
    return play


@pytest.mark.parametrize("true_width_px", [0.0, 24.0, 64.0])
def test_play_model_learns_the_dead_band_width(true_width_px):
    rng = np.random.default_rng(3)
    m = 0.6 * rotation_matrix(1.2)
    play, model = _play((true_width_px, true_width_px)), PlayModel(TAKE_UP_WIDTHS_PX)
    x, tip = np.zeros(2), np.zeros(2)
    for k in range(900):  # both axes swept back and forth, 60 px each way
        c = 2.0 * np.array([math.cos(2 * math.pi * k / 60), math.sin(2 * math.pi * k / 85)])
        x = x + c
        new_tip = m @ play(x)
        flow = new_tip - tip + 0.1 * rng.standard_normal(2)
        tip = new_tip
        model.advance(c, flow)
    assert model.width_px == true_width_px


def test_a_known_width_marks_the_frames_inside_the_band():
    win = MeasurementWindow(frames=100, dither_frames=4, take_up_widths_px=(40.0,))
    flags = []
    for k in range(40):  # 2 px a frame along x: the centred band ends after 20 px
        c = np.array([2.0, 0.0]) if k < 20 else np.array([-2.0, 0.0])
        win.add(c, np.zeros(2), dithered=False)
        flags.append(win._taking_up)
    # the first 10 frames inside the half band, then engaged; the reversal at frame 20
    # takes the whole band, 40 px: all 20 frames after it are inside it
    assert flags == [True] * 10 + [False] * 10 + [True] * 20
    win2 = MeasurementWindow(frames=5, dither_frames=4, take_up_widths_px=(40.0,))
    closed = []
    for _ in range(20):
        closed += win2.add(np.array([2.0, 0.0]), np.array([1.0, 0.0]), dithered=False)
    # windows close where the take-up ends; an engaged window's engaged command is its
    # command, a take-up window's is what left the band (nothing)
    assert [w.taken_up for w in closed] == [True, True, False, False]
    np.testing.assert_allclose(closed[0].engaged_px, 0.0)
    np.testing.assert_allclose(closed[-1].engaged_px, closed[-1].command_px)


def test_without_candidates_every_window_is_engaged():
    model = PlayModel(())
    assert not model.advance(np.array([3.0, -1.0]), np.zeros(2))
    np.testing.assert_allclose(model.last_engaged_px, [3.0, -1.0])
    assert model.width_px == 0.0
    assert make_estimator("vector").params.take_up_widths_px == ()
    assert make_estimator("affine").params.take_up_widths_px == ()
    assert make_estimator("auto").params.take_up_widths_px == TAKE_UP_WIDTHS_PX


class _Pairs:
    """Two antagonistic tendon pairs behind a motor lag: ``tip = gain R(roll) b``.

    Command axis ``j`` drives tendons ``j`` and ``j + 2`` by ``+x_j`` and ``-x_j``
    through a first-order lag (time constant 0.63 frame, 10 sub-steps), each tendon
    through its own play (``widths_px``, backlash plus a ramp of ``ramp`` of it), and
    the pair's output is ``b_j = (P_j - P_{j+2}) / 2``: after a reversal an axis starts
    to move at half its slope when the narrower of its tendons engages, and at its full
    slope when both have, so the approach's direction bends while they do.
    """

    def __init__(self, roll_rad, gain, widths_px, ramp):
        self.m = gain * rotation_matrix(roll_rad)
        self.play = PlayHysteresis(4, 1.0 - ramp, ramp)
        self.play.set_tendon_scale(np.asarray(widths_px, dtype=np.float64))
        self.motor = np.zeros(2)
        self.tip = np.zeros(2)

    def step(self, setpoint):
        for _ in range(10):
            self.motor = self.motor + (1.0 - math.exp(-0.063)) * (setpoint - self.motor)
            out = self.play(np.concatenate([self.motor, -self.motor]))
        self.tip = self.m @ (0.5 * (out[:2] - out[2:]))
        return self.tip


def _servo(est, plant, seed, frames=360):
    """Final ``theta_hat`` error against the plant's rotation (wrapped, deg) of a
    proportional loop, the observed tip jittering 0.35 px per axis."""
    rng = np.random.default_rng(seed)
    target = np.array([-75.0, 55.0])
    setpoint, seen, command = np.zeros(2), None, None
    for _ in range(frames):
        observed = plant.tip + 0.35 * rng.standard_normal(2)
        if seen is not None and command is not None:
            est.update(command_px=command, flow_px=observed - seen)
        seen = observed
        command = est.correct(saturate(0.05 * (target - observed), 4.0))
        setpoint = setpoint + command
        plant.step(setpoint)
    assert np.linalg.norm(plant.tip - target) < 3.0  # it converged
    roll = math.atan2(plant.m[1, 0], plant.m[0, 0])
    return math.degrees(float(wrap_angle(est.theta_hat_rad + roll)))


# one-bend's and two-bend's dead bands in px of command (backlash plus hysteresis, 35 and
# 58 px, each tendon with its own factor within the presets' +-30 %), ramps and gains
BENDS = {
    "one-bend": ((28.0, 42.0, 38.5, 26.25), 0.36, 0.68),
    "two-bend": ((72.5, 46.4, 52.2, 69.6), 0.34, 0.5),
}


@pytest.mark.parametrize("bend", sorted(BENDS))
def test_auto_learns_the_engaged_rotation_past_the_dead_bands(bend):
    widths, ramp, gain = BENDS[bend]
    rolls = np.radians([-150.0, -60.0, 30.0, 120.0, 170.0])
    errors = [
        _servo(make_estimator("auto"), _Pairs(r, gain, widths, ramp), seed)
        for seed, r in enumerate(rolls)
    ]
    assert max(abs(e) for e in errors) <= 4.0


def test_engaged_windows_read_the_rotation_where_the_take_up_bends_it():
    # a straight approach along (1, 0.3), then a reversal of the x axis alone: the raw
    # windows of the take-up read the direction bent by up to 76 deg; measured against
    # their engaged command (the learnt band), the windows that count as engaged do not
    plant = _Pairs(math.radians(80.0), 0.68, BENDS["one-bend"][0], BENDS["one-bend"][1])
    win = MeasurementWindow(frames=4, dither_frames=4, take_up_widths_px=TAKE_UP_WIDTHS_PX)
    commands = [np.array([3.0, 0.9])] * 40 + [np.array([-3.0, 0.9])] * 40
    setpoint, closed = np.zeros(2), []
    for c in commands:
        before = plant.tip.copy()
        setpoint = setpoint + c
        closed += win.add(c, plant.step(setpoint) - before, dithered=False)

    def error_deg(w, against):
        z = complex(*w.flow_px) / complex(*against)
        return abs(math.degrees(np.angle(z * np.exp(-1j * math.radians(80.0)))))

    moved = [w for w in closed if np.hypot(*w.flow_px) > 0.5]
    engaged = [w for w in moved if not w.taken_up]
    assert len(engaged) >= 12 and len(moved) - len(engaged) >= 2
    assert max(error_deg(w, w.command_px) for w in moved) > 60.0
    assert max(error_deg(w, w.engaged_px) for w in engaged) < 6.0
