"""The phase-diversity environment as pure JAX functions (gymnax style).

``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)``
are pure, jit-able and vmappable over environments and seeds. ``params`` (an
:class:`~wavefront_rl.env.params.EnvParams`) is passed as a Python object: either a record of
host numbers (compiled in) or one whose numeric fields are traced arrays
(:meth:`~wavefront_rl.env.params.EnvParams.with_numbers`), as the trainer does so that a sweep
over SNR, RMS, episode length and the other numbers is one program.

Observation layout (float32, length ``2 M^2 + n_actuators``): the in-focus image, then the
diversity image, each flattened row-major (x fastest), in the configured normalisation, then the
previous DM command in action units (zeros after a reset). Noisy pixels are clipped to the
declared bounds (:func:`observation_bounds`).

Action: in [-1, 1]^n_actuators, finite out-of-range values clipped; what it commands is the
mirror's (``params.mirror``, a :class:`~wavefront_rl.optics.mirror.DeformableMirror`; this
module asks it and never its kind). On the paper's ideal Zernike mirror it is the absolute DM
shape, times ``params.resolved_action_scale_nm`` nm, on Zernike modes Noll 2 .. n_actuators+1;
on the actuator mirror (:mod:`wavefront_rl.optics.actuator_mirror`) the command of its active
actuators (or of its first ``dm_n_controlled`` mirror modes), clipped to the stroke, the
in-focus phase being the aberration's plus the mirror's wavefront, residuals maps over the
pupil. With mirror errors (``params.dm_errors``) the images, Strehl ratios, residuals and
:func:`fitting_limit_strehl` are the bench's erroneous mirror's, while the command of an action
(:func:`dm_command_nm`), :func:`perfect_action` and :func:`dm_shape_nm` stay the model's
(:func:`bench_perfect_action` is the actual mirror's best command). NaN checks live in the
Gymnasium wrappers (a jit-compiled function cannot raise); see :func:`validate_action`.

Reward: ``-(1 - SR)^(2/5)`` with SR the Strehl of the in-focus image of the new observation,
read under ``params.strehl_definition`` (default: the optical-axis pixel), measured on the noisy
image and clipped to [0, 1] (or the noise-free SR with ``reward_strehl="noise_free"``), so it
always lies in [-1, 0].
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..optics.aberrations import sample_aberrations
from ..optics.instrument import normalize_channels, strehl_on_axis, strehl_peak
from ..optics.mirror import pupil_rms  # noqa: F401 (core.pupil_rms: the residual maps' RMS)
from ..optics.mismatch import (bank_detector, bank_images, bank_strehl, bench_images, bench_strehl,
                              with_detector_offset)
from ..optics.noise import noisy_images, peak_photons
from .params import MAX_WAVEFRONT_WAVES, EnvParams

#: Declared image bounds, in units of each channel's normalisation peak.
IMAGE_LOW, IMAGE_HIGH = -1.0, 3.0


@struct.dataclass
class EnvState:
    """State of one environment (add leading axes to batch it).

    Attributes
    ----------
    aberration_nm : (n_modes,) float32
        Static entrance aberration of the episode, nm RMS, Noll 2 ..
    dm_command : (n_actuators,) float32
        Last DM command, action units in [-1, 1].
    time : int32
        Steps taken in the episode.
    snr : float32 or None
        The episode's SNR when it is drawn per episode (``params.snr_max`` set), else ``None``
        (every episode has ``params.snr``).
    bench : int32 or None
        The episode's bench in the bank when ``params.mismatch`` is a bank of benches (domain
        randomisation), else ``None``.
    """

    aberration_nm: jax.Array
    dm_command: jax.Array
    time: jax.Array
    snr: Any = None
    bench: Any = None


def observation_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 arrays of the observation space."""
    scale = np.asarray(params.instrument.channel_scale, np.float64)
    m2 = params.image_size
    img_low = np.concatenate([np.full(m2, IMAGE_LOW * s) for s in scale])
    img_high = np.concatenate([np.full(m2, IMAGE_HIGH * s) for s in scale])
    low = np.concatenate([img_low, -np.ones(params.n_actuators)]).astype(np.float32)
    high = np.concatenate([img_high, np.ones(params.n_actuators)]).astype(np.float32)
    return low, high


def dm_shape_nm(action, params: EnvParams):
    """The model's mirror shape (nm) of an action in [-1, 1] (:meth:`DeformableMirror.shape_nm`):
    on the Zernike mirror all ``n_modes`` coefficients (zeros beyond n_actuators); on the
    actuator mirror the wavefront map ``(..., n_pupil, n_pupil)`` (the model's; the bench's,
    with ``dm_errors``, is :func:`applied_dm_shape_nm`)."""
    return params.mirror.shape_nm(action, params)


def perfect_action(aberration_nm, params: EnvParams):
    """The action that cancels the correctable part of an aberration (may exceed [-1, 1]),
    according to the *model* (the nominal mirror): what a controller that knew the aberration
    exactly would command (the oracle, phase diversity's correction). See
    :meth:`DeformableMirror.perfect_action`; with mirror errors the bench's best is
    :func:`bench_perfect_action`."""
    return params.mirror.perfect_action(aberration_nm, params)


def bench_perfect_action(aberration_nm, params: EnvParams):
    """The best action ``(..., n_actuators)`` for aberrations ``(..., n_modes)`` nm on the
    bench's *actual* mirror (:meth:`DeformableMirror.bench_perfect_action`; mirrors with a
    fitting limit): :func:`perfect_action` itself when the mirror is nominal. The denominator
    of "fraction of the fitting limit" (:func:`fitting_limit_strehl`)."""
    return params.mirror.bench_perfect_action(aberration_nm, params)


def applied_dm_shape_nm(action, params: EnvParams, bench=None):
    """The mirror's actual shape (nm) for ``action``: :func:`dm_shape_nm` through the bench's
    errors (``params.mismatch``'s gains and cross-talk on the Zernike mirror, ``bench`` the
    bench's index in a bank, ``EnvState.bench``; ``dm_errors`` on the actuator mirror)."""
    return params.mirror.applied_shape_nm(action, params, bench)


def residual_nm(aberration_nm, action, params: EnvParams, bench=None):
    """Residual wavefront (nm) after ``action`` (clipped to [-1, 1]), the mirror's actual shape
    applied: Zernike coefficients ``c + d`` (Noll 2 ..) on the Zernike mirror, a map
    ``(..., n_pupil, n_pupil)`` over the pupil on the actuator mirror."""
    return params.mirror.residual_nm(aberration_nm, action, params, bench)


def residual_rms_nm(aberration_nm, action, params: EnvParams, bench=None):
    """Residual wavefront RMS in nm after applying ``action`` (clipped to [-1, 1]): the norm
    of the coefficients, or the RMS of the map over the pupil, piston removed."""
    return params.mirror.residual_rms_nm(aberration_nm, action, params, bench)


def residual_wrapping(aberration_nm, action, params: EnvParams, bench=None) -> dict:
    """:func:`~wavefront_rl.optics.instrument.phase_wrapping` of the residual after ``action``
    (clipped to [-1, 1]): ``{"rms_nm", "wrapped_rms_nm", "wrapped_fraction"}``.

    A residual much larger than its value modulo one wavelength has the images, and the
    Strehl ratio, of that much smaller phase: a fair Strehl ratio on a wavefront far from flat,
    with little in the images for the agent to correct
    (:func:`~wavefront_rl.env.benchmark.classify_wrapping`).
    """
    return params.mirror.residual_wrapping(aberration_nm, action, params, bench)


def observe(key, aberration_nm, action, params: EnvParams, snr=None, bench=None):
    """Images of the pupil ``aberration + DM(action)``: ``(obs, strehls)``.

    ``action`` must already be clipped. Works for any leading batch shape. ``snr``: the
    episode's SNR (an array of the batch shape) when drawn per episode, default ``params.snr``.
    ``strehls`` is a dict
    of arrays of the batch shape:

    * ``strehl``: noise-free Strehl under ``params.strehl_definition``;
    * ``strehl_measured``: the same read from the in-focus image *as observed* (noisy, clipped
      to the declared bounds, so at most ``IMAGE_HIGH`` = 3);
    * ``strehl_on_axis``, ``strehl_peak``: the noise-free value under each definition.

    ``bench``: the episode's bench (int array of the batch shape) when ``params.mismatch`` is a
    bank of benches.
    """
    if snr is None:
        snr = params.snr
    elif params.snr is not None:
        snr = jnp.asarray(snr)[..., None, None, None]  # one SNR per image pair
    if params.bench_optics is not None or params.bench_bank is not None:  # the mirror's bench
        return _observe_bench(key, aberration_nm, action, params, snr, bench)
    clean = params.mirror.clean_images(aberration_nm, action, params)
    noisy = noisy_images(key, clean, snr, params.read_noise_e)
    img = normalize_channels(params.instrument, noisy)
    scale = jnp.asarray(params.instrument.channel_scale)[:, None, None]
    img = jnp.clip(img, IMAGE_LOW * scale, IMAGE_HIGH * scale)
    obs = _observation(img, action)
    # The measured Strehl is read back from the observation rather than taken from ``noisy``
    # directly: a second consumer of ``noisy`` makes XLA's CPU fusion recompute the whole noise
    # model (hash, Poisson search) for it and split out its exp/sqrt/log terms, which measured
    # 1.5-2x slower for the whole step. Channel 0 is never rescaled, so these are in in-focus
    # peak units. Row-major pixels: the optical axis (M/2, M/2) is index M/2 * M + M/2.
    return obs, _strehls(obs, strehl_on_axis(clean), strehl_peak(clean), params)


def _observation(images, action):
    """The observation vector: the images ``(..., 2, M, M)`` flattened, then the command."""
    batch = images.shape[:-3]
    return jnp.concatenate([images.reshape(batch + (-1,)), action.astype(jnp.float32)], axis=-1)


def _strehls(obs, on_axis, peak, params: EnvParams) -> dict:
    """The Strehl ratios of :func:`observe` from the observation and the noise-free values."""
    m = params.detector_pixels
    if params.strehl_definition == "on_axis":
        strehl_measured = obs[..., (m // 2) * m + m // 2]
    else:
        in_focus = jnp.arange(obs.shape[-1]) < params.image_size
        strehl_measured = jnp.max(jnp.where(in_focus, obs, -jnp.inf), axis=-1)
    return {
        "strehl": on_axis if params.strehl_definition == "on_axis" else peak,
        "strehl_measured": strehl_measured,
        "strehl_on_axis": on_axis,
        "strehl_peak": peak,
    }


def _observe_bench(key, aberration_nm, action, params: EnvParams, snr, bench=None):
    """:func:`observe` on a bench that is not the model (``params.mismatch``, see
    :mod:`wavefront_rl.optics.mismatch`), or on bench ``bench`` of a bank. The images are the
    bench's, in the model's units; ``strehl_measured`` is read from them exactly as on the model
    (what a bench can compute: its calibration errs with the mismatch); ``strehl_on_axis`` is
    the bench's true Strehl and ``strehl_peak`` the brightest noise-free pixel over that of the
    bench's flat wavefront."""
    wavefront = aberration_nm + applied_dm_shape_nm(action, params, bench)
    optics, bank = params.bench_optics, params.bench_bank
    if bank is None:
        optical = bench_images(optics, wavefront)
        clean = with_detector_offset(optics, optical)
        dark_e, flat_peak = optics.mismatch.dark_e, optics.flat_peak
        true_strehl = bench_strehl(optics, wavefront)
    else:
        optical = bank_images(bank, bench, wavefront)
        clean = optical + bank_detector(bank, bench, "detector_offset")[..., None, :, :]
        dark_e = bank_detector(bank, bench, "dark_e")[..., None, None, None]
        flat_peak = bank_detector(bank, bench, "flat_peak")
        true_strehl = bank_strehl(bank, bench, wavefront)
    if snr is not None and (bank is not None or dark_e > 0):  # dark electrons, in peak units
        clean = clean + jnp.float32(dark_e) / peak_photons(snr, params.read_noise_e)
    noisy = noisy_images(key, clean, snr, params.read_noise_e)
    img = normalize_channels(params.instrument, noisy)
    scale = jnp.asarray(params.instrument.channel_scale)[:, None, None]
    img = jnp.clip(img, IMAGE_LOW * scale, IMAGE_HIGH * scale)
    obs = _observation(img, action)
    peak = jnp.max(optical[..., 0, :, :], axis=(-2, -1)) / jnp.float32(flat_peak)
    return obs, _strehls(obs, true_strehl, peak, params)


def reward_from_strehl(strehl):
    """``-(1 - SR)^(2/5)`` with SR clipped to [0, 1]: always finite, in [-1, 0]."""
    return -jnp.power(1.0 - jnp.clip(strehl, 0.0, 1.0), 0.4)


def sample_screen(key, params: EnvParams, shape: tuple[int, ...] = ()):
    """Random entrance aberrations ``shape + (n_modes,)`` nm, drawn as the paper's section 4."""
    return sample_aberrations(
        key, shape, params.n_modes, params.screen_modes, params.rms_nm, params.psd_exponent,
        params.wavelength_nm, params.tiptilt_cap_lambda_over_d,
    )


def reset_to(key, aberration_nm, params: EnvParams, snr=None, bench=None):
    """Start an episode on a given aberration ``(n_modes,)`` nm: ``(obs, state, info)``.

    ``snr``: the episode's SNR when ``params.snr_max`` is set (default ``params.snr``).
    ``bench``: the episode's bench when ``params.mismatch`` is a bank (default: drawn
    uniformly from ``key``).
    """
    aberration_nm = jnp.asarray(aberration_nm, jnp.float32)
    # The zero DM command goes behind an optimization barrier: compiled as a literal constant,
    # XLA:CPU folds it into the image computation and builds a batched reset that measured
    # 1.6-2.3x the time of a step (130-175 against 65-95 ms at batch 1024, 2 cores); behind the
    # barrier a reset costs about one step. Values are those of the same step with a zero action.
    zero = jax.lax.optimization_barrier(
        jnp.zeros(aberration_nm.shape[:-1] + (params.n_actuators,), jnp.float32))
    if params.snr_max is not None and snr is None:
        snr = jnp.full(aberration_nm.shape[:-1], params.snr, jnp.float32)
    batch = aberration_nm.shape[:-1]
    if params.bench_bank is not None:
        k = len(params.bench_bank.mismatches)
        bench = (jax.random.randint(jax.random.fold_in(key, 2), batch, 0, k, jnp.int32)
                 if bench is None else jnp.broadcast_to(jnp.asarray(bench, jnp.int32), batch))
    else:
        bench = None
    obs, strehls = observe(key, aberration_nm, zero, params, snr, bench)
    state = EnvState(aberration_nm, zero, jnp.zeros(batch, jnp.int32),
                     None if params.snr_max is None else jnp.asarray(snr, jnp.float32), bench)
    info = _info(state, strehls, params)
    return obs, state, info


def reset(key, params: EnvParams):
    """Start an episode on a fresh random screen: ``(obs, state)``.

    With ``params.snr_max`` set, the episode's SNR is drawn log-uniformly in
    ``[snr, snr_max]`` (from a key of its own, so the screen and noise keys are those of a
    fixed-SNR reset).
    """
    k_screen, k_noise = jax.random.split(key)
    snr = None
    if params.snr_max is not None:
        u = jax.random.uniform(jax.random.fold_in(key, 1), (), jnp.float32)
        lo, hi = jnp.log(jnp.float32(params.snr)), jnp.log(jnp.float32(params.snr_max))
        snr = jnp.exp(lo + u * (hi - lo))
    obs, state, _ = reset_to(k_noise, sample_screen(k_screen, params), params, snr)
    return obs, state


def reset_batch(key, n: int, params: EnvParams):
    """``n`` fresh episodes: :func:`reset` on ``split(key, n)``, as ``(obs, state)`` with a leading axis."""
    return jax.vmap(lambda k: reset(k, params))(jax.random.split(key, n))


def autoreset(key, done, obs, state: EnvState, params: EnvParams, any_done=None):
    """Replace the environments where ``done`` by fresh episodes (the one auto-reset of the package).

    Parameters
    ----------
    key : key
        Reset key of the batch: the fresh episodes are :func:`reset_batch` ``(key, n)``.
    done : bool array ``(n,)``
        Which environments ended.
    obs, state : batched observations ``(n, obs_size)`` and :class:`EnvState`
        After the step that ended them.
    any_done : bool scalar, optional
        Whether any environment ended, if known without looking at ``done`` (default
        ``jnp.any(done)``). The reset images are only computed when it is true (``lax.cond``);
        under ``vmap`` a batched condition would compute them on every step, so a caller that
        vmaps (the PPO trainer, over seeds) passes a condition without a batch axis.

    Returns
    -------
    obs, state
        Fresh where ``done``, unchanged elsewhere.
    """
    n = done.shape[0]

    def with_reset(_):
        new_obs, new_state = reset_batch(key, n, params)
        pick = lambda new, old: jnp.where(done.reshape((n,) + (1,) * (old.ndim - 1)), new, old)
        return jax.tree.map(pick, new_obs, obs), jax.tree.map(pick, new_state, state)

    cond = jnp.any(done) if any_done is None else any_done
    return jax.lax.cond(cond, with_reset, lambda _: (obs, state), None)


def step(key, state: EnvState, action, params: EnvParams):
    """Apply the DM command ``action`` and observe.

    Returns ``(obs, state, reward, terminated, truncated, info)``; ``info`` holds ``strehl``
    (noise-free) and ``strehl_measured`` under ``params.strehl_definition``, the noise-free
    ``strehl_on_axis`` and ``strehl_peak`` (both definitions, always) and ``residual_rms_nm``.
    No automatic reset.
    """
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    obs, strehls = observe(key, state.aberration_nm, action, params, state.snr, state.bench)
    state = EnvState(state.aberration_nm, action, state.time + 1, state.snr, state.bench)
    reward = reward_from_strehl(
        strehls["strehl" if params.reward_strehl == "noise_free" else "strehl_measured"])
    truncated = state.time >= params.episode_length
    terminated = jnp.zeros_like(truncated)
    return obs, state, reward, terminated, truncated, _info(state, strehls, params)


def _info(state: EnvState, strehls, params: EnvParams) -> dict[str, Any]:
    return {**strehls,
            "residual_rms_nm": residual_rms_nm(state.aberration_nm, state.dm_command, params,
                                               state.bench),
            **({} if state.bench is None else {"bench": state.bench})}


def validate_action(action, params: EnvParams) -> np.ndarray:
    """Check an action on the host: shape ``(..., n_actuators)`` and finite, else ``ValueError``."""
    a = np.asarray(action, dtype=np.float32)
    if a.ndim == 0 or a.shape[-1] != params.n_actuators:
        raise ValueError(
            f"action must have shape (..., n_actuators={params.n_actuators}), got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError("action must be finite (no NaN or inf); values in [-1, 1], larger are clipped")
    return a


def validate_command(action, params: EnvParams, name: str = "action") -> np.ndarray:
    """:func:`validate_action` of one command, which must be exactly ``(n_actuators,)``
    (``ValueError`` naming ``name`` otherwise)."""
    a = validate_action(action, params)
    if a.shape != (params.n_actuators,):
        raise ValueError(f"{name} must have shape ({params.n_actuators},), got {a.shape}")
    return a


def host_observation(in_focus, diversity, previous_command, params: EnvParams) -> np.ndarray:
    """The observation vector, on the host, from two images and the previous DM command.

    Parameters
    ----------
    in_focus, diversity : array, (M, M)
        The two images in the configured normalisation (in-focus peak units for ``"common"``),
        ``M = params.detector_pixels``; finite.
    previous_command : array, (n_actuators,)
        The previous DM command in action units (clipped to [-1, 1]).
    params : EnvParams

    Returns
    -------
    ndarray, (2 M^2 + n_actuators,) float32
        The layout of :func:`observe`: both images flattened row-major, then the command.
        ``ValueError`` naming the argument for a wrong shape or a non-finite value.
    """
    m = params.detector_pixels
    imgs = [np.asarray(in_focus, np.float32), np.asarray(diversity, np.float32)]
    for name, img in zip(("in_focus", "diversity"), imgs):
        if img.shape != (m, m):
            raise ValueError(f"{name} must have shape ({m}, {m}), got {img.shape}")
        if not np.all(np.isfinite(img)):
            raise ValueError(f"{name} must be finite")
    prev = validate_command(previous_command, params, "previous_command")
    return np.concatenate([imgs[0].ravel(), imgs[1].ravel(), np.clip(prev, -1, 1)])


def validate_aberration(aberration_nm, params: EnvParams, batch: tuple[int, ...] = ()) -> np.ndarray:
    """Check a replayed aberration: shape ``batch + (n_modes,)`` nm and finite, else ``ValueError``."""
    c = np.asarray(aberration_nm, dtype=np.float32)
    if c.shape[-1:] != (params.n_modes,) or (batch and c.shape[:-1] != batch):
        raise ValueError(
            f"aberration_nm must have shape {batch + (params.n_modes,)} (n_modes={params.n_modes}, "
            f"nm RMS, Noll 2..{params.n_modes + 1}), got {c.shape}"
        )
    if not np.all(np.isfinite(c)):
        raise ValueError("aberration_nm must be finite (no NaN or inf)")
    max_nm = MAX_WAVEFRONT_WAVES * params.wavelength_nm
    rms = np.sqrt(np.sum(np.square(c, dtype=np.float64), axis=-1))
    if np.any(rms > max_nm):
        raise ValueError(f"aberration_nm must have an RMS (norm) of at most {MAX_WAVEFRONT_WAVES} "
                         f"wavelengths = {max_nm:g} nm, got {rms.max():g} nm")
    return c


# ------------------------------------------------------------------------------------------------
# The mirror's fitting limit (mirrors with ``has_fitting_limit``: the actuator mirror)
# ------------------------------------------------------------------------------------------------


def dm_command_nm(action, params: EnvParams):
    """The mirror's command (nm) of an action (clip it to [-1, 1] first):
    :meth:`DeformableMirror.command_nm` (on the actuator mirror the actuators' commands
    ``(..., n_active)``, through the modes with ``dm_n_controlled``, clipped to the stroke)."""
    return params.mirror.command_nm(action, params)


def fitting_limit_strehl(aberration_nm, params: EnvParams):
    """The noise-free Strehl ratio ``(...)`` of the fitting limit, in JAX.

    :func:`bench_perfect_action` (clipped to [-1, 1]) applied to the aberrations
    ``(..., n_modes)`` nm, its in-focus image on the bench read under
    ``params.strehl_definition``: the denominator of a result as a fraction of the limit. It
    matches :func:`fitting_limit`'s ``strehl`` (host, ``lsq_linear``) to about 1e-3
    (``tests/test_dm_env.py``). One-line ``ValueError`` on a mirror without a fitting limit.
    """
    return params.mirror.fitting_limit_strehl(aberration_nm, params)


def model_limit_strehl(aberration_nm, params: EnvParams):
    """The noise-free Strehl ratio ``(...)`` on the bench of the *model's* best command
    (:func:`perfect_action`, clipped to [-1, 1]): what a controller that knew the aberration
    exactly but not the mirror's errors reaches (the oracle). :func:`fitting_limit_strehl`
    without ``dm_errors``; at most about that with them."""
    return params.mirror.model_limit_strehl(aberration_nm, params)


def fitting_limit(aberration_nm, params: EnvParams) -> dict:
    """The mirror's fitting limit of one screen ``(n_modes,)`` nm (host, float64):
    :meth:`DeformableMirror.fitting_limit`, on the bench's actual mirror (with ``dm_errors``
    the erroneous one), plus ``action``: that command in action units (before the
    environment's clip to [-1, 1]). ``ValueError`` on a mirror without a fitting limit.
    """
    mirror = params.mirror
    if not mirror.has_fitting_limit:
        raise mirror.refusal("fitting_limit")
    return mirror.fitting_limit(validate_aberration(aberration_nm, params), params)
