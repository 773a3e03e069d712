"""The bench is not the model: who wins where (issue 26, the project's own study).

Every contender acts on a *bench* (:class:`~wavefront_rl.optics.mismatch.Mismatch`) and is
scored with the bench's true Strehl ratio (noise-free, on its own optical axis, over its band),
on the same screens and noise:

* ``pd``: maximum-likelihood phase diversity with the nominal model
  (:class:`~wavefront_rl.estimators.PhaseDiversity`);
* ``ppo``, ``naf``: agents trained on the nominal model, zero-shot;
* ``naf_finetuned``: the NAF agent fine-tuned on the bench through the Gymnasium interface a
  testbed uses (:meth:`~wavefront_rl.agents.Agent.train_gymnasium_state`), from the bench's
  images and the Strehl estimate read from its in-focus image only (``strehl_measured``: the
  optical-axis pixel over the *model's* unaberrated peak, what a bench can compute; its
  calibration errs with the bench, most under an axis offset or a pupil change);
* ``naf_scratch``: the same training from scratch on the bench, same frame budget;
* ``oracle``: the perfect correction of the controllable modes for the *model's* mirror.

Pure functions over an output folder; :mod:`scripts` and ``wavefront-rl`` call them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from ..env.benchmark import benchmark_keys, benchmark_screens
from ..env.params import EnvParams
from ..optics.mismatch import Mismatch
from ..runs.sweep import Sweep

#: Each perturbation of the issue: the Mismatch field(s) it sets, and the magnitudes studied.
PERTURBATIONS: dict[str, tuple[str, tuple]] = {
    "defocus_error": ("defocus_error", (0.05, 0.1, 0.2)),
    "sampling": ("pixels_per_lambda_over_d", (2.1, 2.2)),
    "axis_offset": ("axis_offset_px", ((0.25, 0.0), (0.5, 0.0))),
    "obscuration": ("obscuration", (0.15, 0.3)),
    "transmission": ("transmission_rms", (0.1, 0.2)),
    "bandwidth": ("bandwidth", (0.1, 0.2)),
    "dm_gain": ("dm_gain_rms", (0.1, 0.2)),
    "ncpa": ("ncpa_rms_nm", (10.0, 30.0)),
    "background": ("background", (0.002, 0.01)),
}

#: The realistic bench: every error at a moderate magnitude (a few per cent of diversity,
#: sampling and DM gain, a tenth of a pixel of axis offset, a small obscuration with spiders,
#: 5 % of bandwidth, 10 nm of NCPA, a background of 2e-4 of the peak per pixel, one electron
#: of dark current and about one hot pixel per image at 5 % of the peak).
REALISTIC = Mismatch(defocus_error=0.05, pixels_per_lambda_over_d=2.05, axis_offset_px=(0.1, -0.05),
                     obscuration=0.15, spiders=4, spider_width=0.01, transmission_rms=0.05,
                     bandwidth=0.05, n_wavelengths=3, dm_gain_rms=0.05, dm_crosstalk_rms=0.02,
                     ncpa_rms_nm=10.0, background=0.0002, dark_e=1.0, hot_pixel_fraction=0.005,
                     hot_pixel_level=0.05, seed=0)

#: The committed runs of the agents trained on the nominal model (under the results folder), the
#: zero-shot contenders, each named in the study's files by its agent: the paper's PPO reference
#: and the NAF agent trained for 1 M steps (0.9904 on the benchmark).
ZERO_SHOT_RUNS = ("reference", "agents/naf_1M")
#: The run that is fine-tuned on the benches (and whose configuration the randomised agent
#: shares): the NAF agent of :data:`ZERO_SHOT_RUNS`.
PRETRAINED_RUN = "agents/naf_1M"

#: The NAF agent trained on a bank of randomised benches (:func:`randomized_config`), a
#: zero-shot contender where the results folder has it.
RANDOMIZED_RUN = "agents/naf_randomized"

#: The supervised network trained on the model's closed-loop states (0.9987 on the benchmark,
#: docs/supervised_closed_loop.md), a zero-shot contender where the results folder has it.
SUPERVISED_NETWORK = "estimators/supervised_closed_loop/supervised_mlp"

#: Fine-tuning budgets of the issue, bench frames.
FRAME_BUDGETS = (1_000, 10_000, 35_500, 100_000)


def bench(nominal: EnvParams, perturbation: str, magnitude) -> EnvParams:
    """``nominal`` on the bench with one perturbation of :data:`PERTURBATIONS` at ``magnitude``
    (``"realistic"``: :data:`REALISTIC`)."""
    if perturbation == "realistic":
        return nominal.replace(mismatch=REALISTIC)
    field = PERTURBATIONS[perturbation][0]
    return nominal.replace(mismatch=Mismatch(**{field: magnitude}))


def _scores(infos: dict) -> dict:
    sr = np.asarray(infos["strehl"][-1], np.float64)
    res = np.asarray(infos["residual_rms_nm"][-1], np.float64)
    return {"strehl_mean": float(sr.mean()), "strehl_median": float(np.median(sr)),
            "strehl_p25": float(np.percentile(sr, 25)), "residual_nm_mean": float(res.mean()),
            "strehl_per_step": [float(x) for x in np.asarray(infos["strehl"]).mean(axis=1)]}


def evaluate(act, params_list, bench_env: EnvParams, screens, noise_key) -> dict:
    """Scores of ``act(params, obs)`` for each entry of ``params_list`` on ``bench_env``
    (benchmark screens and noise), pooled over the entries. The policy and the bench are
    compiled apart (:func:`~wavefront_rl.env.benchmark.run_episode_stepwise`), so that a
    policy is compiled once for every bench."""
    from ..env.benchmark import run_episode_stepwise

    jitted = _jitted(act)
    infos = [jax.device_get(run_episode_stepwise(lambda obs: jitted(prm, obs), bench_env,
                                                 screens, noise_key)[1]) for prm in params_list]
    pooled = {k: np.concatenate([np.asarray(i[k]) for i in infos], axis=-1)
              for k in ("strehl", "residual_rms_nm")}
    out = _scores(pooled)
    out["per_entry_strehl_mean"] = [float(np.asarray(i["strehl"][-1]).mean()) for i in infos]
    return out


_JITTED: dict = {}


def _jitted(act):
    if act not in _JITTED:
        _JITTED[act] = jax.jit(act)
    return _JITTED[act]


def contenders(results: Path, pd_starts: int, max_seeds: int = 2, myopic: bool = False):
    """``{name: (act, params_list, env_params)}`` of the zero-shot contenders: the committed
    PPO reference and NAF agents (:data:`ZERO_SHOT_RUNS`, each named by its agent) and
    phase diversity on the nominal model (``max_seeds``: the first seeds of each run only), and
    with ``myopic`` also myopic phase diversity; the agent trained on randomised benches
    (:data:`RANDOMIZED_RUN`) and the supervised network of
    :data:`SUPERVISED_NETWORK` where ``results`` has them."""
    from ..estimators import MyopicConfig, MyopicPhaseDiversity, PhaseDiversity, PhaseDiversityConfig
    from ..runs.policy import load_policies

    out = {}
    runs = [(None, run) for run in ZERO_SHOT_RUNS]
    if (results / RANDOMIZED_RUN / "policy.msgpack").is_file():  # optional: where committed
        runs.append(("naf_randomized", RANDOMIZED_RUN))
    for name, run in runs:
        policies = load_policies(results / run)
        out[name or policies[0].agent.name] = (policies[0].act_fn,
                                               [p.params for p in policies[:max_seeds]],
                                               policies[0].env_params)
    nominal = next(iter(out.values()))[2]  # the first run's model: the nominal one
    config = PhaseDiversityConfig(n_starts=pd_starts)
    out["pd"] = (_stateless(PhaseDiversity(nominal, config).policy()), [None], nominal)
    if myopic:
        act = MyopicPhaseDiversity(nominal, MyopicConfig(config)).policy()
        out["pd_myopic"] = (_stateless(act), [None], nominal)
    network = Path(results) / SUPERVISED_NETWORK
    if network.is_dir():  # the supervised network trained on the model's closed loop
        from ..estimators import SupervisedEstimator

        act = SupervisedEstimator.load(network).policy(nominal)
        out["supervised"] = (_stateless(act), [None], nominal)
    return out


def _stateless(act):
    return lambda params, obs: act(obs)


def zero_shot(results: Path, output: Path, pd_starts: int = 4, n_screens: Optional[int] = None,
              perturbations=None, progress: bool = True, myopic: bool = False,
              name: str = "zero_shot", only=None) -> dict:
    """Every zero-shot contender on every bench of :data:`PERTURBATIONS` (and the realistic
    one), written to ``output/NAME.json``. ``n_screens``: the first screens of the
    benchmark only (all 100 by default); ``myopic``: myopic phase diversity as well; ``only``:
    evaluate only these contenders, keeping the others' cases of an existing file."""
    found = contenders(Path(results), pd_starts, myopic=myopic)
    nominal = found["ppo"][2]
    screens = benchmark_screens(nominal)[:n_screens]
    noise_key = benchmark_keys()[1]
    cases = [("nominal", None)] + [(p, m) for p in (perturbations or PERTURBATIONS)
                                   for m in (PERTURBATIONS[p][1] if p != "realistic" else [None])]
    if perturbations is None:
        cases.append(("realistic", None))
    out = {"n_screens": int(screens.shape[0]), "pd_starts": pd_starts, "cases": []}
    path = Path(output) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    if only is not None:
        found = {k: v for k, v in found.items() if k in only}
        if path.is_file():
            out["cases"] = [c for c in json.loads(path.read_text())["cases"]
                            if c["contender"] not in only]
    for perturbation, magnitude in cases:
        for name, contender in found.items():
            out["cases"].append(_case(name, contender, perturbation, magnitude, screens,
                                      noise_key, progress))
            write_cases(path, out, partial=True)
    write_cases(path, out)
    return out


def _case(name: str, contender, perturbation: str, magnitude, screens, noise_key,
          progress: bool, episode_length: Optional[int] = None) -> dict:
    """One contender ``(act, params_list, trained env)`` on one bench: its scores and wall time
    (``episode_length``: steps of the closed loop, default the trained ones)."""
    from ..runs.policy import evaluation_params

    act, params_list, trained = contender
    env = trained.nominal() if perturbation == "nominal" else bench(trained, perturbation, magnitude)
    if episode_length is not None:
        env = env.replace(episode_length=episode_length)
    t = time.perf_counter()
    r = evaluate(act, params_list, evaluation_params(env, trained), screens, noise_key)
    r.update(perturbation=perturbation, magnitude=magnitude, contender=name,
             wall_s=time.perf_counter() - t)
    if progress:
        print(f"{perturbation} {magnitude}: {name} SR {r['strehl_mean']:.4f} "
              f"({r['residual_nm_mean']:.1f} nm, {r['wall_s']:.0f} s)", flush=True)
    return r


def fine_tune(results: Path, bench_env: EnvParams, frames: int, seed: int = 0,
              pretrained: bool = True, member: int = 0, overrides: Optional[dict] = None):
    """The NAF agent (:data:`PRETRAINED_RUN`, seed number ``member``) fine-tuned on
    ``bench_env`` for ``frames`` bench frames through the Gymnasium environment, or trained
    from scratch there (``pretrained=False``). Returns ``(params, cfg, seconds)``.

    The agent learns only from the bench's observations and the reward it reads from them
    (``strehl_measured``), never from the true Strehl or coefficients. ``overrides``: changes to
    the run's off-policy configuration for the fine-tuning (default: see :func:`tuning_config`).

    Pre-trained, it starts from the run's checkpoint where it is on this machine (the actor and
    its critic), else from its policy file: the actor and observation statistics, with a fresh
    critic (what ``train_gymnasium(seed=seed)`` starts with; the committed policy file keeps the
    actor only).
    """
    import gymnasium as gym

    from ..runs.checkpoint import load_policy_params
    from ..runs.rundir import load_run_config

    run = Path(results) / PRETRAINED_RUN
    cfg = load_run_config(run)
    algo = tuning_config(cfg.algo, frames, overrides)
    initial = None
    if pretrained:
        given = jax.tree.map(lambda x: np.asarray(x)[member],
                             load_policy_params(run, cfg, everything=True))
        initial, _ = cfg.agent.complete_params(given, bench_env.observation_size,
                                               bench_env.n_actuators, algo, seed=seed,
                                               what=f"{run} (seed number {member})")
    env_kwargs = {f: getattr(bench_env, f) for f in EnvParams.field_names()}
    env = gym.make("wavefront_rl/PhaseDiversity-v0", **env_kwargs)
    t = time.perf_counter()
    params = cfg.agent.train_gymnasium_state(env, algo, total_steps=frames, seed=seed,
                                             initial_params=initial).params
    return params, algo, time.perf_counter() - t


def tuning_config(algo, frames: int, overrides: Optional[dict] = None):
    """The off-policy configuration of a fine-tuning of ``frames`` bench frames: learning
    starts after 500 frames (or a tenth of the budget), exploration of 0.03 action units
    (the pre-trained policy is already near the optimum: little exploration costs little
    Strehl), 16 frames per learning iteration; ``overrides`` last."""
    changes = {"learning_starts": min(500, max(frames // 10, algo.minibatch_size)), "exploration_std": 0.03,
               "exploration_std_min": None, "exploration_std_final": None,
               "num_envs": 16, "total_timesteps": max(frames, 16 * algo.steps_per_update),
               "buffer_size": max(frames, 1000), "lr_schedule": "linear"}
    changes.update(overrides or {})
    return algo.replace(**changes)


def save_finetuned_run(run_dir: Path, params, algo, bench_env: EnvParams, seed: int,
                       record: dict) -> Path:
    """Write a fine-tuned agent as a run directory that :func:`wavefront_rl.load_policy` reads:
    ``config.toml`` (the *bench's* parameters, its errors included, so that anyone can score
    it on their own simulator of the same bench; the fine-tuning's off-policy configuration),
    ``policy.msgpack`` and its checksum, and ``finetune.json`` (``record``: where it comes
    from, its frames and its scores). No ``summary.json`` or ``metrics.csv``: it was not
    trained by the run trainer."""
    import dataclasses
    from types import SimpleNamespace

    from ..runs.checkpoint import save_policy
    from ..runs.config import RunConfig
    from ..runs.rundir import atomic_write, prepare_run_dir

    run_dir = Path(run_dir)
    cfg = RunConfig(agent="naf", env=bench_env, algo=dataclasses.replace(algo), seeds=(seed,))
    prepare_run_dir(run_dir, cfg)
    members = jax.tree.map(lambda x: np.asarray(x)[None], params)  # one member, as a run stores
    save_policy(run_dir, SimpleNamespace(params=members, update=np.array([1])), cfg)
    atomic_write(run_dir / "finetune.json", json.dumps(record, indent=1).encode())
    return run_dir


def write_cases(path: Path, out: dict, partial: bool = False) -> None:
    """A study's JSON file, atomically (never half-written); ``partial``: marked
    ``"partial": true``, the study still running or interrupted (the mark goes once it ends)."""
    from ..runs.rundir import atomic_write

    atomic_write(path, json.dumps({**out, "partial": True} if partial else out, indent=1).encode())


def finetune_study(results: Path, output: Path, benches, budgets, n_screens: Optional[int] = None,
                   seed: int = 0, scratch: bool = True, progress: bool = True,
                   name: str = "finetune", save_runs: Optional[Path] = None) -> dict:
    """The NAF agent fine-tuned on each bench ``(perturbation, magnitude)`` with each frame
    budget, and (``scratch``) trained from scratch with the same budget; written to
    ``output/NAME.json``, case by case (a case already there is not trained again).
    ``save_runs``: also write each agent fine-tuned here as a run directory
    ``save_runs/naf_finetuned-BENCH-FRAMES-seedSEED`` (:func:`save_finetuned_run`)."""
    from ..runs.rundir import load_run_config

    pretrained_run = load_run_config(Path(results) / PRETRAINED_RUN)
    nominal = pretrained_run.env
    screens = benchmark_screens(nominal)[:n_screens]
    noise_key = benchmark_keys()[1]
    path = Path(output) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    out = json.loads(path.read_text()) if path.is_file() else {"cases": []}
    out["n_screens"] = int(screens.shape[0])
    done = {(c["perturbation"], json.dumps(c["magnitude"]), c["frames"], c["start"], c["seed"])
            for c in out["cases"]}
    wrote = out.pop("partial", False)
    for name, magnitude in benches:
        env = bench(nominal, name, magnitude)
        for frames in budgets:
            for pretrained in ((True, False) if scratch else (True,)):
                start = "pretrained" if pretrained else "scratch"
                if (name, json.dumps(magnitude), frames, start, seed) in done:
                    continue
                params, algo, seconds = fine_tune(results, env, frames, seed, pretrained)
                r = evaluate(pretrained_run.agent.policy_function(algo), [params], env, screens, noise_key)
                r.update(perturbation=name, magnitude=magnitude, frames=frames, seed=seed,
                         start=start, train_s=seconds)
                if save_runs is not None and pretrained:
                    label = "_".join([name] + [str(v) for v in np.ravel([magnitude])
                                               if magnitude is not None])
                    run = Path(save_runs) / f"naf_finetuned-{label}-{frames}-seed{seed}"
                    record = {"pretrained": f"{PRETRAINED_RUN} seed 0", "bench_frames": frames,
                              "perturbation": name, "magnitude": magnitude,
                              **{k: r[k] for k in ("strehl_mean", "strehl_median", "strehl_p25",
                                                   "residual_nm_mean", "train_s")},
                              "scored_on": f"the first {out['n_screens']} benchmark screens, "
                                           "the bench's true Strehl"}
                    save_finetuned_run(run, params, algo, env, seed, record)
                    r["run"] = str(run)
                out["cases"].append(r)
                write_cases(path, out, partial=True)
                wrote = True
                if progress:
                    print(f"{name} {magnitude} {start} {frames} frames: SR {r['strehl_mean']:.4f} "
                          f"({seconds:.0f} s)", flush=True)
    if wrote:
        write_cases(path, out)
    return out


#: Benches in the domain-randomisation bank (:func:`randomized_config`).
RANDOMIZED_BENCHES = 64


def randomized_config(results: Path, n_benches: int = RANDOMIZED_BENCHES, seed: int = 0,
                      total_steps: Optional[int] = None):
    """The NAF run :data:`PRETRAINED_RUN` (its configuration, first seed) trained instead on a
    bank of ``n_benches`` benches with every error drawn in the ranges of the study
    (:func:`~wavefront_rl.optics.mismatch.randomized_benches`, realisation seed ``seed``): each
    episode on one of them, drawn at reset (domain randomisation). Trained in simulation, it is
    rewarded with the bench's *true* Strehl ratio (``reward_strehl="noise_free"``), which a
    simulator has and a bench does not: the measured one errs with the axis offset and the
    pupil (docs/model_mismatch.md), which would teach the agent a tilt."""
    import dataclasses

    from ..optics.mismatch import randomized_benches
    from ..runs.rundir import load_run_config

    cfg = load_run_config(Path(results) / PRETRAINED_RUN)
    env = cfg.env.replace(mismatch=randomized_benches(n_benches, seed), reward_strehl="noise_free")
    algo = cfg.algo if total_steps is None else cfg.algo.replace(total_timesteps=total_steps)
    return dataclasses.replace(cfg, env=env, algo=algo, seeds=(0,))


#: The benches the agent is fine-tuned on: the diversity error and the obscuration at which
#: nominal phase diversity falls below 0.99 (docs/model_mismatch.md), and the realistic bench.
FINETUNE_BENCHES = (("defocus_error", 0.1), ("obscuration", 0.3), ("realistic", None))

SWEEP = Sweep(
    "model_mismatch", "beyond the paper",
    "The bench is not the model: phase diversity with the nominal model, the PPO and NAF agents "
    "trained on it (zero-shot), and the NAF agent fine-tuned on the bench or trained there from "
    "scratch with 1,000 to 35,500 bench frames, every contender scored with the bench's true "
    "Strehl on the benchmark screens (docs/model_mismatch.md). Trains nothing of its own: the "
    "agents are the committed results/reference and results/agents/naf.",
    (), analyses=("zero_shot", "finetune"))


def _agents_folder(output: Path) -> Path:
    """The results folder holding the committed agents (:data:`ZERO_SHOT_RUNS`): ``output`` or
    ``results`` under the working directory; :class:`ConfigError` naming both full paths."""
    from ..runs.config import ConfigError

    looked = [output.resolve(), Path("results").resolve()]
    for folder in looked:
        if all((folder / run / "config.toml").is_file() for run in ZERO_SHOT_RUNS):
            return folder
    raise ConfigError(f"the model_mismatch study needs the committed agents "
                      f"{' and '.join(ZERO_SHOT_RUNS)}; looked in {looked[0]} and "
                      f"{looked[1]}: run it from the repository's root or give --output the "
                      f"results folder that holds them")


def analyse(sweep: Sweep, output, quick: bool) -> None:
    """The study's analyses into ``OUTPUT/sweeps/model_mismatch/`` (``quick``: 4 screens, one
    phase-diversity start, one bench per perturbation kind, 300 frames)."""
    output = Path(output)
    results = _agents_folder(output)
    where = output / "sweeps" / sweep.name
    if quick:
        zero_shot(results, where, pd_starts=1, n_screens=4, perturbations=("defocus_error",))
        finetune_study(results, where, FINETUNE_BENCHES[:1], (300,), n_screens=4)
        return
    zero_shot(results, where, pd_starts=4, n_screens=50)
    finetune_study(results, where, FINETUNE_BENCHES, FRAME_BUDGETS[:3], n_screens=50)


def longer_loops(results: Path, output: Path, runs, episode_length: int = 8, pd_starts: int = 4,
                 n_screens: Optional[int] = None, progress: bool = True,
                 name: str = "longer_loops") -> dict:
    """Each fine-tuned agent of ``runs`` (run directories of :func:`save_finetuned_run`: their
    bench is their configuration's) and every zero-shot contender on that bench, for
    ``episode_length`` steps of closed loop instead of the 4 the agents were trained for, on
    the same screens and noise; written to ``output/NAME.json`` (``strehl_per_step``: the SR
    after each step). It asks whether a contender is limited by the episode's length or by
    what it can correct at all."""
    from ..runs.policy import load_policy

    found = contenders(Path(results), pd_starts)
    nominal = found["ppo"][2]
    screens = benchmark_screens(nominal)[:n_screens]
    noise_key = benchmark_keys()[1]
    out = {"n_screens": int(screens.shape[0]), "episode_length": episode_length, "cases": []}
    path = Path(output) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    for run in runs:
        policy = load_policy(run)
        record = json.loads((Path(run) / "finetune.json").read_text())
        tuned = {"naf_finetuned": (policy.act_fn, [policy.params], policy.env_params)}
        for cname, contender in {**found, **tuned}.items():
            r = _case(cname, contender, record["perturbation"], record["magnitude"], screens,
                      noise_key, progress, episode_length)
            r.update(run=str(run), bench_frames=record["bench_frames"])
            out["cases"].append(r)
            path.write_text(json.dumps(out, indent=1))
    return out


def zero_shot_on(results: Path, output: Path, contender: str, benches, pd_starts: int = 4,
                 n_screens: Optional[int] = None, progress: bool = True) -> list:
    """One contender (e.g. ``"pd_myopic"``, slow) on chosen benches ``(perturbation, magnitude)``
    only, its cases appended to ``output/zero_shot.json`` (re-read before each write)."""
    found = contenders(Path(results), pd_starts, myopic=contender == "pd_myopic")
    nominal = found[contender][2]
    screens = benchmark_screens(nominal)[:n_screens]
    noise_key = benchmark_keys()[1]
    path = Path(output) / "zero_shot.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    cases = []
    for perturbation, magnitude in benches:
        r = _case(contender, found[contender], perturbation, magnitude, screens, noise_key,
                  progress)
        data = json.loads(path.read_text()) if path.is_file() else {"cases": []}
        data["cases"].append(r)
        path.write_text(json.dumps(data, indent=1))
        cases.append(r)
    return cases
