"""Harm sweeps in the benchmark harness: files, rows in the store, resume, reproducibility, errors, report."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from galilai_detect.bench import ResultStore
from galilai_detect.bench.harm_report import harm_grid, harm_line
from galilai_detect.bench.harm_sweep import HarmSweep
from galilai_detect.bench.harm_work import probe_points
from galilai_detect.bench.protocols import protocol_of
from galilai_detect.bench.report import make_report
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.seeds import harm_cell_seed, harm_episode_seed, harm_probe_policy_seed, harm_probe_seed
from galilai_detect.bench.sweep import load_sweep, shipped_sweeps
from galilai_detect.cli import main
from galilai_detect.harm import harm_threshold
from galilai_envs import TaskDistribution

# Timings, hosts and clocks differ between runs; everything else must not.
_VOLATILE = {"id", "sweep_id", "calibration_time", "rollout_time", "wall_time", "worker", "started_at", "finished_at"}


def tiny(**changes) -> HarmSweep:
    """A 2 x 2 pane of Hopper under the standing controller: 19 probes, 2 episodes of 30 steps."""
    sweep = HarmSweep(name="tiny-harm", env_id="GalilAI/Hopper-v0", seen_factor="mass", train_values=(0.5, 1.5),
                      seen_test_values=(0.8, 1.2), unseen_factor="gravity", unseen_values=(-30.0, -9.81),
                      nominal=-9.81, policy={"name": "standing"}, episodes=2, probes=19, max_steps=30, seeds=1)
    return dataclasses.replace(sweep, **changes)


def _stable(rows):
    return [{k: v for k, v in r.items() if k not in _VOLATILE} for r in rows]


def _run(path, out, *extra):
    return main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress", *extra])


def _rows(out, sweep):
    with ResultStore(out / DB_NAME) as store:
        return store.rows(sweep)


def test_harm_sweep_file_round_trip_identity_and_defaults(tmp_path):
    sweep = tiny(policy={"name": "standing", "settings": {"noise": 0.05}, "label": "pd"})
    back = load_sweep(sweep.save(tmp_path / "s.toml"))
    assert back == sweep and back.identity() == sweep.identity()
    assert sweep.detectors == (sweep.policy,) and sweep.policy.key == "pd" and sweep.policy.params == {"noise": 0.05}
    # the policy and the seeds are not the task (rows are keyed by the policy's config); [harm] is
    other = dataclasses.replace(sweep, policy=tiny().policy, seeds=(0, 1, 2))
    assert other.task_identity() == sweep.task_identity()
    assert dataclasses.replace(sweep, episodes=3).task_identity() != sweep.task_identity()
    # a file with only the pane gets the reference policy, 5 episodes, 100 probes, alpha 0.05, 1 seed
    text = "\n".join(line for line in tiny().to_toml().splitlines()
                     if not line.startswith(("[policy]", "name = \"standing\"", "[harm]", "episodes", "probes",
                                             "alpha", "max_steps")))
    bare = load_sweep(_write(tmp_path / "bare.toml", text))
    assert (bare.policy.name, bare.episodes, bare.probes, bare.alpha, bare.max_steps, bare.seeds) == (
        "reference", 5, 100, 0.05, None, (0,))


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(("harm", "message"), [
    ("[harm]\nepisodes = 2\nprobs = 19\n", r"\[harm\] has unknown keys \['probs'\]"),
    ("[harm]\nprobes = 10\n", r"alpha=0.05 needs at least 19 \[harm\] probes"),
    ("[harm]\nepisodes = 0\n", r"\[harm\] episodes must be an int >= 1, got 0"),
    ("[harm]\nalpha = 1.5\n", r"alpha"),
    ("[harm]\nmax_steps = 2.5\n", r"\[harm\] max_steps must be an int >= 1"),
    ("harm = 5\n", r"\[harm\] must be a table"),
])
def test_a_malformed_harm_table_is_refused_with_a_clear_message(tmp_path, capsys, harm, message):
    pane = "\n".join(line for line in tiny().to_toml().split("[harm]")[0].splitlines())
    text = (harm + "\n" + pane) if not harm.startswith("[") else (pane + "\n" + harm)
    path = _write(tmp_path / "bad.toml", text)
    with pytest.raises(ValueError, match=message):
        load_sweep(path)
    assert main(["bench", "run", str(path), "--out", str(tmp_path / "out"), "--executor", "inline"]) != 0
    assert "tiny-harm" in capsys.readouterr().err
    assert not (tmp_path / "out" / DB_NAME).exists()


def test_a_harm_sweep_runs_into_a_store_and_resumes_without_recomputing(tmp_path, capsys):
    sweep = tiny()
    path, out = sweep.save(tmp_path / "tiny.toml"), tmp_path / "out"
    assert _run(path, out) == 0
    assert "tiny-harm: 4 ok, 0 errors of 4 rows" in capsys.readouterr().out
    first = _rows(out, sweep)
    assert len(first) == 4 and {r["status"] for r in first} == {"ok"}
    assert _run(path, out) == 0
    assert "0 ok, 0 errors of 0 rows to compute (4 already" in capsys.readouterr().out
    assert _rows(out, sweep) == first  # untouched: same ids, same times
    # one more seed computes that seed's cells only
    assert _run(path, out, "--seeds", "2") == 0
    assert "4 ok, 0 errors of 4 rows to compute (4 already" in capsys.readouterr().out
    assert main(["bench", "list"]) == 0
    assert "hopper-gravity-mass-harm-quick" in capsys.readouterr().out


def test_harm_rows_are_bit_for_bit_reproducible_whatever_the_grouping_and_executor(tmp_path):
    sweep = tiny(seeds=(0, 3))
    path = sweep.save(tmp_path / "tiny.toml")
    assert _run(path, tmp_path / "a") == 0
    assert main(["bench", "run", str(path), "--out", str(tmp_path / "b"), "--executor", "local", "--workers", "2",
                 "--cells-per-unit", "1", "--no-progress"]) == 0
    a, b = _rows(tmp_path / "a", sweep), _rows(tmp_path / "b", sweep)
    key = lambda r: (r["seed"], r["seen_value"], r["unseen_value"])  # noqa: E731
    assert _stable(sorted(a, key=key)) == _stable(sorted(b, key=key))
    # seeds differ in their probes and reset noise, so in their returns
    assert {r["harm_threshold"] for r in a if r["seed"] == 0} != {r["harm_threshold"] for r in a if r["seed"] == 3}


def test_harm_rows_hold_the_calibrated_verdict_and_the_report_counts_it(tmp_path):
    sweep = tiny(seeds=(0, 1))
    out = tmp_path / "out"
    assert _run(sweep.save(tmp_path / "tiny.toml"), out) == 0
    rows = _rows(out, sweep)
    assert len(rows) == 8
    for r in rows:
        assert r["in_distribution"] == (r["unseen_value"] == -9.81)
        assert r["cell_seed"] == harm_cell_seed(r["seed"], r["unseen_value"], r["seen_value"])
        probes = np.array(r["info"]["probe_returns"])
        assert len(probes) == r["n_probes"] == 19 and len(r["info"]["returns"]) == r["n_episodes"] == 2
        # the probes are the pane's training distribution, the unseen factor nominal
        assert r["info"]["probe_values"] == [p["mass"] for p in TaskDistribution(
            "GalilAI/Hopper-v0", {"mass": (0.5, 1.5)}).probe_points(19, seed=harm_probe_seed(r["seed"]))]
        assert r["mean_return"] == pytest.approx(np.mean(r["info"]["returns"]))
        assert r["harm_threshold"] == harm_threshold(probes, 0.05)
        assert r["in_distribution_median"] == np.median(probes)
        assert r["return_ratio"] == pytest.approx(r["mean_return"] / np.median(probes))
        assert r["harmful"] == (r["mean_return"] < r["harm_threshold"])
        assert r["harm_p_value"] == pytest.approx((1 + np.sum(probes <= r["mean_return"])) / 20)
        assert r["probes_below"] == np.mean(probes < r["harm_threshold"])
    report = make_report(out, plots=True)
    (line,) = report.sections["harm"].lines
    shifted = [r["harmful"] for r in rows if not r["in_distribution"]]
    in_dist = [r["harmful"] for r in rows if r["in_distribution"]]
    assert (line.shifted, line.in_distribution) == (4, 4)
    assert line.harmful_shifted == np.mean(shifted) and line.harmful_in_distribution == np.mean(in_dist)
    assert line.probes_below == np.mean([r["probes_below"] for r in rows if r["unseen_value"] == -30.0
                                         and r["seen_value"] == 0.8])
    assert "harmful in-dist." in report.table() and "tiny-harm" in report.table()
    with (out / "harm_metrics.csv").open() as f:
        (written,) = list(csv.DictReader(f))
    assert float(written["harmful_in_distribution"]) == line.harmful_in_distribution
    with (out / "harm_results.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 8
    assert (out / "tiny-harm-harm.png").stat().st_size > 0


def test_a_failing_cell_becomes_an_error_row_and_is_retried(tmp_path, capsys):
    sweep = tiny(policy={"name": "bench_fakes:failing_policy", "settings": {"fail_at_mass": 1.2}})
    path, out = sweep.save(tmp_path / "tiny.toml"), tmp_path / "out"
    assert _run(path, out) == 1  # cells recorded as errors
    assert "2 ok, 2 errors" in capsys.readouterr().out
    rows = _rows(out, sweep)
    errors = [r for r in rows if r["status"] == "error"]
    assert {r["seen_value"] for r in errors} == {1.2}
    assert all("fake policy failure at mass 1.2" in r["error"] and r["traceback"] for r in errors)
    assert all(r["mean_return"] is None and r["harmful"] is None for r in errors)
    assert _run(path, out) == 1  # errors are computed again (and fail again)
    assert {r["attempts"] for r in _rows(out, sweep) if r["status"] == "error"} == {2}
    # a policy whose factory refuses its settings is refused before any cell, as a detector's bad params are
    capsys.readouterr()
    bad = tiny(policy={"name": "bench_fakes:failing_policy", "settings": {"no_such_setting": 1}}, name="bad")
    assert _run(bad.save(tmp_path / "bad.toml"), tmp_path / "bad") == 2
    assert "no_such_setting" in capsys.readouterr().err


def test_an_unknown_policy_is_refused_when_the_sweep_runs(tmp_path, capsys):
    path = tiny(policy={"name": "no-such-policy"}).save(tmp_path / "tiny.toml")
    assert _run(path, tmp_path / "out") != 0
    assert "unknown policy 'no-such-policy'" in capsys.readouterr().err


def test_harm_seeds_keep_the_values_stored_rows_are_computed_with():
    # stored harm rows were computed with these: a change of the scheme would mix two in a resumed store
    assert (harm_episode_seed(0), harm_probe_seed(1), harm_probe_policy_seed(2, 3), harm_cell_seed(0, -9.81, 0.8)) == (
        3333977922, 74868278, 1255927803, 2384025952)
    values = probe_points("GalilAI/Hopper-v0", "mass", (0.5, 1.0, 1.5), 3, 0)
    assert values == [p["mass"] for p in TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.5, 1.5)}).probe_points(
        3, seed=harm_probe_seed(0))]


def test_the_shipped_harm_sweeps_are_the_locomotion_panes():
    shipped = shipped_sweeps()
    for robot in ("hopper", "walker2d", "halfcheetah"):
        for pane in ("gravity-mass", "gravity_x-mass", "mass-friction"):
            harm, active = shipped[f"{robot}-{pane}-harm"], shipped[f"{robot}-{pane}"]
            assert harm.protocol == "harm" and harm.policy.name == "reference"
            assert (harm.env_id, harm.seen_factor, harm.train_values, harm.seen_test_values, harm.unseen_factor,
                    harm.unseen_values, harm.nominal) == (
                active.env_id, active.seen_factor, active.train_values, active.seen_test_values,
                active.unseen_factor, active.unseen_values, active.nominal)
            assert (harm.episodes, harm.probes, harm.alpha, harm.seeds) == (5, 100, 0.05, (0,))
    quick = shipped["hopper-gravity-mass-harm-quick"]
    assert quick.cells == shipped["hopper-gravity-mass-quick"].cells and quick.probes == 19
    with pytest.raises(ValueError, match="plan estimates active sweeps only"):
        protocol_of(quick).check_plannable(quick)


def test_the_report_line_counts_harmful_shares_per_column_over_ok_rows():
    sweep = tiny(seeds=(0, 1))

    def row(seed, unseen, seen, harmful, status="ok"):
        return {"seed": seed, "unseen_value": unseen, "seen_value": seen, "in_distribution": unseen == -9.81,
                "status": status, "harmful": None if status == "error" else harmful, "probes_below": 0.05 + 0.1 * seed,
                "harm_threshold": 10.0 + seed, "in_distribution_median": 20.0 + seed,
                "return_ratio": None if status == "error" else 0.5}

    rows = [row(0, -9.81, 0.8, True), row(0, -9.81, 1.2, False), row(1, -9.81, 0.8, False),
            row(1, -9.81, 1.2, False), row(0, -30.0, 0.8, True), row(0, -30.0, 1.2, True),
            row(1, -30.0, 0.8, False), row(1, -30.0, 1.2, None, status="error")]
    line = harm_line(rows, sweep, "tiny")
    assert (line.n_rows, line.n_errors, line.in_distribution, line.shifted) == (7, 1, 4, 3)
    assert line.harmful_in_distribution == 0.25 and line.harmful_shifted == pytest.approx(2 / 3)
    assert line.probes_below == pytest.approx(0.10) and line.harm_threshold == 10.5
    assert line.in_distribution_median == 20.5
    ratio, harmful, total = harm_grid(rows, sweep)
    assert total.tolist() == [[2, 2], [1, 2]] and harmful.tolist() == [[1, 1], [1, 0]]  # seen x unseen
