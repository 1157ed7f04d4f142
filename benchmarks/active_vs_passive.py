"""Active probing (GalilAI) next to passive monitoring (PEDM-style), on the same robots and shifts.

Both kinds get the same training distribution and the same test shifts:

* **Training distribution.** Every factor nominal except a *seen* one that neither kind is
  tested on, the actuated joints' ``damping``, drawn in [0.8, 1.2] (:data:`SEEN`). GalilAI is
  fitted on its :class:`~galilai_envs.TaskDistribution` (9 grid envs, probes drawn off the grid
  for its calibrated verdict); the passive detector is fitted and calibrated on episodes whose
  damping is drawn at every reset (``gym.make(..., randomize=SEEN)``).
* **Shifts.** Those of the shipped passive sweeps (``<robot>-passive``): mass x1.1 / x1.5,
  gravity x1.1 / x1.5, friction x0.9 / x0.5, on top of an in-distribution damping drawn per test
  env (active: from the start) or per test episode (passive: injected at a random step by
  :class:`~galilai_envs.ScheduledIntervention`).
* **False alarms at the same level**, ``alpha`` = 5%: GalilAI's conformal verdict per test env;
  the passive alarm's threshold per episode, calibrated on held-out in-distribution episodes
  with the training-conditional guarantee of GalilAI's default (``delta`` = 0.1).
  Each false-alarm rate is measured on fresh in-distribution envs / episodes.
* **Cost.** GalilAI: simulator steps in copies (rollout frames x frame skip, counted from the
  rollouts it asks for) and wall time, once for the fit and per detection, all before the policy
  acts. Passive: steps of real deployment from the shift to the alarm, and the monitor's cost on
  every step (monitored vs bare step time, measured side by side).

Writes ``rows.json``, ``rows.csv`` and PNG plots into ``--out`` (default
``docs/results/active-vs-passive/quick`` or ``.../full``) and prints the table with the load average.

    python benchmarks/active_vs_passive.py --quick          # reduced search, fewer episodes (minutes)
    python benchmarks/active_vs_passive.py                  # the paper's 20 x 20 search
    python benchmarks/active_vs_passive.py --train 50 --hidden 200 200 --out DIR   # PEDM's own size, as before
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import os
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from _timing import policy_step_time  # benchmarks/, the script's own directory

import galilai_envs  # noqa: F401  (registers the GalilAI ids)
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.backends import MujocoBackend, ProcessPoolBackend, StepLoopBackend
from galilai_detect.bench.passive_work import cell_metrics
from galilai_detect.bench.sweep import resolve_sweep
from galilai_detect.conformal import fewest_probes
from galilai_detect.passive import (
    CUSUM,
    OODMonitorWrapper,
    Raw,
    Transitions,
    WindowMean,
    calibrate_scores,
    collect_transitions,
    first_alarms,
    make_policy,
)
from galilai_detect.passive.calibration import aggregate_scores
from galilai_detect.registry import make_passive_detector
from galilai_envs import ScheduledIntervention, TaskDistribution

#: The robots compared, by the shipped passive sweep whose shifts and env arguments they take.
ROBOTS = {"hopper": "GalilAI/Hopper-v0", "walker2d": "GalilAI/Walker2d-v0", "halfcheetah": "GalilAI/HalfCheetah-v0"}
#: The seen factor of the training distribution, tested by neither kind.
SEEN = {"damping": (0.8, 1.2)}
#: The passive detector compared: PEDM-style, scored by its normalised one-step prediction error.
PASSIVE_DETECTOR = ("pedm", {"score": "error"})


@dataclass(frozen=True)
class Config:
    """Sizes of one comparison run.

    Attributes:
        n_plans: GalilAI's CEM plans per iteration (the paper: 20).
        n_iterations: GalilAI's CEM iterations (the paper: 20).
        n_test_envs: Shifted test envs per (factor, size), active side.
        n_null_envs: In-distribution test envs, active side (its false-alarm rate).
        train: Passive training episodes.
        calibration: Passive calibration episodes (a 5% rate per episode needs >= 19).
        drift: Held-out in-distribution episodes that set CUSUM's drift.
        test: Shifted test episodes per (factor, size), passive side.
        null: Fresh in-distribution episodes, passive side (its false-alarm rate).
        steps: Steps per passive episode.
        shift_step: The passive shift's step, drawn uniformly in this inclusive range.
        alpha: The false-alarm level of both kinds (per test env / per episode).
        delta: The passive threshold's training-conditional guarantee (as GalilAI's default): with
            probability ``1 - delta`` over the calibration episodes its rate is at most ``alpha``
            (``None``: on average over them). Needs >= 45 calibration episodes at 5%.
        detector_params: Passive detector keyword arguments on top of :data:`PASSIVE_DETECTOR`'s.
        window: The window of the passive window-mean aggregate.
        overhead_steps: Steps per round of the monitor-overhead measurement (0: skip it).
        n_probes: GalilAI's calibration probes (``None``: its default, 158 at alpha 5% under the
            conditional guarantee, 99 under the marginal one).
        guarantee: GalilAI's guarantee (``"marginal"``: as the published runs were made).
        policy: The policy acting in the passive episodes, a :mod:`galilai_detect.passive.policies`
            name: ``"reference"`` (the robot's shipped PPO policy, with action noise 0.1) or
            ``"standing"`` (the PD controller of earlier runs).
    """

    n_plans: int = 20
    n_iterations: int = 20
    n_test_envs: int = 20
    n_null_envs: int = 100
    train: int = 50
    calibration: int = 199
    drift: int = 10
    test: int = 50
    null: int = 100
    steps: int = 300
    shift_step: tuple[int, int] = (30, 200)
    alpha: float = 0.05
    delta: float | None = 0.1
    detector_params: Mapping[str, Any] = field(default_factory=dict)
    window: int = 10
    overhead_steps: int = 500
    n_probes: int | None = None
    guarantee: str = "conditional"
    policy: str = "reference"

    def __post_init__(self) -> None:
        for name in ("n_plans", "n_iterations", "n_test_envs", "n_null_envs", "train", "calibration", "drift",
                     "test", "null", "steps", "window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha!r}")
        if self.delta is not None and self.calibration < fewest_probes(self.alpha, self.delta):
            raise ValueError(f"calibration: the passive threshold at alpha={self.alpha} with delta={self.delta} needs "
                             f">= {fewest_probes(self.alpha, self.delta)} episodes, got {self.calibration} "
                             "(or delta=None: the rate on average over calibration draws)")
        low, high = self.shift_step
        if not 1 <= low <= high < self.steps:
            raise ValueError(f"shift_step {self.shift_step} must satisfy 1 <= low <= high < steps ({self.steps})")


#: ``--quick``: a reduced search (8 plans x 3 iterations) and fewer, shorter episodes.
QUICK = Config(n_plans=8, n_iterations=3, n_test_envs=10, n_null_envs=20, train=30, calibration=45, drift=5,
               test=20, null=20, steps=200, shift_step=(30, 150), overhead_steps=300)
#: The full run: the paper's 20 x 20 search, and the larger passive monitor (200 training episodes, three
#: layers of 400: what HalfCheetah's gravity shifts needed, ``passive_levers.py``); ``--train 50 --hidden 200 200``
#: is PEDM's own size, the monitor of the runs before.
FULL = Config(train=200, detector_params={"hidden_sizes": (400, 400, 400)})


def load() -> float:
    """The 1-minute load average."""
    return os.getloadavg()[0]


def shifts(robot: str) -> dict[tuple[str, str], float]:
    """``(factor, size) -> shifted value`` of the shipped ``<robot>-passive`` sweep."""
    return resolve_sweep(f"{robot}-passive").shift_values()


def env_kwargs(robot: str) -> dict[str, Any]:
    """The shipped passive sweep's ``gym.make`` arguments (no early termination where the robot has it)."""
    return dict(resolve_sweep(f"{robot}-passive").env_kwargs)


# -- counting the simulator steps GalilAI spends -----------------------------------------------------
@dataclass
class StepCount:
    """Env steps (frames) the experiment backends ran, summed over the copies."""

    frames: int = 0
    rollouts: int = 0


@contextlib.contextmanager
def counting_rollouts() -> Iterator[StepCount]:
    """Count every experiment rollout while the block runs: plans x frames x copies per call.

    The backends are wrapped, not changed: each call is passed through and its size added up.
    """
    count = StepCount()
    originals = {cls: cls.rollout for cls in (MujocoBackend, ProcessPoolBackend, StepLoopBackend)}

    def wrap(method: Any) -> Any:
        def rollout(self: Any, actions: np.ndarray) -> Any:
            plans, frames = np.shape(actions)[:2]
            count.frames += int(plans * frames * self.n_envs)
            count.rollouts += 1
            return method(self, actions)
        return rollout

    try:
        for cls, method in originals.items():
            cls.rollout = wrap(method)  # type: ignore[method-assign]
        yield count
    finally:
        for cls, method in originals.items():
            cls.rollout = method  # type: ignore[method-assign]


def frame_skip(env_id: str) -> int:
    """MuJoCo steps per env step."""
    env = gym.make(env_id)
    try:
        return int(getattr(env.unwrapped, "frame_skip", 1))
    finally:
        env.close()


# -- the active side ---------------------------------------------------------------------------------
def draw_seen(n: int, seed: int) -> list[dict[str, float]]:
    """``n`` in-distribution values of the seen factor(s), uniform in their ranges."""
    rng = np.random.default_rng([seed, 0xAC7])
    return [{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in SEEN.items()} for _ in range(n)]


def active_side(robot: str, config: Config, seed: int = 0) -> dict[str, Any]:
    """Fit GalilAI (calibrated verdict) on the training distribution, then detect on test envs.

    Returns ``{"fit": {...cost...}, "null": {...}, "cells": {(factor, size): {...}}}``: per cell
    the share of shifted test envs flagged, their p-values and statistics, and the cost per
    detection; ``null`` the same on in-distribution test envs (the false-alarm rate per env).
    """
    env_id = ROBOTS[robot]
    skip = frame_skip(env_id)
    dist = TaskDistribution(env_id, SEEN)
    detector = GalilAIDetector(search=CEMConfig(n_plans=config.n_plans, n_iterations=config.n_iterations),
                               alpha=config.alpha, n_probes=config.n_probes, guarantee=config.guarantee,
                               n_check=0, progress=False)
    t = time.perf_counter()
    with counting_rollouts() as fit_count:
        detector.fit(dist, seed=seed)
    fit = {"wall_time": time.perf_counter() - t, "env_steps": fit_count.frames,
           "sim_steps": fit_count.frames * skip, "probes": detector.probe_count, "load": load()}

    def detect_all(points: Sequence[Mapping[str, float]]) -> dict[str, Any]:
        flagged, p_values, stats, times, frames = [], [], [], [], []
        for point in points:
            env = gym.make(env_id, do=dict(point))
            try:
                t0 = time.perf_counter()
                with counting_rollouts() as count:
                    d = detector.detect(env)
                times.append(time.perf_counter() - t0)
            finally:
                env.close()
            frames.append(count.frames)
            flagged.append(bool(d.is_ootd))
            p_values.append(d.info["p_value"])
            stats.append(float(d.score))
        return {"rate": float(np.mean(flagged)), "n": len(points), "p_values": p_values, "statistics": stats,
                "wall_time": float(np.median(times)), "env_steps": int(np.median(frames)),
                "sim_steps": int(np.median(frames)) * skip}

    null = detect_all(draw_seen(config.n_null_envs, seed))
    cells = {}
    for (factor, size), value in shifts(robot).items():
        points = [{**p, factor: value} for p in draw_seen(config.n_test_envs, seed + 1)]
        cells[(factor, size)] = {"value": value, **detect_all(points)}
    views = detector.fitted.views
    experiment = detector.experiment
    return {"fit": fit, "null": null, "cells": cells, "frame_skip": skip,
            # what one detection rolls out: the learned experiment and the views, in the test env alone
            "plans_per_detection": 1 + (0 if views is None else len(views.plans)),
            "frames_per_plan": int(experiment.plan.shape[0] * experiment.hold)}


# -- the passive side --------------------------------------------------------------------------------
def passive_env(robot: str, steps: int, do: Mapping[str, float] | None = None,
                shift_step: tuple[int, int] | None = None) -> gym.Env:
    """The training-distribution env (the seen factor drawn at every reset), shifted by ``do``
    at a step drawn from ``shift_step`` if given."""
    env = gym.make(ROBOTS[robot], randomize=dict(SEEN), max_episode_steps=steps, **env_kwargs(robot))
    if do is None:
        return env
    return ScheduledIntervention(env, dict(do), at_step=shift_step if shift_step is not None else (1, steps - 1))


def collect(env: gym.Env, n: int, seed: int, steps: int, policy: str) -> Transitions:
    """``n`` episodes of the policy called ``policy`` (action noise seeded by ``seed``)."""
    try:
        return collect_transitions(env, make_policy(policy, env, seed=seed), n, seed=seed, max_steps=steps)
    finally:
        env.close()


def unlabelled(t: Transitions) -> Transitions:
    """The transitions as the detector sees them: without the shift labels."""
    return Transitions(t.obs, t.actions, t.next_obs, t.episode, t.step)


def alternated_step_times(robot: str, detectors: Mapping[str, Any], steps: int, policy: str,
                          rounds: int) -> dict[str, list[float]]:
    """Seconds per step (policy included), bare (``"bare"``) and monitored by each detector, one
    of each per round and round by round, so that all of them see the same load."""
    def time_steps(env: gym.Env, seed: int) -> float:
        try:
            return policy_step_time(env, make_policy(policy, env, seed=seed), steps, seed)
        finally:
            env.close()

    times: dict[str, list[float]] = {"bare": [], **{name: [] for name in detectors}}
    for r in range(rounds):
        times["bare"].append(time_steps(passive_env(robot, steps + 1), r))
        for name, detector in detectors.items():  # a threshold never reached: the cost of scoring alone
            times[name].append(time_steps(OODMonitorWrapper(passive_env(robot, steps + 1), detector, 1e300), r))
    return times


def step_overhead(robot: str, detector: Any, steps: int, policy: str, rounds: int = 3) -> dict[str, float]:
    """Bare and monitored step times (policy included), alternated round by round under the same load."""
    times = alternated_step_times(robot, {"monitored": detector}, steps, policy, rounds)
    bare, monitored = times["bare"], times["monitored"]
    b, m = float(np.median(bare)), float(np.median(monitored))
    return {"bare_us": b * 1e6, "monitored_us": m * 1e6,
            "ratio": float(np.median(np.array(monitored) / np.array(bare))), "load": load()}


def passive_side(robot: str, config: Config, seed: int = 0) -> dict[str, Any]:
    """Fit and calibrate the passive detector on training-distribution episodes, then score
    fresh in-distribution episodes and, per (factor, size), episodes shifted at a random step.

    Returns ``{"fit": {...}, "null": {aggregate: rate}, "cells": {(factor, size): {aggregate:
    metrics}}, "overhead": {...}}``; metrics as :func:`~galilai_detect.bench.passive_work.cell_metrics`
    gives them, plus every episode's statistic around its shift (``around``) for the plots.
    """
    steps = config.steps
    name, params = PASSIVE_DETECTOR
    detector = make_passive_detector(name, {**params, "seed": seed, **config.detector_params})
    base = 1000 * seed
    t = time.perf_counter()
    train = collect(passive_env(robot, steps), config.train, base + 1, steps, config.policy)
    cal = collect(passive_env(robot, steps), config.calibration, base + 2, steps, config.policy)
    drift_set = collect(passive_env(robot, steps), config.drift, base + 3, steps, config.policy)
    null = collect(passive_env(robot, steps), config.null, base + 4, steps, config.policy)
    collect_time = time.perf_counter() - t
    t = time.perf_counter()
    detector.fit(train)
    fit = {"wall_time": time.perf_counter() - t, "collect_time": collect_time, "train_steps": len(train),
           "load": load()}
    cal_scores = np.asarray(detector.score(cal), dtype=np.float64)
    drift = float(np.quantile(detector.score(drift_set), 0.9))
    aggregates = {"raw": Raw(), f"window {config.window}": WindowMean(config.window), "CUSUM": CUSUM(drift)}
    calibrations = {a: calibrate_scores(cal_scores, cal, alpha=config.alpha, per="episode", aggregate=agg,
                                     delta=config.delta)
                    for a, agg in aggregates.items()}
    null_scores = detector.score(null)
    null_rates = {a: float((first_alarms(null_scores, null, c) >= 0).mean()) for a, c in calibrations.items()}
    cells: dict[tuple[str, str], dict[str, Any]] = {}
    for i, ((factor, size), value) in enumerate(shifts(robot).items()):
        test = collect(passive_env(robot, steps, {factor: value}, config.shift_step), config.test, base + 10 + i, steps,
                       config.policy)
        t = time.perf_counter()
        scores = np.asarray(detector.score(unlabelled(test)), dtype=np.float64)
        score_time = time.perf_counter() - t
        cells[(factor, size)] = {}
        for a, c in calibrations.items():
            m = cell_metrics(scores, test, c, cal_scores, cal)
            m["info"].pop("traces")  # whole episodes; the statistic around the shift below is what the plots use
            m["around"] = around_shift(aggregate_scores(scores, test, c.aggregate), test, m["info"]["shift_steps"])
            m["score_rate"] = len(test) / score_time if score_time > 0 else None
            m["value"] = value
            cells[(factor, size)][a] = m
    overhead = step_overhead(robot, detector, config.overhead_steps, config.policy) if config.overhead_steps else None
    thresholds = {a: float(c.threshold) for a, c in calibrations.items()}
    return {"fit": fit, "null": null_rates, "cells": cells, "overhead": overhead, "thresholds": thresholds,
            "drift": drift}


def around_shift(stats: np.ndarray, transitions: Transitions, shift_at: Sequence[int], before: int = 20,
                 after: int = 60) -> list[list[float | None]]:
    """Per episode, the statistic from ``before`` steps before its shift to ``after`` steps after
    (``None`` where the episode has no such step)."""
    out = []
    for s, k in zip(transitions.episode_slices(), shift_at, strict=True):
        ep = stats[s]
        row: list[float | None] = []
        for j in range(k - before, k + after):
            row.append(float(f"{ep[j]:.6g}") if k >= 0 and 0 <= j < len(ep) else None)
        out.append(row)
    return out


# -- rows, files, table, plots ------------------------------------------------------------------------
def rows(robot: str, active: Mapping[str, Any], passive: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The table's rows: one per (factor, size, method), plain data."""
    out = []
    for (factor, size), a in active["cells"].items():
        out.append({
            "robot": robot, "factor": factor, "size": size, "value": a["value"], "method": "GalilAI",
            "detection_rate": a["rate"], "false_alarm_rate": active["null"]["rate"], "false_alarm_per": "test env",
            "n_test": a["n"], "n_null": active["null"]["n"],
            "median_delay_steps": 0, "deployment_steps_to_alarm": 0,
            "fit_sim_steps": active["fit"]["sim_steps"], "fit_wall_time_s": active["fit"]["wall_time"],
            "detect_sim_steps": a["sim_steps"], "detect_wall_time_s": a["wall_time"],
            "auroc": None, "matched_auroc": None, "per_step_overhead": None, "delays": [],
        })
        for agg, m in passive["cells"][(factor, size)].items():
            overhead = passive["overhead"]
            out.append({
                "robot": robot, "factor": factor, "size": size, "value": m["value"], "method": f"PEDM-error, {agg}",
                "detection_rate": m["detection_rate"], "false_alarm_rate": passive["null"][agg],
                "false_alarm_per": "episode", "pre_shift_alarm_rate": m["false_alarm_rate"],
                "n_test": m["n_episodes"], "n_null": None,
                "median_delay_steps": m["median_delay"], "deployment_steps_to_alarm": m["median_delay"],
                "fit_sim_steps": None, "fit_wall_time_s": passive["fit"]["wall_time"],
                "detect_sim_steps": None, "detect_wall_time_s": None,
                "auroc": m["auroc"], "matched_auroc": m["matched_auroc"],
                "per_step_overhead": overhead["ratio"] if overhead else None,
                "delays": m["info"]["delays"],
            })
    return out


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def table(all_rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of the rows."""
    head = ("| robot | factor | size | method | detected | false alarms | median delay (steps) | cost before "
            "deployment (sim steps) | AUROC |")
    lines = [head, "|" + " --- |" * 9]
    for r in all_rows:
        cost = (f"{r['fit_sim_steps']:,} fit + {r['detect_sim_steps']:,} per test" if r["method"] == "GalilAI"
                else "0")
        delay = "before deployment" if r["method"] == "GalilAI" else _fmt(r["median_delay_steps"], 0)
        lines.append(f"| {r['robot']} | {r['factor']} | {r['size']} | {r['method']} | {_fmt(r['detection_rate'])} | "
                     f"{_fmt(r['false_alarm_rate'])} per {r['false_alarm_per']} | {delay} | {cost} | "
                     f"{_fmt(r['auroc'], 3)} |")
    return "\n".join(lines)


def summary_table(all_rows: Sequence[Mapping[str, Any]]) -> str:
    """One Markdown row per (robot, factor, size): GalilAI's detections and false alarms, then per
    passive aggregate its detections, false alarms and median delay (the page's main table)."""
    cells: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in all_rows:
        cells.setdefault((r["robot"], r["factor"], r["size"]), []).append(r)
    passive = list(dict.fromkeys(r["method"] for r in all_rows if r["method"] != "GalilAI"))
    head = "| robot | shift | GalilAI: detected / false alarms | " + " | ".join(
        f"{m.removeprefix('PEDM-error, ')}: detected / false alarms / median delay" for m in passive) + " | per-step AUROC (raw) |"
    lines = [head, "|" + " --- |" * (4 + len(passive))]
    for (robot, factor, size), group in cells.items():
        by = {r["method"]: r for r in group}
        g = by["GalilAI"]
        value = g["value"]
        parts = [f"{_fmt(by[m]['detection_rate'])} / {_fmt(by[m]['false_alarm_rate'])} / "
                 f"{_fmt(by[m]['median_delay_steps'], 0)}" for m in passive]
        lines.append(f"| {robot} | {factor} {size} ({value:.4g}) | {_fmt(g['detection_rate'])} / "
                     f"{_fmt(g['false_alarm_rate'])} | " + " | ".join(parts) + f" | {_fmt(by[passive[0]]['auroc'], 3)} |")
    return "\n".join(lines)


def cost_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One Markdown row per robot: what each kind costs."""
    lines = ["| robot | GalilAI fit: sim steps / wall time | GalilAI per test env: sim steps / wall time | "
             "passive fit: training transitions / wall time | passive per deployed step: monitored / bare step time |",
             "|" + " --- |" * 5]
    for robot, res in results.items():
        a, p = res["active"], res["passive"]
        det = next(iter(a["cells"].values()))
        o = p["overhead"]
        step = f"x{o['ratio']:.2f} ({o['bare_us']:.0f} -> {o['monitored_us']:.0f} us)" if o else "-"
        lines.append(f"| {robot} | {a['fit']['sim_steps']:,} / {a['fit']['wall_time']:.1f} s | "
                     f"{det['sim_steps']:,} / {det['wall_time'] * 1e3:.0f} ms | "
                     f"{p['fit']['train_steps']:,} / {p['fit']['wall_time']:.1f} s | {step} |")
    return "\n".join(lines)


def write(out: Path, all_rows: list[dict[str, Any]], meta: Mapping[str, Any]) -> None:
    """``rows.json`` (rows and run details) and ``rows.csv`` (rows without per-episode lists)."""
    out.mkdir(parents=True, exist_ok=True)
    # compact: the details hold every episode's statistic around its shift
    (out / "rows.json").write_text(json.dumps({"meta": meta, "rows": all_rows}, separators=(",", ":"), default=float) + "\n")
    keys = [k for k in all_rows[0] if k != "delays"] if all_rows else []
    keys += sorted({k for r in all_rows for k in r} - set(keys) - {"delays"})
    with (out / "rows.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(all_rows)


def plot(out: Path, results: Mapping[str, Mapping[str, Any]], aggregate: str) -> list[Path]:
    """The page's figures: passive delay distributions, passive statistic around the shift,
    GalilAI's p-values per cell. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = list(results)
    cells = list(next(iter(results.values()))["active"]["cells"])
    files = []

    # 1. passive: delay distribution per cell (undetected episodes shown at the right end)
    fig, axes = plt.subplots(1, len(robots), figsize=(5.6 * len(robots), 3.8), squeeze=False, sharey=True)
    for ax, robot in zip(axes[0], robots, strict=True):
        passive = results[robot]["passive"]
        data, labels = [], []
        for cell in cells:
            m = passive["cells"][cell][aggregate]
            data.append(m["info"]["delays"] or [np.nan])
            labels.append(f"{cell[0]}\n{cell[1]}\nmissed {1 - (m['detection_rate'] or 0.0):.0%}")
        ax.boxplot(data, tick_labels=labels, showfliers=True)
        ax.set_yscale("symlog", linthresh=10)
        ax.set_title(f"{robot}: passive ({aggregate})")
        ax.tick_params(axis="x", labelsize=7)
    axes[0][0].set_ylabel("steps from the shift to the alarm")
    fig.tight_layout()
    files.append(out / "delays.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    # 2. passive: the alarm statistic around the shift, the threshold dashed
    fig, axes = plt.subplots(len(robots), 3, figsize=(12, 2.8 * len(robots)), squeeze=False)
    for i, robot in enumerate(robots):
        passive = results[robot]["passive"]
        threshold = passive["thresholds"][aggregate]
        for j, factor in enumerate(dict.fromkeys(c[0] for c in cells)):
            ax = axes[i][j]
            for size, color in (("minor", "tab:orange"), ("severe", "tab:red")):
                around = np.array(passive["cells"][(factor, size)][aggregate]["around"], dtype=float)
                x = np.arange(around.shape[1]) - 20
                for k, trace in enumerate(around[:5]):
                    ax.plot(x, trace, color=color, alpha=0.35, lw=0.8, label=size if k == 0 else None)
                with warnings.catch_warnings():  # a step no episode reaches has no median: left blank
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ax.plot(x, np.nanmedian(around, axis=0), color=color, lw=2)
            ax.axvline(0, color="k", lw=0.8)
            ax.axhline(threshold, color="k", ls="--", lw=0.8, label="threshold")
            ax.set_yscale("symlog", linthresh=max(threshold, 1e-9) / 10)  # CUSUM sits at 0 until evidence builds
            ax.set_ylim(bottom=0)
            ax.set_title(f"{robot}, {factor}", fontsize=9)
            if i == len(robots) - 1:
                ax.set_xlabel("steps from the shift")
            if j == 0:
                ax.set_ylabel(f"PEDM error, {aggregate}")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "traces.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    # 3. active: GalilAI's p-values, in-distribution test envs and every shift, alpha dashed
    fig, axes = plt.subplots(1, len(robots), figsize=(4.2 * len(robots), 3.6), squeeze=False, sharey=True)
    for ax, robot in zip(axes[0], robots, strict=True):
        active = results[robot]["active"]
        groups = [active["null"]["p_values"]] + [active["cells"][c]["p_values"] for c in cells]
        labels = ["in dist."] + [f"{c[0]}\n{c[1]}" for c in cells]
        for j, g in enumerate(groups):
            jitter = np.random.default_rng(j).uniform(-0.15, 0.15, len(g))
            ax.scatter(np.full(len(g), j) + jitter, g, s=8, alpha=0.6)
        ax.axhline(results[robot]["alpha"], color="k", ls="--", lw=0.8)
        ax.set_xticks(range(len(groups)), labels, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(f"{robot}: GalilAI p-values")
    axes[0][0].set_ylabel("conformal p-value (flagged below the line)")
    fig.tight_layout()
    files.append(out / "active-p-values.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def jsonable_result(r: Mapping[str, Any]) -> dict[str, Any]:
    """A side's result with its ``(factor, size)`` keys as ``"factor/size"`` strings."""
    out = dict(r)
    out["cells"] = {f"{f}/{s}": v for (f, s), v in r["cells"].items()}
    return out


def load_results(path: Path) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """The rows and the per-robot results (as :func:`plot` takes them) of a ``rows.json``."""
    data = json.loads(Path(path).read_text())
    results = {}
    for robot, res in data["meta"]["details"].items():
        results[robot] = dict(res)
        for side in ("active", "passive"):
            results[robot][side] = {**res[side], "cells": {tuple(k.split("/")): v for k, v in res[side]["cells"].items()}}
    return data["rows"], results


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a reduced search (8 x 3) and fewer episodes")
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="reference",
                        help="the passive episodes' policy: reference (shipped PPO) or standing (PD controller)")
    parser.add_argument("--aggregate", default="CUSUM", help="the passive aggregate the plots show")
    parser.add_argument("--out", type=Path, default=None,
                        help="default docs/results/active-vs-passive/quick (with --quick) or .../full")
    parser.add_argument("--replot", action="store_true", help="redraw the figures and tables of --out's rows.json")
    parser.add_argument("--null", type=int, default=None,
                        help="fresh in-distribution passive episodes for the false-alarm rate (default 100; quick 20)")
    parser.add_argument("--train", type=int, default=None,
                        help="passive training episodes (default 200; quick 30; PEDM's own size of earlier runs: 50)")
    parser.add_argument("--hidden", type=int, nargs="+", default=None,
                        help="the passive model's hidden layer sizes (default 400 400 400; quick and PEDM's own: 200 200)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = Path("docs/results/active-vs-passive") / ("quick" if args.quick else "full")
    if args.replot:
        saved_rows, saved = load_results(args.out / "rows.json")
        plot(args.out, saved, args.aggregate)
        print(f"{summary_table(saved_rows)}\n\n{cost_table(saved)}")
        return
    config = dataclasses.replace(QUICK if args.quick else FULL, policy=args.policy)
    if args.null is not None:
        config = dataclasses.replace(config, null=args.null)
    if args.train is not None:
        config = dataclasses.replace(config, train=args.train)
    if args.hidden is not None:
        config = dataclasses.replace(config, detector_params={**config.detector_params,
                                                              "hidden_sizes": tuple(args.hidden)})
    import torch

    torch.set_num_threads(1)
    print(f"load average {load():.2f}, cores {os.cpu_count()}, {'quick' if args.quick else 'full'} run: "
          f"{dataclasses.asdict(config)}")
    started = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    all_rows: list[dict[str, Any]] = []
    for robot in args.robots:
        t = time.perf_counter()
        active = active_side(robot, config, args.seed)
        print(f"{robot}: GalilAI fitted in {active['fit']['wall_time']:.1f} s "
              f"({active['fit']['sim_steps']:,} simulator steps), load average {load():.2f}")
        passive = passive_side(robot, config, args.seed)
        o = passive["overhead"]
        print(f"{robot}: PEDM fitted in {passive['fit']['wall_time']:.1f} s on {passive['fit']['train_steps']:,} "
              f"transitions; monitored step x{o['ratio']:.2f} of the bare step ({o['bare_us']:.0f} -> "
              f"{o['monitored_us']:.0f} us), load average {o['load']:.2f}" if o else "")
        results[robot] = {"active": active, "passive": passive, "alpha": config.alpha}
        all_rows += rows(robot, active, passive)
        print(f"{robot} done in {time.perf_counter() - t:.0f} s, load average {load():.2f}")
    meta = {"quick": args.quick, "config": dataclasses.asdict(config), "seed": args.seed, "seen": SEEN,
            "passive_detector": PASSIVE_DETECTOR, "wall_time_s": time.perf_counter() - started, "load_end": load(),
            "details": {r: {k: jsonable_result(v) if k in ("active", "passive") else v for k, v in res.items()}
                        for r, res in results.items()}}
    write(args.out, all_rows, meta)
    files = plot(args.out, results, args.aggregate)
    print()
    print(table(all_rows))
    print(f"\n{summary_table(all_rows)}\n\n{cost_table(results)}\n(load average {load():.2f})")
    print(f"\nwrote {args.out / 'rows.json'}, {args.out / 'rows.csv'}, " + ", ".join(str(f) for f in files))
    print(f"total {time.perf_counter() - started:.0f} s; load average {load():.2f} ({os.getloadavg()})")


if __name__ == "__main__":
    main()
