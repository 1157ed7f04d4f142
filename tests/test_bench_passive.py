"""Passive sweeps in the benchmark harness: files, units, rows in the store, resume, report."""

from __future__ import annotations

import dataclasses
import sqlite3

import numpy as np
import pytest

from galilai_detect.bench import ResultStore, run_sweep
from galilai_detect.bench.passive_sweep import AggregateSpec, AlarmSpec, EpisodeSpec, PassiveSweep, PolicySpec, check_passive_against_env
from galilai_detect.bench.passive_work import cell_metrics, shift_seed, shift_steps
from galilai_detect.bench.report import make_report
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.store import SCHEMA_VERSION
from galilai_detect.bench.sweep import load_sweep, resolve_sweep, shipped_sweeps, sweep_from_dict
from galilai_detect.passive import Raw, Transitions, WindowMean, calibrate_scores

# Timings, hosts and clocks differ between runs; everything else must not.
_VOLATILE = {"id", "sweep_id", "fit_time", "calibration_time", "collect_time", "score_time", "wall_time", "worker",
             "started_at", "finished_at"}


SEEDS_SEEN: list = []


def scripted_policy(env, *, amplitude=0.4, seed=None):
    """A policy factory (``test_bench_passive:scripted_policy``): a sinusoidal gait plus seeded noise."""
    SEEDS_SEEN.append(seed)
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(seed)
    state = {"t": 0}

    def act(obs):
        state["t"] += 1
        wave = np.sin(0.3 * state["t"] + np.arange(len(low))) + 0.3 * rng.standard_normal(len(low))
        return np.clip(0.5 * (low + high) + amplitude * (high - low) * wave, low, high).astype(np.float32)

    return act


class StepDetector:
    """A fake passive detector (``test_bench_passive:StepDetector``) scoring each transition by its
    step in the episode: it sees nothing of the shift, so against the same steps of nominal
    episodes it must score exactly 0.5, and it would alarm only past the calibration's last step."""

    def __init__(self, seed=None):
        self.seed = seed

    def fit(self, transitions):
        return self

    def score(self, transitions):
        assert transitions.shifted is None  # the harness hides the labels
        return transitions.step.astype(float)


def tiny(**changes) -> PassiveSweep:
    sweep = PassiveSweep(
        name="tiny-passive", env_id="GalilAI/Hopper-v0", env_kwargs={"terminate_when_unhealthy": False},
        shifts={"gravity": {"minor": 1.1, "severe": 2.0}},
        detectors=["gaussian"], episodes=EpisodeSpec(train=3, calibration=19, test=4, steps=40, shift_step=(10, 25)),
        alarm=AlarmSpec(0.05), aggregates=["raw", {"kind": "window_mean", "window": 5}], seeds=1)
    return dataclasses.replace(sweep, **changes)


def _stable(rows):
    return [{k: v for k, v in r.items() if k not in _VOLATILE} for r in rows]


def test_passive_sweep_file_round_trip_and_identity(tmp_path):
    sweep = tiny(policy=PolicySpec("test_bench_passive:scripted_policy"))
    back = load_sweep(sweep.save(tmp_path / "s.toml"))
    assert back == sweep and back.identity() == sweep.identity()
    # adding a shift or an aggregate keeps the task (rows are shared); the episodes make a new one
    more = dataclasses.replace(sweep, aggregates=sweep.aggregates + (AggregateSpec("cusum", {"drift": 1.0}),))
    assert more.task_identity() == sweep.task_identity() and more.identity() != sweep.identity()
    longer = dataclasses.replace(sweep, episodes=dataclasses.replace(sweep.episodes, steps=41))
    assert longer.task_identity() != sweep.task_identity()
    # relative shifts resolve against the nominal value; cells name factor, size, value, aggregate
    assert sweep.cells()[2] == ("gravity", "severe", pytest.approx(-19.62), "raw")
    shipped = shipped_sweeps()
    for robot in ("hopper", "walker2d", "halfcheetah"):
        for name in (f"{robot}-passive", f"{robot}-passive-quick"):
            s = shipped[name]
            assert isinstance(s, PassiveSweep) and {"mass", "gravity"} <= {f.factor for f in s.shifts}
            assert len(s.shifts) >= 3 and resolve_sweep(name) == s
            check_passive_against_env(s)


@pytest.mark.parametrize("change, match", [
    ({"protocol": "pasive"}, "unknown protocol"),
    ({"episodes": {"train": 3, "calibration": 5, "test": 2, "steps": 40, "shift_step": [10, 20]}},
     "needs at least 19 calibration episodes"),
    ({"episodes": {"train": 3, "calibration": 19, "test": 2, "steps": 20, "shift_step": [10, 20]}}, "< steps"),
    ({"shifts": {"gravity_x": {"minor": 1.1, "severe": 2.0}}}, None),  # checked against the env: below
    ({"aggregates": [{"kind": "window_mean"}]}, "takes exactly"),
    ({"policy": {"name": "sb3:model.zip"}}, "needs its algorithm"),
    ({"policy": {"name": "random", "params": {"noise": 0.1}}}, "'params' are for"),
    ({"shifts": {"mass": {"minor": 1.5, "severe": 1.5}}}, "minor and severe"),
    ({"alarm": {"false_alarm_rate": 0.05, "per": "run"}}, "per must be"),
])
def test_bad_passive_sweeps_are_refused_clearly(change, match):
    data = {**tiny().to_dict(), **change}
    if match is None:
        sweep = sweep_from_dict(data)
        with pytest.raises(ValueError, match="nominal value 0"):
            sweep.shift_values()
        return
    with pytest.raises(ValueError, match=match):
        sweep_from_dict(data)


def _episodes(n_steps, shift_at):
    """Transitions of episodes of ``n_steps`` steps, shifted from step ``shift_at[e]`` (-1: never)."""
    episode = np.repeat(np.arange(len(shift_at)), n_steps)
    step = np.tile(np.arange(n_steps), len(shift_at))
    shifted = np.concatenate([(np.arange(n_steps) >= k) if k >= 0 else np.zeros(n_steps, bool) for k in shift_at])
    z = np.zeros((len(episode), 1))
    return Transitions(z, z, z, episode, step, shifted)


def test_cell_metrics_count_false_alarms_detections_and_delays():
    test = _episodes(10, [4, 4, 6, -1])
    scores = np.zeros(40)
    # ep 0: alarm 2 steps after its shift; ep 1: before it; ep 2: on the shifted transition itself
    scores[[0 * 10 + 6, 1 * 10 + 2, 2 * 10 + 6, 3 * 10 + 8]] = 5.0
    cal = calibrate_scores(np.zeros(190), _episodes(10, [-1] * 19), alpha=0.05, aggregate=Raw())
    m = cell_metrics(scores, test, cal)
    assert list(shift_steps(test)) == [4, 4, 6, -1]
    assert m["info"]["first_alarms"] == [6, 2, 6, 8]
    assert m["false_alarm_rate"] == 0.5  # ep 1 alarmed before its shift, ep 3 has none and alarmed
    assert m["detection_rate"] == pytest.approx(2 / 3) and m["info"]["delays"] == [2, 0]
    assert m["median_delay"] == 1.0 and m["mean_delay"] == 1.0
    assert m["n_steps"] == 40 and m["n_shifted"] == 6 + 6 + 4 and m["matched_auroc"] is None
    # time-matched negatives: nominal episodes scoring like the test episodes' shifted steps give 0.5
    nominal = _episodes(10, [-1, -1])
    same = cell_metrics(np.tile(np.arange(10.0), 4), test, cal, np.tile(np.arange(10.0), 2), nominal)
    assert same["matched_auroc"] == 0.5 and same["auroc"] > 0.8  # the pre-shift steps are not a fair baseline
    # a window mean raises the alarm later and lower: delay grows with the window
    cal_w = dataclasses.replace(cal, aggregate=WindowMean(3), threshold=1.0)
    assert cell_metrics(scores, test, cal_w)["info"]["first_alarms"] == [6, 2, 6, 8]
    cal_w = dataclasses.replace(cal_w, threshold=1.5)  # a lone 5.0 in a 3-step window: 5/3 > 1.5, later steps lower
    assert cell_metrics(scores, test, cal_w)["info"]["first_alarms"] == [6, 2, 6, 8]
    cal_w = dataclasses.replace(cal_w, threshold=2.0)  # never reached by a window mean of one spike
    assert cell_metrics(scores, test, cal_w)["detection_rate"] == 0.0


def test_passive_run_stores_rows_resumes_and_repeats_bit_for_bit(tmp_path):
    sweep = tiny(detectors=["gaussian", {"name": "knn", "params": {"k": 3}}],
                 policy=PolicySpec("test_bench_passive:scripted_policy", params={"amplitude": 0.3}))
    SEEDS_SEEN.clear()
    first = run_sweep(sweep.select(["gaussian"]), tmp_path / "a", executor="inline", progress=False)
    assert first.ok == 4 and first.errors == 0
    # the factory is called per collection (training, calibration, each shift) with that collection's seed
    assert len(SEEDS_SEEN) == 4 and len(set(SEEDS_SEEN)) == 4
    whole = run_sweep(sweep, tmp_path / "a", executor="inline", progress=False)
    assert whole.planned == 4 and whole.already_done == 4 and whole.ok == 4  # only knn's rows were computed
    again = run_sweep(sweep, tmp_path / "a", executor="inline", progress=False)
    assert again.planned == 0
    with ResultStore(tmp_path / "a" / DB_NAME) as store:
        rows = store.rows(sweep)
        assert store.count("passive") == 8 and store.count("active") == 0
        assert store.schema_version == SCHEMA_VERSION
    assert len(rows) == 8 and all(r["status"] == "ok" for r in rows)
    for r in rows:
        assert r["cell_seed"] == shift_seed(r["seed"], r["factor"], r["shift_value"])
        assert 0.0 <= r["auroc"] <= 1.0 and 0.0 <= r["matched_auroc"] <= 1.0 and r["n_steps"] == 4 * 40
        assert 0.0 <= r["false_alarm_rate"] <= 1.0
        info = r["info"]
        assert all(10 <= k <= 25 for k in info["shift_steps"]) and len(info["traces"]) == 2
    # same seed, another directory, another grouping of cells: the same rows, bit for bit
    run_sweep(sweep, tmp_path / "b", executor="inline", progress=False, cells_per_unit=1)
    with ResultStore(tmp_path / "b" / DB_NAME) as store:
        other = store.rows(sweep)
    key = lambda r: (r["detector"], r["factor"], r["shift"], r["aggregate"])  # noqa: E731
    assert _stable(sorted(other, key=key)) == _stable(sorted(rows, key=key))



def test_metrics_of_a_detector_blind_to_the_shift(tmp_path):
    sweep = tiny(detectors=["test_bench_passive:StepDetector"])
    assert run_sweep(sweep, tmp_path, executor="inline", progress=False).ok == 4
    with ResultStore(tmp_path / DB_NAME) as store:
        rows = store.rows(sweep)
    for r in rows:
        assert r["matched_auroc"] == 0.5  # the same steps of nominal episodes: no difference at all
        assert r["auroc"] > 0.5  # post-shift steps are later steps: the pre-shift baseline is confounded
        # every nominal episode peaks at its last step, 39 (the 5-step mean: 37); no test step exceeds it
        assert r["threshold"] == (39.0 if r["aggregate"] == "raw" else 37.0)
        assert r["false_alarm_rate"] == 0.0 and r["detection_rate"] == 0.0
        assert r["median_delay"] is None and r["info"]["first_alarms"] == [-1] * 4


def test_failed_fit_is_an_error_row_retried_on_rerun(tmp_path):
    sweep = tiny(policy=PolicySpec("test_bench_passive:no_such_factory"))
    out = run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert out.errors == 4 and out.ok == 0
    with ResultStore(tmp_path / DB_NAME) as store:
        rows = store.rows(sweep)
    assert all(r["status"] == "error" and "no callable 'no_such_factory'" in r["error"] for r in rows)
    retry = run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert retry.planned == 4  # error rows are computed again
    with ResultStore(tmp_path / DB_NAME) as store:
        assert {r["attempts"] for r in store.rows(sweep)} == {2}


def test_report_has_a_passive_table_and_csvs(tmp_path):
    sweep = tiny(shifts={"gravity": {"minor": 1.1, "severe": 2.0}, "mass": {"minor": 1.1, "severe": 1.5}},
                 aggregates=["raw"])
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    report = make_report(tmp_path, n_bootstrap=10)
    assert [(m.factor, m.shift, m.detector) for m in report.passive] == [
        ("gravity", "minor", "gaussian"), ("gravity", "severe", "gaussian"),
        ("mass", "minor", "gaussian"), ("mass", "severe", "gaussian")]
    table = report.table()
    assert "AUROC" in table and "severe (1.5)" in table and "Hopper-v0" in table
    assert {p.name for p in report.files} == {"tiny-passive-passive.png", "tiny-passive-passive-traces.png",
                                              "passive_metrics.csv", "passive_results.csv"}
    m = report.passive[1]
    assert m.n_rows == 1 and 0.0 <= m.auroc <= 1.0 and m.target_false_alarm_rate == 0.05
    assert (tmp_path / "passive_metrics.csv").read_text().count("\n") == 5


def test_version_3_store_migrates_on_first_write_and_keeps_its_rows(tmp_path):
    from bench_fakes import tiny_sweep

    active = tiny_sweep(seeds=1)
    run_sweep(active, tmp_path, executor="inline", progress=False)
    db = tmp_path / DB_NAME
    conn = sqlite3.connect(db)
    with conn:  # what a version 3 galilai wrote: no passive table
        conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
        conn.execute("DROP TABLE passive_results")
    conn.close()
    with ResultStore(db) as store:
        assert store.schema_version == 3 and len(store.rows(active)) == 4  # reading does not migrate
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == "3"
    conn.close()
    out = run_sweep(tiny(), tmp_path, executor="inline", progress=False)  # a passive run into the old store
    assert out.ok == 4
    with ResultStore(db) as store:
        assert store.schema_version == SCHEMA_VERSION == 4
        assert len(store.rows(active)) == 4 and store.count("passive") == 4
        assert run_sweep(active, tmp_path, executor="inline", progress=False).planned == 0


def test_cli_runs_lists_and_reports_passive_sweeps(tmp_path, capsys):
    from galilai_detect.cli import main

    path = tiny(aggregates=["raw"]).save(tmp_path / "p.toml")
    out = tmp_path / "run"
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress"]) == 0
    assert "2 ok, 0 errors" in capsys.readouterr().out
    assert main(["bench", "report", str(out), "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert "matched AUROC" in printed and "passive_metrics.csv" in printed
    assert main(["bench", "list"]) == 0
    assert "hopper-passive-quick" in capsys.readouterr().out
    assert main(["bench", "plan", str(path)]) == 2
    assert main(["bench", "run", str(path), "--out", str(out), "--probes", "3"]) == 2
    assert "passive" in capsys.readouterr().err


def test_sb3_checkpoint_policy(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    env = gym.make("GalilAI/Hopper-v0")
    model = sb3.TD3("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [8]}, device="cpu")
    model.save(tmp_path / "td3.zip")
    env.close()
    sweep = tiny(policy=PolicySpec(f"sb3:{tmp_path / 'td3.zip'}", algorithm="TD3"), aggregates=["raw"])
    assert run_sweep(sweep, tmp_path / "run", executor="inline", progress=False).ok == 2
    missing = tiny(policy=PolicySpec(f"sb3:{tmp_path / 'none.zip'}", algorithm="TD3"), aggregates=["raw"])
    run_sweep(missing, tmp_path / "bad", executor="inline", progress=False)
    with ResultStore(tmp_path / "bad" / DB_NAME) as store:
        assert all("no checkpoint" in r["error"] for r in store.rows(missing))
