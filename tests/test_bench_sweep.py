"""Sweeps: files, identity, validation, the shipped panes."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
from bench_fakes import tiny_sweep

from galilai_detect.bench.sweep import (
    DetectorSpec,
    Sweep,
    canonical_json,
    check_against_env,
    env_factor_specs,
    load_sweep,
    resolve_sweep,
    shipped_sweeps,
)
from galilai_detect.bench.work import EXECUTION_DEFAULTS, cell_seed, globals_seed, train_env_seed
from galilai_detect.registry import make_detector
from galilai_detect.seeding import Stream, derive_seed, float_key
from galilai_envs.robots import ROBOTS

#: cell_seed(0, 0.0, 0.4), train_env_seed(0, 0), globals_seed(0).
PINNED_SEEDS = (1266533925, 2377455350, 2078861726)


def _sweep(**kw):
    base = dict(detectors=[DetectorSpec("galilai", {"search": {"n_plans": 4, "n_iterations": 2}, "k": 2}),
                           DetectorSpec("pnn", label="pnn-default")],
                description="a test sweep", env_kwargs={"terminate_when_unhealthy": False})
    base.update(kw)
    return tiny_sweep(**base)


def test_toml_round_trip(tmp_path):
    sweep = _sweep(seeds=[0, 3, 7])
    path = sweep.save(tmp_path / "s.toml")
    back = load_sweep(path)
    assert back == sweep
    assert back.identity() == sweep.identity()
    assert load_sweep(_sweep(seeds=4).save(tmp_path / "n.toml")).seeds == (0, 1, 2, 3)


def test_yaml_round_trip(tmp_path):
    pytest.importorskip("yaml")
    sweep = _sweep()
    assert load_sweep(sweep.save(tmp_path / "s.yaml")) == sweep


def test_identity_is_canonical_content():
    a = _sweep()
    # same content written differently: ints for floats, another detector-param order, other labels
    b = dataclasses.replace(a, train_values=(0.5, 1.5), unseen_values=(0, 5), name="renamed", description="")
    b = dataclasses.replace(b, detectors=[DetectorSpec("galilai", {"k": 2, "search": {"n_iterations": 2, "n_plans": 4}}),
                                          DetectorSpec("pnn", label="pnn-default")])
    assert a.identity() == b.identity()
    assert dataclasses.replace(a, seeds=3).identity() != a.identity()
    assert dataclasses.replace(a, nominal=0.1, unseen_values=(0.1, 5.0)).identity() != a.identity()
    # rows are shared by sweeps that differ only in detectors or seeds
    assert a.select(["galilai"], n_seeds=5).task_identity() == a.task_identity()
    # stable across processes (no hash randomisation, no dict-order dependence)
    code = ("import sys; sys.path.insert(0, 'tests'); from test_bench_sweep import _sweep; "
            "print(_sweep().identity())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "123", "PATH": ""})
    assert out.stdout.strip() == a.identity()


def test_identity_pinned():
    """A change of the canonical form would orphan every stored result: it must be deliberate."""
    sweep = Sweep(name="pinned", env_id="GalilAI/Hopper-v0", seen_factor="mass", train_values=[0.5, 1.5],
                  seen_test_values=[1.0], unseen_factor="gravity", unseen_values=[-9.81, -2.0], nominal=-9.81,
                  detectors=["galilai"], seeds=1)
    assert canonical_json(sweep.content()) == (
        '{"detectors":[{"name":"galilai","params":{}}],"env":"GalilAI/Hopper-v0","env_kwargs":{},"seeds":[0],'
        '"seen":{"factor":"mass","test":[1.0],"train":[0.5,1.5]},'
        '"unseen":{"factor":"gravity","nominal":-9.81,"values":[-9.81,-2.0]}}')
    assert sweep.identity() == "f374c5f0293a1f32fb914be7774cc4fbf7e52cf3508e933ca7889daaf841102b"


@pytest.mark.parametrize("change,message", [
    (dict(unseen=(0.0, 0.0)), "repeat"),
    (dict(seen=()), "at least one"),
    (dict(train=(1.0,)), "two training"),
    (dict(detectors=[DetectorSpec("galilai"), DetectorSpec("galilai")]), "labels repeat"),
    (dict(seeds=[0, 0]), "seeds repeat"),
    (dict(seeds=-1), "seeds"),
    (dict(unseen=(0.0, float("nan"))), "finite"),
    (dict(env_kwargs={"do": {"mass": 1.0}}), "may not set"),
    (dict(probes=-1), "calibration probes"),
])
def test_invalid_sweeps(change, message):
    with pytest.raises(ValueError, match=message):
        _sweep(**change)


def test_bad_files(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nenv = "GalilAI/Hopper-v0"\nmystery = 1\n')
    with pytest.raises(ValueError, match="unknown keys"):
        load_sweep(path)
    path.write_text('name = "x"\nenv = "GalilAI/Hopper-v0"\ndetectors = ["galilai"]\n[seen]\nfactor = "mass"\n'
                    'train = [1.0, 2.0]\ntest = [1.0]\n')
    with pytest.raises(ValueError, match="missing key 'unseen'"):
        load_sweep(path)
    with pytest.raises(ValueError, match="no shipped sweep"):
        resolve_sweep("no-such-sweep")


def test_check_against_env():
    check_against_env(_sweep())
    with pytest.raises(ValueError, match="not one of"):
        check_against_env(dataclasses.replace(_sweep(), unseen_factor="windd"))
    with pytest.raises(ValueError, match="outside its bounds"):
        check_against_env(dataclasses.replace(_sweep(), train_values=(0.5, 50.0)))
    with pytest.raises(ValueError, match="differs from"):
        check_against_env(dataclasses.replace(_sweep(), nominal=5.0))


def test_shipped_sweeps_load_and_validate():
    # the passive sweeps are checked in test_bench_passive.py
    sweeps = {n: s for n, s in shipped_sweeps().items() if getattr(s, "protocol", "active") == "active"}
    envs = {"hopper", "walker2d", "halfcheetah"}
    panes = [f"{e}-{p}" for e in envs for p in ("gravity_x-mass", "gravity-mass", "mass-friction")]
    panes += ["trifinger-damping-block_mass", "trifinger-block_mass-block_size", "trifinger-perception_frequency-block_mass"]
    trifinger = [p for p in panes if p.startswith("trifinger")]
    mujoco_engine = {p.replace("trifinger-", "trifinger-mujoco-") + suffix for p in trifinger for suffix in ("", "-quick")}
    # a quick pane per robot of galilai_envs.robots: an unseen factor it has vs its mass
    robots = {"ant-gravity-mass-quick", "humanoid-gravity-mass-quick", "humanoidstandup-gravity-mass-quick",
              "swimmer-gravity_x-mass-quick", "reacher-damping-mass-quick", "pusher-object_mass-mass-quick",
              "invertedpendulum-gravity-mass-quick", "inverteddoublependulum-gravity-mass-quick"}
    assert set(sweeps) == set(panes) | {p + "-quick" for p in panes} | mujoco_engine | robots
    assert {sweeps[n].env_id for n in robots} == {r.env_id for r in ROBOTS.values()}  # one per robot
    for name in mujoco_engine:  # the same panes on the other engine, for the results page
        twin = sweeps[name.replace("trifinger-mujoco-", "trifinger-")]
        assert sweeps[name].env_kwargs == {"engine": "mujoco"}
        assert (sweeps[name].train_values, sweeps[name].detectors) == (twin.train_values, twin.detectors)
    checked = 0
    for name, sweep in sweeps.items():
        assert sweep.has_in_distribution_column, name
        assert sweep.probes == 19, f"{name}: alpha = 0.05 needs 19 calibration probes"
        assert resolve_sweep(name) == sweep
        assert not set(sweep.train_values) & set(sweep.seen_test_values), f"{name}: test values must be off training"
        full = not name.endswith("-quick")
        if full:
            assert len(sweep.seeds) == 10
            grid = (len(sweep.seen_test_values), len(sweep.unseen_values))
            assert grid == ((9, 9) if name.startswith("trifinger") else (10, 10 if "-mass-friction" in name else 11))
        try:
            specs = env_factor_specs(sweep.env_id)
        except Exception as e:  # TriFinger is optional (pybullet) and may not be registered yet
            assert name.startswith("trifinger"), f"{name}: {e}"
            continue
        check_against_env(sweep, specs)
        checked += 1
    assert checked >= 18 + len(robots)


def test_toml_is_plain_and_refuses_null(tmp_path):
    sweep = _sweep(seeds=[2, 5])
    text = sweep.to_toml()
    assert "seeds = [\n    2,\n    5,\n]" in text and "[env_kwargs]" in text
    assert "[env_kwargs]" not in _sweep(env_kwargs={}).to_toml()  # the default is left out
    with pytest.raises(ValueError, match="TOML has no null"):
        _sweep(detectors=[DetectorSpec("galilai", {"epsilon": None})]).to_toml()


def test_quick_galilai_params_are_plain_data_with_execution_defaults():
    spec = shipped_sweeps()["hopper-gravity_x-mass-quick"].detector("galilai")
    assert spec.params["search"] == {"n_plans": 8, "n_iterations": 3}
    detector = make_detector("pnn", spec.params, execution=EXECUTION_DEFAULTS)
    assert detector.n_threads == 1 and detector.progress is False  # execution defaults filled in
    assert make_detector("pnn", {"n_threads": 2}, execution=EXECUTION_DEFAULTS).n_threads == 2  # never overridden


def test_seeds_follow_the_seeding_scheme():
    assert cell_seed(0, 0.0, 0.4) == cell_seed(0, -0.0, 0.4) == derive_seed(0, Stream.CELL, *float_key(0.0),
                                                                          *float_key(0.4))
    assert len({cell_seed(s, u, v) for s in range(3) for u in (0.0, 5.0) for v in (0.4, 1.4)}) == 12
    assert 0 <= cell_seed(9, -19.6, 2.0) < 2**32
    assert train_env_seed(3, 1) == derive_seed(3, Stream.TRAIN_ENV, 1)
    assert globals_seed(3) == derive_seed(3, Stream.GLOBALS)
    # pinned: a change would silently make every stored row irreproducible
    assert (cell_seed(0, 0.0, 0.4), train_env_seed(0, 0), globals_seed(0)) == PINNED_SEEDS


def test_a_label_chooses_one_detector_and_a_name_every_detector_of_it():
    sweep = shipped_sweeps()["hopper-gravity_x-mass-quick"]
    assert [d.key for d in sweep.select(["galilai"]).detectors] == ["galilai"]  # the label, not the name
    assert [d.key for d in sweep.select(["galilai-paper"]).detectors] == ["galilai-paper"]
    two = dataclasses.replace(sweep, detectors=(DetectorSpec("galilai", label="a"), DetectorSpec("galilai", label="b")))
    assert [d.key for d in two.select(["galilai"]).detectors] == ["a", "b"]  # no such label: every "galilai"
    with pytest.raises(ValueError, match="no detector"):
        sweep.select(["nope"])
