"""The report's figures at print size: widths, formats, legible text, what they mark, the filters."""

from __future__ import annotations

import csv
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from bench_fakes import FAKE, tiny_sweep

from galilai_detect.bench import DetectorSpec, run_sweep
from galilai_detect.bench.plots import (
    MIN_FONT,
    WIDTHS,
    FigureStyle,
    axis_decimals,
    detection_vs_shift_figure,
    figure_width,
    harm_figure,
    heatmap_figure,
    passive_figure,
    passive_traces_figure,
    save_figure,
)
from galilai_detect.bench.report import make_report
from galilai_detect.cli import main

UNSEEN = [0.0, 2.0, 3.9556, 5.9111, 7.8667, 9.8222, 11.7778, 13.7333, 15.6889, 17.6444, 19.6]  # a shipped pane's
SEEN = [0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0]
TRAIN = [0.24, 0.44, 0.64, 0.84, 1.04, 1.24, 1.44, 1.64, 1.84, 2.04]


def _counts(n_detectors: int, seeds: int = 10, shape=(len(SEEN), len(UNSEEN))):
    rng = np.random.default_rng(0)
    out = {f"det{i}": (rng.integers(0, seeds + 1, shape), np.full(shape, seeds)) for i in range(n_detectors)}
    out["det0"][1][0, 1] = seeds - 3  # a cell some seeds have not finished
    out["det0"][0][0, 1] = min(out["det0"][0][0, 1], seeds - 3)
    return out


def _passive_rows():
    rows = []
    for factor in ("gravity", "mass", "friction"):
        for shift in ("minor", "severe"):
            for detector in ("pedm", "pedm-error", "gaussian"):
                for aggregate in ("raw", "window_mean(window=10)", "cusum(drift=1.0)"):
                    for seed in (0, 1):
                        trace = list(np.linspace(0.0, 30.0 if shift == "severe" else 12.0, 60) ** 1.5)
                        rows.append(dict(status="ok", factor=factor, shift=shift, detector=detector,
                                         aggregate=aggregate, seed=seed, detection_rate=0.7, false_alarm_rate=0.04,
                                         threshold=20.0 + seed,
                                         info={"delays": [3, 8, 40, 150], "traces": [trace, trace[:40]],
                                               "shift_steps": [25, 10]}))
    return rows


FIGURES = {
    "heatmaps-1": lambda w: heatmap_figure(_counts(1), UNSEEN, SEEN, 0.0, 10, unseen_factor="gravity_x",
                                           seen_factor="mass", title="Hopper-v0: unseen gravity_x x seen mass",
                                           train_values=TRAIN, width=w),
    "heatmaps-3": lambda w: heatmap_figure(_counts(3), UNSEEN, SEEN, 0.0, 10, unseen_factor="gravity_x",
                                           seen_factor="mass", title="Hopper-v0: unseen gravity_x x seen mass",
                                           train_values=TRAIN, width=w),
    "curve": lambda w: detection_vs_shift_figure(_counts(3), UNSEEN, 0.0, unseen_factor="gravity_x", title="t",
                                                 width=w),
    "harm": lambda w: harm_figure(np.full((3, 4), 0.8), np.eye(3, 4, dtype=int), np.full((3, 4), 2),
                                  [-19.6, -9.81, -2.0, 0.0], [0.6, 1.0, 1.4], -9.81, unseen_factor="gravity",
                                  seen_factor="mass", train_values=[0.24, 1.84], title="harm", width=w),
    "passive": lambda w: passive_figure(_passive_rows(), title="Hopper-v0: passive", target_false_alarm_rate=0.05,
                                        width=w),
    "traces": lambda w: passive_traces_figure([r for r in _passive_rows() if r["detector"] != "gaussian"],
                                                title="Hopper-v0: the alarm statistic", width=w),
}


def _texts(fig, monkeypatch):
    """The texts drawing ``fig`` draws (not those of hidden axes or of ticks out of view)."""
    from matplotlib.text import Text

    drawn = []
    original = Text.draw

    def draw(self, renderer):
        if self.get_visible() and self.get_text().strip():
            drawn.append(self)
        return original(self, renderer)

    with monkeypatch.context() as m:
        m.setattr(Text, "draw", draw)
        fig.canvas.draw()
    return drawn


@pytest.mark.parametrize("width", ["column", "page"])
@pytest.mark.parametrize("kind", list(FIGURES))
def test_figures_are_the_width_asked_for_with_no_text_under_7pt_and_none_cut_off(kind, width, monkeypatch):
    fig = FIGURES[kind](width)
    assert fig.get_size_inches()[0] == pytest.approx(WIDTHS[width])
    texts = _texts(fig, monkeypatch)
    assert texts
    small = [(t.get_text(), t.get_fontsize()) for t in texts if t.get_fontsize() < MIN_FONT]
    assert not small, small
    box = fig.bbox
    renderer = fig.canvas.get_renderer()
    for t in texts:
        e = t.get_window_extent(renderer)
        assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1 and e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, t.get_text()
    # tick labels of one axis never run into each other
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            labels = [t for t in axis.get_ticklabels() if t in texts]
            extents = [t.get_window_extent(renderer) for t in labels]
            for a, b in zip(extents, extents[1:]):
                assert not a.overlaps(b), [t.get_text() for t in labels]


def test_heatmaps_have_one_ylabel_one_colorbar_the_training_range_and_each_panels_rates():
    counts = {"a": (np.array([[0, 4, 4], [1, 4, 4]]), np.full((2, 3), 4)),
              "b": (np.array([[0, 0, 4], [0, 0, 4]]), np.full((2, 3), 4))}
    fig = heatmap_figure(counts, [0.0, 1.0, 2.0], [0.5, 1.5], 0.0, 4, seen_factor="mass",
                         train_values=[0.75, 1.5], width="page")
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["a\nFPR 0.12, detection 1.00", "b\nFPR 0.00, detection 0.50"]
    assert not any(ax.get_ylabel() for ax in panels)  # one y-label for all: the figure's
    assert [t.get_text() for t in fig.texts + [t for s in fig.subfigs for t in s.texts]].count(
        "mass (seen, test values)") == 1
    assert sum(1 for ax in fig.axes if not ax.get_title() and ax.get_label() == "<colorbar>") == 1
    # the training range 0.75..1.5: a quarter of the way from row 0 (0.5) to row 1 (1.5), up to row 1
    for ax in panels:
        bars = [line for line in ax.lines if line.get_color() == "#2ca02c"]
        assert len(bars) == 1 and list(bars[0].get_ydata()) == pytest.approx([0.25, 1.0])
    fig = heatmap_figure(counts, [0.0, 1.0, 2.0], [0.5, 1.5], 0.0, 4, width="page")
    assert not [line for ax in fig.axes for line in ax.lines]  # no training values given: nothing marked


def test_tick_labels_round_every_value_of_an_axis_alike():
    assert axis_decimals([-12.26, -2.0, 5.5]) == 1
    assert axis_decimals([0.2, 0.4, 1.0]) == 1
    assert axis_decimals(UNSEEN) == 1  # 7.8667 is not 8
    assert axis_decimals([0.0, 2.0, 3.9556, 5.9111]) == 0  # 3.9556 is 4 on this axis
    assert axis_decimals([1, 2, 3]) == 0
    assert axis_decimals([0.045, 0.05, 0.055]) == 3
    assert axis_decimals([-0.001, 0.5, 1.0]) == 1  # a value near 0 is judged against the axis's span
    fig = heatmap_figure(_counts(1, shape=(2, 3)), [-12.26, -2.0, 5.5], [0.2, 1.0], -2.0, 10, width="page")
    ax = next(ax for ax in fig.axes if ax.get_title())
    assert [t.get_text() for t in ax.get_xticklabels()] == ["-12.3", "-2.0", "5.5"]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["0.2", "1.0"]


def test_detection_vs_shift_keeps_both_sides_apart_draws_no_line_over_a_gap_and_tells_twins_apart():
    unseen = [-2.0, -1.0, 0.0, 1.0, 2.0, 3.0]
    flagged = np.array([[4, 0, 0, 4, 4, 4]])
    total = np.array([[4, 4, 4, 4, 0, 4]])  # no row at +2
    fig = detection_vs_shift_figure({"a": (flagged, total), "b": (flagged.copy(), total.copy())}, unseen, 0.0,
                                    width="column")
    ax = fig.axes[0]
    # one line per detector, NaN (a break) at the unmeasured shift; -1 and +1 stay apart
    lines = [line for line in ax.lines if len(line.get_xdata()) == len(unseen)]
    assert len(lines) == 2
    ys = np.asarray(lines[0].get_ydata(), dtype=float)
    assert ys[1] == 0.0 and ys[3] == 1.0 and math.isnan(ys[4])
    assert np.asarray(lines[0].get_xdata())[0] < 0
    # the twins: offset from each other, their own marker and line style, named as the same
    xa, xb = (np.asarray(line.get_xdata(), dtype=float) for line in lines)
    assert np.all(xb > xa) and lines[0].get_linestyle() != lines[1].get_linestyle()
    legend = fig.subfigs[1].legends[0]
    assert [t.get_text() for t in legend.get_texts()] == ["a", "b (= a)"]
    assert len({c.lines[0].get_marker() for c in ax.containers}) == 2
    # the legend sits below the axes, not over the data
    renderer = fig.canvas.get_renderer()
    assert legend.get_window_extent(renderer).y1 <= ax.get_window_extent(renderer).y0


def test_passive_figure_draws_each_series_rates_delays_and_the_target():
    fig = passive_figure(_passive_rows(), target_false_alarm_rate=0.05, width="page")
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 6 and {ax.get_title() for ax in visible} == {"gravity", "mass", "friction"}
    rate_axes = [ax for ax in visible if ax.get_xlabel() == "share of episodes"]
    assert rate_axes and all(any(list(line.get_xdata()) == [0.05, 0.05] for line in ax.lines) for ax in rate_axes)
    quartiles = list(np.percentile([3, 8, 40, 150] * 2, [25, 75]))  # two seeds' delays pooled
    delays = [line for ax in visible for line in ax.lines if list(line.get_xdata()) == quartiles]
    assert len(delays) == 3 * 2 * 9  # the quartiles of 3, 8, 40, 150 for each factor, size and series
    with pytest.raises(ValueError, match="no ok row"):
        passive_figure([{**_passive_rows()[0], "status": "error"}])


def test_passive_traces_are_aligned_at_each_episodes_shift_with_the_median_threshold():
    fig = passive_traces_figure(_passive_rows()[:2], width="column")  # one series, one factor, one size, 2 seeds
    (ax,) = [ax for ax in fig.axes if ax.get_visible()]
    traces = [line for line in ax.lines if len(line.get_xdata()) > 2]
    assert sorted((line.get_xdata()[0], len(line.get_xdata())) for line in traces) == [(-25, 60)] * 2 + [(-10, 40)] * 2
    assert any(list(line.get_ydata()) == [20.5, 20.5] for line in ax.lines)  # thresholds 20 and 21


def test_widths_and_styles_are_checked():
    assert figure_width("column") == 3.5 and figure_width("page") == 7.0 and figure_width("5.5") == 5.5
    for bad in ("wide", 1.0, "30"):
        with pytest.raises(ValueError, match="width"):
            figure_width(bad)
    assert FigureStyle(formats=("PDF", ".svg", "pdf")).formats == ("pdf", "svg")
    with pytest.raises(ValueError, match="formats"):
        FigureStyle(formats=("gif",))
    with pytest.raises(ValueError, match="dpi"):
        FigureStyle(dpi=10)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    for name in ("one", "two"):
        sweep = tiny_sweep(name=name, seeds=1, unseen=(-2.0, 0.0, 2.0) if name == "one" else (0.0, 3.0),
                           detectors=[DetectorSpec(FAKE, label="fake"),
                                      DetectorSpec(FAKE, {"flag_factor": "mass", "nominal": 1.0}, label="fake-mass")])
        run_sweep(sweep, out, executor="inline", progress=False)
    return out


def test_report_writes_each_format_at_the_width_and_dpi_asked_for(run_dir, capsys):
    assert main(["bench", "report", str(run_dir), "--bootstrap", "5", "--width", "column", "--format", "png",
                 "--format", "pdf", "--format", "svg", "--dpi", "120", "--sweep", "one"]) == 0
    for name in ("one",):
        for figure in ("heatmaps", "detection-vs-shift"):
            png = run_dir / f"{name}-{figure}.png"
            assert _png_size(png)[0] == round(3.5 * 120)
            assert (run_dir / f"{name}-{figure}.pdf").read_bytes()[:5] == b"%PDF-"
            assert b"<svg" in (run_dir / f"{name}-{figure}.svg").read_bytes()[:1000]
    capsys.readouterr()


def test_the_same_figure_gives_the_same_pdf_and_svg(tmp_path):
    style = FigureStyle(formats=("pdf", "svg"))
    files = [save_figure(FIGURES["harm"]("column"), tmp_path / name, style) for name in ("a", "b")]
    assert [p.name for p in files[0]] == ["a.pdf", "a.svg"]
    assert [p.read_bytes() for p in files[0]] == [p.read_bytes() for p in files[1]]  # no date in them


def test_report_filters_select_sweeps_and_detectors_and_refuse_unknown_ones(run_dir, capsys, tmp_path):
    report = make_report(run_dir, n_bootstrap=5, detectors=["fake-mass"], sweeps=["two"],
                         style=FigureStyle(formats=("svg",)))
    assert [(m.sweep, m.detector) for m in report.metrics] == [("two", "fake-mass")]
    assert {p.name for p in report.files} == {"two-heatmaps.svg", "two-detection-vs-shift.svg", "metrics.csv",
                                              "results.csv"}
    with (run_dir / "results.csv").open() as f:
        assert {r["detector"] for r in csv.DictReader(f)} == {"fake-mass"}
    before = sorted((p.name, p.stat().st_mtime_ns) for p in run_dir.iterdir())
    assert main(["bench", "report", str(run_dir), "--sweep", "three"]) == 2
    assert "no sweep 'three'" in capsys.readouterr().err
    assert main(["bench", "report", str(run_dir), "--detector", "pnn"]) == 2
    assert "no detector 'pnn'" in capsys.readouterr().err
    assert main(["bench", "report", str(run_dir), "--width", "huge"]) == 2
    assert "width" in capsys.readouterr().err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in run_dir.iterdir()) == before  # nothing written
