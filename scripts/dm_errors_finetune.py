"""The actuator mirror's errors against three controllers: nominal phase diversity, the NAF agent
trained on the nominal mirror (zero-shot), and the same agent fine-tuned on the erroneous bench.

Usage: python scripts/dm_errors_finetune.py [--run results/dm_scaling/actuators_8]
       [--frames 10000] [--screens 20] [--starts 32] [--seed 1] [--save DIR]

The bench is the run's environment (8 x 8 actuators commanded on their 21 Zernike-fit modes, a
16-pixel detector, the paper's screens, SNR 100) with the mirror errors of each case
(``EnvParams.dm_errors``, unknown to every controller). On the first ``--screens`` benchmark
screens, the usual 4-step episode, noise-free true Strehl ratios on the bench (means):

* **PD**: maximum-likelihood phase diversity with the nominal mirror as its model (32 starts);
* **NAF zero-shot**: the run's policy as it is;
* **NAF fine-tuned**: the run's actor and critic (from its checkpoint when it is on this
  machine, else the policy file's actor and a fresh critic) trained on the bench for ``--frames``
  frames through the Gymnasium environment, from the bench's own images and its measured
  reward only (``studies.model_mismatch.tuning_config``: exploration 0.03, 16 environments,
  linear learning-rate decay);
* **limit**: the actual mirror's fitting limit in the controller's basis
  (:func:`~wavefront_rl.env.core.fitting_limit_strehl`), and each contender's SR / limit.

``--save DIR`` writes each fine-tuned agent as a run directory ``DIR/<case>`` (config.toml with
the bench's errors, policy.msgpack). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

import wavefront_rl  # noqa: F401  (registers the environment)
from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_keys, benchmark_screens, run_episode
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import PhaseDiversity, PhaseDiversityConfig
from wavefront_rl.optics.dm import MirrorErrors
from wavefront_rl.runs.checkpoint import load_policy_params
from wavefront_rl.runs.rundir import load_run_config
from wavefront_rl.studies.model_mismatch import save_finetuned_run, tuning_config

#: ``(name, label, MirrorErrors or None)``; the actuators as in scripts/dm_errors_pd.py.
CASES = (
    ("nominal", "nominal", None),
    ("gain20", "gain errors 20 % RMS", MirrorErrors(gain_rms=0.20)),
    ("dead2", "2 dead actuators (19, 40)", MirrorErrors(dead=(19, 40))),
    ("stuck200", "1 stuck actuator (27) at 200 nm", MirrorErrors(stuck=((27, 200.0),))),
    ("shift025", "shift 0.25 pitch (x)", MirrorErrors(shift_pitch=(0.25, 0.0))),
)


def episode_strehl(act, p: EnvParams, screens) -> np.ndarray:
    """End-of-episode true Strehl per screen of the JAX policy ``act`` on ``p``."""
    _, infos = jax.jit(lambda s: run_episode(act, p, s, benchmark_keys()[1]))(screens)
    return np.asarray(infos["strehl"][-1], np.float64)


def agent_act(agent, params, algo):
    policy = agent.policy_function(algo)
    return lambda obs: policy(params, obs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="results/dm_scaling/actuators_8")
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--screens", type=int, default=20)
    ap.add_argument("--starts", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cases", nargs="*", default=None, help="case names (default: all)")
    ap.add_argument("--save", default=None, help="write the fine-tuned agents here")
    args = ap.parse_args(argv)
    run = Path(args.run)
    cfg = load_run_config(run)
    # the checkpoint's parameters where it is on this machine (its critic too: fine-tuning from
    # a fresh critic first moves the actor by that critic's errors, measured: 0.969 -> 0.949
    # of the limit on the nominal mirror after 10 k frames), else the policy file's actor
    everything = load_policy_params(run, cfg, everything=True)
    pretrained = jax.tree.map(lambda x: np.asarray(x)[0], everything)
    update = json.loads((run / "checkpoint.json").read_text())["update"] if (
        run / "checkpoint.json").is_file() else "policy file"
    source = "checkpoint (actor and critic)" if "critic" in pretrained else "policy file (actor)"
    algo = tuning_config(cfg.algo, args.frames)
    print(f"# {platform.node()}, {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; {run} (update {update}, {source}), "
          f"{args.screens} screens, {args.frames} fine-tuning frames (seed {args.seed}), "
          f"PD {args.starts} starts")
    print("| bench mirror | limit SR | PD | NAF zero-shot | NAF fine-tuned | PD / limit | "
          "zero-shot / limit | fine-tuned / limit | fine-tuning s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, label, errors in CASES:
        if args.cases and name not in args.cases:
            continue
        p = cfg.env.replace(dm_errors=errors)
        screens = benchmark_screens(p)[: args.screens]
        limit = np.asarray(jax.jit(lambda s: core.fitting_limit_strehl(s, p))(screens), np.float64)
        pd = episode_strehl(PhaseDiversity(p.nominal(), PhaseDiversityConfig(n_starts=args.starts))
                            .policy(p), p, screens)
        zero = episode_strehl(agent_act(cfg.agent, pretrained, cfg.algo), p, screens)
        env = gym.make("wavefront_rl/PhaseDiversity-v0",
                       **{f: getattr(p, f) for f in EnvParams.field_names()})
        t = time.perf_counter()
        # the policy file holds the actor and its observation statistics: a fresh critic
        initial, _ = cfg.agent.complete_params(pretrained, p.observation_size, p.n_actuators,
                                               algo, seed=args.seed)
        tuned = cfg.agent.train_gymnasium_state(env, algo, total_steps=args.frames,
                                                seed=args.seed, initial_params=initial).params
        seconds = time.perf_counter() - t
        fine = episode_strehl(agent_act(cfg.agent, cfg.agent.acting_params(tuned), algo), p, screens)
        if args.save:
            save_finetuned_run(Path(args.save) / name, tuned, algo, p, args.seed,
                               {"from": str(run), "frames": args.frames, "bench": label,
                                "strehl_mean": float(fine.mean()), "limit_mean": float(limit.mean())})
        frac = lambda x: float(np.mean(x / limit))
        print(f"| {label} | {limit.mean():.4f} | {pd.mean():.4f} | {zero.mean():.4f} | "
              f"{fine.mean():.4f} | {frac(pd):.4f} | {frac(zero):.4f} | {frac(fine):.4f} | "
              f"{seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
