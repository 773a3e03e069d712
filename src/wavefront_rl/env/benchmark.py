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
