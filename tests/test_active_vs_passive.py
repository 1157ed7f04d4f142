"""The active-vs-passive comparison script: its core functions on a tiny case."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import galilai_envs  # noqa: F401
from galilai_detect.backends import MujocoBackend

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "active_vs_passive.py"


def load_script():
    sys.path.insert(0, str(SCRIPT.parent))  # the benchmarks' shared helpers (_timing)
    spec = importlib.util.spec_from_file_location("active_vs_passive", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


avp = load_script()

TINY = avp.Config(n_plans=4, n_iterations=2, n_test_envs=3, n_null_envs=4, train=3, calibration=19, drift=2, test=3,
                  null=4, steps=60, shift_step=(20, 40), overhead_steps=20, n_probes=19, guarantee="marginal", delta=None,
                  detector_params={"ensemble_size": 2, "hidden_sizes": (16, 16), "epochs": 2})


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread, as the script itself runs: bit-for-bit equality across calls is promised
    for a fixed thread count, and multithreaded MKL products may differ in the last bit between
    the first call of a process and later ones (seen once on CI)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def active():
    return avp.active_side("hopper", TINY, seed=0)


@pytest.fixture(scope="module")
def passive():
    return avp.passive_side("hopper", TINY, seed=0)


def test_config_refuses_bad_sizes():
    with pytest.raises(ValueError, match="shift_step"):
        avp.Config(steps=100, shift_step=(50, 100))
    with pytest.raises(ValueError, match="train must be a positive int"):
        avp.Config(train=0)
    with pytest.raises(ValueError, match="alpha"):
        avp.Config(alpha=1.0)
    with pytest.raises(ValueError, match="needs >= 45 episodes"):
        avp.Config(calibration=39)  # the passive threshold's conditional guarantee (delta=0.1) at 5%
    assert avp.Config(calibration=39, delta=None).calibration == 39


def test_both_kinds_take_the_shipped_passive_shifts():
    values = avp.shifts("hopper")
    assert values[("mass", "minor")] == pytest.approx(1.1) and values[("friction", "severe")] == pytest.approx(0.5)
    assert values[("gravity", "severe")] == pytest.approx(1.5 * -9.81)


def test_rollouts_are_counted_as_plans_frames_and_copies_and_the_backend_restored():
    original = MujocoBackend.rollout
    env = gym.make("GalilAI/Hopper-v0")
    with avp.counting_rollouts() as count, MujocoBackend([MujocoBackend.copy_env(env)] * 2) as backend:
        backend.rollout(np.zeros((3, 7, env.action_space.shape[0])))
    assert (count.frames, count.rollouts) == (3 * 7 * 2, 1)
    assert MujocoBackend.rollout is original


def test_passive_episodes_draw_the_seen_factor_and_shift_mid_episode():
    env = avp.passive_env("hopper", 30, {"mass": 1.5}, (10, 10))
    dampings = []
    for seed in (0, 1):
        env.reset(seed=seed)
        dampings.append(env.unwrapped.causal_factors["damping"])
        masses = []
        for _ in range(15):
            masses.append(env.unwrapped.causal_factors["mass"])
            env.step(env.action_space.sample())
        assert masses[:10] == [1.0] * 10 and masses[11:] == [1.5] * 4
        assert env.unwrapped.causal_factors["damping"] == dampings[-1]  # the shift leaves the seen factor alone
    assert dampings[0] != dampings[1] and all(0.8 <= d <= 1.2 for d in dampings)
    env.close()


def test_active_side_counts_its_cost_and_flags_a_severe_shift(active):
    fit = active["fit"]
    assert fit["sim_steps"] == fit["env_steps"] * 4 == fit["env_steps"] * active["frame_skip"]
    # the search (plans x iterations in 9 grid envs) and the probes' detections are all counted
    search = TINY.n_plans * TINY.n_iterations * 9 * active["frames_per_plan"]
    per_detection = active["plans_per_detection"] * active["frames_per_plan"]
    assert fit["env_steps"] >= search + fit["probes"] * per_detection
    severe = active["cells"][("gravity", "severe")]
    assert severe["env_steps"] == per_detection and severe["n"] == TINY.n_test_envs
    assert severe["rate"] > active["null"]["rate"] and active["null"]["n"] == TINY.n_null_envs


def test_passive_side_measures_alarms_after_the_shift(passive):
    assert set(passive["null"]) == {"raw", "window 10", "CUSUM"}
    for cell in passive["cells"].values():
        for m in cell.values():
            shifts_at, alarms = np.array(m["info"]["shift_steps"]), np.array(m["info"]["first_alarms"])
            assert ((shifts_at >= TINY.shift_step[0]) & (shifts_at <= TINY.shift_step[1])).all()
            detected = (alarms >= shifts_at) & (alarms >= 0)
            assert m["info"]["delays"] == (alarms - shifts_at)[detected].tolist()
            assert len(m["around"]) == TINY.test and len(m["around"][0]) == 80
    assert passive["overhead"]["ratio"] > 0  # measured (its size is a benchmark's business, not a test's: load skews it)


def test_same_seed_same_passive_result(passive):
    again = avp.passive_side("hopper", TINY, seed=0)
    for key, cell in passive["cells"].items():
        for agg, m in cell.items():
            other = again["cells"][key][agg]
            assert m["info"] == other["info"] and m["auroc"] == other["auroc"]
    assert again["thresholds"] == passive["thresholds"]


def test_rows_files_table_and_plots(active, passive, tmp_path):
    rows = avp.rows("hopper", active, passive)
    assert len(rows) == 6 * (1 + 3)
    galilai = [r for r in rows if r["method"] == "GalilAI"]
    assert all(r["fit_sim_steps"] == active["fit"]["sim_steps"] and r["false_alarm_per"] == "test env"
               for r in galilai)
    assert {r["false_alarm_per"] for r in rows if r["method"] != "GalilAI"} == {"episode"}
    details = {"hopper": {"active": avp.jsonable_result(active), "passive": avp.jsonable_result(passive)}}
    avp.write(tmp_path, rows, {"seed": 0, "details": details})
    assert json.loads((tmp_path / "rows.json").read_text())["rows"][0]["method"] == "GalilAI"
    with (tmp_path / "rows.csv").open() as f:
        assert len(list(csv.DictReader(f))) == len(rows)
    text = avp.table(rows)
    assert text.count("\n") == len(rows) + 1 and "| hopper | mass | minor | GalilAI |" in text
    summary = avp.summary_table(rows).splitlines()
    assert len(summary) == 2 + 6 and summary[2].startswith("| hopper | mass minor (1.1) |")
    cost = avp.cost_table({"hopper": {"active": active, "passive": passive}})
    assert f"{active['fit']['sim_steps']:,}" in cost
    files = avp.plot(tmp_path, {"hopper": {"active": active, "passive": passive, "alpha": 0.05}}, "CUSUM")
    assert [f.name for f in files] == ["delays.png", "traces.png", "active-p-values.png"]
    assert all(f.stat().st_size > 1000 for f in files)
    saved_rows, saved = avp.load_results(tmp_path / "rows.json")  # what --replot draws from
    assert avp.summary_table(saved_rows) == avp.summary_table(rows)
    assert avp.cost_table(saved) == cost
