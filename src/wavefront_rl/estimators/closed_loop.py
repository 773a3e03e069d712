"""Estimators in closed loop: from an estimate of the residual wavefront to a DM command.

Every estimator of this package (:mod:`~wavefront_rl.estimators.phase_diversity`,
:mod:`~wavefront_rl.estimators.linear`, :mod:`~wavefront_rl.estimators.supervised`) is a function
``estimate_residual_nm(images_peak) -> residual_nm`` that reads the two images of the current
pupil, in units of the unaberrated in-focus peak, shape ``(n, 2, M, M)``, and returns its
estimate of the *residual* (aberration plus DM) on the controllable modes, nm RMS, shape
``(n, n_actuators)``, Noll 2 onwards. :func:`closed_loop_policy` turns it into a policy
``act(obs) -> action`` that subtracts the estimate from the previous command, exactly as an
integrator with unit gain would, so that an estimator runs through the same episode runner,
benchmark screens and noise as the agent (:func:`wavefront_rl.env.benchmark.run_episode`).

On the actuator mirror (``dm="gaussian"``) the residual is not a vector of Zernike
coefficients: an estimator there returns the *aberration* from the images and the previous
command (``estimate_aberration_nm(images_peak, previous_command) -> (n, n_modes)`` nm), and
:func:`aberration_closed_loop_policy` commands the mirror's best correction of it
(:func:`~wavefront_rl.env.core.perfect_action`), which on the Zernike mirror is the same law.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._checks import is_real, require
from ..env import core
from ..env.params import EnvParams


def images_from_observation(obs, params: EnvParams):
    """The two images of observations ``(..., obs_size)`` in in-focus peak units, ``(..., 2, M, M)``.

    Undoes the configured channel normalisation (``"per_image"`` scales the diversity channel).
    The images are as observed: noisy and clipped to the declared bounds.
    """
    m = params.detector_pixels
    img = obs[..., : 2 * m * m].reshape(obs.shape[:-1] + (2, m, m))
    return img / jnp.asarray(params.instrument.channel_scale)[:, None, None]


def previous_command(obs, params: EnvParams):
    """The previous DM command in action units, ``(..., n_actuators)``, read from observations."""
    return obs[..., 2 * params.image_size:]


def closed_loop_policy(estimate_residual_nm, params: EnvParams, gain: float = 1.0):
    """``act(obs) = previous command - gain * estimate / action scale`` (traceable by JAX).

    Parameters
    ----------
    estimate_residual_nm : callable
        ``(n, 2, M, M)`` images in in-focus peak units to ``(n, n_actuators)`` nm.
    params : EnvParams
        The environment the policy acts in (its action scale converts nm to action units).
    gain : float
        Integrator gain; 1 applies the whole estimate at every step.

    The returned command may leave [-1, 1]; the environment clips it (and the benchmark's
    clip-fraction diagnostics count it). Zernike mirror only: ``ValueError`` naming ``dm``
    with ``dm="gaussian"`` (:func:`aberration_closed_loop_policy` there).
    """
    params.mirror.require_zernike_residual("closed_loop_policy", "aberration_closed_loop_policy",
                                           "a residual on Zernike modes; ")
    scale = jnp.float32(params.resolved_action_scale_nm)

    def act(obs):
        estimate = estimate_residual_nm(images_from_observation(obs, params))
        return previous_command(obs, params) - jnp.float32(gain) * estimate / scale

    return act


def aberration_closed_loop_policy(estimate_aberration_nm, params: EnvParams, gain: float = 1.0):
    """``act(obs)``: the best command for the aberration estimated from the images and the
    previous command (traceable by JAX); for the actuator mirror (``dm="gaussian"``).

    Parameters
    ----------
    estimate_aberration_nm : callable
        ``(images (n, 2, M, M) in in-focus peak units, previous command (n, n_actuators) in
        action units) -> (n, n_modes)`` nm, the pupil's aberration without the mirror
        (:meth:`~wavefront_rl.estimators.phase_diversity.PhaseDiversity.estimate_aberration_nm`).
    params : EnvParams
        The environment the policy acts in: its mirror, stroke and action scale.
    gain : float
        In (0, 1]: the command moves this fraction of the way from the previous command to the
        best one, ``prev + gain (best - prev)``; 1 (default) commands the best one.

    Returns
    -------
    callable
        ``act(obs (n, obs_size)) -> (n, n_actuators)`` action units:
        :func:`~wavefront_rl.env.core.perfect_action` of the estimate (least squares over the
        pupil within the stroke and [-1, 1] on actuators; the projection on the first
        ``dm_n_controlled`` mirror modes, which may leave [-1, 1] and is then clipped by the
        environment).
    """
    require(is_real(gain) and 0 < gain <= 1, "gain", "a number in (0, 1]", gain)

    def act(obs):
        prev = previous_command(obs, params)
        best = core.perfect_action(estimate_aberration_nm(images_from_observation(obs, params), prev),
                                   params)
        return best if gain == 1 else prev + jnp.float32(gain) * (best - prev)

    return act
