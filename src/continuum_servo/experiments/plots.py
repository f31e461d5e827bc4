"""Figures of the paper's study, drawn from measured trial series.

matplotlib is imported lazily so that the maths never depends on it, and every figure is a
:class:`matplotlib.figure.Figure` of its own: the caller's backend and pyplot state are
never touched. The figures read :class:`TrialSeries`, which a
:class:`~continuum_servo.experiments.trial.TrialRecord` is.

The target is the true one (the marker, or a patch target's fixture point).

- :func:`plot_distance`: pixel distance to the target over time, one panel per
  environment, one line per alpha (the paper's Fig. 5).
- :func:`plot_target_path`: the target's path in pixel space for two alphas in one
  environment (the paper's Fig. 1: alpha 1 against 0.95 in one-bend).
- :func:`plot_theta_hat`: theta_hat over time against the true correction.
- :func:`plot_sequence_paths`: the sequence task's path per target.
- :func:`plot_tracking_error`: the track task's error over time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "TrialSeries",
    "import_matplotlib",
    "plot_distance",
    "plot_sequence_paths",
    "plot_target_path",
    "plot_theta_hat",
    "plot_tracking_error",
]


class TrialSeries(Protocol):
    """What the figures read of a trial: a :class:`~continuum_servo.experiments.trial.
    TrialRecord` (the one trial result) has all of it."""

    @property
    def env(self) -> str: ...

    @property
    def estimator(self) -> str: ...

    @property
    def alpha(self) -> float: ...

    @property
    def seed(self) -> int: ...

    @property
    def label(self) -> str: ...

    @property
    def t_s(self) -> NDArray[np.float64]: ...  # (T,)

    @property
    def true_target_px(self) -> NDArray[np.float64]: ...  # (T, 2), NaN out of view

    @property
    def true_distance_px(self) -> NDArray[np.float64]: ...  # (T,)

    @property
    def theta_hat_deg(self) -> NDArray[np.float64]: ...  # (T,)

    @property
    def true_correction_deg(self) -> NDArray[np.float64]: ...  # (T,)

    @property
    def image_size_px(self) -> tuple[int, int]: ...  # (width, height)


def import_matplotlib() -> None:
    """Import what the figures draw with (the figure, and the Agg canvas with its fonts).

    About 0.3 s of CPU, paid by the first figure otherwise: :func:`~continuum_servo.
    experiments.study.run_study` calls it in a thread while the last trials run on fewer
    workers than cores, so that the figures that follow start without it.
    """
    import importlib

    # the figure, and savefig's canvas (which loads the font list)
    for name in ("matplotlib.figure", "matplotlib.backends.backend_agg"):
        importlib.import_module(name)


def _figure(figsize: tuple[float, float]) -> Figure:
    """A figure of its own (no pyplot): the caller's backend and figures are left alone."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def _envs(series: Sequence[TrialSeries]) -> list[str]:
    return list(dict.fromkeys(s.env for s in series))


def _colours(series: Sequence[TrialSeries]) -> dict[str, Any]:
    from matplotlib import colormaps

    labels = list(dict.fromkeys(s.label for s in sorted(series, key=lambda s: -s.alpha)))
    cmap = colormaps["tab10"]
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def _panels(
    series: Sequence[TrialSeries], ylabel: str, title: str
) -> tuple[Figure, Any, list[str]]:
    envs = _envs(series)
    fig = _figure((8.0, 2.6 * len(envs) + 0.6))
    axes = fig.subplots(len(envs), 1, sharex=True, squeeze=False)
    for ax, env in zip(axes[:, 0], envs, strict=True):
        ax.set_title(env, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    return fig, axes[:, 0], envs


def _save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def plot_distance(series: Sequence[TrialSeries], path: str | Path, *, tol_px: float = 10.0) -> Path:
    """Pixel distance to the target over time (the paper's Fig. 5); returns the PNG path."""
    fig, axes, envs = _panels(series, "distance (px)", "Pixel distance to target")
    colours = _colours(series)
    for ax, env in zip(axes, envs, strict=True):
        seen: set[str] = set()
        for s in (s for s in series if s.env == env):
            ax.plot(
                s.t_s,
                s.true_distance_px,
                color=colours[s.label],
                lw=1.0,
                label=None if s.label in seen else s.label,
            )
            seen.add(s.label)
        ax.axhline(tol_px, color="0.4", ls=":", lw=0.8)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def plot_tracking_error(
    series: Sequence[TrialSeries],
    path: str | Path,
    *,
    tol_px: float = 10.0,
    settle_s: float = 5.0,
) -> Path:
    """Track task: the true target's distance from the centre over time, a panel per env.

    The dotted line is the 10 px tolerance of the rms error, the dashed one the end of the
    first ``settle_s`` that the rms leaves out; returns the PNG path.
    """
    fig, axes, envs = _panels(series, "error (px)", "Tracking error, moving scene")
    colours = _colours(series)
    for ax, env in zip(axes, envs, strict=True):
        seen: set[str] = set()
        for s in (s for s in series if s.env == env):
            label = None if s.label in seen else s.label
            ax.plot(s.t_s, s.true_distance_px, color=colours[s.label], lw=1.0, label=label)
            seen.add(s.label)
        ax.axhline(tol_px, color="0.4", ls=":", lw=0.8)
        ax.axvline(settle_s, color="0.4", ls="--", lw=0.8)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def plot_theta_hat(series: Sequence[TrialSeries], path: str | Path) -> Path:
    """theta_hat over time, with the true correction dashed; returns the PNG path."""
    fig, axes, envs = _panels(series, "theta_hat (deg)", "Orientation estimate")
    colours = _colours(series)
    for ax, env in zip(axes, envs, strict=True):
        in_env = [s for s in series if s.env == env]
        seen: set[str] = set()
        for s in in_env:
            ax.plot(
                s.t_s,
                s.theta_hat_deg,
                color=colours[s.label],
                lw=1.0,
                label=None if s.label in seen else s.label,
            )
            seen.add(s.label)
        if in_env:
            ref = in_env[0]
            ax.plot(
                ref.t_s,
                ref.true_correction_deg,
                color="k",
                ls="--",
                lw=1.0,
                label="true correction (-roll)",
            )
        ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_sequence_paths(
    series: Sequence[Any], path: str | Path, *, max_panels: int = 4
) -> Path | None:
    """Sequence task: each target's true image path, one colour per target, a panel per trial.

    ``series`` are trial records with a ``target_index`` (T,); trials of a single target
    are left out. The path of target ``i`` runs from its activation to the end of its
    dwell; each starts at a dot. Returns the PNG path, or None without a sequence trial.
    """
    chosen = [s for s in series if s.target_index is not None and int(np.max(s.target_index)) > 0][
        :max_panels
    ]
    if not chosen:
        return None
    fig = _figure((4.2 * len(chosen), 4.2))
    axes = np.atleast_1d(fig.subplots(1, len(chosen)))
    for ax, s in zip(axes, chosen, strict=True):
        w, h = s.image_size_px
        for i in range(int(np.max(s.target_index)) + 1):
            xy = s.true_target_px[s.target_index == i]
            line = ax.plot(xy[:, 0], xy[:, 1], lw=1.0, label=f"target {i + 1}")
            first = np.flatnonzero(np.isfinite(xy[:, 0]))
            if first.size:
                ax.plot(*xy[first[0]], "o", color=line[0].get_color(), ms=4)
        ax.plot((w - 1) / 2, (h - 1) / 2, "k+", ms=12, mew=2)
        ax.set_xlim(-10, w + 10)
        ax.set_ylim(h + 10, -10)  # y down, as on screen
        ax.set_aspect("equal")
        ax.set_title(f"{s.env}, {s.label}, seed {s.seed}", fontsize=9)
        ax.set_xlabel("x (px)")
    axes[0].set_ylabel("y (px)")
    axes[0].legend(fontsize=7, loc="lower left")
    return _save(fig, path)


def plot_target_path(
    series: Sequence[TrialSeries],
    path: str | Path,
    *,
    env: str = "one-bend",
    alphas: tuple[float, float] = (1.0, 0.95),
) -> Path | None:
    """Target path in pixel space for two alphas in one environment (the paper's Fig. 1).

    Uses the first trial (lowest seed) of each alpha. Returns the PNG path, or None
    when ``series`` has no trial for that environment and those alphas.
    """
    chosen = []
    for a in alphas:
        cands = sorted(
            (
                s
                for s in series
                if s.env == env and abs(s.alpha - a) < 1e-9 and s.estimator in ("iir", "none")
            ),
            key=lambda s: s.seed,
        )
        if cands:
            chosen.append(cands[0])
    if not chosen:
        return None
    from matplotlib.patches import Rectangle

    fig = _figure((6.0, 5.8))
    ax = fig.subplots()
    w, h = chosen[0].image_size_px
    ax.add_patch(Rectangle((0, 0), w - 1, h - 1, fill=False, color="0.5", lw=1))
    cx, cy = (w - 1) / 2, (h - 1) / 2
    colours = _colours(chosen)
    for s in chosen:
        xy = s.true_target_px
        ax.plot(xy[:, 0], xy[:, 1], color=colours[s.label], lw=1.0, label=s.label)
        first = np.flatnonzero(np.isfinite(xy[:, 0]))
        if first.size:
            ax.plot(*xy[first[0]], "o", color=colours[s.label], ms=5)
    ax.plot(cx, cy, "k+", ms=14, mew=2, label="image centre")
    ax.set_xlim(-10, w + 10)
    ax.set_ylim(h + 10, -10)  # y down, as on screen
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"Target path in the image, {env}")
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)
