"""The examples run end to end (with tiny budgets)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str, cwd: Path) -> str:
    result = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def test_train_transfer_policy(tmp_path):
    out = run("train_transfer_policy.py", "--timesteps", "256", "--n-envs", "1", "--out", "policy", cwd=tmp_path)
    assert (tmp_path / "policy" / "policy.zip").is_file() and "saved PPO" in out


def test_guarded_deployment_with_the_reference_policy(tmp_path):
    out = run("guarded_deployment.py", "--plans", "6", "--iterations", "2", "--harm-probes", "19",
              "--harm-episodes", "1", "--steps", "30", "--plot", "deploy.png", cwd=tmp_path)
    assert "actuator 0.3 (broken)" in out and "caught by the OOTD verdict" in out
    assert (tmp_path / "deploy.png").stat().st_size > 1000


def test_custom_detector_is_benchmarked_against_the_pnn(tmp_path):
    out = run("custom_detector.py", "--out", "run", "--seeds", "1", cwd=tmp_path)
    assert "random-probe-nn" in out and "pnn" in out
    assert (tmp_path / "run" / "metrics.csv").is_file()
    assert (tmp_path / "run" / "hopper-gravity_x-mass-quick-custom-heatmaps.png").stat().st_size > 5000



def _example(script: str, monkeypatch):
    """The example's module, loaded without running it."""
    spec = importlib.util.spec_from_file_location(f"example_{script[:-3]}", ROOT / "examples" / script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up there
    spec.loader.exec_module(module)  # not as __main__: nothing runs
    return module


def test_the_deployment_plot_draws_the_calibrated_threshold(monkeypatch):
    from galilai_detect.conformal import Calibration

    calibration = Calibration("local_views", 0.05, tuple(float(v) for v in range(158)), "distribution", delta=0.1)
    rows = [{"env": e, "ootd": o, "score": s, "harmful": o, "unguarded": 900.0 - 500 * o, "expected": 800.0}
            for e, o, s in (("in", False, 3.0), ("wind", True, 400.0), ("broken", True, float("inf")))]
    example = _example("guarded_deployment.py", monkeypatch)
    fig = example.deployment_figure(rows, 500.0, calibration)
    _, ax_score = fig.axes[:2]
    (line,) = [ln for ln in ax_score.get_lines() if ln.get_label().startswith("calibrated threshold")]
    assert set(line.get_xdata()) == {calibration.threshold}
    assert "p-value floor 1/159" in line.get_label()
    legend = [t.get_text() for t in ax_score.get_legend().get_texts()]
    assert line.get_label() in legend and "local_views" in ax_score.get_xlabel()
    no_line = example.deployment_figure(rows, 500.0, None)
    assert not no_line.axes[1].get_lines()  # an uncalibrated detector has no threshold to draw


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "examples").glob("*.py")))
def test_every_examples_options_have_a_description_and_a_default(script, monkeypatch):
    spec = importlib.util.spec_from_file_location(f"example_{script[:-3]}", ROOT / "examples" / script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up there
    spec.loader.exec_module(module)  # not as __main__: nothing runs
    parser = module.build_parser()
    options = [a for a in parser._actions if a.dest != "help"]
    assert options and all(a.help for a in options), [a.dest for a in options if not a.help]
    out = parser.format_help()
    assert out.count("(default:") == len(options), out
