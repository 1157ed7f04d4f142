"""Writing causal factors into a MuJoCo model, always relative to its nominal (compiled) values.

Kept apart from the env classes so the detectors' experiment backend can reason about the same
fields, and so that every write is one small, testable function.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from galilai_envs.factors import FactorSpec, specs_by_name

__all__ = ["LOCOMOTION_FACTORS", "FLUID_FACTORS", "SCALE_KINDS", "VALUE_KINDS", "FactorTarget", "MujocoFactorWriter",
           "model_names", "element_plural", "AIR_DENSITY", "AIR_VISCOSITY"]

#: Air at 20 degrees C and sea level; used only while ``wind`` is non-zero (see ``wind`` below).
AIR_DENSITY = 1.204  # kg/m^3
AIR_VISCOSITY = 1.81e-5  # Pa s

LOCOMOTION_FACTORS = specs_by_name(
    FactorSpec("mass", 1.0, 0.05, 5.0, "x nominal",
               "scale of every body's mass and inertia", "body_mass, body_inertia"),
    FactorSpec("friction", 1.0, 0.05, 5.0, "x nominal",
               "scale of every geom's friction (sliding, torsional, rolling)", "geom_friction"),
    FactorSpec("gravity", -9.81, -30.0, 0.0, "m/s^2",
               "vertical gravity (negative pulls down)", "opt.gravity[2]"),
    FactorSpec("gravity_x", 0.0, -30.0, 30.0, "m/s^2",
               "horizontal gravity along +x (the paper's 'wind')", "opt.gravity[0]"),
    FactorSpec("wind", 0.0, -30.0, 30.0, "m/s",
               "air speed along +x through MuJoCo's fluid model, with air's density and viscosity",
               "opt.wind[0], opt.density, opt.viscosity"),
    FactorSpec("damping", 1.0, 0.0, 10.0, "x nominal",
               "scale of the actuated joints' damping", "dof_damping (actuated joints)"),
    FactorSpec("actuator_strength", 1.0, 0.0, 2.0, "x nominal",
               "scale of actuator gear (below 1: a weakened or broken actuator)", "actuator_gear[:, 0]"),
)


#: The kinds of factor a :class:`MujocoFactorWriter` writes. Scale kinds multiply a field of a set
#: of elements (by default all of them, or the actuated joints for ``damping``); value kinds set an
#: option of the model.
SCALE_KINDS = {"mass": "body", "friction": "geom", "damping": "joint", "actuator_strength": "actuator"}
VALUE_KINDS = ("gravity", "gravity_x", "wind", "fluid_density", "fluid_viscosity")
_OBJ = {"body": mujoco.mjtObj.mjOBJ_BODY, "geom": mujoco.mjtObj.mjOBJ_GEOM,
        "joint": mujoco.mjtObj.mjOBJ_JOINT, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR}
_PLURAL = {"body": "bodies", "geom": "geoms", "joint": "joints", "actuator": "actuators"}
#: Options of fluid models, beside the standard factors (the Swimmer's water, a user's own fluid).
FLUID_FACTORS = specs_by_name(
    FactorSpec("fluid_density", 0.0, 0.0, 20000.0, "kg/m^3",
               "density of the medium (MuJoCo's fluid model; quadratic drag and buoyancy)", "opt.density"),
    FactorSpec("fluid_viscosity", 0.0, 0.0, 10.0, "Pa s",
               "viscosity of the medium (MuJoCo's fluid model; linear drag)", "opt.viscosity"),
)


@dataclass(frozen=True)
class FactorTarget:
    """Where a factor is written: its kind and, for a scale kind, which elements it scales.

    Attributes:
        kind: one of :data:`SCALE_KINDS` or :data:`VALUE_KINDS`.
        names: the model's elements the factor scales (bodies for ``mass``, geoms for
            ``friction``, joints for ``damping``, actuators for ``actuator_strength``); ``None``:
            the kind's default set (every element; the actuated joints for ``damping``).
        exclude: elements left out of the default set.
    """

    kind: str
    names: tuple[str, ...] | None = None
    exclude: tuple[str, ...] = ()

    @classmethod
    def of(cls, name: str) -> "FactorTarget":
        """The target a factor's name implies: ``"mass"`` (every body), ``"mass:torso"`` (the
        body ``torso``), ``"friction:foot_geom"``, ``"damping:hip"``, ``"actuator_strength:thigh"``..."""
        kind, sep, element = name.partition(":")
        if sep:
            if kind not in SCALE_KINDS or not element:
                raise ValueError(f"factor {name!r}: a factor on a named element is '<kind>:<name>' with kind one "
                                 f"of {sorted(SCALE_KINDS)}, e.g. 'mass:torso', 'damping:hip'")
            return cls(kind, (element,))
        if kind not in SCALE_KINDS and kind not in VALUE_KINDS:
            raise ValueError(f"factor {name!r} has no target: its name is none of {sorted(SCALE_KINDS)} or "
                             f"{list(VALUE_KINDS)}, nor '<kind>:<element name>'; give its FactorTarget")
        return cls(kind)


def element_plural(element: str) -> str:
    """``"bodies"`` for ``"body"``, and so on (in messages)."""
    return _PLURAL[element]


def model_names(model: mujoco.MjModel, element: str) -> list[str]:
    """The names of ``model``'s elements of one kind (``"body"``, ``"geom"``, ``"joint"``, ``"actuator"``)."""
    count = {"body": model.nbody, "geom": model.ngeom, "joint": model.njnt, "actuator": model.nu}[element]
    return [mujoco.mj_id2name(model, _OBJ[element], i) or "" for i in range(count)]


def _ratio(current: np.ndarray, nominal: np.ndarray) -> float:
    """The scale that maps ``nominal`` onto ``current`` (1.0 if there is nothing to scale)."""
    total = float(np.abs(nominal).sum())
    return float(np.abs(current).sum()) / total if total > 0 else 1.0


class MujocoFactorWriter:
    """Remembers a model's nominal fields and writes factors relative to them.

    Writes never compound: each one starts from the nominal copy. ``mj_setConst`` recomputes the
    constants that depend on masses (at nominal values it reproduces the compiled model exactly).

    Args:
        model: the compiled model, at its nominal values.
        specs: the factors, by name (default: the seven locomotion factors).
        targets: name -> :class:`FactorTarget` for factors whose name does not say where they go
            (e.g. Pusher's ``object_mass``); the others follow :meth:`FactorTarget.of`.

    Two factors of one scale kind may cover the same element only if one of them is the kind's
    default set: the named one then multiplies on top of it (``mass=2, mass:torso=1.5``: the torso
    at 3 x nominal, the other bodies at 2 x). Raises ``ValueError`` naming the model's elements
    for an element the model does not have, and for a factor with nothing to scale (all nominal
    values zero), before changing the model.
    """

    def __init__(self, model: mujoco.MjModel, specs: Mapping[str, FactorSpec] = LOCOMOTION_FACTORS,
                 targets: Mapping[str, FactorTarget] | None = None) -> None:
        targets = dict(targets or {})
        unknown = sorted(set(targets) - set(specs))
        if unknown:
            raise ValueError(f"targets for factors {unknown} that are not among the factors {list(specs)}")
        self.targets = {name: targets.get(name) or FactorTarget.of(name) for name in specs}
        self.body_mass = model.body_mass.copy()
        self.body_inertia = model.body_inertia.copy()
        self.geom_friction = model.geom_friction.copy()
        self.gravity = model.opt.gravity.copy()
        self.wind = model.opt.wind.copy()
        self.density = float(model.opt.density)
        self.viscosity = float(model.opt.viscosity)
        self.actuator_gear = model.actuator_gear.copy()
        self.dof_damping = model.dof_damping.copy()
        joints = model.actuator_trnid[model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT, 0]
        self.actuated_dofs = np.unique(model.jnt_dofadr[joints])
        self._nominal = {"mass": self.body_mass, "friction": self.geom_friction[:, 0],
                         "damping": self.dof_damping, "actuator_strength": self.actuator_gear[:, 0]}
        # name -> indices into the kind's field (bodies, geoms, dofs, actuators)
        self.indices: dict[str, np.ndarray] = {}
        self._default: dict[str, str] = {}  # kind -> the factor on its default set
        for name, target in self.targets.items():
            if target.kind in VALUE_KINDS:
                if target.names is not None or target.exclude:
                    raise ValueError(f"factor {name!r}: a {target.kind!r} factor acts on the whole model, not on elements")
                continue
            if target.kind not in SCALE_KINDS:
                raise ValueError(f"factor {name!r}: unknown kind {target.kind!r}; kinds: "
                                 f"{sorted(SCALE_KINDS)} and {list(VALUE_KINDS)}")
            idx = self._select(model, name, target)
            if not float(np.abs(self._nominal[target.kind][idx]).sum()) > 0:
                raise ValueError(f"factor {name!r}: nothing to scale, the nominal {target.kind} of "
                                 f"{'these elements' if target.names else 'the model'} is zero; leave the factor out")
            self.indices[name] = idx
            if target.names is None:
                if target.kind in self._default:
                    raise ValueError(f"factors {self._default[target.kind]!r} and {name!r} both scale the "
                                     f"default set of {target.kind!r}")
                self._default[target.kind] = name
        covered: dict[str, dict[int, str]] = {kind: {} for kind in SCALE_KINDS}  # per kind: index -> named factor
        for name, target in self.targets.items():
            if target.kind not in SCALE_KINDS or target.names is None:
                continue
            idx, default = self.indices[name], self._default.get(target.kind)
            if default is not None and 0 < np.isin(idx, self.indices[default]).sum() < len(idx):
                raise ValueError(f"factor {name!r}: {default!r} scales some of its {SCALE_KINDS[target.kind]}s and "
                                 "not the others, so it cannot be read back; split it in two")
            for i in idx.tolist():
                if i in covered[target.kind]:
                    raise ValueError(f"factors {covered[target.kind][i]!r} and {name!r} both scale the same "
                                     f"{SCALE_KINDS[target.kind]}")
                covered[target.kind][i] = name
        # A default factor reads back from the elements no named factor multiplies.
        self._readback: dict[str, np.ndarray] = {}
        for kind, name in self._default.items():
            rest = np.array([i for i in self.indices[name].tolist() if i not in covered[kind]], dtype=int)
            if not float(np.abs(self._nominal[kind][rest]).sum()) > 0:
                raise ValueError(f"factor {name!r}: the named {kind} factors cover all of it, so it cannot be read "
                                 "back from the model; leave it out or name fewer elements")
            self._readback[name] = rest

    def _select(self, model: mujoco.MjModel, name: str, target: FactorTarget) -> np.ndarray:
        """Indices into the kind's field (bodies, geoms, dofs, actuators) of ``target``'s elements."""
        element = SCALE_KINDS[target.kind]
        names = model_names(model, element)
        for n in (*(target.names or ()), *target.exclude):
            if n not in names:
                raise ValueError(f"factor {name!r}: the model has no {element} named {n!r}; its {_PLURAL[element]}: "
                                 f"{[x for x in names if x]}")
        if target.names is None:
            if target.kind == "damping":
                picked = self.actuated_dofs.tolist()
            else:
                picked = list(range(len(names)))
        else:
            picked = [names.index(n) for n in target.names]
            if target.kind == "damping":  # a joint's degrees of freedom (a ball joint has three)
                picked = [d for j in picked for d in self._joint_dofs(model, j)]
        drop = [names.index(n) for n in target.exclude]
        if target.kind == "damping":
            drop = [d for j in drop for d in self._joint_dofs(model, j)]
        return np.array([i for i in picked if i not in drop], dtype=int)

    @staticmethod
    def _joint_dofs(model: mujoco.MjModel, joint: int) -> list[int]:
        width = {mujoco.mjtJoint.mjJNT_FREE: 6, mujoco.mjtJoint.mjJNT_BALL: 3}.get(model.jnt_type[joint], 1)
        start = int(model.jnt_dofadr[joint])
        return list(range(start, start + width))

    def _scales(self, kind: str, size: int, values: Mapping[str, float]) -> np.ndarray | None:
        """Per element of ``kind``'s field, the product of the factors covering it (``None``: no factor)."""
        names = [n for n, t in self.targets.items() if t.kind == kind]
        if not names:
            return None
        scale = np.ones(size)
        for n in sorted(names, key=lambda n: self.targets[n].names is not None):  # the default set first
            scale[self.indices[n]] *= values[n]
        return scale

    def write(self, model: mujoco.MjModel, data: mujoco.MjData, values: Mapping[str, float]) -> None:
        """Write ``values`` (every factor of the writer) into ``model``; ``data`` is scratch space."""
        mass = self._scales("mass", len(self.body_mass), values)
        model.body_mass[:] = self.body_mass if mass is None else self.body_mass * mass
        model.body_inertia[:] = self.body_inertia if mass is None else self.body_inertia * mass[:, None]
        friction = self._scales("friction", len(self.geom_friction), values)
        model.geom_friction[:] = self.geom_friction if friction is None else self.geom_friction * friction[:, None]
        model.opt.gravity[:] = self.gravity
        for name, target in self.targets.items():
            if target.kind == "gravity":
                model.opt.gravity[2] = values[name]
            elif target.kind == "gravity_x":
                model.opt.gravity[0] = values[name]
        model.opt.wind[:] = self.wind
        model.opt.density, model.opt.viscosity = self.density, self.viscosity
        wind = next((values[n] for n, t in self.targets.items() if t.kind == "wind"), 0.0)
        if wind != 0.0:
            model.opt.wind[0] = wind
            if self.density == 0.0 and self.viscosity == 0.0:
                # In a vacuum the fluid model acts only with a density: air while the wind blows. At
                # zero wind the model keeps the base env's vacuum, so nominal physics stays
                # bit-identical. A model with a medium of its own (Swimmer's water) keeps it.
                model.opt.density, model.opt.viscosity = AIR_DENSITY, AIR_VISCOSITY
        for name, target in self.targets.items():
            if target.kind == "fluid_density":
                model.opt.density = values[name]
            elif target.kind == "fluid_viscosity":
                model.opt.viscosity = values[name]
        damping = self._scales("damping", len(self.dof_damping), values)
        model.dof_damping[:] = self.dof_damping if damping is None else self.dof_damping * damping
        gear = self._scales("actuator_strength", len(self.actuator_gear), values)
        model.actuator_gear[:, 0] = self.actuator_gear[:, 0] if gear is None else self.actuator_gear[:, 0] * gear
        mujoco.mj_setConst(model, data)

    def read(self, model: mujoco.MjModel) -> dict[str, float]:
        """Read every factor back from ``model``'s fields."""
        current = {"mass": model.body_mass, "friction": model.geom_friction[:, 0],
                   "damping": model.dof_damping, "actuator_strength": model.actuator_gear[:, 0]}
        out: dict[str, float] = {}
        for name, target in self.targets.items():  # the default sets first: the named ones divide by them
            if target.kind in SCALE_KINDS and target.names is None:
                idx = self._readback[name]
                out[name] = _ratio(current[target.kind][idx], self._nominal[target.kind][idx])
        for name, target in self.targets.items():
            kind = target.kind
            if kind in SCALE_KINDS and target.names is not None:
                idx = self.indices[name]
                ratio = _ratio(current[kind][idx], self._nominal[kind][idx])
                default = self._default.get(kind)
                if default is not None and np.isin(idx, self.indices[default]).all():
                    ratio /= out[default]
                out[name] = ratio
            elif kind == "gravity":
                out[name] = float(model.opt.gravity[2])
            elif kind == "gravity_x":
                out[name] = float(model.opt.gravity[0])
            elif kind == "wind":
                out[name] = float(model.opt.wind[0])
            elif kind == "fluid_density":
                out[name] = float(model.opt.density)
            elif kind == "fluid_viscosity":
                out[name] = float(model.opt.viscosity)
        return {name: out[name] for name in self.targets}
