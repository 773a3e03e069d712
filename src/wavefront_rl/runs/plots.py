"""The learning curve of a run directory (``learning_curve.png``), as in the paper's figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .rundir import read_metrics


def plot_learning_curve(run_dir: Path, path: Path | None = None) -> Path:
    """Mean benchmark SR across seeds against steps, 25-75 % band across seeds (paper style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_step: dict[int, list[float]] = {}  # one pass: a 10 M-step run has 1250 updates x seeds rows
    for r in read_metrics(run_dir):
        by_step.setdefault(int(r["timesteps"]), []).append(float(r["bench_strehl_mean"]))
    steps = sorted(by_step)
    x = np.array(steps)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    p25 = np.array([np.percentile(by_step[s], 25) for s in steps])
    p75 = np.array([np.percentile(by_step[s], 75) for s in steps])
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.fill_between(x, p25, p75, alpha=0.3, label="25-75 % across seeds")
    ax.plot(x, mean, lw=1.5, label=f"mean over {len(by_step[steps[0]])} seed(s)")
    ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
    ax.set_xlabel("training time steps")
    ax.set_ylabel("mean end-of-episode Strehl ratio (benchmark)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = Path(path or Path(run_dir) / "learning_curve.png")
    fig.savefig(path)
    plt.close(fig)
    return path
