"""Gymnasium interfaces around the functional JAX core.

* :class:`PhaseDiversityEnv`, registered as ``"wavefront_rl/PhaseDiversity-v0"``:
  ``gymnasium.make("wavefront_rl/PhaseDiversity-v0", snr=30, n_modes=10, ...)`` with any field
  of :class:`~wavefront_rl.env.params.EnvParams` as keyword argument.
* :class:`PhaseDiversityVectorEnv`, the batched ``VectorEnv`` behind
  ``gymnasium.make_vec(..., num_envs, vectorization_mode="vector_entry_point")``: one jit-compiled
  call steps all environments.

Randomness: each wrapper keeps a JAX key. ``reset(seed=s)`` sets it to ``PRNGKey(s)``; every
``reset`` and ``step`` then splits it as ``key, sub = jax.random.split(key)`` and passes ``sub``
to the functional core, so the same seed gives the same observations as the core called with
the same keys (tested). Without a seed the first key is drawn from Gymnasium's ``np_random``.

``reset(options={"aberration_nm": c})`` replays a given aberration (``n_modes`` values, nm RMS,
Noll 2 ..; ``(num_envs, n_modes)`` for the vector env).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import jax
import numpy as np
from gymnasium.vector.utils import batch_space

from . import core
from .params import EnvParams

ENV_ID = "wavefront_rl/PhaseDiversity-v0"


def make_params(**kwargs) -> EnvParams:
    """``EnvParams(**kwargs)`` with a ``ValueError`` naming unknown parameters."""
    unknown = sorted(set(kwargs) - set(EnvParams.field_names()))
    if unknown:
        raise ValueError(
            f"unknown environment parameter(s) {unknown}; allowed: {', '.join(EnvParams.field_names())}"
        )
    return EnvParams(**kwargs)


@functools.lru_cache(maxsize=16)
def _compiled(params: EnvParams):
    """Jit-compiled single and batched functions for one parameter set."""

    def reset_to_single(key, aberration):
        return core.reset_to(key, aberration, params)

    def reset_single(key):
        k_screen, k_noise = jax.random.split(key)
        return reset_to_single(k_noise, core.sample_screen(k_screen, params))

    def step_single(key, state, action):
        return core.step(key, state, action, params)

    def vec_reset(key, n):  # core.reset_batch, with the reset infos
        return jax.vmap(reset_single)(jax.random.split(key, n))

    def vec_reset_to(key, aberrations):
        return jax.vmap(reset_to_single)(jax.random.split(key, aberrations.shape[0]), aberrations)

    def vec_step(wrapper_key, state, action):
        # the wrapper's key split (``_JaxKeyed._next_key``) is done here rather than as a
        # separate eager dispatch before every step
        wrapper_key, key = jax.random.split(wrapper_key)
        k_step, k_reset = jax.random.split(key)
        n = action.shape[0]
        obs, state, reward, term, trunc, info = jax.vmap(step_single)(
            jax.random.split(k_step, n), state, action
        )
        done = term | trunc

        new_obs, new_state = core.autoreset(k_reset, done, obs, state, params)
        # everything the wrapper hands back, fetched in one transfer
        host = (new_obs, reward, term, trunc, info, obs, new_state.aberration_nm)
        return wrapper_key, new_state, host

    return {
        "reset": jax.jit(reset_single),
        "reset_to": jax.jit(reset_to_single),
        "step": jax.jit(step_single),
        "vec_reset": jax.jit(vec_reset, static_argnums=1),
        "vec_reset_to": jax.jit(vec_reset_to),
        "vec_step": jax.jit(vec_step),
    }


def _host(tree) -> dict[str, Any]:
    return {k: np.asarray(v) for k, v in tree.items()}


def _host_info(info) -> dict[str, Any]:
    """One environment's info as Python numbers: floats, and the bank's bench index an int."""
    return {k: (int(v) if k == "bench" else float(v)) for k, v in info.items()}


def _aberration_option(options: dict | None):
    """The ``aberration_nm`` reset option (or None); any other option is a ``ValueError``."""
    options = dict(options or {})
    aberration = options.pop("aberration_nm", None)
    if options:
        raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: ['aberration_nm']")
    return aberration


class _JaxKeyed:
    """The wrappers' JAX key: each ``reset``/``step`` consumes ``split(key)[1]`` (module docstring)."""

    _key = None

    def _next_key(self):
        self._key, sub = jax.random.split(self._key)
        return sub


class PhaseDiversityEnv(_JaxKeyed, gym.Env):
    """One phase-diversity wavefront-correction environment (see the module docstring).

    Observation: ``Box`` of ``2 M^2 + n_actuators`` float32 (in-focus image, diversity image,
    previous DM command). Action: ``Box(-1, 1, (n_actuators,))``, the absolute DM shape in
    units of ``params.resolved_action_scale_nm``; finite out-of-range values are clipped, NaN,
    infinite or wrongly shaped actions raise ``ValueError``. ``info``: ``strehl`` (noise-free) and
    ``strehl_measured`` under ``strehl_definition``, ``strehl_on_axis`` and ``strehl_peak``
    (noise-free, both definitions), ``residual_rms_nm``, and after a reset ``aberration_nm``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **params):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.params = make_params(**params)
        low, high = core.observation_bounds(self.params)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.params.n_actuators,), np.float32)
        self._fns = _compiled(self.params)
        self._key = None
        self._state = None
        self._last_obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        elif self._key is None:
            self._key = jax.random.PRNGKey(int(self.np_random.integers(2**31 - 1)))
        aberration = _aberration_option(options)
        key = self._next_key()
        if aberration is None:
            obs, state, info = self._fns["reset"](key)
        else:
            c = core.validate_aberration(aberration, self.params)
            if c.ndim != 1:
                raise ValueError(f"aberration_nm must have shape ({self.params.n_modes},), got {c.shape}")
            _, k_noise = jax.random.split(key)
            obs, state, info = self._fns["reset_to"](k_noise, c)
        self._state = state
        info = _host_info(info)
        info["aberration_nm"] = np.asarray(state.aberration_nm)
        self._last_obs = np.asarray(obs)
        return self._last_obs, info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = core.validate_command(action, self.params)
        obs, self._state, reward, term, trunc, info = self._fns["step"](self._next_key(), self._state, a)
        self._last_obs = np.asarray(obs)
        return (self._last_obs, float(reward), bool(term), bool(trunc),
                _host_info(info))

    def render(self):
        if self.render_mode != "rgb_array" or self._last_obs is None:
            return None
        return render_observation(self._last_obs, self.params)


def render_observation(obs, params: EnvParams, zoom: int = 8) -> np.ndarray:
    """RGB picture (uint8) of both images of an observation, side by side, square-root stretch."""
    m = params.detector_pixels
    imgs = np.asarray(obs)[: 2 * m * m].reshape(2, m, m) / params.instrument.channel_scale[:, None, None]
    tiles = [np.sqrt(np.clip(i / max(i.max(), 1e-12), 0, 1)) for i in imgs]
    gray = np.concatenate([tiles[0], np.ones((m, 1)), tiles[1]], axis=1)
    gray = np.kron(gray, np.ones((zoom, zoom)))
    return (np.stack([gray] * 3, axis=-1) * 255).astype(np.uint8)


class PhaseDiversityVectorEnv(_JaxKeyed, gym.vector.VectorEnv):
    """``num_envs`` environments stepped together by one jit-compiled JAX call.

    Autoreset mode ``SAME_STEP`` (declared in ``metadata["autoreset_mode"]``): when an episode
    ends (it is truncated after ``episode_length`` steps), the environment is reset inside the
    same ``step`` call, the returned observation is the first of the new episode, and the last
    observation of the finished episode is in ``infos["final_obs"]`` (an object array, ``None``
    where no episode ended; mask ``infos["_final_obs"]``). ``infos["final_info"]`` holds the
    finished episodes' ``strehl``, ``strehl_measured``, ``strehl_on_axis``, ``strehl_peak`` and
    ``residual_rms_nm``, and
    ``infos["aberration_nm"]`` the new screens.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, **params):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        params.pop("render_mode", None)
        self.params = make_params(**params)
        self.num_envs = num_envs
        low, high = core.observation_bounds(self.params)
        self.single_observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.params.n_actuators,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._fns = _compiled(self.params)
        self._key = None
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            if not isinstance(seed, int):
                raise ValueError("seed must be a single integer for PhaseDiversityVectorEnv")
            self._key = jax.random.PRNGKey(seed)
            self._np_random, _ = gym.utils.seeding.np_random(seed)
        elif self._key is None:
            self._key = jax.random.PRNGKey(int(np.random.SeedSequence().generate_state(1)[0] >> 1))
        aberration = _aberration_option(options)
        key = self._next_key()
        if aberration is None:
            obs, state, info = self._fns["vec_reset"](key, self.num_envs)
        else:
            c = core.validate_aberration(aberration, self.params, (self.num_envs,))
            obs, state, info = self._fns["vec_reset_to"](key, c)
        self._state = state
        infos = _host(info)
        infos["aberration_nm"] = np.asarray(state.aberration_nm)
        return np.asarray(obs), infos

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = core.validate_action(actions, self.params)
        if a.shape != (self.num_envs, self.params.n_actuators):
            raise ValueError(
                f"actions must have shape (num_envs={self.num_envs}, n_actuators="
                f"{self.params.n_actuators}), got {a.shape}"
            )
        self._key, self._state, host = self._fns["vec_step"](self._key, self._state, a)
        # one device_get for everything the step returns, rather than one np.asarray per array
        # (on the CPU the results are views of the device buffers, not copies)
        obs, reward, term, trunc, infos, final_obs, aberr = jax.device_get(host)
        done = term | trunc
        if done.any():
            # the episodes run in lockstep, so on such a step every environment is done: the
            # rows are taken in one pass (np.fromiter) rather than assigned one by one
            if done.all():
                final = np.fromiter(final_obs, dtype=object, count=self.num_envs)
            else:
                final = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final[i] = final_obs[i]
            final_info = {**infos, **{f"_{k}": done for k in infos}}
            infos["final_obs"], infos["_final_obs"] = final, done
            infos["final_info"], infos["_final_info"] = final_info, done
            infos["aberration_nm"], infos["_aberration_nm"] = aberr, done
        return obs, reward, term, trunc, infos

    @property
    def state(self) -> core.EnvState:
        """Current batched :class:`~wavefront_rl.env.core.EnvState` (read-only use)."""
        return self._state
