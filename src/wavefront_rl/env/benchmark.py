"""The paper's fixed benchmark: 100 screens drawn deterministically from a seed.

Every run is scored on the same screens (paper, section 5.1). The screens depend only on the
seed and on the aberration parameters of ``EnvParams`` (modes, RMS, exponent, wavelength, cap);
JAX's threefry generator makes them identical on every machine and backend.
"""

from __future__ import annotations

import jax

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


def evaluate_policy(act, params: EnvParams, screens=None, seed: int = BENCHMARK_SEED) -> dict:
    """Run a host-side policy for one full episode on each benchmark screen.

    Parameters
    ----------
    act : callable
        ``act(obs) -> actions`` for a batch ``(n_screens, obs_size)`` of observations (numpy in,
        array-like out), e.g. ``lambda o: sb3_model.predict(o, deterministic=True)[0]``.
    params : EnvParams
    screens : array ``(n, n_modes)``, optional
        Aberrations in nm; default :func:`benchmark_screens` of ``params``.
    seed : int
        Seed of the noise realisation (fixed, so every evaluation sees the same noise).

    Returns
    -------
    dict
        ``strehl`` (noise-free, end of episode, per screen), ``strehl_measured``,
        ``residual_rms_nm`` and ``strehl_per_step`` (``(episode_length, n)``), numpy arrays.
    """
    import numpy as np

    from .gym_env import PhaseDiversityVectorEnv

    if screens is None:
        screens = benchmark_screens(params, seed=seed)
    screens = np.asarray(screens, np.float32)
    fields = {f: getattr(params, f) for f in params.field_names()}
    venv = PhaseDiversityVectorEnv(screens.shape[0], **fields)
    obs, _ = venv.reset(seed=seed, options={"aberration_nm": screens})
    per_step = []
    for _ in range(params.episode_length):
        obs, _, _, trunc, info = venv.step(np.asarray(act(np.array(obs)), np.float32))
        per_step.append(info["strehl"])
        last = info
    return {
        "strehl": last["strehl"],
        "strehl_measured": last["strehl_measured"],
        "residual_rms_nm": last["residual_rms_nm"],
        "strehl_per_step": np.stack(per_step),
    }
