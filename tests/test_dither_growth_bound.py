"""The dither's growth step inside a dead band, bounded so that leaving the band keeps 1 px.

Inside a dead band the amplitude grows by ``min(A / 5, step_px)`` a cycle while the
tip's excursion reads below ``E* / 3``; the cycle that leaves the band then adds up to
``s step_px`` to the tip's radius (0.93 px at no-bend's gain), on top of the up to
``E* / 3`` it had: past 1 px. With ``bound_px`` the step is also at most
``(bound_px - E*) / s``, so that cycle adds at most ``bound_px - E*``. Plant: each
command axis through a play operator (a sharp dead band, no hysteresis ramp), the tip
``s P(set-point + dither)``, the set-point held (the dither alone), the tip's flow
observed exactly; the bands' half-widths swept over a grid finer than a growth step, so
that some band edges fall just past a step (where the unbounded step overshoots).
"""

from __future__ import annotations

import numpy as np
import pytest

from continuum_servo.correction import AutoParams
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.sim.plant import PlayHysteresis

# One growth step's span in steps of 0.1 px, a tenth of it: from A = 5 px on the amplitude
# grows by step_px = 1 px a cycle, so the band's edge meets every phase of the amplitude's
# steps once (bands a whole step wider meet the same phases: 1.094 / 1.131 px unbounded at
# 4.7 / 5.7, 1.012 / 1.052 at 4.8 / 5.8, measured over 3 to 6 px).
HALF_WIDTHS_PX = np.arange(4.6, 5.6, 0.1)
CYCLES = 40  # past the widest band (5.5 px from about 0.5 px) and settled


def _worst_radius_px(params: DitherParams, gain: float, half_widths_px: np.ndarray) -> float:
    """The tip's largest distance from its start (its rest: the play starts centred and
    the set-point is held) over ``CYCLES`` cycles, px; the dither must have engaged
    (both axes past their bands) by the end."""
    play = PlayHysteresis(2, 1.0, 0.0)
    play.set_tendon_scale(2.0 * half_widths_px)  # full widths, px of command
    dither = Dither(params)
    matrix = gain * np.eye(2)
    setpoint, tip, flow, worst = np.zeros(2), np.zeros(2), np.zeros(2), 0.0
    for _ in range(CYCLES * params.period_frames):
        dither.observe(flow)
        setpoint = setpoint + dither.offset_step([0.0, 0.0], gain, matrix)
        new_tip = gain * play(setpoint)
        flow, tip = new_tip - tip, new_tip
        worst = max(worst, float(np.hypot(*tip)))
    assert dither.engaged  # it does move the tip past both bands
    return worst


@pytest.mark.parametrize("gain", [0.5, 0.68, 0.93])
def test_bounded_growth_keeps_the_tip_within_one_px(gain):
    # auto's dither with the option (an option: docs/results.md, "Session 10")
    params = AutoParams().dither.model_copy(update={"bound_px": 1.0})
    worst = max(_worst_radius_px(params, gain, np.array([r, 4.5])) for r in HALF_WIDTHS_PX)
    assert worst <= 1.0


def test_unbounded_growth_overshoots_where_the_bound_holds():
    # the same sweep at no-bend's gain with the step min(A / 5, step_px) alone (the default)
    params = AutoParams().dither
    assert params.bound_px is None
    worst = max(_worst_radius_px(params, 0.93, np.array([r, 4.5])) for r in HALF_WIDTHS_PX)
    assert worst > 1.0


def test_the_bound_must_exceed_the_target():
    with pytest.raises(ValueError, match="bound_px"):
        DitherParams(target_px=0.5, bound_px=0.5)
