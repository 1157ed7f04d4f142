"""Every seed the harness derives, for both protocols, on the package's one scheme.

All of them are :func:`~galilai_detect.seeding.derive_seed` of the run seed along a spawn key
(:mod:`galilai_detect.seeding`): the stream says what the seed is for, the entries after it
which item (an index, a float's bits by :func:`~galilai_detect.seeding.float_key`, a name's by
:func:`~galilai_detect.seeding.text_key`). The active protocol has streams of its own
(``TRAIN_ENV``, ``CELL``, ``GLOBALS``, ``PROBES``); the passive one shares ``GLOBALS`` and has one
stream, ``PASSIVE``, split into the sub-streams of :class:`PassiveStream`; the harm one has
``HARM``, split into those of :class:`HarmStream`. Stored rows were
computed with these seeds: changing a key changes every row after it, and a resumed store would
mix two schemes.
"""

from __future__ import annotations

import enum
import random
import sys

import numpy as np

from galilai_detect.seeding import Stream, derive_seed, float_key, text_key

__all__ = ["PassiveStream", "HarmStream", "harm_episode_seed", "harm_probe_seed", "harm_probe_policy_seed",
           "harm_cell_seed", "cell_seed", "train_env_seed", "globals_seed", "seed_globals", "probe_seed",
           "probe_env_seed", "train_seed", "calibration_seed", "shift_seed", "detector_seed"]


class PassiveStream(enum.IntEnum):
    """The second spawn-key entry under ``Stream.PASSIVE``: which episodes (or the detector)."""

    TRAIN = 0
    CALIBRATION = 1
    TEST = 2
    DETECTOR = 3


class HarmStream(enum.IntEnum):
    """The second spawn-key entry under ``Stream.HARM``: which envs' randomness."""

    EPISODES = 0
    PROBES = 1
    PROBE_POLICY = 2
    CELL = 3


# -- both protocols --------------------------------------------------------------------------------
def globals_seed(seed: int) -> int:
    """The seed of the global generators before a fit under run seed ``seed``."""
    return derive_seed(seed, Stream.GLOBALS)


def seed_globals(seed: int) -> None:
    """Seed Python's, NumPy's and (if imported) torch's global generators with ``seed``."""
    random.seed(seed)
    np.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


# -- the active protocol ---------------------------------------------------------------------------
def cell_seed(seed: int, unseen_value: float, seen_value: float) -> int:
    """The seed of one cell: a function of the run seed and the cell's two values only."""
    return derive_seed(seed, Stream.CELL, *float_key(unseen_value), *float_key(seen_value))


def train_env_seed(seed: int, index: int) -> int:
    """The reset seed of training env ``index`` under run seed ``seed``."""
    return derive_seed(seed, Stream.TRAIN_ENV, index)


def probe_seed(seed: int) -> int:
    """The seed of the draw of the calibration probes' values under run seed ``seed``."""
    return derive_seed(seed, Stream.PROBES)


def probe_env_seed(seed: int, index: int) -> int:
    """The reset seed of calibration probe env ``index`` under run seed ``seed`` (key ``index + 1``:
    key 0 of the stream is :func:`probe_seed`)."""
    return derive_seed(seed, Stream.PROBES, index + 1)


# -- the passive protocol --------------------------------------------------------------------------
def train_seed(seed: int) -> int:
    """The first reset seed of the training episodes under run seed ``seed`` (later resets continue it)."""
    return derive_seed(seed, Stream.PASSIVE, PassiveStream.TRAIN)


def calibration_seed(seed: int) -> int:
    """The first reset seed of the calibration episodes."""
    return derive_seed(seed, Stream.PASSIVE, PassiveStream.CALIBRATION)


def shift_seed(seed: int, factor: str, value: float) -> int:
    """The first reset seed of the test episodes of ``factor`` shifted to ``value`` (it also seeds
    the draw of each episode's shift step): a function of the run seed and the cell alone."""
    return derive_seed(seed, Stream.PASSIVE, PassiveStream.TEST, text_key(factor), *float_key(value))


def detector_seed(seed: int) -> int:
    """The ``seed`` a passive detector is built with under run seed ``seed`` (unless the sweep sets one)."""
    return derive_seed(seed, Stream.PASSIVE, PassiveStream.DETECTOR)


# -- the harm protocol -----------------------------------------------------------------------------
def harm_episode_seed(seed: int) -> int:
    """The reset seed of the first episode of every env of a harm sweep's run seed ``seed``, its
    cells and its probes alike (episode ``e`` is reset with this plus ``e``, as
    :func:`galilai_detect.harm.episode_returns` does): the same initial-state noise everywhere, so
    the envs differ only in their dynamics."""
    return derive_seed(seed, Stream.HARM, HarmStream.EPISODES)


def harm_probe_seed(seed: int) -> int:
    """The seed of the draw of a harm sweep's probe values under run seed ``seed``
    (:meth:`galilai_envs.TaskDistribution.probe_points`)."""
    return derive_seed(seed, Stream.HARM, HarmStream.PROBES)


def harm_probe_policy_seed(seed: int, index: int) -> int:
    """The seed of the policy (and the global generators) in probe env ``index`` of run seed ``seed``."""
    return derive_seed(seed, Stream.HARM, HarmStream.PROBE_POLICY, index)


def harm_cell_seed(seed: int, unseen_value: float, seen_value: float) -> int:
    """The seed of the policy (and the global generators) in one harm cell: a function of the run
    seed and the cell's two values only."""
    return derive_seed(seed, Stream.HARM, HarmStream.CELL, *float_key(unseen_value), *float_key(seen_value))
