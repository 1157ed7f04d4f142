"""Where to put the training envs: evenly in what the experiments see, not only in the factor.

The paper fits on 9 evenly spaced values of the seen factor. A factor's effect is rarely even:
Walker2d at a fifth of its mass moves far more between neighbouring masses than at twice it, so
in-distribution envs at the light end lie far from the segments between training envs, score
high, and set the one threshold for the whole range (false positives gather there and small
shifts hide there). :func:`outcome_axes` places the values so that neighbouring training envs
are closer where the outcome moves fast: it starts from the ends and the middle and splits, one
at a time, the interval with the largest share of the outcome's length (the distance between its
two ends' trajectories under a few random experiments, over the sum of those distances) or of
the range, whichever is larger; an interval a quarter of the even spacing wide is not split
again (a contact that starts in it makes a jump no split removes). It reads trajectories only, as
the detector does; the values are the distribution's own.

Two distances between trajectories, by name (:data:`PLACEMENTS`):

| `placement` | the distance between two envs' outcomes | |
|---|---|---|
| `"outcome_iqm"` | the interquartile mean over the experiments of each one's distance | the calibrated default: follows what most experiments see |
| `"outcome"` | one distance over all the experiments' trajectories together | the previous default, kept by name (the results published before the change were made with it) |

On a robot that falls, one experiment under which one end of an interval falls and the other does
not outweighs all the others in the one distance, so where the values gathered depended on which
few random experiments were drawn: Walker2d's mass, one fit in eight left its lightest interval
unsplit (0.20-0.26 of a range 0.2-2.0) and missed gravity shifts there. The interquartile mean
drops a quarter of the experiments on each side, as the default statistic reads its views.

With several seen factors, each factor's values are placed with the others at the middle of
their ranges; the grid is their product.
"""

from __future__ import annotations


import numpy as np

from galilai_detect.backends import ExperimentBackend
from galilai_detect.galilai.planner import expand_plan
from galilai_detect.galilai.statistics import interquartile_mean
from galilai_envs.distribution import TaskDistribution

__all__ = ["PLACEMENTS", "PLACEMENT_PLANS", "outcome_axes", "even_axes"]

#: ``placement=`` values: evenly in the factor (the paper's), or evenly in outcome (by the
#: interquartile mean over experiments of their distances, or by one distance over all of them).
PLACEMENTS = ("even", "outcome_iqm", "outcome")
#: Random experiments the outcome placement compares trajectories under.
PLACEMENT_PLANS = 8
_START = 3  # values the placement starts from (ends and middle)


def even_axes(dist: TaskDistribution, n: int) -> dict[str, list[float]]:
    """``n`` evenly spaced values per seen factor (:meth:`TaskDistribution.grid`'s)."""
    return {k: np.linspace(lo, hi, n).round(10).tolist() for k, (lo, hi) in dist.seen.items()}


def outcome_axes(dist: TaskDistribution, n: int, backend_cls: type[ExperimentBackend], rng: np.random.Generator,
                 n_actions: int, hold: int, n_threads: int | None = None,
                 robust: bool = True) -> dict[str, list[float]]:
    """``n`` values per seen factor, spaced evenly in the outcome of :data:`PLACEMENT_PLANS`
    random plans (``n_actions`` actions held ``hold`` frames, drawn from ``rng``); the distance
    between two envs' outcomes is the interquartile mean over plans of each plan's distance
    (``robust``, placement ``"outcome_iqm"``) or one distance over all plans (``"outcome"``)."""
    if n <= _START:
        return even_axes(dist, n)
    mid = {k: (lo + hi) / 2 for k, (lo, hi) in dist.seen.items()}
    plans: np.ndarray | None = None
    axes = {}
    for name, (lo, hi) in dist.seen.items():
        values = list(np.linspace(lo, hi, _START))
        outcomes: list[np.ndarray] = []

        def outcome(vs: list[float]) -> list[np.ndarray]:
            nonlocal plans
            copies = [backend_cls.copy_env(env) for env in dist.envs_at([{**mid, name: v} for v in vs])]
            with backend_cls(copies, n_threads) as backend:
                if plans is None:
                    low, high = backend.action_bounds
                    plans = rng.uniform(low, high, size=(PLACEMENT_PLANS, n_actions, len(low)))
                traj = backend.rollout(expand_plan(plans, hold))
            # (plans, envs, frames, obs) -> per env, (plans, frames x obs); a diverged rollout counts as far
            obs = np.where(traj.valid[..., None, None], traj.obs, np.nan)
            return [obs[:, i].reshape(len(obs), -1) for i in range(len(vs))]

        outcomes = outcome(values)
        scale = np.nanstd(np.stack(outcomes), axis=0)
        scale = np.maximum(scale, 1e-3 * np.nanmax(scale) + 1e-12)  # as the verification standardises
        narrowest = (hi - lo) / (4 * (n - 1))  # a jump in outcome (a contact) is not split forever
        while len(values) < n:
            gaps = np.array([_gap(a, b, scale, robust) for a, b in zip(outcomes[:-1], outcomes[1:], strict=True)])
            widths = np.diff(values)
            share = gaps / gaps[np.isfinite(gaps)].sum() if np.isfinite(gaps).any() else np.zeros_like(gaps)
            # an interval's share of the outcome's length or of the range, whichever is larger: values
            # gather where the outcome moves fast, and no stretch of the range is left bare
            score = np.where(widths > narrowest, np.maximum(np.where(np.isfinite(gaps), share, 1.0),
                                                            widths / (hi - lo)), -1.0)
            i = int(np.argmax(score))  # the first largest: deterministic
            v = (values[i] + values[i + 1]) / 2
            values.insert(i + 1, v)
            outcomes.insert(i + 1, outcome([v])[0])
        axes[name] = [round(float(v), 10) for v in values]
    return axes


def _gap(a: np.ndarray, b: np.ndarray, scale: np.ndarray, robust: bool) -> float:
    """The standardised distance between two envs' trajectories (``(plans, frames x obs)`` each):
    the interquartile mean over plans of each plan's (``robust``), or one over all plans together;
    ``inf`` if either diverged under any plan."""
    d = (a - b) / scale
    if np.isnan(d).any():
        return float(np.inf)
    return interquartile_mean(np.linalg.norm(d, axis=1)) if robust else float(np.linalg.norm(d))
