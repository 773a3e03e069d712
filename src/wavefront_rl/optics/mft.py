"""Matrix Fourier transform (MFT) from a pupil to a focal plane.

Geometry (identical to HCIPy's ``make_pupil_grid(N, 1)``, ``make_focal_grid(q, M / (2 q))`` and
``FraunhoferPropagator`` with unit focal length and wavelength):

* pupil sample ``n`` (``0 <= n < N``) sits at ``x_n = (n - (N - 1) / 2) / N`` in units of the pupil
  diameter D: the pupil spans all N samples, symmetric about 0;
* focal pixel ``k`` (``0 <= k < M``) sits at ``u_k = (k - M / 2) / q`` in units of lambda / D, so
  the optical axis falls on the centre of pixel ``(M / 2, M / 2)``;
* the field is ``E[ky, kx] = sum A[ky, ny] U[ny, nx] A[kx, nx]`` with
  ``A[k, n] = exp(-2 pi i u_k x_n)`` (exponent ``-i``, as HCIPy). x is the last array axis.

With this sign a phase ramp ``phi = 2 pi s x / D`` moves the spot to ``u = +s`` lambda/D.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def pupil_coordinates(n_pupil: int) -> np.ndarray:
    """Pupil sample positions in units of the pupil diameter (length ``n_pupil``)."""
    return (np.arange(n_pupil) - (n_pupil - 1) / 2) / n_pupil


def focal_coordinates(n_pixels: int, pixels_per_lambda_over_d: float) -> np.ndarray:
    """Focal pixel positions in units of lambda/D; pixel ``n_pixels // 2`` is on axis."""
    return (np.arange(n_pixels) - n_pixels / 2) / pixels_per_lambda_over_d


def mft_matrix(n_pupil: int, n_pixels: int, pixels_per_lambda_over_d: float) -> np.ndarray:
    """The ``(n_pixels, n_pupil)`` complex128 matrix ``A[k, n] = exp(-2 pi i u_k x_n)``."""
    u = focal_coordinates(n_pixels, pixels_per_lambda_over_d)
    x = pupil_coordinates(n_pupil)
    return np.exp(-2j * np.pi * np.outer(u, x))


def mft_intensity(field, a):
    """``|A U A^T|^2`` for a batch of complex pupil fields.

    Parameters
    ----------
    field : complex64 array, shape ``(..., N, N)``
        Pupil field ``U`` (y first, x last).
    a : complex64 array, shape ``(M, N)``
        MFT matrix ``A`` (see :func:`mft_matrix`).

    Returns
    -------
    float32 array, shape ``(..., M, M)``
        Intensity, unnormalised (divide by ``(sum of the pupil)**2`` for peak units).

    Notes
    -----
    The batch is folded into the rows of each product, so each stage is one tall GEMM
    (``(B N) x N`` by ``N x M``) rather than B small ones: that is what makes the simulator fast
    on a CPU. XLA's complex GEMM measured faster here than the same work split into four real
    products, and folding the mirror symmetry of ``A`` (halving the flops) was slower still,
    because the step is bound by memory traffic, not arithmetic (``benchmarks/simulator_throughput.py``).
    """
    batch = field.shape[:-2]
    n = field.shape[-1]
    m = a.shape[0]
    b = int(np.prod(batch)) if batch else 1
    at = a.T
    v = (field.reshape(b * n, n) @ at).reshape(b, n, m)  # V[b, ny, kx] = sum_nx U A[kx, nx]
    vt = jnp.swapaxes(v, 1, 2).reshape(b * m, n)
    et = (vt @ at).reshape(b, m, m)  # E^T[b, kx, ky]
    intensity = et.real * et.real + et.imag * et.imag
    return jnp.swapaxes(intensity, 1, 2).reshape(batch + (m, m))
