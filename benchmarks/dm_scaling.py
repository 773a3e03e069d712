"""The cost of the mirrors of the ``dm_scaling`` sweep side by side, in one run.

For each mirror of :data:`wavefront_rl.studies.dm_scaling.MIRRORS` (the ideal 21-mode mirror,
8 x 8, 12 x 12, 24 x 24 and 32 x 32 actuators with their detectors and pupils):

* **env steps/s**: one jit-compiled, vmapped step of ``--batch`` environments at SNR 100
  (random small commands, the state carried), timed over ``--seconds``;
* **NAF / PPO training steps/s**: whole training updates (``benchmarks/agents_speed.py``'s
  ``measure``: one update to compile, then the median of ``--updates``), one seed, in small
  updates so that the learner weighs in: NAF 100 environments x 10 steps then 8 gradient steps
  on minibatches of 256 (its default networks); PPO 100 environments x 10 steps then 10 epochs
  of 2 minibatches of 500. Each update also scores the policy on the 100 benchmark screens
  (4 steps each), as training does. ``grad/s``: the update's gradient steps per second of it;
* **memory**: the agents' own estimate (``memory_estimate``) of their largest arrays with their
  *default* configurations (NAF: a replay buffer of 100,000 transitions; PPO: 800 x 10 steps).

Usage::

    python benchmarks/dm_scaling.py [--batch 256] [--seconds 3] [--updates 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from agents_speed import measure  # noqa: E402
from dm_env_speed import stepper, time_window  # noqa: E402

from wavefront_rl.runs.config import read_config_file, resolve  # noqa: E402
from wavefront_rl.studies.dm_scaling import MIRRORS  # noqa: E402

NAF_SMALL = ("offpolicy.num_envs=100", "offpolicy.steps_per_update=10",
             "offpolicy.gradient_steps=8", "offpolicy.learning_starts=256",
             "offpolicy.buffer_size=10000")
PPO_SMALL = ("ppo.num_envs=100", "ppo.num_steps=10", "ppo.minibatch_size=500")


def memory_gb(cfg) -> float:
    """The agent's estimate of its largest arrays, GB, for one seed."""
    items = cfg.agent.memory_estimate(cfg.env, cfg.algo, 1)
    return sum(n for n, _, _ in items) / 1e9


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=256, help="environments of the env timing")
    ap.add_argument("--seconds", type=float, default=3.0, help="env timing window, s")
    ap.add_argument("--updates", type=int, default=2, help="timed training updates per agent")
    ap.add_argument("--only", nargs="*", default=None, help="mirror names (default: all)")
    args = ap.parse_args(argv)
    print(f"# {platform.node()}, {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    header = ("mirror", "commands", "obs", "env steps/s", "NAF steps/s", "NAF grad/s",
              "PPO steps/s", "PPO grad/s", "NAF mem GB", "PPO mem GB")
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    for name, (label, overrides) in MIRRORS.items():
        if args.only and name not in args.only:
            continue
        raw = read_config_file("reference")
        naf = resolve(raw, list(overrides), seeds=[0], agent="naf")
        ppo = resolve(raw, list(overrides), seeds=[0])
        env = naf.env
        call, _ = stepper(env, args.batch)
        env_rate = args.batch / time_window(call, args.seconds)
        naf_small = resolve(raw, list(overrides) + list(NAF_SMALL), seeds=[0], agent="naf")
        ppo_small = resolve(raw, list(overrides) + list(PPO_SMALL), seeds=[0])
        m_naf = measure(naf_small, args.updates)
        m_ppo = measure(ppo_small, args.updates)
        naf_grad = naf_small.algo.gradient_steps / m_naf["update_s"]
        ppo_grad = (ppo_small.algo.n_epochs * ppo_small.algo.batch_size
                    / ppo_small.algo.minibatch_size) / m_ppo["update_s"]
        row = (label, env.n_actuators, env.observation_size, f"{env_rate:,.0f}",
               f"{m_naf['steps_per_s']:,.0f}", f"{naf_grad:.1f}", f"{m_ppo['steps_per_s']:,.0f}",
               f"{ppo_grad:.1f}", f"{memory_gb(naf):.2f}", f"{memory_gb(ppo):.2f}")
        print("| " + " | ".join(map(str, row)) + " |", flush=True)
    print(f"# load average at the end {' '.join(f'{x:.1f}' for x in os.getloadavg())}, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")


if __name__ == "__main__":
    main()
