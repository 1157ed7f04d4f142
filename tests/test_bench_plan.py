"""``galilai bench plan``: a sweep's cost before it runs."""

from __future__ import annotations

import pytest
from bench_fakes import BUDGET, FAKE, BudgetFakeDetector, VirtualClock, ok_rows, tiny_sweep

from galilai_detect.bench import DetectorSpec, run_sweep
from galilai_detect.bench import plan as plan_mod
from galilai_detect.bench import work as work_mod
from galilai_detect.bench.plan import plan_sweep
from galilai_detect.cli import main


def test_counts_match_the_run_and_stored_rows_give_the_seconds(tmp_path):
    sweep = tiny_sweep(name="plan", seeds=2, unseen=(0.0, 5.0), detectors=[DetectorSpec(FAKE, {"sleep": 0.05})])
    cost = plan_sweep(sweep, workers=1)
    (d,) = cost.detectors
    assert (d.units, d.fits, d.detections, d.probe_detections) == (2, 2, 8, 0)
    assert d.seconds.source == "measured"
    assert 0.05 <= d.seconds.cell < 1.0  # the sleep, plus making the test env
    assert cost.wall_seconds == pytest.approx(d.core_seconds)  # one worker runs everything

    summary = run_sweep(sweep, tmp_path / "run", executor="inline", progress=False)
    assert summary.units == d.units
    rows = ok_rows(tmp_path / "run", sweep, n=d.detections)
    stored = plan_sweep(sweep, workers=2, stored=tmp_path / "run")
    (s,) = stored.detectors
    assert s.seconds.source == "8 stored rows"
    assert s.seconds.cell == pytest.approx(sum(r["wall_time"] for r in rows) / len(rows))
    # two workers: a seed each, so the wall time is the longer unit
    assert stored.wall_seconds == pytest.approx(max(s.seconds.unit(n) for n in s.unit_cells))


def test_linear_budgets_are_extrapolated_from_reduced_probes(monkeypatch):
    # the fake's seconds have the PNN's form, so the PNN's probe design must recover them; they pass
    # on a virtual clock, so the measured figures do not depend on the machine's load
    clock = VirtualClock()
    monkeypatch.setattr(BudgetFakeDetector, "clock", clock)
    monkeypatch.setattr(work_mod, "time", clock)
    inline = plan_mod.make_executor
    monkeypatch.setattr(plan_mod, "make_executor", lambda kind, **kw: inline("inline"))  # in this process, on the clock
    monkeypatch.setitem(plan_mod.DESIGNS, BUDGET, plan_mod.DESIGNS["pnn"])
    monkeypatch.setattr(plan_mod, "FULL_PROBE_SECONDS", 0.0)  # as for a sweep too dear to probe at full settings
    params = {"search": {"n_plans": 4, "n_iterations": 12}, "epochs": 12}
    sweep = tiny_sweep(name="budget", seeds=1, unseen=(0.0, 5.0), seen=(0.4,), detectors=[DetectorSpec(BUDGET, params)])
    (d,) = plan_sweep(sweep, workers=1).detectors
    full = BudgetFakeDetector(**params)
    assert d.seconds.source == "measured, extrapolated"
    # probes at (1, 1), (3, 1), (3, 3) take at most 0.27 s; the full fit takes 1.68 s
    assert d.seconds.fit == pytest.approx(full.full_fit_seconds(), rel=1e-6)
    assert d.seconds.cell == pytest.approx(full.detect_per_epoch * 144, rel=1e-6)
    # a unit that cheap is measured at its full settings by default
    monkeypatch.setattr(plan_mod, "FULL_PROBE_SECONDS", 30.0)
    (d,) = plan_sweep(sweep, workers=1).detectors
    assert d.seconds.source == "measured" and d.seconds.fit == pytest.approx(full.full_fit_seconds(), rel=1e-6)


def test_cli(tmp_path, capsys):
    sweep = tiny_sweep(name="plan-cli", seeds=1, detectors=[DetectorSpec(FAKE, label="fake")])
    path = sweep.save(tmp_path / "s.toml")
    assert main(["bench", "run", str(path), "--out", str(tmp_path / "run"), "--executor", "inline", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["bench", "plan", str(path), "--workers", "2", "--from", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "plan-cli (GalilAI/Hopper-v0): 4 cells x 1 seeds" in out and "fake" in out and "4 stored rows" in out
    assert "core-hours" in out and "on 2 workers" in out
    assert main(["bench", "plan", str(path), "--from", str(tmp_path / "nothing")]) == 2
    assert "no results store" in capsys.readouterr().err
