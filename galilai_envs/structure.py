"""Structural identities: which robot an env simulates, independent of its causal factors.

Two envs can agree in every size and bound and still be different robots (``Walker2d`` and
``HalfCheetah`` both have 9 positions, 9 velocities and 6 actuators in [-1, 1]). An env's
``structure_id`` names its robot by a short hash of the simulator's bodies, joints and actuators:
their names, kinds and how they connect, never a mass, size, friction or any other value a causal
factor changes. The experiment backends put it in their compatibility signature, so envs of
different robots cannot be run (or compared) together.
"""

from __future__ import annotations

import hashlib
import json
import re
from typing import Any

import gymnasium as gym
import mujoco

__all__ = ["hash_structure", "mujoco_structure_id", "structure_id"]


def hash_structure(name: str, parts: Any) -> str:
    """``"<name>-<16 hex digits>"``: a readable prefix (``name`` in lower case, runs of other
    characters than letters and digits as ``_``) and a hash of ``name`` and ``parts`` (JSON-serialisable)."""
    text = json.dumps([name, parts], sort_keys=True, separators=(",", ":"))
    prefix = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "model"
    return f"{prefix}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"


def mujoco_structure_id(model: mujoco.MjModel) -> str:
    """The structural identity of a compiled MuJoCo model.

    Hashes the model's name and, for every body, joint, geom, site, actuator, tendon and equality
    constraint, its name and kind and what it attaches to (parent body, joint type, actuator
    transmission), plus the state sizes. Mass, inertia, friction, damping, gear, geometry sizes
    and options (gravity, wind) are left out: they are what causal factors change.
    """
    def names(kind: mujoco.mjtObj, count: int) -> list[str]:
        return [mujoco.mj_id2name(model, kind, i) or "" for i in range(count)]

    obj = mujoco.mjtObj
    parts = {
        "sizes": [model.nq, model.nv, model.nu, model.na, model.nmocap],
        "bodies": [names(obj.mjOBJ_BODY, model.nbody), model.body_parentid.tolist()],
        "joints": [names(obj.mjOBJ_JOINT, model.njnt), model.jnt_type.tolist(), model.jnt_bodyid.tolist()],
        "geoms": [names(obj.mjOBJ_GEOM, model.ngeom), model.geom_type.tolist(), model.geom_bodyid.tolist()],
        "sites": [names(obj.mjOBJ_SITE, model.nsite), model.site_bodyid.tolist()],
        "actuators": [names(obj.mjOBJ_ACTUATOR, model.nu), model.actuator_trntype.tolist(),
                      model.actuator_trnid.tolist()],
        "tendons": names(obj.mjOBJ_TENDON, model.ntendon),
        "equalities": [names(obj.mjOBJ_EQUALITY, model.neq), model.eq_type.tolist()],
    }
    # The model's own name (``<mujoco model="...">``) is the first entry of its names buffer.
    name = bytes(model.names).split(b"\0", 1)[0].decode()
    return hash_structure(name, parts)


def structure_id(env: gym.Env) -> str | None:
    """The structural identity of ``env`` (of its unwrapped base), or ``None`` if unknown.

    The env's own ``structure_id`` if it has one (every GalilAI env does), else that of its
    MuJoCo model if it holds one in ``model`` (any Gymnasium MuJoCo env, so a plain ``Hopper-v5``
    matches ``GalilAI/Hopper-v0``), else ``None``: no structural check for such envs.
    """
    base = env.unwrapped
    own = getattr(base, "structure_id", None)
    if isinstance(own, str):
        return own
    model = getattr(base, "model", None)
    return mujoco_structure_id(model) if isinstance(model, mujoco.MjModel) else None
