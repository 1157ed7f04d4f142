"""The package's public shape: both detectors at the root, light imports, no private imports."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np

import galilai_detect
import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector


def test_both_detectors_import_from_the_root_and_torch_only_on_demand():
    code = ("import sys, galilai_detect; assert 'torch' not in sys.modules; "
            "from galilai_detect import PNNDetector; from galilai_detect.pnn.detector import PNNDetector as P; "
            "assert PNNDetector is P and 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert set(galilai_detect.__all__) >= {"GalilAIDetector", "PNNDetector", "Detection", "Detector", "make_detector"}


def test_no_module_imports_another_modules_private_names():
    import ast
    from pathlib import Path

    root = Path(galilai_detect.__file__).parent
    offenders = []
    for path in [*root.rglob("*.py"), *(root.parent / "galilai_envs").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("galilai")):
                module = node.module or ""
                offenders += [f"{path.name}: {module}.{a.name}" for a in node.names if a.name.startswith("_")]
                if any(part.startswith("_") and part != "__init__" for part in module.split(".")):
                    offenders.append(f"{path.name}: {node.module}")
    assert not offenders


def test_fit_hands_every_first_round_batch_to_on_rollout():
    train = [gym.make("GalilAI/Hopper-v0", do={"mass": m}) for m in (0.5, 1.0, 1.5)]
    batches = []
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=2), progress=False).fit(
        train, seed=0, on_rollout=batches.append)
    plans = det.fitted.experiment.search.plans
    assert plans is not None and len(batches) == plans.shape[0] == 2
    assert all(b.obs.shape[:2] == (4, 3) for b in batches)
    again = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=2), progress=False).fit(train, seed=0)
    np.testing.assert_array_equal(again.experiment.plan, det.experiment.plan)  # the callback changes nothing
