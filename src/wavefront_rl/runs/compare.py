"""Agents and baselines side by side on the same screens and the same noise (``wavefront-rl compare``).

Every method runs the same closed loop through :func:`wavefront_rl.env.benchmark.run_episode`:
the same screens (the 100 benchmark screens, or ``n_screens`` fresh ones), the same noise
realisation, the same episode length, the same DM (the first agent's trained action scale, or
the environment's). Methods:

* a trained run directory: its agents (every seed, pooled: the statistics are over seeds x screens);
* ``pd``: maximum-likelihood phase diversity (:class:`~wavefront_rl.estimators.PhaseDiversity`);
* ``linear``: linearised phase diversity (:class:`~wavefront_rl.estimators.LinearPhaseDiversity`);
* ``supervised`` / ``supervised_cnn``: a regression network trained here on labelled images of
  the states of its own closed loop (:mod:`wavefront_rl.estimators.supervised`, the default
  :class:`~wavefront_rl.estimators.supervised.SupervisedConfig`; cached in
  ``OUTPUT/supervised_<arch>/`` and reused when its configuration is the same);
* ``oracle``: perfect correction of the controllable modes.

With the actuator mirror (``env_changes={"dm": "gaussian", ...}`` or a run trained on it) the
estimators are ``pd`` (phase diversity of the aberration with the mirror's shape in the model,
then the mirror's best command for it) and ``oracle`` (the fitting limit's command); the others
model the mirror as Zernike modes and are refused (one line). The Cramer-Rao bound is then
left out, and ``comparison.json`` adds ``fitting_limit_strehl_mean``, the mean fitting-limit
Strehl of the screens (:func:`~wavefront_rl.env.core.fitting_limit_strehl`), which
``comparison.md`` states. With the bench mirror's errors (``dm_errors``) both estimators keep
the nominal mirror (pd's model, the oracle's command: :func:`~wavefront_rl.env.core.perfect_action`),
and the fitting limit is the actual mirror's.

Output (``OUTPUT/``): ``comparison.md`` and ``comparison.csv`` (one row per method),
``comparison.json`` (the same with per-step curves and the Cramer-Rao bound), ``per_step.png``
(mean SR after each step), and with ``snr_sweep``: ``snr_sweep.csv`` and ``snr_sweep.png`` (end
SR and residual against SNR for every method, the Cramer-Rao bound drawn in).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from ..env import core
from ..env.benchmark import benchmark_keys, benchmark_screens, run_episode, summary_stats
from ..env.params import EnvParams
from ..estimators import (LinearPhaseDiversity, MyopicConfig, MyopicPhaseDiversity, PhaseDiversity,
                          PhaseDiversityConfig, oracle_policy_for)
from ..estimators.crb import cramer_rao_bound
from .config import ConfigError
from .policy import evaluation_params, load_policies
from .rundir import check_output_dir, make_output_dir, read_summary

ESTIMATORS = ("pd", "pd_myopic", "linear", "supervised", "supervised_cnn", "oracle")
#: The estimators implemented for the actuator mirror (``dm="gaussian"``).
MIRROR_ESTIMATORS = ("pd", "oracle")
#: Columns of ``comparison.csv`` (SR: noise-free end-of-episode Strehl under the run's definition).
COLUMNS = ("method", "snr", "n_screens", "sr_mean", "sr_median", "sr_p25", "sr_p75", "frac_sr_above_0.9",
           "frac_sr_above_0.99", "frac_sr_above_0.999", "residual_nm_mean", "residual_nm_median", "ms_per_correction_single",
           "ms_per_correction_batched", "env_samples_to_learn")


class Method:
    """One row of the comparison: a name, its policy for the screens, and what it learned from.

    ``make_policy(env_params, screens) -> (policy_fn, params_list)``: ``policy_fn(params, obs)``
    is traceable and ``params_list`` holds one entry per seed (``[None]`` for an estimator), so
    that one compiled episode serves every seed.
    """

    def __init__(self, name: str, make_policy, n_samples: int | None):
        self.name = name
        self.make_policy = make_policy
        self.n_samples = n_samples


def _stateless(act):
    """``make_policy``'s pair for a policy without parameters, ``act(obs)``."""
    return lambda params, obs: act(obs), [None]


def _agent_method(run_dir: Path) -> tuple[Method, EnvParams]:

    policies = load_policies(run_dir)
    trained = policies[0].env_params
    n_samples = (read_summary(run_dir) or {}).get("timesteps")

    def make_policy(p, screens):
        return policies[0].act_fn, [pol.params for pol in policies]

    label = f"agent {Path(run_dir).name} ({len(policies)} seed{'s' if len(policies) > 1 else ''})"
    return Method(label, make_policy, n_samples), trained


def _estimator_method(name: str, p: EnvParams, output: Path, supervised_samples: dict,
                      pd_config: PhaseDiversityConfig, progress: bool) -> Method:
    # the model-based estimators assume the nominal model, whatever bench they act on
    if name == "pd":
        return Method("phase diversity (ML, %d starts)" % pd_config.n_starts,
                      lambda q, s: _stateless(PhaseDiversity(q.nominal(), pd_config).policy(q)), 0)
    if name == "pd_myopic":
        return Method("myopic phase diversity (%d starts)" % pd_config.n_starts,
                      lambda q, s: _stateless(MyopicPhaseDiversity(
                          q.nominal(), MyopicConfig(pd_config)).policy(q)), 0)
    if name == "linear":
        return Method("linear phase diversity", lambda q, s: _stateless(LinearPhaseDiversity(q).policy()), 0)
    if name == "oracle":
        label = ("oracle (perfect controllable modes)" if not p.mirror.has_fitting_limit
                 else "oracle (fitting limit)" if p.mirror.is_nominal
                 else "oracle (the nominal mirror's fitting-limit command)")  # dm_errors: the model's
        return Method(label, lambda q, s: _stateless(oracle_policy_for(s, q)), 0)
    if name in ("supervised", "supervised_cnn"):
        from ..estimators.supervised import SupervisedConfig, SupervisedEstimator, train_supervised

        arch = "mlp" if name == "supervised" else "cnn"
        n_samples = supervised_samples[arch]
        config = SupervisedConfig(architecture=arch, n_samples=n_samples)
        cache = output / f"supervised_{arch}"
        est = None
        if cache.is_dir():  # a network cached by an earlier comparison: reused if it fits
            try:
                est = SupervisedEstimator.load(cache)
                # the same training (distribution, network, ...) on at least as many samples;
                # a network of the old first-step training is trained again
                same = dataclasses.replace(est.config, n_samples=n_samples) == config
                if est.env_params != p or est.n_samples < n_samples or not same:
                    est = None
            except ValueError:
                est = None
        if est is None:
            print(f"training the supervised {arch} on {n_samples:,} samples "
                  f"({config.training_states} states) ...", flush=True)
            est = train_supervised(p, config, progress=progress)
            try:
                est.save(cache)
            except OSError as e:
                raise ConfigError(f"cannot cache the supervised network in {cache}: "
                                  f"{e.strerror or e}") from None
        else:
            print(f"supervised {arch}: reusing {cache} ({est.n_samples:,} samples)", flush=True)
        return Method(f"supervised {arch}", lambda q, s, e=est: _stateless(e.policy(q)), est.n_samples)
    raise ConfigError(f"--estimators must be a comma-separated subset of {ESTIMATORS}, got {name!r}")


def _time_act(act, obs, repeats: int = 3) -> float:
    """Seconds per call of a jitted ``act`` on ``obs`` (after compiling it)."""
    f = jax.jit(act)
    jax.block_until_ready(f(obs))
    t = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(f(obs))
    return (time.perf_counter() - t) / repeats


def evaluate_method(method: Method, p: EnvParams, screens, noise_key, timing: bool = True) -> dict:
    """Run ``method`` for one episode on every screen; per-screen arrays and timings."""
    policy_fn, params_list = method.make_policy(p, screens)
    episode = jax.jit(lambda prm, s, k: run_episode(lambda obs: policy_fn(prm, obs), p, s, k))
    sr, res, per_step = [], [], []
    for prm in params_list:
        info0, infos = jax.block_until_ready(episode(prm, screens, noise_key))
        sr.append(np.asarray(infos["strehl"][-1]))
        res.append(np.asarray(infos["residual_rms_nm"][-1]))
        per_step.append(np.concatenate([np.asarray(info0["strehl"])[None], np.asarray(infos["strehl"])]))
    t_single = t_batch = float("nan")
    if timing and "oracle" not in method.name:
        # the estimator or policy alone (images in, command out), without the simulator
        obs, _, _ = jax.vmap(lambda k, c: core.reset_to(k, c, p))(
            jax.random.split(jax.random.PRNGKey(0), screens.shape[0]), screens)
        act = lambda obs: policy_fn(params_list[0], obs)
        t_single = _time_act(act, obs[:1])
        t_batch = _time_act(act, obs) / screens.shape[0]
    return {"sr": np.concatenate(sr), "residual_nm": np.concatenate(res),
            "per_step": np.concatenate(per_step, axis=1).mean(axis=1),
            "s_per_correction_single": t_single, "s_per_correction_batched": t_batch}


def _row(method: Method, p: EnvParams, r: dict) -> dict:
    sr = summary_stats(r["sr"])
    res = summary_stats(r["residual_nm"])
    return {"method": method.name, "snr": "none" if p.snr is None else p.snr, "n_screens": len(r["sr"]),
            "sr_mean": float(sr["mean"]), "sr_median": float(sr["median"]), "sr_p25": float(sr["p25"]),
            "sr_p75": float(sr["p75"]), "frac_sr_above_0.9": float(np.mean(r["sr"] > 0.9)),
            "frac_sr_above_0.99": float(np.mean(r["sr"] > 0.99)),
            "frac_sr_above_0.999": float(np.mean(r["sr"] >= 0.999)),
            "residual_nm_mean": float(res["mean"]), "residual_nm_median": float(res["median"]),
            "ms_per_correction_single": 1e3 * r["s_per_correction_single"],
            "ms_per_correction_batched": 1e3 * r["s_per_correction_batched"],
            "env_samples_to_learn": method.n_samples}


def _screens(p: EnvParams, n_screens: int | None, seed: int):
    if n_screens is None:
        return benchmark_screens(p), benchmark_keys()[1], "the 100 benchmark screens"
    k_screen, noise_key = jax.random.split(jax.random.PRNGKey(seed))
    return core.sample_screen(k_screen, p, (n_screens,)), noise_key, f"{n_screens} fresh screens (seed {seed})"


def compare(run_dirs=(), estimators=("pd", "linear", "oracle"), n_screens: int | None = None, seed: int = 0,
            env_changes: dict | None = None, output: Path = Path("comparison"), snr_sweep=(),
            supervised_samples: int = 10_000_000, supervised_cnn_samples: int | None = None, pd_config: PhaseDiversityConfig = PhaseDiversityConfig(),
            progress: bool = True) -> dict:
    """Evaluate agents and estimators on the same screens and write the comparison (see the module docstring).

    ``env_changes`` (e.g. ``{"snr": None, "rms_nm": 80.0}``) modify the environment of the first
    run (or the default environment); agents keep their trained action scale and Strehl
    definition, and estimators use the same. ``snr_sweep``: SNR values (None: noise-free) at which
    every method is evaluated again, for ``snr_sweep.png``. ``supervised_samples`` (and
    ``supervised_cnn_samples``, default the same) are the environment samples the supervised
    networks train on; a cached network trained on at least as many is reused.
    """
    if not run_dirs and not estimators:
        raise ConfigError("give at least one RUN_DIR or one estimator")
    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown:
        raise ConfigError(f"--estimators must be a comma-separated subset of {ESTIMATORS}, "
                          f"got {unknown[0]!r}")
    # Every input is checked, and the output made, before any work: a bad input leaves no
    # folder behind, and an output that cannot be written is said before hours of training.
    output = Path(output)
    check_output_dir(output)
    methods, trained, envs = [], None, []
    for d in run_dirs:
        m, env = _agent_method(Path(d))
        trained = trained or env
        methods.append(m)
        envs.append(env)
    base = trained or EnvParams()
    try:
        p = base.replace(**(env_changes or {}))
        if trained is not None:
            p = evaluation_params(p, trained)
        else:
            p = p.replace(action_scale_nm=p.resolved_action_scale_nm)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    for d, env in zip(run_dirs, envs):  # every agent acts on the same images and mirror
        if (env.observation_size, env.n_actuators) != (p.observation_size, p.n_actuators):
            raise ConfigError(f"run {d} takes observations of {env.observation_size} numbers and "
                              f"gives {env.n_actuators} commands; the comparison's environment "
                              f"(that of {run_dirs[0]}) has {p.observation_size} and "
                              f"{p.n_actuators}: compare runs of the same detector and mirror")
    refused = [e for e in estimators if e not in MIRROR_ESTIMATORS]
    if not p.mirror.zernike_residual and refused:
        raise ConfigError(f"--estimators must be among {','.join(MIRROR_ESTIMATORS)} with dm={p.dm!r} "
                          f"(the others model a Zernike mirror), got {refused[0]!r}")
    samples = {"mlp": supervised_samples, "cnn": supervised_cnn_samples or supervised_samples}
    make_output_dir(output)
    methods += [_estimator_method(e, p, output, samples, pd_config, progress) for e in estimators]
    screens, noise_key, screens_text = _screens(p, n_screens, seed)

    rows, curves = [], {}
    for m in methods:
        t = time.perf_counter()
        r = evaluate_method(m, p, screens, noise_key)
        rows.append(_row(m, p, r))
        curves[m.name] = [float(x) for x in r["per_step"]]
        if progress:
            print(f"{m.name}: SR mean {rows[-1]['sr_mean']:.4f}, residual {rows[-1]['residual_nm_mean']:.2f} nm "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)
    bound = cramer_rao_bound(p, 0.0) if p.snr is not None and p.mirror.zernike_residual else None
    result = {"screens": screens_text, "env": {k: getattr(p, k) for k in p.field_names()}, "rows": rows,
              "per_step_mean_sr": curves, "cramer_rao_at_zero_residual": bound}
    if p.mirror.has_fitting_limit:
        result["fitting_limit_strehl_mean"] = float(jax.jit(
            lambda s: core.fitting_limit_strehl(s, p))(screens).mean())

    sweep_rows = []
    for snr in snr_sweep:
        q = p.replace(snr=snr)
        for m in methods:
            r = evaluate_method(m, q, screens, noise_key, timing=False)
            sweep_rows.append(_row(m, q, r))
            if progress:
                print(f"SNR {snr}: {m.name}: SR mean {sweep_rows[-1]['sr_mean']:.4f}", flush=True)
        if snr is not None and q.mirror.zernike_residual:
            b = cramer_rao_bound(q, 0.0)
            sweep_rows.append({"method": "Cramer-Rao bound (next estimate, at zero residual)", "snr": snr,
                               "sr_mean": b["strehl"], "residual_nm_mean": b["residual_nm"]})
    result["snr_sweep"] = sweep_rows
    write_outputs(result, output)
    return result


def _fmt(v, digits=4):
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if np.isnan(v) else f"{v:.{digits}f}"
    return f"{v:,}" if isinstance(v, int) else str(v)


def write_outputs(result: dict, output: Path) -> None:
    """``comparison.{md,csv,json}``, ``per_step.png`` and, with a sweep, ``snr_sweep.{csv,png}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    with open(output / "comparison.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    env = result["env"]
    lines = [f"Screens: {result['screens']}; SNR {env['snr']}, {env['n_modes']} modes ({env['n_actuators']} "
             f"controlled) at {env['rms_nm']} nm RMS, episode length {env['episode_length']}, "
             f"DM {env['action_scale_nm']:.2f} nm per unit, Strehl {env['strehl_definition']} (noise-free, "
             "end of episode).", ""]
    head = ["method", "SR mean", "median", "25-75 %", "> 0.9", "> 0.99", ">= 0.999", "residual nm", "ms/corr (1)",
            "ms/corr (batch)", "samples to learn"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([
            r["method"], _fmt(r["sr_mean"]), _fmt(r["sr_median"]), f"{_fmt(r['sr_p25'])}-{_fmt(r['sr_p75'])}",
            _fmt(r["frac_sr_above_0.9"], 2), _fmt(r["frac_sr_above_0.99"], 2),
            _fmt(r["frac_sr_above_0.999"], 2), _fmt(r["residual_nm_mean"], 2),
            _fmt(r["ms_per_correction_single"], 2), _fmt(r["ms_per_correction_batched"], 3),
            _fmt(r["env_samples_to_learn"])]) + " |")
    if result.get("fitting_limit_strehl_mean") is not None:
        lines += ["", f"Fitting limit of the actuator mirror (its best command for each screen, "
                      f"noise-free): mean SR {result['fitting_limit_strehl_mean']:.4f}."]
    b = result.get("cramer_rao_at_zero_residual")
    if b:
        lines += ["", f"Cramer-Rao bound at the corrected state (SNR {b['snr']}): residual "
                      f"{b['residual_nm']:.2f} nm RMS on the controllable modes, Strehl {b['strehl']:.4f}."]
    (output / "comparison.md").write_text("\n".join(lines) + "\n")
    (output / "comparison.json").write_text(json.dumps(result, indent=2, allow_nan=True, default=str))

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curve in result["per_step_mean_sr"].items():
        ax.plot(range(len(curve)), curve, marker="o", label=name)
    ax.set_xlabel("step of the episode (0: before any correction)")
    ax.set_ylabel("mean Strehl ratio (noise-free, on axis)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(output / "per_step.png", dpi=120)
    plt.close(fig)

    sweep = result.get("snr_sweep") or []
    if sweep:
        with open(output / "snr_sweep.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(sweep)
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        names = list(dict.fromkeys(r["method"] for r in sweep))
        for name in names:
            pts = [(float(r["snr"]), r) for r in sweep if r["method"] == name and r["snr"] != "none"]
            if not pts:
                continue
            x = [s for s, _ in pts]
            style = dict(color="k", linestyle="--") if name.startswith("Cramer") else dict(marker="o")
            axes[0].plot(x, [r["sr_mean"] for _, r in pts], label=name, **style)
            if min(r["residual_nm_mean"] for _, r in pts) > 1e-3:  # the oracle's 0 nm is off a log axis
                axes[1].plot(x, [r["residual_nm_mean"] for _, r in pts], label=name, **style)
            if "sr_p25" in pts[0][1]:
                axes[0].fill_between(x, [r["sr_p25"] for _, r in pts], [r["sr_p75"] for _, r in pts], alpha=0.15)
        for a in axes:
            a.set_xscale("log")
            a.set_xlabel("global SNR (unaberrated in-focus peak)")
            a.grid(alpha=0.3, which="both")
        axes[0].set_ylabel("end-of-episode Strehl (mean, 25-75 %)")
        axes[1].set_ylabel("residual wavefront RMS (nm)")
        axes[1].set_yscale("log")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(output / "snr_sweep.png", dpi=120)
        plt.close(fig)
