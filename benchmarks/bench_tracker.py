"""Cost of the feature tracker against the bare OpenCV calls it needs, on a servo-like clip.

Run: ``python benchmarks/bench_tracker.py``. One core (``cv2.setNumThreads(1)``).

It also prints the per-frame cost of the two target providers on simulator clips: the
ArUco marker detector (with its search window around the last centre, as in the loop)
on the frames of a marker trial, and the patch tracker (``patch:auto``, issue 16: at most
0.5 ms per frame) on the frames of a markerless patch trial, both one-bend, alpha 0.95,
seed 0, 6 s; each frame's best time over the repeats.

The clip: a 400 x 380 camera moving smoothly over a textured photograph (scikit-image
``astronaut`` at 2x, plus sensor noise from a seeded generator): a translation of up to
about 3 px per frame along a Lissajous path with a slow roll of +-3 deg and a slight zoom,
450 frames (15 s at 30 fps). The ground-truth motion of the image centre is known.

Targets (issue 3): the tracker's amortized per-frame cost (tracking, occasional
re-detection, forward-backward and border checks, aggregation, validity) at most 1.2x the
bare ``cv2.calcOpticalFlowPyrLK`` calls of its configuration on the same features (two
calls with the forward-backward check, one without), and re-detection on fewer than 10% of
the frames. The bare calls are timed on exactly the point sets the tracker tracked in each
frame (recorded in a first, untimed pass). Each frame is timed on its own in every repeat
and its best time kept, so that preemptions on a busy machine do not pollute the sums.
OpenCV's Python binding cannot take prebuilt
pyramids, so both sides build them inside each LK call: the comparison is like for like.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from skimage import data

from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.loop import make_target
from continuum_servo.sim import SimulatedCatheter
from continuum_servo.vision import FeatureTracker, TrackerConfig
from continuum_servo.vision.motion import AGGREGATORS

W, H = 400, 380
N_FRAMES = 450
REPEATS = 5


def servo_clip(n: int, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    """Frames and the true per-frame motion of the image centre, shape (n - 1, 2), px."""
    rng = np.random.default_rng(seed)
    tex = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    tex = cv2.resize(tex, (1024, 1024), interpolation=cv2.INTER_CUBIC)
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    k = np.arange(n)
    pos = np.stack(
        [512 + 150 * np.sin(2 * np.pi * k / 300), 512 + 150 * np.sin(2 * np.pi * k / 420)], 1
    )
    roll = np.radians(3.0) * np.sin(2 * np.pi * k / 250)
    zoom = 1.0 + 0.03 * np.sin(2 * np.pi * k / 350)
    maps = []
    frames = []
    for i in range(n):
        cr, sr = np.cos(roll[i]) / zoom[i], np.sin(roll[i]) / zoom[i]
        a = np.array([[cr, -sr], [sr, cr]])  # crop -> texture
        m = np.hstack([a, (pos[i] - a @ c)[:, None]])
        maps.append(m)
        f = cv2.warpAffine(tex, m, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        noise = rng.normal(0.0, 2.0, f.shape)
        frames.append(np.clip(f + noise, 0, 255).astype(np.uint8))
    truth = []
    for i in range(1, n):
        a1 = maps[i][:, :2]
        u = maps[i - 1][:, :2] @ c + maps[i - 1][:, 2]  # texture point at the old centre
        truth.append(np.linalg.solve(a1, u - maps[i][:, 2]) - c)
    return frames, np.array(truth)


def run_tracker(cfg: TrackerConfig, frames: list[np.ndarray]) -> np.ndarray:
    """Seconds spent in ``update`` for each frame after the first, shape (n - 1,)."""
    tracker = FeatureTracker(cfg)
    tracker.update(frames[0])
    out = np.empty(len(frames) - 1)
    clock = time.perf_counter
    for i in range(1, len(frames)):
        start = clock()
        tracker.update(frames[i])
        out[i - 1] = clock() - start
    return out


def run_bare(cfg: TrackerConfig, frames: list[np.ndarray], points: list[np.ndarray]) -> np.ndarray:
    """Seconds of the bare LK call(s) on the tracker's point sets, per frame, shape (n - 1,)."""
    lk = cfg.lk_params()
    fb = cfg.fb_check is not None
    out = np.empty(len(frames) - 1)
    clock = time.perf_counter
    for i in range(1, len(frames)):
        p0 = points[i]
        start = clock()
        p1, _, _ = cv2.calcOpticalFlowPyrLK(frames[i - 1], frames[i], p0, None, **lk)
        if fb:
            cv2.calcOpticalFlowPyrLK(frames[i], frames[i - 1], p1, None, **lk)
        out[i - 1] = clock() - start
    return out


def record(cfg: TrackerConfig, frames: list[np.ndarray], truth: np.ndarray):
    """Untimed pass: the point set tracked into each frame and the measurement errors."""
    tracker = FeatureTracker(cfg)
    points, motions = [], []
    for f in frames:
        points.append(tracker.points.reshape(-1, 1, 2).astype(np.float32))
        motions.append(tracker.update(f))
    valid = np.array([m.valid for m in motions[1:]])
    flow = np.array([m.flow for m in motions[1:]])
    err = np.linalg.norm(flow - truth, axis=1)[valid]
    n_tracks = np.array([len(p) for p in points[1:]])
    return points, tracker.n_redetections, valid, err, n_tracks, motions


def trial_clip(target: str, seconds: float = 6.0) -> list[np.ndarray]:
    """The frames a closed-loop one-bend trial to ``target`` saw (re-rendered, seed 0)."""
    cfg = TrialConfig(env="one-bend", alpha=0.95, seconds=seconds, target=target, seed=0)
    rec = run_trial(cfg)
    sim = SimulatedCatheter(cfg.environment(), seed=0)
    frames = [sim.reset(seed=0)]
    frames += [sim.step(q) for q in rec.q_setpoint_mm[:-1]]
    return frames


def provider_ms(target: str, marker: str, frames: list[np.ndarray]) -> tuple[float, float]:
    """Mean over frames of each frame's best ``locate`` time (ms), and the share found."""
    best = np.full(len(frames), np.inf)
    found = 0
    clock = time.perf_counter
    for _ in range(REPEATS):
        provider = make_target(target, marker, seed=0)
        found = 0
        for i, f in enumerate(frames):
            start = clock()
            fix = provider.locate(f, i / 30.0)
            best[i] = min(best[i], clock() - start)
            found += fix.px is not None
    return 1e3 * float(best[1:].mean()), found / len(frames)


def targets() -> None:
    """Per-frame cost of the marker detector and the patch tracker on simulator clips."""
    marker_ms, marker_found = provider_ms("marker", "aruco", trial_clip("marker"))
    patch_ms, patch_found = provider_ms("patch:auto", "aruco", trial_clip("patch:auto"))
    print(f"target: aruco marker {marker_ms:.3f} ms/frame (found {100 * marker_found:.0f}%), "
          f"patch tracker {patch_ms:.3f} ms/frame (tracked {100 * patch_found:.0f}%), "
          f"ratio {patch_ms / marker_ms:.2f}; target: patch <= 0.5 ms")  # fmt: skip


def main() -> None:
    cv2.setNumThreads(1)
    frames, truth = servo_clip(N_FRAMES)
    speed = np.linalg.norm(truth, axis=1)
    print(f"clip: {N_FRAMES} frames {W}x{H}, centre motion mean {speed.mean():.2f}, "
          f"max {speed.max():.2f} px/frame")  # fmt: skip
    print(f"{'configuration':<30s} {'tracker':>9s} {'bare LK':>9s} {'ratio':>6s} "
          f"{'redetect':>9s} {'valid':>6s} {'tracks':>6s} {'err med/p95 px':>15s}")  # fmt: skip
    results = {}
    for aggregation in ("median", "similarity"):
        for fb in (1.0, None):
            cfg = TrackerConfig(aggregation=aggregation, fb_check=fb, max_features=100)
            points, n_redetect, valid, err, n_tracks, motions = record(cfg, frames, truth)
            t_tr, t_bare = [], []
            for _ in range(REPEATS):  # interleaved
                t_tr.append(run_tracker(cfg, frames))
                t_bare.append(run_bare(cfg, frames, points))
            # each frame's work is identical in every repeat: its best time drops the
            # preemptions of a shared machine; the sum over frames is the amortized cost
            tr_ms = 1e3 * np.min(t_tr, axis=0).mean()
            bare_ms = 1e3 * np.min(t_bare, axis=0).mean()
            redetect = (n_redetect - 1) / (len(frames) - 1)  # the first detection excluded
            calls = "2 LK calls" if fb else "1 LK call"
            label = f"{aggregation}, fb {'on' if fb else 'off'} ({calls})"
            print(f"{label:<30s} {tr_ms:7.3f}ms {bare_ms:7.3f}ms {tr_ms / bare_ms:6.3f} "
                  f"{100 * redetect:8.1f}% {100 * valid.mean():5.1f}% {n_tracks.mean():6.1f} "
                  f"{np.median(err):7.3f}/{np.percentile(err, 95):.3f}")  # fmt: skip
            results[(aggregation, fb)] = motions
    # aggregation alone, on the tracks of the clip
    pairs = [(m.points_prev, m.points_curr) for m in results[("median", 1.0)] if m.n_tracks >= 8]
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    clock = time.perf_counter
    for name, fn in AGGREGATORS.items():
        per_call = np.full(len(pairs), np.inf)
        for _ in range(REPEATS):
            for j, (pp, pc) in enumerate(pairs):
                start = clock()
                fn(pp, pc, c, 1.0, 0.25)
                per_call[j] = min(per_call[j], clock() - start)
        print(f"aggregation '{name}' alone: {1e6 * per_call.mean():7.1f} us per frame")
    print("targets: ratio <= 1.2, re-detection < 10% of frames")
    targets()


if __name__ == "__main__":
    main()
