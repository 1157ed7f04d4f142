"""``galilai bench``: list the shipped sweeps, run a sweep, report a run directory, show its errors.

Exit codes of ``run``: 0 when every row computed is ``ok``, 1 when some cells are recorded as
errors (rerun the same command to retry them; ``galilai bench errors DIR`` shows their
tracebacks), 2 for bad arguments (a detector that cannot be imported here among them, unless
``--skip-unavailable``), 130 when interrupted (finished rows are kept; rerun to continue).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import Any

# Only the constants of the options: the harness itself is imported by the command that runs
# (`galilai envs` and `galilai --help` load none of it).
from galilai_detect.bench.lease import DEFAULT_LEASE_SECONDS, JOURNAL_MODES

__all__ = ["add_bench_parser"]


def _show_warning(message: Warning | str, *_: object, **__: object) -> None:
    print(f"warning: {message}", file=sys.stderr)


def _list(args: argparse.Namespace) -> int:
    from galilai_detect.bench.protocols import protocol_of
    from galilai_detect.bench.sweep import shipped_sweeps

    sweeps = shipped_sweeps()
    width = max(len(n) for n in sweeps)
    print(f"{'sweep'.ljust(width)}  {'env':24s} {_LIST_COLUMNS}")
    for name, s in sweeps.items():
        print(f"{name.ljust(width)}  {protocol_of(s).describe(s)}")
        if args.verbose:
            if s.description:
                print(f"{'':{width}}  {s.description}")
            # from the sweep itself, so it names every detector whatever the description says
            print(f"{'':{width}}  {protocol_of(s).detectors_word}: {'; '.join(d.summary() for d in s.detectors)}")
    return 0


#: The header of `bench list`'s third column (each protocol's ``describe``).
_LIST_COLUMNS = "factors; cells, seeds, probes (passive: shifts, episodes); detectors (harm: the policy)"


def _sweep_of(args: argparse.Namespace) -> Any:
    """The sweep ``args`` name, with ``--seeds`` and ``--probes`` applied (``ValueError`` if bad)."""
    from galilai_detect.bench.protocols import protocol_of
    from galilai_detect.bench.sweep import resolve_sweep

    # Detectors named "module:Class" are imported here and in the local workers (spawned with
    # this sys.path): let a module in the working directory resolve, as under `python -m`.
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    sweep = resolve_sweep(args.sweep)
    if args.seeds is not None:
        sweep = sweep.select(n_seeds=args.seeds)
    if args.probes is not None:
        sweep = protocol_of(sweep).with_probes(sweep, args.probes)
    return sweep


def _check_counts(args: argparse.Namespace) -> None:
    """``ValueError`` for a count option below 1 (``--workers 0`` used to mean "the CPUs")."""
    for option in ("workers", "cells_per_unit"):
        value = getattr(args, option, None)
        if value is not None and value < 1:
            raise ValueError(f"--{option.replace('_', '-')} must be at least 1, got {value}")


def _run(args: argparse.Namespace) -> int:
    from galilai_detect.bench.runner import run_sweep

    try:
        _check_counts(args)
        sweep = _sweep_of(args)
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = _show_warning  # restored by catch_warnings
            summary = run_sweep(sweep, args.out, detectors=args.detector, executor=args.executor,
                                workers=args.workers, address=args.address, keep_errors=args.keep_errors,
                                cells_per_unit=args.cells_per_unit, progress=not args.no_progress,
                                lease_seconds=args.lease_seconds, wait_for_others=not args.no_wait,
                                journal_mode=args.journal_mode, skip_unavailable=args.skip_unavailable)
    except ValueError as e:
        print(f"galilai bench run: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished rows are stored; run the same command again to continue", file=sys.stderr)
        return 130
    print(summary)
    if summary.in_progress_elsewhere:
        print(f"{summary.in_progress_elsewhere} rows are still being computed by other drivers on this store",
              file=sys.stderr)
    if summary.errors:
        print(f"{summary.errors} cells are recorded as errors (`galilai bench errors {args.out}` shows their "
              "tracebacks); run the same command again to retry them", file=sys.stderr)
        return 1
    return 0


def _plan(args: argparse.Namespace) -> int:
    from galilai_detect.bench.plan import check_plan, plan_sweep

    try:
        _check_counts(args)
        sweep = _sweep_of(args)
        check_plan(sweep, workers=args.workers, detectors=args.detector)
        cost = plan_sweep(sweep, workers=args.workers, detectors=args.detector, stored=args.stored,
                          cells_per_unit=args.cells_per_unit, log=lambda line: print(line, file=sys.stderr))
    except (ValueError, RuntimeError) as e:
        print(f"galilai bench plan: {e}", file=sys.stderr)
        return 2
    print(cost)
    return 0


def _report(args: argparse.Namespace) -> int:
    from galilai_detect.bench.plots import FigureStyle
    from galilai_detect.bench.report import make_report

    try:
        if args.bootstrap < 1:  # no resample gives no interval: a typo, not a wish
            raise ValueError(f"--bootstrap must be at least 1, got {args.bootstrap}")
        style = FigureStyle(width=args.width, formats=tuple(args.format or ("png",)), dpi=args.dpi)
        report = make_report(args.dir, n_bootstrap=args.bootstrap, seed=args.bootstrap_seed, plots=not args.no_plots,
                             style=style, detectors=args.detector, sweeps=args.sweep)
    except ValueError as e:
        print(f"galilai bench report: {e}", file=sys.stderr)
        return 2
    print(report.table())
    for path in report.files:
        print(f"wrote {path}")
    for path in report.removed:
        print(f"removed {path} (an earlier report's plot of a run no longer current)")
    return 0


def _errors(args: argparse.Namespace) -> int:
    from galilai_detect.bench.errors import error_rows, format_error_rows

    try:
        rows = error_rows(args.dir, detectors=args.detector, sweep=args.sweep)
    except ValueError as e:
        print(f"galilai bench errors: {e}", file=sys.stderr)
        return 2
    print(format_error_rows(rows, tracebacks=not args.no_traceback))
    return 0


def add_bench_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` and its subcommands to the ``galilai`` parser's subcommands."""
    bench = sub.add_parser("bench", help="run the paper's heatmap sweeps and report them",
                           description="Benchmark harness: sweeps of (unseen, seen) factor values, a SQLite store, "
                                       "metrics and heatmaps.")
    bsub = bench.add_subparsers(dest="bench_command", required=True)

    p = bsub.add_parser("list", help="list the shipped sweeps")
    p.add_argument("-v", "--verbose", action="store_true", help="print descriptions")
    p.set_defaults(run=_list)

    p = bsub.add_parser("run", help="run a sweep (resumes: finished rows are skipped)",
                        description="Run a sweep into DIR/results.db. Rerunning skips finished rows and "
                                    "retries cells recorded as errors (unless --keep-errors).")
    p.add_argument("sweep", metavar="SWEEP", help="a shipped sweep name (see `galilai bench list`) or a .toml/.yaml file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (holds results.db)")
    p.add_argument("--detector", action="append", metavar="NAME",
                   help="run only this detector (label or name; repeatable)")
    p.add_argument("--seeds", type=int, metavar="N", help="use seeds 0..N-1 instead of the sweep's")
    p.add_argument("--probes", type=int, metavar="N",
                   help="calibration probe envs per seed instead of the sweep's [calibration] probes (0: none)")
    p.add_argument("--executor", choices=("local", "ray", "inline"), default="local",
                   help="local process pool (default), a Ray cluster, or in this process")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes / Ray tasks in flight (default: CPUs)")
    p.add_argument("--address", help="Ray cluster address (default: start a local cluster)")
    p.add_argument("--keep-errors", action="store_true", help="do not retry cells recorded as errors")
    p.add_argument("--skip-unavailable", action="store_true",
                   help="run the other detectors when some cannot be imported here (default: that is an error, "
                        "exit code 2)")
    p.add_argument("--cells-per-unit", type=int, metavar="N",
                   help="cells per work unit (default: a whole seed, split only to keep workers busy)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--lease-seconds", type=float, default=DEFAULT_LEASE_SECONDS, metavar="S",
                   help="how long this driver's claims on cells last without a heartbeat: how soon other "
                        f"drivers on the store take over if it dies elsewhere or freezes (default {DEFAULT_LEASE_SECONDS:g})")
    p.add_argument("--no-wait", action="store_true",
                   help="exit when nothing is left to claim, instead of waiting for the cells other drivers hold")
    p.add_argument("--journal-mode", choices=JOURNAL_MODES,
                   help="SQLite journal mode of a new store: wal (default), or delete for a directory several "
                        "machines share (an existing store keeps the one it was created with)")
    p.set_defaults(run=_run)

    p = bsub.add_parser("plan", help="cells, fits, detections and the time a sweep will take, before running it",
                        description="Estimate a sweep's cost on this machine from a short measured probe "
                                    "(a few real work units at reduced budgets) or from an earlier run's rows.")
    p.add_argument("sweep", metavar="SWEEP", help="a shipped sweep name or a .toml/.yaml file")
    p.add_argument("--workers", type=int, metavar="N", help="workers of the run to plan (default: CPUs)")
    p.add_argument("--detector", action="append", metavar="NAME", help="only this detector (repeatable)")
    p.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 instead of the sweep's")
    p.add_argument("--probes", type=int, metavar="N", help="calibration probes per seed instead of the sweep's")
    p.add_argument("--cells-per-unit", type=int, metavar="N", help="as for `run`")
    p.add_argument("--from", dest="stored", metavar="DIR",
                   help="take the seconds from the rows of an earlier run in DIR instead of measuring")
    p.set_defaults(run=_plan)

    p = bsub.add_parser("errors", help="the error rows of a run directory, with their tracebacks",
                        description="Print every error row of DIR/results.db (a fit, calibration or detection "
                                    "that raised, or a worker that died): where, what, and the traceback.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--detector", action="append", metavar="NAME", help="only this detector (label or name; repeatable)")
    p.add_argument("--sweep", metavar="NAME", help="only the rows of this sweep")
    p.add_argument("--no-traceback", action="store_true", help="one line per error, without the tracebacks")
    p.set_defaults(run=_errors)

    p = bsub.add_parser("report", help="metrics table, CSVs and figures of a run directory",
                        description="Print the metrics of DIR/results.db and write them as CSV, with the raw rows "
                                    "and the figures (heatmaps, detection against shift, passive alarms and delays).")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N", help="bootstrap resamples (default 1000)")
    p.add_argument("--bootstrap-seed", type=int, default=0, metavar="S", help="bootstrap generator seed (default 0)")
    p.add_argument("--no-plots", action="store_true", help="metrics and CSVs only")
    p.add_argument("--width", default="page", metavar="W",
                   help="figure width: column (3.5 in), page (7 in, default) or inches; text is at least 7 pt at "
                        "that size")
    p.add_argument("--format", action="append", choices=("png", "pdf", "svg"),
                   help="figure file type (repeatable: one file of each; default png)")
    p.add_argument("--dpi", type=int, default=300, metavar="N", help="PNG resolution (default 300)")
    p.add_argument("--detector", action="append", metavar="NAME",
                   help="report only this detector (label or name; repeatable)")
    p.add_argument("--sweep", action="append", metavar="NAME", help="report only this sweep (repeatable)")
    p.set_defaults(run=_report)
