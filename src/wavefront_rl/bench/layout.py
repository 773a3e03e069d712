"""The simulator's observation, action and reward layout applied to a bench's frames.

A bench environment, a frame log's transitions and the closed loop with a trained policy must
see exactly what :class:`~wavefront_rl.env.gym_env.PhaseDiversityEnv` gives an agent. They all
go through these functions, which only call the environment's own: the observation is
:func:`~wavefront_rl.env.core.host_observation` clipped to
:func:`~wavefront_rl.env.core.observation_bounds`, the Strehl ratio is read from the observed
in-focus image by :func:`~wavefront_rl.optics.instrument.strehl_from_images` (what
``info["strehl_measured"]`` is in the simulator), and the reward is
:func:`~wavefront_rl.env.core.reward_from_strehl` of it. The environment's functions are
jit-compiled once per layout: called eagerly, each would cost 50-200 us of JAX dispatch per
frame, the better part of a millisecond on a 16 x 16 bench.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..env import core
from ..env.params import EnvParams
from ..optics.instrument import strehl_from_images
from .protocol import Frame, validate_description


def bench_params(description: dict, action_scale_nm: float | None = None,
                 base: EnvParams | None = None, **fields) -> EnvParams:
    """The :class:`EnvParams` of a bench's layout (the detector, the DM and the optics).

    Parameters
    ----------
    description : dict
        :meth:`~wavefront_rl.bench.protocol.Bench.describe` of the bench.
    action_scale_nm : float, optional
        nm of DM command per action unit (default: the bench's stroke limit, so that actions in
        [-1, 1] cover the DM's range; a trained policy passes its own).
    base : EnvParams, optional
        Where the fields the bench does not fix come from (default ``EnvParams()``).
    **fields
        Other :class:`EnvParams` fields (``episode_length``, ``strehl_definition``, ``rms_nm``,
        ...); ``ValueError`` for an out-of-range one.

    Returns
    -------
    EnvParams
        With ``n_modes = max(n_actuators, n_aberration_modes)`` and the description's detector,
        sampling, wavelength, diversity and normalisation.
    """
    d = validate_description(description)
    n_act = d["n_actuators"]
    return (EnvParams() if base is None else base).replace(**{
        "n_modes": max(n_act, d["n_aberration_modes"]), "n_actuators": n_act,
        "detector_pixels": d["detector_pixels"],
        "pixels_per_lambda_over_d": d["pixels_per_lambda_over_d"],
        "wavelength_nm": d["wavelength_nm"], "diversity_pv_waves": d["diversity_pv_waves"],
        "normalization": d["normalization"],
        "action_scale_nm": d["stroke_limit_nm"] if action_scale_nm is None else action_scale_nm,
        **fields})


@functools.lru_cache(maxsize=16)
def _compiled(params: EnvParams) -> dict:
    """The observation bounds and the jit-compiled command of one layout."""
    n = params.n_actuators
    command = jax.jit(lambda a: core.dm_shape_nm(jnp.clip(a, -1.0, 1.0), params)[:n])
    return {"bounds": core.observation_bounds(params), "command": command}


_reward = jax.jit(core.reward_from_strehl)


def observation(frame: Frame, previous_action, params: EnvParams) -> np.ndarray:
    """The observation vector of a frame and the command it was taken with (action units),
    clipped to the environment's declared bounds, float32 ``(2 M^2 + n_actuators,)``."""
    low, high = _compiled(params)["bounds"]
    obs = core.host_observation(frame.in_focus, frame.diversity, previous_action, params)
    return np.clip(obs, low, high)


def measured_strehl(obs: np.ndarray, params: EnvParams) -> float:
    """The Strehl ratio read from an observation's in-focus image under
    ``params.strehl_definition`` (the simulator's ``strehl_measured``)."""
    m = params.detector_pixels
    images = np.asarray(obs[: 2 * m * m]).reshape(2, m, m)
    return float(strehl_from_images(images, params.strehl_definition))


def reward(strehl: float) -> float:
    """``-(1 - SR)^(2/5)`` of a measured Strehl ratio (clipped to [0, 1]), the simulator's reward."""
    return float(_reward(np.float32(strehl)))


def command_nm(action, params: EnvParams) -> np.ndarray:
    """The DM command (nm RMS, Noll 2 ..) of an action, clipped to [-1, 1] as the simulator does."""
    return np.asarray(_compiled(params)["command"](np.asarray(action, np.float32)))


def action_of(command, params: EnvParams) -> np.ndarray:
    """The action (units of ``params.resolved_action_scale_nm``, clipped to [-1, 1]) of a command in nm."""
    return np.clip(np.asarray(command, np.float32) / np.float32(params.resolved_action_scale_nm),
                   -1.0, 1.0).astype(np.float32)
