"""The circle dither started inside the dead band and centred on it (options, off by default).

After an approach the tendon pairs' plays sit at one edge of their bands. A circle of
radius ``A`` centred on the set-point then pushes each play by ``A`` on its first half
cycle, so a circle started wide (``start_band_fraction``: ``A_0 = E* / s + f w / 2``)
steps the tip out by about ``s f w / 2``; centred on the band's middle as the play model
places it (``centre_circle``) it moves the tip by at most ``E*`` at the start and then
searches the rest of the band as before, from ``A_0`` instead of ``E* / s``. Plant: each
command axis through a play operator (a sharp band, no hysteresis ramp), the tip
``s P(set-point + dither)``, the set-point ramped past both bands (the approach) and then
held, the tip's flow observed exactly (`dither_loop.py`).
"""

from __future__ import annotations

import numpy as np
import pytest

from continuum_servo.correction import AutoParams
from continuum_servo.excitation import DitherParams
from dither_loop import settled_dither_loop

# auto's dither with the session 11 options off (each test names the ones it turns on)
OFF = {"centre_circle": False, "start_band_fraction": None, "debias_noise": False}
GAIN = 0.68  # one-bend's learnt gain
HALF_WIDTH_PX = 10.0  # each band's half-width, px of command
BAND_PX = 1.5 * 2 * HALF_WIDTH_PX  # the take-up model's width: it reads 1.08 to 2.33 times wide
TARGET_PX = np.array([30.0, 24.0])  # the approach pushes both plays to their + edges
SETTLED = 300  # frames of the loop alone: the tip at the target, the plays at their edges
FRAMES = SETTLED + 30 * 30


def _run(**options: object) -> tuple[float, int | None]:
    """A proportional loop to the target through the plant, the dither on once settled.

    Returns the tip's largest distance from the target over the dither's first two
    cycles (its start; later the amplitude loop's regulation against a sharp band and
    the loop's re-centring move it by up to 1.4 to 3.5 px in this loop either way,
    docs/method.md's closed loop without rendering) and the cycle, counted from the
    dither's first frame, after which it is first engaged (None: never).
    """
    params = AutoParams().dither.model_copy(update={**OFF, **options})
    worst, engaged_at = 0.0, None
    loop = settled_dither_loop(
        params, FRAMES, gain=GAIN, half_width_px=HALF_WIDTH_PX, target_px=TARGET_PX,
        settled=SETTLED, band_px=BAND_PX,
    )  # fmt: skip
    for k, tip, dither in loop:
        if k < SETTLED:
            continue
        if k < SETTLED + 2 * params.period_frames:
            worst = max(worst, float(np.hypot(*(tip - TARGET_PX))))
        if engaged_at is None and dither.engaged:
            engaged_at = (k - SETTLED) // params.period_frames
    return worst, engaged_at


def test_the_default_starts_within_one_px_and_searches_the_whole_band():
    worst, engaged_at = _run()
    assert worst <= 1.0
    # from E* / s = 0.74 px at min(A / 5, 1) px a cycle: 11 cycles to 5 px, 6 more to 10.7
    assert engaged_at is not None and engaged_at >= 15


def test_started_inside_the_band_and_centred_it_starts_within_one_px_and_engages_sooner():
    worst, engaged_at = _run(centre_circle=True, start_band_fraction=0.4)
    assert worst <= 1.0
    # A_0 = 0.74 + 0.4 * 15 = 6.74 px: 4 cycles of 1 px to the band's edge, two to engage
    assert engaged_at is not None and engaged_at <= 8


def test_started_inside_the_band_but_not_centred_it_steps_the_tip_out():
    worst, _ = _run(start_band_fraction=0.4)
    # the first half cycle pushes each play by f w / 2 = 6 px: s 6 = 4.1 px per axis
    assert worst > 3.0


@pytest.mark.parametrize("fraction", [0.0, 1.5])
def test_the_start_fraction_is_validated(fraction):
    with pytest.raises(ValueError, match="start_band_fraction"):
        DitherParams(start_band_fraction=fraction)
