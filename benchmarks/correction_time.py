"""Wall time of one correction (images in, DM command out) for every method, side by side.

Usage: python benchmarks/correction_time.py [RUN_DIR] [--supervised DIR]

Times, in one process on the same machine: the agent's policy (``RUN_DIR``, default
``results/reference``, first seed), maximum-likelihood phase diversity (default settings, 32
starts), linearised phase diversity and the supervised MLP and CNN (trained networks from
``--supervised`` (default ``results/estimators/baselines``) if there, else freshly initialised
ones: the cost is the same). For each: one screen (the latency a testbed sees) and a batch of
100 screens (per screen), jitted, after compilation, median of 5 calls. The simulator is not
included.
"""

import argparse
import statistics
import time
from pathlib import Path

import jax

from wavefront_rl.agents import ppo
from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_screens
from wavefront_rl.estimators import (LinearPhaseDiversity, PhaseDiversity, SupervisedConfig,
                                     SupervisedEstimator)
from wavefront_rl.estimators.supervised import _init_params
from wavefront_rl.runs.policy import load_policies


def seconds(act, obs, repeats=5):
    f = jax.jit(act)
    jax.block_until_ready(f(obs))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(obs))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", default="results/reference")
    ap.add_argument("--supervised", default="results/estimators/baselines")
    args = ap.parse_args()
    policy = load_policies(args.run_dir)[0]
    p = policy.env_params
    screens = benchmark_screens(p)
    obs, _, _ = jax.vmap(lambda k, c: core.reset_to(k, c, p))(
        jax.random.split(jax.random.PRNGKey(0), screens.shape[0]), screens)
    methods = {"agent (PPO actor)": lambda o: ppo.deterministic_action(policy.params, o),
               "phase diversity (ML, 32 starts)": PhaseDiversity(p).policy(),
               "linear phase diversity": LinearPhaseDiversity(p).policy()}
    for arch in ("mlp", "cnn"):
        d = Path(args.supervised) / f"supervised_{arch}"
        if (d / "estimator.json").exists():
            est, note = SupervisedEstimator.load(d), "trained"
        else:
            cfg = SupervisedConfig(architecture=arch)
            est = SupervisedEstimator(cfg, p, _init_params(cfg, p, jax.random.PRNGKey(0)), [], 0)
            note = "untrained, same cost"
        methods[f"supervised {arch} ({note})"] = est.policy(p)
    print(f"{jax.devices()[0].platform}, {jax.device_count()} device(s); {p.n_actuators} modes, "
          f"{p.detector_pixels}x{p.detector_pixels} images")
    print(f"| method | ms per correction, 1 screen | ms per screen, batch of {screens.shape[0]} |")
    print("| --- | --- | --- |")
    for name, act in methods.items():
        one = seconds(act, obs[:1])
        batch = seconds(act, obs) / screens.shape[0]
        print(f"| {name} | {1e3 * one:.3f} | {1e3 * batch:.4f} |", flush=True)


if __name__ == "__main__":
    main()
