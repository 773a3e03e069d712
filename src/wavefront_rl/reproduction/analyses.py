"""A sweep's analyses: the evaluations its figures need beyond the learning curves.

:func:`run_analyses` runs the analyses a :class:`~wavefront_rl.runs.sweep.Sweep` names
(``Sweep.analyses``) and writes each to ``OUTPUT/sweeps/<sweep>/<analysis>.json``. Every
analysis is also a public function returning the same JSON-ready dictionary:

* :func:`longer_episodes` (``episode_length``, ``n_modes`` and ``uncontrolled_modes``, beyond
  the paper's 5.2, 5.3 and 5.6): each agent run for more steps than it was trained for, the SR
  after every step.
* :func:`pv_wrappings` (``pv_table``, paper 5.2 table): peak-to-valley of the pupil phase of
  many screens per RMS, counted per 2 pi "wrapping"; the paper's rule for the minimum episode
  length; and the table's trained cells (OK / X) with the rule they give.
* :func:`rms_generalisation` (paper 5.4): agents trained at one RMS tested at five.
* :func:`pixel_snr` (paper 5.5): the typical maximum pixel SNR of the observations before
  correction, and example observations of one benchmark screen at several SNRs.
* :func:`snr_generalisation` (paper 5.5): agents trained at SNR 100, 10 and drawn per episode,
  tested over a range of SNRs; where the SNR-100 agent overtakes the SNR-10 one.
* :func:`uncontrolled_limit` (paper 5.6): the Strehl left by the uncontrollable modes of the
  benchmark screens (no trained run needed).

Every file is plain JSON (``allow_nan=False``; a non-finite number would be written ``null``)
with at least the keys

* ``analysis``: its name; ``status``: ``"ok"``, or ``"missing runs"`` when some trained runs it
  needs are missing or incomplete (no ``summary.json`` with ``"complete": true``, no checkpoint
nor ``policy.msgpack``,
  or a run directory holding another configuration than the sweep's), in which case the
  available runs are still evaluated; ``"error"`` (with ``error``) if it raised, see
  :func:`run_analyses`;
* ``missing_runs``: the names of those runs, ``missing_reasons``: ``{run: why}``;
* the parameters used (numbers of screens, seeds of the screens, run names and agent seeds).

Statistics ``{"mean", "median", "p25", "p75"}`` are those of
:func:`~wavefront_rl.env.benchmark.summary_stats` (25/75 %: linear interpolation). Strehl ratios
(SR) are noise-free end-of-episode values under the run's ``strehl_definition`` (the benchmark's
score). RMS in nm (coefficient space), phases in rad, peak-to-valley in waves (PV / 2 pi).

Agents are evaluated as :func:`~wavefront_rl.runs.policy.evaluate_policy` does (same
screens ``core.sample_screen(split(PRNGKey(seed))[0], ...)``, same noise key
``split(PRNGKey(seed))[1]``, the trained action scale and Strehl definition kept), except that
the numbers that change between evaluations (RMS, SNR, action scale...) are passed to one
compiled episode as traced values (:meth:`~wavefront_rl.env.params.EnvParams.with_numbers`),
so that testing an agent at nine SNRs compiles once; the per-seed means agree with
``evaluate_policy`` to float32 rounding. Every agent, seed and test value sees the same screens
(scaled to the test RMS) and the same noise key: the comparisons are paired.
"""

from __future__ import annotations

import functools
import json
import math
import os
from pathlib import Path
from typing import Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..env import core
from ..env.benchmark import (BENCHMARK_SEED, BENCHMARK_SIZE, benchmark_keys, benchmark_screens,
                             classify_wrapping, episode_noise_keys, run_episode,
                             wrapping_summary)
from ..env.params import EnvParams
from ..optics.instrument import (images_peak_units, normalize_channels, pupil_phase,
                                 strehl_exact, strehl_from_images)
from ..optics.noise import peak_photons
from ..runs.config import ConfigError
from ..runs.policy import evaluation_params
from ..runs.rundir import float_stats as _stats
from ..runs.rundir import read_summary
from ..runs.early_stop import read_decision
from ..runs.sweep import SweepRun
from . import catalogue
from .readers import log_crossover

#: The analyses a sweep may name, in the order :func:`run_analyses` runs them.
ANALYSES = ("longer_episodes", "pv_wrappings", "rms_generalisation", "pixel_snr",
            "snr_generalisation", "uncontrolled_limit")
#: Pupil samples across the diameter for the peak-to-valley (finer than the environment's 36,
#: so that the extreme values near the pupil edge are sampled closely).
PV_N_PUPIL = 64
#: Sizes of the full analyses (the paper's) and of the ``--quick`` profile.
FULL_SIZES = {"pv_screens": 1_000_000, "rms_screens": 1000, "pixel_snr_screens": 1000,
              "snr_episodes": 200, "longer_screens": 1000}
QUICK_SIZES = {"pv_screens": 10_000, "rms_screens": 20, "pixel_snr_screens": 20,
               "snr_episodes": 20, "longer_screens": 20}
#: Runs each agent analysis evaluates: ``(sweep, run names)``.
RMS_RUNS = ("rms_generalisation", ("wide_action_scale", "rms_lambda6", "rms_lambda3"))
SNR_RUNS = ("snr", ("reference", "snr_10", "snr_drawn"))


# ------------------------------------------------------------------------------------------------
# Runs on disk
# ------------------------------------------------------------------------------------------------


def _sweep_run(sweep_name: str, run_name: str) -> SweepRun:
    for r in catalogue.SWEEPS[sweep_name].runs:
        if r.name == run_name:
            return r
    raise KeyError(f"sweep {sweep_name!r} has no run {run_name!r}")


def run_availability(output, run: SweepRun, require_complete: bool = True) -> dict:
    """Whether ``OUTPUT/run.name`` holds a usable training of the sweep run ``run``.

    Returns ``{"run", "available", "reason", "complete", "updates", "timesteps", "seeds",
    "summary"}``: ``available`` is false (with ``reason``) when the directory has no
    ``config.toml``, its environment differs from the sweep run's, it has no checkpoint, or
    (``require_complete``) no ``summary.json`` with ``"complete": true``. ``summary`` is the
    parsed ``summary.json`` or ``None``.
    """
    from ..runs.rundir import load_run_config

    run_dir = Path(output) / run.name
    info = {"run": run.name, "available": False, "reason": None, "complete": False,
            "updates": None, "timesteps": None, "seeds": None, "summary": None}
    if not (run_dir / "config.toml").is_file():
        info["reason"] = "not trained (no config.toml)"
        return info
    try:
        cfg = load_run_config(run_dir)
    except ConfigError as e:
        info["reason"] = f"unreadable config.toml: {e}"
        return info
    info["seeds"] = list(cfg.seeds)
    if cfg.env != run.resolve().env:
        info["reason"] = "holds another configuration than the sweep's (different [env])"
        return info
    summary = read_summary(run_dir)
    if summary is not None:
        info["summary"] = summary
        info["complete"] = summary.get("complete") is True
        info["updates"], info["timesteps"] = summary.get("updates"), summary.get("timesteps")
    has_checkpoint = (run_dir / "checkpoint.msgpack").is_file() and (run_dir / "checkpoint.json").is_file()
    if not (has_checkpoint or (run_dir / "policy.msgpack").is_file()):  # committed results: the policy alone
        info["reason"] = "no checkpoint or policy.msgpack"
        return info
    if require_complete and not info["complete"]:
        info["reason"] = "incomplete (no summary.json with \"complete\": true)"
        return info
    info["available"] = True
    return info


def _header(name: str, description: str, **params) -> dict:
    return {"analysis": name, "status": "ok", "description": description,
            "missing_runs": [], "missing_reasons": {}, **params}


def _mark_missing(out: dict, avail: dict) -> None:
    out["status"] = "missing runs"
    out["missing_runs"].append(avail["run"])
    out["missing_reasons"][avail["run"]] = avail["reason"]


# ------------------------------------------------------------------------------------------------
# Agent evaluation with traced numbers
# ------------------------------------------------------------------------------------------------

_EPISODES: dict = {}


def _episode_fn(p: EnvParams, act_fn):
    """A jitted ``f(agent_params, numbers, screens, noise_key) -> end-of-episode infos`` for every
    record with ``p``'s structure and episode length (its other numbers traced), acting with
    ``act_fn(agent_params, obs)``."""
    key = (p.structure_key, int(p.episode_length), act_fn)
    if key not in _EPISODES:
        template = p

        def episode(agent_params, numbers, screens, noise_key):
            env = template.with_numbers({**numbers, "episode_length": template.episode_length})
            act = lambda obs: act_fn(agent_params, obs)
            info0, infos = run_episode(act, env, screens, noise_key)
            return {"strehl": infos["strehl"][-1], "strehl_initial": info0["strehl"],
                    "strehl_per_step": infos["strehl"],
                    "residual_rms_nm": infos["residual_rms_nm"][-1],
                    **dict(zip(("wrapped_per_step", "half_wave_per_step"), classify_wrapping(
                        core.residual_wrapping(screens, infos["action"], env), env.wavelength_nm)))}

        _EPISODES[key] = jax.jit(episode)
    return _EPISODES[key]


def end_of_episode(policy, env_params: EnvParams, n_screens: int, seed: int = 0) -> dict:
    """One episode of a trained policy on each of ``n_screens`` fresh screens.

    Parameters
    ----------
    policy : Policy
        From :func:`~wavefront_rl.runs.policy.load_policies`.
    env_params : EnvParams
        Test conditions; the policy's trained action scale (nm per action unit) and Strehl
        definition are kept whatever they say, as in
        :func:`~wavefront_rl.runs.policy.evaluate_policy`.
    n_screens : int
    seed : int
        Screens ``core.sample_screen(split(PRNGKey(seed))[0], ...)`` at ``env_params.rms_nm``,
        noise key ``split(PRNGKey(seed))[1]`` (``evaluate_policy``'s).

    Returns
    -------
    dict of float64 arrays ``(n_screens,)``
        ``strehl``: noise-free end-of-episode SR; ``strehl_initial``: before any correction;
        ``residual_rms_nm``: end-of-episode residual wavefront RMS, nm;
        ``strehl_per_step`` ``(episode_length, n_screens)``: the noise-free SR after each step;
        and ``wrapped_per_step``, ``half_wave_per_step`` (same shape, 1.0 or 0.0): whether
        the residual after each step is wrapped, or reaches half a wave
        (:func:`~wavefront_rl.env.benchmark.classify_wrapping`).
    """
    p = evaluation_params(env_params, policy.env_params)
    k_screen, noise_key = jax.random.split(jax.random.PRNGKey(seed))
    screens = core.sample_screen(k_screen, p, (n_screens,))
    numbers = {k: v for k, v in p.numbers().items() if k != "episode_length"}
    out = _episode_fn(p, policy.act_fn)(policy.params, numbers, screens, noise_key)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def _evaluate_runs(output, sweep_name: str, run_names, conditions, n_screens: int, seed: int,
                   require_complete: bool, out: dict) -> dict:
    """Evaluate every seed of each available run under each ``(label, change(env) -> env)``."""
    from ..runs.policy import load_policies

    runs = {}
    for name in run_names:
        run = _sweep_run(sweep_name, name)
        avail = run_availability(output, run, require_complete)
        if not avail["available"]:
            _mark_missing(out, avail)
            continue
        try:
            policies = load_policies(Path(output) / name)
        except ConfigError as e:
            _mark_missing(out, {**avail, "reason": f"checkpoint unreadable: {e}"})
            continue
        trained = policies[0].env_params
        record = {"label": run.label, "seeds": [p.seed for p in policies],
                  "complete": avail["complete"], "updates": avail["updates"],
                  "timesteps": avail["timesteps"],
                  "trained_rms_nm": trained.rms_nm, "trained_snr": trained.snr,
                  "trained_snr_max": trained.snr_max,
                  "action_scale_nm": trained.resolved_action_scale_nm,
                  "strehl_definition": trained.strehl_definition, "results": []}
        for value, change in conditions:
            per_seed = [end_of_episode(pol, change(pol.env_params), n_screens, seed)
                        for pol in policies]
            sr = np.stack([r["strehl"] for r in per_seed])  # (seeds, screens)
            record["results"].append({
                **value,
                "strehl": _stats(sr),
                "strehl_per_seed_mean": {str(p.seed): float(s.mean())
                                         for p, s in zip(policies, sr)},
                "strehl_initial_mean": float(per_seed[0]["strehl_initial"].mean()),
                "residual_rms_nm_mean": float(np.mean([r["residual_rms_nm"] for r in per_seed])),
            })
        runs[name] = record
    return runs


# ------------------------------------------------------------------------------------------------
# 0. The episode-length agents run for longer episodes (beyond 5.2)
# ------------------------------------------------------------------------------------------------


#: Steps of the ``longer_episodes`` test episode per sweep (``None``: the longest trained + 1).
#: ``n_modes``: 12, past the longest trained 36-mode episode (10), so that the 4-step 36-mode
#: agent shows whether more corrections, not more training, is what it lacks (paper 5.3).
#: ``snr``: 8, twice the trained length, so that an agent trained on noisier images shows whether
#: more corrections make up for them; its step-4 record is also each training SNR on 1000 fresh
#: screens, a second measure of the order the paper claims (5.5) beside the 100 of the benchmark.
LONGER_EPISODE_STEPS = {"episode_length": None, "n_modes": 12, "uncontrolled_modes": 8, "snr": 8}


def longer_episodes(output, n_steps: Optional[int] = None, n_screens: int = 1000, seed: int = 0,
                    require_complete: bool = True, sweep_name: str = "episode_length") -> dict:
    """Each agent of a sweep (default ``episode_length``) run for ``n_steps`` steps, beyond the
    length it was trained for: the noise-free SR after every step.

    With ``gamma = 0`` every step is the same task (the best next command from the images in
    hand), so the episode length changes what the agent is trained on (how often it sees fresh
    screens against partly corrected ones) and how many corrections the end-of-episode score
    counts. Running every agent for the same number of steps separates the two: what the paper
    reads as a lower performance of short episodes (section 5.2) is, step for step, either a
    policy as good as the reference's with fewer steps to use, or one that fails on the states it
    never saw in training (one step per episode: nothing but uncorrected screens). For an
    agent with uncontrollable modes (``uncontrolled_modes``, paper 5.6) it says whether its
    distance to the limit is the policy or the four steps it is given; for the 36-mode agents
    (``n_modes``, paper 5.3), whether four steps or the policy is what holds them back.

    Parameters
    ----------
    output : path
        Sweep output directory holding the runs of the sweep (for ``episode_length``,
        ``reference`` included).
    n_steps : int, optional
        Steps per test episode, default the longest trained length plus one (6 for
        ``episode_length``).
    n_screens : int
        Fresh test screens at each run's own RMS (``small_aberrations``: 50 nm) and images at
        its own SNR (``snr_drawn``: its lowest, 10, as on the benchmark), the same screens and
        noise keys for every agent and seed (:func:`end_of_episode`).
    seed : int
        Seed of the test screens and noise.
    require_complete : bool
        Evaluate only complete runs (``False``: whatever checkpoint exists, the quick profile).

    Returns
    -------
    dict
        ``runs``: ``{run: {"label", "seeds", "complete", "updates", "timesteps",
        "trained_length", "trained_rms_nm", "strehl_initial_mean", "strehl_per_step"}}`` with
        ``strehl_per_step`` (and, for an agent with more aberrated than controlled modes,
        ``limit_strehl``: statistics over the same screens of the SR with the controllable
        modes removed, as :func:`uncontrolled_limit`) one record per step ``1 .. n_steps``:
        ``step``, ``strehl``
        (statistics over seeds x screens pooled), ``strehl_per_seed_mean`` ``{seed: mean}``,
        ``screen_std`` (standard deviation over screens of the SR averaged over seeds: the
        mean of ``k`` screens, such as the 100 of the benchmark, has a standard error of
        ``screen_std / sqrt(k)``), and the fields of
        :func:`~wavefront_rl.env.benchmark.wrapping_summary` (seeds x screens pooled: the
        fraction of screens whose residual after that step is wrapped, i.e. looks nearly
        corrected modulo whole waves and is not, or reaches half a wave, and their SR).
        Also ``n_steps``, ``n_screens``, ``seed``.
    """
    from ..runs.policy import load_policies

    if sweep_name not in catalogue.SWEEPS:
        raise ConfigError(f"unknown sweep {sweep_name!r}; sweeps: {', '.join(catalogue.SWEEPS)}")
    runs = catalogue.SWEEPS[sweep_name].runs
    if n_steps is None:
        n_steps = max(int(r.resolve().env.episode_length) for r in runs) + 1
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise ConfigError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    out = _header("longer_episodes",
                  f"The agents of sweep {sweep_name}, each run for n_steps steps on fresh screens "
                  "at its own RMS and SNR (trained DM scale kept): noise-free SR after every step.",
                  sweep=sweep_name, n_steps=int(n_steps), n_screens=int(n_screens), seed=int(seed),
                  units={"strehl": "Strehl ratio (noise-free)", "trained_rms_nm": "nm RMS"})
    out["runs"] = {}
    for run in runs:
        avail = run_availability(output, run, require_complete)
        if not avail["available"]:
            _mark_missing(out, avail)
            continue
        try:
            policies = load_policies(Path(output) / run.name)
        except ConfigError as e:
            _mark_missing(out, {**avail, "reason": f"checkpoint unreadable: {e}"})
            continue
        trained = policies[0].env_params
        limit = None
        if trained.n_modes > trained.n_actuators:  # the screens of end_of_episode, DM modes removed
            screens = np.array(core.sample_screen(jax.random.split(jax.random.PRNGKey(int(seed)))[0],
                                                  trained, (int(n_screens),)))
            screens[:, : trained.n_actuators] = 0.0
            limit = _stats(_residual_strehl_jit(trained, jnp.asarray(screens))[0])
        per_seed = [end_of_episode(pol, pol.env_params.replace(episode_length=n_steps),
                                   int(n_screens), int(seed)) for pol in policies]
        sr = np.stack([r["strehl_per_step"] for r in per_seed])  # (seeds, steps, screens)
        wrapped = np.stack([r["wrapped_per_step"] for r in per_seed]) > 0.5
        half_wave = np.stack([r["half_wave_per_step"] for r in per_seed]) > 0.5
        out["runs"][run.name] = {
            "label": run.label, "seeds": [p.seed for p in policies],
            "complete": avail["complete"], "updates": avail["updates"],
            "timesteps": avail["timesteps"], "trained_length": int(trained.episode_length),
            "trained_rms_nm": float(trained.rms_nm),
            "strehl_initial_mean": float(per_seed[0]["strehl_initial"].mean()),
            "strehl_per_step": [
                {"step": i + 1, "strehl": _stats(sr[:, i]),
                 "strehl_per_seed_mean": {str(p.seed): float(x.mean())
                                          for p, x in zip(policies, sr[:, i])},
                 "screen_std": float(np.std(sr[:, i].mean(axis=0), ddof=1)) if n_screens > 1 else None,
                 **wrapping_summary(wrapped[:, i], half_wave[:, i], sr[:, i])}
                for i in range(n_steps)],
        }
        if limit is not None:
            out["runs"][run.name]["limit_strehl"] = limit
    return out


# ------------------------------------------------------------------------------------------------
# 1. Peak-to-valley wrappings (table of 5.2)
# ------------------------------------------------------------------------------------------------


def _pv_batch(key, numbers, template: EnvParams, batch_shape: tuple):
    params = template.with_numbers(numbers)  # the RMS traced: one program for every RMS
    screens = core.sample_screen(key, params, batch_shape)
    phase = pupil_phase(params.instrument, screens)  # (batch, N, N) rad
    inside = np.asarray(params.instrument.aperture) > 0
    hi = jnp.max(jnp.where(inside, phase, -jnp.inf), axis=(-2, -1))
    lo = jnp.min(jnp.where(inside, phase, jnp.inf), axis=(-2, -1))
    return (hi - lo) / (2 * jnp.pi)


_PV_BATCH = jax.jit(_pv_batch, static_argnums=(2, 3))


def pv_waves(params: EnvParams, n_screens: int, seed: int = 0, batch_size: int = 20_000,
             n_pupil: int = PV_N_PUPIL) -> np.ndarray:
    """Peak-to-valley of the pupil phase of ``n_screens`` random screens, in waves.

    Screens of batch ``b`` are ``core.sample_screen(fold_in(PRNGKey(seed), b), params,
    (batch_size,))`` (the last batch may be smaller); the phase is
    :func:`~wavefront_rl.optics.instrument.pupil_phase` on an ``n_pupil``-sample pupil, its
    peak-to-valley taken over the samples inside the aperture and divided by 2 pi. The RMS is
    traced (one compiled program serves every RMS), so the per-mode bounds of the draw are
    computed in float32 (:mod:`wavefront_rl.optics.aberrations`). Returns float32
    ``(n_screens,)``.
    """
    p = params.replace(n_pupil=n_pupil)
    # the numbers are traced: a template with a fixed RMS compiles once for every RMS
    template = p.replace(rms_nm=1.0)
    numbers = p.numbers()
    root = jax.random.PRNGKey(seed)
    out = []
    for b, start in enumerate(range(0, n_screens, batch_size)):
        size = min(batch_size, n_screens - start)
        out.append(np.asarray(_PV_BATCH(jax.random.fold_in(root, b), numbers, template, (size,))))
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def _pv_cell(output, rms: float, length: int, require_complete: bool) -> tuple[dict, dict]:
    name = catalogue.pv_cell_name(rms, length)
    cell = {"episode_length": length, "run": name, "final_strehl_mean": None, "verdict": None}
    try:
        run = _sweep_run("pv_table", name)
    except KeyError:
        return cell, {"run": name, "available": False, "reason": "not a pv_table cell"}
    avail = run_availability(output, run, require_complete=False)
    # a complete run is judged on its end, also when trained on past an early verdict
    # (--no-early-stop); an incomplete one with a recorded verdict stopped once it was clear
    decision = (read_decision(Path(output) / name)
                if avail["available"] and not avail["complete"] else None)
    if decision is not None:  # stopped once its verdict was clear (early_stop.py)
        cell.update(final_strehl_mean=decision["strehl_avg"], verdict=decision["verdict"],
                    complete=avail["complete"], updates=avail["updates"],
                    timesteps=avail["timesteps"], stopped_early_at_steps=decision["timesteps"])
        return cell, avail
    if require_complete and not avail["complete"] and avail["available"]:
        avail = {**avail, "available": False,
                 "reason": "incomplete (no summary.json with \"complete\": true)"}
    summary = avail.get("summary") or {}
    across = summary.get("final_benchmark_strehl_across_seeds") if avail["available"] else None
    if across and across.get("mean") is not None:
        sr = float(across["mean"])
        cell.update(final_strehl_mean=sr, verdict=catalogue.sr_verdict(sr),
                    complete=avail["complete"], updates=avail["updates"],
                    timesteps=avail["timesteps"])
    elif avail["available"]:
        avail = {**avail, "available": False, "reason": "summary.json has no final benchmark SR"}
    return cell, avail


def pv_wrappings(rms_values_nm: Iterable[float] = catalogue.PV_TABLE_RMS_NM,
                 n_screens: int = 1_000_000, seed: int = 0, params: EnvParams = EnvParams(),
                 n_pupil: int = PV_N_PUPIL, batch_size: int = 20_000, output=None,
                 require_complete: bool = True) -> dict:
    """Peak-to-valley "wrappings" of the phase screens per RMS, and the paper's episode-length rule.

    Parameters
    ----------
    rms_values_nm : iterable of float
        RMS of the screens (nm, coefficient space, first ``n_actuators`` modes, before the
        tip/tilt cap), default :data:`~wavefront_rl.reproduction.catalogue.PV_TABLE_RMS_NM`.
    n_screens : int
        Screens per RMS (paper: 10^6).
    seed : int
        Root of the screens' keys (:func:`pv_waves`); the same keys serve every RMS, so the
        screens of two RMS values are the same draws scaled (common random numbers).
    params : EnvParams
        Aberration law (modes, exponent, cap, wavelength); ``rms_nm`` is replaced by each value.
    n_pupil : int
        Pupil samples across the diameter for the peak-to-valley (default 64, finer than the
        environment's 36; a finer pupil samples the extremes at the pupil edge more closely).
    batch_size : int
        Screens per compiled batch.
    output : path, optional
        Sweep output directory: also read the ``pv_table`` cells ``pv_rms{rms:g}_length{n}``
        (their ``summary.json`` key ``final_benchmark_strehl_across_seeds.mean``).
    require_complete : bool
        Read only complete cells (else any with a ``summary.json``: the quick profile).

    Returns
    -------
    dict
        ``per_rms``: one record per RMS with ``rms_nm``, ``histogram`` (number of screens with
        ``floor(PV / 2 pi)`` = 0, 1, 2, ..., summing to ``n_screens``), ``pv_waves``
        (``mean``, ``median``, ``p25``, ``p75``, ``p99``, ``p99.99``, ``max``, waves),
        ``wrappings_of_max_pv`` (``floor`` of the maximum PV in waves: an extreme value, set by
        the last histogram bin's few screens), ``min_episode_length_paper_rule``
        (``wrappings_of_max_pv + 1``), and with ``output``: ``cells`` (per episode length:
        ``run``, ``final_strehl_mean``, ``verdict`` ``"OK"`` (> 0.95) / ``"X"`` / ``null``
        untested; a cell stopped once its verdict was clear has that verdict, its averaged SR
        at the stop as ``final_strehl_mean`` and ``stopped_early_at_steps``), ``min_episode_length_our_rule`` (the shortest OK length once
        the row's cells decide it, :func:`~wavefront_rl.reproduction.catalogue.table_boundary`:
        a longer episode taken to do no worse; ``null`` until then or if no length is OK),
        ``boundary_status`` (``"found"``, ``"none"``, ``"not monotone"``, ``"open"``) and
        ``rules_agree`` (``null`` when ours is ``null``). Also ``n_screens``,
        ``seed``, ``batch_size``, ``n_pupil``, ``wavelength_nm``, ``ok_threshold``.
        ``status`` stays ``"ok"`` when cells are missing (the histogram needs no run); they are
        listed in ``missing_runs``.
    """
    rms_values = [float(r) for r in rms_values_nm]
    out = _header("pv_wrappings",
                  "Peak-to-valley (PV) of the pupil phase of random screens per RMS, counted per "
                  "2 pi wrapping floor(PV / 2 pi); paper's rule: minimum episode length = "
                  "wrappings of the maximum PV + 1; pv_table cells OK if final mean SR > 0.95.",
                  n_screens=int(n_screens), seed=int(seed), batch_size=int(batch_size),
                  n_pupil=int(n_pupil), wavelength_nm=params.wavelength_nm,
                  n_modes=params.n_modes, n_actuators=params.n_actuators,
                  psd_exponent=params.psd_exponent,
                  tiptilt_cap_lambda_over_d=params.tiptilt_cap_lambda_over_d,
                  ok_threshold=catalogue.TABLE_OK_SR, units={"rms_nm": "nm", "pv_waves": "waves (PV / 2 pi)"})
    out["per_rms"] = []
    # the DM plays no part here; fixing its scale lets rms_nm be 0
    base = params.replace(action_scale_nm=params.resolved_action_scale_nm)
    for rms in rms_values:
        pv = pv_waves(base.replace(rms_nm=rms), n_screens, seed, batch_size, n_pupil)
        wraps = np.floor(pv).astype(np.int64)
        max_wraps = int(wraps.max()) if pv.size else 0
        rec = {"rms_nm": rms,
               "histogram": [int(c) for c in np.bincount(wraps, minlength=max_wraps + 1)],
               "pv_waves": {**_stats(pv), "p99": float(np.percentile(pv, 99)),
                            "p99.99": float(np.percentile(pv, 99.99)), "max": float(pv.max())},
               "wrappings_of_max_pv": max_wraps,
               "min_episode_length_paper_rule": max_wraps + 1}
        if output is not None and any(math.isclose(rms, r) for r in catalogue.PV_TABLE_RMS_NM):
            rec["cells"] = []
            for n in catalogue.PV_TABLE_LENGTHS:
                cell, avail = _pv_cell(output, rms, n, require_complete)
                rec["cells"].append(cell)
                if not avail["available"]:
                    out["missing_runs"].append(avail["run"])
                    out["missing_reasons"][avail["run"]] = avail["reason"]
            ours, status = catalogue.table_boundary(
                {c["episode_length"]: c["verdict"] for c in rec["cells"] if c["verdict"]})
            rec["min_episode_length_our_rule"] = ours if status != "open" else None
            rec["boundary_status"] = status
            rec["rules_agree"] = (None if rec["min_episode_length_our_rule"] is None
                                  else ours == rec["min_episode_length_paper_rule"])
        out["per_rms"].append(rec)
    return out


# ------------------------------------------------------------------------------------------------
# 2. RMS generalisation (5.4)
# ------------------------------------------------------------------------------------------------


def rms_generalisation(output, n_screens: int = 1000, seed: int = 0,
                       rms_values_nm: Iterable[float] = catalogue.RMS_TEST_NM,
                       require_complete: bool = True) -> dict:
    """Agents trained at one RMS tested at several (paper, section 5.4).

    Parameters
    ----------
    output : path
        Sweep output directory holding the runs ``wide_action_scale`` (trained at lambda/4,
        DM scale covering lambda/3), ``rms_lambda6`` and ``rms_lambda3`` (DM scale covering
        lambda/2).
    n_screens : int
        Fresh test screens per RMS (paper: 1000), the same for every agent and seed.
    seed : int
        Seed of the test screens and noise (:func:`end_of_episode`).
    rms_values_nm : iterable of float
        Test RMS, nm (default :data:`~wavefront_rl.reproduction.catalogue.RMS_TEST_NM`,
        lambda/8 .. lambda/3 at 500 nm).
    require_complete : bool
        Evaluate only complete runs (``False``: whatever checkpoint exists, the quick profile).

    Returns
    -------
    dict
        ``runs``: ``{run: {"label", "seeds", "complete", "updates", "timesteps",
        "trained_rms_nm", "action_scale_nm" (nm per action unit, kept at test),
        "strehl_definition", "results"}}`` with ``results`` one record per test RMS:
        ``rms_nm``, ``rms_waves`` (RMS / wavelength), ``strehl`` (statistics of the noise-free
        end-of-episode SR over seeds x screens pooled), ``strehl_per_seed_mean``
        ``{seed: mean}``, ``strehl_initial_mean`` (before correction), ``residual_rms_nm_mean``.
        Also ``n_screens``, ``seed``, ``rms_test_nm``.
    """
    rms_values = [float(r) for r in rms_values_nm]
    out = _header("rms_generalisation",
                  "Agents trained at one RMS (keeping their trained DM action scale) tested on "
                  "fresh screens at several RMS values; noise-free end-of-episode SR.",
                  n_screens=int(n_screens), seed=int(seed), rms_test_nm=rms_values,
                  units={"rms_nm": "nm RMS", "action_scale_nm": "nm per action unit",
                         "strehl": "Strehl ratio (noise-free, end of episode)"})

    def at_rms(r):
        return (lambda env: env.replace(rms_nm=r))

    conditions = [({"rms_nm": r, "rms_waves": r / catalogue.LAMBDA_NM}, at_rms(r))
                  for r in rms_values]
    out["runs"] = _evaluate_runs(output, RMS_RUNS[0], RMS_RUNS[1], conditions, int(n_screens),
                                 int(seed), require_complete, out)
    return out


# ------------------------------------------------------------------------------------------------
# 3. Pixel SNR before correction (5.5)
# ------------------------------------------------------------------------------------------------


def pixel_snr_of(image_peak_units, snr: float, read_noise_e: float):
    """Pixel SNR ``n / sqrt(n + read_noise_e^2)`` of expected counts ``n = image * N_peak``,
    ``N_peak = peak_photons(snr, read_noise_e)`` (so that the unaberrated in-focus peak, 1 in
    peak units, has SNR ``snr``). ``image_peak_units``: images in in-focus peak units; float64."""
    n = np.maximum(np.asarray(image_peak_units, np.float64), 0.0) * peak_photons(snr, read_noise_e)
    return n / np.sqrt(n + read_noise_e ** 2)


@functools.partial(jax.jit, static_argnums=(0,))
def _images_jit(params: EnvParams, screens):
    return images_peak_units(params.instrument, screens)


@functools.partial(jax.jit, static_argnums=(0,))
def _example_jit(params: EnvParams, key, screen, snrs):
    """Reset observations of one screen at each SNR (same key), its noise-free images, phase
    and Strehl."""
    zero = jnp.zeros(params.n_actuators, jnp.float32)
    obs = jax.vmap(lambda s: core.observe(key, screen, zero, params, s)[0])(snrs)
    clean = images_peak_units(params.instrument, screen)
    strehl = strehl_from_images(clean, params.strehl_definition)
    return obs, clean, pupil_phase(params.instrument, screen), strehl


def _images_to_list(images_peak, params: EnvParams) -> dict:
    img = np.asarray(normalize_channels(params.instrument, images_peak), np.float64)
    return {"in_focus": img[0].tolist(), "diversity": img[1].tolist()}


def pixel_snr(snrs: Iterable[float] = (10, 30, 100, 300, 1000), n_screens: int = 1000,
              seed: int = 0, params: Optional[EnvParams] = None, example_screen: int = 0) -> dict:
    """Typical maximum pixel SNR of the observations before correction (paper, section 5.5).

    Parameters
    ----------
    snrs : iterable of float
        Global SNRs (that of the unaberrated in-focus peak pixel).
    n_screens : int
        Fresh uncorrected screens ``core.sample_screen(PRNGKey(seed), params, (n_screens,))``.
    seed : int
    params : EnvParams, optional
        Environment (default :class:`EnvParams`: the reference, lambda/4, read noise 1 e-);
        its ``snr`` is replaced by each value.
    example_screen : int
        Index of the benchmark screen whose observations are saved as ``examples``.

    Returns
    -------
    dict
        ``per_snr``: one record per SNR with ``snr``, ``peak_photons`` (expected photo-electrons
        of the unaberrated in-focus peak pixel), ``max_pixel_snr_in_focus`` and
        ``max_pixel_snr_diversity`` (statistics over screens of the per-screen maximum over
        pixels of the pixel SNR :func:`pixel_snr_of` of the noise-free uncorrected image).
        ``image_max_peak_units``: statistics of the per-screen maximum of each noise-free image
        (in-focus peak units). ``examples``: ``{f"{snr:g}": {"in_focus", "diversity"}}``, the
        observed images (``M x M`` lists, the environment's normalisation, its noise, clipped
        as observed) of benchmark screen ``example_screen`` before correction, with the noise
        of that screen's benchmark reset (key ``episode_noise_keys(benchmark noise key)[0,
        example_screen]``); ``example_noise_free`` (the same without noise),
        ``example_phase_rad`` (its pupil phase, rad, ``n_pupil x n_pupil``, ``null`` outside
        the aperture), ``example_aberration_nm`` (its coefficients, Noll 2 ..),
        ``example_strehl`` (noise-free SR before correction).
    """
    params = EnvParams() if params is None else params
    snrs = [float(s) for s in snrs]
    inst = params.instrument
    screens = core.sample_screen(jax.random.PRNGKey(seed), params, (int(n_screens),))
    images = np.asarray(_images_jit(params, screens), np.float64)
    maxima = images.max(axis=(-2, -1))  # (n_screens, 2): per-screen maximum of each image
    out = _header("pixel_snr",
                  "Maximum over pixels of the pixel SNR n / sqrt(n + read_noise^2) of the "
                  "uncorrected noise-free images, n = image (peak units) x peak photons; "
                  "statistics over screens. Example observations of one benchmark screen.",
                  n_screens=int(n_screens), seed=int(seed), rms_nm=params.rms_nm,
                  read_noise_e=params.read_noise_e, normalization=params.normalization,
                  benchmark_seed=BENCHMARK_SEED, example_screen=int(example_screen),
                  units={"snr": "pixel SNR (dimensionless)", "peak_photons": "photo-electrons",
                         "images": "the environment's normalisation (common: in-focus peak "
                                   "units)", "example_phase_rad": "rad"})
    out["image_max_peak_units"] = {"in_focus": _stats(maxima[:, 0]),
                                   "diversity": _stats(maxima[:, 1])}
    out["per_snr"] = []
    for s in snrs:
        psnr = pixel_snr_of(maxima, s, params.read_noise_e)
        out["per_snr"].append({"snr": s, "peak_photons": float(peak_photons(s, params.read_noise_e)),
                               "max_pixel_snr_in_focus": _stats(psnr[:, 0]),
                               "max_pixel_snr_diversity": _stats(psnr[:, 1])})
    # examples: one benchmark screen, observed as the agent sees it at its reset
    screen = benchmark_screens(params)[example_screen]
    key = episode_noise_keys(benchmark_keys()[1], BENCHMARK_SIZE, params.episode_length)[0, example_screen]
    template = params.replace(snr=100.0 if params.snr is None else params.snr, snr_max=None)
    obs, clean, phase, strehl = _example_jit(template, key, screen, jnp.asarray(snrs, jnp.float32))
    obs = np.asarray(obs, np.float64)
    m, m2 = params.detector_pixels, params.image_size
    out["examples"] = {f"{s:g}": {"in_focus": o[:m2].reshape(m, m).tolist(),
                                  "diversity": o[m2:2 * m2].reshape(m, m).tolist()}
                       for s, o in zip(snrs, obs)}
    out["example_noise_free"] = _images_to_list(clean, params)
    inside = np.asarray(inst.aperture) > 0
    out["example_phase_rad"] = [[float(v) if ok else None for v, ok in zip(row, mrow)]
                                for row, mrow in zip(np.asarray(phase, np.float64), inside)]
    out["example_aberration_nm"] = [float(v) for v in np.asarray(screen)]
    out["example_strehl"] = float(strehl)
    return out


# ------------------------------------------------------------------------------------------------
# 4. SNR generalisation (5.5)
# ------------------------------------------------------------------------------------------------


def _crossover(snrs, ref_mean, other_mean):
    """SNR above which ``ref`` beats ``other`` at every tested SNR, interpolated linearly in
    log SNR between the last tested SNR where it does not and the next; ``None`` if ``ref``
    leads everywhere or at the highest SNR still does not lead."""
    order = np.argsort(snrs)
    s = np.asarray(snrs, np.float64)[order]
    d = (np.asarray(ref_mean) - np.asarray(other_mean))[order]
    return log_crossover([float(x) for x in s], [float(x) for x in d])


def snr_generalisation(output, snrs: Iterable[float] = catalogue.SNR_TEST, n_episodes: int = 200,
                       seed: int = 0, require_complete: bool = True) -> dict:
    """Agents trained at SNR 100, 10 and drawn per episode tested over a range of SNRs (5.5).

    Parameters
    ----------
    output : path
        Sweep output directory holding the runs ``reference`` (SNR 100), ``snr_10`` and
        ``snr_drawn`` (SNR log-uniform in 10-1000 per episode).
    snrs : iterable of float
        Test SNRs (default :data:`~wavefront_rl.reproduction.catalogue.SNR_TEST`); each test uses
        ``env_params.replace(snr=s, snr_max=None)`` (every episode at ``s``).
    n_episodes : int
        Test episodes (one per fresh screen, the same screens for every agent, seed and SNR;
        paper: 200).
    seed : int
        Seed of the test screens and noise (:func:`end_of_episode`).
    require_complete : bool
        Evaluate only complete runs (``False``: whatever checkpoint exists, the quick profile).

    Returns
    -------
    dict
        ``runs``: ``{run: {"label", "seeds", "complete", "updates", "timesteps",
        "trained_snr", "trained_snr_max", "action_scale_nm", "strehl_definition", "results"}}``,
        ``results`` one record per test SNR: ``snr``, ``strehl`` (noise-free end-of-episode SR
        over seeds x episodes pooled), ``strehl_per_seed_mean``, ``strehl_initial_mean``,
        ``residual_rms_nm_mean``. ``crossover``: ``{"snr", "runs", "difference_mean",
        "method"}``: the SNR where the reference agent overtakes the SNR-10 agent (``null``
        if it never does, leads everywhere, or a run is missing; paper: near 20).
        Also ``n_episodes``, ``seed``, ``snr_test``.
    """
    snr_values = [float(s) for s in snrs]
    out = _header("snr_generalisation",
                  "Agents trained at SNR 100 (reference), 10 and drawn per episode (10-1000) "
                  "tested on fresh screens at several SNRs; noise-free end-of-episode SR.",
                  n_episodes=int(n_episodes), seed=int(seed), snr_test=snr_values,
                  units={"snr": "global SNR of the unaberrated in-focus peak pixel",
                         "strehl": "Strehl ratio (noise-free, end of episode)"})

    def at_snr(s):
        return (lambda env: env.replace(snr=s, snr_max=None))

    conditions = [({"snr": s}, at_snr(s)) for s in snr_values]
    out["runs"] = _evaluate_runs(output, SNR_RUNS[0], SNR_RUNS[1], conditions, int(n_episodes),
                                 int(seed), require_complete, out)
    cross = {"snr": None, "runs": ["reference", "snr_10"], "difference_mean": None,
             "method": "mean SR of reference minus snr_10 against log SNR; the SNR above which "
                       "reference leads at every tested SNR, interpolated linearly in log SNR"}
    if "reference" in out["runs"] and "snr_10" in out["runs"]:
        ref = [r["strehl"]["mean"] for r in out["runs"]["reference"]["results"]]
        low = [r["strehl"]["mean"] for r in out["runs"]["snr_10"]["results"]]
        cross["difference_mean"] = [a - b for a, b in zip(ref, low)]
        cross["snr"] = _crossover(snr_values, ref, low)
    out["crossover"] = cross
    return out


# ------------------------------------------------------------------------------------------------
# 5. Limit of the uncontrolled modes (5.6)
# ------------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=(0,))
def _residual_strehl_jit(params: EnvParams, residual):
    images = images_peak_units(params.instrument, residual)
    return (strehl_from_images(images, params.strehl_definition),
            strehl_exact(params.instrument, residual))


def uncontrolled_limit(output=None, params: Optional[EnvParams] = None,
                       n_screens: int = BENCHMARK_SIZE) -> dict:
    """Strehl of the benchmark screens with their controllable modes removed (paper, section 5.6).

    Parameters
    ----------
    output : path, optional
        Sweep output directory; when it holds the complete run ``uncontrolled_modes``, its final
        benchmark SR (``summary.json``) is reported beside the limit.
    params : EnvParams, optional
        Default: the run ``uncontrolled_modes``'s (27 aberrated modes, 21 controlled, lambda/4
        over the first 21, on-axis Strehl).
    n_screens : int
        Benchmark screens (:func:`~wavefront_rl.env.benchmark.benchmark_screens`, 100).

    Returns
    -------
    dict
        ``strehl``: statistics over the screens of the noise-free Strehl, read under
        ``params.strehl_definition`` from :func:`images_peak_units`, of each screen with its
        first ``n_actuators`` modes set to 0 (the best a perfect DM could do; paper: median
        0.72); ``strehl_exact``: the same from :func:`strehl_exact` (``|<exp(i phi)>|^2``, equal
        to the on-axis reading); ``uncontrolled_rms_nm`` and ``total_rms_nm``: statistics of the
        RMS (nm) of the remaining modes and of the whole screens (paper: about 135 nm);
        ``n_modes``, ``n_actuators``, ``rms_nm``, ``n_screens``, ``benchmark_seed``,
        ``strehl_definition``; ``run_final_benchmark_strehl`` (across-seed statistics of the
        trained run's final mean benchmark SR) or ``null``.
    """
    if params is None:
        params = _sweep_run("uncontrolled_modes", "uncontrolled_modes").resolve().env
    screens = np.asarray(benchmark_screens(params, n=int(n_screens)), np.float64)
    residual = screens.copy()
    residual[:, : params.n_actuators] = 0.0
    sr, exact = (np.asarray(x, np.float64)
                 for x in _residual_strehl_jit(params, jnp.asarray(residual, jnp.float32)))
    out = _header("uncontrolled_limit",
                  "Noise-free Strehl of the benchmark screens with the modes the DM controls "
                  "removed: the limit of an agent that cannot reach the others.",
                  n_screens=int(n_screens), benchmark_seed=BENCHMARK_SEED,
                  n_modes=params.n_modes, n_actuators=params.n_actuators, rms_nm=params.rms_nm,
                  strehl_definition=params.strehl_definition,
                  units={"strehl": "Strehl ratio", "rms_nm": "nm RMS (coefficient space)"})
    out["strehl"] = _stats(sr)
    out["strehl_exact"] = _stats(exact)
    out["uncontrolled_rms_nm"] = _stats(np.sqrt((screens[:, params.n_actuators:] ** 2).sum(-1)))
    out["total_rms_nm"] = _stats(np.sqrt((screens ** 2).sum(-1)))
    out["run_final_benchmark_strehl"] = None
    if output is not None:
        run = _sweep_run("uncontrolled_modes", "uncontrolled_modes")
        avail = run_availability(output, run, require_complete=True)
        if avail["available"] and avail["summary"]:
            out["run_final_benchmark_strehl"] = avail["summary"].get(
                "final_benchmark_strehl_across_seeds")
    return out


# ------------------------------------------------------------------------------------------------
# Running a sweep's analyses
# ------------------------------------------------------------------------------------------------


def _jsonable(x):
    """Plain JSON values: numpy scalars and arrays converted, non-finite floats as ``None``."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def write_analysis(result: dict, path) -> Path:
    """Write an analysis dictionary as JSON (``allow_nan=False``), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_jsonable(result), indent=1, allow_nan=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, path)
    return path


def compute_analysis(name: str, output, quick: bool = False, sweep_name: Optional[str] = None) -> dict:
    """The dictionary of one named analysis (full or ``quick`` sizes) for ``output``;
    ``sweep_name``: the sweep it belongs to, for the analyses that several sweeps run on their own
    runs (``longer_episodes``; default ``episode_length``)."""
    sizes = QUICK_SIZES if quick else FULL_SIZES
    complete = not quick
    if name == "longer_episodes":
        sweep_name = sweep_name or "episode_length"
        if sweep_name not in LONGER_EPISODE_STEPS:
            raise ConfigError(f"longer_episodes is not defined for sweep {sweep_name!r}; sweeps: "
                              f"{', '.join(LONGER_EPISODE_STEPS)}")
        return longer_episodes(output, LONGER_EPISODE_STEPS[sweep_name], sizes["longer_screens"],
                               require_complete=complete, sweep_name=sweep_name)
    if name == "pv_wrappings":
        return pv_wrappings(catalogue.PV_TABLE_RMS_NM, n_screens=sizes["pv_screens"],
                            output=output, require_complete=complete)
    if name == "rms_generalisation":
        return rms_generalisation(output, n_screens=sizes["rms_screens"],
                                  require_complete=complete)
    if name == "pixel_snr":
        return pixel_snr(n_screens=sizes["pixel_snr_screens"])
    if name == "snr_generalisation":
        return snr_generalisation(output, n_episodes=sizes["snr_episodes"],
                                  require_complete=complete)
    if name == "uncontrolled_limit":
        return uncontrolled_limit(output)
    raise ConfigError(f"unknown analysis {name!r}; analyses: {', '.join(ANALYSES)}")


def run_analyses(sweep, output, quick: bool = False) -> dict[str, Path]:
    """Compute and write every analysis of ``sweep.analyses`` to ``OUTPUT/sweeps/<sweep>/<analysis>.json``.

    Parameters
    ----------
    sweep : Sweep
        :class:`~wavefront_rl.runs.sweep.Sweep` (its ``name`` and ``analyses``).
    output : path
        The sweep's output directory (its runs are ``OUTPUT/<run>/``).
    quick : bool
        The quick profile's sizes (:data:`QUICK_SIZES`: 10^4 screens for the peak-to-valley,
        20 test screens or episodes) and agents evaluated from whatever checkpoint exists,
        complete or not.

    Returns
    -------
    dict
        ``{analysis: path}`` of the files written. An analysis whose runs are missing is
        written with ``"status": "missing runs"``; one that raises is written with
        ``"status": "error"`` and the message, the others still run, and the first such
        exception is raised again once all are written.
    """
    output = Path(output)
    folder = output / "sweeps" / sweep.name
    paths, first_error = {}, None
    for name in sweep.analyses:
        try:
            result = compute_analysis(name, output, quick, sweep.name)
        except Exception as e:  # noqa: BLE001 - written, then raised after the others
            first_error = first_error or e
            result = {"analysis": name, "status": "error", "error": f"{type(e).__name__}: {e}"}
        result["sweep"] = sweep.name
        result["quick"] = bool(quick)
        paths[name] = write_analysis(result, folder / f"{name}.json")
    if first_error is not None:
        raise first_error
    return paths
