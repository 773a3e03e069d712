"""Stable-Baselines3 adapter: the batched JAX environment as an SB3 ``VecEnv``.

SB3's own ``DummyVecEnv`` steps environments one by one in Python; :class:`SB3VecEnv` steps all
of them in one compiled call. SB3 conventions are followed: ``dones = terminated | truncated``,
automatic reset, and for each finished episode ``info["terminal_observation"]`` and
``info["TimeLimit.truncated"]`` (True here: episodes are only ever truncated), which SB3's PPO
uses to bootstrap the value of truncated episodes.

Requires the optional extra ``sb3`` (``pip install 'wavefront-rl[sb3]'``).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from .gym_env import PhaseDiversityVectorEnv


class SB3VecEnv(VecEnv):
    """``num_envs`` phase-diversity environments as one SB3 ``VecEnv``.

    Parameters
    ----------
    num_envs : int
        Number of environments.
    seed : int, optional
        Seed of the first reset (SB3 calls :meth:`seed` before :meth:`reset` when it has one).
    **params
        Any :class:`~wavefront_rl.env.params.EnvParams` field.
    """

    def __init__(self, num_envs: int = 8, seed: int | None = None, **params):
        self.venv = PhaseDiversityVectorEnv(num_envs, **params)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._seed = seed
        self._actions = None

    @property
    def params(self):
        return self.venv.params

    def reset(self):
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None
        return np.array(obs)  # a writable copy: torch refuses read-only buffers

    def step_async(self, actions):
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self):
        obs, rewards, term, trunc, infos = self.venv.step(self._actions)
        dones = term | trunc
        keys = ("strehl", "strehl_measured", "strehl_on_axis", "strehl_peak", "residual_rms_nm")
        out = [{k: float(infos[k][i]) for k in keys} for i in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            out[i]["terminal_observation"] = infos["final_obs"][i]
            out[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
        return np.array(obs), rewards.astype(np.float32), dones, out

    def seed(self, seed: int | None = None):
        self._seed = seed
        return [seed] * self.num_envs

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError("SB3VecEnv has no per-environment methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))
