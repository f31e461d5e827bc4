"""Why the approach read the angle off the probe: a controlled experiment (issue 11).

Run: ``python benchmarks/take_up_truth.py [--envs one-bend,two-bend] [--seeds 3]
[--seconds 6] [--estimator-param key=json ...]``.

Each trial runs on a quiet copy of the preset: no motor hunting, no LED flicker, no
roll creep, image noise 0.5 grey levels (not 0: with a still tip and no noise two
frames are identical and the safety gate holds them as frozen). Per frame it records
the command ``c_k``, the measured flow ``v_{k+1}`` (the loop's own median over the
tracked corners), the marker's true image motion, the true motion of a 9 x 9 grid of
fixture points (their median: the flow field without the tracker's errors) and of the
fixture point under the image centre, and the probe's ``M`` (``sim.truth``). Over
4-frame windows of the approach (the first ``--seconds``) it prints the polar rotation
of the least-squares ``M`` fitted to ``(C, V)`` for each of those motions (where the
windows span both directions) and their Procrustes angle ``arg sum conj(C) V`` (the
rotation a similarity fit reads), against the probe's, twice: over the windows where
both command axes were past their dead bands (``engaged``), and over those where an
axis carrying more than 5 % of the command was still inside it (``take-up``), the band
being the plant's own (each tendon pair's backlash plus hysteresis, in px of command
through the model ``J^+``).

What it separates: if the flow were the culprit (a mean over the image where the probe
measures the target), the ``flow`` column would differ from the ``marker`` column; if
the plant's take-up is, the ``take-up`` rows differ from the probe and the ``engaged``
rows do not.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts
from continuum_servo.sim import load_environment

WINDOW = 4


def _quiet(env_name: str):
    env = load_environment(env_name)
    return env.model_copy(
        update={
            "noise_std": 0.5,
            "roll_drift_deg_per_s": 0.0,
            "robot": env.robot.model_copy(update={"hunting_mm": 0.0}),
            "camera": env.camera.model_copy(update={"flicker_std": 0.0}),
        }
    )


def _run(env_name: str, seed: int, seconds: float, params: dict) -> dict[str, np.ndarray]:
    """One quiet trial's per-frame signals (see the module docstring)."""
    trial = Trial(
        TrialConfig(
            env=_quiet(env_name),
            estimator="auto",
            seconds=seconds,
            seed=seed,
            estimator_params=params,
        )
    )
    sim = trial.sim.sim
    gx, gy = np.meshgrid(np.linspace(30, 370, 9), np.linspace(30, 350, 9))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    centre = sim.camera.centre_px
    prev: dict[str, np.ndarray] = {}
    rows: dict[str, list] = {"grid": [], "centre": []}

    def on_frame(step, truth) -> None:
        if prev:
            rows["grid"].append(np.median(sim.project_px(prev["grid"]) - grid, axis=0))
            rows["centre"].append(sim.project_px(prev["centre"]) - centre)
        else:
            rows["grid"].append(np.full(2, np.nan))
            rows["centre"].append(np.full(2, np.nan))
        prev["grid"] = np.array([sim.fixture_point_mm(g) for g in grid])
        prev["centre"] = sim.fixture_point_mm(centre)

    rec = trial.run(on_frame)
    plant = sim._plant
    half = plant._friction.half_widths_mm.max(axis=1)  # per tendon, mm
    jac = trial.loop.controller.jacobian.matrix(np.zeros(len(half)), rec.target_px[0])
    pinv = np.abs(np.linalg.pinv(jac))  # (n, 2): tendon mm per px along each axis
    # a command axis's band in px: the widest play of the tendons it moves (a pair's
    # response is full once both of its tendons are past their bands)
    band_px = np.array(
        [
            max(
                2.0 * half[i] / pinv[i, j]
                for i in np.flatnonzero(pinv[:, j] > 0.5 * pinv[:, j].max())
            )
            for j in range(2)
        ]
    )
    marker = np.vstack([np.full((1, 2), np.nan), np.diff(rec.true_target_px, axis=0)])
    return {
        "c": np.nan_to_num(rec.command_px),
        "flow": rec.flow_px,
        "marker": marker,
        "grid median": np.array(rows["grid"]),
        "centre": np.array(rows["centre"]),
        "M": rec.true_matrix,
        "band_px": band_px,
    }


def _engaged_frames(c: np.ndarray, band_px: np.ndarray) -> np.ndarray:
    """Per frame: every axis carrying > 5 % of the command was past its band (bool)."""
    x, y = np.zeros(2), np.zeros(2)
    ok = np.zeros(len(c), dtype=bool)
    for k, ck in enumerate(c):
        before = x - y
        x = x + ck
        y = np.clip(y, x - band_px / 2, x + band_px / 2)
        big = np.abs(ck) > 0.05 * np.max(np.abs(ck)) if np.any(ck) else np.zeros(2, bool)
        edge = np.sign(ck) * band_px / 2
        ok[k] = bool(np.any(ck)) and bool(
            np.all(~big | (np.abs(before - edge) < 1e-6 * np.maximum(band_px, 1)))
        )
    return ok


def _fit_rotation_deg(cs: np.ndarray, vs: np.ndarray) -> tuple[float, float]:
    """Polar rotation of the least-squares ``M`` (NaN where the windows span one
    direction only) and the Procrustes angle ``arg sum conj(C) V``, deg."""
    keep = np.all(np.isfinite(cs), 1) & np.all(np.isfinite(vs), 1)
    cs, vs = cs[keep], vs[keep]
    if len(cs) == 0:
        return math.nan, math.nan
    z = np.sum(np.conj(cs[:, 0] + 1j * cs[:, 1]) * (vs[:, 0] + 1j * vs[:, 1]))
    procrustes = math.degrees(np.angle(z))
    b = cs.T @ cs
    eig = np.linalg.eigvalsh(b) if len(cs) >= 3 else np.zeros(2)
    if eig[0] <= 0.01 * eig[1]:
        return math.nan, procrustes
    m = (vs.T @ cs) @ np.linalg.inv(b)
    return math.degrees(polar_parts(m)[0]), procrustes


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def main() -> None:
    """Print, per trial, the fitted rotations of each motion against the probe's."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", default="one-bend,two-bend")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--estimator-param", action="append", default=[], help="key=json")
    args = ap.parse_args()
    params = {k: json.loads(v) for k, v in (p.split("=", 1) for p in args.estimator_param)}
    names = ("flow", "marker", "grid median", "centre")
    print(f"{'env':9s} seed windows  probe  | " + " ".join(f"{n:>12s}" for n in names))
    for env_name in args.envs.split(","):
        for seed in range(args.seeds):
            d = _run(env_name, seed, args.seconds, params)
            c, engaged = d["c"], _engaged_frames(d["c"], d["band_px"])
            starts = np.arange(0, len(c) - WINDOW - 1, WINDOW)
            big = np.array([np.hypot(*c[i : i + WINDOW].sum(0)) > 2.0 for i in starts])
            eng = np.array([engaged[i : i + WINDOW].all() for i in starts])
            probe = np.array([math.degrees(polar_parts(d["M"][i])[0]) for i in starts])
            for label, sel in (("engaged", big & eng), ("take-up", big & ~eng)):
                idx = starts[sel]
                cs = np.array([c[i : i + WINDOW].sum(0) for i in idx]).reshape(-1, 2)
                fits = []
                for n in names:
                    vs = np.array([d[n][i + 1 : i + 1 + WINDOW].sum(0) for i in idx])
                    fits.append(_fit_rotation_deg(cs, vs.reshape(-1, 2)))
                pr = float(np.median(probe[sel])) if sel.any() else math.nan
                row = " ".join(f"{_wrap(a - pr):+6.1f}/{_wrap(b - pr):+5.1f}" for a, b in fits)
                print(f"{env_name:9s} {seed:4d} {label:7s} {sel.sum():3d} {pr:6.1f} | {row}")
    print("(each cell: the least-squares M's polar rotation / the Procrustes angle, minus")
    print("the probe's rotation, deg; nan where the windows span one direction only)")


if __name__ == "__main__":
    main()
