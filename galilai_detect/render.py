"""Show an experiment: the same action sequence in several envs, side by side, as a GIF or MP4.

Needs an OpenGL context; on machines without a display set ``MUJOCO_GL=egl`` (or ``osmesa``)
before importing MuJoCo.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium as gym
import mujoco
import numpy as np

from galilai_detect.backends import MujocoBackend, MujocoCopy

if TYPE_CHECKING:
    from galilai_detect.detection import Detection
    from galilai_detect.galilai.detector import GalilAIDetector

__all__ = ["render_rollouts", "render_detection"]


def _frames(copy_: MujocoCopy, actions: np.ndarray, width: int, height: int) -> list[np.ndarray]:
    model = copy_.model  # rendering reads the model, never writes it
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, copy_.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)
    # A fixed camera on the robot's starting point: drift (wind, horizontal gravity) stays visible.
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = data.xpos[1] + np.array([0.8, 0.0, -0.3])
    camera.distance, camera.elevation, camera.azimuth = 4.5, -10.0, 90.0
    out = []
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for action in actions:
            data.ctrl[:] = action
            mujoco.mj_step(model, data, nstep=copy_.frame_skip)
            renderer.update_scene(data, camera)
            out.append(renderer.render().copy())
    return out


def render_rollouts(envs: Sequence[gym.Env | MujocoCopy], actions: np.ndarray, path: str | Path,
                    width: int = 240, height: int = 240, fps: int = 20) -> Path:
    """Roll ``actions (frames, action_dim)`` out in each env and write the tiled video to ``path``.

    The suffix of ``path`` picks the format (``.gif``; ``.mp4`` needs ``imageio-ffmpeg``).
    """
    import imageio.v2 as imageio

    copies = [e if isinstance(e, MujocoCopy) else MujocoBackend.copy_env(e) for e in envs]
    if not copies:
        raise ValueError("nothing to render: no envs given")
    columns = [_frames(c, np.asarray(actions, np.float64), width, height) for c in copies]
    tiled = [np.concatenate(row, axis=1) for row in zip(*columns, strict=True)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, tiled, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, tiled, fps=fps)
    return path


def render_detection(detector: "GalilAIDetector", test_env: gym.Env, detection: "Detection", path: str | Path,
                     **kwargs: int) -> Path:
    """The second search's experiment in the belief-set envs (left) and the test env (right)."""
    fitted = detector.fitted
    if fitted.backend is not MujocoBackend:
        raise ValueError("rendering needs MuJoCo envs")
    belief = [fitted.copies[i] for i in detection.info["belief_set"]]
    plan = np.asarray(detection.info["experiment"])
    actions = np.repeat(plan, detection.info["hold"], axis=0)
    return render_rollouts([*belief, MujocoBackend.copy_env(test_env)], actions, path, **kwargs)
