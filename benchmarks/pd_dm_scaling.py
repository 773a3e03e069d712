"""Maximum-likelihood phase diversity on the actuator mirror: SR against the fitting limit, and time.

How close to the fitting limit it ends, and how its time per correction grows with the mirror
and the detector.

For the ideal 21-mode Zernike mirror (16 px) and 8 x 8 (16 and 32 px), 12 x 12 (24 and 32 px) and
24 x 24 (48 px, ``n_pupil`` 60) Gaussian actuators, the paper's screens (21 Zernike modes at
125 nm) at SNR 100:

* **SR**: mean noise-free end-of-episode Strehl of :class:`~wavefront_rl.estimators.PhaseDiversity`'s
  closed loop (``policy()``) over the first ``--screens`` benchmark screens (seed 2024, the
  benchmark's noise), the usual 4 steps, through :func:`~wavefront_rl.env.benchmark.run_episode`;
* **limit**: the mean fitting-limit Strehl of the same screens
  (:func:`~wavefront_rl.env.core.fitting_limit_strehl`; 1 on the Zernike mirror, which corrects
  every mode of the screens), and **SR / limit**, the mean over screens of each one's ratio;
* **ms per correction**: one screen's observation in, command out (the fit and the correction),
  jit-compiled, after compilation, the median of ``--repeats`` calls on the reset observation
  (a fit runs a fixed number of iterations, so every step costs about the same).

Usage::

    python benchmarks/pd_dm_scaling.py [--screens 10] [--big-screens 5] [--starts 32] [--repeats 5]

``--big-screens``: the screens of the 24 x 24 mirror (each correction costs about 5x the 8 x 8
one), to keep the default run within about 5 minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from correction_time import seconds  # noqa: E402  (median seconds of a jitted call)

from wavefront_rl.env import core  # noqa: E402
from wavefront_rl.env.benchmark import benchmark_keys, benchmark_screens, run_episode  # noqa: E402
from wavefront_rl.env.params import EnvParams  # noqa: E402
from wavefront_rl.estimators import PhaseDiversity, PhaseDiversityConfig  # noqa: E402
from wavefront_rl.optics.instrument import strehl_exact  # noqa: E402

#: ``(label, EnvParams fields, big)``: the cases, in the order of the table.
CASES = (
    ("Zernike, 21 modes, 16 px", dict(), False),
    ("8 x 8 actuators, 16 px", dict(dm="gaussian", dm_actuators_across=8, detector_pixels=16), False),
    ("8 x 8 actuators, 32 px", dict(dm="gaussian", dm_actuators_across=8, detector_pixels=32), False),
    ("12 x 12 actuators, 24 px", dict(dm="gaussian", dm_actuators_across=12, detector_pixels=24), False),
    ("12 x 12 actuators, 32 px", dict(dm="gaussian", dm_actuators_across=12, detector_pixels=32), False),
    ("24 x 24 actuators, 48 px", dict(dm="gaussian", dm_actuators_across=24, detector_pixels=48,
                                      n_pupil=60), True),
)


def limit_strehl(screens, p: EnvParams):
    """Per-screen fitting-limit Strehl ``(n,)`` (the Zernike mirror: that of its uncontrolled modes)."""
    if p.dm == "gaussian":
        return np.asarray(jax.jit(lambda s: core.fitting_limit_strehl(s, p))(screens))
    return np.asarray(strehl_exact(p.instrument, screens.at[:, : p.n_actuators].set(0.0)))


def run_case(fields: dict, n_screens: int, config: PhaseDiversityConfig, repeats: int) -> dict:
    """One row of the table (see the module docstring)."""
    p = EnvParams(snr=100.0, **fields)
    screens = benchmark_screens(p)[:n_screens]
    act = PhaseDiversity(p, config).policy()
    t = time.perf_counter()
    _, infos = jax.block_until_ready(jax.jit(lambda s: run_episode(act, p, s, benchmark_keys()[1]))(screens))
    episode_s = time.perf_counter() - t
    sr = np.asarray(infos["strehl"][-1])
    limit = limit_strehl(screens, p)
    obs, _, _ = jax.vmap(lambda k, c: core.reset_to(k, c, p))(
        jax.random.split(jax.random.PRNGKey(0), 1), screens[:1])
    return {"commands": p.n_actuators, "n_pupil": p.n_pupil, "screens": n_screens,
            "sr": float(sr.mean()), "limit": float(limit.mean()),
            "fraction": float(np.mean(sr / limit)), "fraction_min": float(np.min(sr / limit)),
            "ms": 1e3 * seconds(act, obs, repeats), "episode_s": episode_s}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--screens", type=int, default=10, help="benchmark screens per case (default 10)")
    ap.add_argument("--big-screens", type=int, default=5,
                    help="benchmark screens of the 24 x 24 mirror (default 5)")
    ap.add_argument("--starts", type=int, default=32, help="phase diversity's starting points (default 32)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per case (default 5)")
    args = ap.parse_args(argv)
    for name in ("screens", "big_screens", "starts", "repeats"):
        v = getattr(args, name)
        if v < 1:
            ap.error(f"--{name.replace('_', '-')} must be an integer >= 1, got {v}")
    config = PhaseDiversityConfig(n_starts=args.starts)
    t0 = time.perf_counter()
    print(f"# {platform.node()}, {os.cpu_count()} cores, {jax.devices()[0].platform}, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; SNR 100, 125 nm, 4 steps, "
          f"{args.starts} starts")
    print("| mirror | commands | n_pupil | screens | SR | fitting-limit SR | SR / limit (worst) | "
          "ms per correction |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, fields, big in CASES:
        r = run_case(fields, args.big_screens if big else args.screens, config, args.repeats)
        print(f"| {label} | {r['commands']} | {r['n_pupil']} | {r['screens']} | {r['sr']:.4f} | "
              f"{r['limit']:.4f} | {r['fraction']:.4f} ({r['fraction_min']:.4f}) | {r['ms']:.0f} |",
              flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s in all; load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
