"""The paper's fixed benchmark: 100 screens drawn deterministically from a seed.

Every run is scored on the same screens (paper, section 5.1). The screens depend only on the
seed and on the aberration parameters of ``EnvParams`` (modes, RMS, exponent, wavelength, cap);
JAX's threefry generator makes them identical on every machine and backend.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import core
from .core import sample_screen
from .params import EnvParams

BENCHMARK_SEED = 2024
BENCHMARK_SIZE = 100


def benchmark_keys(seed: int = BENCHMARK_SEED):
    """``(screen_key, noise_key)`` of the benchmark: screens and the fixed noise realisation."""
    root = jax.random.PRNGKey(seed)
    return jax.random.split(root)


def benchmark_screens(params: EnvParams, n: int = BENCHMARK_SIZE, seed: int = BENCHMARK_SEED):
    """The ``(n, n_modes)`` float32 benchmark aberrations in nm RMS (Noll 2 ..)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    screen_key, _ = benchmark_keys(seed)
    return sample_screen(screen_key, params, (n,))


def episode_noise_keys(noise_key, n_screens: int, episode_length: int):
    """Noise keys ``(episode_length + 1, n_screens)`` of an evaluation episode.

    Row 0 is the reset, row ``i`` the ``i``-th step: ``split(fold_in(noise_key, i), n_screens)``.
    Every evaluator in the package uses these, so they all see the same noise realisation.
    """
    return jax.vmap(lambda i: jax.random.split(jax.random.fold_in(noise_key, i), n_screens))(
        jnp.arange(episode_length + 1))


def run_episode(act, params: EnvParams, screens, noise_key):
    """One full episode of a JAX policy on each screen (pure; jit it or call it inside a jit).

    Parameters
    ----------
    act : callable
        ``act(obs) -> actions`` on a batch ``(n, obs_size)``, traceable by JAX.
    params : EnvParams
    screens : array ``(n, n_modes)``
        Aberrations in nm.
    noise_key : key
        See :func:`episode_noise_keys`.

    Returns
    -------
    info0 : dict
        ``strehl``, ``strehl_measured``, ``residual_rms_nm`` after the reset, each ``(n,)``.
    infos : dict
        The same after each step, each ``(episode_length, n)``.
    """
    keys = episode_noise_keys(noise_key, screens.shape[0], params.episode_length)
    obs, state, info0 = jax.vmap(lambda k, c: core.reset_to(k, c, params))(keys[0], screens)

    def one_step(carry, k):
        obs, state = carry
        obs, state, _, _, _, info = jax.vmap(lambda kk, s, a: core.step(kk, s, a, params))(
            k, state, act(obs))
        return (obs, state), info

    _, infos = jax.lax.scan(one_step, (obs, state), keys[1:])
    return info0, infos


@functools.lru_cache(maxsize=16)
def _host_episode_fns(params: EnvParams):
    reset = jax.jit(jax.vmap(lambda k, c: core.reset_to(k, c, params)))
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, params)))
    return reset, step


def evaluate_policy(act, params: EnvParams, screens=None, seed: int = BENCHMARK_SEED) -> dict:
    """Run a host-side policy (numpy in, array out) for one full episode on each benchmark screen.

    Same screens and noise realisation as :func:`run_episode` with the benchmark keys, so an SB3
    policy scored here and a JAX policy scored in training are directly comparable.

    Parameters
    ----------
    act : callable
        ``act(obs) -> actions`` for a batch ``(n_screens, obs_size)`` of observations, e.g.
        ``lambda o: sb3_model.predict(o, deterministic=True)[0]``.
    params : EnvParams
    screens : array ``(n, n_modes)``, optional
        Aberrations in nm; default :func:`benchmark_screens` of ``params`` and ``seed``.
    seed : int
        Benchmark seed (screens and the fixed noise realisation).

    Returns
    -------
    dict
        ``strehl`` (noise-free, end of episode, per screen), ``strehl_measured``,
        ``residual_rms_nm`` and ``strehl_per_step`` (``(episode_length, n)``), numpy arrays.
    """
    if screens is None:
        screens = benchmark_screens(params, seed=seed)
    screens = jnp.asarray(screens, jnp.float32)
    reset, step = _host_episode_fns(params)
    keys = episode_noise_keys(benchmark_keys(seed)[1], screens.shape[0], params.episode_length)
    obs, state, _ = reset(keys[0], screens)
    per_step = []
    for k in keys[1:]:
        action = core.validate_action(act(np.array(obs)), params)
        obs, state, _, _, _, info = step(k, state, jnp.asarray(action))
        per_step.append(np.asarray(info["strehl"]))
    return {
        "strehl": np.asarray(info["strehl"]),
        "strehl_measured": np.asarray(info["strehl_measured"]),
        "residual_rms_nm": np.asarray(info["residual_rms_nm"]),
        "strehl_per_step": np.stack(per_step),
    }
