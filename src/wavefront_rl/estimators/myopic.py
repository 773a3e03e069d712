"""Myopic phase diversity: the coefficients and the instrument parameters a bench may get wrong.

On a bench that is not the model (:mod:`wavefront_rl.optics.mismatch`), maximum-likelihood phase
diversity with the nominal model (:mod:`~wavefront_rl.estimators.phase_diversity`) fits the
images with the wrong diversity, sampling and axis, and its estimate errs. Myopic phase
diversity (e.g. Mugnier, Blanc & Idier 2006) fits those too: here the diversity defocus error
``e`` (the bench's defocus is ``(1 + e)`` times the model's), the focal-plane sampling (as
``log(q_bench / q_model)``) and a uniform background (peak units), jointly with the
controllable coefficients, every image pair on its own. The fit starts from the nominal fit (its starts pick the basin) with the instrument
parameters at their nominal values, then refines everything together with the same L-BFGS.

What it cannot fit, by construction: a pupil that is not the model's (obscuration, spiders,
transmission), the bandwidth, the mirror's gain errors and the non-common-path aberration. Nor
the optical axis offset: moving the detector by ``(dx, dy)`` pixels gives exactly the images
of a tip and tilt, so no estimator can tell it from the images alone (tested: a fit with the
offset free returned it as tilt); a bench calibrates its axis with a reference source.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_int, require
from ..env.params import EnvParams
from ..optics.mft import pupil_coordinates
from ..optics.mismatch import _nominal_diversity_phase
from ..optics.instrument import pupil_phase
from .phase_diversity import (_UNIT_NM, PhaseDiversity, PhaseDiversityConfig, fit_phase_diversity,
                              minimize, nll_of_model, require_zernike_mirror)

#: The instrument parameters fitted with the coefficients, in the order of ``theta``.
INSTRUMENT_PARAMETERS = ("defocus_error", "log_sampling_ratio", "background")
#: Their scales in the fit (variables of order 1 for L-BFGS).
_THETA_UNIT = np.array([0.1, 0.05, 0.01], np.float32)


@dataclasses.dataclass(frozen=True)
class MyopicConfig:
    """Settings of myopic phase diversity.

    Parameters
    ----------
    pd : PhaseDiversityConfig
        The nominal fit it starts from (starts, iterations, likelihood).
    iterations : int
        L-BFGS iterations of the joint refinement. Default 60.
    """

    pd: PhaseDiversityConfig = PhaseDiversityConfig()
    iterations: int = 60

    def __post_init__(self):
        require(isinstance(self.pd, PhaseDiversityConfig), "pd", "a PhaseDiversityConfig", self.pd)
        require(is_int(self.iterations) and 1 <= self.iterations <= 100_000, "iterations",
                "an integer in [1, 100000]", self.iterations)


def myopic_model_images(x_nm, theta, params: EnvParams):
    """Model images ``(2, M, M)`` (peak units) of controllable coefficients ``x_nm`` (nm) and
    instrument parameters ``theta`` (:data:`INSTRUMENT_PARAMETERS`); ``theta = 0`` is the
    nominal model (:func:`~wavefront_rl.estimators.phase_diversity.model_images`)."""
    inst = params.instrument
    pad = params.n_modes - params.n_actuators
    phase = pupil_phase(inst, jnp.pad(x_nm, (0, pad)))
    amp = jnp.asarray(inst.aperture)
    diversity = jnp.asarray(_nominal_diversity_phase(inst), jnp.float32) * (1.0 + theta[0])
    q = inst.pixels_per_lambda_over_d * jnp.exp(theta[1])
    x = jnp.asarray(pupil_coordinates(inst.n_pupil), jnp.float32)
    k = jnp.arange(inst.detector_pixels, dtype=jnp.float32) - inst.detector_pixels / 2
    a = jnp.exp(-2j * jnp.pi * jnp.outer(k / q, x))
    field = amp * jnp.exp(1j * jnp.stack([phase, phase + diversity]).astype(jnp.complex64))
    img = jnp.einsum("kn,cnm,lm->ckl", a, field, a)
    return jnp.real(img * jnp.conj(img)) * jnp.float32(inst.intensity_to_peak) + theta[2]


def fit_myopic(images_peak, params: EnvParams, config: MyopicConfig = MyopicConfig()):
    """Fit coefficients and instrument parameters to a batch ``(n, 2, M, M)`` of image pairs.

    Returns ``(x_nm (n, n_actuators), theta (n, 3), nll (n,))`` (pure JAX; jit-able)."""
    x0, _ = fit_phase_diversity(images_peak, params, config.pd)
    n_act = params.n_actuators
    unit = jnp.asarray(_THETA_UNIT)

    def one(img, x_start):
        def f(u):
            return nll_of_model(myopic_model_images(u[:n_act] * _UNIT_NM, u[n_act:] * unit, params),
                                img, params, config.pd.likelihood)

        u0 = jnp.concatenate([x_start / _UNIT_NM, jnp.zeros(len(INSTRUMENT_PARAMETERS))])
        u, nll = minimize(f, u0, config.pd, config.iterations)
        return u[:n_act] * _UNIT_NM, u[n_act:] * unit, nll

    return jax.vmap(one)(images_peak, x0)


class MyopicPhaseDiversity(PhaseDiversity):
    """Myopic phase diversity as an estimator (see the module docstring); :meth:`policy`
    closes the loop. Learns nothing from the environment (0 samples). Zernike mirror only
    (``ValueError`` naming ``dm`` with ``dm="gaussian"``)."""

    name = "pd_myopic"

    def __init__(self, env_params: EnvParams, config: MyopicConfig = MyopicConfig()):
        require_zernike_mirror(env_params, "myopic phase diversity")
        super().__init__(env_params, config)

    def _estimate(self, images_peak):
        return fit_myopic(images_peak, self.env_params, self.config)[0]
