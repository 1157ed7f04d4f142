"""Fault injection on saved detectors: every corrupt, inconsistent or mismatched save is refused.

Each test copies a save made once per module, breaks it one way (tampered, truncated or missing
files; arrays of another count; NaN; labels out of range; bad thresholds; another model file;
other training envs) and expects one clear ``ValueError`` instead of an answer or a stray
KeyError. A "hand edit" rewrites a file *and* recomputes its hashes in the manifest, so only the
semantic checks of the detector can catch it.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import galilai_detect
import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector, PNNDetector
from galilai_detect.active import max_threads
from galilai_detect.backends import MujocoBackend
from galilai_detect.persistence import CorruptDetectorError, load_detector

TINY = CEMConfig(n_plans=4, n_iterations=1)
MASSES = (0.5, 1.0, 1.5)
CORRUPT = "corrupt or incompatible detector at"


def hopper(**do: float) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", do=do)


def train_envs(masses: tuple[float, ...] = MASSES) -> list[gym.Env]:
    return [hopper(mass=m) for m in masses]


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def galilai_save(tmp_path_factory) -> Path:
    """GalilAI on the MuJoCo backend (copies stored), calibrated by leave-one-out (alpha 0.5)."""
    det = GalilAIDetector(search=TINY, progress=False, alpha=0.5, guarantee="marginal").fit(train_envs(), seed=0)
    assert det.calibration is not None and det.calibration.source == "leave-one-out"
    return det.save(tmp_path_factory.mktemp("saves") / "galilai")


@pytest.fixture(scope="module")
def step_loop_save(tmp_path_factory) -> Path:
    """GalilAI on the step loop: its copies are not stored, the training envs come back at load."""
    det = GalilAIDetector(search=TINY, backend="step_loop", progress=False, verdict="paper").fit(train_envs(), seed=0)
    return det.save(tmp_path_factory.mktemp("saves") / "step_loop")


@pytest.fixture(scope="module")
def pnn_save(tmp_path_factory) -> Path:
    det = PNNDetector(search=TINY, ensemble_size=2, hidden_sizes=(8,), epochs=1, calibration_seeds=1,
                      calibration_envs=1, progress=False, verdict="paper").fit(train_envs(), seed=0)
    return det.save(tmp_path_factory.mktemp("saves") / "pnn")


@pytest.fixture
def copy_of(tmp_path) -> Callable[[Path], Path]:
    """A fresh copy of a saved detector's directory, for this test to break."""
    copies = iter(range(100))
    return lambda saved: Path(shutil.copytree(saved, tmp_path / f"{saved.name}-{next(copies)}"))


# -- hand edits ------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_json(d: Path) -> dict[str, Any]:
    return json.loads((d / "detector.json").read_text())


def meta_digest(meta: dict[str, Any]) -> str:
    """The manifest's hash of ``detector.json``: its object less this entry, as canonical JSON."""
    body = json.loads(json.dumps(meta))
    body["manifest"].pop("detector.json", None)
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_json(d: Path, meta: dict[str, Any], recompute: bool = True) -> None:
    """Write ``detector.json``; with ``recompute``, its own hash in the manifest too (a careful forger)."""
    if recompute and isinstance(meta.get("manifest"), dict):
        meta["manifest"]["detector.json"] = meta_digest(meta)
    (d / "detector.json").write_text(json.dumps(meta))


def rehash(d: Path, name: str) -> None:
    """Recompute the manifest's hash of file ``name`` (as a careful forger would)."""
    meta = read_json(d)
    meta["manifest"]["files"][name] = sha256(d / name)
    write_json(d, meta)


def edit_arrays(d: Path, recompute: bool = True, **changes: Callable[[np.ndarray], np.ndarray]) -> None:
    """Rewrite arrays.npz with ``changes`` applied; with ``recompute``, fix the manifest to match."""
    with np.load(d / "arrays.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update({k: fn(arrays[k]) for k, fn in changes.items()})
    np.savez(d / "arrays.npz", **arrays)
    if recompute:
        meta = read_json(d)
        meta["manifest"]["arrays"] = {k: {"shape": list(a.shape), "dtype": a.dtype.str,
                                          "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}
                                      for k, a in arrays.items()}
        write_json(d, meta)
        rehash(d, "arrays.npz")


def edit_json(d: Path, fn: Callable[[dict[str, Any]], None], recompute: bool = True) -> None:
    meta = read_json(d)
    fn(meta)
    write_json(d, meta, recompute)


def refused(d: Path, match: str = "", envs: list[gym.Env] | None = None) -> CorruptDetectorError:
    with pytest.raises(ValueError, match=CORRUPT) as info:
        load_detector(d, envs)
    assert isinstance(info.value, CorruptDetectorError) and str(d) in str(info.value)
    assert match.lower() in str(info.value).lower(), str(info.value)
    return info.value


def first_model_tensor(d: Path) -> str:
    with np.load(d / "arrays.npz") as z:
        return next(k for k in z.files if k.startswith("model.weights"))


# -- the manifest ----------------------------------------------------------------------------------
def test_a_save_lists_every_file_and_array_with_its_hash(galilai_save, pnn_save):
    meta = read_json(galilai_save)
    assert meta["version"] == 4
    assert meta["manifest"]["detector.json"] == meta_digest(meta)
    files = meta["manifest"]["files"]
    assert set(files) == {"arrays.npz"} | {f"train_{i}.{ext}" for i in range(3) for ext in ("mjb", "npz")}
    assert all(sha256(galilai_save / name) == digest for name, digest in files.items())
    with np.load(galilai_save / "arrays.npz") as z:
        for k in z.files:
            entry = meta["manifest"]["arrays"][k]
            assert (tuple(entry["shape"]), entry["dtype"]) == (z[k].shape, z[k].dtype.str)
            assert entry["sha256"] == hashlib.sha256(np.ascontiguousarray(z[k]).tobytes()).hexdigest()
    assert set(read_json(pnn_save)["manifest"]["files"]) == {"arrays.npz"}
    assert isinstance(load_detector(galilai_save), GalilAIDetector)
    assert isinstance(load_detector(pnn_save), PNNDetector)


@pytest.mark.parametrize("version", [2, 3])
def test_an_earlier_format_version_is_refused_with_the_way_out(version, galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, lambda m: m.update(version=version))
    with pytest.raises(ValueError, match=f"version {version}; fit and save it again"):
        load_detector(d)


# -- files changed behind the manifest's back ------------------------------------------------------
@pytest.mark.parametrize("which", ["galilai", "pnn"])
def test_a_tampered_array_is_refused(which, galilai_save, pnn_save, copy_of):
    d = copy_of(galilai_save if which == "galilai" else pnn_save)
    name = "trajectories" if which == "galilai" else first_model_tensor(d)
    edit_arrays(d, recompute=False, **{name: lambda a: a + 1e-3})
    refused(d, "arrays.npz")


@pytest.mark.parametrize("name", ["arrays.npz", "train_0.mjb", "train_1.npz", "detector.json"])
def test_a_truncated_file_is_refused(name, galilai_save, copy_of):
    d = copy_of(galilai_save)
    data = (d / name).read_bytes()
    (d / name).write_bytes(data[: len(data) // 2])
    refused(d, "" if name == "detector.json" else name)


def test_a_truncated_pnn_is_refused(pnn_save, copy_of):
    d = copy_of(pnn_save)
    data = (d / "arrays.npz").read_bytes()
    (d / "arrays.npz").write_bytes(data[:100])
    refused(d, "arrays.npz")


@pytest.mark.parametrize("name", ["arrays.npz", "train_2.mjb", "train_2.npz"])
def test_a_missing_file_is_refused(name, galilai_save, pnn_save, copy_of):
    for saved in (galilai_save, pnn_save) if name == "arrays.npz" else (galilai_save,):
        d = copy_of(saved)
        (d / name).unlink()
        refused(d, f"missing {name}")
        shutil.rmtree(d)


# -- consistent hashes, inconsistent content (hand edits) -----------------------------------------
def test_trajectories_for_more_envs_than_were_fitted_are_refused(galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_arrays(d, trajectories=lambda a: np.concatenate([a, a[:2]]))
    refused(d, "trajectories")


def test_a_training_env_count_that_disagrees_with_the_arrays_is_refused(galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, lambda m: m.update(n_copies=2))
    refused(d, "train_2.mjb")  # files of a third copy the count leaves out

    def forget_third(m: dict[str, Any]) -> None:
        m.update(n_copies=2)
        for ext in ("mjb", "npz"):
            del m["manifest"]["files"][f"train_2.{ext}"]

    d = copy_of(galilai_save)
    edit_json(d, forget_third)
    refused(d, "trajectories of 3")


def test_pnn_plans_of_another_count_or_width_are_refused(pnn_save, copy_of):
    d = copy_of(pnn_save)
    edit_arrays(d, plans=lambda a: a[:-1])
    refused(d, "plans")
    d2 = copy_of(pnn_save)
    edit_arrays(d2, plans=lambda a: a[..., :-1])
    refused(d2, "plans")


@pytest.mark.parametrize("name", ["trajectories", "view_trajectories", "plan"])
def test_nan_galilai_arrays_are_refused(name, galilai_save, copy_of):
    d = copy_of(galilai_save)

    def poison(a: np.ndarray) -> np.ndarray:
        a = a.copy()
        a.flat[a.size // 2] = np.nan
        return a

    edit_arrays(d, **{name: poison})
    refused(d, f"{name} is not finite")


def test_nan_pnn_arrays_are_refused(pnn_save, copy_of):
    d = copy_of(pnn_save)
    name = first_model_tensor(d)
    edit_arrays(d, **{name: lambda a: np.full_like(a, np.nan)})
    refused(d, "not finite")


@pytest.mark.parametrize("labels", [[0, 2, 1], [0, 1], [0, -1, 1], [0, "1", 1]])
def test_labels_out_of_range_or_of_another_count_are_refused(labels, galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, lambda m: m["meta"].update(labels=labels))
    refused(d, "labels")


@pytest.mark.parametrize("threshold", [float("nan"), None, float("inf")])
def test_a_pnn_threshold_that_is_not_finite_is_refused(threshold, pnn_save, copy_of):
    d = copy_of(pnn_save)
    edit_json(d, lambda m: m["params"].update(threshold=threshold))
    refused(d, "threshold")


def test_a_pnn_threshold_that_is_not_its_calibration_mean_is_refused(pnn_save, copy_of):
    d = copy_of(pnn_save)
    edit_json(d, lambda m: m["params"].update(threshold=m["params"]["threshold"] + 1.0))
    refused(d, "threshold")


def test_nan_or_missing_pnn_calibration_scores_are_refused(pnn_save, copy_of):
    d = copy_of(pnn_save)
    edit_json(d, lambda m: m["meta"].update(calibration_scores=[float("nan")]))
    refused(d, "calibration_scores")
    d2 = copy_of(pnn_save)
    edit_json(d2, lambda m: m["meta"].update(calibration_scores=[]))
    refused(d2, "calibration_scores")


@pytest.mark.parametrize("statistics", [["nan", 1.0, 2.0], [1.0, 2.0]], ids=["nan", "one-missing"])
def test_galilai_calibration_statistics_that_are_nan_or_too_few_are_refused(statistics, galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, lambda m: m["meta"]["calibration"].update(probe_statistics=statistics))
    refused(d, "calibration")


@pytest.mark.parametrize("edit", [
    lambda m: m["meta"].pop("hold"),
    lambda m: m["meta"].update(hold="ten"),
    lambda m: m["meta"].update(search=None),
    lambda m: m.update(meta=[]),
    lambda m: m["params"].update(bogus=1),
    lambda m: m["params"].update(k=0),
    lambda m: m.update(backend="warp"),
    lambda m: m["manifest"].pop("arrays"),
], ids=["no-hold", "hold-str", "search-null", "meta-list", "unknown-param", "bad-param", "unknown-backend",
        "no-manifest"])
def test_a_broken_detector_json_is_one_clear_error(edit, galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, edit)
    refused(d)


def test_a_broken_pnn_detector_json_is_one_clear_error(pnn_save, copy_of):
    d = copy_of(pnn_save)
    edit_json(d, lambda m: m["meta"]["model"]["hyperparameters"].update(hidden_sizes=[9]))
    refused(d, "model")


# -- the training envs themselves ------------------------------------------------------------------
def test_training_envs_other_than_the_fits_are_refused_unless_the_user_opts_out(step_loop_save):
    loaded = GalilAIDetector.load(step_loop_save, train_envs())  # the fit's envs: accepted
    assert loaded.is_fitted
    other = train_envs((0.5, 1.2, 1.5))
    with pytest.raises(ValueError, match=CORRUPT + ".*training env #1"):
        GalilAIDetector.load(step_loop_save, other)
    with pytest.raises(ValueError, match="training env #0"):
        GalilAIDetector.load(step_loop_save, train_envs()[::-1])  # the right envs in another order
    unverified = GalilAIDetector.load(step_loop_save, other, verify=False)
    assert unverified.is_fitted and isinstance(unverified.detect(hopper(gravity=-19.6)).is_ootd, bool)


def test_a_model_file_of_another_mass_is_refused_even_with_its_hash_recomputed(galilai_save, copy_of):
    d = copy_of(galilai_save)
    heavy = MujocoBackend.copy_env(hopper(mass=3.0))
    mujoco.mj_saveModel(heavy.model, str(d / "train_1.mjb"))
    refused(d, "train_1.mjb")  # its hash no longer matches
    rehash(d, "train_1.mjb")
    err = refused(d, "training env #1")  # the replay of the learned experiment
    assert "verify=False" in str(err)


@pytest.mark.parametrize("which", ["galilai", "pnn"])
def test_a_detector_json_asking_for_more_threads_than_the_machine_allows_is_refused(which, galilai_save, pnn_save,
                                                                                   copy_of):
    d = copy_of({"galilai": galilai_save, "pnn": pnn_save}[which])
    edit_json(d, lambda m: m["params"].update(n_threads=max_threads() + 1))
    refused(d, "n_threads")


# -- saving over a save ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def other_save(tmp_path_factory) -> Path:
    """Another GalilAI fit (other masses, another seed): what a new save writes over an old one."""
    det = GalilAIDetector(search=TINY, progress=False, alpha=0.5, guarantee="marginal").fit(train_envs((0.6, 1.1, 1.4)), seed=1)
    return det.save(tmp_path_factory.mktemp("saves") / "other")


def same_save(a: Path, b: Path) -> bool:
    """The two directories hold the same files, byte for byte."""
    names = sorted(p.name for p in a.iterdir())
    return names == sorted(p.name for p in b.iterdir()) and all(
        (a / n).read_bytes() == (b / n).read_bytes() for n in names)


def siblings(d: Path) -> list[str]:
    return sorted(p.name for p in d.parent.iterdir() if p.name != d.name)


def test_a_save_that_fails_at_the_array_write_keeps_the_previous_save(galilai_save, other_save, copy_of,
                                                                    monkeypatch):
    d = copy_of(galilai_save)
    before = siblings(d)
    new = load_detector(other_save)
    real = np.savez

    def disk_full(file, *args, **arrays):
        if "trajectories" not in arrays:  # the copies' own .npz files: written
            return real(file, *args, **arrays)
        if hasattr(file, "write"):
            file.write(b"PK\x03\x04 half an archive")
        else:
            Path(file).write_bytes(b"PK\x03\x04 half an archive")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    with pytest.raises(OSError, match="No space left"):
        new.save(d)
    monkeypatch.undo()
    assert same_save(d, galilai_save) and siblings(d) == before  # the old save, and no stray directory
    assert isinstance(load_detector(d), GalilAIDetector)
    new.save(d)  # and a save that succeeds replaces it whole
    assert same_save(d, other_save) and siblings(d) == before


KILLED_SAVE = """
import os, signal, sys
from galilai_detect import persistence

def killed(path):  # the first file this save wrote is complete: die as kill -9 would kill it
    os.kill(os.getpid(), signal.SIGKILL)

detector = persistence.load_detector(sys.argv[1])
persistence.file_digest = killed
detector.save(sys.argv[2])
"""


def test_a_save_killed_part_way_keeps_the_previous_save(galilai_save, other_save, copy_of):
    d = copy_of(galilai_save)
    before = siblings(d)
    env = {**os.environ, "PYTHONPATH": str(Path(galilai_detect.__file__).parents[1])}
    done = subprocess.run([sys.executable, "-c", KILLED_SAVE, str(other_save), str(d)], env=env, cwd=d.parent,
                          capture_output=True, timeout=120)
    assert done.returncode == -9, done.stderr.decode()
    assert same_save(d, galilai_save)
    assert isinstance(load_detector(d), GalilAIDetector)
    load_detector(other_save).save(d)  # the next save replaces it and removes what the killed one left
    assert same_save(d, other_save) and siblings(d) == before


def test_saving_refuses_to_replace_a_directory_of_other_files(other_save, tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        load_detector(other_save).save(d)
    assert [p.name for p in d.iterdir()] == ["notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    load_detector(other_save).save(empty)  # an empty directory is taken
    assert same_save(empty, other_save)


def test_a_model_file_mujoco_could_not_write_fails_the_save(galilai_save, other_save, copy_of, monkeypatch, capfd):
    d = copy_of(galilai_save)
    new = load_detector(other_save)

    def cannot_write(model, filename=None, buffer=None):  # what MuJoCo does when it cannot write: warn, return
        print(f"WARNING: Could not save model to '{filename}'")

    monkeypatch.setattr(mujoco, "mj_saveModel", cannot_write)
    with pytest.raises(OSError, match="train_0.mjb"):
        new.save(d)
    monkeypatch.undo()
    assert same_save(d, galilai_save)  # no manifest of stale model files


# -- what the save holds besides its files ---------------------------------------------------------
@pytest.fixture(scope="module")
def walker_save(tmp_path_factory) -> Path:
    envs = [gym.make("GalilAI/Walker2d-v0", do={"mass": m}) for m in MASSES]
    det = GalilAIDetector(search=TINY, backend="step_loop", progress=False, verdict="paper").fit(envs, seed=0)
    return det.save(tmp_path_factory.mktemp("saves") / "walker")


def test_a_save_is_refused_onto_another_robot_even_unverified(walker_save):
    # HalfCheetah stepped like Walker2d: the same spaces and bounds, another robot
    cheetahs = [gym.make("GalilAI/HalfCheetah-v0", frame_skip=4, do={"mass": m}) for m in MASSES]
    with pytest.raises(ValueError, match=CORRUPT + ".*training env #0 passed to load is another robot than the envs it was fitted on"):
        load_detector(walker_save, cheetahs, verify=False)
    walkers = [gym.make("GalilAI/Walker2d-v0", do={"mass": m}) for m in MASSES]
    assert load_detector(walker_save, walkers, verify=False).is_fitted


@pytest.mark.parametrize("which,edit", [
    ("pnn", lambda m: m["meta"].update(hold=m["meta"]["hold"] // 2)),
    ("galilai", lambda m: (m["params"].update(alpha=0.25), m["meta"]["calibration"].update(alpha=0.25))),
    ("galilai", lambda m: m["meta"]["calibration"].update(
        probe_statistics=[True] * len(m["meta"]["calibration"]["probe_statistics"]))),
    ("galilai", lambda m: m["params"].update(k=2)),
], ids=["pnn-hold", "both-alphas", "probe-statistics-true", "galilai-k"])
def test_an_edited_detector_json_is_refused(which, edit, galilai_save, pnn_save, copy_of):
    d = copy_of(galilai_save if which == "galilai" else pnn_save)
    edit_json(d, edit, recompute=False)
    refused(d, "detector.json does not match its hash in the manifest")


def test_probe_statistics_that_are_not_numbers_are_refused_even_with_the_hash_recomputed(galilai_save, copy_of):
    d = copy_of(galilai_save)
    edit_json(d, lambda m: m["meta"]["calibration"].update(
        probe_statistics=[True] * len(m["meta"]["calibration"]["probe_statistics"])))
    refused(d, "probe statistic")
