"""Pictures of a sweep (matplotlib, Agg backend, PNG).

* :func:`plot_heatmaps`: the paper's figure for one pane, one heatmap per detector side by side:
  x the unseen factor's values, y the seen factor's test values, each cell coloured and labelled
  with how many seeds flagged it (colour scale 0..number of seeds), the in-distribution column
  outlined. A cell with fewer finished seeds than the sweep has shows ``k/n``; one with none, ``-``.
* :func:`plot_harm_heatmap`: a harm sweep's pane: each cell coloured and labelled with the
  policy's return ratio (mean return over the in-distribution median, mean over seeds), the
  harmful cells framed in black, the in-distribution column outlined.
* :func:`plot_detection_vs_shift`: per detector, the share of rows flagged against the distance
  of the unseen value from its nominal value (the point at 0 is the false-positive rate), with
  95% Wilson intervals.

Figure sizes are fixed by the grid and the number of detectors (no tight bounding box), so a
file's pixel size is :func:`heatmap_size` / :data:`CURVE_SIZE` times ``dpi``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["plot_heatmaps", "plot_harm_heatmap", "plot_detection_vs_shift", "heatmap_size", "CURVE_SIZE", "DPI"]

DPI = 100
#: Inches of the detection-rate curve figure.
CURVE_SIZE = (6.0, 4.0)


def _figure(size: tuple[float, float], dpi: int):
    """A figure on its own Agg canvas: no pyplot, no global state, whatever backend is active."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def heatmap_size(n_detectors: int, n_unseen: int, n_seen: int) -> tuple[float, float]:
    """Figure size in inches of :func:`plot_heatmaps`."""
    width = max(n_detectors * (0.55 * n_unseen + 1.6) + 1.0, 6.0)
    height = 0.45 * n_seen + 2.3
    return (round(width, 2), round(height, 2))


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def plot_heatmaps(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                  seen_values: Sequence[float], nominal: float, n_seeds: int, path: str | Path, *,
                  unseen_factor: str = "unseen", seen_factor: str = "seen", title: str = "",
                  dpi: int = DPI) -> Path:
    """Write the heatmaps of ``counts`` (detector -> (flagged, total), shaped seen x unseen)."""
    import matplotlib
    from matplotlib.patches import Rectangle

    from galilai_detect.bench.active_sweep import is_nominal

    labels = list(counts)
    fig = _figure(heatmap_size(len(labels), len(unseen_values), len(seen_values)), dpi)
    axes = fig.subplots(1, len(labels), squeeze=False)
    cmap = matplotlib.colormaps["Reds"].with_extremes(bad="#d9d9d9")
    image = None
    id_cols = [j for j, u in enumerate(unseen_values) if is_nominal(u, nominal)]
    for ax, label in zip(axes[0], labels, strict=True):
        flagged, total = counts[label]
        shown = np.where(total > 0, flagged, np.nan).astype(float)
        image = ax.imshow(shown, cmap=cmap, vmin=0, vmax=max(n_seeds, 1), origin="lower", aspect="auto")
        for i in range(len(seen_values)):
            for j in range(len(unseen_values)):
                k, n = int(flagged[i, j]), int(total[i, j])
                text = "-" if n == 0 else (str(k) if n == n_seeds else f"{k}/{n}")
                dark = n > 0 and k > 0.6 * max(n_seeds, 1)
                ax.text(j, i, text, ha="center", va="center", fontsize=8, color="white" if dark else "black")
        for j in id_cols:
            ax.add_patch(Rectangle((j - 0.5, -0.5), 1, len(seen_values), fill=False, edgecolor="#1f77b4",
                                       linewidth=2.5))
        ax.set_xticks(range(len(unseen_values)), [_fmt(u) + ("\n(ID)" if j in id_cols else "")
                                                  for j, u in enumerate(unseen_values)], fontsize=7)
        ax.set_yticks(range(len(seen_values)), [_fmt(s) for s in seen_values], fontsize=7)
        ax.set_xlabel(f"{unseen_factor} (unseen)")
        ax.set_ylabel(f"{seen_factor} (seen, test values)")
        ax.set_title(label)
    if image is not None:
        bar = fig.colorbar(image, ax=axes[0].tolist(), label=f"seeds flagging OOTD (of {n_seeds})", shrink=0.9)
        if n_seeds <= 20:
            bar.set_ticks(range(0, max(n_seeds, 1) + 1, 1 if n_seeds <= 10 else 2))
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path


def plot_harm_heatmap(ratio: np.ndarray, harmful: np.ndarray, total: np.ndarray, unseen_values: Sequence[float],
                      seen_values: Sequence[float], nominal: float, path: str | Path, *,
                      unseen_factor: str = "unseen", seen_factor: str = "seen", title: str = "",
                      dpi: int = DPI) -> Path:
    """Write the return-ratio heatmap of a harm sweep (arrays shaped seen x unseen: the mean ratio,
    how many seeds found the cell harmful, how many have a finished row). A cell is framed in
    black when at least half its seeds found it harmful, and labelled ``k/n`` harmful seeds when
    there are several; one without rows shows ``-``."""
    import matplotlib
    from matplotlib.patches import Rectangle

    from galilai_detect.bench.active_sweep import is_nominal

    fig = _figure(heatmap_size(1, len(unseen_values), len(seen_values)), dpi)
    ax = fig.subplots()
    cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="#d9d9d9")
    shown = np.where(total > 0, ratio, np.nan).astype(float)
    image = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=1.2, origin="lower", aspect="auto")
    seeds = int(total.max()) if total.size else 0
    for i in range(len(seen_values)):
        for j in range(len(unseen_values)):
            n, k = int(total[i, j]), int(harmful[i, j])
            if n == 0 or not np.isfinite(shown[i, j]):
                ax.text(j, i, "-", ha="center", va="center", fontsize=8)
                continue
            text = f"{shown[i, j]:.2f}" + (f"\n{k}/{n}" if seeds > 1 and k else "")
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
            if 2 * k >= n and k:
                ax.add_patch(Rectangle((j - 0.45, i - 0.45), 0.9, 0.9, fill=False, edgecolor="black",
                                       linewidth=2.0))
    for j, u in enumerate(unseen_values):
        if is_nominal(u, nominal):
            ax.add_patch(Rectangle((j - 0.5, -0.5), 1, len(seen_values), fill=False, edgecolor="#1f77b4",
                                   linewidth=2.5))
    ax.set_xticks(range(len(unseen_values)), [_fmt(u) + ("\n(ID)" if is_nominal(u, nominal) else "")
                                              for u in unseen_values], fontsize=7)
    ax.set_yticks(range(len(seen_values)), [_fmt(s) for s in seen_values], fontsize=7)
    ax.set_xlabel(f"{unseen_factor} (unseen)")
    ax.set_ylabel(f"{seen_factor} (seen, test values)")
    fig.colorbar(image, ax=ax, label="return / in-distribution median", shrink=0.9)
    if title:
        ax.set_title(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (centre - half, centre + half)


def plot_detection_vs_shift(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                            nominal: float, path: str | Path, *, unseen_factor: str = "unseen",
                            title: str = "", dpi: int = DPI) -> Path:
    """Write the detection rate against ``|unseen - nominal|`` (columns summed over seen values)."""
    fig = _figure(CURVE_SIZE, dpi)
    ax = fig.subplots()
    shifts = np.abs(np.asarray(unseen_values, dtype=float) - nominal)
    order = np.argsort(shifts, kind="mergesort")
    for label, (flagged, total) in counts.items():
        k, n = flagged.sum(axis=0)[order], total.sum(axis=0)[order]
        has = n > 0
        rate = np.where(has, k / np.maximum(n, 1), np.nan)
        lo, hi = np.array([_wilson(int(a), int(b)) for a, b in zip(k, n, strict=True)]).T
        yerr = np.clip([rate[has] - lo[has], hi[has] - rate[has]], 0.0, None)  # clip rounding below 0
        ax.errorbar(shifts[order][has], rate[has], yerr=yerr,
                    marker="o", capsize=3, label=label)
    ax.set_xlabel(f"|{unseen_factor} - nominal|  (0: in distribution)")
    ax.set_ylabel("share of rows flagged OOTD")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path
