"""Environment steps per second with the ideal Zernike mirror and with the actuator mirror.

Usage: python benchmarks/dm_env_speed.py [--batch 1024] [--seconds 3] [--rounds 5]

One jit-compiled, vmapped ``core.step`` of ``--batch`` environments (noise at SNR 100, a fixed
random action), for each configuration side by side:

* the paper's: 21 Zernike modes, 16 x 16 detector (and the same on 32 x 32, for the detector's
  share of the cost);
* ``dm="gaussian"``, 8 x 8 actuators (60 active) on a 32 x 32 detector, 21-mode screens;
* ``dm="gaussian"``, 12 x 12 actuators (124 active) on a 32 x 32 detector, 21-mode screens.

The configurations are timed in turn (one window each, then again) for ``--rounds`` rounds, so
that other load on the machine slows them alike; the medians are printed, with each one's
ratio to the paper's configuration, and the compile time of each step.
"""

import argparse
import statistics
import time

import jax

from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams

CONFIGS = {
    "zernike 21 modes, 16 px": EnvParams(),
    "zernike 21 modes, 32 px": EnvParams(detector_pixels=32),
    "gaussian 8x8, 32 px": EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=32),
    "gaussian 12x12, 32 px": EnvParams(dm="gaussian", dm_actuators_across=12, detector_pixels=32),
}


def stepper(params: EnvParams, batch: int):
    """A timed call: one batched step (the state is carried so that nothing is constant)."""
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, params)[:3]))
    _, state = core.reset_batch(jax.random.PRNGKey(0), batch, params)
    action = jax.random.uniform(jax.random.PRNGKey(1), (batch, params.n_actuators),
                                minval=-0.05, maxval=0.05)
    keys = jax.random.split(jax.random.PRNGKey(2), batch)
    t0 = time.perf_counter()
    jax.block_until_ready(step(keys, state, action))
    compile_s = time.perf_counter() - t0
    box = {"state": state}

    def call():
        obs, new, reward = step(keys, box["state"], action)
        box["state"] = new
        jax.block_until_ready(reward)

    return call, compile_s


def time_window(fn, seconds):
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    calls, compiles = {}, {}
    for name, p in CONFIGS.items():
        calls[name], compiles[name] = stepper(p, args.batch)
    times = {name: [] for name in CONFIGS}
    for _ in range(args.rounds):
        for name, fn in calls.items():
            times[name].append(time_window(fn, args.seconds))
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, batch {args.batch}, "
          f"{args.rounds} rounds of {args.seconds:g} s")
    base = None
    print(f"{'configuration':26s} {'commands':>8s} {'obs':>6s} {'steps/s':>10s} {'vs paper':>8s} "
          f"{'compile s':>9s}")
    for name, p in CONFIGS.items():
        rate = args.batch / statistics.median(times[name])
        base = base or rate
        print(f"{name:26s} {p.n_actuators:8d} {p.observation_size:6d} {rate:10.0f} "
              f"{rate / base:8.2f} {compiles[name]:9.1f}")


if __name__ == "__main__":
    main()
