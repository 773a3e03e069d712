"""PPO training speed on the reference case: environment steps per second, split by phase.

Trains the paper's control case (default ``EnvParams``, default ``PPOConfig``) with one seed for
``--total-steps`` environment steps through :func:`wavefront_rl.agents.ppo.train` and reports
the overall throughput (compilation excluded and reported apart), then times the three phases
of an update as separately jit-compiled programs on the same state:

* rollout: ``num_steps`` policy + environment steps of ``num_envs`` environments (with the
  auto-reset), :func:`ppo.rollout`;
* learn: GAE and ``n_epochs`` x ``num_minibatches`` Adam steps, :func:`ppo.learn`;
* evaluation: the deterministic policy on the 100 benchmark screens, :func:`common.evaluate_members`.

Each phase is run ``--repeats`` times after its compilation; the phase split is the median time
of each. The sum of the three is compared with the median time of a whole :func:`ppo.update`
(the update and the evaluation programs, whose compiled code differs slightly from these
three), and the whole training is extrapolated to 10 M
steps from the measured per-update time.

Usage::

    python benchmarks/train_speed.py --total-steps 200000
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp

from wavefront_rl.agents import common, ppo
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams


def timed(fn, *args, repeats: int):
    """Median wall time of ``fn(*args)`` (blocked until ready) over ``repeats`` runs."""
    out = jax.block_until_ready(fn(*args))  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--total-steps", type=int, default=10_000_000,
                    help="environment steps to train (default 10 000 000, the paper's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each phase")
    ap.add_argument("--num-envs", type=int, default=None,
                    help="override PPOConfig.num_envs (num_steps is set to keep 8000)")
    args = ap.parse_args(argv)

    env_params = EnvParams()
    cfg = ppo.PPOConfig(total_timesteps=args.total_steps)
    if args.num_envs is not None:
        cfg = cfg.replace(num_envs=args.num_envs, num_steps=cfg.batch_size // args.num_envs)
    batch = cfg.batch_size
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs "
          f"({platform.processor() or platform.machine()}); "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"reference case: {env_params.n_modes} modes, SNR {env_params.snr}, episode "
          f"{env_params.episode_length}; buffer {cfg.num_envs} envs x {cfg.num_steps} steps, "
          f"minibatch {cfg.minibatch_size}, {cfg.n_epochs} epochs; {cfg.num_updates} updates")

    t0 = time.perf_counter()
    state = jax.block_until_ready(ppo.init([args.seed], env_params, cfg,
                                             evaluate=benchmark_evaluator(ppo.policy_mean, env_params)))
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(ppo.update(state))  # compiles (result discarded)
    t_compile = time.perf_counter() - t0

    # --- the whole training (the jit cache holds the program compiled above) -----------------
    t_first = []

    def callback(s, m):
        if not t_first:
            t_first.append(time.perf_counter())

    t0 = time.perf_counter()
    final, history = ppo.train(state, callback=callback)
    t_train = time.perf_counter() - t0
    n_upd = len(history)
    steps = n_upd * batch
    sr = history[-1]["bench_strehl_mean"][0]
    print(f"\ninit {t_init:.1f} s, compile + first update {t_compile:.1f} s")
    print(f"trained {steps} steps ({n_upd} updates) in {t_train:.1f} s: "
          f"{steps / t_train:,.0f} env steps/s overall; benchmark SR {sr:.3f}")

    # --- phase split, separately compiled programs on the final state -----------------------
    ep, c = env_params, cfg
    t_sync = final.env_state.time[0, 0]

    @jax.jit
    def rollout_all(s, t):
        return jax.vmap(lambda st: ppo.rollout(st.params, st.env_state, st.obs, st.key, t, ep, c)
                        )(s)

    @jax.jit
    def learn_all(s, traj, last_obs):
        def one(st, tr, o):
            return ppo.learn(st.params, st.opt_state, tr, ppo.value(st.params, o), st.key,
                             jnp.float32(c.learning_rate), c)[:2]
        return jax.vmap(one)(s, traj, last_obs)

    t_roll, (traj, _, last_obs, _, _) = timed(rollout_all, final, t_sync, repeats=args.repeats)
    t_learn, _ = timed(learn_all, final, traj, last_obs, repeats=args.repeats)
    t_eval, _ = timed(common.evaluate_members, final, repeats=args.repeats)
    t_update, _ = timed(ppo.update, final, repeats=args.repeats)
    total = t_roll + t_learn + t_eval
    n_eval = 100 * env_params.episode_length
    print(f"\nper update (median of {args.repeats}):")
    print(f"  rollout    {t_roll * 1e3:8.1f} ms  {t_roll / total:5.1%}  "
          f"{batch / t_roll:,.0f} env steps/s (policy + env + auto-reset)")
    print(f"  learn      {t_learn * 1e3:8.1f} ms  {t_learn / total:5.1%}  "
          f"{batch / t_learn:,.0f} env steps/s ({c.n_epochs * c.num_minibatches} minibatch steps, "
          f"{t_learn / (c.n_epochs * c.num_minibatches) * 1e3:.2f} ms each)")
    print(f"  evaluation {t_eval * 1e3:8.1f} ms  {t_eval / total:5.1%}  "
          f"({n_eval} env steps: {n_eval / t_eval:,.0f} steps/s)")
    print(f"  sum        {total * 1e3:8.1f} ms; whole update {t_update * 1e3:.1f} ms "
          f"-> {batch / t_update:,.0f} env steps/s")
    per_update = t_train / n_upd
    full = 10_000_000 // batch * per_update
    print(f"\nextrapolated 10 M steps ({10_000_000 // batch} updates): {full / 60:.1f} min at "
          f"{per_update * 1e3:.0f} ms/update (+ {t_compile:.0f} s compile)")


if __name__ == "__main__":
    main()
