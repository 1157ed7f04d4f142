"""What a worker does with a passive work unit: collect episodes, fit, calibrate, score, measure.

A :class:`PassiveUnit` is one passive detector, one run seed and some cells ``(factor, shift,
shift_value, aggregate)``. The worker:

1. builds the detector (its ``seed`` parameter, unless the sweep sets one, is
   :func:`~galilai_detect.bench.seeds.detector_seed`) after seeding the global generators with
   :func:`~galilai_detect.bench.seeds.globals_seed`;
2. runs the policy for the training episodes in the nominal env (every factor nominal, the
   sweep's ``env_kwargs``; first reset seed :func:`~galilai_detect.bench.seeds.train_seed`) and fits the detector on them;
3. runs it for the held-out calibration episodes (reset seed :func:`~galilai_detect.bench.seeds.calibration_seed`), scores
   them and sets, per aggregate, the threshold at the sweep's false-alarm rate
   (:func:`galilai_detect.passive.calibrate_scores`, conformal, per episode by default);
4. per (factor, shift), runs the test episodes with the factor shifted at a step drawn uniformly
   from ``episodes.shift_step`` (:class:`~galilai_envs.ScheduledIntervention`, reset seed
   :func:`~galilai_detect.bench.seeds.shift_seed`, a function of the run seed, the factor and the shifted value only), scores
   every transition once, and per aggregate computes the row's metrics (:func:`cell_metrics`).

The episodes depend on the run seed and the cell alone, never on the detector, so every
detector of a seed watches the same episodes; the detector sees transitions only, never the
factor values nor the shift labels. Same seed, same rows, bit for bit (timings aside).
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401  (registers the GalilAI ids in worker processes)
from galilai_detect.bench.metrics import auroc, average_precision, fpr_at_tpr
from galilai_detect.bench.passive_sweep import AggregateSpec, AlarmSpec, EpisodeSpec, PolicySpec
from galilai_detect.bench.protocol import UnitCells
from galilai_detect.bench.provenance import package_versions, worker_id
from galilai_detect.bench.row import PassiveRow, RowStatus, utc_now
from galilai_detect.bench.seeds import (
    calibration_seed,
    detector_seed,
    globals_seed,
    seed_globals,
    shift_seed,
    train_seed,
)
from galilai_detect.bench.sweep_base import DetectorSpec
from galilai_detect.jsonable import to_jsonable
from galilai_detect.passive import AlarmThreshold, Transitions, calibrate_scores, collect_transitions, first_alarms
from galilai_detect.passive.calibration import aggregate_scores
from galilai_detect.passive.policies import resolve_policy, takes_seed
from galilai_detect.registry import make_passive_detector, resolve_passive_detector_class
from galilai_envs import ScheduledIntervention

__all__ = ["PassiveUnit", "PassiveCell", "run_passive_unit", "cell_metrics", "shift_steps", "train_seed",
           "calibration_seed", "shift_seed", "matched_negatives", "detector_seed", "make_policy", "TRACES"]
# (the seeds are defined in galilai_detect.bench.seeds, on the package's one scheme; named here too)

#: ``(factor, shift, shift_value, aggregate label)``.
PassiveCell = tuple[str, str, float, str]

#: How many test episodes' aggregated statistic a row keeps in ``info["traces"]`` (for plots of
#: the score around the shift).
TRACES = 2


# -- policies --------------------------------------------------------------------------------------
def make_policy(spec: PolicySpec) -> Any:
    """What :func:`~galilai_detect.passive.collect_transitions` takes for ``spec``, before an env exists:
    ``None`` for ``"random"``, the loaded model for ``"sb3:PATH.zip"``, the factory of a
    :data:`galilai_detect.passive.policies.POLICIES` name (``"standing"``) or of a
    ``"package.module:factory"``.

    Raises:
        ValueError: The checkpoint or the factory cannot be loaded.
    """
    if spec.kind == "random":
        return None
    if spec.kind == "sb3":
        path = Path(spec.name[4:])
        if not path.exists():
            raise ValueError(f"policy {spec.name!r}: no checkpoint {path}")
        try:
            import stable_baselines3
        except ImportError as e:
            raise ValueError("an sb3 policy needs stable-baselines3: pip install 'galilai[sb3]'") from e
        cls = getattr(stable_baselines3, str(spec.algorithm), None)
        if cls is None or not hasattr(cls, "load"):
            raise ValueError(f"policy {spec.name!r}: stable_baselines3 has no algorithm {spec.algorithm!r}")
        return cls.load(str(path), device="cpu")
    factory = resolve_policy(spec.name)
    return _Factory(factory, dict(spec.params), takes_seed(factory))


@dataclass(frozen=True)
class _Factory:
    """A ``factory(env, **params) -> policy``, called afresh for every collection, with the
    collection's seed when it takes one."""

    factory: Any
    params: Mapping[str, Any]
    takes_seed: bool


def _collect(env: gym.Env, policy: Any, n: int, seed: int, steps: int) -> Transitions:
    if isinstance(policy, _Factory):
        # a factory's own randomness: the global generators and the action space, seeded per collection
        seed_globals(seed)
        env.action_space.seed(seed)
        kwargs = dict(policy.params)
        if policy.takes_seed:
            kwargs.setdefault("seed", seed)
        policy = policy.factory(env, **kwargs)
        if not callable(policy) and not callable(getattr(policy, "predict", None)):
            raise ValueError(f"a policy factory must return a callable obs -> action, got {policy!r}")
    return collect_transitions(env, policy, n, seed=seed, max_steps=steps)


# -- metrics ---------------------------------------------------------------------------------------
def shift_steps(transitions: Transitions) -> np.ndarray:
    """Per episode, the step of its first shifted transition, or -1 for an episode without one."""
    if transitions.shifted is None:
        raise ValueError("these transitions have no shift labels")
    out = []
    for s in transitions.episode_slices():
        shifted = np.flatnonzero(transitions.shifted[s])
        out.append(int(shifted[0]) if len(shifted) else -1)
    return np.array(out, dtype=np.int64)


def _finite_or_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def matched_negatives(nominal_stats: np.ndarray, nominal: Transitions, shifts: np.ndarray,
                      lengths: Sequence[int]) -> np.ndarray:
    """Time-matched negatives: for test episode ``e`` shifted at step ``k`` (of ``lengths[e]``
    steps), the statistic of nominal episode ``e mod n`` at steps ``k..`` (those it has).

    Steps early in an episode (the transient after a reset) and late ones score differently, so
    pre-shift steps are not a fair negative class for post-shift steps (a shift that changes
    nothing would get an AUROC away from 0.5); the same steps of unshifted episodes are.
    """
    slices = nominal.episode_slices()
    out = []
    for e, (k, n) in enumerate(zip(shifts, lengths, strict=True)):
        if k < 0:
            continue
        s = slices[e % len(slices)]
        out.append(nominal_stats[s][k:n])
    return np.concatenate(out) if out else np.zeros(0)


def cell_metrics(scores: Any, transitions: Transitions, calibration: AlarmThreshold,
                 nominal_scores: Any = None, nominal: Transitions | None = None) -> dict[str, Any]:
    """A row's metrics from one cell's test ``transitions`` (with episode ids and shift labels),
    their per-step ``scores`` and a ``calibration`` (its threshold and aggregate).

    Per step, over all test steps pooled (shifted steps positive), on the aggregated statistic:
    ``auroc``, ``average_precision``, ``fpr_at_95tpr`` (:mod:`galilai_detect.bench.metrics`;
    ``None`` without both labels). Per episode, with the first alarm of each (the statistic above
    the threshold): ``false_alarm_rate``, the share of episodes alarming before their shift (an
    episode without a shift: at all); ``detection_rate``, the share of shifted episodes whose
    first alarm comes at or after the shift; ``median_delay`` and ``mean_delay``, the steps from
    the shift to that alarm (``None`` when none is detected). ``info`` lists them per episode,
    with the first :data:`TRACES` episodes' statistic. Given held-out ``nominal`` episodes and
    their scores, ``matched_auroc`` is the AUROC of the shifted steps against the same steps of
    those unshifted episodes (:func:`matched_negatives`), free of the time-in-episode confound.
    """
    stats = aggregate_scores(scores, transitions, calibration.aggregate)
    labels = np.asarray(transitions.shifted, dtype=bool)
    alarms = first_alarms(scores, transitions, calibration)
    shifts = shift_steps(transitions)
    false = (alarms >= 0) & ((shifts < 0) | (alarms < shifts))
    detected = (alarms >= 0) & (shifts >= 0) & (alarms >= shifts)
    delays = (alarms - shifts)[detected]
    n_shifted_episodes = int((shifts >= 0).sum())
    slices = transitions.episode_slices()
    traces = [[float(f"{v:.6g}") for v in stats[s]] for s in slices[:TRACES]]
    matched = None
    if nominal is not None:
        negatives = matched_negatives(aggregate_scores(nominal_scores, nominal, calibration.aggregate), nominal,
                                      shifts, [s.stop - s.start for s in slices])
        positives = stats[labels]
        both = np.concatenate([positives, negatives])
        y = np.concatenate([np.ones(len(positives), bool), np.zeros(len(negatives), bool)])
        matched = _finite_or_none(auroc(both, y))
    return dict(
        matched_auroc=matched,
        auroc=_finite_or_none(auroc(stats, labels)),
        average_precision=_finite_or_none(average_precision(stats, labels)),
        fpr_at_95tpr=_finite_or_none(fpr_at_tpr(stats, labels, 0.95)),
        threshold=float(calibration.threshold),
        false_alarm_rate=float(false.mean()) if len(false) else None,
        detection_rate=float(detected.sum() / n_shifted_episodes) if n_shifted_episodes else None,
        median_delay=float(np.median(delays)) if len(delays) else None,
        mean_delay=float(np.mean(delays)) if len(delays) else None,
        n_episodes=len(alarms), n_steps=len(labels), n_shifted=int(labels.sum()),
        info={"shift_steps": shifts.tolist(), "first_alarms": alarms.tolist(), "delays": delays.tolist(),
              "traces": traces, "calibration_n": calibration.n, "per": calibration.per,
              "false_alarm_rate_target": calibration.alpha},
    )


# -- units -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PassiveUnit(UnitCells):
    """One passive detector, one seed, some cells: the unit of scheduling of a passive sweep.

    Attributes:
        sweep_id: The sweep's identity.
        task_id: The sweep's task identity.
        env_id: Gymnasium id of the env.
        env_kwargs: Extra ``gym.make`` arguments of every env.
        policy: The acting policy.
        episodes: Episode counts, length, shift steps.
        alarm: The false-alarm rate of the thresholds.
        aggregates: The sweep's aggregates (a cell names one by its label).
        detector: The detector.
        seed: The run seed.
        cells: ``(factor, shift, shift_value, aggregate label)``, in the order they are computed.
        unit_id: The unit's number within the run.
    """

    #: The unit's protocol (:mod:`~galilai_detect.bench.passive_protocol`).
    protocol: ClassVar[str] = "passive"

    sweep_id: str
    task_id: str
    env_id: str
    env_kwargs: Mapping[str, Any]
    policy: PolicySpec
    episodes: EpisodeSpec
    alarm: AlarmSpec
    aggregates: tuple[AggregateSpec, ...]
    detector: DetectorSpec
    seed: int
    cells: tuple[PassiveCell, ...]
    unit_id: int = 0

    def cell_row(self, cell: PassiveCell, **outcome: Any) -> PassiveRow:
        """The row of ``cell``: the unit's and the cell's identity, and ``outcome`` (the other fields)."""
        factor, shift, value, aggregate = cell
        spec = self.detector
        return PassiveRow(task_id=self.task_id, sweep_id=self.sweep_id, detector=spec.key,
                          detector_config=spec.config_id(), detector_name=spec.name, seed=self.seed, factor=factor,
                          shift=shift, shift_value=value, aggregate=aggregate,
                          cell_seed=shift_seed(self.seed, factor, value), **outcome)

    def make_env(self, do: Mapping[str, float] | None = None) -> gym.Env:
        """The nominal env, or, given ``do``, one shifted by it at a step of ``episodes.shift_step``."""
        env = gym.make(self.env_id, **self.env_kwargs)
        if do is None:
            return env
        try:
            return ScheduledIntervention(env, do, at_step=self.episodes.shift_step)
        except BaseException:
            env.close()
            raise


@dataclass
class _Fitted:
    """A unit's fitted detector, its thresholds per aggregate, and what its rows record."""

    detector: Any = None
    params: Any = None
    calibration_scores: np.ndarray | None = None
    calibration_transitions: Transitions | None = None
    thresholds: dict[str, AlarmThreshold] = field(default_factory=dict)
    fit_time: float = 0.0
    calibration_time: float = 0.0
    started_at: str = ""
    error: str | None = None
    traceback: str | None = None


def _fit(unit: PassiveUnit, policy: Any) -> _Fitted:
    out = _Fitted(params=dict(unit.detector.params), started_at=utc_now())
    t0 = time.perf_counter()
    env = None
    phase = "fit"
    try:
        spec = unit.detector
        cls = resolve_passive_detector_class(spec.name)  # imported before the globals are seeded
        params = dict(spec.params)
        if "seed" not in params:
            params["seed"] = detector_seed(unit.seed)
        seed_globals(globals_seed(unit.seed))
        detector = make_passive_detector(cls, params)
        getter = getattr(detector, "get_params", None)
        out.params = to_jsonable(getter() if callable(getter) else params, default=repr)
        ep = unit.episodes
        env = unit.make_env()
        train = _collect(env, policy, ep.train, train_seed(unit.seed), ep.steps)
        result = detector.fit(train)
        out.detector = detector if result is None else result
        out.fit_time = time.perf_counter() - t0
        phase, t1 = "calibration", time.perf_counter()
        cal = _collect(env, policy, ep.calibration, calibration_seed(unit.seed), ep.steps)
        out.calibration_scores = np.asarray(out.detector.score(cal), dtype=np.float64)
        out.calibration_transitions = cal
        for label in dict.fromkeys(c[3] for c in unit.cells):
            out.thresholds[label] = _threshold(unit, out, label)
        out.calibration_time = time.perf_counter() - t1
    except Exception as e:
        out.detector = None
        out.error, out.traceback = f"{phase} failed: {type(e).__name__}: {e}", traceback.format_exc()
        out.fit_time = out.fit_time or time.perf_counter() - t0
    finally:
        if env is not None:
            env.close()
    return out


def _threshold(unit: PassiveUnit, fitted: _Fitted, label: str) -> AlarmThreshold:
    aggregate = next(a for a in unit.aggregates if a.label == label)
    assert fitted.calibration_transitions is not None
    return calibrate_scores(fitted.calibration_scores, fitted.calibration_transitions,
                            alpha=unit.alarm.false_alarm_rate, per=unit.alarm.per,  # type: ignore[arg-type]
                            aggregate=aggregate.build())


def run_passive_unit(unit: PassiveUnit) -> Iterator[PassiveRow]:
    """Fit once, then yield one row per cell, in the unit's order.

    A failure is caught: a fit or calibration that raises makes every cell an ``error`` row, a
    cell that raises (its episodes or its scoring) that cell's, each with the traceback.
    """
    common = dict(versions=package_versions(), worker=worker_id())
    try:
        policy = make_policy(unit.policy)
        fitted = _fit(unit, policy)
    except Exception as e:
        fitted = _Fitted(params=dict(unit.detector.params), started_at=utc_now(),
                         error=f"policy failed: {type(e).__name__}: {e}", traceback=traceback.format_exc())
    tested: tuple[tuple[str, float], Transitions, np.ndarray, float, float] | None = None
    for cell in unit.cells:
        t = time.perf_counter()
        timing = dict(fit_time=fitted.fit_time, calibration_time=fitted.calibration_time or None)
        if fitted.error is not None:
            yield unit.cell_row(cell, status=RowStatus.ERROR, error=fitted.error, traceback=fitted.traceback,
                                params=fitted.params, wall_time=time.perf_counter() - t,
                                started_at=fitted.started_at, finished_at=utc_now(), **timing, **common)
            continue
        started = utc_now()
        factor, _, value, label = cell
        try:
            if tested is None or tested[0] != (factor, value):
                tested = None  # a failure below must not leave the previous cell's episodes in place
                t_collect = time.perf_counter()
                env = unit.make_env({factor: value})
                try:
                    test = _collect(env, policy, unit.episodes.test, shift_seed(unit.seed, factor, value),
                                    unit.episodes.steps)
                finally:
                    env.close()
                collect_time = time.perf_counter() - t_collect
                t_score = time.perf_counter()
                # the detector sees the transitions, never their labels
                unlabelled = Transitions(test.obs, test.actions, test.next_obs, test.episode, test.step)
                scores = np.asarray(fitted.detector.score(unlabelled), dtype=np.float64)
                tested = ((factor, value), test, scores, collect_time, time.perf_counter() - t_score)
            _, test, scores, collect_time, score_time = tested
            outcome = cell_metrics(scores, test, fitted.thresholds[label], fitted.calibration_scores,
                                   fitted.calibration_transitions)
            row = unit.cell_row(cell, status=RowStatus.OK, collect_time=collect_time, score_time=score_time,
                                params=fitted.params, **outcome, **timing, **common,
                                wall_time=time.perf_counter() - t, started_at=started, finished_at=utc_now())
        except Exception as e:
            row = unit.cell_row(cell, status=RowStatus.ERROR, error=f"{type(e).__name__}: {e}",
                                traceback=traceback.format_exc(), params=fitted.params, **timing, **common,
                                wall_time=time.perf_counter() - t, started_at=started, finished_at=utc_now())
        yield row
