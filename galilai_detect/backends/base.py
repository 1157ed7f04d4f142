"""The experiment backend interface: open-loop action sequences (or a closed-loop policy) in, observation trajectories out."""

from __future__ import annotations

import io
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

__all__ = ["Trajectories", "ExperimentBackend", "ClosedLoopPolicy", "check_compatible", "copy_like", "LazyCopies",
           "signature_mismatch",
           "signature_fields_differing",
           "control_timing", "TIMING_ATTRIBUTES", "npz_bytes"]

#: The attributes that say how many simulator steps one env step takes, in the order they are
#: looked for: Gymnasium's MuJoCo envs (``frame_skip``), TriFinger on pybullet (``action_repeat``),
#: Gymnasium-Robotics' envs (``n_substeps``).
TIMING_ATTRIBUTES = ("frame_skip", "action_repeat", "n_substeps")


def control_timing(env: Any) -> tuple[str, int] | None:
    """How ``env`` (or its unwrapped base) steps its simulator per env step, as ``(attribute,
    value)`` for the first of :data:`TIMING_ATTRIBUTES` it has, or ``None`` if it has none.

    Every backend's signature holds it, so envs stepped differently are never run together nor
    compared, whichever backend runs them."""
    base = getattr(env, "unwrapped", env)
    for name in TIMING_ATTRIBUTES:
        value = getattr(base, name, None)
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            return (name, int(value))
    return None


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of an ``.npz`` archive (what ``np.savez`` writes): how a backend
    stores copies and a save its arrays."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


#: A closed-loop experiment's controller: ``(frames (rows, obs_dim), params (rows, param_dim),
#: step) -> actions (rows, action_dim)``, one row per (plan, copy) pair.
ClosedLoopPolicy = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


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
    #: What each entry of :meth:`signature` is, named in the messages that compare two signatures
    #: (a backend without them has its entries numbered there).
    signature_fields: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if isinstance(cls.__dict__.get("name"), str) and cls.signature_fields:
            _SIGNATURE_FIELDS[cls.name] = cls.signature_fields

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
        """What must agree between copies run together, compared for errors: spaces and sizes,
        then the control timing (:func:`control_timing`), then the robot's
        :func:`~galilai_envs.structure.structure_id`, always the last two entries."""

    @property
    @abstractmethod
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the action space shared by all copies."""

    @abstractmethod
    def rollout(self, actions: np.ndarray) -> Trajectories:
        """Apply each of ``actions`` ``(plans, steps, action_dim)`` to every copy."""

    def rollout_closed_loop(self, policy: ClosedLoopPolicy, params: np.ndarray) -> Trajectories:
        """Run ``policy`` in every copy under each of ``params`` ``(plans, steps, param_dim)``.

        At step ``t`` the policy gets, for every (plan, copy) pair (row ``plan * copies + copy``),
        what the copy's sensors show (this backend's frames, the observation before the step)
        and ``params[plan, t]``, and returns the actions, clipped to the action bounds. Backends
        that run only open-loop experiments raise ``NotImplementedError``.
        """
        raise NotImplementedError(f"the {self.name!r} backend runs open-loop experiments only")

    @staticmethod
    def _check_params(params: np.ndarray) -> np.ndarray:
        """A closed-loop experiment's ``params`` as floats, ``ValueError`` unless ``(plans, steps, param_dim)``."""
        params = np.asarray(params, dtype=np.float64)
        if params.ndim != 3 or params.shape[0] == 0 or params.shape[1] == 0:
            raise ValueError(f"params must be (plans, steps, param_dim) with plans, steps >= 1, got shape {params.shape}")
        return params

    @classmethod
    def dump_copies(cls, copies: Sequence[Any]) -> dict[str, bytes] | None:
        """The files that store ``copies`` for :meth:`load_copies`, ``{name: bytes}``, each checked
        to be what it should be; ``None`` if this backend cannot store copies.

        Backends whose copies are live simulators (a pybullet client, a Python env object) cannot
        store them without pickle: a saved detector then needs the training envs again.
        """
        return None

    @classmethod
    def copy_files(cls, n: int) -> list[str]:
        """The names of the files :meth:`dump_copies` gives for ``n`` copies and :meth:`load_copies`
        reads: a saved detector's manifest hashes them, and loading checks them before parsing."""
        return []

    @classmethod
    def is_copy_file(cls, name: str) -> bool:
        """Whether ``name`` is the name of one of :meth:`copy_files` for some count (a save may
        replace a directory holding such files)."""
        return False

    @classmethod
    def load_copies(cls, directory: Path, n: int) -> list[Any]:
        """The ``n`` copies stored in ``directory`` as :meth:`dump_copies` gave them; ``ValueError`` for files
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


#: Backend name (a signature's first entry) -> the names of its signature's entries.
_SIGNATURE_FIELDS: dict[str, tuple[str, ...]] = {}


def _shown(value: Any) -> str:
    """A signature entry for a message: a long sequence by its length."""
    if isinstance(value, (list, tuple)) and len(value) > 8:
        return f"{len(value)} values"
    return repr(tuple(value)) if isinstance(value, list) else repr(value)


def signature_fields_differing(a: Sequence[Any], b: Sequence[Any]) -> str:
    """The entries in which signature ``a`` differs from ``b``, each named (``"nu (actuators) 6 vs
    3"``) when the backend that made them names its :attr:`~ExperimentBackend.signature_fields`."""
    if len(a) == 0 or len(b) == 0 or a[0] != b[0]:
        return f"backend {_shown(a[0] if len(a) else None)} vs {_shown(b[0] if len(b) else None)}"
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} entries: {tuple(a)} vs {tuple(b)}"
    names = _SIGNATURE_FIELDS.get(a[0], ())
    if len(names) != len(a):
        names = tuple(f"entry #{i}" for i in range(len(a)))
    return ", ".join(f"{name} {_shown(x)} vs {_shown(y)}" for name, x, y in zip(names, a, b, strict=True) if x != y)


def copy_like(backend_cls: type[ExperimentBackend], envs: Sequence[gym.Env], signature: tuple,
              what: str = "probe env", start: int = 0) -> list[Any]:
    """Copies of ``envs`` for ``backend_cls``; ``ValueError`` naming the first that it cannot run or
    whose spaces or structure differ from ``signature`` (that of the envs they are to run with),
    numbered from ``start``."""
    copies = []
    for i, env in enumerate(envs, start):
        if not backend_cls.supports(env):
            raise ValueError(f"{what} #{i} ({type(env.unwrapped).__name__}) cannot run on the "
                             f"{backend_cls.name!r} backend of the training envs")
        c = backend_cls.copy_env(env)
        if backend_cls.signature(c) != signature:
            raise ValueError(f"{what} #{i} differs from the training envs in its "
                             f"{signature_difference(backend_cls.signature(c), signature)}")
        copies.append(c)
    return copies


class LazyCopies(Sequence[Any]):
    """:func:`copy_like`'s copies of ``envs``, each made (and checked) when it is read and not kept.

    A calibration examines its probes one at a time, so one probe copy lives at a time: a pybullet
    copy holds a physics server of its own (about 50 MB), and a default fit's 158 probes copied at
    once, beside the envs, did not fit in 24 GB.
    """

    def __init__(self, backend_cls: type[ExperimentBackend], envs: Sequence[gym.Env], signature: tuple,
                 what: str = "probe env") -> None:
        self._args, self._envs = (backend_cls, signature, what), envs

    def __len__(self) -> int:
        return len(self._envs)

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]  (no slices: read one at a time)
        backend_cls, signature, what = self._args
        i = range(len(self))[i]
        return copy_like(backend_cls, [self._envs[i]], signature, what, start=i)[0]


def _timing(signature: tuple) -> str:
    timing = signature[-2]
    return "no declared timing" if timing is None else f"{timing[0]} {timing[1]}"


def signature_difference(a: tuple, b: tuple) -> str:
    """What differs between two signatures, in words: the robot, the control timing, or the spaces."""
    if a[:-1] == b[:-1]:
        return f"robot structure (structure id {a[-1]} vs {b[-1]})"
    if a[:-2] == b[:-2]:
        return f"control timing ({_timing(a)} vs {_timing(b)}: one env step is another number of simulator steps)"
    return f"spaces ({signature_fields_differing(a, b)})"


def signature_mismatch(test: tuple, train: tuple, what: str = "the test env", against: str = "the training envs") -> str:
    """Why ``what``'s signature ``test`` differs from ``train``, that of ``against``: the spaces and
    sizes, the control timing, or (with equal spaces and timing) the robot itself. Every backend's
    signature ends with the control timing and the robot's structure id."""
    if test[:-1] == train[:-1]:
        return (f"{what} is another robot than {against} (structure id {test[-1]} vs {train[-1]}): "
                "same spaces, other bodies, joints or actuators")
    if test[:-2] == train[:-2]:
        return (f"{what} is stepped otherwise than {against}: {_timing(test)} vs {_timing(train)} (one env step "
                "is another number of simulator steps, so the same actions make another experiment)")
    return f"{what}'s spaces differ from those of {against}: {signature_fields_differing(test, train)}"


def check_compatible(backend_cls: type[ExperimentBackend], copies: Sequence[Any], what: str = "environments") -> None:
    """Raise ``ValueError`` unless all copies share one signature (spaces, sizes, control timing,
    robot structure)."""
    signatures = [backend_cls.signature(c) for c in copies]
    for i, s in enumerate(signatures[1:], start=1):
        if s != signatures[0]:
            raise ValueError(f"{what} differ in their {signature_difference(signatures[0], s)} (#0 vs #{i})")
