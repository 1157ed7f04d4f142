"""``galilai bench plan``: a sweep's cost before it runs."""

from __future__ import annotations

import pytest
from bench_fakes import BUDGET, CALIBRATED_BUDGET, FAKE, BudgetFakeDetector, VirtualClock, ok_rows, tiny_sweep

from galilai_detect.bench import DetectorSpec, run_sweep
from galilai_detect.bench import plan as plan_mod
from galilai_detect.bench import work as work_mod
from galilai_detect.bench.plan import plan_sweep
from galilai_detect.cli import main


@pytest.fixture(autouse=True)
def idle_machine(monkeypatch):
    """An idle machine of 2 CPUs, so the estimates do not depend on this one's load."""
    monkeypatch.setattr(plan_mod.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(plan_mod.os, "cpu_count", lambda: 2)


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
    params = {"search": {"n_plans": 4, "n_iterations": 12}, "epochs": 12}
    sweep = tiny_sweep(name="budget", seeds=1, unseen=(0.0, 5.0), seen=(0.4,), detectors=[DetectorSpec(BUDGET, params)])
    (d,) = plan_sweep(sweep, workers=1).detectors
    full = BudgetFakeDetector(**params)
    # a unit under FULL_PROBE_SECONDS, but the run's only one: measuring it at full settings would
    # cost as much as running the sweep, so it is extrapolated
    assert d.seconds.source == "measured, extrapolated"
    # probes at (1, 1), (3, 1), (3, 3) take at most 0.27 s; the full fit takes 1.68 s
    assert d.seconds.fit == pytest.approx(full.full_fit_seconds(), rel=1e-6)
    assert d.seconds.cell == pytest.approx(full.detect_per_epoch * 144, rel=1e-6)
    assert clock.now < 0.2 * d.core_seconds  # the warm-up and the three probes: a fraction of the run
    # among 20 units, measuring one at full settings costs less than PROBE_SHARE of the run: it is
    spent = clock.now
    (d,) = plan_sweep(sweep.select(n_seeds=20), workers=1).detectors
    assert d.seconds.source == "measured" and d.seconds.fit == pytest.approx(full.full_fit_seconds(), rel=1e-6)
    assert clock.now - spent < plan_mod.PROBE_SHARE * d.core_seconds


def test_the_pnns_cheaper_test_models_are_extrapolated_along_their_own_epochs(virtual, monkeypatch):
    # test_epochs apart from the training model's epochs (the PNN's named departure): the cells
    # cost what their own epochs make them, the fit what its epochs make it
    monkeypatch.setitem(plan_mod.DESIGNS, BUDGET, plan_mod.DESIGNS["pnn"])
    params = {"search": {"n_plans": 4, "n_iterations": 12}, "epochs": 12}
    sweep = tiny_sweep(name="cheap", seeds=1, unseen=(0.0, 5.0), seen=(0.4,),
                       detectors=[DetectorSpec(BUDGET, params, label="paper"),
                                  DetectorSpec(BUDGET, {**params, "test_epochs": 8}, label="cheap")])
    paper, cheap = plan_sweep(sweep, workers=1).detectors
    full = BudgetFakeDetector(**params)
    assert paper.seconds.cell == pytest.approx(full.detect_per_epoch * 12 * 12, rel=1e-6)
    assert cheap.seconds.cell == pytest.approx(full.detect_per_epoch * 12 * 8, rel=1e-6)
    assert cheap.seconds.fit == pytest.approx(paper.seconds.fit, rel=1e-6) == full.full_fit_seconds()
    # and the real PNN's probes set test_epochs beside epochs (reduced, then extrapolated)
    from galilai_detect import PNNDetector

    design = plan_mod._pnn_design(PNNDetector(epochs=40, test_epochs=8, progress=False), 19)
    assert [p[("epochs",)] for p in design.points] == [1, 1, 10]
    assert [p[("test_epochs",)] for p in design.points] == [1, 1, 2]
    assert design.warm_up[("test_epochs",)] == 1


@pytest.fixture
def virtual(monkeypatch):
    """Probes in this process on a virtual clock (the fakes' seconds pass on it, not the machine's)."""
    clock = VirtualClock()
    monkeypatch.setattr(BudgetFakeDetector, "clock", clock)
    monkeypatch.setattr(work_mod, "time", clock)
    inline = plan_mod.make_executor
    monkeypatch.setattr(plan_mod, "make_executor", lambda kind, **kw: inline("inline"))
    return clock


def test_the_probes_calibrate_on_two_envs_and_the_sweeps_count_is_extrapolated(virtual, monkeypatch):
    monkeypatch.setitem(plan_mod.DESIGNS, CALIBRATED_BUDGET, plan_mod.DESIGNS["pnn"])
    params = {"search": {"n_plans": 4, "n_iterations": 8}, "epochs": 8, "per_probe": 0.5}
    specs = [DetectorSpec(CALIBRATED_BUDGET, params, label="calibrated"),
             DetectorSpec(CALIBRATED_BUDGET, {**params, "verdict": "paper"}, label="paper")]
    sweep = tiny_sweep(name="calib", seeds=2, seen=(0.4,), detectors=specs, probes=19)
    calibrated, paper = plan_sweep(sweep, workers=1).detectors
    assert calibrated.seconds.calibration == pytest.approx(19 * 0.5)  # measured on 2 probes, scaled to 19
    assert calibrated.probe_detections == 2 * 19
    # a verdict that reads no calibration is not calibrated in the run, nor in the plan
    assert paper.seconds.calibration == 0 and paper.probe_detections == 0
    # the probes calibrated on 2 envs each (the sweep's 19 would have cost 9.5 s per probe unit)
    assert virtual.now < 0.5 * (calibrated.core_seconds + paper.core_seconds)


def test_load_scales_the_wall_time(virtual, monkeypatch, tmp_path):
    assert plan_mod.load_factor(0.0, 2, 2) == 1.0
    assert plan_mod.load_factor(1.0, 2, 2) == pytest.approx(1.5)  # the probe had a core, each worker 2/3 of one
    assert plan_mod.load_factor(4.0, 2, 2) == pytest.approx(6 / 5)
    assert plan_mod.load_factor(0.0, 2, 4) == pytest.approx(2.0)  # more workers than cores
    monkeypatch.setitem(plan_mod.DESIGNS, BUDGET, plan_mod.DESIGNS["pnn"])
    sweep = tiny_sweep(name="load", seeds=2, seen=(0.4,), detectors=[DetectorSpec(BUDGET, {"epochs": 4})])
    idle = plan_sweep(sweep, workers=2)
    monkeypatch.setattr(plan_mod.os, "getloadavg", lambda: (1.0, 1.0, 1.0))
    loaded = plan_sweep(sweep, workers=2)
    assert loaded.load_factor == pytest.approx(1.5) and loaded.cpus == 2
    assert loaded.wall_seconds == pytest.approx(1.5 * idle.wall_seconds)
    assert loaded.idle_wall_seconds == pytest.approx(idle.wall_seconds)  # the probe had a core to itself
    assert "load average 1.00 1.00 1.00 on 2 CPUs" in str(loaded) and "1.50x the probe's seconds" in str(loaded)
    # stored rows are a run's own seconds, under its own load: not scaled
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    stored = plan_sweep(sweep, workers=2, stored=tmp_path)
    assert stored.wall_seconds == pytest.approx(max(stored.detectors[0].seconds.unit(n)
                                                    for n in stored.detectors[0].unit_cells))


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
    # a detector the stored rows do not cover is measured, and the plan says why
    other = tiny_sweep(name="plan-cli", seeds=1, detectors=[DetectorSpec(FAKE, {"sleep": 0.01}, label="fake")])
    assert main(["bench", "plan", str(other.save(tmp_path / "o.toml")), "--from", str(tmp_path / "run")]) == 0
    out, err = capsys.readouterr()
    assert "measuring fake (" in err and "4 ok rows of 'bench_fakes:FakeDetector' on this task, but with other " \
        "params" in err
    assert "measured (none stored)" in out


def test_a_small_budget_is_measured_rather_than_extrapolated():
    # probing a budget of 3 at 1 and 2 costs as much as at 3, and doubles the noise of the difference
    assert plan_mod._linear_points(3, 1) == (3, 3) and plan_mod._linear_points(20, 1) == (1, 5)
    assert plan_mod._linear_points(12, 1) == (1, 3) and plan_mod._linear_points(20, 2) == (2, 5)
