"""Noll-indexed Zernike polynomials sampled on a pupil grid.

Conventions (pinned by ``tests/test_optics.py``):

* Noll (1976) ordering, index ``j >= 1``; ``j = 1`` is piston, ``j = 2`` tip (cosine, along x,
  the last array axis), ``j = 3`` tilt (sine, along y, the first array axis).
* Each polynomial is normalised to unit RMS over the unit disk analytically,
  ``Z_j = sqrt(n + 1) R_n^m(r)`` times ``sqrt(2) cos(m theta)`` (even ``j``) or
  ``sqrt(2) sin(|m| theta)`` (odd ``j``) for ``m != 0``, with ``theta = arctan2(y, x)``.
* The polynomials are sampled point-wise on the grid, exactly as HCIPy's ``make_zernike_basis``
  does; there is no re-orthonormalisation, so the discrete Gram matrix is close to, but not
  exactly, the identity (see :func:`gram_matrix`).
* In this package a coefficient vector ``c`` holds mode ``k`` at Noll index ``k + 2`` (piston is
  excluded everywhere: it has no effect on an image).
"""

from __future__ import annotations

from math import factorial

import numpy as np


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order ``n`` and signed azimuthal order ``m`` of Noll index ``j`` (``j >= 1``).

    ``m > 0`` is a cosine mode (even ``j``), ``m < 0`` a sine mode (odd ``j``).
    """
    if j < 1:
        raise ValueError(f"Noll index j must be >= 1, got {j}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    # modes of order n occupy Noll indices first..first+n, ordered by increasing |m|
    first = n * (n + 1) // 2 + 1
    k = j - first
    # |m| values of this order in increasing order, each non-zero one appearing twice
    ms = [m for m in range(n % 2, n + 1, 2) for _ in ((0,) if m == 0 else (0, 1))]
    m_abs = ms[k]
    if m_abs == 0:
        return n, 0
    return n, m_abs if j % 2 == 0 else -m_abs


def radial_polynomial(n: int, m: int, r: np.ndarray) -> np.ndarray:
    """Zernike radial polynomial ``R_n^|m|(r)`` (un-normalised), evaluated in float64."""
    m = abs(m)
    if (n - m) % 2:
        return np.zeros_like(r, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    out = np.zeros_like(r)
    for s in range((n - m) // 2 + 1):
        coef = (-1) ** s * factorial(n - s) / (
            factorial(s) * factorial((n + m) // 2 - s) * factorial((n - m) // 2 - s)
        )
        out += coef * r ** (n - 2 * s)
    return out


def zernike(j: int, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll Zernike ``Z_j`` with unit RMS over the unit disk, at polar coordinates ``(r, theta)``.

    ``r`` is in units of the pupil radius. Values outside the disk are the polynomial's analytic
    continuation; multiply by the aperture to restrict it.
    """
    n, m = noll_to_nm(j)
    radial = radial_polynomial(n, m, r)
    if m == 0:
        return np.sqrt(n + 1) * radial
    ang = np.cos(m * theta) if m > 0 else np.sin(-m * theta)
    return np.sqrt(2 * (n + 1)) * radial * ang


def zernike_basis(n_modes: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Modes Noll 2 .. n_modes+1 sampled at pupil coordinates ``(x, y)`` in units of the radius.

    Returns an array of shape ``(n_modes,) + x.shape`` (float64), unit RMS over the unit disk in
    the analytic sense, not masked by the aperture.
    """
    r = np.hypot(x, y)
    theta = np.arctan2(y, x)
    return np.stack([zernike(j, r, theta) for j in range(2, n_modes + 2)])


def radial_orders(n_modes: int) -> np.ndarray:
    """Radial order ``n`` of each mode (Noll 2 .. n_modes+1)."""
    return np.array([noll_to_nm(j)[0] for j in range(2, n_modes + 2)])


def gram_matrix(basis: np.ndarray, aperture: np.ndarray) -> np.ndarray:
    """Discrete Gram matrix ``<Z_i Z_j>`` over the aperture samples (identity for exact sampling)."""
    b = basis.reshape(basis.shape[0], -1)[:, aperture.ravel() > 0]
    return b @ b.T / b.shape[1]
