"""The agents figure and table of docs/agents.md: benchmark SR against environment steps and
against wall-clock seconds, PPO (the reference) and the off-policy agents, 25-75 % bands across
seeds.

Wall-clock seconds are the steps converted at the throughput that
``benchmarks/agents_speed.py --json FILE`` measured for each agent side by side on one machine
(``--speed FILE``), so that runs trained under different machine loads (or with another number
of seeds) are compared at equal conditions; without ``--speed`` each run's own recorded
``wall_s`` is used.

Usage::

    python scripts/agents_figure.py results/reference results/agents/naf results/agents/td3 \\
        results/agents/sac --seeds 3 --speed results/agents/speed.json \\
        --output docs/figures/agents.png --table docs/agents_table.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from wavefront_rl.reproduction.readers import read_run
from wavefront_rl.runs.rundir import load_run_config, read_metrics

THRESHOLDS = (0.9, 0.95, 0.98, 0.985, 0.99)


def curve(run_dir: Path, n_seeds: int):
    """``(steps, mean, p25, p75, wall_s)`` over the run's first ``n_seeds`` seeds."""
    data = read_run(run_dir.parent, run_dir.name)
    values = data.values[:, :n_seeds]
    ok = ~np.isnan(values).any(axis=1)
    steps, values = data.steps[ok], values[ok]
    wall = {}
    for r in read_metrics(run_dir):
        wall[int(r["timesteps"])] = float(r["wall_s"])
    return (steps, values.mean(axis=1), np.percentile(values, 25, axis=1),
            np.percentile(values, 75, axis=1), np.array([wall[s] for s in steps]))


def first_reach(steps, mean, threshold):
    i = np.flatnonzero(mean >= threshold)
    return None if len(i) == 0 else int(steps[i[0]])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--seeds", type=int, default=3, help="seeds of each run to use (default 3)")
    ap.add_argument("--speed", type=Path, help="JSON of benchmarks/agents_speed.py --json")
    ap.add_argument("--max-steps", type=float, default=None, help="x limit of the steps panel")
    ap.add_argument("--output", type=Path, default=Path("docs/figures/agents.png"))
    ap.add_argument("--table", type=Path, help="write the Markdown table here too")
    args = ap.parse_args(argv)
    speed = json.loads(args.speed.read_text())["by_agent"] if args.speed else {}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # top row: the whole curves; bottom row: the same, zoomed on the last few percent
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.6), dpi=120, height_ratios=(1, 0.8))
    (ax_s, ax_t), (zoom_s, zoom_t) = axes
    lines = ["| agent (run) | seeds | steps | final SR mean (25-75 %) | steps to " +
             " / ".join(format(t, "g") for t in THRESHOLDS) + " | seconds to " +
             " / ".join(format(t, "g") for t in THRESHOLDS) + " |",
             "| --- | --- | --- | --- | --- | --- |"]
    for run_dir in args.runs:
        cfg = load_run_config(run_dir)
        steps, mean, p25, p75, wall = curve(run_dir, args.seeds)
        n = min(args.seeds, len(cfg.seeds))
        rate = speed.get(cfg.agent.name, {}).get("steps_per_s_per_seed")
        seconds = steps / rate if rate else wall
        label = f"{cfg.agent.name.upper()} ({run_dir.name}, {n} seeds)"
        for ax, x in ((ax_s, steps), (ax_t, seconds), (zoom_s, steps), (zoom_t, seconds)):
            color = ax.plot(x, mean, lw=1.5, label=label)[0].get_color()
            ax.fill_between(x, p25, p75, alpha=0.25, color=color)
        reach = [first_reach(steps, mean, t) for t in THRESHOLDS]
        secs = ["-" if s is None else f"{(s / rate if rate else wall[list(steps).index(s)]):.0f}"
                for s in reach]
        lines.append(f"| {cfg.agent.name.upper()} ({run_dir}) | {n} | {steps[-1] / 1e6:.3g} M | "
                     f"{mean[-1]:.4f} ({p25[-1]:.4f}-{p75[-1]:.4f}) | "
                     + " / ".join("-" if s is None else f"{s / 1e6:.3g} M" for s in reach)
                     + " | " + " / ".join(secs) + " |")
    time_label = "wall-clock seconds (2-core CPU" + (", throughput measured side by side)" if speed else ")")
    for ax, xlabel, ylim in ((ax_s, "environment steps per seed", (0, 1.02)),
                             (ax_t, time_label, (0, 1.02)),
                             (zoom_s, "environment steps per seed", (0.95, 1.0)),
                             (zoom_t, time_label, (0.95, 1.0))):
        ax.axhline(0.99, color="grey", ls=":", lw=1, label="SR 0.99")
        ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean benchmark SR (100 screens)")
        ax.set_ylim(*ylim)
        ax.grid(alpha=0.3, which="both")
    for ax in (zoom_s, zoom_t):
        ax.set_xlim(left=5e4 if ax is zoom_s else 100)
    if args.max_steps:
        ax_s.set_xlim(right=args.max_steps)
        zoom_s.set_xlim(right=args.max_steps)
    ax_s.legend(loc="lower right", fontsize=8)
    ax_s.set_title("SR against environment steps")
    ax_t.set_title("SR against wall-clock time")
    zoom_s.set_title("the same, SR 0.95 to 1", fontsize=10)
    zoom_t.set_title("the same, SR 0.95 to 1", fontsize=10)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output)
    print(f"wrote {args.output}")
    table = "\n".join(lines)
    print(table)
    if args.table:
        args.table.write_text(table + "\n")


if __name__ == "__main__":
    main()
