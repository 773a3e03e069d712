"""Maximum-likelihood phase diversity with the known instrument model.

Phase diversity (Gonsalves 1982; Paxman, Schulz & Fienup 1992) estimates the pupil aberration
from two images that differ by a known defocus: it fits the Zernike coefficients ``x`` of a model
of both images to the measured ones. Here the model is the project's own differentiable optics
(:func:`wavefront_rl.optics.instrument.images_peak_units`, the very model that produced the
images, so the only errors are noise, the unmodelled uncontrolled modes and the fit itself), the
gradient comes from JAX autodiff, and the fit is optax's L-BFGS with its zoom line search.

Why optax's L-BFGS: it is already a dependency of the project (the agents use optax), it is
maintained, and its solver is an ``optax.GradientTransformation`` whose state is a pytree, so a
fixed number of iterations is one ``lax.scan`` that ``vmap`` batches over screens and starting
points inside one compiled program. (jaxopt is no longer developed and points to optax;
optimistix would add a dependency for the same quasi-Newton method.)

Likelihoods (``likelihood``), for measured counts ``y`` and model counts ``lam`` per pixel
(``N`` photo-electrons in the unaberrated in-focus peak, :func:`~wavefront_rl.optics.noise.peak_photons`,
and read noise ``s`` electrons):

* ``"poisson"`` (default): the shifted-Poisson approximation of Poisson plus Gaussian read noise
  (Snyder et al. 1993), ``y + s^2 ~ Poisson(lam + s^2)``:
  ``NLL = sum (lam + s^2) - (y + s^2) log(lam + s^2)``. Exact for ``s = 0``, matches the first two
  moments of the true distribution, and is smooth;
* ``"gaussian"``: ``y ~ Normal(lam, lam + s^2)``;
* ``"least_squares"``: ``sum (y - lam)^2``, unweighted (what a user without a noise model fits).

Noise-free images (``snr=None``) are always fitted by least squares, in peak units.

The landscape is not convex: at lambda/4 RMS (1.6 rad) a single start from zero often ends in a
local minimum (phase wrapping). :func:`fit_phase_diversity` therefore runs ``n_starts`` fits from
zero and from ``n_starts - 1`` draws of the aberration prior (a fixed key, the same for every
screen) and keeps the one of lowest NLL.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._checks import is_int, require
from ..env.core import sample_screen
from ..env.params import EnvParams
from ..optics.instrument import images_peak_units
from ..optics.noise import peak_photons
from .closed_loop import closed_loop_policy

LIKELIHOODS = ("poisson", "gaussian", "least_squares")
LINESEARCHES = ("zoom", "backtracking")

#: Coefficients are fitted in units of this many nm, so that the variables are of order 1.
_UNIT_NM = 100.0
#: A fit stops once an L-BFGS step moves the coefficients by less than this (units of _UNIT_NM,
#: i.e. 1e-4 nm: far below any noise, a few float32 ulps of a coefficient of order 1).
_STEP_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class PhaseDiversityConfig:
    """Settings of the maximum-likelihood phase-diversity fit.

    Parameters
    ----------
    n_starts : int
        Starting points per screen: zero, then ``n_starts - 1`` draws from the aberration prior
        of the environment (``core.sample_screen`` with ``start_seed``). More starts escape
        more local minima at a proportional cost. Default 32: noise-free at lambda/4, 8 starts
        left 5 of the 100 benchmark screens in a local minimum after the first step, 32 none.
    start_iterations : int
        L-BFGS iterations of every start before the best one (lowest NLL) is kept. Default 15.
    iterations : int
        L-BFGS iterations that refine the kept start (fixed, so that a batch runs in lockstep).
        Default 60. A fit costs about ``n_starts * start_iterations + iterations`` iterations.
    memory_size : int
        L-BFGS history length. Default 10.
    linesearch : {"zoom", "backtracking"}
        Line search of L-BFGS: optax's zoom search (strong Wolfe conditions, the default) or
        backtracking (Armijo).
    linesearch_steps : int
        Most steps of the zoom line search per iteration. A batch of fits runs in lockstep, so
        every iteration costs as many function evaluations as its slowest fit needs: a small
        cap keeps the batch fast. Default 6.
    likelihood : {"poisson", "gaussian", "least_squares"}
        Noise model of the fit (see the module docstring). Default ``"poisson"``.
    start_seed : int
        Key of the prior draws used as starting points.
    """

    n_starts: int = 32
    start_iterations: int = 15
    iterations: int = 60
    memory_size: int = 10
    linesearch: str = "zoom"
    linesearch_steps: int = 6
    likelihood: str = "poisson"
    start_seed: int = 0

    def __post_init__(self):
        require(is_int(self.n_starts) and 1 <= self.n_starts <= 1024, "n_starts",
                "an integer in [1, 1024]", self.n_starts)
        require(is_int(self.start_iterations) and 1 <= self.start_iterations <= 100_000,
                "start_iterations", "an integer in [1, 100000]", self.start_iterations)
        require(is_int(self.iterations) and 1 <= self.iterations <= 100_000, "iterations",
                "an integer in [1, 100000]", self.iterations)
        require(is_int(self.memory_size) and 1 <= self.memory_size <= 100, "memory_size",
                "an integer in [1, 100]", self.memory_size)
        require(is_int(self.linesearch_steps) and 1 <= self.linesearch_steps <= 100,
                "linesearch_steps", "an integer in [1, 100]", self.linesearch_steps)
        require(self.linesearch in LINESEARCHES, "linesearch", f"one of {LINESEARCHES}", self.linesearch)
        require(self.likelihood in LIKELIHOODS, "likelihood", f"one of {LIKELIHOODS}", self.likelihood)
        require(is_int(self.start_seed), "start_seed", "an integer", self.start_seed)


def validate_images(images_peak, params: EnvParams) -> None:
    """Raise ``ValueError`` unless ``images_peak`` is a finite ``(n, 2, M, M)`` array (host check)."""
    m = params.detector_pixels
    shape = np.shape(images_peak)
    if len(shape) != 4 or shape[1:] != (2, m, m):
        raise ValueError(f"images_peak must have shape (n, 2, {m}, {m}) (in focus, diversity; "
                         f"in-focus peak units), got {shape}")
    if not np.all(np.isfinite(np.asarray(images_peak))):
        raise ValueError("images_peak must be finite (no NaN or inf)")


def model_images(x_nm, params: EnvParams):
    """Noise-free images ``(..., 2, M, M)`` (peak units) of controllable coefficients ``x_nm``.

    ``x_nm`` has shape ``(..., n_actuators)``; the uncontrolled modes are taken as zero (they
    are unknown to a sensor that only models what it can correct).
    """
    pad = params.n_modes - params.n_actuators
    full = jnp.pad(x_nm, [(0, 0)] * (x_nm.ndim - 1) + [(0, pad)])
    return images_peak_units(params.instrument, full)


def negative_log_likelihood(x_nm, images_peak, params: EnvParams, likelihood: str = "poisson"):
    """NLL of measured images ``(2, M, M)`` (peak units) given coefficients ``(n_actuators,)`` nm.

    Divided by the peak photon count ``N`` so that its scale does not depend on the SNR; the
    constant terms are dropped. ``params.snr=None`` (noise-free) uses least squares in peak units.
    """
    return nll_of_model(model_images(x_nm, params), images_peak, params, likelihood)


def nll_of_model(model, images_peak, params: EnvParams, likelihood: str = "poisson"):
    """The NLL of :func:`negative_log_likelihood` for model images ``(2, M, M)`` (peak units)."""
    if params.snr is None:
        return 0.5 * jnp.sum((model - images_peak) ** 2)
    n = jnp.float32(peak_photons(float(params.snr), float(params.read_noise_e)))
    s2 = jnp.float32(params.read_noise_e ** 2)
    lam, y = model * n, images_peak * n
    if likelihood == "poisson":
        mu = jnp.maximum(lam, 0.0) + s2 + 1e-6  # > 0 even for s = 0 and a dark model pixel
        nll = jnp.sum(mu - jnp.maximum(y + s2, 0.0) * jnp.log(mu))
    elif likelihood == "gaussian":
        var = jnp.maximum(lam, 0.0) + s2 + 1e-6
        nll = jnp.sum(0.5 * (y - lam) ** 2 / var + 0.5 * jnp.log(var))
    elif likelihood == "least_squares":
        nll = 0.5 * jnp.sum((y - lam) ** 2) / n
    else:
        raise ValueError(f"likelihood must be one of {LIKELIHOODS}, got {likelihood!r}")
    return nll / n


def start_points_nm(params: EnvParams, config: PhaseDiversityConfig):
    """The ``(n_starts, n_actuators)`` starting points in nm: zero, then prior draws."""
    with jax.ensure_compile_time_eval():
        draws = sample_screen(jax.random.PRNGKey(config.start_seed), params,
                              (max(config.n_starts - 1, 1),))[:, : params.n_actuators]
        zero = jnp.zeros((1, params.n_actuators), jnp.float32)
        return np.asarray(jnp.concatenate([zero, draws])[: config.n_starts])


def _fit_one(x0_nm, images_peak, params: EnvParams, config: PhaseDiversityConfig, iterations: int):
    """``iterations`` of L-BFGS from one starting point: ``(x_nm, nll)``."""

    def f(u):
        return negative_log_likelihood(u * _UNIT_NM, images_peak, params, config.likelihood)

    u, value = minimize(f, x0_nm / _UNIT_NM, config, iterations)
    return u * _UNIT_NM, value


def minimize(f, u0, config: PhaseDiversityConfig, iterations: int):
    """``iterations`` of optax's L-BFGS on ``f`` from ``u0`` (variables of order 1), a converged
    fit frozen: ``(u, f(u))``."""
    if config.linesearch == "zoom":
        ls = optax.scale_by_zoom_linesearch(max_linesearch_steps=config.linesearch_steps)
    else:
        ls = optax.scale_by_backtracking_linesearch(max_backtracking_steps=config.linesearch_steps,
                                                    store_grad=True)
    solver = optax.lbfgs(memory_size=config.memory_size, linesearch=ls)
    value_and_grad = optax.value_and_grad_from_state(f)

    def body(carry, _):
        u, state, done = carry
        value, grad = value_and_grad(u, state=state)
        updates, new_state = solver.update(grad, state, u, value=value, grad=grad, value_fn=f)
        new_u = optax.apply_updates(u, updates)
        # A converged fit is frozen: iterating it on would feed L-BFGS differences at the
        # float32 floor (denormals), which measured 10x slower for the whole batch.
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
        step = jnp.sqrt(jnp.sum((new_u - u) ** 2))
        return (keep(new_u, u), keep(new_state, state), done | (step < _STEP_TOL)), None

    init = (u0, solver.init(u0), jnp.asarray(False))
    (u, _, _), _ = jax.lax.scan(body, init, None, length=iterations)
    return u, f(u)


def fit_phase_diversity(images_peak, params: EnvParams, config: PhaseDiversityConfig = PhaseDiversityConfig()):
    """Fit the controllable coefficients to a batch of image pairs (pure JAX; jit-able).

    Parameters
    ----------
    images_peak : array ``(n, 2, M, M)``
        In-focus and diversity images in units of the unaberrated in-focus peak (noisy, as
        measured; :func:`~wavefront_rl.estimators.closed_loop.images_from_observation`).
    params : EnvParams
        The instrument model and noise (SNR, read noise) of the fit.
    config : PhaseDiversityConfig

    Returns
    -------
    x_nm : array ``(n, n_actuators)``
        Best-likelihood estimate of the pupil aberration on the controllable modes, nm RMS.
    nll : array ``(n,)``
        Its negative log-likelihood (see :func:`negative_log_likelihood`).
    """
    starts = jnp.asarray(start_points_nm(params, config))

    def one_screen(img):
        # every start for a few iterations, then only the most likely one to convergence: the
        # starts mostly serve to pick the right basin, which a short fit already shows
        x_s, nll_s = jax.vmap(lambda x0: _fit_one(x0, img, params, config, config.start_iterations))(starts)
        nll_s = jnp.where(jnp.isfinite(nll_s), nll_s, jnp.inf)  # a diverged start never wins
        x_best = x_s[jnp.argmin(nll_s)]
        return _fit_one(x_best, img, params, config, config.iterations)

    return jax.vmap(one_screen)(images_peak)


class PhaseDiversity:
    """Maximum-likelihood phase diversity as an estimator (see the module docstring).

    ``estimate_residual_nm(images_peak)`` is traceable; :meth:`policy` closes the loop.
    Learns nothing from the environment: it uses the instrument model instead (0 samples).
    """

    name = "pd"
    n_samples = 0

    def __init__(self, env_params: EnvParams, config: PhaseDiversityConfig = PhaseDiversityConfig()):
        self.env_params = env_params
        self.config = config
        self._fit = jax.jit(self._estimate)

    def _estimate(self, images_peak):
        return fit_phase_diversity(images_peak, self.env_params, self.config)[0]

    def estimate_residual_nm(self, images_peak):
        """``(n, 2, M, M)`` peak-unit images to ``(n, n_actuators)`` nm (traceable)."""
        if isinstance(images_peak, jax.core.Tracer):
            return self._estimate(images_peak)
        validate_images(images_peak, self.env_params)
        return self._fit(jnp.asarray(images_peak, jnp.float32))

    def policy(self, env_params: EnvParams | None = None):
        """``act(obs) -> action`` in closed loop (:func:`closed_loop_policy`)."""
        return closed_loop_policy(self._estimate, env_params or self.env_params)


__all__ = ["PhaseDiversity", "PhaseDiversityConfig", "fit_phase_diversity", "negative_log_likelihood",
           "model_images", "start_points_nm", "validate_images", "LIKELIHOODS"]
