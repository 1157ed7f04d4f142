"""Detectors by name, so tools (the benchmark, the CLI) can load any detector without code changes.

Names: ``"galilai"``, ``"pnn"``, or ``"package.module:ClassName"`` for a user's own detector (any
class with ``fit(train_envs, seed=None)`` and ``detect(test_env, seed=None) -> Detection``).

Passive detectors (they score a policy's transitions, :mod:`galilai_detect.passive`) have a registry
of their own, :data:`PASSIVE_DETECTORS` and :func:`make_passive_detector`: ``"pedm"``,
``"gaussian"``, ``"knn"``, ``"linear"`` or ``"package.module:ClassName"`` (a class with ``fit(transitions)`` and
``score(transitions)``).

Installed packages add detectors by short name through entry points: a package whose
``pyproject.toml`` declares::

    [project.entry-points."galilai_detect.detectors"]
    fixed-probe = "my_package.detectors:FixedProbeDetector"

    [project.entry-points."galilai_detect.passive_detectors"]
    my-passive = "my_package.passive:MyPassiveDetector"

makes ``make_detector("fixed-probe")`` (and ``name = "fixed-probe"`` in a sweep) import
``my_package.detectors`` and use its class, in any process whose import path holds the package
(the harness's worker processes included), whatever the current directory. The built-in names
come first: an entry point of the same name is ignored. :func:`registered_detectors` lists the
names the installed packages register.

Execution settings are constructor arguments that change how a detector runs but not what it
computes (``n_threads``, ``progress``): :func:`make_detector` passes those a constructor accepts
and leaves the others out, so a caller such as the benchmark harness can ask every detector for
one thread and no progress bars without knowing its constructor.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from galilai_detect.detection import Detector

__all__ = ["DETECTORS", "make_detector", "resolve_detector_class", "import_named", "DetectorImportError",
           "accepted_settings", "detector_params", "registered_detectors", "ENTRY_POINT_GROUP",
           "PASSIVE_ENTRY_POINT_GROUP", "PASSIVE_DETECTORS", "make_passive_detector", "resolve_passive_detector_class",
           "registry_name"]

#: Built-in detectors: name -> "module:Class" (imported lazily: the PNN needs torch).
DETECTORS: dict[str, str] = {
    "galilai": "galilai_detect.galilai.detector:GalilAIDetector",
    "pnn": "galilai_detect.pnn.detector:PNNDetector",
}

#: Built-in passive detectors: name -> "module:Class" (``"pedm"`` needs torch, imported lazily).
PASSIVE_DETECTORS: dict[str, str] = {
    "pedm": "galilai_detect.passive.pedm:PEDMDetector",
    "gaussian": "galilai_detect.passive.classical:GaussianDetector",
    "knn": "galilai_detect.passive.classical:KNNDetector",
    "linear": "galilai_detect.passive.classical:LinearGaussianDetector",
}


#: Entry-point group under which installed packages register detectors by short name.
ENTRY_POINT_GROUP = "galilai_detect.detectors"
#: Entry-point group of passive detectors (:data:`PASSIVE_DETECTORS`'s counterpart).
PASSIVE_ENTRY_POINT_GROUP = "galilai_detect.passive_detectors"


def registered_detectors(group: str = ENTRY_POINT_GROUP) -> dict[str, str]:
    """The detectors installed packages register in ``group``: short name -> ``"module:attr"``.

    Read from the packages' metadata on ``sys.path`` at every call (no import happens here).

    Raises:
        ValueError: Two packages register one name for different classes.
    """
    found: dict[str, tuple[str, str]] = {}
    for ep in importlib.metadata.entry_points(group=group):
        target = f"{ep.module}:{ep.attr}" if ep.attr else ep.module
        dist = getattr(ep.dist, "name", None) or "?"
        if ep.name in found and found[ep.name][0] != target:
            raise ValueError(f"the detector name {ep.name!r} ({group}) is registered twice: {found[ep.name][0]} "
                             f"by {found[ep.name][1]} and {target} by {dist}; uninstall one or use "
                             "'package.module:ClassName'")
        found.setdefault(ep.name, (target, dist))
    return {name: target for name, (target, _) in sorted(found.items())}


class DetectorImportError(ValueError):
    """The module of a detector's name does not import (an optional dependency that is not
    installed, say): the name may be right, the detector is not available here. Every other
    failure to resolve a name (an unknown or malformed name, a module without the class, a
    class that is no detector) is a plain ``ValueError``."""


def import_named(target: str, what: str) -> Any:
    """The object ``"package.module:attr"`` names; ``ValueError`` naming ``what`` when the module
    does not import (:class:`DetectorImportError`) or has no such attribute."""
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise DetectorImportError(f"cannot import module {module_name!r} of {what}: {e}") from e
    found = getattr(module, attr, None)
    if found is None:
        raise ValueError(f"module {module_name!r} has no attribute {attr!r}")
    return found


def _resolve(name: object, registry: Mapping[str, str], kind: str, group: str) -> tuple[str, Any]:
    """``(target, object)`` for a built-in name of ``registry``, a name an installed package
    registers in the entry-point ``group``, or a ``"package.module:ClassName"``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a {kind} name must be a non-empty string, got {name!r}")
    target = registry.get(name, name)
    if ":" not in target:
        installed = registered_detectors(group)
        if name not in installed:
            others = sorted(set(installed) - set(registry))
            names = sorted(registry) + others
            raise ValueError(f"unknown {kind} {name!r}; use one of {names} or 'package.module:ClassName'")
        target = installed[name]
    return target, import_named(target, f"{kind} {name!r}")


def registry_name(cls: type, passive: bool = False) -> str:
    """The name a detector class is built by: its built-in or registered short name, else
    ``"module:ClassName"`` (what a save records, so that it loads wherever the class imports)."""
    target = f"{cls.__module__}:{cls.__qualname__}"
    registry, group = (PASSIVE_DETECTORS, PASSIVE_ENTRY_POINT_GROUP) if passive else (DETECTORS, ENTRY_POINT_GROUP)
    for name, value in registry.items():
        if value == target:
            return name
    try:
        installed = registered_detectors(group)
    except ValueError:  # an ambiguous registration elsewhere: the full name still works
        installed = {}
    return next((name for name, value in installed.items() if value == target and name not in registry), target)


def _accepts(function: Callable[..., Any], name: str) -> bool:
    """Whether ``function`` takes a keyword argument ``name`` (explicitly or by ``**kwargs``)."""
    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin): assume it does
        return True
    return name in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())


def resolve_detector_class(name: str) -> type:
    """The detector class called ``name``.

    Args:
        name: A built-in name (:data:`DETECTORS`), a name an installed package registers
            (:func:`registered_detectors`) or ``"package.module:ClassName"``.

    Raises:
        ValueError: The name is malformed or unknown, its module does not import, or the class
            lacks ``fit`` or a ``detect`` that takes ``seed``.
    """
    target, cls = _resolve(name, DETECTORS, "detector", ENTRY_POINT_GROUP)
    if not (callable(getattr(cls, "fit", None)) and callable(getattr(cls, "detect", None))):
        raise ValueError(f"{target} is not a detector: it needs fit(train_envs, seed=None) and "
                         "detect(test_env, seed=None)")
    if not _accepts(cls.detect, "seed"):
        raise ValueError(f"{target}.detect must take a seed: detect(test_env, seed=None)")
    return cls


def accepted_settings(cls: type, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``settings`` that ``cls``'s constructor names as parameters.

    A constructor that takes only ``**kwargs`` names none: it is not sent settings it may not know.
    """
    try:
        parameters = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return {}
    named = {p.name for p in parameters.values() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return {k: v for k, v in settings.items() if k in named}


def make_detector(name: str | type, params: Mapping[str, Any] | None = None, /, *,
                  execution: Mapping[str, Any] | None = None, **kwargs: Any) -> Detector:
    """Instantiate a detector.

    Args:
        name: A built-in name, ``"package.module:ClassName"`` (:func:`resolve_detector_class`),
            or a detector class already resolved.
        params: Constructor arguments as a mapping (a sweep's plain data).
        execution: Execution settings (``{"n_threads": 1, "progress": False}``, say), passed
            only where the constructor names them and ``params``/``kwargs`` leave them out.
        **kwargs: More constructor arguments (they win over ``params``).

    Example::

        make_detector("galilai", k=4, progress=False)
        make_detector("pnn", {"search": {"n_plans": 6}}, execution={"n_threads": 1})
    """
    cls = resolve_detector_class(name) if isinstance(name, str) else name
    arguments = {**(params or {}), **kwargs}
    defaults = accepted_settings(cls, execution or {})
    return cls(**{**defaults, **arguments})


def detector_params(detector: Any, fallback: Mapping[str, Any]) -> Any:
    """What a detector records as its parameters: its ``get_params()`` if it has one that works,
    else ``fallback`` (the arguments it was built with)."""
    get_params = getattr(detector, "get_params", None)
    if callable(get_params):
        try:
            return get_params()
        except Exception:  # a broken get_params must not cost the row
            pass
    return dict(fallback)


def resolve_passive_detector_class(name: str) -> type:
    """The passive detector class called ``name``.

    Args:
        name: A built-in name (:data:`PASSIVE_DETECTORS`), a name an installed package registers
            (``registered_detectors(PASSIVE_ENTRY_POINT_GROUP)``) or ``"package.module:ClassName"``.

    Raises:
        ValueError: The name is malformed or unknown, its module does not import, or the class
            lacks ``fit`` or ``score``.
    """
    target, cls = _resolve(name, PASSIVE_DETECTORS, "passive detector", PASSIVE_ENTRY_POINT_GROUP)
    if not (callable(getattr(cls, "fit", None)) and callable(getattr(cls, "score", None))):
        raise ValueError(f"{target} is not a passive detector: it needs fit(transitions) and score(transitions)")
    return cls


def make_passive_detector(name: str | type, params: Mapping[str, Any] | None = None, /, **kwargs: Any) -> Any:
    """Instantiate a passive detector by name (:func:`resolve_passive_detector_class`) or class.

    Example::

        make_passive_detector("knn", k=10)
        make_passive_detector("pedm", {"epochs": 20, "seed": 1})
    """
    cls = resolve_passive_detector_class(name) if isinstance(name, str) else name
    return cls(**{**(params or {}), **kwargs})
