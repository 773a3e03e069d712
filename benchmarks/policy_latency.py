"""Latency of one correction on the CPU: a trained-size policy applied to one observation.

Usage: python benchmarks/policy_latency.py [--run RUN_DIR] [--repeats 2000]

Times ``Policy.__call__`` (validation, observation assembly, a numpy forward pass of the actor),
which is what a testbed would call per frame, and the jit-compiled JAX actor on one observation. Without
``--run`` a freshly initialised reference-size network is used (same cost as a trained one).
"""

import argparse
import time

import jax
import numpy as np

from wavefront_rl.agents import ppo
from wavefront_rl.env.params import EnvParams
from wavefront_rl.runs.policy import Policy, load_policy


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="run directory of a trained agent")
    ap.add_argument("--repeats", type=int, default=2000)
    args = ap.parse_args()
    if args.run:
        policy = load_policy(args.run)
    else:
        p = EnvParams()
        params = ppo.init_params(jax.random.PRNGKey(0), p.observation_size, p.n_actuators, ppo.PPOConfig())
        policy = Policy(params, p)
    p = policy.env_params
    m = p.detector_pixels
    rng = np.random.default_rng(0)
    a, b, prev = rng.random((m, m)), rng.random((m, m)) * 0.05, np.zeros(p.n_actuators)
    policy(a, b, prev)  # compile
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        policy(a, b, prev)
        times.append(time.perf_counter() - t)
    obs = jax.numpy.asarray(policy.observation(a, b, prev))
    f = policy._act
    f(policy.params, obs).block_until_ready()
    bare = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        f(policy.params, obs).block_until_ready()
        bare.append(time.perf_counter() - t)
    us = lambda x: 1e6 * np.asarray(x)
    print(f"observation size {p.observation_size}, {p.n_actuators} actuators, device {jax.devices()[0]}")
    print(f"Policy(images, previous) : median {np.median(us(times)):7.1f} us, p99 {np.percentile(us(times), 99):7.1f} us")
    print(f"jit-compiled JAX actor   : median {np.median(us(bare)):7.1f} us, p99 {np.percentile(us(bare), 99):7.1f} us")


if __name__ == "__main__":
    main()
