"""Fine-tuning speed through the Gymnasium path a testbed uses (issue 26, goal 3).

Fine-tunes the committed NAF agent (results/agents/naf_1M, seed 0) on a bench
(``defocus_error=0.1``) with :func:`wavefront_rl.studies.model_mismatch.fine_tune`, twice: a
short warm-up run (compilation included) and a timed run of ``--frames`` frames, and prints the
wall time per 10,000 frames and the frame rate the learner sustains, against a 100 Hz and a
1 kHz bench. The time includes the simulated bench's own step (a real bench's camera and
mirror add theirs, in another process). Run it on an idle machine:

    python benchmarks/finetune_speed.py --frames 5000
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax

from wavefront_rl.runs.rundir import load_run_config
from wavefront_rl.studies import model_mismatch as mm


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--results", type=Path, default=Path("results"))
    args = ap.parse_args()
    env = mm.bench(load_run_config(args.results / mm.PRETRAINED_RUN).env, "defocus_error", 0.1)
    t = time.perf_counter()
    mm.fine_tune(args.results, env, 2000)
    warm = time.perf_counter() - t
    _, algo, seconds = mm.fine_tune(args.results, env, args.frames)
    per_frame = seconds / args.frames
    rate = 1.0 / per_frame
    steps_per_frame = algo.gradient_steps / algo.num_envs
    print(f"machine: {platform.platform()}, {os.cpu_count()} cores, jax {jax.__version__}, "
          f"{jax.devices()[0]}")
    print(f"warm-up (2000 frames, compilation included): {warm:.1f} s")
    print(f"fine-tuning: {args.frames} frames in {seconds:.1f} s: {10_000 * per_frame:.1f} s per "
          f"10,000 frames, {rate:.0f} frames/s, {steps_per_frame:.2f} gradient steps per frame "
          f"(gradient_steps {algo.gradient_steps} per {algo.num_envs} frames, minibatch "
          f"{algo.minibatch_size})")
    for hz in (100, 1000):
        verdict = "keeps pace" if rate >= hz else f"falls behind ({rate / hz:.2f} of the frames)"
        print(f"against a {hz} Hz bench: the learner {verdict}; gradient steps per frame that fit: "
              f"{steps_per_frame * rate / hz:.2f}")


if __name__ == "__main__":
    main()
