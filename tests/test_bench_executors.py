"""The same sweep gives bit-identical rows on every executor, with the real GalilAI detector."""

from __future__ import annotations

import pytest
from bench_fakes import keyed, ok_rows, tiny_sweep

from galilai_detect.bench import DetectorSpec, run_sweep

#: A small real run: 3 training Hoppers, a 4-plan x 2-iteration search, 2 x 2 cells, 2 seeds, and
#: the calibrated verdict at alpha = 0.25 on the sweep's 3 probes (the fewest that alpha allows).
SEARCH = {"search": {"n_plans": 4, "n_iterations": 2}, "alpha": 0.25, "guarantee": "marginal"}


def _galilai_sweep():
    return tiny_sweep(name="galilai-smoke", detectors=[DetectorSpec("galilai", SEARCH)], train=(0.4, 1.2, 2.0),
                      unseen=(0.0, 10.0), seen=(0.5, 1.5), probes=3)


def _keyed(out, sweep):
    rows = ok_rows(out, sweep, 8)
    assert all(r["calibration_time"] > 0 and r["info"]["p_value"] is not None for r in rows)  # calibrated
    return keyed(rows)


@pytest.fixture(scope="module")
def inline_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("inline")
    sweep = _galilai_sweep()
    run_sweep(sweep, out, executor="inline", progress=False)
    return _keyed(out, sweep)


def test_galilai_smoke_run(inline_rows):
    # a real detector, really run: horizontal gravity of 10 m/s^2 is far outside the training set
    assert all(ootd for (_, _, unseen, _), (_, ootd, _) in inline_rows.items() if unseen == 10.0)
    assert len({score for _, _, score in inline_rows.values()}) == 8


def test_local_pool_matches_inline(inline_rows, tmp_path):
    sweep = _galilai_sweep()
    run_sweep(sweep, tmp_path, executor="local", workers=2, cells_per_unit=2, progress=False)  # inline: 2 units
    assert _keyed(tmp_path, sweep) == inline_rows  # == on floats: bit-identical scores


def test_ray_matches_inline(inline_rows, tmp_path):
    ray = pytest.importorskip("ray")
    sweep = _galilai_sweep()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_sweep(sweep, tmp_path, executor="ray", progress=False)
    finally:
        ray.shutdown()
    assert _keyed(tmp_path, sweep) == inline_rows


def test_local_workers_may_start_processes(tmp_path):
    """A detector may use a process pool of its own (the pybullet backend does with n_threads > 1):
    local workers are not daemonic, so it runs, and its rows equal the inline executor's."""
    pytest.importorskip("pybullet")
    from galilai_detect.bench import Sweep

    # the paper's verdict: 3 training envs and no probes leave the calibrated one without a threshold
    spec = DetectorSpec("galilai", {"search": {"n_plans": 2, "n_iterations": 1}, "n_threads": 2, "verdict": "paper"})
    sweep = Sweep(name="trifinger-pool", env_id="GalilAI/TriFingerPush-v0", seen_factor="block_mass",
                  train_values=(0.2, 0.5, 0.8), seen_test_values=(0.4,), unseen_factor="perception_frequency",
                  unseen_values=(1.0, 0.3), nominal=1.0, detectors=[spec], seeds=1)
    run_sweep(sweep, tmp_path / "local", executor="local", workers=1, progress=False)
    run_sweep(sweep, tmp_path / "inline", executor="inline", progress=False)
    assert keyed(ok_rows(tmp_path / "local", sweep, 2)) == keyed(ok_rows(tmp_path / "inline", sweep, 2))
