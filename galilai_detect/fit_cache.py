"""A folder of fits to reuse: the same ``fit(dist, seed=...)`` asked for again is loaded, not rerun.

Set the environment variable ``GALILAI_FIT_CACHE`` to a folder, and an active detector's
``fit(dist, seed=s)`` on a :class:`~galilai_envs.TaskDistribution` saves the fitted detector there
(with :meth:`save`, no pickle) and, when the same fit is asked for again, loads it instead of
rolling out (a default fit is most of a minute; a load with its replay check, a second or two).
A notebook rerun, or several scripts and pages that fit the same detector, then pay for one fit.

"The same fit" is keyed on everything a fit reads: the detector's class and constructor arguments
(all but ``progress``), the distribution, the seed, the source of ``galilai_detect`` and
``galilai_envs`` (so an edited detector never returns a stale fit) and the versions of the
libraries a fit runs on. A fit with ``seed=None``, with the user's own ``probe_envs``, on a list of
envs, of a detector with arguments that have no plain form (a custom distance callable) or of a
class defined outside the package is never cached. An entry that does not load (a half-written
folder, a file changed by hand) is fitted afresh and replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import warnings
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from galilai_envs.distribution import TaskDistribution

__all__ = ["CACHE_VARIABLE", "FitCache", "fit_cache"]

#: The environment variable naming the folder (unset or empty: no cache).
CACHE_VARIABLE = "GALILAI_FIT_CACHE"
#: Libraries whose versions a fit's results may depend on.
_LIBRARIES = ("numpy", "mujoco", "gymnasium", "torch", "scipy")


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """A digest of the package's own source (``galilai_detect`` and ``galilai_envs``)."""
    import galilai_detect
    import galilai_envs

    h = hashlib.sha256()
    for package in (galilai_detect, galilai_envs):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root.parent)).encode())
            h.update(path.read_bytes())
    for name in _LIBRARIES:
        try:
            h.update(f"{name}={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name}=absent".encode())
    h.update(platform.python_version().encode())
    return h.hexdigest()


class FitCache:
    """One cache entry: the folder a fit is saved in (its training values are part of the save)."""

    def __init__(self, folder: Path, key: str) -> None:
        self.path = folder / key

    def load_into(self, detector: Any) -> bool:
        """Load the entry into ``detector`` (whose arguments it was keyed on); False if it does not load."""
        if not self.path.is_dir():
            return False
        try:
            loaded = type(detector).load(self.path)  # checks the files' digests and replays the experiment
        except (OSError, ValueError, KeyError, TypeError):
            return False
        if loaded.grid_axes is None:  # every fit the cache keeps is of a distribution: not one it wrote
            return False
        progress = detector.progress
        vars(detector).update(vars(loaded))
        detector.progress = progress  # the only argument the key leaves out
        return True

    def store(self, detector: Any) -> None:
        """Save the fitted ``detector`` as this entry (a save replaces the folder at once: a reader sees
        the old entry or the new). A cache that cannot be written warns; the fit stands."""
        try:
            detector.save(self.path)
        except (OSError, ValueError) as exc:
            warnings.warn(f"{CACHE_VARIABLE}: could not store the fit in {self.path} ({exc})", stacklevel=3)


def fit_cache(detector: Any, train_envs: Any, seed: int | None, probe_envs: Any) -> FitCache | None:
    """The cache entry of ``detector.fit(train_envs, seed, probe_envs)``, or ``None`` when there is no
    cache folder or the fit is not one the cache keeps (see the module's docstring)."""
    folder = os.environ.get(CACHE_VARIABLE, "")
    if not folder or seed is None or probe_envs is not None or not isinstance(train_envs, TaskDistribution):
        return None
    cls = type(detector)
    if not cls.__module__.startswith("galilai_detect.") or not hasattr(cls, "load"):
        return None
    params = dict(detector.get_params())
    params.pop("progress", None)
    if not isinstance(getattr(detector, "distance", "standardized"), str):
        return None  # a callable's name does not say what it computes
    try:
        described = json.dumps({"class": f"{cls.__module__}.{cls.__qualname__}", "params": params,
                                "distribution": json.loads(train_envs.to_json()), "seed": int(seed),
                                "code": _code_digest()}, sort_keys=True)
    except (TypeError, ValueError):
        return None
    return FitCache(Path(folder), hashlib.sha256(described.encode()).hexdigest()[:32])
