"""The experiment backend interface: open-loop action sequences in, observation trajectories out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

__all__ = ["Trajectories", "ExperimentBackend", "check_compatible", "copy_like", "signature_mismatch"]


@dataclass(frozen=True)
class Trajectories:
    """Observation trajectories of a batch of experiments.

    Attributes:
        obs: ``(plans, envs, frames, obs_dim)``, the observation after each env step.
        valid: ``(plans, envs)``, False where the rollout went numerically unstable (its ``obs``
            rows are then meaningless; the objective scores such a plan worst).
        initial: ``(plans, envs, obs_dim)``, the observation before the first action (for models
            of the transitions, such as the PNN baseline).
    """

    obs: np.ndarray
    valid: np.ndarray
    initial: np.ndarray


class ExperimentBackend(ABC):
    """Runs open-loop experiments in black-box copies of environments.

    A backend is built from *copies* (made by :meth:`copy_env`), so a detector can combine the
    copies of training envs it kept with a copy of a new test env. A copy is taken of the
    simulator only: no backend reads an env's causal factors.

    Args:
        copies: the envs to run, as :meth:`copy_env` made them.
        n_workers: how many run at once: threads of ``mujoco.rollout`` for the MuJoCo backend,
            worker processes for the process pool, ignored by the step loop (default: every core).
            Results never depend on it.
    """

    #: Short name used in saved detectors and messages.
    name: ClassVar[str]

    def __init__(self, copies: Sequence[Any], n_workers: int | None = None) -> None:
        if len(copies) == 0:
            raise ValueError("an experiment needs at least one environment")
        self.copies = list(copies)
        self.n_workers = n_workers

    @classmethod
    @abstractmethod
    def supports(cls, env: gym.Env) -> bool:
        """Whether this backend can run ``env``."""

    @classmethod
    def prefers(cls, env: gym.Env) -> bool:
        """Whether :func:`~galilai_detect.backends.backend_for` should pick this backend for ``env``
        unasked (default: whenever it :meth:`supports` it)."""
        return cls.supports(env)

    @classmethod
    @abstractmethod
    def copy_env(cls, env: gym.Env) -> Any:
        """A black-box copy of ``env``'s simulator, from which every experiment starts afresh."""

    @staticmethod
    @abstractmethod
    def signature(copy: Any) -> tuple:
        """What must agree between copies run together (spaces, sizes, the robot's
        :func:`~galilai_envs.structure.structure_id`); compared for errors."""

    @property
    @abstractmethod
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the action space shared by all copies."""

    @abstractmethod
    def rollout(self, actions: np.ndarray) -> Trajectories:
        """Apply each of ``actions`` ``(plans, steps, action_dim)`` to every copy."""

    @classmethod
    def save_copies(cls, copies: Sequence[Any], directory: Path) -> bool:
        """Write ``copies`` into ``directory`` for :meth:`load_copies`; False if this backend cannot.

        Backends whose copies are live simulators (a pybullet client, a Python env object) cannot
        store them without pickle: a saved detector then needs the training envs again.
        """
        return False

    @classmethod
    def copy_files(cls, n: int) -> list[str]:
        """The names of the files :meth:`save_copies` writes for ``n`` copies and :meth:`load_copies`
        reads: a saved detector's manifest hashes them, and loading checks them before parsing."""
        return []

    @classmethod
    def load_copies(cls, directory: Path, n: int) -> list[Any]:
        """The ``n`` copies :meth:`save_copies` wrote into ``directory``; ``ValueError`` for files
        that are not such copies."""
        raise NotImplementedError(f"the {cls.name!r} backend does not store env copies")

    @property
    def n_envs(self) -> int:
        return len(self.copies)

    def close(self) -> None:  # noqa: B027  (a no-op for backends that hold nothing)
        """Release threads or processes (idempotent)."""

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter shutdown the modules close needs may be gone
            pass

    def __enter__(self) -> "ExperimentBackend":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float64)
        low, _ = self.action_bounds
        if actions.ndim != 3 or actions.shape[2] != low.shape[0]:
            raise ValueError(f"actions must have shape (plans, steps, {low.shape[0]}), got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions must be finite")
        return actions


def copy_like(backend_cls: type[ExperimentBackend], envs: Sequence[gym.Env], signature: tuple,
              what: str = "probe env") -> list[Any]:
    """Copies of ``envs`` for ``backend_cls``; ``ValueError`` naming the first that it cannot run or
    whose spaces or structure differ from ``signature`` (that of the envs they are to run with)."""
    copies = []
    for i, env in enumerate(envs):
        if not backend_cls.supports(env):
            raise ValueError(f"{what} #{i} ({type(env.unwrapped).__name__}) cannot run on the "
                             f"{backend_cls.name!r} backend of the training envs")
        c = backend_cls.copy_env(env)
        if backend_cls.signature(c) != signature:
            raise ValueError(f"{what} #{i} differs from the training envs in its spaces or robot structure: "
                             f"{backend_cls.signature(c)} vs {signature}")
        copies.append(c)
    return copies


def signature_mismatch(test: tuple, train: tuple, what: str = "the test env") -> str:
    """Why ``what``'s signature ``test`` differs from the training envs' ``train``: its spaces and
    sizes, or (with equal spaces) the robot itself. Every backend's signature ends with the robot's
    structure id."""
    if test[:-1] == train[:-1]:
        return (f"{what} is another robot than the training envs (structure id {test[-1]} vs {train[-1]}): "
                "same spaces, other bodies, joints or actuators")
    return f"{what}'s spaces differ from the training envs': {test} vs {train}"


def check_compatible(backend_cls: type[ExperimentBackend], copies: Sequence[Any], what: str = "environments") -> None:
    """Raise ``ValueError`` unless all copies share one signature (spaces, sizes, robot structure)."""
    signatures = [backend_cls.signature(c) for c in copies]
    for i, s in enumerate(signatures[1:], start=1):
        if s != signatures[0]:
            raise ValueError(f"{what} differ in their spaces or robot structure: #0 has {signatures[0]}, #{i} has {s}")
