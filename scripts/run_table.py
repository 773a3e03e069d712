"""Benchmark Strehl of a run at given step counts: mean over seeds, per seed, 25-75 % across seeds.

Usage: python scripts/run_table.py RUN_DIR [--steps 2000000,10000000] [--column bench_strehl_mean]

Reads ``metrics.csv``; a step count is matched to the first update at or after it. Prints one
Markdown table row per step count (the format of docs/training.md).
"""

import argparse

import numpy as np

from wavefront_rl.runs.rundir import read_metrics


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--steps", default="2000000,10000000")
    ap.add_argument("--column", default="bench_strehl_mean")
    args = ap.parse_args()
    rows = read_metrics(args.run_dir)
    seeds = sorted({int(r["seed"]) for r in rows})
    print(f"| steps | mean over seeds | per seed ({', '.join(map(str, seeds))}) | 25-75 % across seeds |")
    print("| --- | --- | --- | --- |")
    for target in (int(s) for s in args.steps.split(",")):
        at = sorted({int(r["timesteps"]) for r in rows if int(r["timesteps"]) >= target})
        if not at:
            print(f"| {target / 1e6:g} M | (not reached: last {max(int(r['timesteps']) for r in rows) / 1e6:.2f} M) | | |")
            continue
        vals = {int(r["seed"]): float(r[args.column]) for r in rows if int(r["timesteps"]) == at[0]}
        v = np.array([vals[s] for s in seeds])
        print(f"| {at[0] / 1e6:g} M | {v.mean():.4f} | {', '.join(f'{x:.4f}' for x in v)} | "
              f"{np.percentile(v, 25):.4f}-{np.percentile(v, 75):.4f} |")


if __name__ == "__main__":
    main()
