"""The protocol every passive detector follows, and the checks they share."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from galilai_detect.passive.transitions import Transitions
from galilai_detect.persistence import DetectorState, Persistent, state_value

P = TypeVar("P", bound="PassiveDetector")

__all__ = ["PassiveDetector", "standardiser", "restore_arrays"]


class PassiveDetector(Persistent, ABC):
    """A detector that watches a policy's own transitions: one score per transition.

    ``fit(transitions)`` learns the training distribution's transitions and returns the detector;
    ``score(transitions)`` gives a float64 array of one score per row, higher = more anomalous,
    computed for all rows at once (a row's score never depends on the other rows);
    ``score_step(obs, action, next_obs)`` gives one transition's score, the online monitor's call.
    Inputs are checked finite where they enter a fit or a score, and a score is never NaN (a
    ``ValueError`` instead); it may be ``inf`` for a transition so far out that the detector's
    arithmetic overflows.
    Subclasses implement :meth:`_fit` and :meth:`_score`, and may override :meth:`_score_step`
    with a cheaper path for one row; the shared checks live here, so bad input raises a
    ``ValueError`` before anything changes.

    Saving: ``save(path)`` / ``load(path)`` (or :func:`~galilai_detect.persistence.save_detector` /
    :func:`~galilai_detect.persistence.load_detector`) write and read a fitted detector as the active
    ones do, without pickle: :meth:`get_state` holds :meth:`get_params`, the fitted widths, and
    what :meth:`_fitted_state` gives; :meth:`from_state` builds the detector from the parameters
    and hands the rest to :meth:`_restore`. A subclass of your own implements those two to be
    savable.

    Args:
        seed: Seed of every random choice the detector makes in ``fit`` (same seed, same scores).
    """

    #: Fewest training rows ``fit`` accepts.
    min_transitions: int = 2

    def __init__(self, *, seed: int | None = 0) -> None:
        if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative int, got {seed!r}")
        self.seed = seed
        self.obs_dim: int | None = None
        self.action_dim: int | None = None

    @property
    def is_fitted(self) -> bool:
        return self.obs_dim is not None

    def fit(self, transitions: Transitions) -> PassiveDetector:
        """Learn in-distribution transitions (refitting starts over); returns ``self``."""
        if not isinstance(transitions, Transitions):
            raise ValueError(f"fit needs Transitions, got {type(transitions).__name__}")
        _check_finite(transitions, "fit")
        if len(transitions) < self.min_transitions:
            raise ValueError(f"{type(self).__name__} needs at least {self.min_transitions} transitions "
                             f"to fit, got {len(transitions)}")
        self._fit(transitions)  # subclasses assign their fitted state only once it is all computed
        self.obs_dim, self.action_dim = transitions.obs_dim, transitions.action_dim
        return self

    def score(self, transitions: Transitions) -> np.ndarray:
        """Per-row anomaly scores, shape (N,), float64; higher = more anomalous."""
        if not self.is_fitted:
            raise ValueError(f"this {type(self).__name__} is not fitted yet: call fit(transitions) first")
        if not isinstance(transitions, Transitions):
            raise ValueError(f"score needs Transitions, got {type(transitions).__name__}")
        if (transitions.obs_dim, transitions.action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(f"transitions have obs/action widths ({transitions.obs_dim}, "
                             f"{transitions.action_dim}); this detector was fitted on "
                             f"({self.obs_dim}, {self.action_dim})")
        if len(transitions) == 0:
            return np.zeros(0)
        _check_finite(transitions, "score")
        scores = np.asarray(self._score(transitions), dtype=np.float64).reshape(len(transitions))
        self._check_scores(scores)
        return scores

    def _check_scores(self, scores: np.ndarray) -> None:
        """``ValueError`` for NaN scores (of finite rows: the detector's arithmetic failed)."""
        nan = np.isnan(scores)
        if nan.any():
            raise ValueError(f"{type(self).__name__} gave NaN scores for {int(nan.sum())} of {len(scores)} rows "
                             f"(first: row {int(np.argmax(nan))}), whose inputs are finite")

    def score_step(self, obs: Any, action: Any, next_obs: Any) -> float:
        """The score of one transition, as :meth:`score` gives it for a one-row batch.

        The online monitor's call: it skips building a :class:`Transitions`, and detectors with a
        cheaper path for one row (a numpy forward instead of torch's per-call overhead) use it, so
        the result may differ from :meth:`score`'s in the last float32 digits.
        """
        if not self.is_fitted:
            raise ValueError(f"this {type(self).__name__} is not fitted yet: call fit(transitions) first")
        o, a, n = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (obs, action, next_obs))
        if len(o) != self.obs_dim or len(n) != self.obs_dim or len(a) != self.action_dim:
            raise ValueError(f"a transition of widths (obs {len(o)}, action {len(a)}, next_obs {len(n)}); this "
                             f"detector was fitted on obs {self.obs_dim}, action {self.action_dim}")
        if not np.isfinite(np.concatenate((o, a, n))).all():  # one check: this runs at every monitored step
            raise ValueError("the transition contains NaN or infinite values")
        score = float(self._score_step(o, a, n))
        if score != score:  # NaN
            self._check_scores(np.array([score]))
        return score

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        """One checked row (1-D float64 arrays); by default a one-row :meth:`_score`."""
        return float(self._score(Transitions(obs[None], action[None], next_obs[None]))[0])

    @abstractmethod
    def _fit(self, transitions: Transitions) -> None: ...

    @abstractmethod
    def _score(self, transitions: Transitions) -> np.ndarray: ...

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments (what a results row records)."""
        return {"seed": self.seed}

    # -- saving --------------------------------------------------------------------------------------
    def get_state(self) -> DetectorState:
        """The fitted detector as plain data (``ValueError`` before :meth:`fit`)."""
        from galilai_detect.registry import registry_name

        if not self.is_fitted:
            raise ValueError(f"this {type(self).__name__} is not fitted yet: call fit(transitions) before saving it")
        arrays, meta = self._fitted_state()
        return DetectorState(registry_name(type(self), passive=True), self.get_params(),
                             {"obs_dim": self.obs_dim, "action_dim": self.action_dim, **meta},
                             {k: np.asarray(v) for k, v in arrays.items()}, kind="passive")

    @classmethod
    def from_state(cls: type[P], state: DetectorState) -> P:
        """A fitted detector from :meth:`get_state`'s output; ``ValueError`` for a state it could
        not have given (parameters the constructor refuses, arrays missing, extra, of other shapes
        or not finite)."""
        if state.kind != "passive":
            raise ValueError(f"a {cls.__name__} is a passive detector, and the state is of kind {state.kind!r}")
        try:
            detector = cls(**state.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid parameters: {exc}") from exc
        obs_dim, action_dim = (state_value(state.meta, k, int) for k in ("obs_dim", "action_dim"))
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be positive, got {obs_dim} and {action_dim}")
        detector._restore(state.arrays, state.meta, obs_dim, action_dim)
        detector.obs_dim, detector.action_dim = obs_dim, action_dim
        return detector

    def _fitted_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """What the fit learned: ``(arrays, JSON-ready meta)``; :meth:`_restore` reads them back."""
        raise TypeError(f"cannot save a {type(self).__name__}: implement _fitted_state() -> (arrays, meta), what fit "
                        "learned, and _restore(arrays, meta, obs_dim, action_dim), which sets it again")

    def _restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], obs_dim: int,
                 action_dim: int) -> None:
        """Set the fitted state :meth:`_fitted_state` gave (``ValueError`` for arrays it could not have given)."""
        raise TypeError(f"cannot load a {type(self).__name__}: it does not implement _restore(arrays, meta, obs_dim, "
                        "action_dim)")


def _check_finite(transitions: Transitions, call: str) -> None:
    """``ValueError`` unless every value of ``transitions`` is finite (they are checked when built and
    read-only, so this holds unless someone forced their arrays writeable)."""
    for name in ("obs", "actions", "next_obs"):
        if not np.isfinite(getattr(transitions, name)).all():
            raise ValueError(f"{call} got transitions whose {name} contains NaN or infinite values")


def standardiser(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and standard deviations of ``x``; constant columns get std 1 (no division by 0)."""
    mean, std = x.mean(axis=0), x.std(axis=0)
    return mean, np.where(std < 1e-8, 1.0, std)


def restore_arrays(arrays: Mapping[str, np.ndarray], shapes: Mapping[str, tuple[int | None, ...]]) -> dict[str, np.ndarray]:
    """``arrays``, checked to be exactly the named floating-point arrays of ``shapes`` (``None``:
    any size there), finite; ``ValueError`` naming what is wrong."""
    from galilai_detect.persistence import state_array

    extra = sorted(set(arrays) - set(shapes))
    if extra:
        raise ValueError(f"unexpected arrays {extra}")
    return {k: state_array(arrays, k, shape) for k, shape in shapes.items()}
