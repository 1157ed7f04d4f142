"""``galilai bench`` end to end, and the pictures."""

from __future__ import annotations

import csv
import importlib.util
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bench_fakes import FAKE, tiny_sweep

from galilai_detect.bench import DetectorSpec
from galilai_detect.bench.plots import DPI, WIDTHS, plot_detection_vs_shift, plot_heatmaps
from galilai_detect.cli import main


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_run_and_report(tmp_path, capsys):
    sweep = tiny_sweep(name="cli", seeds=3, unseen=(0.0, 2.0, 5.0),
                       detectors=[DetectorSpec(FAKE, label="fake"),
                                  DetectorSpec(FAKE, {"flag_factor": "mass", "nominal": 1.0}, label="fake-mass")])
    path = sweep.save(tmp_path / "cli.toml")
    out = tmp_path / "out"
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "local", "--workers", "1",
                 "--no-progress"]) == 0
    assert "cli: 36 ok, 0 errors" in capsys.readouterr().out
    assert (out / "results.db").exists()
    # a rerun finds everything done; one detector and fewer seeds are a selection of it
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress"]) == 0
    assert "0 ok, 0 errors of 0 rows" in capsys.readouterr().out

    assert main(["bench", "report", str(out), "--bootstrap", "100"]) == 0
    text = capsys.readouterr().out
    assert "AUROC" in text and "fake-mass" in text and "100 resamples" in text
    with (out / "metrics.csv").open() as f:
        metrics = {r["detector"]: r for r in csv.DictReader(f)}
    assert float(metrics["fake"]["fpr"]) == 0.0 and float(metrics["fake"]["detection_rate"]) == 1.0
    # the mass detector flags every test env (no test mass is 1.0): all false positives
    assert float(metrics["fake-mass"]["fpr"]) == 1.0
    with (out / "results.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 36
    # page-wide figures at the default dpi
    assert png_size(out / "cli-heatmaps.png")[0] == png_size(out / "cli-detection-vs-shift.png")[0] \
        == round(WIDTHS["page"] * DPI)


def test_a_rerun_with_more_seeds_reports_one_current_pane(tmp_path, capsys):
    sweep = tiny_sweep(name="rerun", seeds=1, seen=(0.4,), detectors=[DetectorSpec(FAKE, label="fake")])
    path, out = sweep.save(tmp_path / "rerun.toml"), tmp_path / "run"

    def run(*extra):
        assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress",
                     *extra]) == 0
        assert main(["bench", "report", str(out), "--bootstrap", "10"]) == 0
        return capsys.readouterr().out

    run()
    two = sweep.select(n_seeds=2)
    (out / f"rerun-{sweep.identity()[:8]}-heatmaps.png").write_bytes(b"an earlier naming's plot")
    (out / "notes.png").write_bytes(b"not the report's")
    text = run("--seeds", "2")
    # the latest run has the plain name and the plots; the earlier one is named as older, unplotted
    older = f"rerun-older-{sweep.identity()[:8]}"
    assert f"[{older}: an older run of rerun in this directory, 1 seeds, differing from the latest " \
           f"({two.identity()[:8]}, 2 seeds) in seeds;" in text
    assert sorted(p.name for p in out.glob("*.png")) == ["notes.png", "rerun-detection-vs-shift.png",
                                                         "rerun-heatmaps.png"]
    assert f"removed {out / ('rerun-' + sweep.identity()[:8] + '-heatmaps.png')}" in text
    with (out / "metrics.csv").open() as f:
        lines = {r["sweep"]: int(r["rows"]) for r in csv.DictReader(f)}
    assert lines == {"rerun": 4, older: 2}
    # running the 1-seed sweep again makes it the current one
    text = run()
    assert f"[rerun-older-{two.identity()[:8]}: an older run of rerun in this directory, 2 seeds" in text
    with (out / "metrics.csv").open() as f:
        assert {r["sweep"]: int(r["rows"]) for r in csv.DictReader(f)} == {"rerun": 2,
                                                                           f"rerun-older-{two.identity()[:8]}": 4}


def test_run_errors_and_usage(tmp_path, capsys):
    sweep = tiny_sweep(name="bad", seeds=1, detectors=[DetectorSpec(FAKE, {"fail_at": 0.4})])
    path = sweep.save(tmp_path / "bad.toml")
    assert main(["bench", "run", str(path), "--out", str(tmp_path), "--executor", "inline", "--no-progress"]) == 1
    assert "2 cells are recorded as errors" in capsys.readouterr().err
    assert main(["bench", "run", "no-such-sweep", "--out", str(tmp_path)]) == 2
    assert main(["bench", "run", str(path), "--out", str(tmp_path / "lease"), "--lease-seconds", "0"]) == 2
    assert not (tmp_path / "lease").exists()
    assert main(["bench", "run", str(path), "--out", str(tmp_path), "--detector", "pnn"]) == 2
    assert main(["bench", "report", str(tmp_path / "empty")]) == 2


def test_list_and_envs(capsys):
    assert main(["bench", "list"]) == 0
    out = capsys.readouterr().out
    assert "hopper-gravity_x-mass " in out and "hopper-gravity_x-mass-quick" in out and "trifinger-" in out
    assert out.splitlines()[0].split()[:2] == ["sweep", "env"]  # a header
    assert main(["envs"]) == 0
    assert "GalilAI/Hopper-v0" in capsys.readouterr().out


def test_list_verbose_names_every_detector_of_every_sweep(capsys):
    from galilai_detect.bench.sweep import shipped_sweeps

    assert main(["bench", "list", "-v"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name, sweep in shipped_sweeps().items():
        at = next(i for i, line in enumerate(lines) if line.split()[0] == name)
        named = next(line for line in lines[at + 1:] if line.split()[0] in ("detectors:", "policy:"))
        assert [d.summary() for d in sweep.detectors] == named.split(": ", 1)[1].split("; "), name
    assert "detectors: pedm; pedm-error: pedm, score='error'; gaussian; knn; linear" in "\n".join(lines)
    assert "galilai-paper: galilai, search={n_plans=8, n_iterations=3}, verdict='paper'" in "\n".join(lines)


@pytest.mark.parametrize("command", [[], ["envs"], ["bench"], ["bench", "list"], ["bench", "run"], ["bench", "plan"],
                                     ["bench", "report"]])
def test_help_is_plain_text(command, capsys):
    with pytest.raises(SystemExit) as done:
        main([*command, "--help"])
    out = capsys.readouterr().out
    assert done.value.code == 0 and out.startswith("usage: galilai")
    assert not any(markup in out for markup in ("``", ":class:", ":func:", ":mod:")), out


@pytest.mark.skipif(not all(importlib.util.find_spec(m) for m in ("pybullet", "gymnasium_robotics")),
                    reason="the manipulation extra is not installed")
def test_envs_prints_only_the_tables():
    # pybullet prints its build time and gymnasium-robotics a notice about AdroitHand when imported
    code = "import galilai_envs.trifinger\nfrom galilai_detect.cli import main\nmain(['envs'])"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(Path(__file__).parents[1]),
                                                                    os.environ.get("PYTHONPATH")])))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout.startswith("## GalilAI/Hopper-v0") and "## GalilAI/FetchPush-v0" in done.stdout
    assert "build time" not in done.stdout and "Adroit" not in done.stdout


@pytest.mark.parametrize("n_detectors", [1, 3])
def test_plots_have_the_expected_size(tmp_path, n_detectors):
    unseen, seen = [0.0, 2.0, 5.0, 9.0], [0.2, 1.0, 2.0]
    rng = np.random.default_rng(0)
    counts = {f"det{i}": (rng.integers(0, 5, (3, 4)), np.full((3, 4), 4)) for i in range(n_detectors)}
    counts["det0"][1][0, 0] = 0  # a cell without results
    heat = plot_heatmaps(counts, unseen, seen, 0.0, 4, tmp_path / "h.png", unseen_factor="gravity_x",
                         seen_factor="mass", title="t", width="column", dpi=100)
    curve = plot_detection_vs_shift(counts, unseen, 0.0, tmp_path / "c.png", unseen_factor="gravity_x", dpi=100)
    assert png_size(heat)[0] == 350 and png_size(curve)[0] == 700
    assert heat.stat().st_size > 5000 and curve.stat().st_size > 5000


def test_run_finds_a_detector_module_in_the_working_directory(tmp_path):
    """`galilai bench run` (the console script) resolves "module:Class" from the current directory,
    in the driver and in local workers, as `python -m` would."""
    import subprocess
    import sys

    (tmp_path / "my_detectors.py").write_text(
        "from galilai_detect import Detection\n\n"
        "class Always:\n"
        "    def fit(self, train_envs, seed=None):\n        return self\n"
        "    def detect(self, test_env, seed=None):\n        return Detection(True, 1.0, {})\n")
    tiny_sweep(name="cwd", seeds=1, detectors=[DetectorSpec("my_detectors:Always")]).save(tmp_path / "cwd.toml")
    script = Path(sys.executable).parent / "galilai"
    done = subprocess.run([str(script), "bench", "run", "cwd.toml", "--out", "out", "--workers", "1", "--no-progress"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "cwd: 4 ok, 0 errors" in done.stdout
