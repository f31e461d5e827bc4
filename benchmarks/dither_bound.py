"""Issue 11 item 5: how far the dither moves the tip's true image position from its rest.

Run: ``PYTHONPATH=src python benchmarks/dither_bound.py [--seconds 70] [--jobs 2]
[--dither KEY=VALUE ...]`` (``--dither``: a field of ``auto``'s ``DitherParams`` for both
measurements, e.g. ``bound_px=1``; values read as JSON, else as text). Two measurements,
printed as JSON lines (simulated quantities only):

- ``sim``: ``auto`` (its default dither) on the three presets with the motors' hunting
  off (``robot.hunting_mm = 0``: the hunting moves the true tip by itself, 0.35 px per
  axis, whatever the dither does), paper task, seeds 0 to 2; over the frames after the
  first 10 s on which the dither ran, the largest distance of the marker's true image
  position from its rest (its mean over the trial's last 20 s), and the 99th percentile;
  the same with ``excitation=false`` for the loop alone. ``local_max_px``: the largest
  distance from its local rest instead, the centred mean over two dither cycles (2 s):
  the loop's slow motion after convergence (re-centring a creeping roll) moves the rest
  itself, which the first measure counts as distance, this one does not.
- ``toy``: the closed loop without rendering of docs/method.md's table ("The dither's
  bound, measured in a closed loop without rendering"): a proportional loop through
  ``gain * P(set-point)`` (``P`` a play operator per axis), the observed tip jittering
  0.35 px per axis, the true tip not; the true tip's largest distance from the target
  once first within 0.5 px, for a first target and after a second one (a restart of the
  dither with its amplitude kept), seeds 0 to 2, ``auto``'s dither (the ``DitherParams``
  of :class:`~continuum_servo.correction.AutoParams`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp

import numpy as np

from continuum_servo.control import saturate
from continuum_servo.correction import AutoParams
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.sim import load_environment
from continuum_servo.sim.plant import PlayHysteresis

CASES = {  # dead bands (px of command per axis), hysteresis ramp (px), gain
    "none": ((0.0, 0.0), 0.0, 0.9),
    "6 and 26": ((6.0, 26.0), 0.0, 0.7),
    "one-bend": ((24.0, 30.0), 13.0, 0.68),
    "two-bend": ((40.0, 52.0), 21.0, 0.5),
    "10 and 10": ((10.0, 10.0), 0.0, 0.7),
}


def sim_trial(job: tuple[str, int, bool, float, dict]) -> dict[str, object]:
    env_name, seed, excitation, seconds, dither = job
    env = load_environment(env_name)
    env = env.model_copy(update={"robot": env.robot.model_copy(update={"hunting_mm": 0.0})})
    trial = Trial(
        TrialConfig(
            env=env,
            seed=seed,
            seconds=seconds,
            estimator="auto",
            estimator_params={"excitation": excitation, **({"dither": dither} if dither else {})},
        )
    )
    est = trial.estimator
    active = []
    rec = trial.run(lambda s, t: active.append(bool(est.dither is not None and est.dither.active)))
    t, tip = rec.t_s, rec.true_target_px
    rest = np.nanmean(tip[t >= t[-1] - 20.0], axis=0)
    sel = (t >= 10.0) & (np.array(active) if excitation else np.ones(len(t), bool))
    dist = np.linalg.norm(tip[sel] - rest, axis=1)
    dist = dist[np.isfinite(dist)]
    local = np.linalg.norm(
        tip - _centred_mean(tip, 2 * trial.estimator.params.dither.period_frames), axis=1
    )[sel]
    local = local[np.isfinite(local)]
    return {
        "kind": "sim",
        "env": env_name,
        "seed": seed,
        "excitation": excitation,
        "dither": dither,
        "frames": int(dist.size),
        "max_px": round(float(dist.max()), 3) if dist.size else None,
        "p99_px": round(float(np.percentile(dist, 99)), 3) if dist.size else None,
        "local_max_px": round(float(local.max()), 3) if local.size else None,
    }


def _centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of ``x`` (T, 2) over ``window`` frames centred on each (NaN near the ends)."""
    out = np.full_like(x, np.nan)
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    half = window // 2
    out[half : len(x) - half] = (c[window:] - c[: len(x) - window + 1])[
        : len(x) - 2 * half
    ] / window
    return out


def toy_loop(
    widths_px, hysteresis_px, gain, params: DitherParams, seed: int, jitter_px: float = 0.35
) -> tuple[list[float], Dither]:
    """The true tip's largest distance from the target once first within 0.5 px (NaN if
    never), for the first target and after the second (frames 0-1800, 1800-3000), and the
    dither at the end; ``tests/test_square_dither.py`` checks the bound with it."""
    rng = np.random.default_rng(seed)
    play = PlayHysteresis(2, 1.0, hysteresis_px / max(np.mean(widths_px), 1e-9))
    play.set_tendon_scale(np.asarray(widths_px) if np.any(widths_px) else np.zeros(2))
    dither = Dither(params)
    target, setpoint, tip, seen = np.array([-20.0, 15.0]), np.zeros(2), np.zeros(2), None
    frames, move_at = 3000, 1800
    distance = np.zeros(frames)
    for k in range(frames):
        if k == move_at:
            target = target + np.array([30.0, 10.0])
        observed = tip + jitter_px * rng.standard_normal(2)
        if seen is not None and dither.active:
            dither.observe(observed - seen)
        seen = observed
        u = saturate(0.05 * (target - observed), 4.0)
        c = u / gain
        setpoint = setpoint + c + dither.offset_step(u, gain, gain * np.eye(2), command_px=c)
        tip = gain * play(setpoint)
        distance[k] = np.linalg.norm(tip - target)
    worst = []
    for part in (distance[:move_at], distance[move_at:]):
        near = np.flatnonzero(part < 0.5)
        worst.append(float(np.max(part[near[0] :])) if len(near) else float("nan"))
    return worst, dither


def _key_value(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with the value read as JSON (``1``, ``null``), else as text."""
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--dither: expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=70.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--dither", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    dither = dict(_key_value(kv) for kv in args.dither)
    params = AutoParams(dither=dither).dither
    for case, (widths, hyst, gain) in CASES.items():
        rows = [
            [round(w, 3) for w in toy_loop(widths, hyst, gain, params, seed)[0]]
            for seed in range(3)
        ]
        print(json.dumps({"kind": "toy", "case": case, "dither": dither, "first_restart": rows}))
    jobs = [
        (env, seed, excitation, args.seconds, dither)
        for env in ("no-bend", "one-bend", "two-bend")
        for seed in range(3)
        for excitation in (True, False)
    ]
    with mp.Pool(args.jobs) as pool:
        for row in pool.imap(sim_trial, jobs):
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
