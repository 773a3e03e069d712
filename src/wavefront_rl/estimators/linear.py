"""Linearised (small-phase) phase diversity: one matrix-vector product per correction.

For a small residual ``x`` (nm, controllable modes) the two images are, to first order,
``I(x) = I(0) + J x`` with ``J`` the images' Jacobian at zero aberration (the *interaction
matrix*, here from JAX autodiff through the instrument model; on a testbed it would come from
poking each mode with the DM). The estimate is the regularised, noise-weighted least-squares
inverse ``x_hat = R (I - I(0))`` with ``R = (J^T W J + eps I)^-1 J^T W`` and ``W`` the inverse
noise variance of each pixel at zero aberration (photon plus read noise; uniform for noise-free
images). In closed loop (:func:`~wavefront_rl.estimators.closed_loop.closed_loop_policy`) it is
iterated like an integrator. Cheap (a ``(n_actuators, 2 M^2)`` matrix product), and exactly what
fails once the phase is no longer small: at lambda/4 the first-order model is far off, which is
the point of showing it beside the nonlinear methods.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_real, require
from ..env.params import EnvParams
from ..optics.noise import peak_photons
from .closed_loop import closed_loop_policy
from .phase_diversity import model_images, require_zernike_mirror, validate_images


def pixel_variance_peak_units(images_peak, params: EnvParams):
    """Noise variance of each pixel in (in-focus peak units)^2: ``(lam + s^2) / N^2``.

    ``lam = N * images_peak`` is the expected photo-electron count and ``s`` the read noise. For
    noise-free images (``snr=None``) it is 1 everywhere (plain least squares).
    """
    if params.snr is None:
        return jnp.ones_like(images_peak)
    n = peak_photons(float(params.snr), float(params.read_noise_e))
    return (jnp.maximum(images_peak, 0.0) * n + params.read_noise_e ** 2) / n ** 2


@functools.lru_cache(maxsize=16)
def interaction_matrix(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """``(J, I0)``: the images' Jacobian ``(2 M^2, n_actuators)`` per nm at zero, and ``I(0)`` ``(2 M^2,)``.

    Peak units, both channels flattened as in the observation (in focus first).
    """
    with jax.ensure_compile_time_eval():
        flat = lambda x: model_images(x, params).reshape(-1)
        x0 = jnp.zeros(params.n_actuators, jnp.float32)
        jac = jax.jacfwd(flat)(x0)
        return np.asarray(jac, np.float64), np.asarray(flat(x0), np.float64)


@functools.lru_cache(maxsize=16)
def reconstructor(params: EnvParams, regularization: float = 1e-3) -> np.ndarray:
    """The ``(n_actuators, 2 M^2)`` regularised weighted least-squares inverse ``R`` of :func:`interaction_matrix`.

    ``regularization`` is ``eps`` relative to the mean diagonal of ``J^T W J`` (Tikhonov), so
    that it means the same at every SNR.
    """
    jac, i0 = interaction_matrix(params)
    with jax.ensure_compile_time_eval():
        w = 1.0 / np.asarray(pixel_variance_peak_units(jnp.asarray(i0), params), np.float64)
    jtw = jac.T * w
    normal = jtw @ jac
    eps = regularization * np.trace(normal) / normal.shape[0]
    return np.linalg.solve(normal + eps * np.eye(normal.shape[0]), jtw).astype(np.float32)


class LinearPhaseDiversity:
    """Linearised phase diversity as an estimator (see the module docstring).

    Parameters
    ----------
    env_params : EnvParams
        Instrument model and noise used to build the interaction matrix and the weights.
    regularization : float
        Tikhonov ``eps`` relative to the mean diagonal of ``J^T W J``; default 1e-3.

    Zernike mirror only (``ValueError`` naming ``dm`` with ``dm="gaussian"``).
    """

    name = "linear"
    n_samples = 0  # from the instrument model; on a testbed, one poke per mode

    def __init__(self, env_params: EnvParams, regularization: float = 1e-3):
        require(is_real(regularization) and regularization >= 0, "regularization",
                "a finite number >= 0", regularization)
        require_zernike_mirror(env_params, "linear phase diversity")
        self.env_params = env_params
        self.regularization = float(regularization)
        self._r = jnp.asarray(reconstructor(env_params, self.regularization))
        self._i0 = jnp.asarray(interaction_matrix(env_params)[1], jnp.float32)

    def _estimate(self, images_peak):
        flat = images_peak.reshape(images_peak.shape[:-3] + (-1,))
        return (flat - self._i0) @ self._r.T

    def estimate_residual_nm(self, images_peak):
        """``(n, 2, M, M)`` peak-unit images to ``(n, n_actuators)`` nm (traceable)."""
        if not isinstance(images_peak, jax.core.Tracer):
            validate_images(images_peak, self.env_params)
        return self._estimate(jnp.asarray(images_peak, jnp.float32))

    def policy(self, env_params: EnvParams | None = None):
        """``act(obs) -> action`` in closed loop (:func:`closed_loop_policy`)."""
        return closed_loop_policy(self._estimate, env_params or self.env_params)
