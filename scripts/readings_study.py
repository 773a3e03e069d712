"""How the readings the paper leaves open move the learning curve (issue: reproduce section 5.1).

Usage: python scripts/readings_study.py [--steps 2000000] [--seeds 0,1] [--variants all]
       [--output results/studies/readings/readings.csv]

Each variant changes one open reading from the documented defaults and trains PPO (paper
hyperparameters, the learning-rate schedule of a 10 M-step run, so that the short runs follow
the start of the paper's curve) for ``--steps`` steps per seed, all seeds in one program. Prints
the mean benchmark Strehl across seeds at a few step counts and appends rows to a CSV. The last
variants are algorithm ablations (SB3's ``target_kl``, a lower learning rate), not readings.
"""

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from wavefront_rl.agents import ppo
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams

VARIANTS = {
    "default": ({}, {}),
    "per_image_normalization": ({"normalization": "per_image"}, {}),
    "psd_exponent_2": ({"psd_exponent": 2.0}, {}),
    "action_scale_x1.5": ({"action_scale_nm": 1.5 * EnvParams().resolved_action_scale_nm}, {}),
    "action_scale_x0.75": ({"action_scale_nm": 0.75 * EnvParams().resolved_action_scale_nm}, {}),
    "n_pupil_64": ({"n_pupil": 64}, {}),
    "num_envs_8": ({}, {"num_envs": 8, "num_steps": 1000}),
    "num_envs_400": ({}, {"num_envs": 400, "num_steps": 20}),
    # The two readings that helped at 480 k steps, together.
    "psd2_scale_x0.75": ({"psd_exponent": 2.0,
                          "action_scale_nm": 0.75 * EnvParams().resolved_action_scale_nm}, {}),
    # The action scale read as the largest amplitude a coefficient can reach once tip and tilt
    # are capped at 0.5 lambda/D (lambda/8 RMS = 62.5 nm), rather than the largest bound.
    "scale_tiptilt_cap": ({"action_scale_nm": EnvParams().wavelength_nm / 8}, {}),
    "psd2_scale_tiptilt_cap": ({"psd_exponent": 2.0, "action_scale_nm": EnvParams().wavelength_nm / 8}, {}),
    # Algorithm ablations (not readings of the paper: they depart from its stated settings).
    "target_kl_0.03": ({}, {"target_kl": 0.03}),
    "target_kl_0.01": ({}, {"target_kl": 0.01}),
    "lr_3e-4": ({}, {"learning_rate": 3e-4}),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2_000_000)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--variants", default="all", help=f"comma-separated from {', '.join(VARIANTS)}")
    ap.add_argument("--schedule-steps", type=int, default=10_000_000,
                    help="total_timesteps of the learning-rate schedule (default: the paper's 10 M)")
    ap.add_argument("--output", type=Path, default=Path("results/studies/readings/readings.csv"))
    ap.add_argument("--curves", type=Path, default=None,
                    help="CSV of the whole curve per variant (default: OUTPUT with _curves before .csv)")
    args = ap.parse_args()
    curves_path = args.curves or args.output.with_name(args.output.stem + "_curves.csv")
    seeds = [int(s) for s in args.seeds.split(",")]
    names = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    marks = sorted({m for m in (250_000, 500_000, 1_000_000, 2_000_000, 5_000_000, args.steps) if m <= args.steps})
    new = not args.output.exists()
    new_curves = not curves_path.exists()
    with open(args.output, "a", newline="") as f, open(curves_path, "a", newline="") as fc:
        wc = csv.writer(fc)
        if new_curves:
            wc.writerow(["variant", "seeds", "timesteps", "bench_strehl_mean", "approx_kl", "std",
                         "minibatch_steps"])
        w = csv.writer(f)
        if new:
            w.writerow(["variant", "seeds", "timesteps", "bench_strehl_mean", "bench_strehl_p25_seeds",
                        "bench_strehl_p75_seeds", "wall_s"])
        print("variant                     " + "  ".join(f"{m / 1e6:>5.2f}M" for m in marks) + "   wall")
        for name in names:
            env_changes, ppo_changes = VARIANTS[name]
            params = EnvParams().replace(**env_changes)
            cfg = ppo.PPOConfig(total_timesteps=args.schedule_steps, **ppo_changes)
            n_updates = -(-args.steps // cfg.batch_size)
            t0 = time.perf_counter()
            state = ppo.init(seeds, params, cfg, evaluate=benchmark_evaluator(ppo.policy_mean, params))
            state, history = ppo.train(state, num_updates=n_updates)
            wall = time.perf_counter() - t0
            cells = []
            for m in marks:
                h = history[min(len(history), -(-m // cfg.batch_size)) - 1]
                sr = np.asarray(h["bench_strehl_mean"])
                cells.append(f"{sr.mean():.4f}")
                w.writerow([name, args.seeds, int(h["timesteps"][0]), f"{sr.mean():.4f}",
                            f"{np.percentile(sr, 25):.4f}", f"{np.percentile(sr, 75):.4f}", f"{wall:.0f}"])
            f.flush()
            for h in history:
                wc.writerow([name, args.seeds, int(h["timesteps"][0])] + [
                    f"{np.asarray(h[k]).mean():.5g}"
                    for k in ("bench_strehl_mean", "approx_kl", "std", "minibatch_steps")])
            fc.flush()
            print(f"{name:26s}  " + "  ".join(f"{c:>6s}" for c in cells) + f"  {wall:5.0f}s", flush=True)


if __name__ == "__main__":
    main()
