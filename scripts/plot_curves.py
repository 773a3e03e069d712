"""Compare learning curves: a run directory's mean and 25-75 % band across seeds, and the
single curves of a readings-study curves CSV, on one paper-style figure.

Usage: python scripts/plot_curves.py --run results/reference --curves results/studies/readings/ablations_2M_curves.csv
       [--max-steps 2000000] [--output docs/figures/ablations_2M.png]
"""

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="run directory with metrics.csv")
    ap.add_argument("--curves", type=Path, required=True, help="curves CSV of scripts/readings_study.py")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--output", type=Path, default=Path("docs/figures/curves.png"))
    args = ap.parse_args()

    rows = list(csv.DictReader(open(args.run / "metrics.csv")))
    by_step = {}
    for r in rows:
        by_step.setdefault(int(r["timesteps"]), []).append(float(r["bench_strehl_mean"]))
    steps = np.array([s for s in sorted(by_step) if args.max_steps is None or s <= args.max_steps])
    sr = [by_step[s] for s in steps]
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    ax.fill_between(steps, [np.percentile(v, 25) for v in sr], [np.percentile(v, 75) for v in sr],
                    color="k", alpha=0.15, label=f"reference, 25-75 % of {len(sr[0])} seeds")
    ax.plot(steps, [np.mean(v) for v in sr], color="k", lw=1.5, label="reference, mean")
    curves = {}
    for r in csv.DictReader(open(args.curves)):
        t = int(r["timesteps"])
        if args.max_steps is None or t <= args.max_steps:
            curves.setdefault(f"{r['variant']} (seed {r['seeds']})", []).append((t, float(r["bench_strehl_mean"])))
    for name, pts in curves.items():
        t, v = zip(*sorted(pts))
        ax.plot(t, v, lw=1.0, label=name)
    ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
    ax.set_xlabel("training time steps")
    ax.set_ylabel("mean end-of-episode Strehl ratio (benchmark)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output)
    print(args.output)


if __name__ == "__main__":
    main()
