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

The actuator mirror (``EnvParams(dm="gaussian")``, :mod:`wavefront_rl.optics.dm`): the
mirror's wavefront is not a combination of the screens' Zernike modes, so the fit is not of
the residual but of the *aberration*, all ``n_modes`` Zernike coefficients (what the screens
are made of), with the mirror's current shape (the previous command, read from the
observation) in the model images as the environment forms them: in-focus phase = the
aberration's Zernike phase plus :func:`~wavefront_rl.optics.dm.mirror_phase` of the command
(:func:`mirror_phase_rad`). The first start is the aberration the current command corrects
best (:func:`command_zernike_nm`: minus the Zernike least-squares fit of the mirror's
wavefront; zero on a flat mirror), which is what the Zernike mirror's start at zero residual
is, so that a closed loop's later steps start next to the answer; the others are the same
draws of the aberration prior (the prior is of the aberration, whatever the mirror does: with
an unrelated command on the mirror, 32 starts found 7 of 8 noise-free screens this way, 5 of 8
with the draws moved by the first start). The correction is then the command that
best cancels the estimated aberration on the mirror, :func:`~wavefront_rl.env.core.perfect_action`
(least squares over the pupil within the stroke and the action's range, or the projection on
the first ``dm_n_controlled`` mirror modes), see
:func:`~wavefront_rl.estimators.closed_loop.aberration_closed_loop_policy`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._checks import is_concrete, is_int, require
from ..env import core
from ..env.core import sample_screen
from ..env.params import DM_FIELDS, EnvParams
from ..optics import dm as _dm
from ..optics.instrument import images_of_phase, images_peak_units, pupil_phase
from ..optics.noise import peak_photons
from .closed_loop import aberration_closed_loop_policy, closed_loop_policy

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


def fitted_modes(params: EnvParams) -> int:
    """How many Zernike coefficients the fit estimates: the Zernike mirror's controllable
    ``n_actuators`` (the residual on them), or with ``dm="gaussian"`` all ``n_modes`` (the
    aberration)."""
    return params.n_actuators if params.mirror.zernike_residual else params.n_modes


def require_zernike_mirror(params: EnvParams, what: str) -> None:
    """One-line ``ValueError`` naming ``dm`` unless the mirror's residual is Zernike
    coefficients (the Zernike mirror): for the methods that model the mirror as Zernike modes
    and are not implemented for the actuator mirror (the text is the mirror's)."""
    params.mirror.require_zernike_residual(what, "maximum-likelihood PhaseDiversity or the oracle")


def validate_previous_command(previous_command, n: int, params: EnvParams) -> np.ndarray:
    """Host check of the previous commands ``(n, n_actuators)`` (action units, finite):
    float32 array, else a one-line ``ValueError`` naming ``previous_command``."""
    a = np.asarray(previous_command, np.float32)
    if a.shape != (n, params.n_actuators):
        raise ValueError(f"previous_command must have shape ({n}, {params.n_actuators}) (the "
                         f"previous DM command in action units, one row per image pair), "
                         f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("previous_command must be finite (no NaN or inf)")
    return a


def mirror_phase_rad(previous_command, params: EnvParams):
    """The actuator mirror's in-focus pupil phase ``(..., n_pupil, n_pupil)`` rad for commands
    ``(..., n_actuators)`` in action units (``dm="gaussian"``): clipped to [-1, 1] and to the
    stroke as the environment does (:func:`~wavefront_rl.env.core.dm_command_nm`), then
    :func:`~wavefront_rl.optics.dm.mirror_phase` with a zero aberration (stuck actuators
    included). Added to the aberration's Zernike phase it is the environment's in-focus phase
    (to float32 rounding of the sum's order)."""
    optics = _dm.make_mirror_optics(params.instrument, params.mirror.model)
    command = core.dm_command_nm(jnp.clip(jnp.asarray(previous_command, jnp.float32), -1.0, 1.0),
                                 params)
    zero = jnp.zeros(command.shape[:-1] + (params.n_modes,), jnp.float32)
    return _dm.mirror_phase(optics, zero, command)


@functools.lru_cache(maxsize=32)
def _command_to_zernike(params: EnvParams) -> np.ndarray:
    """``(n_active, n_modes)`` float32: the Zernike coefficients (nm, least squares over the
    pupil, piston free) of each actuator's unit wavefront (nm per nm)."""
    optics = _dm.make_mirror_optics(params.instrument, params.mirror.model)
    pupil = params.mirror.model.pupil
    z = params.instrument.basis_rad_per_nm.astype(np.float64)[:, pupil] / (2 * np.pi / params.wavelength_nm)
    z = z - z.mean(axis=1, keepdims=True)
    gram_z = z @ z.T / pupil.sum()
    return np.linalg.solve(gram_z, optics.zernike_coupling.astype(np.float64).T).T.astype(np.float32)


def command_zernike_nm(previous_command, params: EnvParams):
    """The Zernike coefficients ``(..., n_modes)`` nm of the mirror's wavefront for commands
    ``(..., n_actuators)`` (action units; ``dm="gaussian"``), least squares over the pupil with
    piston free; minus them is the aberration that the command corrects best among the
    screens' modes (the fit's starting point)."""
    command = core.dm_command_nm(jnp.clip(jnp.asarray(previous_command, jnp.float32), -1.0, 1.0),
                                 params)
    return command @ jnp.asarray(_command_to_zernike(params))


def model_images(x_nm, params: EnvParams, previous_command=None):
    """Noise-free images ``(..., 2, M, M)`` (peak units) of the fitted coefficients ``x_nm``.

    Zernike mirror: ``x_nm`` has shape ``(..., n_actuators)``, the residual on the controllable
    modes; the uncontrolled modes are taken as zero (they are unknown to a sensor that only
    models what it can correct). ``previous_command`` must be ``None``.

    ``dm="gaussian"``: ``x_nm`` has shape ``(..., n_modes)``, the aberration, and
    ``previous_command`` ``(..., n_actuators)`` (action units; ``None``: a flat mirror) is the
    mirror's current command, whose wavefront the images include (:func:`mirror_phase_rad`).
    """
    if not params.mirror.zernike_residual:
        mirror = None if previous_command is None else mirror_phase_rad(previous_command, params)
        return _mirror_model_images(x_nm, params, mirror)
    if previous_command is not None:
        raise ValueError("previous_command must be None with dm='zernike' (the fit is of the "
                         "residual: aberration plus mirror), got an array")
    pad = params.n_modes - params.n_actuators
    full = jnp.pad(x_nm, [(0, 0)] * (x_nm.ndim - 1) + [(0, pad)])
    return images_peak_units(params.instrument, full)


def _mirror_model_images(x_nm, params: EnvParams, mirror_rad):
    """``dm="gaussian"``: images of the aberration ``x_nm`` (nm) plus the mirror's phase
    ``mirror_rad`` (rad, :func:`mirror_phase_rad`; ``None``: flat)."""
    phase = pupil_phase(params.instrument, x_nm)
    if mirror_rad is not None:
        phase = phase + mirror_rad
    return images_of_phase(params.instrument, phase)


def negative_log_likelihood(x_nm, images_peak, params: EnvParams, likelihood: str = "poisson",
                            previous_command=None):
    """NLL of measured images ``(2, M, M)`` (peak units) given coefficients ``x_nm`` nm
    (``(n_actuators,)``, or ``(n_modes,)`` with ``dm="gaussian"`` and the mirror's
    ``previous_command``, see :func:`model_images`).

    Divided by the peak photon count ``N`` so that its scale does not depend on the SNR; the
    constant terms are dropped. ``params.snr=None`` (noise-free) uses least squares in peak units.
    """
    return nll_of_model(model_images(x_nm, params, previous_command), images_peak, params, likelihood)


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
    """The ``(n_starts, n_fitted)`` starting points in nm (:func:`fitted_modes`): zero, then
    prior draws. With ``dm="gaussian"`` the fit replaces the zero by the aberration that the
    mirror's current command corrects best (:func:`command_zernike_nm`)."""
    n_fit = fitted_modes(params)
    with jax.ensure_compile_time_eval():
        draws = sample_screen(jax.random.PRNGKey(config.start_seed), params,
                              (max(config.n_starts - 1, 1),))[:, : n_fit]
        zero = jnp.zeros((1, n_fit), jnp.float32)
        return np.asarray(jnp.concatenate([zero, draws])[: config.n_starts])


def _fit_one(x0_nm, images_peak, params: EnvParams, config: PhaseDiversityConfig, iterations: int,
             mirror_rad=None):
    """``iterations`` of L-BFGS from one starting point: ``(x_nm, nll)``. ``mirror_rad``: the
    actuator mirror's phase in the model (``dm="gaussian"``, :func:`mirror_phase_rad`)."""

    def f(u):
        if not params.mirror.zernike_residual:
            model = _mirror_model_images(u * _UNIT_NM, params, mirror_rad)
            return nll_of_model(model, images_peak, params, config.likelihood)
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


def fit_phase_diversity(images_peak, params: EnvParams, config: PhaseDiversityConfig = PhaseDiversityConfig(),
                        previous_command=None):
    """Fit the Zernike coefficients to a batch of image pairs (pure JAX; jit-able).

    Parameters
    ----------
    images_peak : array ``(n, 2, M, M)``
        In-focus and diversity images in units of the unaberrated in-focus peak (noisy, as
        measured; :func:`~wavefront_rl.estimators.closed_loop.images_from_observation`).
    params : EnvParams
        The instrument model and noise (SNR, read noise) of the fit.
    config : PhaseDiversityConfig
    previous_command : array ``(n, n_actuators)`` or None
        ``dm="gaussian"`` only: the mirror's command when the images were taken, action units
        (the observation's last entries,
        :func:`~wavefront_rl.estimators.closed_loop.previous_command`); ``None``: a flat
        mirror. Must be ``None`` with the Zernike mirror.

    Returns
    -------
    x_nm : array ``(n, n_actuators)``, or ``(n, n_modes)`` with ``dm="gaussian"``
        Best-likelihood estimate, nm RMS per Zernike mode (Noll 2 ..): on the Zernike mirror
        the residual (aberration plus mirror) on the controllable modes; on the actuator
        mirror the aberration itself, all ``n_modes`` modes.
    nll : array ``(n,)``
        Its negative log-likelihood (see :func:`negative_log_likelihood`).
    """
    starts = jnp.asarray(start_points_nm(params, config))
    if params.mirror.zernike_residual:
        if previous_command is not None:
            raise ValueError("previous_command must be None with dm='zernike' (the fit is of the "
                             "residual: aberration plus mirror), got an array")

        def one_screen(img):
            # every start for a few iterations, then only the most likely one to convergence:
            # the starts mostly serve to pick the right basin, which a short fit already shows
            x_s, nll_s = jax.vmap(lambda x0: _fit_one(x0, img, params, config, config.start_iterations))(starts)
            nll_s = jnp.where(jnp.isfinite(nll_s), nll_s, jnp.inf)  # a diverged start never wins
            x_best = x_s[jnp.argmin(nll_s)]
            return _fit_one(x_best, img, params, config, config.iterations)

        return jax.vmap(one_screen)(images_peak)

    images_peak = jnp.asarray(images_peak, jnp.float32)
    if previous_command is None:
        previous_command = jnp.zeros((images_peak.shape[0], params.n_actuators), jnp.float32)
    mirror = mirror_phase_rad(previous_command, params)  # (n, N, N), once per image pair
    centre = -command_zernike_nm(previous_command, params)  # what the command corrects best

    def one_mirror_screen(img, mirror_rad, x_centre):
        fit = lambda x0, it: _fit_one(x0, img, params, config, it, mirror_rad)
        x0s = starts.at[0].set(x_centre)  # the zero start becomes the command's aberration
        x_s, nll_s = jax.vmap(lambda x0: fit(x0, config.start_iterations))(x0s)
        nll_s = jnp.where(jnp.isfinite(nll_s), nll_s, jnp.inf)
        return fit(x_s[jnp.argmin(nll_s)], config.iterations)

    return jax.vmap(one_mirror_screen)(images_peak, mirror, centre)


class PhaseDiversity:
    """Maximum-likelihood phase diversity as an estimator (see the module docstring).

    On the Zernike mirror ``estimate_residual_nm(images_peak)`` is traceable; on the actuator
    mirror (``dm="gaussian"``) the estimate is of the aberration and needs the mirror's command,
    :meth:`estimate_aberration_nm`. :meth:`policy` closes the loop on either.
    Learns nothing from the environment: it uses the instrument model instead (0 samples).
    """

    name = "pd"
    n_samples = 0

    def __init__(self, env_params: EnvParams, config: PhaseDiversityConfig = PhaseDiversityConfig()):
        self.env_params = env_params
        self.config = config
        self._fit = jax.jit(self._estimate)
        self._fit_aberration = jax.jit(self._estimate_aberration)

    def _estimate(self, images_peak):
        return fit_phase_diversity(images_peak, self.env_params, self.config)[0]

    def _estimate_aberration(self, images_peak, previous_command):
        """Aberration ``(n, fitted)`` nm from images and previous commands (traceable)."""
        p = self.env_params
        if not p.mirror.zernike_residual:
            return fit_phase_diversity(images_peak, p, self.config, previous_command)[0]
        # the Zernike mirror: the residual minus the mirror's shape, on the controllable modes
        shape = jnp.clip(previous_command, -1.0, 1.0) * jnp.float32(p.resolved_action_scale_nm)
        return self._estimate(images_peak) - shape

    def estimate_residual_nm(self, images_peak):
        """``(n, 2, M, M)`` peak-unit images to ``(n, n_actuators)`` nm (traceable); Zernike
        mirror only (with ``dm="gaussian"``: :meth:`estimate_aberration_nm`)."""
        if not self.env_params.mirror.zernike_residual:
            raise ValueError(f"estimate_residual_nm needs dm='zernike' (on dm="
                             f"{self.env_params.dm!r} the residual is no Zernike vector); use "
                             f"estimate_aberration_nm(images_peak, previous_command)")
        if isinstance(images_peak, jax.core.Tracer):
            return self._estimate(images_peak)
        validate_images(images_peak, self.env_params)
        return self._fit(jnp.asarray(images_peak, jnp.float32))

    def estimate_aberration_nm(self, images_peak, previous_command=None):
        """The pupil aberration, nm RMS per Zernike mode (Noll 2 ..), from images and the DM
        command they were taken with (traceable).

        Parameters
        ----------
        images_peak : array ``(n, 2, M, M)``
            Images in in-focus peak units.
        previous_command : array ``(n, n_actuators)`` or None
            The DM command (action units) of the images; ``None``: zero (a flat mirror).

        Returns
        -------
        array ``(n, n_modes)`` with ``dm="gaussian"`` (the fit itself), ``(n, n_actuators)``
        on the Zernike mirror (the controllable modes: the residual's estimate minus the
        command's shape).
        """
        traced = isinstance(images_peak, jax.core.Tracer) or isinstance(previous_command, jax.core.Tracer)
        if not traced:
            validate_images(images_peak, self.env_params)
            images_peak = jnp.asarray(images_peak, jnp.float32)
        n = np.shape(images_peak)[0]
        if previous_command is None:
            previous_command = jnp.zeros((n, self.env_params.n_actuators), jnp.float32)
        elif not traced:
            previous_command = jnp.asarray(validate_previous_command(previous_command, n, self.env_params))
        if traced:
            return self._estimate_aberration(images_peak, previous_command)
        return self._fit_aberration(images_peak, previous_command)

    def correction(self, aberration_nm, env_params: EnvParams | None = None):
        """The command (action units, ``(..., n_actuators)``) that best cancels an aberration
        ``(..., fitted)`` nm (:meth:`estimate_aberration_nm`): the environment's
        :func:`~wavefront_rl.env.core.perfect_action` (on actuators: least squares over the
        pupil within the stroke and [-1, 1]; on mirror modes, or the Zernike mirror, the
        projection; then the environment clips it to [-1, 1])."""
        p = env_params or self.env_params
        a = jnp.asarray(aberration_nm, jnp.float32)
        if p.mirror.zernike_residual:
            return -a / jnp.float32(p.resolved_action_scale_nm)
        return core.perfect_action(a, p)

    def policy(self, env_params: EnvParams | None = None):
        """``act(obs) -> action`` in closed loop: on the Zernike mirror
        :func:`~wavefront_rl.estimators.closed_loop.closed_loop_policy` (subtract the residual's
        estimate from the previous command), on the actuator mirror
        :func:`~wavefront_rl.estimators.closed_loop.aberration_closed_loop_policy` (the best
        command for the estimated aberration). ``env_params`` (default the model's): the
        environment acted in; with ``dm="gaussian"`` its mirror, modes and action scale must be
        the model's (one-line ``ValueError`` otherwise)."""
        env = env_params or self.env_params
        if self.env_params.mirror.zernike_residual:
            if not env.mirror.zernike_residual:
                raise ValueError(f"env_params must have dm={self.env_params.dm!r} as the model "
                                 f"(PhaseDiversity of a Zernike-mirror model), got dm={env.dm!r}")
            return closed_loop_policy(self._estimate, env)
        _check_same_mirror(self.env_params, env)
        return aberration_closed_loop_policy(self._estimate_aberration, env)


def _check_same_mirror(model: EnvParams, env: EnvParams) -> None:
    """``ValueError`` unless ``env`` forms a command's phase as ``model`` does (``dm="gaussian"``)."""
    fields = ("dm", *DM_FIELDS, "n_modes", "n_pupil", "wavelength_nm")
    diff = [(f, getattr(env, f), getattr(model, f)) for f in fields if getattr(model, f) != getattr(env, f)]
    scales = (env.resolved_action_scale_nm, model.resolved_action_scale_nm)
    if is_concrete(*scales) and scales[0] != scales[1]:  # (a traced scale: unchecked)
        diff.append(("action_scale_nm", *scales))
    if diff:
        name, got, want = diff[0]
        raise ValueError(f"env_params must have the model's mirror (PhaseDiversity with dm='gaussian' "
                         f"reads the previous command through it), but {name} differs: {got!r} "
                         f"against the model's {want!r}")


__all__ = ["PhaseDiversity", "PhaseDiversityConfig", "fit_phase_diversity", "negative_log_likelihood",
           "model_images", "start_points_nm", "validate_images", "validate_previous_command",
           "fitted_modes", "mirror_phase_rad", "command_zernike_nm", "require_zernike_mirror",
           "LIKELIHOODS"]
