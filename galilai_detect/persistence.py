"""Saving and loading fitted detectors, every kind the same way, without pickle.

A detector gives its fitted state as a :class:`DetectorState` (``get_state()``) and is rebuilt
from one (``from_state(state)``); this module writes that state to a directory and reads it back:

| file | content |
|---|---|
| `detector.json` | format version, the detector's registry name, its constructor parameters, fitted scalars and lists, the backend's name |
| `arrays.npz` | the fitted arrays (read with `allow_pickle=False`) |
| the backend's files | the training envs' copies, where kept and storable (MuJoCo: `train_<i>.mjb`, `train_<i>.npz`) |

A detector whose backend cannot store its copies (the step loop, the process pool) needs the
training envs again at load time, in the same order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

__all__ = ["DetectorState", "StatefulDetector", "Persistent", "save_detector", "load_detector", "FORMAT", "FORMAT_VERSION"]

FORMAT = "galilai-detector"
#: 2: one layout for every detector (1: GalilAI and the PNN each had their own).
FORMAT_VERSION = 2


@dataclass
class DetectorState:
    """A fitted detector as plain data.

    Attributes:
        detector: the detector's registry name (``"galilai"``, ``"pnn"`` or ``"module:Class"``).
        params: its constructor arguments, JSON-ready.
        meta: what fitting learned, as JSON-ready scalars, lists and dicts.
        arrays: what fitting learned, as numeric arrays.
        backend: the name of the experiment backend the training envs ran on.
        copies: the backend's copies of the training envs, where the detector keeps them.
    """

    detector: str
    params: dict[str, Any]
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    backend: str = ""
    copies: Sequence[Any] = ()


class StatefulDetector(Protocol):
    """A detector that :func:`save_detector` can save."""

    def get_state(self) -> DetectorState: ...

    @classmethod
    def from_state(cls, state: DetectorState) -> Any: ...


class Persistent:
    """``save`` and ``load`` for a detector with ``get_state`` / ``from_state``: every detector the same way."""

    def save(self, path: str | Path) -> Path:
        """Write the fitted detector to the directory ``path`` (see :mod:`galilai_detect.persistence`)."""
        return save_detector(self, path)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path, train_envs: Sequence[gym.Env] | None = None) -> Any:
        """Read a detector saved by ``save`` (``train_envs``: the training envs, in the fit's order,
        where its backend cannot store copies of them)."""
        detector = load_detector(path, train_envs)
        if not isinstance(detector, cls):
            raise ValueError(f"{path} holds a {type(detector).__name__}, not a {cls.__name__}")
        return detector


def save_detector(detector: StatefulDetector, path: str | Path) -> Path:
    """Write ``detector.get_state()`` to the directory ``path`` (created if needed)."""
    from galilai_detect.backends import BACKENDS

    state = detector.get_state()
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    stored = bool(state.copies) and BACKENDS[state.backend].save_copies(state.copies, path)
    np.savez(path / "arrays.npz", **state.arrays)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "detector": state.detector, "params": state.params,
            "meta": state.meta, "backend": state.backend, "n_copies": len(state.copies), "copies_stored": stored}
    (path / "detector.json").write_text(json.dumps(meta, indent=2))
    return path


def load_detector(path: str | Path, train_envs: Sequence[gym.Env] | None = None) -> Any:
    """Read a detector written by :func:`save_detector`, of whatever kind it is.

    Args:
        path: the directory.
        train_envs: the training envs, in the order of the fit, for a detector whose backend
            could not store its copies of them.
    """
    from galilai_detect.backends import BACKENDS
    from galilai_detect.registry import resolve_detector_class

    path = Path(path)
    meta_file = path / "detector.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"no saved detector at {path} (missing detector.json)")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_file} is not a saved detector of format version {FORMAT_VERSION} "
                         f"(found {meta.get('format')!r} version {meta.get('version')!r}; fit and save it again)")
    backend_cls = BACKENDS[meta["backend"]] if meta["backend"] else None
    n = int(meta["n_copies"])
    copies: list[Any] = []
    if n and meta["copies_stored"]:
        assert backend_cls is not None
        copies = backend_cls.load_copies(path, n)
    elif n:
        if train_envs is None or len(train_envs) != n:
            raise ValueError(f"this detector's backend ({meta['backend']}) does not store its training envs: "
                             f"pass the same {n} train_envs, in the same order")
        assert backend_cls is not None
        copies = [backend_cls.copy_env(env) for env in train_envs]
    with np.load(path / "arrays.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    state = DetectorState(meta["detector"], meta["params"], meta["meta"], arrays, meta["backend"], copies)
    return resolve_detector_class(state.detector).from_state(state)
