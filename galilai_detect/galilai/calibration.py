"""Calibrating GalilAI's verdict: the statistic on every in-distribution probe.

Each probe is examined like a test env, with its own seed from the fit's calibration stream, and
its statistic kept; :class:`~galilai_detect.conformal.Calibration` then gives a test env's
p-value among them and the verdict. The probes are copies of envs (drawn from a distribution, or
the user's), or the training envs themselves, each held out of the rest in turn.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from tqdm.auto import tqdm

from galilai_detect.conformal import Calibration
from galilai_detect.detection import describe_env
from galilai_detect.galilai.examination import Examiner
from galilai_detect.galilai.state import FittedGalilAI
from galilai_detect.galilai.statistics import Statistic
from galilai_detect.seeding import Stream, derive_seed

__all__ = ["calibrate_on_probes", "calibrate_leave_one_out"]


def calibrate_on_probes(examiner: Examiner, fitted: FittedGalilAI, statistic: Statistic, alpha: float,
                        copies: Sequence[Any], source: str, envs: Sequence[gym.Env]) -> Calibration:
    """The statistic on every probe copy (of ``envs``, named if one diverges)."""
    return _calibrate(examiner, fitted, statistic, alpha, copies, [None] * len(copies), source, envs)


def calibrate_leave_one_out(examiner: Examiner, fitted: FittedGalilAI, statistic: Statistic, alpha: float,
                            envs: Sequence[gym.Env]) -> Calibration:
    """The statistic on every training env (of ``envs``), each examined with itself left out."""
    n = len(fitted.copies)
    return _calibrate(examiner, fitted, statistic, alpha, list(fitted.copies), list(range(n)), "leave-one-out", envs)


def _calibrate(examiner: Examiner, fitted: FittedGalilAI, statistic: Statistic, alpha: float, copies: Sequence[Any],
               held_out: list[int | None], source: str, envs: Sequence[gym.Env]) -> Calibration:
    if len(copies) != len(held_out):
        raise ValueError(f"{len(copies)} copies for {len(held_out)} probes")
    values = []
    for j, i in enumerate(tqdm(held_out, desc="GalilAI calibrate", leave=False, disable=not examiner.progress)):
        # copies[j] is made here when they are lazy (LazyCopies) and dropped after its examination
        ex = examiner.examine(fitted, copies[j], derive_seed(fitted.seed, Stream.CALIBRATE, j + 1), exclude=i,
                              second_search=statistic.second_search, verify=statistic.verify)
        if ex is None:
            what = "probe env" if i is None else "training env"
            raise ValueError(f"{describe_env(envs[j], j, what)} diverged numerically under the learned experiments, "
                             "which no training env did: an in-distribution probe must run stably; fix or leave out "
                             "that env")
        values.append(statistic(ex))
    return Calibration(statistic.name, alpha, tuple(values), source)
