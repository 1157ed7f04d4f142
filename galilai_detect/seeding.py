"""One seeding scheme for the whole package: ``numpy.random.SeedSequence`` spawning.

Every random choice descends from a user's integer seed through a *spawn key*, the path of child
indices that :meth:`numpy.random.SeedSequence.spawn` would take to reach it:
``SeedSequence(seed, spawn_key=(a, b))`` is ``SeedSequence(seed).spawn(a + 1)[a].spawn(b + 1)[b]``.
The first index names the purpose (:class:`Stream`), later ones an item within it (a training
env's index, a calibration round, a cell's values). Streams never overlap, so adding a use of
randomness in one place cannot shift the numbers drawn in another, and the same seed gives the
same bits on every platform, process and thread count.

| stream | who uses it | key after the stream |
|---|---|---|
| `FIT` | a detector's fit (GalilAI's first search; the PNN's training model) | none |
| `DETECT` | one detection (GalilAI's second search; the PNN's test model) | none |
| `CALIBRATE` | calibration (the PNN's calibration models) | round, probe |
| `TRAIN_ENV` | the harness: reset seed of training env *i* | *i* |
| `CELL` | the harness: a cell's seed, from its two factor values | the values' float bits |
| `GLOBALS` | the harness: Python's, NumPy's and torch's global generators before a fit | none |
| `PROBES` | the harness: the calibration probe envs of a seed (their values; reset seed of probe *j*) | none; *j* |
| `PASSIVE` | the harness's passive sweeps: training, calibration and test episodes, the detector's seed | a sub-stream (`galilai_detect.bench.seeds.PassiveStream`), then the cell |
| `HARM` | the harness's harm sweeps: the episodes' reset seeds, the probe envs, a cell's policy | a sub-stream (`galilai_detect.bench.seeds.HarmStream`), then the item |

APIs that take an integer (``env.reset(seed=...)``, ``torch.Generator.manual_seed``, a
detector's ``fit(seed=...)``) get :func:`derive_seed`, 32 bits drawn from the sequence; NumPy
code takes :func:`make_rng`. Key entries come from integers, from floats (:func:`float_key`: their
bits) and from names (:func:`text_key`: the first 32 bits of their SHA-256); the harness's seeds
of both protocols are all built this way (:mod:`galilai_detect.bench.seeds`).
"""

from __future__ import annotations

import enum
import hashlib
import struct

import numpy as np

__all__ = ["Stream", "seed_sequence", "derive_seed", "make_rng", "resolve_seed", "float_key", "text_key"]


class Stream(enum.IntEnum):
    """The first spawn-key index: what the randomness is for."""

    FIT = 0
    DETECT = 1
    CALIBRATE = 2
    TRAIN_ENV = 3
    CELL = 4
    GLOBALS = 5
    PROBES = 6
    PASSIVE = 7
    HARM = 8
    VERIFY = 9
    CHECK = 10
    PLACE = 11


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"a seed must be a non-negative int, got {seed!r}")
    return int(seed)


def seed_sequence(seed: int, stream: Stream, *key: int) -> np.random.SeedSequence:
    """The sequence reached from ``seed`` by spawning along ``(stream, *key)``."""
    path = (int(stream), *(int(k) for k in key))
    if any(k < 0 for k in path):
        raise ValueError(f"spawn keys are non-negative ints, got {path}")
    return np.random.SeedSequence(_check_seed(seed), spawn_key=path)


def derive_seed(seed: int, stream: Stream, *key: int) -> int:
    """A 32-bit integer seed drawn from :func:`seed_sequence` (for APIs that take an int)."""
    return int(seed_sequence(seed, stream, *key).generate_state(1, np.uint32)[0])


def make_rng(seed: int, stream: Stream, *key: int) -> np.random.Generator:
    """A NumPy generator on :func:`seed_sequence`."""
    return np.random.default_rng(seed_sequence(seed, stream, *key))


def resolve_seed(seed: int | None) -> int:
    """``seed`` itself, or fresh OS entropy (128 bits) when it is ``None``."""
    if seed is None:
        return int(np.random.SeedSequence().entropy)  # type: ignore[arg-type]
    return _check_seed(seed)


def float_key(value: float) -> tuple[int, int]:
    """The IEEE-754 bits of ``value`` as two 32-bit key entries (equal floats, equal keys)."""
    low, high = struct.unpack("<II", struct.pack("<d", float(value) + 0.0))  # + 0.0: -0.0 keys as 0.0
    return low, high


def text_key(text: str) -> int:
    """A key entry for a name: the first four bytes of its UTF-8 SHA-256, little-endian (equal
    names, equal keys; a name's key does not depend on the process, unlike ``hash``)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")
