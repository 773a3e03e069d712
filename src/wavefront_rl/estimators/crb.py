"""The Cramer-Rao bound: the smallest residual any unbiased estimator can reach from two images.

For independent pixels with expected photo-electron counts ``lam_k(x)`` and noise variance
``lam_k + s^2`` (photon noise plus read noise ``s``), the Fisher information of the controllable
coefficients ``x`` (nm) is

    F_ij = sum_k (d lam_k / d x_i) (d lam_k / d x_j) / (lam_k + s^2),

summed over both images. It is exact for pure photon noise (``s = 0``, Poisson) and the standard
Gaussian approximation otherwise (it leaves out the information in the variance's own dependence
on ``x``, which the Poisson part does not carry). The covariance of any unbiased estimate is at
least ``F^-1``; its trace is the smallest mean squared error, so ``sqrt(trace F^-1)`` is the
minimum residual wavefront RMS in nm that the next correction can leave (on the controllable
modes), and ``exp(-(2 pi / lambda)^2 trace F^-1)`` (Marechal) the Strehl it allows. The
Jacobians are JAX autodiff through the instrument model
(:func:`~wavefront_rl.estimators.phase_diversity.model_images`).

Since ``lam = N I`` with ``N`` the peak photon count, ``F`` grows as ``N``; where photon noise
dominates (``N >> s^2``) ``N`` is about ``SNR^2``, so the bound's variance falls as ``1/SNR^2``.
The bound depends on the residual at which it is evaluated (an aberrated PSF spreads its photons):
:func:`cramer_rao_bound` averages it over random residuals of a given RMS.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_int, is_real, require
from ..env.core import sample_screen
from ..env.params import EnvParams
from ..optics.noise import peak_photons
from .phase_diversity import model_images, require_zernike_mirror


def fisher_information(x_nm, params: EnvParams):
    """Fisher information ``(..., n_actuators, n_actuators)`` in 1/nm^2 at coefficients ``x_nm``.

    ``x_nm`` has shape ``(..., n_actuators)`` (the controllable residual, nm). ``params.snr``
    and ``params.read_noise_e`` set the photon budget; ``snr=None`` has no bound (ValueError).
    Zernike mirror only (``ValueError`` naming ``dm`` with ``dm="gaussian"``).
    """
    require_zernike_mirror(params, "the Cramer-Rao bound")
    if params.snr is None:
        raise ValueError("snr must be a number > 0 for a Cramer-Rao bound (noise-free images "
                         "carry unlimited information), got None")
    n = peak_photons(float(params.snr), float(params.read_noise_e))
    s2 = float(params.read_noise_e) ** 2

    def one(x):
        counts = lambda c: n * model_images(c, params).reshape(-1)
        jac = jax.jacfwd(counts)(x)  # (2 M^2, n_actuators) counts per nm
        var = jnp.maximum(counts(x), 0.0) + s2
        return (jac.T / var) @ jac

    flat = jnp.asarray(x_nm, jnp.float32).reshape(-1, params.n_actuators)
    fim = jax.vmap(one)(flat)
    return fim.reshape(np.shape(x_nm)[:-1] + (params.n_actuators, params.n_actuators))


def bound_from_fisher(fim, wavelength_nm: float) -> dict:
    """``{"residual_nm", "strehl"}`` bounds from Fisher matrices ``(..., A, A)`` (numpy, float64)."""
    fim = np.asarray(fim, np.float64)
    variance = np.trace(np.linalg.inv(fim), axis1=-2, axis2=-1)  # nm^2
    return {"residual_nm": np.sqrt(variance),
            "strehl": np.exp(-(2 * np.pi / wavelength_nm) ** 2 * variance)}


def cramer_rao_bound(params: EnvParams, residual_rms_nm: float = 0.0, n_screens: int = 64,
                     seed: int = 0) -> dict:
    """The bound at residuals of a given RMS, averaged over random residual shapes.

    Parameters
    ----------
    params : EnvParams
        Instrument, photon budget (``snr``, ``read_noise_e``) and modes.
    residual_rms_nm : float
        RMS of the controllable residual at which the bound is evaluated, nm. Residual shapes
        are drawn from the environment's aberration law and rescaled to this RMS; 0 is the
        perfectly corrected state (one evaluation).
    n_screens, seed : int
        Number and key of the residual shapes.

    Returns
    -------
    dict
        ``residual_nm``: the minimum residual RMS (nm) of the next estimate, mean over shapes of
        ``sqrt(trace F^-1)``; ``strehl``: mean of the Marechal Strehl it allows (controllable
        modes only); ``residual_nm_p25`` / ``p75``; the inputs.
    """
    require_zernike_mirror(params, "the Cramer-Rao bound")
    require(is_real(residual_rms_nm) and residual_rms_nm >= 0, "residual_rms_nm",
            "a finite number >= 0 (nm)", residual_rms_nm)
    require(is_int(n_screens) and n_screens >= 1, "n_screens", "an integer >= 1", n_screens)
    if residual_rms_nm == 0:
        x = jnp.zeros((1, params.n_actuators), jnp.float32)
    else:
        draws = sample_screen(jax.random.PRNGKey(seed), params, (n_screens,))[:, : params.n_actuators]
        norms = jnp.sqrt(jnp.sum(draws ** 2, axis=-1, keepdims=True))
        x = draws / norms * jnp.float32(residual_rms_nm)
    b = bound_from_fisher(jax.jit(fisher_information, static_argnums=1)(x, params), params.wavelength_nm)
    return {"residual_nm": float(b["residual_nm"].mean()), "strehl": float(b["strehl"].mean()),
            "residual_nm_p25": float(np.percentile(b["residual_nm"], 25)),
            "residual_nm_p75": float(np.percentile(b["residual_nm"], 75)),
            "at_residual_rms_nm": float(residual_rms_nm), "snr": params.snr,
            "n_screens": int(x.shape[0])}
