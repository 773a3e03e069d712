"""The paper's fixed benchmark: 100 screens drawn deterministically from a seed.

Every run is scored on the same screens (paper, section 5.1). The screens depend only on the
seed and on the aberration parameters of ``EnvParams`` (modes, RMS, exponent, wavelength, cap).
The SNR is fixed too: a run whose SNR is drawn per episode (``snr_max`` set) is scored at its
lowest SNR, ``snr`` (:func:`~wavefront_rl.env.core.reset_to`'s default), so that its curve reads
against that of a fixed-SNR run there; its score over the range is the ``snr_generalisation``
analysis (:mod:`wavefront_rl.reproduction.analyses`).
JAX's threefry generator makes the random draws identical on every machine and JAX >= 0.5;
the screens computed from them may differ in the last float32 bits (1-3 ulp between JAX 0.5
and 0.10). ``tests/test_golden.py`` pins both.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import core
from .._checks import is_concrete
from .core import sample_screen
from .params import EnvParams

BENCHMARK_SEED = 2024
BENCHMARK_SIZE = 100
#: The benchmark's extra entries with the actuator mirror (``dm="gaussian"``): the mean
#: fitting-limit Strehl of the screens and the mean of each screen's SR over its limit's.
LIMIT_COLUMNS = ("bench_fitting_limit_strehl_mean", "bench_strehl_fraction_of_limit_mean")


def benchmark_keys(seed: int = BENCHMARK_SEED):
    """``(screen_key, noise_key)`` of the benchmark: screens and the fixed noise realisation."""
    root = jax.random.PRNGKey(seed)
    return jax.random.split(root)


def benchmark_screens(params: EnvParams, n: int = BENCHMARK_SIZE, seed: int = BENCHMARK_SEED):
    """The ``(n, n_modes)`` float32 benchmark aberrations in nm RMS (Noll 2 ..)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    screen_key, _ = benchmark_keys(seed)
    return sample_screen(screen_key, params, (n,))


def episode_noise_keys(noise_key, n_screens: int, episode_length: int):
    """Noise keys ``(episode_length + 1, n_screens)`` of an evaluation episode.

    Row 0 is the reset, row ``i`` the ``i``-th step: ``split(fold_in(noise_key, i), n_screens)``.
    Every evaluator in the package uses these, so they all see the same noise realisation.
    """
    return jax.vmap(lambda i: jax.random.split(jax.random.fold_in(noise_key, i), n_screens))(
        jnp.arange(episode_length + 1))


def run_episode(act, params: EnvParams, screens, noise_key, horizon: int | None = None):
    """One full episode of a JAX policy on each screen (pure; jit it or call it inside a jit).

    Parameters
    ----------
    act : callable
        ``act(obs) -> actions`` on a batch ``(n, obs_size)``, traceable by JAX.
    params : EnvParams
    screens : array ``(n, n_modes)``
        Aberrations in nm.
    noise_key : key
        See :func:`episode_noise_keys`.
    horizon : int, optional
        Steps the compiled loop runs, default ``params.episode_length``; needed (and at least
        every member's length) when ``params.episode_length`` is traced. Steps beyond the
        episode's length change nothing: observations, state and ``infos`` stay those of its
        last step.

    Returns
    -------
    info0 : dict
        The step ``info`` entries (:func:`~wavefront_rl.env.core.step`) after the reset, each
        ``(n,)``.
    infos : dict
        The same after each step, each ``(episode_length, n)``, plus ``action``
        ``(episode_length, n, n_actuators)``: what ``act`` returned (before the environment's
        clip to [-1, 1]).
    """
    fixed = is_concrete(params.episode_length)
    if horizon is None:
        if not fixed:
            raise ValueError("horizon (an int) is needed when params.episode_length is traced")
        horizon = int(params.episode_length)
    keys = episode_noise_keys(noise_key, screens.shape[0], horizon)
    obs, state, info0 = jax.vmap(lambda k, c: core.reset_to(k, c, params))(keys[0], screens)

    def one_step(carry, k):
        obs, state = carry
        action = act(obs)
        obs, state, _, _, _, info = jax.vmap(lambda kk, s, a: core.step(kk, s, a, params))(
            k, state, action)
        return (obs, state), {**info, "action": action}

    if fixed and horizon == params.episode_length:
        _, infos = jax.lax.scan(one_step, (obs, state), keys[1:])
        return info0, infos

    def masked_step(carry, x):  # a traced length: the steps past it keep the last values
        k, i = x
        (obs, state), last = carry
        (new_obs, new_state), info = one_step((obs, state), k)
        live = i < params.episode_length
        pick = lambda a, b: jnp.where(live, a, b)
        carry = jax.tree.map(pick, ((new_obs, new_state), info), ((obs, state), last))
        return carry, carry[1]

    first = {**info0, "action": jnp.zeros(screens.shape[:1] + (params.n_actuators,), jnp.float32)}
    _, infos = jax.lax.scan(masked_step, ((obs, state), first), (keys[1:], jnp.arange(horizon)))
    return info0, infos


@functools.lru_cache(maxsize=64)
def _vmapped_env(params: EnvParams):
    reset = jax.jit(jax.vmap(lambda k, c: core.reset_to(k, c, params)))
    step = jax.jit(jax.vmap(lambda k, st, a: core.step(k, st, a, params)))
    return reset, step


def run_episode_stepwise(act, params: EnvParams, screens, noise_key):
    """:func:`run_episode` with the policy and the environment compiled apart, the steps looped
    on the host: the same keys, so the same noise and results. For a policy that is costly to
    compile (phase diversity's fit) evaluated on many environments (benches), which then
    compile only the environment. ``act`` takes and returns host or device arrays (jit it)."""
    params_len = int(params.episode_length)
    keys = episode_noise_keys(noise_key, screens.shape[0], params_len)
    reset, step = _vmapped_env(params)
    obs, state, info0 = reset(keys[0], jnp.asarray(screens, jnp.float32))
    infos = []
    for i in range(params_len):
        action = jnp.asarray(act(obs), jnp.float32)
        obs, state, _, _, _, info = step(keys[i + 1], state, action)
        infos.append({**info, "action": action})
    return info0, {k: jnp.stack([x[k] for x in infos]) for k in infos[0]}


def correction_diagnostics(screens, actions, params: EnvParams) -> dict:
    """What an episode's commands did, mode group by mode group (pure JAX; any batch shape).

    Parameters
    ----------
    screens : array ``(n, n_modes)``
        Entrance aberrations, nm.
    actions : array ``(episode_length, n, n_actuators)``
        The commands of each step, before the environment's clip (``infos["action"]`` of
        :func:`run_episode`).
    params : EnvParams

    Returns
    -------
    dict of arrays
        Per screen, ``(n,)``, at the end of the episode: ``residual_rms_nm`` (all modes),
        ``residual_rms_nm_no_tiptilt`` (Noll 4 onwards), ``image_offset_px`` (the shift of the
        in-focus image that the tip/tilt residual causes: a Noll 2 coefficient ``a`` nm tilts
        the wavefront by ``4 a / lambda`` lambda/D, times ``pixels_per_lambda_over_d``); and,
        as scalars over every step and screen, ``clip_fraction_tiptilt`` and
        ``clip_fraction_higher``: the fraction of commands beyond ``|1|`` for tip/tilt and the
        other modes (NaN when the DM has no such mode).

        With ``dm="gaussian"`` (:func:`_map_diagnostics`) the same names, from the residual
        map over the pupil: tip/tilt are its projections on Zernike Noll 2 and 3; on mirror
        modes (``dm_n_controlled``) the first two, tip and tilt, are the tip/tilt commands; on
        actuators no command is tip/tilt (``clip_fraction_tiptilt`` NaN) and
        ``clip_fraction_higher`` counts every actuator's.
    """
    if not params.mirror.zernike_residual:  # a residual map over the pupil
        return _map_diagnostics(screens, actions, params)
    residual = screens + core.dm_shape_nm(jnp.clip(actions[-1], -1.0, 1.0), params)
    tiptilt = residual[..., :2]
    beyond = jnp.abs(actions) > 1.0
    nan = jnp.float32(jnp.nan)
    return {
        "residual_rms_nm": jnp.sqrt(jnp.sum(residual ** 2, axis=-1)),
        "residual_rms_nm_no_tiptilt": jnp.sqrt(jnp.sum(residual[..., 2:] ** 2, axis=-1)),
        "image_offset_px": 4.0 * params.pixels_per_lambda_over_d / params.wavelength_nm
        * jnp.sqrt(jnp.sum(tiptilt ** 2, axis=-1)),
        "clip_fraction_tiptilt": beyond[..., :2].mean(),
        "clip_fraction_higher": beyond[..., 2:].mean() if params.n_actuators > 2 else nan,
    }


def _map_diagnostics(screens, actions, params: EnvParams) -> dict:
    """:func:`correction_diagnostics` of a mirror whose residual is a map (the actuator mirror)."""
    maps = core.residual_nm(screens, actions[-1], params)  # (n, N, N) nm
    inst = params.instrument
    a = jnp.asarray(inst.aperture)
    n = inst.n_pupil
    nm_per_rad = params.wavelength_nm / (2 * np.pi)
    z = jnp.asarray(inst.basis_rad_per_nm[:2].reshape(2, n, n) * nm_per_rad)  # nm per nm
    # least-squares tip/tilt coefficients over the pupil (nm RMS, like Noll 2-3 of a screen)
    zz = jnp.sum(a * z[:, None] * z[None], axis=(-2, -1))  # (2, 2)
    zr = jnp.sum(a * maps[..., None, :, :] * z, axis=(-2, -1))  # (n, 2)
    tiptilt = jnp.linalg.solve(zz, zr[..., None])[..., 0]
    no_tiptilt = maps - jnp.einsum("...k,kij->...ij", tiptilt, z)
    beyond = jnp.abs(actions) > 1.0
    nan = jnp.float32(jnp.nan)
    if params.dm_n_controlled is None:  # actuators: none is tip/tilt
        clip_tt, clip_higher = nan, beyond.mean()
    else:
        clip_tt = beyond[..., :2].mean()
        clip_higher = beyond[..., 2:].mean() if params.n_actuators > 2 else nan
    return {
        "residual_rms_nm": core.pupil_rms(maps, params),
        "residual_rms_nm_no_tiptilt": core.pupil_rms(no_tiptilt, params),
        "image_offset_px": 4.0 * params.pixels_per_lambda_over_d / params.wavelength_nm
        * jnp.sqrt(jnp.sum(tiptilt ** 2, axis=-1)),
        "clip_fraction_tiptilt": clip_tt,
        "clip_fraction_higher": clip_higher,
    }


def summary_stats(x, axis=-1) -> dict:
    """``{"mean", "median", "p25", "p75"}`` of ``x`` along ``axis`` (JAX; works inside a jit).

    The one place these statistics are computed: the training benchmark, evaluation and the
    run summaries all use it. Call ``float`` on the values for host-side use.
    """
    x = jnp.asarray(x)
    p25, p50, p75 = jnp.percentile(x, jnp.array([25.0, 50.0, 75.0]), axis=axis)
    return {"mean": jnp.mean(x, axis=axis), "median": p50, "p25": p25, "p75": p75}


#: A residual *reaches half a wave* when more than this fraction of the pupil is more than pi
#: from the mean field's phase (``wrapped_fraction`` of
#: :func:`~wavefront_rl.env.core.residual_wrapping`): wrapped, or merely large.
HALF_WAVE_PUPIL_FRACTION = 0.01
#: A residual is *wrapped* when its RMS modulo one wave is at most this fraction of its RMS ...
WRAPPED_RMS_RATIO = 0.5
#: ... and at most this many waves RMS (lambda/8: Marechal SR above 0.54), so that its images
#: are those of a nearly corrected wavefront while the wavefront is not.
WRAPPED_RMS_MAX_WAVES = 1 / 8


def classify_wrapping(wrapping: dict, wavelength_nm: float):
    """``(wrapped, half_wave)`` boolean arrays of residuals described by ``wrapping``.

    ``wrapping``: :func:`~wavefront_rl.env.core.residual_wrapping`'s ``{"rms_nm",
    "wrapped_rms_nm", "wrapped_fraction"}`` (any shape; JAX or numpy, works inside a jit).
    ``wrapped``: the images show less than :data:`WRAPPED_RMS_RATIO` of the residual's RMS,
    and what they show is below :data:`WRAPPED_RMS_MAX_WAVES`: whole waves hide the rest, an
    end state that looks nearly corrected and is not. A large smooth residual spread over
    several waves (images far from corrected; every entrance screen at 125 nm) is not wrapped.
    ``half_wave``: more than :data:`HALF_WAVE_PUPIL_FRACTION` of the pupil is over half a wave
    from the mean field's phase, wrapped or merely large.
    """
    w, r = wrapping["wrapped_rms_nm"], wrapping["rms_nm"]
    wrapped = (w <= WRAPPED_RMS_RATIO * r) & (w <= WRAPPED_RMS_MAX_WAVES * wavelength_nm)
    return wrapped, wrapping["wrapped_fraction"] > HALF_WAVE_PUPIL_FRACTION


def wrapping_summary(wrapped, half_wave, strehl) -> dict:
    """How many end states are wrapped or reach half a wave, and what they score (host numpy).

    Arrays of the same shape, one entry per screen (and seed): :func:`classify_wrapping`'s two
    masks and the end-of-episode SR. Returns ``wrapped_screens`` and ``half_wave_screens``
    (fractions of the entries), ``strehl_wrapped_mean``, ``strehl_unwrapped_mean`` and
    ``strehl_half_wave_mean`` (``None`` for an empty group).
    """
    w = np.asarray(wrapped, bool).ravel()
    h = np.asarray(half_wave, bool).ravel()
    sr = np.asarray(strehl, np.float64).ravel()
    mean = lambda x: float(x.mean()) if x.size else None
    return {"wrapped_screens": float(w.mean()), "strehl_wrapped_mean": mean(sr[w]),
            "strehl_unwrapped_mean": mean(sr[~w]), "half_wave_screens": float(h.mean()),
            "strehl_half_wave_mean": mean(sr[h])}


@functools.lru_cache(maxsize=16)
def benchmark_constants(params: EnvParams):
    """The benchmark screens and noise key as numpy, computed eagerly (even while tracing) and
    cached, so that a compiled program holds them as constants."""
    with jax.ensure_compile_time_eval():
        screens = np.asarray(benchmark_screens(params))
        noise_key = np.asarray(benchmark_keys()[1])
    return screens, noise_key


def benchmark_metrics(act, params: EnvParams, horizon: int | None = None) -> dict:
    """A deterministic policy on the fixed benchmark for one full episode (pure; jit it).

    ``act(obs) -> actions`` on a batch ``(100, obs_size)``, traceable; it may return commands
    beyond [-1, 1] (the environment clips them), which the clip-fraction diagnostics count.
    Every call sees the same noise realisation (:func:`episode_noise_keys` of the benchmark
    noise key). With host-number ``params`` the screens are compiled-in constants; with traced
    numbers (a sweep) they are drawn inside the program from the same key, so they follow the
    member's RMS and exponent (equal to float32 rounding). With ``params.snr_max`` set, every
    screen is observed at ``params.snr``, the lowest SNR of the drawn range (see the module
    docstring). ``horizon``: see :func:`run_episode`.

    Returns
    -------
    dict of scalars
        ``bench_strehl_{mean,median,p25,p75}``: noise-free end-of-episode Strehl under
        ``params.strehl_definition``, the paper's score; ``bench_strehl_measured_{...}``: the
        same from the noisy image; ``bench_strehl_on_axis_mean`` and
        ``bench_strehl_peak_mean``: noise-free, under each definition;
        ``bench_strehl_per_step`` ``(episode_length + 1,)``: mean noise-free Strehl after the
        reset (index 0, before any correction) and after each step; and the means over screens
        of :func:`correction_diagnostics`: ``bench_residual_rms_nm``,
        ``bench_residual_rms_nm_no_tiptilt``, ``bench_image_offset_px``,
        ``bench_clip_fraction_tiptilt``, ``bench_clip_fraction_higher``. With
        ``dm="gaussian"`` also :data:`LIMIT_COLUMNS`: ``bench_fitting_limit_strehl_mean``, the
        mean over screens of each screen's fitting-limit Strehl
        (:func:`~wavefront_rl.env.core.fitting_limit_strehl`, same definition, noise-free),
        and ``bench_strehl_fraction_of_limit_mean``, the mean of each screen's end SR over its
        limit's.
    """
    if is_concrete(params.rms_nm, params.psd_exponent, params.tiptilt_cap_lambda_over_d):
        screens, noise_key = benchmark_constants(params)
    else:
        screens = benchmark_screens(params)
        with jax.ensure_compile_time_eval():
            noise_key = np.asarray(benchmark_keys()[1])
    screens = jnp.asarray(screens)
    info0, infos = run_episode(act, params, screens, jnp.asarray(noise_key), horizon)
    out = {}
    for name, key in (("bench_strehl", "strehl"), ("bench_strehl_measured", "strehl_measured")):
        out.update({f"{name}_{k}": v for k, v in summary_stats(infos[key][-1]).items()})
    out["bench_strehl_on_axis_mean"] = infos["strehl_on_axis"][-1].mean()
    out["bench_strehl_peak_mean"] = infos["strehl_peak"][-1].mean()
    out["bench_strehl_per_step"] = jnp.concatenate([info0["strehl"].mean()[None],
                                                    infos["strehl"].mean(axis=1)])
    diag = correction_diagnostics(screens, infos["action"], params)
    out.update({f"bench_{k}": jnp.mean(v) for k, v in diag.items()})
    if params.mirror.has_fitting_limit:
        limit = core.fitting_limit_strehl(screens, params)
        out["bench_fitting_limit_strehl_mean"] = limit.mean()
        out["bench_strehl_fraction_of_limit_mean"] = jnp.mean(infos["strehl"][-1] / limit)
    return out


@functools.lru_cache(maxsize=32)
def benchmark_evaluator(policy_fn, params: EnvParams):
    """``evaluate(agent_params, env=params, horizon=None) -> benchmark_metrics(...)``.

    What a trainer receives to score itself after every update (for PPO,
    ``benchmark_evaluator(ppo.policy_mean, env_params)``: the unclipped mean, which the
    environment clips). Inside a sweep the trainer passes ``env``, the member's parameters
    with traced numbers, and ``horizon``, the longest episode of its members (see
    :func:`run_episode`). Cached, so that the same arguments give the same (hashable) function
    and a compiled update is reused.
    """
    benchmark_constants(params)  # eagerly, outside any trace

    def evaluate(agent_params, env: EnvParams | None = None, horizon: int | None = None):
        return benchmark_metrics(lambda obs: policy_fn(agent_params, obs),
                                 params if env is None else env, horizon)

    return evaluate


@functools.lru_cache(maxsize=16)
def _host_episode_fns(params: EnvParams):
    reset = jax.jit(jax.vmap(lambda k, c: core.reset_to(k, c, params)))
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, params)))
    return reset, step


def evaluate_host_policy(act, params: EnvParams, screens=None, seed: int = BENCHMARK_SEED) -> dict:
    """Run a host-side policy (numpy in, array out) for one full episode on each benchmark screen.

    Same screens and noise realisation as :func:`run_episode` with the benchmark keys, so an SB3
    policy scored here and a JAX policy scored in training are directly comparable.

    Parameters
    ----------
    act : callable
        ``act(obs) -> actions`` for a batch ``(n_screens, obs_size)`` of observations, e.g.
        ``lambda o: sb3_model.predict(o, deterministic=True)[0]``.
    params : EnvParams
    screens : array ``(n, n_modes)``, optional
        Aberrations in nm; default :func:`benchmark_screens` of ``params`` and ``seed``.
    seed : int
        Benchmark seed (screens and the fixed noise realisation).

    Returns
    -------
    dict
        The step ``info`` entries at the end of the episode, per screen (``strehl`` noise-free
        and ``strehl_measured`` under ``params.strehl_definition``, ``strehl_on_axis``,
        ``strehl_peak``, ``residual_rms_nm``) and ``strehl_per_step`` (``(episode_length, n)``),
        numpy arrays.
    """
    if screens is None:
        screens = benchmark_screens(params, seed=seed)
    screens = jnp.asarray(screens, jnp.float32)
    reset, step = _host_episode_fns(params)
    keys = episode_noise_keys(benchmark_keys(seed)[1], screens.shape[0], params.episode_length)
    obs, state, _ = reset(keys[0], screens)
    per_step = []
    for k in keys[1:]:
        action = core.validate_action(act(np.array(obs)), params)
        obs, state, _, _, _, info = step(k, state, jnp.asarray(action))
        per_step.append(np.asarray(info["strehl"]))
    out = {k: np.asarray(v) for k, v in info.items()}
    out["strehl_per_step"] = np.stack(per_step)
    return out
