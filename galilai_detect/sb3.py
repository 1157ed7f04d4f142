"""Stable-Baselines3 integration: guarded vectorised envs and an evaluation callback with OOTD flags.

Needs ``stable-baselines3`` (``pip install galilai[sb3]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from galilai_detect.detection import Detector
from galilai_detect.wrapper import OOTDProbeWrapper

__all__ = ["make_guarded_vec_env", "OOTDEvalCallback", "evaluate_with_ootd"]


def make_guarded_vec_env(env_id: str, detector: Detector, n_envs: int = 1, seed: int | None = None,
                         env_kwargs: dict[str, Any] | None = None, vec_env_cls: type[VecEnv] | None = None,
                         **wrapper_kwargs: Any) -> VecEnv:
    """``make_vec_env`` with every sub-env wrapped in :class:`OOTDProbeWrapper`.

    ``wrapper_kwargs`` go to the wrapper (``when``, ``response``, ``fallback``, ``on_ootd``). With
    ``SubprocVecEnv`` the detector is pickled into each worker.
    """
    return make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, vec_env_cls=vec_env_cls,
                        wrapper_class=OOTDProbeWrapper, wrapper_kwargs={"detector": detector, **wrapper_kwargs})


def evaluate_with_ootd(model: Any, env: VecEnv, n_eval_episodes: int = 1, deterministic: bool = True,
                       with_p_values: bool = False) -> tuple[list[Any], ...]:
    """Episode returns of ``model`` on a guarded ``env``, with the OOTD flag and score of each episode.

    Returns ``(returns, flags, scores)``, and the p-values of the calibrated verdict as a fourth
    list with ``with_p_values=True`` (``None`` for detectors that give none).
    """
    flags: list[bool | None] = []
    scores: list[float | None] = []
    p_values: list[float | None] = []

    def record(local: dict[str, Any], _: dict[str, Any]) -> None:
        if local["done"]:
            info = local["info"]
            flags.append(info.get("ootd"))
            scores.append(info.get("ootd_score"))
            p_values.append(info.get("ootd_p_value"))

    returns, _ = evaluate_policy(model, env, n_eval_episodes=n_eval_episodes, deterministic=deterministic,
                                 return_episode_rewards=True, callback=record)
    out = ([float(r) for r in returns], flags, scores)
    return (*out, p_values) if with_p_values else out


class OOTDEvalCallback(EvalCallback):
    """``EvalCallback`` whose eval env is guarded: logs the OOTD rate next to the mean return.

    The eval env must be wrapped in :class:`OOTDProbeWrapper` (e.g. :func:`make_guarded_vec_env`).
    After each evaluation, ``eval/ootd_rate``, ``eval/mean_ootd_score`` and (for a calibrated
    verdict) ``eval/min_ootd_p_value`` are logged and the history is kept in
    :attr:`ootd_history` as ``(timestep, mean_return, ootd_rate)``.
    """

    def __init__(self, eval_env: VecEnv, **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self.ootd_history: list[tuple[int, float, float]] = []
        self._flags: list[bool] = []
        self._scores: list[float] = []
        self._p_values: list[float] = []

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        if locals_["done"]:
            info = locals_["info"]
            if info.get("ootd") is not None:
                self._flags.append(bool(info["ootd"]))
                self._scores.append(float(info["ootd_score"]))
                if info.get("ootd_p_value") is not None:
                    self._p_values.append(float(info["ootd_p_value"]))

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if evaluating:
            self._flags, self._scores, self._p_values = [], [], []
        keep_going = super()._on_step()
        if evaluating:
            rate = float(np.mean(self._flags)) if self._flags else float("nan")
            self.logger.record("eval/ootd_rate", rate)
            if self._scores:
                self.logger.record("eval/mean_ootd_score", float(np.mean(self._scores)))
            if self._p_values:
                self.logger.record("eval/min_ootd_p_value", float(np.min(self._p_values)))
            self.ootd_history.append((self.num_timesteps, float(self.last_mean_reward), rate))
        return keep_going
