r"""What a sweep says: success rates, regions of convergence, figures.

- Success rate of ``k`` successes in ``n`` trials with its Wilson score interval
  (95 %, ``z = 1.96``):

  .. math:: \frac{\hat p + z^2/2n \pm z \sqrt{\hat p (1-\hat p)/n + z^2/4n^2}}{1 + z^2/n}

- Region of convergence of an estimator: rolls are cut into 15 deg bins
  ``[-180, -165), ..., [165, 180)``; a bin counts when it holds at least 20 trials, and
  the region is the longest run of adjacent counting bins (around the circle) whose
  success rate is at least 90 %. A bin with fewer trials ends a run: it was not measured.
- Maps: for each estimator, the two swept parameters whose binned success rates differ
  most across their ranges (the spread ``max - min`` of the rates of the parameter's 5
  equal-width bins, or of its values when it has at most 5, over bins holding at least 3
  trials), and the success rate over the grid of both.

Estimators are labelled ``iir_a0.95`` (the IIR filter with its alpha) or by name.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from continuum_servo.logs import atomic_write_text

__all__ = [
    "ROLL_BIN_DEG",
    "estimator_label",
    "format_region",
    "region_of_convergence",
    "roll_bins",
    "wilson_interval",
    "write_report",
]

ROLL_BIN_DEG = 15.0
MIN_BIN_TRIALS = 20
MIN_SUCCESS = 0.9
_Z95 = 1.959963984540054
_MAP_BINS = 5


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (module docstring); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def estimator_label(row: Mapping[str, Any]) -> str:
    """``iir_a0.95`` for the IIR filter, else the estimator's name."""
    if row["estimator"] == "iir":
        return f"iir_a{row['alpha']:g}"
    return str(row["estimator"])


def roll_bins(rows: Sequence[Mapping[str, Any]], width_deg: float = ROLL_BIN_DEG) -> list[dict]:
    """Trials per roll bin: ``[{"low_deg", "n", "k", "rate", "ci"}]``, from -180 upward."""
    n_bins = round(360.0 / width_deg)
    n = np.zeros(n_bins, dtype=int)
    k = np.zeros(n_bins, dtype=int)
    for r in rows:
        # A grid roll comes back through radians a hair off (-105.00000000000001): the
        # tolerance keeps it in its own bin, not the one below.
        b = math.floor(((float(r["roll_deg"]) + 180.0) % 360.0) / width_deg + 1e-9) % n_bins
        n[b] += 1
        k[b] += bool(r["converged"])
    return [
        {
            "low_deg": -180.0 + i * width_deg,
            "n": int(n[i]),
            "k": int(k[i]),
            "rate": k[i] / n[i] if n[i] else None,
            "ci": wilson_interval(int(k[i]), int(n[i])),
        }
        for i in range(n_bins)
    ]


def region_of_convergence(
    bins: Sequence[Mapping[str, Any]],
    *,
    min_trials: int = MIN_BIN_TRIALS,
    min_rate: float = MIN_SUCCESS,
) -> tuple[float, float] | None:
    """The longest circular run of good bins, ``(low_deg, high_deg)``; None if none.

    A good bin holds ``>= min_trials`` trials with a success rate ``>= min_rate``. All
    bins good gives ``(-180, 180)``. ``high_deg`` may pass 180 for a run across the cut
    (``(165, 195)`` is 165 deg to -165 deg).
    """
    good = [b["n"] >= min_trials and b["rate"] is not None and b["rate"] >= min_rate for b in bins]
    m = len(bins)
    if all(good):
        return -180.0, 180.0
    width = 360.0 / m
    best: tuple[int, int] | None = None  # (start, length)
    start = next(i for i in range(m) if not good[i]) + 1  # begin just after a bad bin
    run_start, run_len = 0, 0
    for j in range(m):
        i = (start + j) % m
        if good[i]:
            if run_len == 0:
                run_start = i
            run_len += 1
            if best is None or run_len > best[1]:
                best = (run_start, run_len)
        else:
            run_len = 0
    if best is None:
        return None
    low = -180.0 + best[0] * width
    return low, low + best[1] * width


def _fmt_rate(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] ({k}/{n})"


def format_region(region: tuple[float, float] | None) -> str:
    """A region of convergence as text: ``[low, high) deg``; a run across the +-180 deg cut
    as its two intervals and its width; ``the whole circle``; ``none measured``."""
    if region is None:
        return "none measured"
    low, high = region
    if high - low >= 360.0:
        return "the whole circle"
    if high > 180.0:  # a run across the cut: two intervals, one region
        return f"[{low:g}, 180) and [-180, {high - 360.0:g}) deg ({high - low:g} deg wide)"
    return f"[{low:g}, {high:g}) deg"


def _bins_of(values: Sequence[Any], kind_text: bool, lo: float, hi: float) -> list[Any]:
    """Bin key of each value: the value itself (texts, few values) or an equal-width bin."""
    distinct = sorted(set(values), key=str)
    if kind_text or len(distinct) <= _MAP_BINS:
        return list(values)
    width = (hi - lo) / _MAP_BINS or 1.0
    return [min(_MAP_BINS - 1, int((float(v) - lo) // width)) for v in values]


def _spread(rows: Sequence[Mapping[str, Any]], name: str) -> float:
    """``max - min`` of the success rates of the parameter's bins holding >= 3 trials."""
    values = [r[name] for r in rows]
    numeric = [float(v) for v in values if not isinstance(v, str)]
    keys = _bins_of(
        values,
        len(numeric) < len(values),
        min(numeric, default=0.0),
        max(numeric, default=1.0) + 1e-12,
    )
    rates = []
    for key in set(keys):
        hits = [bool(r["converged"]) for r, kk in zip(rows, keys, strict=True) if kk == key]
        if len(hits) >= 3:
            rates.append(sum(hits) / len(hits))
    return max(rates) - min(rates) if len(rates) >= 2 else 0.0


def map_parameters(rows: Sequence[Mapping[str, Any]], swept: Sequence[str]) -> list[str]:
    """The two swept parameters of the maps (module docstring), best first."""
    names = list(swept)
    ranked = sorted(names, key=lambda n: (-_spread(rows, n), names.index(n)))
    return ranked[:2]


def _by_estimator(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(estimator_label(r), []).append(r)
    return groups


def write_report(
    out_dir: str | Path,
    rows: Sequence[Mapping[str, Any]],
    design: Any,
    *,
    missing: int = 0,
    figures: bool = True,
) -> list[Path]:
    """Write ``summary.md``, ``fig_success_vs_roll.png`` and ``fig_map_<estimator>.png``.

    Returns the figures' paths; with ``figures=False`` only ``summary.md`` is written and
    the list is empty.
    """
    out = Path(out_dir)
    groups = _by_estimator(rows)
    swept = design.swept()
    lines = [
        "# Sweep summary",
        "",
        f"{len(rows)} trial(s) of {design.seconds:g} s in `{design.env}`; swept: "
        + (", ".join(f"`{s}`" for s in swept) or "nothing"),
        "",
        f"Region of convergence: the longest run of {ROLL_BIN_DEG:g} deg roll bins, each "
        f"with at least {MIN_BIN_TRIALS} trials and a success rate of at least "
        f"{100 * MIN_SUCCESS:.0f} %. Rates with Wilson 95 % intervals.",
        "",
        "| estimator | trials | success rate | region of convergence | bins with >= "
        f"{MIN_BIN_TRIALS} trials | map over |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    maps: dict[str, list[str]] = {}
    for label, group in groups.items():
        k = sum(bool(r["converged"]) for r in group)
        bins = roll_bins(group)
        counted = sum(b["n"] >= MIN_BIN_TRIALS for b in bins)
        maps[label] = map_parameters(group, swept) if len(swept) >= 2 else []
        lines.append(
            f"| {label} | {len(group)} | {_fmt_rate(k, len(group))} | "
            f"{format_region(region_of_convergence(bins))} | {counted} of {len(bins)} | "
            f"{' x '.join(maps[label]) or '-'} |"
        )
    lines += ["", "## Success rate per roll bin", ""]
    labels = list(groups)
    lines.append("| roll bin (deg) | " + " | ".join(labels) + " |")
    lines.append("| --- |" + " --- |" * len(labels))
    per_label = {label: roll_bins(g) for label, g in groups.items()}
    for i, b in enumerate(roll_bins(rows)):
        cells = [_fmt_rate(per_label[lb][i]["k"], per_label[lb][i]["n"]) for lb in labels]
        edges = f"[{b['low_deg']:g}, {b['low_deg'] + ROLL_BIN_DEG:g})"
        lines.append(f"| {edges} | " + " | ".join(cells) + " |")
    if missing:
        lines += ["", f"{missing} trial(s) of the design have no row yet (`--resume`)."]
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    if not figures:
        return []
    paths = [_plot_success_vs_roll(per_label, out / "fig_success_vs_roll.png")]
    for label, params in maps.items():
        if len(params) == 2:
            paths.append(_plot_map(groups[label], params, label, out / f"fig_map_{label}.png"))
    return paths


def _figure(**kw: Any) -> Any:
    from matplotlib.figure import Figure

    return Figure(**kw)


def _plot_success_vs_roll(per_label: Mapping[str, list[dict]], path: Path) -> Path:
    """Success rate per roll bin, a line per estimator, its Wilson 95 % band shaded."""
    fig = _figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for label, bins in per_label.items():
        used = [b for b in bins if b["n"]]
        x = np.array([b["low_deg"] + ROLL_BIN_DEG / 2 for b in used])
        rate = 100 * np.array([b["rate"] for b in used], dtype=float)
        ci = 100 * np.array([b["ci"] for b in used], dtype=float).reshape(-1, 2)
        (line,) = ax.plot(x, rate, marker="o", ms=3, lw=1.2, label=label)
        ax.fill_between(x, ci[:, 0], ci[:, 1], color=line.get_color(), alpha=0.12, lw=0)
    ax.set_xlim(-180, 180)
    ax.set_xticks(range(-180, 181, 45))
    ax.set_ylim(-2, 102)
    ax.set_xlabel(f"roll (deg), centres of {ROLL_BIN_DEG:g} deg bins")
    ax.set_ylabel("success rate (%), Wilson 95 % band")
    ax.legend(fontsize=8, ncols=3, loc="lower center")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    return path


def _plot_map(
    rows: Sequence[Mapping[str, Any]], params: Sequence[str], label: str, path: Path
) -> Path:
    """Success over two parameters: binned rate (colour) and every trial (marker)."""
    fig = _figure(figsize=(6, 5), layout="constrained")
    ax = fig.add_subplot()
    px, py = params
    x = [r[px] for r in rows]
    y = [r[py] for r in rows]
    text_x, text_y = isinstance(x[0], str), isinstance(y[0], str)
    cats_x = sorted(set(x)) if text_x else None
    cats_y = sorted(set(y)) if text_y else None
    xv = np.array([cats_x.index(v) for v in x] if cats_x else x, dtype=float)
    yv = np.array([cats_y.index(v) for v in y] if cats_y else y, dtype=float)
    ok = np.array([bool(r["converged"]) for r in rows])
    ex = _edges(xv, cats_x)
    ey = _edges(yv, cats_y)
    n, _, _ = np.histogram2d(xv, yv, bins=(ex, ey))
    k, _, _ = np.histogram2d(xv[ok], yv[ok], bins=(ex, ey))
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(n > 0, k / n, np.nan)
    mesh = ax.pcolormesh(ex, ey, 100 * rate.T, cmap="RdYlGn", vmin=0, vmax=100, alpha=0.8)
    fig.colorbar(mesh, ax=ax, label="success rate (%)")
    ax.scatter(xv[ok], yv[ok], s=10, marker="o", c="k", label="converged")
    ax.scatter(xv[~ok], yv[~ok], s=14, marker="x", c="k", label="not converged")
    if cats_x:
        ax.set_xticks(range(len(cats_x)), [Path(c).stem for c in cats_x])
    if cats_y:
        ax.set_yticks(range(len(cats_y)), [Path(c).stem for c in cats_y])
    ax.set_xlabel(px)
    ax.set_ylabel(py)
    ax.set_title(f"{label}: success over the two parameters whose rates differ most", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=110)
    return path


def _edges(v: np.ndarray, cats: list[str] | None) -> np.ndarray:
    if cats is not None or len(set(v.tolist())) <= _MAP_BINS:
        centres = np.unique(v)
        if centres.size == 1:
            return np.array([centres[0] - 0.5, centres[0] + 0.5])
        mid = (centres[1:] + centres[:-1]) / 2
        return np.concatenate(
            [[centres[0] - (mid[0] - centres[0])], mid, [centres[-1] + (centres[-1] - mid[-1])]]
        )
    return np.linspace(float(v.min()), float(v.max()) + 1e-9, _MAP_BINS + 1)
