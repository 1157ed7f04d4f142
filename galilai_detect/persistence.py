"""Saving and loading fitted detectors, every kind the same way (active and passive), without pickle.

A detector gives its fitted state as a :class:`DetectorState` (``get_state()``) and is rebuilt
from one (``from_state(state)``); this module writes that state to a directory and reads it back:

| file | content |
|---|---|
| `detector.json` | format version, kind (``"active"`` or ``"passive"``), registry name, constructor parameters, fitted scalars and lists, backend name, signature, manifest |
| `arrays.npz` | the fitted arrays (read with `allow_pickle=False`) |
| the backend's files | the training envs' copies, where kept and storable (MuJoCo: `train_<i>.mjb`, `train_<i>.npz`) |

The manifest (``detector.json["manifest"]``) holds ``files``, the SHA-256 of every other file
(``{name: hex digest}``), ``arrays``, for each array its ``shape``, ``dtype`` (numpy's
``dtype.str``) and the SHA-256 of its C-ordered bytes, and ``"detector.json"``, the SHA-256 of
``detector.json``'s own object without that entry, serialised as canonical JSON
(``json.dumps(obj, sort_keys=True, separators=(",", ":"))``). The hashes are of the bytes this save
wrote, each file read back and compared after it was written.

A save is written into a new hidden sibling directory (``.NAME.saving-<pid>-<random>``) and only
then renamed into place, replacing the previous save at once (on Linux the two directories are
swapped atomically), so a save that fails part-way (a full disk, ``kill -9``) leaves the previous
save as it was. A directory that holds anything but a save's files is not replaced. What a killed
save left beside it is removed by the next save to the same path.

The training envs' *signature* (what their backend compares before running envs together: spaces,
control timing such as ``frame_skip``, the robot's structure id) is stored too, and checked
against the copies at every load, ``verify=False`` or not: a save is never loaded onto another
robot.

Loading trusts nothing it reads:

1. ``detector.json`` must match its own hash, every file the manifest lists must exist and match
   its hash, every array its shape, dtype and hash (a truncated, tampered or missing file, or a
   hand edit of ``detector.json``, is refused before it is parsed);
2. the detector's ``from_state`` checks what the content means (shapes consistent with the
   number of training envs, finite values, labels in range, valid parameters and thresholds), so
   a hand-edited ``detector.json`` whose hashes were recomputed is refused too; the copies
   must have the stored signature;
3. the detector's ``check_copies()``, where it has one, replays what the fit recorded on the
   training envs' copies (GalilAI: the learned experiment, one rollout per env) and refuses
   copies that do not reproduce it: training envs passed to ``load`` other than the fit's (or in
   another order), or a stored model file of another robot. ``verify=False`` skips this step.

Whatever is wrong, loading raises one :class:`CorruptDetectorError` (a ``ValueError``),
``"corrupt or incompatible detector at PATH: <what>"``, with any lower-level error as its cause.

A save records its detector's kind; one without (written before passive detectors could be
saved) is an active detector's. A passive detector's state has no backend and no copies.

A detector whose backend cannot store its copies (the step loop, the process pool) needs the
training envs again at load time, in the same order. Format version 3 added the manifest and the
checks, version 4 the signature and the hash of ``detector.json``; directories of earlier versions
are refused (fit and save again): loading them would mean trusting them unchecked.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import hashlib
import json
import math
import os
import secrets
import shutil
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

__all__ = ["DetectorState", "KINDS", "StatefulDetector", "Persistent", "CorruptDetectorError", "save_detector",
           "load_detector", "array_digest", "file_digest", "meta_digest", "write_checked", "state_value",
           "state_array", "check_number", "FORMAT", "FORMAT_VERSION"]

FORMAT = "galilai-detector"
#: 4: the training envs' signature and the hash of detector.json itself; 3: a manifest of hashes,
#: and checked loading (2: one layout for every detector; 1: GalilAI and the PNN each had their own).
FORMAT_VERSION = 4
META_FILE = "detector.json"
ARRAYS_FILE = "arrays.npz"


class CorruptDetectorError(ValueError):
    """A saved detector that is damaged, inconsistent, or does not match the training envs given."""

    def __init__(self, path: str | Path, what: str) -> None:
        super().__init__(f"corrupt or incompatible detector at {path}: {what}")
        self.path = Path(path)
        self.what = what


@dataclass
class DetectorState:
    """A fitted detector as plain data.

    Attributes:
        detector: the detector's registry name (``"galilai"``, ``"pnn"`` or ``"module:Class"``).
        params: its constructor arguments, JSON-ready.
        meta: what fitting learned, as JSON-ready scalars, lists and dicts.
        arrays: what fitting learned, as numeric arrays.
        backend: the name of the experiment backend the training envs ran on.
        copies: the backend's copies of the training envs, where the detector keeps them.
        kind: ``"active"`` (a ``fit(train_envs)`` / ``detect(test_env)`` detector, the registry of
            :func:`~galilai_detect.registry.resolve_detector_class`) or ``"passive"`` (a
            ``fit(transitions)`` / ``score(transitions)`` one, named in the passive registry).
    """

    detector: str
    params: dict[str, Any]
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    backend: str = ""
    copies: Sequence[Any] = ()
    kind: str = "active"


#: The kinds of detector a save may hold (:attr:`DetectorState.kind`).
KINDS = ("active", "passive")


class StatefulDetector(Protocol):
    """A detector that :func:`save_detector` can save.

    ``from_state`` should raise ``ValueError`` for a state that is not one ``get_state`` could
    have given. A detector may also define ``check_copies()``, which :func:`load_detector` calls
    (unless ``verify=False``) to check the copies against what the fit recorded.
    """

    def get_state(self) -> DetectorState: ...

    @classmethod
    def from_state(cls, state: DetectorState) -> Any: ...


class Persistent:
    """``save`` and ``load`` for a detector with ``get_state`` / ``from_state``: every detector the same way."""

    def save(self, path: str | Path) -> Path:
        """Write the fitted detector to the directory ``path`` (see :mod:`galilai_detect.persistence`)."""
        return save_detector(self, path)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path, train_envs: Sequence[gym.Env] | None = None, verify: bool = True,
             device: Any = None) -> Any:
        """Read a detector saved by ``save``, checked (see :func:`load_detector`).

        ``train_envs``: the training envs, in the fit's order, where its backend cannot store
        copies of them; ``verify=False`` skips replaying the fit on them; ``device``: the torch
        device of a detector that takes one (default: the saved one).
        """
        detector = load_detector(path, train_envs, verify=verify, device=device)
        if not isinstance(detector, cls):
            raise ValueError(f"{path} holds a {type(detector).__name__}, not a {cls.__name__}")
        return detector


# -- hashes ----------------------------------------------------------------------------------------
def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def array_digest(array: np.ndarray) -> dict[str, Any]:
    """The manifest's entry of an array: shape, dtype and SHA-256 of its C-ordered bytes."""
    a = np.asarray(array)
    data = np.ascontiguousarray(a).tobytes()  # (ascontiguousarray makes a 0-d array 1-d: shape from a)
    return {"shape": list(a.shape), "dtype": a.dtype.str, "sha256": hashlib.sha256(data).hexdigest()}


# -- checked reading of a state (for from_state) ---------------------------------------------------
def state_value(data: Any, key: str, kind: type | tuple[type, ...], what: str = "meta") -> Any:
    """``data[key]`` if ``data`` is a dict holding a value of ``kind`` there; ``ValueError`` otherwise.

    ``bool`` is not accepted as an ``int`` or ``float``, and an ``int`` is accepted as a ``float``.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} is not a mapping")
    if key not in data:
        raise ValueError(f"{what} lacks {key!r}")
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and int not in kinds:
        kinds = (*kinds, int)
    if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise ValueError(f"{what}[{key!r}] must be of type {names}, got {value!r}")
    return value


def state_array(arrays: Mapping[str, np.ndarray], key: str, shape: Sequence[int | None],
                finite: bool = True) -> np.ndarray:
    """``arrays[key]``, a floating-point array of ``shape`` (``None``: any size there), finite
    unless ``finite=False``; ``ValueError`` naming what is wrong otherwise."""
    if key not in arrays:
        raise ValueError(f"the arrays lack {key!r}")
    a = arrays[key]
    if not isinstance(a, np.ndarray) or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{key} must be a floating-point array, got {getattr(a, 'dtype', type(a).__name__)}")
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{key} has shape {a.shape}, expected {want}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{key} is not finite ({int((~np.isfinite(a)).sum())} NaN or infinite values)")
    return a


def check_number(value: Any, what: str, finite: bool = True) -> float:
    """``value`` as a float: a real number, finite (or, with ``finite=False``, only not NaN)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if math.isnan(value) or (finite and not math.isfinite(value)):
        raise ValueError(f"{what} must be {'finite' if finite else 'a number, not NaN'}, got {value!r}")
    return value


def meta_digest(meta: Mapping[str, Any]) -> str:
    """The manifest's hash of ``detector.json``: SHA-256 of its object without the entry
    ``manifest["detector.json"]``, as canonical JSON (sorted keys, no spaces)."""
    body = dict(meta)
    manifest = body.get("manifest")
    if isinstance(manifest, Mapping):
        body["manifest"] = {k: v for k, v in manifest.items() if k != META_FILE}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def jsonable_signature(signature: Sequence[Any]) -> list[Any]:
    """A backend signature as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(list(signature)))


# -- saving ----------------------------------------------------------------------------------------
#: The prefix of the directory a save is written into before it replaces ``NAME``: ``.NAME`` + this.
_SAVING = ".saving-"


def write_checked(path: Path, data: bytes) -> str:
    """Write ``data`` to the new file ``path``, flushed to disk, read back and compared; its SHA-256.

    Raises ``OSError`` for a write that failed or a file that does not read back as ``data``."""
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    digest = hashlib.sha256(data).hexdigest()
    if file_digest(path) != digest:
        raise OSError(errno.EIO, f"{path.name} does not read back as the {len(data)} bytes written to it", str(path))
    return digest


def _is_save_file(name: str) -> bool:
    from galilai_detect.backends import BACKENDS

    return name in (META_FILE, ARRAYS_FILE) or any(cls.is_copy_file(name) for cls in BACKENDS.values())


def _check_replaceable(path: Path) -> None:
    """``FileExistsError`` unless ``path`` is missing, or a directory that holds only a save's files."""
    if not path.exists():
        return
    if not path.is_dir():
        raise FileExistsError(errno.EEXIST, "cannot save a detector there: it is a file, not a directory", str(path))
    for entry in path.iterdir():
        if not (entry.is_file() and _is_save_file(entry.name)):
            raise FileExistsError(errno.EEXIST, f"cannot save a detector there: it holds {entry.name!r}, which no "
                                  "save writes, and a save replaces the whole directory (save into a new or empty "
                                  "directory, or over an earlier save)", str(path))


def _remove_leftovers(path: Path) -> None:
    """Remove what saves to ``path`` that were killed left beside it (their process is gone)."""
    prefix = f".{path.name}{_SAVING}"
    for entry in path.parent.iterdir():
        if not entry.name.startswith(prefix):
            continue
        pid = entry.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:  # the save's process is gone: what it left is garbage
            shutil.rmtree(entry, ignore_errors=True)
        except OSError:  # alive (another user's, say): leave it
            pass


def _exchange(a: Path, b: Path) -> bool:
    """Swap the directories ``a`` and ``b`` atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False
    where the system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # a system that cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _new_sibling(path: Path) -> Path:
    """A new empty directory ``.NAME.saving-<pid>-<random>`` beside ``path``, of the permissions a
    plain ``mkdir`` gives (``tempfile.mkdtemp`` would make it private to its owner)."""
    while True:
        staging = path.parent / f".{path.name}{_SAVING}{os.getpid()}-{secrets.token_hex(4)}"
        try:
            staging.mkdir()
            return staging
        except FileExistsError:
            continue


def _replace_directory(path: Path, files: Mapping[str, bytes]) -> None:
    """Make ``path`` a directory of exactly ``files`` (name -> bytes, written in order), all at once:
    written into a new sibling, then renamed over ``path``; on any failure ``path`` is as it was."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_replaceable(path)
    _remove_leftovers(path)
    staging = _new_sibling(path)
    try:
        for name, data in files.items():
            write_checked(staging / name, data)
        _fsync_dir(staging)
        if not path.exists():
            os.rename(staging, path)
        elif _exchange(staging, path):  # staging now holds the previous save
            shutil.rmtree(staging, ignore_errors=True)
        else:  # two renames: the previous save is out of place only between them
            previous = staging.with_name(staging.name + "-previous")
            os.rename(path, previous)
            try:
                os.rename(staging, path)
            except BaseException:
                os.rename(previous, path)
                raise
            shutil.rmtree(previous, ignore_errors=True)
        _fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def save_detector(detector: StatefulDetector, path: str | Path) -> Path:
    """Write ``detector.get_state()`` to the directory ``path`` (created if needed).

    The save is written beside ``path`` and renamed into place once complete, so a previous save
    at ``path`` is replaced whole or not at all (see the module's docstring).

    Raises:
        TypeError: the detector has no ``get_state`` and ``from_state`` (the message says what to
            implement), or ``get_state`` gives something other than a :class:`DetectorState`.
        ValueError: the state names a detector that does not resolve to a class here, or a kind
            other than :data:`KINDS`: it could not be loaded.
        FileExistsError: ``path`` is a file, or a directory holding files that are not a save's.
        OSError: a file could not be written (the disk is full, say), or does not read back as
            written; the previous save, if any, is unchanged.
    """
    from galilai_detect.backends import BACKENDS
    from galilai_detect.backends.base import npz_bytes

    state = _state_of(detector)
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    _check_replaceable(path)  # before any work
    backend_cls = BACKENDS[state.backend] if state.copies else None
    copy_files = backend_cls.dump_copies(state.copies) if backend_cls is not None else None
    stored = copy_files is not None
    if backend_cls is not None and stored and sorted(copy_files) != sorted(backend_cls.copy_files(len(state.copies))):
        raise ValueError(f"the {backend_cls.name!r} backend dumped {sorted(copy_files)}, not the files it reads back")
    arrays = {k: np.asarray(v) for k, v in state.arrays.items()}
    files = {ARRAYS_FILE: npz_bytes(arrays), **(copy_files or {})}
    manifest = {"files": {name: hashlib.sha256(data).hexdigest() for name, data in files.items()},
                "arrays": {k: array_digest(a) for k, a in arrays.items()}}
    signature = jsonable_signature(backend_cls.signature(state.copies[0])) if backend_cls is not None else None
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "kind": state.kind, "detector": state.detector,
            "params": state.params,
            "meta": state.meta, "backend": state.backend, "n_copies": len(state.copies), "copies_stored": stored,
            "signature": signature, "manifest": manifest}
    meta = json.loads(json.dumps(meta))  # as loading will read it (tuples as lists, keys as strings)
    meta["manifest"][META_FILE] = meta_digest(meta)
    files[META_FILE] = json.dumps(meta, indent=2).encode()
    _replace_directory(path, files)
    return path


_HOW_TO_SAVE = ("implement get_state() -> galilai_detect.persistence.DetectorState (the constructor's parameters "
                "and what fit learned, as JSON-ready data and numeric arrays) and a classmethod from_state(state) "
                "that rebuilds the fitted detector from it; see 'Saving your detector' on the custom detectors page")


def _state_of(detector: Any) -> DetectorState:
    """``detector.get_state()``, checked to be a state :func:`load_detector` can load, before any file is written."""
    missing = [m for m, owner in (("get_state()", detector), ("from_state(state)", type(detector)))
               if not callable(getattr(owner, m.split("(")[0], None))]
    if missing:
        raise TypeError(f"cannot save a {type(detector).__name__}: it has no {' and no '.join(missing)}. To make it "
                        f"savable, {_HOW_TO_SAVE}")
    state = detector.get_state()
    if not isinstance(state, DetectorState):
        raise TypeError(f"{type(detector).__name__}.get_state() must return a DetectorState, got "
                        f"{type(state).__name__}; {_HOW_TO_SAVE}")
    _resolve_state_class(state.detector, state.kind, what=f"{type(detector).__name__}.get_state()")
    return state


def _device_param(cls: type, device: Any) -> str:
    """``device`` as the saved parameter of a detector of class ``cls`` (``ValueError``: ``cls``
    takes no device, or the device is not available here)."""
    import inspect

    from galilai_detect.torch_device import check_device, device_name

    if "device" not in inspect.signature(cls).parameters:
        raise ValueError(f"a {cls.__name__} takes no device (load it without device=)")
    return device_name(check_device(device))


def _resolve_state_class(name: str, kind: str, what: str) -> type:
    """The class a state's ``detector`` name and ``kind`` name (``ValueError`` saying why not)."""
    from galilai_detect.registry import resolve_detector_class, resolve_passive_detector_class

    if kind not in KINDS:
        raise ValueError(f"{what} gives a state of kind {kind!r}; use one of {KINDS}")
    resolve = resolve_passive_detector_class if kind == "passive" else resolve_detector_class
    try:
        cls = resolve(name)
    except ValueError as exc:
        raise ValueError(f"{what} names the detector {name!r}, which does not resolve here, so the save could not be "
                         f"loaded: {exc}") from exc
    if not callable(getattr(cls, "from_state", None)):
        raise ValueError(f"{what} names the detector {name!r}, whose class {cls.__name__} has no from_state(state) "
                         f"to load it with; {_HOW_TO_SAVE}")
    return cls


# -- loading ---------------------------------------------------------------------------------------
@contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Any error while reading a save becomes one :class:`CorruptDetectorError`, its cause chained."""
    try:
        yield
    except CorruptDetectorError:
        raise
    except ValueError as exc:  # the explicit checks: their message says what is wrong
        raise CorruptDetectorError(path, str(exc)) from exc
    except Exception as exc:  # the last line of defence: a check that should have been there
        raise CorruptDetectorError(path, f"{type(exc).__name__}: {exc}") from exc


def _check_files(path: Path, manifest: Any, required: Sequence[str]) -> dict[str, Any]:
    """Every file of the manifest present and matching its hash; returns the arrays' entries.

    The manifest must list exactly the ``required`` files (so no name in it points elsewhere)."""
    files = state_value(manifest, "files", dict, "the manifest")
    entries = state_value(manifest, "arrays", dict, "the manifest")
    missing = [name for name in required if name not in files]
    if missing:
        raise ValueError(f"the manifest does not list {', '.join(missing)}")
    extra = sorted(set(files) - set(required))
    if extra:  # files of copies n_copies does not count, or of another backend
        raise ValueError(f"the manifest lists {', '.join(extra)}, which n_copies and the backend do not account for")
    for name, digest in files.items():
        if not (path / name).is_file():
            raise ValueError(f"missing {name}")
        if file_digest(path / name) != digest:
            raise ValueError(f"{name} does not match its hash in the manifest (changed or truncated since it was saved)")
    return entries


def _read_arrays(path: Path, entries: Mapping[str, Any]) -> dict[str, np.ndarray]:
    with np.load(path / ARRAYS_FILE, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    if set(arrays) != set(entries):
        raise ValueError(f"{ARRAYS_FILE} holds {sorted(arrays)}, the manifest lists {sorted(entries)}")
    for k, a in arrays.items():
        if array_digest(a) != entries[k]:
            raise ValueError(f"array {k!r} of {ARRAYS_FILE} does not match its shape, dtype and hash in the manifest")
    return arrays


def _check_signatures(backend_cls: type[Any], copies: Sequence[Any], stored_signature: list[Any],
                      stored: bool) -> None:
    """``ValueError`` naming the first copy whose signature is not the one the save recorded."""
    from galilai_detect.backends.base import signature_mismatch

    for i, c in enumerate(copies):
        signature = jsonable_signature(backend_cls.signature(c))
        if signature != stored_signature:
            what = f"training env #{i}" + ("" if stored else " passed to load")
            raise ValueError(signature_mismatch(signature, stored_signature, what, "the envs it was fitted on"))


def load_detector(path: str | Path, train_envs: Sequence[gym.Env] | None = None, verify: bool = True,
                  device: Any = None) -> Any:
    """Read a detector written by :func:`save_detector`, of whatever kind it is, checked.

    Args:
        path: the directory.
        train_envs: the training envs, in the order of the fit, for a detector whose backend
            could not store its copies of them (ignored where the copies are stored).
        verify: replay what the fit recorded on the training envs' copies, stored or given
            (GalilAI: one rollout of the learned experiment per training env, a fraction of a
            second on MuJoCo, about one experiment's time per env on the step loop or pybullet),
            and refuse copies that do not reproduce it. ``False`` skips only this replay; the
            files are checked against the manifest and their content against the fit regardless.
        device: for a detector that takes ``device`` (the PNN, PEDM): the torch device to put its
            models on instead of the saved one (a save holds CPU arrays whatever the device it
            was fitted on: one fitted on a GPU loads on a CPU-only machine with ``device="cpu"``).

    Raises:
        FileNotFoundError: no ``detector.json`` at ``path``.
        ValueError: a save of another format version, missing ``train_envs`` the save needs, or
            a ``device`` that is not available here or given for a detector that takes none.
        CorruptDetectorError: anything wrong with the files or their content, training envs of
            another signature than the fit's (spaces, control timing, robot; checked even with
            ``verify=False``), or training envs whose rollouts differ from the fit's (the message
            names the first such env).
    """
    from galilai_detect.backends import BACKENDS

    path = Path(path)
    meta_file = path / META_FILE
    if not meta_file.is_file():
        raise FileNotFoundError(f"no saved detector at {path} (missing {META_FILE})")
    with _reading(path):
        try:
            meta = json.loads(meta_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{META_FILE} is not valid JSON ({exc})") from exc
        if not isinstance(meta, dict):
            raise ValueError(f"{META_FILE} does not hold an object")
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_file} is not a saved detector of format version {FORMAT_VERSION} "
                         f"(found {meta.get('format')!r} version {meta.get('version')!r}; fit and save it again)")
    with _reading(path):
        if state_value(meta, "manifest", dict, META_FILE).get(META_FILE) != meta_digest(meta):
            raise ValueError(f"{META_FILE} does not match its hash in the manifest (edited since it was saved)")
        n = state_value(meta, "n_copies", int, META_FILE)
        stored = state_value(meta, "copies_stored", bool, META_FILE)
        backend = state_value(meta, "backend", str, META_FILE)
        if n < 0 or (n and backend not in BACKENDS):
            raise ValueError(f"unknown backend {backend!r} for {n} copies; known: {sorted(BACKENDS)}")
    if n and not stored and (train_envs is None or len(train_envs) != n):
        raise ValueError(f"this detector's backend ({backend}) does not store its training envs: "
                         f"pass the same {n} train_envs, in the same order")
    with _reading(path):
        backend_cls = BACKENDS[backend] if n else None
        required = [ARRAYS_FILE, *(backend_cls.copy_files(n) if backend_cls is not None and stored else [])]
        entries = _check_files(path, state_value(meta, "manifest", dict, META_FILE), required)
        copies: list[Any] = []
        if backend_cls is not None:
            copies = backend_cls.load_copies(path, n) if stored else [backend_cls.copy_env(e) for e in train_envs or ()]
            _check_signatures(backend_cls, copies, state_value(meta, "signature", list, META_FILE), stored)
        arrays = _read_arrays(path, entries)
        kind = state_value(meta, "kind", str, META_FILE) if "kind" in meta else "active"  # saves before passive ones
        state = DetectorState(state_value(meta, "detector", str, META_FILE), state_value(meta, "params", dict, META_FILE),
                              state_value(meta, "meta", dict, META_FILE), arrays, backend, copies, kind)
        cls = _resolve_state_class(state.detector, kind, what=META_FILE)
        if device is not None:
            state = dataclasses.replace(state, params={**state.params, "device": _device_param(cls, device)})
        detector = cls.from_state(state)
    check = getattr(detector, "check_copies", None)
    if verify and callable(check):
        with _reading(path):
            try:
                check()
            except ValueError as exc:
                raise CorruptDetectorError(path, f"{exc} (load(..., verify=False) skips this check)") from exc
    return detector
