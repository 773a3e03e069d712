"""Compile time of a PPO update: the evaluation fused into the update program, or apart.

Why it matters: on a 2-core machine XLA's compilation, not the training, is most of the time
of a short run (a smoke test, a ``--quick`` sweep profile, the test suite), and a sweep or a
hyperparameter comparison compiles one update per configuration. :func:`wavefront_rl.agents.ppo.update`
dispatches two programs, the update (rollout, GAE, epochs) and the benchmark evaluation
(:func:`wavefront_rl.agents.common.update_then_evaluate`); this script measures, in one run and
side by side, what that costs or saves against the single fused program it replaced:

* ``fused``: one program, the evaluation inside the update (what ``update`` compiled before);
* ``split``: the update program plus the evaluation program;
* for a second config that differs from the first only in a PPO setting that fixes the program
  (``n_epochs``), what each layout compiles again: ``fused`` compiles everything again,
  ``split`` only the update (the evaluation is the same program).

Each program is traced, lowered and compiled with JAX's caches cleared and the persistent cache
off (``jax.jit(...).lower(...).compile()``), ``--repeats`` times in turn (fused, then split,
then again), and the median is printed. The problem is
the paper's reference environment (21 modes) with small PPO buffers, as in ``--quick``.

Usage::

    python benchmarks/compile_time.py --repeats 3
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time

import jax

from wavefront_rl.agents import common, ppo
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams

QUICK = dict(num_envs=8, num_steps=4, minibatch_size=16, n_epochs=1, total_timesteps=64)


def compile_seconds(fn, *args) -> float:
    """Seconds to trace, lower and compile ``fn`` for ``args``, JAX's in-memory caches cleared
    first (they would otherwise hand back the previous compilation of the same function)."""
    jax.clear_caches()
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def fused_update(state):
    """The evaluation inside the update program (the layout before the split)."""
    def one(member, t):
        new, metrics = ppo._update_one(member, t)
        metrics.update(member.evaluate(new.params, ppo.member_env(member), member.horizon))
        return new, metrics
    return common.update_members(one, state)


def split_parts(state):
    """The two programs of :func:`ppo.update`: the update without evaluation, and the
    evaluation of the parameters (the function that
    :func:`wavefront_rl.agents.common.evaluate_members` compiles, compiled afresh)."""
    update_only = lambda s: common.update_members(ppo._update_one, s)
    evaluation = functools.partial(common._evaluate_members.__wrapped__, state.evaluate,
                                   state.env_params, state.horizon)
    return (update_only, (state.replace(evaluate=None),)), \
        (evaluation, (state.params, state.numbers["env"]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="compilations of each program")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    env = EnvParams()
    evaluate = benchmark_evaluator(ppo.policy_mean, env)
    states = [ppo.init([0], env, ppo.PPOConfig(**{**QUICK, "n_epochs": e}), evaluate=evaluate)
              for e in (1, 2)]
    print(f"JAX {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}; reference env (21 modes), "
          f"PPO buffers {QUICK}; median of {args.repeats} compilations")

    parts = [split_parts(s) for s in states]
    programs = [(fused_update, (s,)) for s in states] + [p[0] for p in parts] + [parts[0][1]]
    times = [[] for _ in programs]
    for _ in range(args.repeats):  # interleaved, so that a drift of the machine hits all alike
        for t, (fn, a) in zip(times, programs):
            t.append(compile_seconds(fn, *a))
    fused, upd, evaluation = ([statistics.median(t) for t in times[:2]],
                              [statistics.median(t) for t in times[2:4]], statistics.median(times[4]))
    print(f"{'':34s} {'fused':>8s} {'split':>8s}  (update + evaluation)")
    print(f"{'first config (n_epochs=1)':34s} {fused[0]:7.1f}s {upd[0] + evaluation:7.1f}s  "
          f"({upd[0]:.1f} + {evaluation:.1f})")
    print(f"{'second config (n_epochs=2), again':34s} {fused[1]:7.1f}s {upd[1]:7.1f}s  "
          f"(the evaluation is the same program)")
    total_f, total_s = sum(fused), sum(upd) + evaluation
    print(f"{'both configs':34s} {total_f:7.1f}s {total_s:7.1f}s  "
          f"split / fused = {total_s / total_f:.2f}")


if __name__ == "__main__":
    main()
