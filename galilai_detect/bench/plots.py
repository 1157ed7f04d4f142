"""Pictures of a sweep (matplotlib on its own Agg canvas), sized to print at a paper's width.

* :func:`heatmap_figure` / :func:`plot_heatmaps`: the paper's figure for one pane, one heatmap
  per detector: x the unseen factor's values, y the seen factor's test values, each cell coloured
  (and, where a 7 pt label fits, labelled) with how many seeds flagged it (colour scale 0..number
  of seeds), the in-distribution column framed, the seen factor's training range marked by a bar
  beside the rows, each panel titled with its detector, false-positive rate (in-distribution
  column) and detection rate (the other columns). One y-label, one x-label and one colorbar for
  all panels; panels wrap onto rows when the width cannot hold them side by side. A cell with
  fewer finished seeds than the sweep has shows ``k/n``; one with none, ``-``.
* :func:`harm_figure` / :func:`plot_harm_heatmap`: a harm sweep's pane: each cell coloured and
  labelled with the policy's return ratio (mean return over the in-distribution median, mean
  over seeds), the harmful cells framed in black, the in-distribution column framed in blue.
* :func:`detection_vs_shift_figure` / :func:`plot_detection_vs_shift`: per detector, the share of
  rows flagged against the signed shift ``unseen - nominal`` (both sides kept apart; the point at
  0 is the false-positive rate), with 95% Wilson intervals; markers only at measured shifts,
  lines only between neighbouring measured ones, detectors with identical counts drawn side by
  side with their own marker and named as such, the legend below the axes.
* :func:`passive_figure`: a passive sweep's alarms: per shifted factor, each (detector,
  aggregate)'s detection rate per shift size and false-alarm rate against the calibrated target,
  and below them the detection delays (median and quartiles over every detected episode);
  :func:`passive_traces_figure`: the alarm statistic of the stored test episodes around their
  shift, with the threshold.

Sizes: a figure is ``width`` inches wide (:data:`WIDTHS`: ``"column"`` 3.5 in, ``"page"`` 7 in, or
any number of inches), its height following from the grid, and every text is at least
:data:`MIN_FONT` points at that size. The file type follows the path's suffix (``.png``,
``.pdf``, ``.svg``; :func:`save_figure` writes several); ``dpi`` matters for PNG only. Figures
are saved at their size (no tight bounding box), so a PNG is ``figure size x dpi`` pixels.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "plot_heatmaps", "plot_harm_heatmap", "plot_detection_vs_shift", "heatmap_figure", "harm_figure",
    "detection_vs_shift_figure", "passive_figure", "passive_traces_figure", "save_figure", "FigureStyle", "figure_width", "axis_decimals",
    "WIDTHS", "FORMATS", "MIN_FONT", "DPI",
]

#: Default PNG resolution (dots per inch): enough for print.
DPI = 300
#: Named figure widths in inches: one column and the full text width of a two-column paper.
WIDTHS = {"column": 3.5, "page": 7.0}
#: File types the figures are written as.
FORMATS = ("png", "pdf", "svg")
#: The smallest font size (points) of any text at the figure's size.
MIN_FONT = 7.0

_SMALL, _MEDIUM = 7.0, 8.0  # ticks, cell labels and legends; labels and titles
_ID_COLOUR, _TRAIN_COLOUR = "#1f77b4", "#2ca02c"


def figure_width(width: str | float) -> float:
    """Inches of a width given as ``"column"``, ``"page"`` or a number (``"5.5"`` too).

    Raises:
        ValueError: Neither a known name nor a number of inches from 2 to 20.
    """
    if isinstance(width, str):
        if width in WIDTHS:
            return WIDTHS[width]
        try:
            width = float(width)
        except ValueError:
            raise ValueError(f"figure width must be {' or '.join(WIDTHS)} or inches, got {width!r}") from None
    if isinstance(width, bool) or not isinstance(width, (int, float)) or not 2.0 <= width <= 20.0:
        raise ValueError(f"figure width must be from 2 to 20 inches, got {width!r}")
    return float(width)


@dataclass(frozen=True)
class FigureStyle:
    """How a report draws its figures.

    Attributes:
        width: Inches (:func:`figure_width` of a name or number).
        formats: File types, each of :data:`FORMATS`, written side by side (``x.png``, ``x.pdf``).
        dpi: PNG resolution.

    Raises:
        ValueError: An unknown format, none, or a dpi below 50.
    """

    width: float = WIDTHS["page"]
    formats: tuple[str, ...] = ("png",)
    dpi: int = DPI

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", figure_width(self.width))
        formats = tuple(dict.fromkeys(f.lower().lstrip(".") for f in self.formats))
        bad = [f for f in formats if f not in FORMATS]
        if bad or not formats:
            raise ValueError(f"figure formats must be among {', '.join(FORMATS)}, got {list(self.formats)}")
        object.__setattr__(self, "formats", formats)
        if isinstance(self.dpi, bool) or not isinstance(self.dpi, int) or self.dpi < 50:
            raise ValueError(f"dpi must be an int of at least 50, got {self.dpi!r}")


def save_figure(fig: Any, stem: str | Path, style: FigureStyle) -> list[Path]:
    """Write ``fig`` as ``stem.<format>`` for each of ``style``'s formats; return the paths."""
    return [_save(fig, f"{stem}.{fmt}", style.dpi) for fmt in style.formats]


def _save(fig: Any, path: str | Path, dpi: int) -> Path:
    import matplotlib

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    # the same figure gives the same file: no date in a PDF or SVG, no random ids in an SVG
    metadata = {"CreationDate": None} if fmt == "pdf" else ({"Date": None} if fmt == "svg" else None)
    # TrueType fonts in a PDF (Type 3 ones are refused by some publishers' checks)
    with matplotlib.rc_context({"svg.hashsalt": "galilai", "pdf.fonttype": 42}):
        fig.savefig(path, dpi=dpi, metadata=metadata)
    return path


_LEGEND_ROW = 0.2  # inches of one row of a figure's legend


def _figure(size: tuple[float, float], legend_rows: int = 0) -> tuple[Any, Any, Any]:
    """``(figure, main, strip)``: a figure on its own Agg canvas (no pyplot, no global state,
    whatever backend is active), the subfigure to draw in and, for ``legend_rows`` rows of legend,
    a strip below it to hold the legend (``None`` without): its own subfigure, as the constrained
    layout would put a figure legend over the super x-label."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    fig.get_layout_engine().set(w_pad=0.02, h_pad=0.02, wspace=0.03, hspace=0.03)
    FigureCanvasAgg(fig)
    if not legend_rows:
        return fig, fig, None
    strip = legend_rows * _LEGEND_ROW + 0.02
    main, bottom = fig.subfigures(2, 1, height_ratios=[size[1] - strip, strip], hspace=0.0)
    return fig, main, bottom


def _legend_shape(texts: Sequence[str], width: float) -> tuple[int, int]:
    """``(columns, rows)`` of a legend of ``texts`` across ``width`` inches."""
    entries = [_text_width(t) + 0.36 for t in texts]  # the handle, its gap and the spacing
    if not entries:
        return 1, 0
    for ncol in range(len(entries), 1, -1):
        rows = math.ceil(len(entries) / ncol)
        # matplotlib fills a legend's columns top to bottom, ``rows`` entries each
        if sum(max(entries[c:c + rows]) for c in range(0, len(entries), rows)) <= width - 0.1:
            return ncol, rows
    return 1, len(entries)


def _legend(strip: Any, handles: Sequence[Any] | None, ncol: int, **kwargs: Any) -> Any:
    """The legend in the strip :func:`_figure` kept below the axes."""
    options = dict(loc="center", ncol=ncol, fontsize=_SMALL, frameon=False, handlelength=1.6, columnspacing=1.2,
                   borderaxespad=0.0, borderpad=0.1, handletextpad=0.5)
    options.update(kwargs)
    return strip.legend(handles=handles, **options)


def _text_width(text: str, size: float = _SMALL) -> float:
    """Inches the widest line of ``text`` takes at ``size`` points in the default font."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath

    font = FontProperties(size=size)
    measure = TextToPath().get_text_width_height_descent
    return max((measure(line, font, ismath=False)[0] for line in text.split("\n") if line), default=0.0) / 72.0


def _wrap(text: str, width: float, size: float = _MEDIUM) -> str:
    """``text`` broken between words into lines that fit ``width`` inches at ``size`` points."""
    lines: list[str] = []
    for word in text.split():
        if lines and _text_width(f"{lines[-1]} {word}", size) <= width - 0.15:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return "\n".join(lines)


def axis_decimals(values: Sequence[float], max_decimals: int = 3) -> int:
    """The decimals that label every value of one axis alike: the fewest (up to ``max_decimals``)
    that keep the values apart and move none by more than 5% of the smallest gap between them
    or by more than 2% of itself (0.2% of the axis's span, for values near 0)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return 0
    gaps = np.diff(np.unique(v))
    gap = float(gaps.min()) if len(gaps) else math.inf
    span = float(v.max() - v.min())  # a value near 0 is judged against the axis, not itself
    for d in range(max_decimals + 1):
        r = np.round(v, d)
        err = np.abs(r - v)
        if len(np.unique(r)) == len(np.unique(v)) and np.all(err <= 0.05 * gap + 1e-12) \
                and np.all(err <= np.maximum(0.02 * np.abs(v), 0.002 * span) + 1e-12):
            return d
    return max_decimals


def _labels(values: Sequence[float]) -> list[str]:
    d = axis_decimals(values)
    out = [f"{round(float(v), d) + 0.0:.{d}f}" for v in values]  # + 0.0: no "-0.0"
    if len(set(out)) < len(set(values)):  # too fine for fixed decimals (1e-4 apart): significant digits
        out = [f"{float(v):.3g}" for v in values]
    return out


# -- heatmap grids -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    """How panels of ``n_unseen x n_seen`` cells sit in a figure ``width`` inches wide."""

    ncols: int
    nrows: int
    cell_w: float
    cell_h: float
    rotate: bool  # x tick labels upright when they do not fit across a cell
    size: tuple[float, float]


def _grid(n_panels: int, n_unseen: int, n_seen: int, width: float, xticks: Sequence[str], yticks: Sequence[str],
          colorbar: bool = True, title_lines: int = 1, panel_title_lines: int = 2, legend_rows: int = 1) -> _Grid:
    left = _text_width(max(yticks, key=len, default="")) + 0.4  # y tick labels, the y-label
    right = 0.62 if colorbar else 0.08  # the colorbar, its ticks and label
    gap = 0.12
    usable = width - left - right
    def fit(min_cell: float) -> int:
        return max(1, min(n_panels, int((usable + gap) // (n_unseen * min_cell + gap))))

    ncols = fit(0.15)  # room for a 7 pt count in each cell
    if math.ceil(n_panels / ncols) > 2:  # more than two rows of panels: narrower cells, colour alone
        ncols = fit(0.08)
    cell_w = (usable - gap * (ncols - 1)) / ncols / n_unseen
    nrows = math.ceil(n_panels / ncols)
    cell_h = min(max(cell_w * 0.75, 0.15), 0.3)
    widest = max((_text_width(t) for t in xticks), default=0.0)
    rotate = widest > cell_w * 0.92
    xtick_h = (widest + 0.08) if rotate else 0.17
    panel_h = n_seen * cell_h + xtick_h + panel_title_lines * _SMALL / 72 * 1.25 + 0.1
    if panel_title_lines and _text_width("FPR 0.00, det. 0.00") > n_unseen * cell_w:
        panel_h += _SMALL / 72 * 1.25  # the rates on a line of their own (_panel_rates)
    height = nrows * panel_h + 0.24 + title_lines * _MEDIUM / 72 * 1.3 + legend_rows * _LEGEND_ROW + 0.1
    return _Grid(ncols, nrows, cell_w, cell_h, rotate, (round(width, 3), round(height, 3)))


def _cell_label_fits(grid: _Grid, longest: str) -> bool:
    return _text_width(longest) <= grid.cell_w * 0.9 and _SMALL / 72 * 1.1 * longest.count("\n") + _SMALL / 72 <= grid.cell_h


def _train_span(seen_values: Sequence[float], train_values: Sequence[float]) -> tuple[float, float] | None:
    """Where the training range lies in row coordinates (rows at 0..n-1), or ``None``."""
    if not train_values or not len(seen_values):
        return None
    lo, hi = float(min(train_values)), float(max(train_values))
    s = np.asarray(seen_values, dtype=float)
    idx = np.arange(len(s), dtype=float)
    if len(s) == 1:
        return (-0.5, 0.5) if lo <= s[0] <= hi else None
    if np.all(np.diff(s) > 0) or np.all(np.diff(s) < 0):
        if s[0] > s[-1]:
            s, idx = s[::-1], idx[::-1]
        step_lo, step_hi = s[1] - s[0], s[-1] - s[-2]

        def pos(x: float) -> float:  # linear in the value between rows, on the end steps beyond them
            if x < s[0]:
                return float(idx[0] + (x - s[0]) / step_lo * (idx[1] - idx[0]))
            if x > s[-1]:
                return float(idx[-1] + (x - s[-1]) / step_hi * (idx[-1] - idx[-2]))
            return float(np.interp(x, s, idx))

        a, b = sorted((pos(lo), pos(hi)))
    else:  # unordered rows: the rows inside the range
        inside = np.flatnonzero((s >= lo) & (s <= hi))
        if not len(inside):
            return None
        a, b = inside.min() - 0.5, inside.max() + 0.5
    a, b = max(a, -0.5), min(b, len(seen_values) - 0.5)
    return (a, b) if b > a else None


def _mark_pane(ax: Any, nominal_cols: Sequence[int], n_seen: int, span: tuple[float, float] | None) -> None:
    from matplotlib.patches import Rectangle

    for j in nominal_cols:
        ax.add_patch(Rectangle((j - 0.5, -0.5), 1, n_seen, fill=False, edgecolor=_ID_COLOUR, linewidth=1.6,
                               clip_on=False, zorder=3))
    if span is not None:
        from matplotlib.transforms import ScaledTranslation

        # a bar 3.5 pt left of the cells (between them and the tick labels), beside the rows it covers
        shift = ScaledTranslation(-3.5 / 72, 0, ax.figure.dpi_scale_trans)
        ax.plot([0, 0], span, color=_TRAIN_COLOUR, linewidth=2.5, solid_capstyle="butt",
                transform=ax.get_yaxis_transform() + shift, clip_on=False, zorder=4)


def _legend_handles(has_id: bool, has_train: bool, seen_factor: str, extra: Sequence[Any] = ()) -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = []
    if has_id:
        handles.append(Patch(fill=False, edgecolor=_ID_COLOUR, linewidth=1.6, label="in distribution"))
    if has_train:
        handles.append(Line2D([], [], color=_TRAIN_COLOUR, linewidth=2.5, label=f"{seen_factor} training range"))
    return handles + list(extra)


def _style_ticks(ax: Any, xticks: Sequence[str], yticks: Sequence[str], grid: _Grid, first_col: bool) -> None:
    # the axes share x and y: tick labels set on one are every panel's; hiding is per panel
    # upright labels one line high: where cells are narrower, every k-th column is labelled
    every = max(1, math.ceil(_SMALL / 72 * 1.25 / grid.cell_w)) if grid.rotate else 1
    shown = [t if j % every == 0 else "" for j, t in enumerate(xticks)]
    ax.set_xticks(range(len(xticks)), shown, fontsize=_SMALL, rotation=90 if grid.rotate else 0)
    ax.set_yticks(range(len(yticks)), yticks, fontsize=_SMALL)
    ax.tick_params(length=2, pad=1.5, labelbottom=True)
    ax.tick_params(axis="y", pad=6.5, labelleft=first_col)  # room for the training-range bar


def _rates(flagged: np.ndarray, total: np.ndarray, nominal_cols: Sequence[int]) -> tuple[float, float]:
    """``(FPR, detection rate)`` pooled over the in-distribution columns and the others."""
    id_mask = np.zeros(flagged.shape[1], dtype=bool)
    id_mask[list(nominal_cols)] = True
    k_id, n_id = flagged[:, id_mask].sum(), total[:, id_mask].sum()
    k_off, n_off = flagged[:, ~id_mask].sum(), total[:, ~id_mask].sum()
    return (k_id / n_id if n_id else math.nan, k_off / n_off if n_off else math.nan)


def _rate(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.2f}"


def _panel_rates(fpr: float, det: float, panel_w: float) -> str:
    """A panel's rates in as few words as its width needs."""
    for text in (f"FPR {_rate(fpr)}, detection {_rate(det)}", f"FPR {_rate(fpr)}, det. {_rate(det)}"):
        if _text_width(text) <= panel_w:
            return text
    return f"FPR {_rate(fpr)}\ndet. {_rate(det)}"


def heatmap_figure(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                   seen_values: Sequence[float], nominal: float, n_seeds: int, *, unseen_factor: str = "unseen",
                   seen_factor: str = "seen", title: str = "", train_values: Sequence[float] = (),
                   width: str | float = "page") -> Any:
    """The heatmaps of ``counts`` (detector -> (flagged, total), shaped seen x unseen) as a figure
    ``width`` wide (see the module docstring); ``train_values``: the seen factor's training values,
    whose range is marked."""
    import matplotlib

    from galilai_detect.bench.active_sweep import is_nominal

    width = figure_width(width)
    labels = list(counts)
    if not labels:
        raise ValueError("no detector to draw")
    xticks, yticks = _labels(unseen_values), _labels(seen_values)
    id_cols = [j for j, u in enumerate(unseen_values) if is_nominal(u, nominal)]
    span = _train_span(seen_values, train_values)
    title = _wrap(title, width)
    handles = _legend_handles(bool(id_cols), span is not None, seen_factor)
    grid = _grid(len(labels), len(unseen_values), len(seen_values), width, xticks, yticks,
                 title_lines=title.count("\n") + 1 if title else 0, legend_rows=1 if handles else 0)
    n = max(n_seeds, 1)
    partial = any(((np.asarray(t) > 0) & (np.asarray(t) < n_seeds)).any() for _, t in counts.values())
    with_text = _cell_label_fits(grid, str(n))
    # a cell with fewer finished seeds: "k/n" where that fits, else "k" in italics (told in the legend)
    italic = partial and with_text and not _cell_label_fits(grid, f"{n}/{n}")
    if italic:
        from matplotlib.patches import Patch

        handles.append(Patch(visible=False, label=f"italic: < {n_seeds} seeds done"))
    ncol, legend_rows = _legend_shape([h.get_label() for h in handles], width)
    bar_label = f"seeds flagging OOTD (of {n_seeds})"
    # tall enough for the colorbar's label and the y-label, upright beside the panels
    height = max(grid.size[1] + (legend_rows - (1 if handles else 0)) * _LEGEND_ROW,
                 _text_width(f"{seen_factor} (seen, test values)", _MEDIUM) + 0.5 + legend_rows * _LEGEND_ROW)
    grid = dataclasses.replace(grid, size=(grid.size[0], round(height, 3)))
    fig, main, strip = _figure(grid.size, legend_rows)
    panel_w = grid.cell_w * len(unseen_values)
    axes = main.subplots(grid.nrows, grid.ncols, squeeze=False, sharex=True, sharey=True)
    cmap = matplotlib.colormaps["Reds"].with_extremes(bad="#d9d9d9")
    image = None
    for index, ax in enumerate(axes.flat):
        if index >= len(labels):
            ax.set_visible(False)
            continue
        label = labels[index]
        flagged, total = (np.asarray(a) for a in counts[label])
        shown = np.where(total > 0, flagged, np.nan).astype(float)
        image = ax.imshow(shown, cmap=cmap, vmin=0, vmax=n, origin="lower", aspect="auto", interpolation="nearest")
        if with_text:
            for i in range(len(seen_values)):
                for j in range(len(unseen_values)):
                    k, m = int(flagged[i, j]), int(total[i, j])
                    short = m == n_seeds or italic
                    text = "-" if m == 0 else (str(k) if short else f"{k}/{m}")
                    dark = m > 0 and k > 0.6 * n
                    ax.text(j, i, text, ha="center", va="center", fontsize=_SMALL,
                            color="white" if dark else "black", style="italic" if 0 < m < n_seeds else "normal")
        _mark_pane(ax, id_cols, len(seen_values), span)
        _style_ticks(ax, xticks, yticks, grid, index % grid.ncols == 0)
        ax.tick_params(labelbottom=True)
        fpr, det = _rates(flagged, total, id_cols)
        ax.set_title(f"{label}\n{_panel_rates(fpr, det, panel_w)}", fontsize=_SMALL, pad=3, linespacing=1.1)
    main.supxlabel(f"{unseen_factor} (unseen)", fontsize=_MEDIUM)
    main.supylabel(f"{seen_factor} (seen, test values)", fontsize=_MEDIUM)
    bar = main.colorbar(image, ax=axes.ravel().tolist(), location="right", fraction=0.04, pad=0.015,
                       aspect=max(10.0, 12.0 * grid.nrows))
    bar.set_label(bar_label, fontsize=_SMALL)
    bar.ax.tick_params(labelsize=_SMALL, length=2)
    if n_seeds <= 20:
        step = 1 if n_seeds <= 5 else (2 if n_seeds <= 10 else 5)
        bar.set_ticks(range(0, n + 1, step))
    if handles:
        _legend(strip, handles, ncol)
    if title:
        main.suptitle(title, fontsize=_MEDIUM)
    return fig


def plot_heatmaps(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                  seen_values: Sequence[float], nominal: float, n_seeds: int, path: str | Path, *,
                  unseen_factor: str = "unseen", seen_factor: str = "seen", title: str = "",
                  train_values: Sequence[float] = (), width: str | float = "page", dpi: int = DPI) -> Path:
    """Write :func:`heatmap_figure` to ``path`` (its suffix the format)."""
    fig = heatmap_figure(counts, unseen_values, seen_values, nominal, n_seeds, unseen_factor=unseen_factor,
                         seen_factor=seen_factor, title=title, train_values=train_values, width=width)
    return _save(fig, path, dpi)


def harm_figure(ratio: np.ndarray, harmful: np.ndarray, total: np.ndarray, unseen_values: Sequence[float],
                seen_values: Sequence[float], nominal: float, *, unseen_factor: str = "unseen",
                seen_factor: str = "seen", title: str = "", train_values: Sequence[float] = (),
                width: str | float = "page") -> Any:
    """The return-ratio heatmap of a harm sweep (arrays shaped seen x unseen: the mean ratio, how
    many seeds found the cell harmful, how many have a finished row) as a figure ``width`` wide. A
    cell is framed in black when at least half its seeds found it harmful, and labelled ``k/n``
    harmful seeds when there are several; one without rows shows ``-``."""
    import matplotlib
    from matplotlib.patches import Patch, Rectangle

    from galilai_detect.bench.active_sweep import is_nominal

    width = figure_width(width)
    xticks, yticks = _labels(unseen_values), _labels(seen_values)
    id_cols = [j for j, u in enumerate(unseen_values) if is_nominal(u, nominal)]
    span = _train_span(seen_values, train_values)
    title = _wrap(title, width)
    handles = _legend_handles(bool(id_cols), span is not None, seen_factor,
                              [Patch(fill=False, edgecolor="black", linewidth=1.4, label="harmful")])
    ncol, legend_rows = _legend_shape([h.get_label() for h in handles], width)
    grid = _grid(1, len(unseen_values), len(seen_values), width, xticks, yticks,
                 title_lines=title.count("\n") + 1 if title else 0, panel_title_lines=0, legend_rows=legend_rows)
    # tall enough for the colorbar's label and the y-label, upright beside the panel
    height = max(grid.size[1], _text_width("return / in-distribution median") + 0.5 + legend_rows * _LEGEND_ROW,
                 _text_width(f"{seen_factor} (seen, test values)", _MEDIUM) + 0.5 + legend_rows * _LEGEND_ROW)
    grid = dataclasses.replace(grid, size=(grid.size[0], round(height, 3)))
    fig, main, strip = _figure(grid.size, legend_rows)
    ax = main.subplots()
    cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="#d9d9d9")
    shown = np.where(total > 0, ratio, np.nan).astype(float)
    image = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=1.2, origin="lower", aspect="auto", interpolation="nearest")
    seeds = int(total.max()) if total.size else 0
    with_text = _cell_label_fits(grid, "0.00\n9/9" if seeds > 1 and harmful.any() else "0.00")
    for i in range(len(seen_values)):
        for j in range(len(unseen_values)):
            n, k = int(total[i, j]), int(harmful[i, j])
            if n and np.isfinite(shown[i, j]) and 2 * k >= n and k:
                ax.add_patch(Rectangle((j - 0.45, i - 0.45), 0.9, 0.9, fill=False, edgecolor="black", linewidth=1.4))
            if not with_text:
                continue
            if n == 0 or not np.isfinite(shown[i, j]):
                ax.text(j, i, "-", ha="center", va="center", fontsize=_SMALL)
                continue
            text = f"{shown[i, j]:.2f}" + (f"\n{k}/{n}" if seeds > 1 and k else "")
            ax.text(j, i, text, ha="center", va="center", fontsize=_SMALL, linespacing=1.0)
    _mark_pane(ax, id_cols, len(seen_values), span)
    _style_ticks(ax, xticks, yticks, grid, True)
    ax.set_xlabel(f"{unseen_factor} (unseen)", fontsize=_MEDIUM)
    ax.set_ylabel(f"{seen_factor} (seen, test values)", fontsize=_MEDIUM)
    bar = main.colorbar(image, ax=ax, location="right", fraction=0.04, pad=0.015, aspect=12)
    bar.set_label("return / in-distribution median", fontsize=_SMALL)
    bar.ax.tick_params(labelsize=_SMALL, length=2)
    _legend(strip, handles, ncol)
    if title:
        main.suptitle(title, fontsize=_MEDIUM)
    return fig


def plot_harm_heatmap(ratio: np.ndarray, harmful: np.ndarray, total: np.ndarray, unseen_values: Sequence[float],
                      seen_values: Sequence[float], nominal: float, path: str | Path, *,
                      unseen_factor: str = "unseen", seen_factor: str = "seen", title: str = "",
                      train_values: Sequence[float] = (), width: str | float = "page", dpi: int = DPI) -> Path:
    """Write :func:`harm_figure` to ``path`` (its suffix the format)."""
    fig = harm_figure(ratio, harmful, total, unseen_values, seen_values, nominal, unseen_factor=unseen_factor,
                      seen_factor=seen_factor, title=title, train_values=train_values, width=width)
    return _save(fig, path, dpi)


# -- detection against shift ---------------------------------------------------------------------------
def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (centre - half, centre + half)


_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*")
_LINESTYLES = ("-", "--", ":", "-.")


def detection_vs_shift_figure(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                              nominal: float, *, unseen_factor: str = "unseen", title: str = "",
                              width: str | float = "page") -> Any:
    """The detection rate against the signed shift ``unseen - nominal`` (columns summed over seen
    values) as a figure ``width`` wide (see the module docstring)."""
    width = figure_width(width)
    if not counts:
        raise ValueError("no detector to draw")
    shifts = np.asarray(unseen_values, dtype=float) - nominal
    order = np.argsort(shifts, kind="mergesort")
    x = shifts[order]
    span = float(x.max() - x.min()) if len(x) > 1 else 1.0
    labels = list(counts)
    sums = {label: (np.asarray(f).sum(axis=0)[order], np.asarray(t).sum(axis=0)[order])
            for label, (f, t) in counts.items()}
    same_as: dict[str, str] = {}
    for i, label in enumerate(labels):
        for other in labels[:i]:
            if other not in same_as and all(np.array_equal(a, b) for a, b in zip(sums[label], sums[other])):
                same_as[label] = other
                break
    title = _wrap(title, width)
    names = [f"{label} (= {same_as[label]})" if label in same_as else label for label in labels]
    ncol, legend_rows = _legend_shape(names, width)
    height = min(max(0.6 * width, 2.4), 4.5) + _LEGEND_ROW * legend_rows + 0.16 * title.count("\n")
    fig, main, strip = _figure((round(width, 3), round(height, 3)), legend_rows)
    ax = main.subplots()
    dodge = 0.012 * span  # detectors side by side at each shift: none hides another
    for i, label in enumerate(labels):
        k, n = sums[label]
        has = n > 0
        rate = np.where(has, k / np.maximum(n, 1), np.nan)
        lo, hi = np.array([_wilson(int(a), int(b)) for a, b in zip(k, n, strict=True)]).T
        xs = x + (i - (len(labels) - 1) / 2) * dodge
        marker, style = _MARKERS[i % len(_MARKERS)], _LINESTYLES[i % len(_LINESTYLES)]
        # NaN at an unmeasured shift breaks the line: no segment spans a gap
        (line,) = ax.plot(xs, rate, linestyle=style, linewidth=1.0, marker=None)
        yerr = np.clip([rate[has] - lo[has], hi[has] - rate[has]], 0.0, None)  # clip rounding below 0
        named = names[i]
        ax.errorbar(xs[has], rate[has], yerr=yerr, linestyle="none", marker=marker, markersize=3.5,
                    markerfacecolor="white" if label in same_as else line.get_color(), color=line.get_color(),
                    capsize=1.5, elinewidth=0.8, label=named)
    ax.axvline(0.0, color="0.5", linewidth=0.6, linestyle=":", zorder=0)
    ax.set_xticks(x, minor=True)  # a rug of the measured shifts
    ax.tick_params(which="minor", length=2)
    ax.tick_params(labelsize=_SMALL, length=3, pad=1.5)
    ax.set_xlabel(f"{unseen_factor} - nominal ({nominal:g}); 0: in distribution", fontsize=_MEDIUM)
    ax.set_ylabel("share of rows flagged OOTD", fontsize=_MEDIUM)
    ax.set_ylim(-0.04, 1.04)
    ax.set_xlim(x.min() - 0.04 * span, x.max() + 0.04 * span)
    ax.grid(alpha=0.3, linewidth=0.5)
    _legend(strip, ax.get_legend_handles_labels()[0], ncol, handlelength=2.2)
    if title:
        main.suptitle(title, fontsize=_MEDIUM)
    return fig


def plot_detection_vs_shift(counts: Mapping[str, tuple[np.ndarray, np.ndarray]], unseen_values: Sequence[float],
                            nominal: float, path: str | Path, *, unseen_factor: str = "unseen",
                            title: str = "", width: str | float = "page", dpi: int = DPI) -> Path:
    """Write :func:`detection_vs_shift_figure` to ``path`` (its suffix the format)."""
    fig = detection_vs_shift_figure(counts, unseen_values, nominal, unseen_factor=unseen_factor, title=title,
                                    width=width)
    return _save(fig, path, dpi)


# -- passive sweeps ------------------------------------------------------------------------------------
_SIZE_COLOURS = {"minor": "tab:orange", "severe": "tab:red"}


def _group_rows(ok: Sequence[Mapping[str, Any]]) -> dict[tuple[Any, ...], list[Mapping[str, Any]]]:
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in ok:
        groups.setdefault((r["factor"], r["shift"], r["detector"], r["aggregate"]), []).append(r)
    return groups


def _group_axes(groups: Mapping[tuple, Any]) -> tuple[list, list, list, list]:
    """The shifted factors, shift sizes, aggregates and (detector, aggregate) series of
    :func:`_group_rows`'s keys, each in first-seen order: what the passive figures lay out by."""
    return (list(dict.fromkeys(k[0] for k in groups)), list(dict.fromkeys(k[1] for k in groups)),
            list(dict.fromkeys(k[3] for k in groups)), list(dict.fromkeys(k[2:] for k in groups)))


def passive_figure(rows: Sequence[Mapping[str, Any]], *, title: str = "", target_false_alarm_rate: float = math.nan,
                   width: str | float = "page") -> Any:
    """A passive sweep's alarms from its store rows (:meth:`ResultStore.rows` of the sweep) as a
    figure ``width`` wide. Per shifted factor, two panels sharing one row per (detector,
    aggregate): its detection rate per shift size (dots, mean over seeds) and false-alarm rate
    (crosses) with the calibrated target dashed; and its detection delays, steps from the shift to
    the alarm (the bar from the first to the third quartile over every detected episode of every
    seed, a tick at the median). The factors sit side by side (rates above delays) when the width
    holds them, else one factor per row (rates left of delays)."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter

    width = figure_width(width)
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        raise ValueError("no ok row to draw")
    groups = _group_rows(ok)
    factors, sizes, aggregates, series = _group_axes(groups)
    names = [d if len(aggregates) == 1 else f"{d} / {a}" for d, a in series]
    if len(aggregates) > 1 and _text_width("\n".join(names)) > 0.3 * width:  # the aggregate on a line of its own
        names = [f"{d}\n{a}" for d, a in series]
    left = _text_width("\n".join(names)) + 0.15
    across = (width - left - 0.1) // 1.1 >= len(factors)  # every factor side by side
    panel_h = 0.12 * len(series) * max(1, len(sizes)) + 0.12
    title = _wrap(title, width)
    legend_texts = [f"{s}: detected" for s in sizes] + ["false alarms", f"target {target_false_alarm_rate:g}",
                                                        "delay quartiles, median"]
    ncol, legend_rows = _legend_shape(legend_texts, width)
    n_rows, n_cols = (2, len(factors)) if across else (len(factors), 2)
    per_row = panel_h + (0.5 if across else 0.2)  # a row's title and, across, its x-labels
    height = n_rows * per_row + (0 if across else 0.35) + 0.12 + legend_rows * _LEGEND_ROW \
        + (title.count("\n") + 1) * 0.17 * bool(title)
    fig, main, strip = _figure((round(width, 3), round(height, 3)), legend_rows)
    axes = main.subplots(n_rows, n_cols, squeeze=False, sharey=True)
    y = np.arange(len(series))[::-1].astype(float)  # first series at the top
    offsets = {s: (i - (len(sizes) - 1) / 2) * 0.22 for i, s in enumerate(sizes)}
    delays_of = {k: [d for r in g for d in (r["info"] or {}).get("delays", [])] for k, g in groups.items()}
    top = max((max(d) for d in delays_of.values() if d), default=10.0)
    for f, factor in enumerate(factors):
        rate_ax, delay_ax = (axes[0][f], axes[1][f]) if across else (axes[f][0], axes[f][1])
        for size in sizes:
            colour = _SIZE_COLOURS.get(size, "tab:purple")
            for i, key in enumerate(series):
                group = groups.get((factor, size, *key))
                if not group:
                    continue
                yy = y[i] + offsets[size]
                det = [r["detection_rate"] for r in group if r["detection_rate"] is not None]
                far = [r["false_alarm_rate"] for r in group if r["false_alarm_rate"] is not None]
                if det:
                    rate_ax.plot([np.mean(det)], [yy], "o", color=colour, markersize=3.5)
                if far:
                    rate_ax.plot([np.mean(far)], [yy], "x", color=colour, markersize=3.5, markeredgewidth=0.9)
                delays = delays_of[(factor, size, *key)]
                if delays:
                    q1, med, q3 = np.percentile(delays, [25, 50, 75])
                    delay_ax.plot([q1, q3], [yy, yy], color=colour, linewidth=1.2, solid_capstyle="butt")
                    delay_ax.plot([med], [yy], "|", color=colour, markersize=6, markeredgewidth=1.4)
        if not math.isnan(target_false_alarm_rate):
            rate_ax.axvline(target_false_alarm_rate, color="0.3", linestyle="--", linewidth=0.7)
        rate_ax.set_xlim(-0.03, 1.03)
        rate_ax.set_xticks([0, 0.5, 1], ["0", "0.5", "1"])
        delay_ax.set_xscale("symlog", linthresh=10, linscale=0.5)
        delay_ax.set_xlim(0, max(10.0, top * 1.15))
        delay_ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        last = across or f == len(factors) - 1
        for ax, what in ((rate_ax, "share of episodes"), (delay_ax, "delay (steps)")):
            ax.set_title(factor, fontsize=_SMALL, pad=2)
            if last:
                ax.set_xlabel(what, fontsize=_SMALL, labelpad=1)
            ax.set_yticks(y, names, fontsize=_SMALL, linespacing=1.0)  # shared: set for all, hidden per panel
            ax.set_ylim(-0.6, len(series) - 0.4)
            ax.tick_params(labelsize=_SMALL, length=2, pad=1.5, labelleft=f == 0 if across else ax is rate_ax)
            ax.grid(axis="x", alpha=0.3, linewidth=0.5)
    for ax in axes.flat[len(factors) * 2:]:
        ax.set_visible(False)
    handles = [Line2D([], [], linestyle="none", marker="o", color=_SIZE_COLOURS.get(s, "tab:purple"), markersize=3.5,
                      label=f"{s}: detected") for s in sizes]
    handles.append(Line2D([], [], linestyle="none", marker="x", color="0.3", markersize=3.5, label="false alarms"))
    if not math.isnan(target_false_alarm_rate):
        handles.append(Line2D([], [], color="0.3", linestyle="--", linewidth=0.7,
                              label=f"target {target_false_alarm_rate:g}"))
    handles.append(Line2D([], [], color="0.3", linewidth=1.2, marker="|", markersize=6, markeredgewidth=1.4,
                          label="delay quartiles, median"))
    _legend(strip, handles, ncol)
    if title:
        main.suptitle(title, fontsize=_MEDIUM)
    return fig


def passive_traces_figure(rows: Sequence[Mapping[str, Any]], *, title: str = "", width: str | float = "page") -> Any:
    """The alarm statistic around the shift, from the test episodes a passive sweep's rows keep
    (``info["traces"]``, :data:`~galilai_detect.bench.passive_work.TRACES` per row) as a figure
    ``width`` wide: one panel per (detector, aggregate) and shifted factor, x the steps from the
    episode's shift, each episode a thin line coloured by shift size, the calibrated threshold
    dashed (the median over seeds). The y-range holds the 1st to 99th percentile of the traces
    and the threshold, so one runaway episode does not flatten the rest."""
    from matplotlib.lines import Line2D

    width = figure_width(width)
    ok = [r for r in rows if r["status"] == "ok" and (r["info"] or {}).get("traces")]
    if not ok:
        raise ValueError("no ok row with traces to draw")
    groups = _group_rows(ok)
    factors, sizes, aggregates, series = _group_axes(groups)
    names = [d if len(aggregates) == 1 else f"{d}\n{a}" for d, a in series]
    title = _wrap(title, width)
    legend_texts = [f"{s} shift" for s in sizes] + ["threshold"]
    ncol, legend_rows = _legend_shape(legend_texts, width)
    panel_h = max(0.75, max(_text_width(n.split("\n")[-1]) for n in names) * 0.9)  # room for its y-label
    height = len(series) * (panel_h + 0.15) + 0.45 + legend_rows * _LEGEND_ROW \
        + (title.count("\n") + 1) * 0.17 * bool(title)
    fig, main, strip = _figure((round(width, 3), round(height, 3)), legend_rows)
    axes = main.subplots(len(series), len(factors), squeeze=False, sharex=True)
    for i, key in enumerate(series):
        for f, factor in enumerate(factors):
            ax = axes[i][f]
            values, thresholds = [], []
            for size in sizes:
                for r in groups.get((factor, size, *key), []):
                    info = r["info"]
                    for trace, at in zip(info["traces"], info.get("shift_steps", []), strict=False):
                        t = np.asarray(trace, dtype=float)
                        ax.plot(np.arange(len(t)) - at, t, color=_SIZE_COLOURS.get(size, "tab:purple"),
                                linewidth=0.6, alpha=0.7)
                        values.append(t[np.isfinite(t)])
                    if r.get("threshold") is not None:
                        thresholds.append(float(r["threshold"]))
            if thresholds:
                ax.axhline(float(np.median(thresholds)), color="0.2", linestyle="--", linewidth=0.7)
            pooled = np.concatenate(values) if values else np.array([])
            if pooled.size:
                lo, hi = np.percentile(np.r_[pooled, thresholds], [1, 99])
                hi = max(hi, *thresholds) if thresholds else hi
                pad = 0.08 * (hi - lo) or 1.0
                ax.set_ylim(lo - pad, hi + pad)
            ax.axvline(0, color="0.5", linewidth=0.6, linestyle=":")
            ax.tick_params(labelsize=_SMALL, length=2, pad=1.5)
            ax.grid(alpha=0.3, linewidth=0.5)
            if i == 0:
                ax.set_title(factor, fontsize=_SMALL, pad=2)
            if f == 0:
                ax.set_ylabel(names[i], fontsize=_SMALL, labelpad=2)
    main.supxlabel("steps from the shift", fontsize=_MEDIUM)
    handles = [Line2D([], [], color=_SIZE_COLOURS.get(s, "tab:purple"), linewidth=1.0, label=f"{s} shift")
               for s in sizes]
    handles.append(Line2D([], [], color="0.2", linestyle="--", linewidth=0.7, label="threshold"))
    _legend(strip, handles, ncol)
    if title:
        main.suptitle(title, fontsize=_MEDIUM)
    return fig
