"""Random static aberrations with a power-law spectrum (paper, section 4).

A screen is drawn mode by mode: ``c_i ~ Uniform(-b_i, b_i)`` with per-mode bounds ``b_i``
proportional to the standard deviation that a phase PSD ``f^-alpha`` gives the Zernike
coefficients of radial order ``n``::

    var_n  propto  (n + 1) Gamma(n + 1 - alpha / 2) / Gamma(n + 2 + alpha / 2)

(Noll's integral with a general exponent; ``1 / (n (n + 2))`` for ``alpha = 2``, Noll 1976 for
``alpha = 11 / 3``). Each screen is then rescaled so that its first ``n_actuators`` modes have
RMS ``rms_nm`` (wavefront RMS is measured in coefficient space, ``sqrt(sum c_i^2)``); further
modes get the same factor. Finally tip and tilt are capped at ``+-tiptilt_cap_lambda_over_d``
(0.5 lambda/D is ``|c| <= lambda / 8`` nm RMS), which lowers the RMS of many screens.

The RMS, exponent and cap may be traced JAX values (a sweep over them is a ``vmap``); the per-mode
bounds are then computed in float32 with JAX, and in float64 with numpy for host numbers (the
benchmark screens, pinned by ``tests/test_golden.py``). The two agree to float32 rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import jax.scipy.special as jsp
from scipy.special import gammaln

from .._checks import is_concrete, require
from .instrument import circular_aperture
from .zernike import radial_orders


def power_law_variance(n, alpha: float) -> np.ndarray:
    """Relative variance of a Zernike coefficient of radial order ``n >= 1`` for PSD ``f^-alpha``.

    Valid for ``alpha < 2 n + 2`` (the Gamma function argument must stay positive).
    """
    if not is_concrete(alpha):  # traced: validated where the number came from (EnvParams)
        n = jnp.asarray(n, jnp.float32)
        return (n + 1) * jnp.exp(jsp.gammaln(n + 1 - alpha / 2) - jsp.gammaln(n + 2 + alpha / 2))
    n = np.asarray(n, dtype=np.float64)
    if np.any(n + 1 - alpha / 2 <= 0):
        raise ValueError(f"psd_exponent {alpha} too steep for radial order {n.min():g}")
    return (n + 1) * np.exp(gammaln(n + 1 - alpha / 2) - gammaln(n + 2 + alpha / 2))


def mode_bounds_nm(n_modes: int, n_actuators: int, rms_nm: float, psd_exponent: float) -> np.ndarray:
    """Per-mode bounds ``max(c_i)`` in nm (Noll 2 ..), scaled for the configured RMS.

    The bounds are those of uniform draws whose *expected* RMS over the first ``n_actuators``
    modes is ``rms_nm`` (``E[c^2] = b^2 / 3``); modes beyond keep the same proportionality.
    """
    xp = np if is_concrete(rms_nm, psd_exponent) else jnp
    std = xp.sqrt(power_law_variance(radial_orders(n_modes), psd_exponent))
    k = rms_nm * xp.sqrt(3.0 / xp.sum(std[:n_actuators] ** 2))
    return k * std


def tiptilt_cap_nm(wavelength_nm: float, cap_lambda_over_d: float = 0.5) -> float:
    """Largest tip/tilt coefficient (nm RMS) allowed by a cap in lambda/D: ``cap * lambda / 4``."""
    return cap_lambda_over_d * wavelength_nm / 4.0  # (also with a traced cap)


def sample_aberrations(
    key,
    shape: tuple[int, ...],
    n_modes: int,
    n_actuators: int,
    rms_nm: float,
    psd_exponent: float,
    wavelength_nm: float,
    tiptilt_cap_lambda_over_d: float = 0.5,
):
    """Draw screens of shape ``shape + (n_modes,)`` in nm RMS (Noll 2 ..), as the module describes."""
    # the bounds' shape only matters (each screen is rescaled to rms_nm below): a tiny RMS
    # stands in for 0, whose bounds would all be 0
    floor = max(rms_nm, 1e-30) if is_concrete(rms_nm) else jnp.maximum(rms_nm, 1e-30)
    bounds = jnp.asarray(mode_bounds_nm(n_modes, n_actuators, floor, psd_exponent), jnp.float32)
    c = jax.random.uniform(key, shape + (n_modes,), jnp.float32, -1.0, 1.0) * bounds
    norm = jnp.sqrt(jnp.sum(c[..., :n_actuators] ** 2, axis=-1, keepdims=True))
    c = c * (jnp.float32(rms_nm) / jnp.maximum(norm, 1e-30))
    cap = jnp.float32(tiptilt_cap_nm(wavelength_nm, tiptilt_cap_lambda_over_d))
    tt = jnp.clip(c[..., :2], -cap, cap)
    return jnp.concatenate([tt, c[..., 2:]], axis=-1)


def stationary_screens(key, shape: tuple[int, ...], n_pupil: int, rms_nm: float,
                       psd_exponent: float, oversize: int = 4):
    """Stationary phase screens with a power-law spectrum ``f^-psd_exponent`` on the pupil grid.

    The Zernike screens of :func:`sample_aberrations` serve as high-order screens only within
    their band. Measured on the 36-sample pupil (``scripts/actuator_dm_checks.py``,
    ``docs/actuator_dm.md``), with ``n_modes`` at the pupil's limit (189 modes, radial order
    18) they follow ``f^-2`` and ``f^-3`` (log-slopes within 0.25 of them) from about 1 to 5
    cycles per D, the range that an 8 x 8 mirror controls (4 cycles per D), but

    * they have no power beyond radial order ``n_pupil / 2`` (their spectrum steepens past
      about 5 cycles per D, where a polished surface goes on to the pupil's Nyquist frequency,
      ``n_pupil / 2`` cycles per D): what a mirror of more actuators leaves is understated;
    * independent coefficients make a screen that is not stationary: its RMS grows towards
      the pupil's edge (2.0x to 2.7x the centre's within the outer tenth of the radius), where
      an actuator mirror fits worst, so they overstate the edge (the correlations between
      coefficients of a stationary field, absent from the paper's sampler, would even it out);
    * the sampled basis is far from orthonormal there (Gram eigenvalues 0.03 to 1.66 at 189
      modes), so a coefficient vector's norm is not its RMS.

    These screens have none of those limits: Gaussian white noise filtered by ``f^-alpha/2`` in
    Fourier space (the FFT method) on a grid ``oversize`` times the pupil, cropped to it, so
    that scales up to ``oversize`` D (an outer scale) contribute tip, tilt and low orders; the
    spectrum runs to the pupil's Nyquist frequency. Each screen has its piston removed over
    the pupil and is rescaled to exactly ``rms_nm`` there. The environment's state stays
    Zernike coefficients; these screens are for fitting-limit studies of the actuator mirror
    (``wavefront_rl.optics.dm.fitting_limit``).

    Parameters
    ----------
    key : JAX key
    shape : tuple of int
        Batch shape.
    n_pupil : int
        Pupil samples across the diameter (the model's grid, :mod:`wavefront_rl.optics.mft`).
    rms_nm : float
        RMS of each screen over the pupil, piston removed, nm.
    psd_exponent : float
        alpha of the phase PSD ``f^-alpha`` (2 to 3 for polished optics), in [0, 4].
    oversize : int
        Size of the generating grid in pupil diameters, >= 1.

    Returns
    -------
    float32 array ``shape + (n_pupil, n_pupil)``
        Wavefront in nm, zero outside the pupil (``r <= D / 2``), x the last axis.
    """
    require(0 <= psd_exponent <= 4, "psd_exponent", "a number in [0, 4]", psd_exponent)
    require(isinstance(oversize, int) and oversize >= 1, "oversize", "an integer >= 1", oversize)
    n = oversize * n_pupil
    f = np.fft.fftfreq(n, d=1.0 / n_pupil)  # cycles per pupil diameter
    ff = np.hypot(*np.meshgrid(f, f))
    amp = np.where(ff > 0, np.maximum(ff, 1e-30) ** (-psd_exponent / 2.0), 0.0)
    k_re, k_im = jax.random.split(key)
    noise = (jax.random.normal(k_re, shape + (n, n), jnp.float32)
             + 1j * jax.random.normal(k_im, shape + (n, n), jnp.float32))
    screen = jnp.real(jnp.fft.ifft2(noise * jnp.asarray(amp, jnp.float32)))[..., :n_pupil, :n_pupil]
    pupil = jnp.asarray(circular_aperture(n_pupil), jnp.float32)
    count = pupil.sum()
    screen = screen - (jnp.sum(screen * pupil, axis=(-2, -1), keepdims=True) / count)
    screen = screen * pupil
    rms = jnp.sqrt(jnp.sum(screen * screen, axis=(-2, -1), keepdims=True) / count)
    return (screen * (jnp.float32(rms_nm) / jnp.maximum(rms, 1e-30))).astype(jnp.float32)
