"""Collect benchmark run directories into the files ``docs/results.md`` shows.

    python docs/results/collect.py RUNS [--bootstrap 1000]

``RUNS`` holds one directory per pane under ``quick/`` and ``full/``, each with the
``results.db`` that ``galilai bench run SWEEP --out RUNS/<group>/<pane>`` wrote (the commands are
in ``docs/results/run.sh``). For each pane this writes, under ``docs/results/<group>/<pane>/``,
the heatmaps and detection-vs-shift PNGs, ``metrics.csv``, ``results.csv`` (the raw rows),
``info.jsonl`` (each detection's diagnostics) and ``sweep.toml``; and per group a Markdown table and a list of heatmaps
(``docs/results/<group>-table.txt``, ``<group>-images.txt``) that ``docs/results.md`` includes.

A pane's store may hold the same sweep registered with different seed counts (a run extended
with ``--seeds``); the report uses, per detector, the most seeds whose rows are all there, so a
seed cut off by an interrupted run never appears as a partial count.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
from pathlib import Path

from galilai_detect.bench.active_report import sweep_title
from galilai_detect.bench.metrics import detector_metrics, write_metrics_csv
from galilai_detect.bench.plots import plot_detection_vs_shift, plot_heatmaps
from galilai_detect.bench.store import RESULT_COLUMNS, ResultStore

OUT = Path(__file__).resolve().parent
_DROP = {"info", "traceback", "versions", "params"}  # bulky columns; one `versions` row is kept in the table


def _complete_seeds(rows: list[dict], n_cells: int) -> list[int]:
    """Seeds 0..k-1 for the largest k whose rows cover every cell (ok or error)."""
    per_seed: dict[int, int] = {}
    for r in rows:
        per_seed[r["seed"]] = per_seed.get(r["seed"], 0) + 1
    seeds = []
    while per_seed.get(len(seeds), 0) >= n_cells:
        seeds.append(len(seeds))
    return seeds


def collect_pane(run_dir: Path, dest: Path, n_bootstrap: int) -> list[dict]:
    """Write one pane's files into ``dest``; return a summary row per detector."""
    summaries, metrics = [], []
    with ResultStore(run_dir / "results.db") as store:
        sweep = max(store.sweeps(), key=lambda s: (len(s.seeds), len(s.detectors)))  # the widest registration
        all_rows = store.rows(sweep)
        counts, kept_rows = {}, []
        for det in sweep.detectors:
            det_rows = [r for r in all_rows if r["detector"] == det.key]
            seeds = _complete_seeds(det_rows, len(sweep.cells))
            if not seeds:
                continue
            det_rows = [r for r in det_rows if r["seed"] in seeds]
            kept_rows += det_rows
            m = detector_metrics(det_rows, sweep.unseen_values, sweep.seen_test_values, sweep=sweep.name,
                                 sweep_id=sweep.identity(), detector=det.key, n_seeds=len(seeds),
                                 n_bootstrap=n_bootstrap)
            metrics.append(m)
            counts[det.key] = (m.flagged, m.total)
            ok = [r for r in det_rows if r["status"] == "ok"]
            summaries.append({
                "pane": sweep.name, "detector": det.key, "seeds": len(seeds), "rows": m.n_rows, "errors": m.n_errors,
                **m.values, "ci": m.ci,
                "detect_s": sum(r["detect_time"] or 0 for r in ok) / max(len(ok), 1),
                "fit_s": max((r["fit_time"] or 0 for r in ok), default=0.0),
                # each work unit fits once: its fit time is repeated on its rows
                "worker_min": (sum(r["wall_time"] or 0 for r in det_rows)
                               + sum(t for _, t in {(r["seed"], r["fit_time"]) for r in ok})) / 60,
                "versions": ok[0]["versions"] if ok else {},
                "fifths": per_fifth(ok, list(sweep.seen_test_values)),
            })
    if not metrics:
        return []
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    n_seeds = max(m.n_seeds for m in metrics)
    title = sweep_title(sweep, n_seeds)
    # counts are shown "of n_seeds"; a detector with fewer complete seeds is drawn on its own scale
    for group in sorted({m.n_seeds for m in metrics}, reverse=True):
        sub = {k: v for k, v in counts.items() if next(m for m in metrics if m.detector == k).n_seeds == group}
        suffix = "" if group == n_seeds else f"-{group}seeds"
        plot_heatmaps(sub, sweep.unseen_values, sweep.seen_test_values, sweep.nominal, group,
                      dest / f"heatmaps{suffix}.png", unseen_factor=sweep.unseen_factor,
                      seen_factor=sweep.seen_factor, title=sweep_title(sweep, group), train_values=sweep.train_values)
    plot_detection_vs_shift(counts, sweep.unseen_values, sweep.nominal, dest / "detection-vs-shift.png",
                            unseen_factor=sweep.unseen_factor, title=title)
    write_metrics_csv(metrics, dest / "metrics.csv")
    columns = [c for c in RESULT_COLUMNS if c not in _DROP]
    with (dest / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(kept_rows)
    with (dest / "info.jsonl").open("w") as f:  # each detection's diagnostics (belief set, distances, ...)
        for r in kept_rows:
            key = {k: r[k] for k in ("detector", "seed", "unseen_value", "seen_value", "is_ootd", "score")}
            f.write(json.dumps({**key, "info": r["info"]}) + "\n")
    (dest / "sweep.toml").write_text(dataclasses.replace(sweep, seeds=tuple(range(n_seeds))).to_toml())
    return summaries


def _fmt(v: float, ci: tuple[float, float] | None = None) -> str:
    if v != v:  # nan
        return "n/a"
    return f"{v:.2f}" if ci is None or ci[0] != ci[0] else f"{v:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def markdown(summaries: list[dict], group: str) -> str:
    lines = ["| pane | detector | seeds | cells | FPR (ID column) | detection rate | AUROC | FPR@95%TPR | fit (s) "
             "| s / detection | worker-minutes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        ci = s["ci"]
        errors = f" (+{s['errors']} errors)" if s["errors"] else ""
        lines.append(f"| [{s['pane']}]({group}/{s['pane']}/heatmaps.png) | {s['detector']} | {s['seeds']} | "
                     f"{s['rows']}{errors} | "
                     f"{_fmt(s['fpr'], ci['fpr'])} | {_fmt(s['detection_rate'], ci['detection_rate'])} | "
                     f"{_fmt(s['auroc'], ci['auroc'])} | {_fmt(s['fpr_at_95tpr'])} | {s['fit_s']:.0f} | "
                     f"{s['detect_s']:.1f} | {s['worker_min']:.1f} |")
    return "\n".join(lines)


def per_fifth(rows: list[dict], seen_values: list[float]) -> dict[str, list[str]]:
    """False positives (in-distribution column) and detection (every other column) per fifth of
    the seen test values, lowest first, as ``k/n``: the verdict over the whole seen range."""
    seen = sorted(seen_values)
    part = {v: min(4, 5 * i // len(seen)) for i, v in enumerate(seen)}
    out = {}
    for label, in_dist in (("false pos.", True), ("detection", False)):
        cells = []
        for k in range(5):
            sel = [r["is_ootd"] for r in rows if part[r["seen_value"]] == k and bool(r["in_distribution"]) == in_dist]
            cells.append(f"{sum(sel)}/{len(sel)}" if sel else "-")
        out[label] = cells
    return out


def fifths(summaries: list[dict]) -> str:
    """The per-fifth lines of every pane and detector collected."""
    lines = ["| pane | detector | seeds | | " + " | ".join(f"fifth {k + 1}" for k in range(5)) + " |",
             "|---|---|---|---|" + "---|" * 5]
    for s in summaries:
        for label, cells in s["fifths"].items():
            lines.append(f"| {s['pane']} | {s['detector']} | {s['seeds']} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def images(summaries: list[dict], group: str) -> str:
    panes = dict.fromkeys(s["pane"] for s in summaries)
    return "\n\n".join(f"**{p}**\n\n![{p}]({group}/{p}/heatmaps.png)" for p in panes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--bootstrap", type=int, default=1000)
    parser.add_argument("--groups", nargs="+", default=["full", "quick"], help="subdirectories of RUNS to collect")
    args = parser.parse_args()
    versions = None
    for group in args.groups:
        root = args.runs / group
        if not root.is_dir():
            continue
        summaries = []
        for run_dir in sorted(p for p in root.iterdir() if (p / "results.db").exists()):
            found = collect_pane(run_dir, OUT / group / run_dir.name, args.bootstrap)
            summaries += found
            versions = versions or next((s["versions"] for s in found if s["versions"]), None)
        # .txt, not .md: included into results.md by pymdownx.snippets, not pages of their own
        table = markdown(summaries, "results/" + group)
        (OUT / f"{group}-table.txt").write_text(table + "\n")
        (OUT / f"{group}-images.txt").write_text(images(summaries, "results/" + group) + "\n")
        (OUT / f"{group}-fifths.txt").write_text(fifths(summaries) + "\n")
        print(f"\n## {group}\n\n{table}")
    if versions:
        text = ", ".join(f"{k} {v}" for k, v in versions.items())
        (OUT / "versions.txt").write_text(text + "\n")
        print("\nversions: " + text)


if __name__ == "__main__":
    main()
