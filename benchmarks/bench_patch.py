"""Accuracy and robustness of patch targets in closed loop, against the simulator's truth.

Run: ``python benchmarks/bench_patch.py [--seconds S] [--seeds N]``.

For every preset and texture (the generated fixture, scikit-image's ``astronaut`` and
``camera`` photographs written to a temporary file for ``--texture``), a trial servos a
``patch:auto`` target with the paper's IIR filter (alpha 0.95) and reports, from the
trial record:

- ``rms``/``max``: tracked-minus-true patch centre over the frames where it is tracked;
- ``lost``: frames without a fix (the presets' noise, LED flicker and motor hunting are
  on in every trial);
- ``blur``: the same with the ``blur`` fault on 10 % of the frames and for 1 s
  (``blur=0.1+2-3``): lost frames and the error on the blurred frames;
- ``occlude``: with ``occlude=2-3`` (which covers the patch): lost frames inside and
  outside the occlusion, and how long after it the patch was tracked again.

Targets (issue 16): rms at most 1 px on every texture; no frame lost to noise, flicker,
hunting or blur; lost during the occlusion and re-acquired after it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
from skimage import data

from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.sim import PRESETS, environment_with_faults, faults_from_spec, load_environment


def _textures(folder: Path) -> dict[str, str | None]:
    out: dict[str, str | None] = {"generated": None}
    for name in ("astronaut", "camera"):
        img = getattr(data, name)()
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
        path = folder / f"{name}.png"
        cv2.imwrite(str(path), bgr)
        out[name] = str(path)
    return out


def _trial(env_name: str, texture: str | None, faults: str, seconds: float, seed: int):
    env = load_environment(env_name)
    if texture is not None:
        env = env.with_texture(texture)
    if faults:
        env = environment_with_faults(env, faults_from_spec(faults))
    cfg = TrialConfig(env=env, alpha=0.95, seconds=seconds, target="patch:auto", seed=seed)
    return run_trial(cfg)


def _errors(rec, mask: np.ndarray) -> np.ndarray:
    tracked = mask & np.isfinite(rec.target_px[:, 0]) & np.isfinite(rec.true_target_px[:, 0])
    return np.linalg.norm(rec.target_px[tracked] - rec.true_target_px[tracked], axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--seeds", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        textures = _textures(Path(tmp))
        print(f"{'env':<9s} {'texture':<10s} {'seed':>4s} {'rms':>6s} {'max':>6s} {'lost':>5s}"
              f" | {'blur lost':>9s} {'blur rms':>8s} | {'occ lost in/out':>15s}"
              f" {'back after':>10s}")  # fmt: skip
        worst = 0.0
        for env_name in PRESETS:
            for tex_name, tex in textures.items():
                for seed in range(args.seeds):
                    clean = _trial(env_name, tex, "", args.seconds, seed)
                    err = _errors(clean, np.ones(clean.n_frames, bool))
                    lost = int(np.sum(~np.isfinite(clean.target_px[:, 0])))
                    blur = _trial(env_name, tex, "blur=0.1+2-3", args.seconds, seed)
                    blurred = np.array(["blur" in f for f in blur.faults])
                    blur_err = _errors(blur, blurred)
                    blur_lost = int(np.sum(~np.isfinite(blur.target_px[:, 0])))
                    occ = _trial(env_name, tex, "occlude=2-3", args.seconds, seed)
                    covered = np.array(["occlude" in f for f in occ.faults])
                    gone = ~np.isfinite(occ.target_px[:, 0])
                    after = np.flatnonzero(~gone & (occ.t_s >= 3.0))
                    back = f"{occ.t_s[after[0]] - 3.0:.3f} s" if after.size else "never"
                    rms = float(np.sqrt(np.mean(err**2)))
                    worst = max(worst, rms)
                    print(f"{env_name:<9s} {tex_name:<10s} {seed:4d} {rms:6.3f} {err.max():6.3f}"
                          f" {lost:5d} | {blur_lost:9d} {np.sqrt(np.mean(blur_err**2)):8.3f} |"
                          f" {int((gone & covered).sum()):>7d}/{int(covered.sum())}"
                          f" {int((gone & ~covered).sum()):>4d} {back:>10s}")  # fmt: skip
        print(f"worst rms {worst:.3f} px (target: <= 1 px); {args.seconds:g} s per trial")


if __name__ == "__main__":
    main()
