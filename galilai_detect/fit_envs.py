"""Training and probe envs for a detector's ``fit``, from a :class:`~galilai_envs.TaskDistribution` or a list.

GalilAI and the PNN accept either a list of training envs or a task distribution in ``fit``; a
distribution gives its grid of training envs and, for a calibrated verdict, in-distribution
probe envs drawn off that grid. :func:`fit_envs` does the same for a detector of your own, so
that its ``fit`` can take what theirs take::

    def fit(self, train_envs, seed=None, probe_envs=None):
        envs = fit_envs(train_envs, seed=seed, probe_envs=probe_envs, alpha=self.alpha)
        ...  # learn from envs.train
        if envs.probes is not None:
            self.calibrate(envs.probes)
        return self
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym

from galilai_detect.checks import is_int
from galilai_detect.conformal import check_alpha, min_probes
from galilai_detect.seeding import Stream, derive_seed, resolve_seed
from galilai_envs.distribution import TaskDistribution

__all__ = ["FitEnvs", "fit_envs"]


@dataclass(frozen=True)
class FitEnvs:
    """What :func:`fit_envs` gives.

    Attributes:
        train: The training envs: the list given, or the distribution's grid.
        probes: In-distribution probe envs to calibrate on, or ``None`` (none given, none drawn).
        source: Where the probes come from: ``"user"`` (given), ``"distribution"`` (drawn), or ``None``.
        seed: The seed used: the one given, or the one drawn for ``seed=None`` (keep it to repeat the fit).
    """

    train: list[gym.Env]
    probes: list[gym.Env] | None
    source: str | None
    seed: int


def fit_envs(train_envs: Sequence[gym.Env] | TaskDistribution, *, seed: int | None = None,
             probe_envs: Sequence[gym.Env] | None = None, n_probes: int | None = None, alpha: float = 0.05,
             grid: int = 9) -> FitEnvs:
    """The training envs and calibration probes of a ``fit(train_envs, seed, probe_envs)``.

    Args:
        train_envs: A list of training envs (returned as they are), or a task distribution,
            whose training envs are the ``grid`` evenly spaced values of each seen factor
            (:meth:`~galilai_envs.TaskDistribution.grid_envs`).
        seed: The fit's seed; the probes' draw descends from it (``None``: one drawn from OS
            entropy, returned in :attr:`FitEnvs.seed`).
        probe_envs: Probes you choose; they win over any drawn from a distribution.
        n_probes: Probes to draw from a distribution, off its grid
            (:meth:`~galilai_envs.TaskDistribution.probe_envs`); default ``min_probes(alpha)``,
            the fewest a conformal verdict at ``alpha`` allows (19 for 0.05); 0 draws none.
            Ignored for a list of envs, which has nothing to draw from.
        alpha: The verdict's false-positive rate, for the default ``n_probes``.
        grid: Values per seen factor of a distribution's grid (at least 2).

    Raises:
        ValueError: No training env, a bad ``n_probes``, ``alpha`` or ``grid``, or (for a list of
            envs) an empty list.
    """
    if n_probes is not None and (not is_int(n_probes) or n_probes < 0):
        raise ValueError(f"n_probes must be None or a non-negative int, got {n_probes!r}")
    if not is_int(grid) or grid < 2:
        raise ValueError(f"grid must be an int of at least 2, got {grid!r}")
    alpha = check_alpha(alpha)
    seed = resolve_seed(seed)
    given = None if probe_envs is None else list(probe_envs)
    if isinstance(train_envs, TaskDistribution):
        train = train_envs.grid_envs(grid)
        n = min_probes(alpha) if n_probes is None else int(n_probes)
        if given is None and n:
            # the stream GalilAI and the PNN draw their probes from, for the same seed
            drawn = train_envs.probe_envs(n, seed=derive_seed(seed, Stream.CALIBRATE), grid=grid)
            return FitEnvs(train, drawn, "distribution", seed)
    else:
        if isinstance(train_envs, gym.Env) or not isinstance(train_envs, Sequence):
            raise ValueError(f"train_envs must be a sequence of envs or a TaskDistribution, got "
                             f"{type(train_envs).__name__}")
        train = list(train_envs)
    if not train:
        raise ValueError("fit needs at least one training env")
    return FitEnvs(train, given, None if given is None else "user", seed)
