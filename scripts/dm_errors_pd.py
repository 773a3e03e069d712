"""Nominal phase diversity on an actuator mirror with real errors (issue 28): how much it loses.

The bench's mirror has errors (``EnvParams.dm_errors``, :class:`~wavefront_rl.optics.dm.MirrorErrors`)
that the controller does not know: maximum-likelihood phase diversity
(:class:`~wavefront_rl.estimators.PhaseDiversity`, the default 32 starts) models the nominal
mirror (``params.nominal()``), reads the previous command through it and corrects with the
nominal mirror's best command (:func:`~wavefront_rl.env.core.perfect_action`), in the usual
4-step closed loop on an 8 x 8 mirror (60 active actuators, commanded directly), a 16-pixel
detector, the paper's 21-mode screens (125 nm) at SNR 100, on the first ``--screens``
benchmark screens (seed 2024, the benchmark's noise), through
:func:`~wavefront_rl.env.benchmark.run_episode`.

Columns (noise-free Strehl ratios on the *bench*, i.e. the erroneous mirror, means over screens):

* **PD SR**: the end-of-episode true Strehl of the closed loop;
* **oracle SR**: the nominal mirror's best command for the true aberration
  (:func:`~wavefront_rl.env.core.model_limit_strehl`): a controller that knew the aberration
  exactly but not the errors;
* **limit SR**: the actual mirror's fitting limit (:func:`~wavefront_rl.env.core.fitting_limit_strehl`,
  the least squares on the erroneous influence functions, dead and stuck actuators included):
  the best any controller can do on this mirror;
* **PD / limit**: the mean over screens of each one's PD SR over its limit SR (the worst screen's
  in brackets).

Usage::

    python scripts/dm_errors_pd.py [--screens 10] [--starts 32]

Prints a markdown table (about 5 minutes on a loaded 2-core CPU, each case its own compiled
program).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import numpy as np

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_keys, benchmark_screens, run_episode
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import PhaseDiversity, PhaseDiversityConfig
from wavefront_rl.optics.dm import MirrorErrors

#: The nominal bench: 8 x 8 actuators, a 16-pixel detector (the control radius), SNR 100.
BASE = EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=16, snr=100.0)
#: Actuators (indices among the 60 active ones, grid order) made dead or stuck, inside the
#: pupil: 19 and 40 at (x, y) = (0.1875, -0.1875) and (-0.1875, 0.1875) D (grid row 2, column 5
#: and row 5, column 2), 27 at (0.1875, -0.0625) D (row 3, column 5), next to the centre.
DEAD = (19, 40)
STUCK = ((27, 200.0),)
#: ``(label, MirrorErrors or None)``: the cases, in the order of the table.
CASES = (
    ("nominal", None),
    ("gain errors 5 % RMS", MirrorErrors(gain_rms=0.05)),
    ("gain errors 20 % RMS", MirrorErrors(gain_rms=0.20)),
    (f"2 dead actuators {DEAD}", MirrorErrors(dead=DEAD)),
    (f"1 stuck actuator ({STUCK[0][0]}) at 200 nm", MirrorErrors(stuck=STUCK)),
    ("shift 0.25 pitch (x)", MirrorErrors(shift_pitch=(0.25, 0.0))),
    ("rotation 2 degrees", MirrorErrors(rotation_deg=2.0)),
    ("magnification 0.05", MirrorErrors(magnification=0.05)),
)


def run_case(errors, n_screens: int, config: PhaseDiversityConfig) -> dict:
    """One row: the closed loop of nominal phase diversity on the bench with ``errors``."""
    p = BASE.replace(dm_errors=errors)
    screens = benchmark_screens(p)[:n_screens]
    act = PhaseDiversity(p.nominal(), config).policy(p)  # the model is the nominal mirror
    t = time.perf_counter()
    _, infos = jax.block_until_ready(
        jax.jit(lambda s: run_episode(act, p, s, benchmark_keys()[1]))(screens))
    seconds = time.perf_counter() - t
    sr = np.asarray(infos["strehl"][-1], np.float64)
    limit = np.asarray(jax.jit(lambda s: core.fitting_limit_strehl(s, p))(screens), np.float64)
    oracle = np.asarray(jax.jit(lambda s: core.model_limit_strehl(s, p))(screens), np.float64)
    ratio = sr / limit
    return {"sr": sr.mean(), "oracle": oracle.mean(), "limit": limit.mean(),
            "ratio": ratio.mean(), "ratio_min": ratio.min(), "seconds": seconds}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--screens", type=int, default=10, help="benchmark screens per case (default 10)")
    ap.add_argument("--starts", type=int, default=32, help="phase diversity's starting points (default 32)")
    args = ap.parse_args(argv)
    for name in ("screens", "starts"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be an integer >= 1, got {getattr(args, name)}")
    config = PhaseDiversityConfig(n_starts=args.starts)
    t0 = time.perf_counter()
    print(f"# {platform.node()}, {os.cpu_count()} cores, {jax.devices()[0].platform}, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; 8 x 8 actuators, 16 px, 21 modes, "
          f"125 nm, SNR 100, 4 steps, {args.starts} starts, {args.screens} screens")
    print("| bench mirror | PD SR | oracle SR | limit SR | PD / limit (worst) | s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, errors in CASES:
        r = run_case(errors, args.screens, config)
        print(f"| {label} | {r['sr']:.4f} | {r['oracle']:.4f} | {r['limit']:.4f} | "
              f"{r['ratio']:.4f} ({r['ratio_min']:.4f}) | {r['seconds']:.0f} |", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s in all; load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
