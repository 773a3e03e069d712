"""Detector noise: photon (Poisson) noise plus Gaussian read-out noise.

The photon budget follows the paper's definition of the global SNR: the signal-to-noise ratio
``N / sqrt(N + sigma_ron^2)`` of the brightest pixel of the *unaberrated in-focus* image, where
``N`` is its expected photo-electron count. Both images receive the same flux.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .._checks import is_concrete
from .threefry import uniform_and_normal

#: Expected counts at or above which Poisson noise is drawn from its Gaussian approximation
#: ``Normal(lam, lam)``; below it the draw is exact (inverse CDF, see :func:`poisson_inverse_cdf`).
GAUSSIAN_THRESHOLD = 20.0
#: Number of CDF terms of the exact small-count sampler: ``P(X >= 56) < 1e-9`` for ``lam < 20``,
#: and the count is capped below it (see :func:`poisson_inverse_cdf`).
_POISSON_TERMS = 56


def peak_photons(snr: float, read_noise_e: float) -> float:
    """Expected counts ``N`` in the unaberrated peak pixel giving ``N / sqrt(N + s^2) = snr``."""
    s2 = snr * snr
    sqrt = math.sqrt if is_concrete(snr, read_noise_e) else jnp.sqrt  # traced in sweeps
    return 0.5 * (s2 + sqrt(s2 * s2 + 4.0 * s2 * read_noise_e**2))


def poisson_inverse_cdf(u, lam):
    """Exact Poisson draws for small means: the smallest ``k`` with ``CDF(k; lam) > u``.

    ``u`` is uniform on [0, 1). Branch-free over a fixed number of CDF terms (no while loop), so it
    vectorises well on a CPU; valid for ``lam`` well below ``_POISSON_TERMS`` (it is only used
    below :data:`GAUSSIAN_THRESHOLD`). In float32 the running CDF can level off just below 1
    (about 1e-7 short), and a ``u`` in that gap would count every remaining term. The count is
    therefore capped at ``floor(lam + 6 sqrt(lam) + 6)``, which a Poisson variable with
    ``lam < 20`` exceeds with probability below 8.1e-10 (scipy), far below the 2^-23 resolution
    of ``u``: only the float32 runaway ever reaches the cap. (Stopping the count where the CDF
    stops growing does the same but measured 15 % slower for the whole step.)
    """
    pmf = jnp.exp(-lam)
    cdf = pmf
    count = jnp.zeros_like(lam)
    for k in range(1, _POISSON_TERMS):
        count = count + (cdf <= u)
        pmf = pmf * lam * jnp.float32(1.0 / k)
        cdf = cdf + pmf
    return jnp.minimum(count, jnp.floor(lam + 6.0 * jnp.sqrt(lam) + 6.0))


def add_detector_noise(key, expected_counts, read_noise_e: float):
    """Measured counts ``Poisson(expected) + Normal(0, read_noise_e)``, elementwise.

    Poisson is exact below :data:`GAUSSIAN_THRESHOLD` expected counts and ``Normal(lam, lam)``
    at or above it (relative skewness error ``< 1 / sqrt(20)`` of a sigma there). Each pixel takes
    one uniform and one normal from one Threefry block (:mod:`wavefront_rl.optics.threefry`).
    """
    lam = jnp.maximum(expected_counts, 0.0)
    u, z = uniform_and_normal(key, lam.shape)
    small = lam < GAUSSIAN_THRESHOLD
    exact = poisson_inverse_cdf(u, jnp.where(small, lam, 0.0))
    # The normal serves both branches, which are exclusive: the read noise of an exact-Poisson
    # pixel, or photon and read noise together, Normal(0, lam + s^2), above the threshold.
    read = jnp.float32(read_noise_e)
    return jnp.where(small, exact + read * z, lam + jnp.sqrt(lam + read * read) * z)


def noisy_images(key, images_peak, snr, read_noise_e: float):
    """Noisy images in in-focus peak units from noise-free ones (``snr=None``: returned as is).

    ``snr`` and ``read_noise_e`` may be traced (an SNR per environment is a batched one).
    """
    if snr is None:
        return images_peak
    if is_concrete(snr, read_noise_e):
        snr, read_noise_e = float(snr), float(read_noise_e)
    n = peak_photons(snr, read_noise_e)
    counts = add_detector_noise(key, images_peak * jnp.float32(n), read_noise_e)
    return counts / jnp.float32(n)
