"""Counter-based random numbers for the detector noise: Threefry-2x32, unrolled.

Why this exists: the detector noise needs two random numbers per pixel per step (a uniform for
the exact Poisson draw, a normal for the read noise), about a thousand per step. JAX's own
``jax.random`` uses the same Threefry-2x32 hash (Salmon et al. 2011, 20 rounds), but on the CPU
JAX lowers it as a rolled loop (to keep compile times short), which XLA cannot fuse, and it
spends one 64-bit block on each 32-bit number. Written out as plain ``jnp`` integer operations
the hash fuses into one vectorised loop, and one block per pixel yields both numbers: about 4x
faster per number here (``benchmarks/simulator_throughput.py`` measures the whole step).

The hash is bit-for-bit JAX's (``jax.extend.random.threefry_2x32``, pinned by
``tests/test_noise_and_aberrations.py::test_threefry_matches_jax``), so its statistical quality
is the one JAX documents. The streams differ from ``jax.random.uniform`` / ``normal``, which (in
JAX's default partitionable mode) hash the counter pair ``(0, i)`` and XOR the two output words
into one number; here the pair is ``(i, 0)`` and each word is used.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = (13, 15, 26, 6, 17, 29, 16, 24)
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, r: int):
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def key_words(key):
    """The two uint32 words of a threefry key (a raw ``uint32[..., 2]`` or a typed key)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    if key.shape[-1:] != (2,) or key.dtype != jnp.uint32:
        raise ValueError(f"key must be a threefry2x32 key (uint32[..., 2]), got {key.dtype}{key.shape}")
    return key[..., 0], key[..., 1]


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds of the uint32 counter pair ``(x0, x1)`` under key ``(k0, k1)``.

    All arguments broadcast against each other; returns the two uint32 output words.
    """
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0 = x0 + ks[0]
    x1 = x1 + ks[1]
    for i in range(20):
        x0 = x0 + x1
        x1 = _rotl(x1, _ROTATIONS[i % 8]) ^ x0
        if i % 4 == 3:  # key injection after every four rounds
            j = i // 4 + 1
            x0 = x0 + ks[j % 3]
            x1 = x1 + ks[(j + 1) % 3] + np.uint32(j)
    return x0, x1


def _unit_interval(bits):
    """uint32 -> float32 in [0, 1) from the top 23 bits (as ``jax.random.uniform``)."""
    one = jax.lax.bitcast_convert_type((bits >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32)
    return one - 1.0


def uniform_and_normal(key, shape: tuple[int, ...]):
    """Independent ``U[0, 1)`` and standard-normal float32 arrays of ``shape``, from one key.

    Element ``i`` (row-major) of both comes from the Threefry block of counter ``(i, 0)``: word 0
    gives the uniform, word 1 the normal (by the inverse error function, as ``jax.random.normal``).
    """
    key = jnp.asarray(key)
    k0, k1 = key_words(key)
    if k0.ndim:
        raise ValueError(f"uniform_and_normal takes one key (jax.vmap it over a batch of keys), "
                         f"got keys of shape {k0.shape}")
    size = int(np.prod(shape))
    counter = jnp.arange(size, dtype=jnp.uint32).reshape(shape)
    w0, w1 = threefry2x32(k0, k1, counter, jnp.zeros_like(counter))
    u = _unit_interval(w0)
    # map to (-1, 1) excluding -1 so that erf_inv stays finite
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    v = jnp.maximum(_unit_interval(w1) * (1.0 - lo) + lo, lo)
    return u, np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(v)
