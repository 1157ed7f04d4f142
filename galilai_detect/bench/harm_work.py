"""What a worker does with a harm work unit: roll the policy out in the probes, then in each cell.

A :class:`HarmUnit` is one policy, one run seed and some cells ``(unseen value, seen test
value)`` of a :class:`~galilai_detect.bench.harm_sweep.HarmSweep`. The worker:

1. draws the seed's probe values, :meth:`TaskDistribution(env, {seen: (min(train), max(train))})
   .probe_points <galilai_envs.TaskDistribution.probe_points>` with
   :func:`~galilai_detect.bench.seeds.harm_probe_seed`, makes one env per value (the unseen factor
   nominal, the sweep's ``env_kwargs``) and records the policy's mean return over ``episodes``
   episodes in each (:func:`probe_returns`). Their ``alpha``-quantile is the seed's harm threshold
   (:func:`galilai_detect.harm.harm_threshold`), their median the in-distribution median, and they
   are the reference of the conformal harm p-value (:class:`galilai_detect.harm.HarmReference`);
2. per cell, makes the env with both factors set, rolls the policy out for the same episodes
   (:func:`cell_returns`) and compares its mean return with the probes' (:func:`harm_outcome`).

Seeds (:mod:`~galilai_detect.bench.seeds`): episode ``e`` of every env of a run seed, probe or
cell, is reset with :func:`~galilai_detect.bench.seeds.harm_episode_seed` ``+ e`` (as
:func:`galilai_detect.harm.episode_returns` numbers them), so the envs differ only in their
dynamics; a policy is built afresh in every env, seeded (its ``seed`` setting if its factory
takes one, the global generators, the action space) with
:func:`~galilai_detect.bench.seeds.harm_cell_seed` of the cell (the row's ``cell_seed``) or
:func:`~galilai_detect.bench.seeds.harm_probe_policy_seed` of the probe. So a cell's row depends
on the run seed and the cell alone, not on how the cells are grouped into units. Each unit rolls
its seed's probes out again (as an active unit refits its detector): a split costs one more
probe pass.

Episodes run one at a time with one observation per policy call (through
:func:`galilai_detect.harm.episode_returns` on one env), so a scripted policy that acts on a
single observation (``"standing"``) works as well as a batched SB3 model; a policy with SB3's
``predict`` acts deterministically.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401  (registers the GalilAI ids in worker processes)
from galilai_detect.bench.active_sweep import is_nominal
from galilai_detect.bench.protocol import UnitCells
from galilai_detect.bench.provenance import package_versions, worker_id
from galilai_detect.bench.row import HarmRow, RowStatus, utc_now
from galilai_detect.bench.seeds import (
    harm_cell_seed,
    harm_episode_seed,
    harm_probe_policy_seed,
    harm_probe_seed,
    seed_globals,
)
from galilai_detect.bench.sweep_base import DetectorSpec
from galilai_detect.harm import HarmReference, episode_returns, harm_threshold
from galilai_detect.passive.policies import resolve_policy, takes_seed
from galilai_envs import TaskDistribution

__all__ = ["HarmUnit", "HarmCell", "run_harm_unit", "build_policy", "probe_points",
           "probe_returns", "cell_returns", "harm_outcome"]

#: ``(unseen value, seen test value)``.
HarmCell = tuple[float, float]


# -- policies --------------------------------------------------------------------------------------
def build_policy(spec: DetectorSpec, env: gym.Env, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """The policy of ``spec`` for ``env``, seeded with ``seed``, as a batch callable
    ``obs_batch -> actions`` that acts on one observation at a time.

    The global generators and the env's action space are seeded with ``seed`` first, and a
    factory that takes ``seed`` gets it unless ``spec.params`` sets one. A policy with SB3's
    ``predict`` acts deterministically; any other must be a callable ``obs -> action``.
    """
    factory = resolve_policy(spec.name)
    seed_globals(seed)
    env.action_space.seed(seed)
    settings = dict(spec.params)
    if takes_seed(factory):
        settings.setdefault("seed", seed)
    policy = factory(env, **settings)
    if callable(getattr(policy, "predict", None)):
        def act(obs: np.ndarray) -> Any:
            return policy.predict(obs, deterministic=True)[0]
    elif callable(policy):
        act = policy
    else:
        raise ValueError(f"policy {spec.name!r} returned {policy!r}, not a callable obs -> action")

    def batched(obs: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(act(o)) for o in np.asarray(obs)])

    return batched


# -- rollouts --------------------------------------------------------------------------------------
def probe_points(env_id: str, seen_factor: str, train_values: Sequence[float], n: int, seed: int) -> list[float]:
    """The seen factor's values of the ``n`` probe envs of run seed ``seed``: the probe points of
    ``TaskDistribution(env_id, {seen_factor: (min(train), max(train))})``."""
    dist = TaskDistribution(env_id, {seen_factor: (float(min(train_values)), float(max(train_values)))})
    return [p[seen_factor] for p in dist.probe_points(n, seed=harm_probe_seed(seed))]


def _returns(unit: "HarmUnit", do: Mapping[str, float], policy_seed: int) -> np.ndarray:
    env = gym.make(unit.env_id, do=dict(do), **unit.env_kwargs)
    try:
        policy = build_policy(unit.detector, env, policy_seed)
        return episode_returns(policy, [env], unit.episodes, harm_episode_seed(unit.seed), unit.max_steps)[0]
    finally:
        env.close()


def probe_returns(unit: "HarmUnit") -> tuple[list[float], np.ndarray]:
    """The probe values of the unit's seed and the policy's mean return in each."""
    values = probe_points(unit.env_id, unit.seen_factor, unit.train_values, unit.probes, unit.seed)
    means = [float(_returns(unit, {unit.seen_factor: v, unit.unseen_factor: unit.nominal},
                            harm_probe_policy_seed(unit.seed, j)).mean()) for j, v in enumerate(values)]
    return values, np.asarray(means, dtype=np.float64)


def cell_returns(unit: "HarmUnit", cell: HarmCell) -> np.ndarray:
    """The policy's return in each of the cell's episodes."""
    unseen, seen = cell
    return _returns(unit, {unit.seen_factor: seen, unit.unseen_factor: unseen}, harm_cell_seed(unit.seed, *cell))


def harm_outcome(returns: np.ndarray, reference: HarmReference) -> dict[str, Any]:
    """A row's harm fields from a cell's episode ``returns`` and the seed's probe ``reference``."""
    mean = float(np.mean(returns))
    probes = np.asarray(reference.probe_returns, dtype=np.float64)
    threshold = harm_threshold(probes, reference.alpha)
    median = float(np.median(probes))
    return dict(mean_return=mean, return_std=float(np.std(returns)), harm_threshold=threshold,
                in_distribution_median=median, return_ratio=mean / median if median != 0 else None,
                harmful=bool(mean < threshold), harm_p_value=reference.p_value(mean), n_episodes=len(returns),
                n_probes=len(probes), probes_below=float(np.mean(probes < threshold)))


# -- units -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HarmUnit(UnitCells):
    """One policy, one seed, some cells: the unit of scheduling of a harm sweep.

    Attributes:
        sweep_id: The sweep's identity.
        task_id: The sweep's task identity.
        env_id: Gymnasium id of the env.
        env_kwargs: Extra ``gym.make`` arguments of every env.
        seen_factor: The probes' factor.
        unseen_factor: The factor held nominal in the probes.
        train_values: The seen factor's training values (the probes' range).
        nominal: The unseen factor's in-distribution value.
        episodes: Episodes per env.
        probes: Probe envs.
        alpha: The threshold's quantile and the p-value's level.
        max_steps: Episode cut (``None``: the env's time limit).
        detector: The policy (the sweep's :attr:`~galilai_detect.bench.harm_sweep.HarmSweep.policy`).
        seed: The run seed.
        cells: ``(unseen value, seen test value)``, in the order they are computed.
        unit_id: The unit's number within the run.
    """

    #: The unit's protocol (:mod:`~galilai_detect.bench.harm_protocol`).
    protocol: ClassVar[str] = "harm"

    sweep_id: str
    task_id: str
    env_id: str
    env_kwargs: Mapping[str, Any]
    seen_factor: str
    unseen_factor: str
    train_values: tuple[float, ...]
    nominal: float
    episodes: int
    probes: int
    alpha: float
    max_steps: int | None
    detector: DetectorSpec
    seed: int
    cells: tuple[HarmCell, ...]
    unit_id: int = 0

    def cell_row(self, cell: HarmCell, **outcome: Any) -> HarmRow:
        """The row of ``cell``: the unit's and the cell's identity, and ``outcome`` (the other fields)."""
        unseen, seen = cell
        spec = self.detector
        return HarmRow(task_id=self.task_id, sweep_id=self.sweep_id, detector=spec.key,
                       detector_config=spec.config_id(), detector_name=spec.name, seed=self.seed,
                       unseen_value=unseen, seen_value=seen, in_distribution=is_nominal(unseen, self.nominal),
                       cell_seed=harm_cell_seed(self.seed, unseen, seen), **outcome)


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else x


def run_harm_unit(unit: HarmUnit) -> Iterator[HarmRow]:
    """Roll the policy out in the seed's probes once, then yield one row per cell, in the unit's order.

    A failure is caught: probes (or a policy) that raise make every cell an ``error`` row, a cell
    that raises that cell's, each with the traceback.
    """
    common = dict(versions=package_versions(), worker=worker_id(), params=dict(unit.detector.params))
    started, t0 = utc_now(), time.perf_counter()
    reference: HarmReference | None = None
    info: dict[str, Any] = {}
    error = tb = None
    try:
        values, means = probe_returns(unit)
        reference = HarmReference(tuple(float(m) for m in means), unit.alpha, unit.episodes,
                                  harm_episode_seed(unit.seed), unit.max_steps)
        info = {"probe_values": values, "probe_returns": [float(m) for m in means]}
    except Exception as e:
        error, tb = f"probes failed: {type(e).__name__}: {e}", traceback.format_exc()
    calibration_time = time.perf_counter() - t0
    for cell in unit.cells:
        t = time.perf_counter()
        if reference is None:
            yield unit.cell_row(cell, status=RowStatus.ERROR, error=error, traceback=tb,
                                calibration_time=calibration_time, wall_time=time.perf_counter() - t,
                                started_at=started, finished_at=utc_now(), **common)
            continue
        cell_started = utc_now()
        try:
            returns = cell_returns(unit, cell)
            rollout_time = time.perf_counter() - t
            outcome = harm_outcome(returns, reference)
            outcome["return_ratio"] = _finite(outcome["return_ratio"])
            row = unit.cell_row(cell, status=RowStatus.OK, **outcome, rollout_time=rollout_time,
                                calibration_time=calibration_time,
                                info={"returns": [float(r) for r in returns], **info},
                                wall_time=time.perf_counter() - t, started_at=cell_started, finished_at=utc_now(),
                                **common)
        except Exception as e:
            row = unit.cell_row(cell, status=RowStatus.ERROR, error=f"{type(e).__name__}: {e}",
                                traceback=traceback.format_exc(), calibration_time=calibration_time,
                                wall_time=time.perf_counter() - t, started_at=cell_started, finished_at=utc_now(),
                                **common)
        yield row
