"""Re-run orientation estimators offline on a recording, to tune alpha on real data.

The flow is recomputed from the recorded frames with the vision tracker (it is not read
from the CSV, so a different tracker configuration can be tried too) and paired with the
recorded command as online: the flow ``v_k`` over the interval ending at frame ``k``
answers the command ``c_{k-1}`` sent after frame ``k-1`` (docs/hardware.md). Every
estimator sees the same ``(c_{k-1}, v_k)`` pairs, so their estimates compare directly.

Offline the commands are those the *online* estimator produced; a replayed estimator
with another alpha would have sent other commands in closed loop. Because the
measurement ``atan2(v x c, v . c)`` observes the total correction ``-psi`` whatever
correction the command contained, the replayed estimate still converges to the angle
the rig needs: what a replay shows is how fast and how noisily each alpha gets there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from continuum_servo.adaptation import IIRParams, OrientationEstimator
from continuum_servo.errors import InputError, mention
from continuum_servo.estimate_file import build_estimator
from continuum_servo.logs import TrialCsvWriter
from continuum_servo.recording import Recording
from continuum_servo.vision.tracker import FeatureTracker, TrackerConfig

__all__ = [
    "ReplayResult",
    "estimators_for_replay",
    "plot_replay",
    "replay_recording",
    "write_replay",
]


@dataclass(frozen=True)
class ReplayResult:
    """Estimates over time from a replay.

    Attributes
    ----------
    t_s : ndarray, shape (K,)
    flow_px : ndarray, shape (K, 2)
        Recomputed flow, px/frame (zeros where invalid).
    flow_valid : ndarray of bool, shape (K,)
    flow_quality : ndarray, shape (K,)
    theta_hat_rad : dict of str to ndarray, shape (K,)
        Each estimator's estimate after frame k, by label.
    accepted : dict of str to ndarray of bool, shape (K,)
        Whether frame k's measurement passed that estimator's gates.
    recorded_theta_hat_rad : ndarray, shape (K,)
        The online estimate from the recording (NaN where absent).
    """

    t_s: NDArray[np.float64]
    flow_px: NDArray[np.float64]
    flow_valid: NDArray[np.bool_]
    flow_quality: NDArray[np.float64]
    theta_hat_rad: dict[str, NDArray[np.float64]]
    accepted: dict[str, NDArray[np.bool_]]
    recorded_theta_hat_rad: NDArray[np.float64]


def estimators_for_replay(
    name: str,
    alphas: Sequence[float],
    *,
    meta: Mapping[str, object] | None = None,
    params: Mapping[str, Any] | None = None,
) -> dict[str, OrientationEstimator]:
    """Estimators to compare, keyed by a label for the CSV and the plot.

    Parameters
    ----------
    name : {"iir", "kalman", "none", "vector", "affine", "auto"}
    alphas : sequence of float
        IIR weights to compare; empty: the recording's ``alpha`` from ``meta`` if it
        has one, else the IIR default. Only for ``iir``.
    meta : mapping, optional
        The recording's ``meta.json``.
    params : mapping, optional
        Further estimator parameters (``--estimator-param``); offline no command is
        corrected, so the new estimators' dither never runs.

    Raises
    ------
    InputError
        Field ``alphas`` with another estimator or an alpha outside [0, 1]; a bad
        parameter (naming the field ``estimator_param`` and the parameter).
    """
    extra = dict(params or {})
    if "alpha" in extra:
        raise InputError(f"give alpha with {mention('alphas')}", field="estimator_param")
    if name != "iir":
        if alphas:
            raise InputError(f"only the 'iir' estimator has alpha, not {name!r}", field="alphas")
        return {name: build_estimator(name, extra)}
    if not alphas:
        recorded = (meta or {}).get("alpha")
        alphas = [float(recorded) if isinstance(recorded, int | float) else IIRParams().alpha]
    out: dict[str, OrientationEstimator] = {}
    for a in alphas:
        if not 0.0 <= a <= 1.0:
            raise InputError(f"{a} not in [0, 1]", field="alphas")
        out[f"iir_alpha{a:g}"] = build_estimator("iir", {**extra, "alpha": a})
    return out


def replay_recording(
    recording: Recording,
    estimators: Mapping[str, OrientationEstimator],
    *,
    tracker_config: TrackerConfig | None = None,
    exclude_radius_px: float = 0.0,
) -> ReplayResult:
    """Recompute the flow of a recording and run each estimator on it.

    Parameters
    ----------
    recording : Recording
    estimators : mapping of label to OrientationEstimator
        Fresh estimators (they are updated in place).
    tracker_config : TrackerConfig, optional
    exclude_radius_px : float
        No corners within this radius of the recorded marker (0: no exclusion), as the
        online tracker did around the target.

    Returns
    -------
    ReplayResult
    """
    tracker = FeatureTracker(tracker_config)
    k_frames = len(recording)
    flow = np.zeros((k_frames, 2))
    valid = np.zeros(k_frames, dtype=bool)
    quality = np.zeros(k_frames)
    theta = {label: np.zeros(k_frames) for label in estimators}
    accepted = {label: np.zeros(k_frames, dtype=bool) for label in estimators}
    for k, frame in enumerate(recording.frames()):
        target = recording.target_px[k]
        exclude = (
            [(target, exclude_radius_px)]
            if exclude_radius_px > 0 and np.all(np.isfinite(target))
            else None
        )
        motion = tracker.update(frame, exclude=exclude)
        flow[k], valid[k], quality[k] = motion.flow, motion.valid, motion.quality
        command = recording.command_px[k - 1] if k > 0 else np.zeros(2)
        for label, est in estimators.items():
            accepted[label][k] = est.update(
                command_px=command, flow_px=motion.flow, valid=motion.valid, quality=motion.quality
            )
            theta[label][k] = est.theta_hat_rad
    return ReplayResult(
        t_s=recording.t_s.copy(),
        flow_px=flow,
        flow_valid=valid,
        flow_quality=quality,
        theta_hat_rad=theta,
        accepted=accepted,
        recorded_theta_hat_rad=recording.theta_hat_rad.copy(),
    )


def write_replay(result: ReplayResult, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``replay.csv`` and ``replay.png`` (theta_hat over time, degrees) to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = list(result.theta_hat_rad)
    columns = [
        "t_s", "flow_x_px", "flow_y_px", "flow_valid", "flow_quality", "recorded_theta_hat_deg",
        *(f"theta_hat_deg_{lb}" for lb in labels), *(f"accepted_{lb}" for lb in labels),
    ]  # fmt: skip
    csv_path = out / "replay.csv"
    with TrialCsvWriter(csv_path, columns) as writer:
        for k in range(len(result.t_s)):
            rec = result.recorded_theta_hat_rad[k]
            writer.write(
                {
                    "t_s": float(result.t_s[k]),
                    "flow_x_px": float(result.flow_px[k, 0]),
                    "flow_y_px": float(result.flow_px[k, 1]),
                    "flow_valid": bool(result.flow_valid[k]),
                    "flow_quality": float(result.flow_quality[k]),
                    "recorded_theta_hat_deg": math.degrees(rec) if math.isfinite(rec) else None,
                    **{
                        f"theta_hat_deg_{lb}": math.degrees(result.theta_hat_rad[lb][k])
                        for lb in labels
                    },
                    **{f"accepted_{lb}": bool(result.accepted[lb][k]) for lb in labels},
                }
            )
    png_path = out / "replay.png"
    plot_replay(result, png_path)
    return csv_path, png_path


def plot_replay(result: ReplayResult, path: str | Path) -> None:
    """Plot each replayed theta_hat (and the recorded one, dashed) in degrees over time.

    The figure is a :class:`matplotlib.figure.Figure` of its own (no pyplot, the caller's
    backend untouched).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 3.6), layout="constrained")
    ax = fig.subplots()
    for label, theta in result.theta_hat_rad.items():
        ax.plot(result.t_s, np.degrees(theta), label=label)
    if np.any(np.isfinite(result.recorded_theta_hat_rad)):
        ax.plot(
            result.t_s,
            np.degrees(result.recorded_theta_hat_rad),
            "k--",
            linewidth=1.0,
            label="recorded (online)",
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("theta_hat (deg)")
    ax.set_title("Orientation estimate replayed on recorded frames")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.savefig(path, dpi=110)
