"""Calibration probes: every detector with ``calibrate`` gets the same in-distribution envs per seed."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import pytest
from bench_fakes import CALIBRATED, FAKE, keyed, ok_rows, tiny_sweep

from galilai_detect.bench import DetectorSpec, ResultStore, Sweep, load_sweep, run_sweep
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.work import probe_env_seed, probe_values
from galilai_detect.cli import main
from galilai_detect.seeding import Stream, derive_seed

TRAIN = (0.5, 1.0, 1.5)
N = 3


def _sweep(**kw):
    base = dict(detectors=[DetectorSpec(CALIBRATED, label="a"), DetectorSpec(CALIBRATED, {"sleep": 0.0001}, label="b"),
                           DetectorSpec(FAKE, label="plain")], train=TRAIN, probes=N)
    return tiny_sweep(**{**base, **kw})


@pytest.fixture(scope="module")
def inline(tmp_path_factory):
    """The rows of ``_sweep()`` run inline: 3 detectors x 2 seeds x 4 cells."""
    out = tmp_path_factory.mktemp("inline")
    run_sweep(_sweep(), out, executor="inline", progress=False)
    return ok_rows(out, _sweep(), 24)


def test_probes_are_in_distribution_off_the_grid_and_reset(inline):
    nominal = gym.make("GalilAI/Hopper-v0").unwrapped.causal_factors
    margin = 1e-3 * (max(TRAIN) - min(TRAIN))
    for row in (r for r in inline if r["detector"] != "plain"):
        probes = row["info"]["probes"]
        assert len(probes) == N
        masses = [p["factors"]["mass"] for p in probes]
        assert masses == list(probe_values(TRAIN, N, row["seed"]))
        for j, p in enumerate(probes):
            assert min(TRAIN) < p["factors"]["mass"] < max(TRAIN)
            assert min(abs(p["factors"]["mass"] - t) for t in TRAIN) > margin
            assert {k: v for k, v in p["factors"].items() if k != "mass"} == {k: v for k, v in nominal.items()
                                                                               if k != "mass"}
            fresh = gym.make("GalilAI/Hopper-v0", do={"mass": p["factors"]["mass"], "gravity_x": 0.0})
            fresh.reset(seed=probe_env_seed(row["seed"], j))
            assert fresh.unwrapped.state_vector().tolist() == p["state"]


def test_every_detector_of_a_seed_gets_the_same_probes(inline):
    by_seed = {}
    for row in (r for r in inline if r["detector"] != "plain"):
        by_seed.setdefault(row["seed"], set()).add(repr(row["info"]["probes"]))
    assert set(by_seed) == {0, 1} and all(len(v) == 1 for v in by_seed.values())
    assert by_seed[0] != by_seed[1]


def test_calibration_time_recorded_and_plain_detector_untouched(inline, tmp_path):
    assert all(r["calibration_time"] is not None and r["calibration_time"] >= 0
               for r in inline if r["detector"] != "plain")
    plain = [r for r in inline if r["detector"] == "plain"]
    assert plain and all(r["calibration_time"] is None and "probes" not in r["info"] for r in plain)
    # the plain detector's rows are those of a run without probes (another task, same numbers)
    sweep = _sweep(detectors=[DetectorSpec(FAKE, label="plain")], probes=0)
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert keyed(ok_rows(tmp_path, sweep)) == keyed(plain)


def test_results_do_not_depend_on_executor_or_grouping(inline, tmp_path):
    sweep = _sweep()
    want = keyed(inline)
    run_sweep(sweep, tmp_path / "single", executor="inline", cells_per_unit=1, progress=False)
    run_sweep(sweep, tmp_path / "local", executor="local", workers=2, cells_per_unit=3, progress=False)
    for name in ("single", "local"):
        rows = ok_rows(tmp_path / name, sweep)
        assert keyed(rows) == want  # == on floats: bit-identical scores, which depend on the probes
        assert {(r["detector"], r["seed"], repr(r["info"].get("probes"))) for r in rows} == {
            (r["detector"], r["seed"], repr(r["info"].get("probes"))) for r in inline}


def test_failing_or_missing_calibration_is_an_error_row(tmp_path):
    sweep = _sweep(detectors=[DetectorSpec(CALIBRATED, {"fail_calibrate": True})], seeds=1)
    assert run_sweep(sweep, tmp_path / "fail", executor="inline", progress=False).errors == 4
    with ResultStore(tmp_path / "fail" / DB_NAME) as store:
        rows = store.rows(sweep)
    assert all(r["error"] == "calibrate failed: RuntimeError: fake calibration failure" for r in rows)
    assert all(r["calibration_time"] is not None for r in rows)
    # without probes the calibrated detector is never calibrated, and says so in every row
    bare = dataclasses.replace(sweep, detectors=[DetectorSpec(CALIBRATED)], probes=0)
    assert run_sweep(bare, tmp_path / "bare", executor="inline", progress=False).errors == 4


def test_a_verdict_that_reads_no_calibration_is_not_calibrated(tmp_path):
    sweep = _sweep(detectors=[DetectorSpec(CALIBRATED, {"uses_calibration": False}, label="paper"),
                              DetectorSpec(CALIBRATED, label="calibrated")], seeds=1)
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    rows = ok_rows(tmp_path, sweep, 8)
    paper = [r for r in rows if r["detector"] == "paper"]
    assert all(r["calibration_time"] is None and "probes" not in r["info"] for r in paper)
    assert all(r["calibration_time"] is not None for r in rows if r["detector"] == "calibrated")


def test_the_active_detectors_say_whether_their_verdict_reads_a_calibration():
    from galilai_detect import GalilAIDetector, PNNDetector

    assert GalilAIDetector().uses_calibration and not GalilAIDetector(verdict="paper").uses_calibration
    # the PNN's paper threshold is the mean score of the probes calibrate gets
    assert PNNDetector().uses_calibration and PNNDetector(verdict="paper").uses_calibration


def test_probe_values_follow_the_seeding_scheme():
    values = probe_values(TRAIN, 5, 7)
    assert values[:2] == probe_values(TRAIN, 2, 7) and probe_values(TRAIN, 0, 7) == ()
    assert probe_values((1.5, 0.5), 5, 7) == probe_values((0.5, 1.5), 5, 7)  # the range only, not the order
    assert probe_env_seed(3, 0) == derive_seed(3, Stream.PROBES, 1)
    # pinned: a change would silently make every calibrated row irreproducible
    assert probe_values((0.5, 1.5), 2, 0) == (0.7957290402192855, 1.0398137458987584)
    with pytest.raises(ValueError, match="no room"):
        probe_values([i / 1000 for i in range(1001)], 1, 0)  # every point within 1e-3 of the grid


def test_calibration_round_trips_and_is_part_of_the_identity(tmp_path):
    sweep = _sweep(probes=19)
    assert load_sweep(sweep.save(tmp_path / "s.toml")) == sweep
    assert "[calibration]\nprobes = 19" in sweep.to_toml()
    assert Sweep.from_dict(sweep.to_dict()) == sweep
    assert "calibration" not in _sweep(probes=0).to_toml()  # 0: no table, the identity of a sweep without one
    assert len({_sweep(probes=n).task_identity() for n in (0, 3, 19)}) == 3


@pytest.mark.parametrize("table,message", [
    ("probes = -1", "non-negative int"),
    ("probes = 2.5", "non-negative int"),
    ("probes = true", "non-negative int"),
    ('probes = "19"', "non-negative int"),
    ("alpha = 0.05", "unknown keys"),
    ("", "needs 'probes'"),
])
def test_bad_calibration_tables(tmp_path, table, message):
    text = _sweep(probes=0).to_toml() + f"\n[calibration]\n{table}\n"
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_sweep(path)
    with pytest.raises(ValueError, match="must be a table"):
        Sweep.from_dict({**_sweep().to_dict(), "calibration": 19})


def test_cli_probes_override_and_report(tmp_path, capsys):
    path = _sweep(probes=0, seeds=1).save(tmp_path / "s.toml")
    out = tmp_path / "out"
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--probes", "2",
                 "--no-progress"]) == 0
    with ResultStore(out / DB_NAME) as store:
        (sweep,) = store.sweeps()
        rows = store.rows(sweep)
    assert sweep.probes == 2 and all(len(r["info"]["probes"]) == 2 for r in rows if r["detector"] != "plain")
    capsys.readouterr()
    assert main(["bench", "report", str(out), "--bootstrap", "10", "--no-plots"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "calib. s" in lines[0]
    assert [line.split()[-1] == "-" for line in lines[2:5]] == [False, False, True]  # a, b, plain
    assert main(["bench", "run", str(path), "--out", str(out), "--probes", "-1"]) == 2


def test_a_detector_fitted_on_the_distribution_places_its_own_envs_and_skips_the_shared_probes(tmp_path):
    from galilai_detect.bench.active_protocol import ActiveProtocol
    from galilai_detect.bench.work import fit_unit, unit_distribution

    spec = DetectorSpec("galilai", {"grid_size": 3, "n_probes": 19, "n_check": 0, "guarantee": "marginal",
                                    "search": {"n_plans": 4, "n_iterations": 1, "n_actions": 2}}, fit="distribution")
    assert DetectorSpec.from_dict(spec.to_dict()) == spec and spec.to_dict()["fit"] == "distribution"
    assert spec.config_id() != DetectorSpec(spec.name, spec.params).config_id()  # another detector's rows
    assert "fit" not in DetectorSpec(spec.name, spec.params).to_dict()  # earlier stores keep their ids
    with pytest.raises(ValueError, match="fit must be one of"):
        DetectorSpec("galilai", fit="grid")
    sweep = _sweep(detectors=[spec])
    unit = ActiveProtocol().unit(sweep, spec, 0, sweep.cells[:1], sweep.identity(), 0)
    dist = unit_distribution(unit)
    assert dict(dist.seen) == {"mass": (min(TRAIN), max(TRAIN))}
    fitted = fit_unit(unit)
    assert fitted.error is None, fitted.traceback
    assert fitted.calibration_time is None and fitted.train_envs == []  # its own probes, not the shared ones
    det = fitted.detector
    assert det.grid_axes is not None and len(det.grid_axes["mass"]) == 3
    assert len(det.calibration.probe_statistics) == 19  # its own n_probes, not the sweep's 3
    fitted.close()
