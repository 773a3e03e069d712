"""What a numeric sweep in one program costs or saves: a 6-value SNR sweep, side by side.

Trains the reference configuration (one seed per SNR, SNR 10, 30, 100, 300, 1000, 3000) for
``--updates`` PPO updates in two ways, in the same process, one after the other:

* **one program**: the six members ``vmap``-ed in one compiled update
  (``ppo.init([0] * 6, [EnvParams(snr=s) for s in SNRS])``);
* **six runs**: each SNR alone (``ppo.init([0], EnvParams(snr=s))``), one after the other. The
  SNR is traced, so the six runs share one compiled program (compiled once, by the first).

For each it prints the compilation time (the first update, which compiles, minus a steady
update), the steady-state time per update and the environment steps per second of the whole
sweep, and the ratio. The learning curves of both are the same to float rounding
(``tests/test_sweeps.py`` checks it on a small case).

Usage::

    python benchmarks/sweep_speed.py --updates 5
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax

from wavefront_rl.agents import ppo
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams

SNRS = (10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)


def time_updates(state, updates: int):
    """``(first_update_s, median_steady_update_s, state)`` of ``updates`` + 1 updates."""
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(ppo.update(state))
    first = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(ppo.update(state))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), state


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=5, help="timed steady updates of each (default 5)")
    ap.add_argument("--num-envs", type=int, default=800, help="environments per member (default 800)")
    args = ap.parse_args(argv)
    cfg = ppo.PPOConfig(num_envs=args.num_envs, num_steps=8000 // args.num_envs)
    envs = [EnvParams(snr=s) for s in SNRS]
    evaluate = benchmark_evaluator(ppo.policy_mean, envs[0])
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs "
          f"({platform.processor() or platform.machine()})")
    print(f"{len(SNRS)} SNRs {SNRS}, reference configuration, {cfg.batch_size} steps per update "
          f"per member, {args.updates} steady updates timed")

    state = ppo.init([0] * len(SNRS), envs, cfg, evaluate=evaluate)
    first, steady, _ = time_updates(state, args.updates)
    one = {"compile_s": first - steady, "update_s": steady,
           "steps_per_s": len(SNRS) * cfg.batch_size / steady}

    firsts, steadies = [], []
    for env in envs:
        f, s, _ = time_updates(ppo.init([0], env, cfg, evaluate=evaluate), args.updates)
        firsts.append(f)
        steadies.append(s)
    six_update = sum(steadies)
    six = {"compile_s": firsts[0] - steadies[0], "update_s": six_update,
           "steps_per_s": len(SNRS) * cfg.batch_size / six_update,
           "recompiles_after_first": sum(f - s > 2.0 for f, s in zip(firsts[1:], steadies[1:]))}

    print(f"{'':14s} {'compile s':>10s} {'s / update of all 6':>20s} {'env steps/s':>12s}")
    for name, r in (("one program", one), ("six runs", six)):
        print(f"{name:14s} {r['compile_s']:10.1f} {r['update_s']:20.3f} {r['steps_per_s']:12.0f}")
    print(f"six runs recompiled {six['recompiles_after_first']} time(s) after the first (SNR traced: 0 expected)")
    print(f"one program / six runs: {one['steps_per_s'] / six['steps_per_s']:.2f}x the steps/s; "
          f"10 M steps x 6 SNRs: {6e7 / one['steps_per_s'] / 60:.0f} min against "
          f"{6e7 / six['steps_per_s'] / 60:.0f} min")


if __name__ == "__main__":
    main()
