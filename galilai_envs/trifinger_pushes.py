"""Force-controlled pushes: closed-loop experiments for TriFinger that meet the cube wherever it is.

Open-loop torque plans touch the cube only by chance, and how often depends steeply on its size
(the results page's block-mass study). A push here is three numbers: a direction in the table
plane (rad), a force (N) and a height above the table (m). Over one piece of a plan the finger
behind the cube (for that direction) moves behind the cube's *observed* centre in its first
quarter, comes down to the height in the second, then pushes: along the direction it applies the
set force through a damper (``force - kd v``), across it and in height a spring holds it on the
line through the cube's centre. Once it meets the cube, both slide at the speed where the push
less the damper equals the cube's friction, whatever the cube's size, so the outcome carries the
cube's mass. The other fingers hold their rest positions.

The controller reads what the robot observes (joint angles and velocities, the cube's position)
and a *nominal* copy of the robot (its Jacobians, and the fingers' weight at nominal gravity),
never an env's model: a copy's factors reach it only through what it sees. Torques are clipped to
the motors' 0.36 N m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME
from galilai_envs.trifinger_factors import MAX_TORQUE
from galilai_envs.trifinger_mujoco import CUBE, build_trifinger_model

__all__ = ["TriFingerPushes", "PushPolicy", "PUSH_LOW", "PUSH_HIGH"]

#: Bounds of one push: direction (rad), force (N), height of the fingertip above the table (m).
#: Up to 1.2 N, a push slides every cube of the training masses against its friction (0.1 m g:
#: 0.49 N at the nominal 0.5 kg); 12-30 mm is below the top of the smallest cube (47 mm).
PUSH_LOW = np.array([-math.pi, 0.2, 0.012])
PUSH_HIGH = np.array([math.pi, 1.2, 0.03])
_N_JOINTS = 9
#: The fingertips' angles about the arena centre at rest (the 0, 120 and 240 degree fingers).
_REST_ANGLE = np.radians([33.0, -87.0, 153.0])
#: How far behind the cube's centre the finger waits (m): clear of the largest cube (43.5 mm half-edge) and its tip.
_BEHIND = 0.075


class TriFingerPushes:
    """Joint torques for force-controlled pushes, from observations (see the module docstring).

    Args:
        kp: the fingertip springs' stiffness (N/m).
        kd: the fingertip dampers' coefficient (N s/m); a free push moves at ``force / kd``.
    """

    def __init__(self, kp: float = 300.0, kd: float = 5.0) -> None:
        if not (math.isfinite(kp) and kp > 0 and math.isfinite(kd) and kd > 0):
            raise ValueError(f"kp and kd must be positive, got {kp!r} and {kd!r}")
        self.kp, self.kd = float(kp), float(kd)
        self.model = build_trifinger_model()
        self.data = mujoco.MjData(self.model)
        lower = [self.model.body(f"finger_lower_link_{a}").id for a in (0, 120, 240)]
        # the fingertip: the lowest geom of each lower link (the URDF's tip link, fused into it)
        self.tips = [min((g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == b),
                         key=lambda g: self.model.geom_pos[g, 2]) for b in lower]
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key(EXPERIMENT_KEYFRAME).id)
        mujoco.mj_forward(self.model, self.data)
        self.rest = np.array([self.data.geom_xpos[g] for g in self.tips])
        self._jac = np.zeros((3, self.model.nv))
        self._bias = np.zeros(self.model.nv)

    def __reduce__(self) -> tuple:
        # rebuilt from its gains (the nominal model is a constant): a few bytes to a worker process
        return TriFingerPushes, (self.kp, self.kd)

    def torques(self, joints: np.ndarray, velocities: np.ndarray, cube: np.ndarray, pushes: np.ndarray,
                phase: float) -> np.ndarray:
        """Motor commands in [-1, 1], ``(n, 9)``, for ``n`` robots.

        Args:
            joints: ``(n, 9)`` observed joint angles (rad).
            velocities: ``(n, 9)`` observed joint velocities (rad/s).
            cube: ``(n, 3)`` the cube's observed centre (m).
            pushes: ``(n, 3)`` each robot's push (direction, force, height).
            phase: how far into the push (0 to 1): behind, down, then push.
        """
        n = len(joints)
        tips, jacs, weight = self.kinematics(np.asarray(joints, dtype=np.float64))
        angle, force, height = (np.asarray(pushes, dtype=np.float64)[:, k] for k in range(3))
        u = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], axis=1)
        # the finger whose rest position lies most nearly behind the cube for each push's direction
        pusher = np.argmin(np.abs(np.angle(np.exp(1j * (_REST_ANGLE - angle[:, None] - math.pi)))), axis=1)
        velocity = np.einsum("nfij,nj->nfi", jacs, velocities)  # (robots, fingers, xyz) fingertip velocities
        force_on = self.kp * (self.rest - tips) - self.kd * velocity  # every finger held at rest ...
        rows = np.arange(n)
        tip, v = tips[rows, pusher], velocity[rows, pusher]
        if phase < 0.5:  # ... but the pusher: behind the cube, then down to the push's height
            behind = cube - _BEHIND * u
            z = self.rest[pusher, 2] if phase < 0.25 else height
            push = self.kp * (np.column_stack([behind[:, 0], behind[:, 1], z]) - tip) - self.kd * v
        else:  # ... which pushes: the set force along the line, springs across it and in height
            off = tip - cube
            off[:, 2] = tip[:, 2] - height
            across = off - np.sum(off * u, axis=1, keepdims=True) * u
            push = force[:, None] * u - self.kp * across - self.kd * v
        force_on[rows, pusher] = push
        torque = np.einsum("nfij,nfi->nj", jacs, force_on)
        return np.clip((torque + weight) / MAX_TORQUE, -1.0, 1.0)

    def kinematics(self, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each row of joint angles, the nominal robot's fingertip positions ``(n, 3, 3)``,
        their Jacobians in the fingers' joints ``(n, 3, 3, 9)`` and the joint torques that hold
        the fingers' weight at nominal gravity ``(n, 9)``: MuJoCo's own kinematics, row by row."""
        m, d, n = self.model, self.data, len(joints)
        tips, jacs, weight = np.empty((n, 3, 3)), np.empty((n, 3, 3, _N_JOINTS)), np.empty((n, _N_JOINTS))
        for r in range(n):
            d.qpos[:_N_JOINTS] = joints[r]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for i, g in enumerate(self.tips):
                tips[r, i] = d.geom_xpos[g]
                mujoco.mj_jacGeom(m, d, self._jac, None, g)
                jacs[r, i] = self._jac[:, :_N_JOINTS]
            mujoco.mj_rne(m, d, 0, self._bias)  # cvel stays zero: the weight alone, no velocity terms
            weight[r] = self._bias[:_N_JOINTS]
        return tips, jacs, weight

    def mujoco_policy(self, model: mujoco.MjModel, hold: int) -> "PushPolicy":
        """A closed-loop policy for :meth:`MujocoBackend.rollout_closed_loop
        <galilai_detect.backends.MujocoBackend.rollout_closed_loop>` on copies of ``model`` (the
        MuJoCo engine's build; only its layout is read): frames are ``[qpos, qvel]``, parameters
        one push per frame, ``hold`` frames per push."""
        cube_q, nq = int(model.joint(CUBE).qposadr[0]), model.nq
        return self._policy(hold, slice(0, _N_JOINTS), slice(nq, nq + _N_JOINTS), slice(cube_q, cube_q + 3))

    def observation_policy(self, hold: int) -> "PushPolicy":
        """The same on the envs' own observations (either engine's layout: joint angles,
        velocities, then the cube's position), for a step loop."""
        return self._policy(hold, slice(0, _N_JOINTS), slice(_N_JOINTS, 2 * _N_JOINTS),
                            slice(2 * _N_JOINTS, 2 * _N_JOINTS + 3))

    def _policy(self, hold: int, joints: slice, velocities: slice, cube: slice) -> "PushPolicy":
        if hold < 4:
            raise ValueError(f"a push needs at least 4 frames (behind, down, push), got hold={hold!r}")
        return PushPolicy(self, hold, joints, velocities, cube)


@dataclass(frozen=True)
class PushPolicy:
    """A closed-loop policy of pushes (:data:`~galilai_detect.backends.base.ClosedLoopPolicy`): the
    controller fed frames laid out with the joint angles, velocities and the cube's centre at the
    given slices, ``hold`` frames per push. Plain data, so it pickles to worker processes."""

    controller: TriFingerPushes
    hold: int
    joints: slice
    velocities: slice
    cube: slice

    def __call__(self, frames: np.ndarray, params: np.ndarray, step: int) -> np.ndarray:
        return self.controller.torques(frames[:, self.joints], frames[:, self.velocities], frames[:, self.cube],
                                       params, (step % self.hold) / self.hold)
