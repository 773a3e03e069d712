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


def mft_blocks(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real block forms of the complex MFT matrix ``A`` (shape ``(M, N)``) for :func:`mft_intensity`.

    Returns ``(right, left)``, float32: ``right`` (``(2N, 2M)``) maps a pupil row
    ``[Re U, Im U]`` to ``[Re, Im]`` of ``U A^T``; ``left`` (``(2M, 2N)``) maps the stacked
    ``[Re V; Im V]`` to ``[Re, Im]`` of ``A V``.
    """
    ar, ai = a.real, a.imag
    right = np.block([[ar.T, ai.T], [-ai.T, ar.T]]).astype(np.float32)
    left = np.block([[ar, -ai], [ai, ar]]).astype(np.float32)
    return right, left


def mft_intensity(field_re, field_im, right, left):
    """``|A U A^T|^2`` for a batch of pupil fields given as real and imaginary parts.

    Parameters
    ----------
    field_re, field_im : float32 arrays, shape ``(..., N, N)``
        Real and imaginary parts of the pupil field ``U`` (y first, x last).
    right, left : float32 arrays
        The block matrices of :func:`mft_blocks` for the MFT matrix ``A`` (see :func:`mft_matrix`).

    Returns
    -------
    float32 array, shape ``(..., M, M)``
        Intensity ``[ky, kx]``, unnormalised (divide by ``(sum of the pupil)**2`` for peak units).

    Notes
    -----
    Complex arithmetic is written as real block products, and the batch is folded into each
    product: stage 1 is one tall GEMM ``(B N, 2N) x (2N, 2M)`` over x, stage 2 one wide GEMM
    ``(2M, 2N) x (2N, B M)`` over y, so neither is a loop of B small products. On a 2-core CPU
    this measured 1.9x faster than XLA's complex64 GEMMs for the same transform; folding the
    mirror symmetry of ``A`` (half the flops) was slower, the step being bound by memory traffic.
    """
    batch = field_re.shape[:-2]
    n = field_re.shape[-1]
    m = right.shape[1] // 2
    b = int(np.prod(batch)) if batch else 1
    rows = jnp.concatenate([field_re, field_im], axis=-1).reshape(b * n, 2 * n)
    v = (rows @ right).reshape(b, n, 2, m)  # V[b, ny, re/im, kx] = sum_nx U A[kx, nx]
    v = jnp.transpose(v, (0, 2, 1, 3)).reshape(b, 2 * n, m)  # [b, (re/im, ny), kx]
    e = jnp.einsum("ij,bjk->bik", left, v).reshape(b, 2, m, m)  # [b, re/im, ky, kx]
    intensity = e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1]
    return intensity.reshape(batch + (m, m))
