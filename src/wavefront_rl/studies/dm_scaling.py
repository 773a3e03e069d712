"""How training scales with the mirror (issue 28, the project's own study).

The ``dm_scaling`` sweep trains the NAF agent on the paper's ideal 21-mode Zernike mirror and on
Gaussian actuator mirrors of 8 x 8, 12 x 12, 24 x 24 and 32 x 32 actuators
(:mod:`wavefront_rl.optics.dm`), each commanded on its 21 Zernike-fit modes
(``dm_basis="zernike"``), with a detector that just sees its control radius (``2 N`` pixels at
Nyquist: 16, 24, 48, 64) and a pupil sampled at >= 2.5 samples per pitch (36 samples up to
12 x 12, 60 at 24 x 24, 80 at 32 x 32), on the paper's screens (21 Zernike modes, 125 nm, SNR
100), with a 2 M-step schedule; the early-stop rule (:data:`EARLY_STOP`) ends a run once it
holds 95 % of its fitting limit. :func:`analyse` writes
``OUTPUT/sweeps/dm_scaling/scaling.csv``: per mirror, the final benchmark SR, the fitting
limit's, their ratio, and the steps and wall time to 90 % and 95 % of the limit (the Zernike
mirror's limit is 1: it corrects the screens' every mode), and ``scaling.png``
(:func:`plot_fraction_of_limit`: each mirror's learning curve, as SR and as a fraction of its
limit).

``--quick`` trains each mirror for 3 updates of tiny networks (a smoke test of about a minute).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..runs.early_stop import FRACTION_OF_LIMIT, EarlyStopRule
from ..runs.rundir import read_metrics, read_summary
from ..runs.sweep import QuickProfile, Sweep, SweepRun

#: The actuator mirrors' control: the first 21 modes of the Zernike-fit basis, which on the
#: paper's 21-mode screens reach the whole mirror's fitting limit (docs/actuator_dm.md): the
#: agent learns 21 commands whatever the mirror's size, and the cost per step grows with the
#: detector (``2 N`` pixels, the control radius at Nyquist) and the pupil (2.5 samples per
#: pitch).
_ZERNIKE_FIT = ("env.dm=gaussian", "env.dm_basis=zernike", "env.dm_n_controlled=21")

#: ``name: (label, overrides)`` of each mirror of the sweep, smallest first.
MIRRORS = {
    "zernike_21": ("ideal Zernike mirror, 21 modes, 16 px", ()),
    "actuators_8": ("8 x 8 actuators (60), 16 px",
                    _ZERNIKE_FIT + ("env.dm_actuators_across=8", "env.detector_pixels=16")),
    "actuators_12": ("12 x 12 actuators (124), 24 px",
                     _ZERNIKE_FIT + ("env.dm_actuators_across=12", "env.detector_pixels=24")),
    "actuators_24": ("24 x 24 actuators (484), 48 px",
                     _ZERNIKE_FIT + ("env.dm_actuators_across=24", "env.n_pupil=60",
                                     "env.detector_pixels=48")),
    "actuators_32": ("32 x 32 actuators (848), 64 px",
                     _ZERNIKE_FIT + ("env.dm_actuators_across=32", "env.n_pupil=80",
                                     "env.detector_pixels=64")),
}

#: Steps per run of the full sweep: the issue's budget for the 12 x 12 target (every run's
#: learning-rate schedule; the early-stop rule ends a run once it holds the target).
STEPS = 2_000_000
#: Fractions of the fitting limit whose first crossing :func:`analyse` reports.
TARGETS = (0.90, 0.95)
#: A run stops once its mean SR over the last 3 updates is at least 95 % of its fitting limit,
#: checked every 50 k steps (its checkpoint stays: ``--no-early-stop`` resumes it to 2 M).
EARLY_STOP = EarlyStopRule(threshold=0.95, ok_strehl=0.95, min_steps=0, window=3,
                           chunk_steps=50_000, metric=FRACTION_OF_LIMIT)

#: The quick profile: 3 updates of 4 steps of 8 environments, networks of 32 units.
QUICK = QuickProfile(
    overrides=("offpolicy.num_envs=8", "offpolicy.steps_per_update=4",
               "offpolicy.gradient_steps=2", "offpolicy.minibatch_size=32",
               "offpolicy.learning_starts=32", "offpolicy.buffer_size=1000",
               "offpolicy.critic_hidden_sizes=[32]", "offpolicy.actor_hidden_sizes=[32]"),
    steps=96, seeds=(0,))

SWEEP = Sweep(
    "dm_scaling", "beyond the paper",
    "NAF on the ideal 21-mode mirror and on Gaussian actuator mirrors of 8 x 8 to 32 x 32 "
    "actuators (60 to 848), commanded on their 21 Zernike-fit modes, SNR 100, up to 2 M steps: "
    "SR, SR as a fraction of each screen's fitting limit, steps and wall time to 90 % and 95 % "
    "of it (docs/actuator_dm.md).",
    tuple(SweepRun(f"dm_scaling/{name}", overrides, seeds=(0,), total_steps=STEPS, agent="naf",
                   label=label) for name, (label, overrides) in MIRRORS.items()),
    analyses=("scaling",), early_stop=EARLY_STOP, quick=QUICK)

#: Columns of ``scaling.csv``.
COLUMNS = ("run", "label", "commands", "timesteps", "wall_s", "strehl_mean",
           "fitting_limit_strehl_mean", "fraction_of_limit_mean",
           "timesteps_to_90", "wall_s_to_90", "timesteps_to_95", "wall_s_to_95")


def run_row(run_dir: Path, label: str = "") -> dict | None:
    """One row of :data:`COLUMNS` from a run directory (``None`` without metrics).

    The fraction of the limit is the mean over seeds of ``bench_strehl_fraction_of_limit_mean``
    (with the Zernike mirror, whose limit is 1, the benchmark SR); ``timesteps_to_90`` and the
    others: the first update at which that mean reaches the target (empty when never).
    """
    c = learning_curve(run_dir)
    if not len(c["timesteps"]):
        return None
    out = {"run": Path(run_dir).name, "label": label,
           "commands": _commands(run_dir),
           "timesteps": int(c["timesteps"][-1]),
           "wall_s": float(c["wall_s"][-1]),
           "strehl_mean": float(c["strehl"][-1]),
           "fitting_limit_strehl_mean": float(c["limit"][-1]),
           "fraction_of_limit_mean": float(c["fraction"][-1])}
    for target in TARGETS:
        pct = round(100 * target)
        hit = np.flatnonzero(c["fraction"] >= target)
        out[f"timesteps_to_{pct}"] = int(c["timesteps"][hit[0]]) if hit.size else ""
        out[f"wall_s_to_{pct}"] = float(c["wall_s"][hit[0]]) if hit.size else ""
    return out


def _commands(run_dir: Path) -> int:
    from ..runs.rundir import load_run_config

    return int(load_run_config(Path(run_dir)).env.n_actuators)


def analyse(sweep: Sweep, output, quick: bool) -> list[dict]:
    """Write ``OUTPUT/sweeps/dm_scaling/scaling.csv`` (:data:`COLUMNS`, one row per trained
    mirror) and return its rows; ``quick`` changes nothing but the runs it reads."""
    output = Path(output)
    rows = []
    for run in sweep.runs:
        if read_summary(output / run.name) is None:
            continue
        row = run_row(output / run.name, run.label)
        if row is not None:
            rows.append(row)
    where = output / "sweeps" / sweep.name
    where.mkdir(parents=True, exist_ok=True)
    with open(where / "scaling.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    trained = {run.label: output / run.name for run in sweep.runs
               if read_summary(output / run.name) is not None}
    if trained:
        plot_fraction_of_limit(trained, where / "scaling.png")
    return rows


def learning_curve(run_dir: Path) -> dict:
    """A run's benchmark curve, means over seeds per update: ``{"timesteps", "wall_s",
    "strehl", "limit", "fraction"}`` arrays (``wall_s``: the run's wall time when the update
    was written; the Zernike mirror, without limit columns: limit 1, fraction = SR)."""
    rows = read_metrics(run_dir)
    by_step: dict = {}
    for r in rows:
        by_step.setdefault(int(r["timesteps"]), []).append(r)
    steps = sorted(by_step)
    mean = lambda key: np.array([np.mean([float(r[key]) for r in by_step[t]]) for t in steps])
    limited = bool(rows) and "bench_fitting_limit_strehl_mean" in rows[0]
    strehl = mean("bench_strehl_mean")
    return {"timesteps": np.array(steps, int),
            "wall_s": np.array([float(by_step[t][0]["wall_s"]) for t in steps]),
            "strehl": strehl,
            "limit": mean("bench_fitting_limit_strehl_mean") if limited else np.ones_like(strehl),
            "fraction": mean("bench_strehl_fraction_of_limit_mean") if limited else strehl}


def plot_fraction_of_limit(runs: dict, path, title: str | None = None) -> Path:
    """Learning curves of ``runs`` (``{label: run directory}``) in two panels: the mean
    benchmark SR (the fitting limit's dashed, same colour) and SR as a fraction of the limit
    (the 90 % and 95 % targets grey), against environment steps. Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_sr, ax_frac) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    for i, (label, run_dir) in enumerate(runs.items()):
        c = learning_curve(Path(run_dir))
        colour = f"C{i}"
        ax_sr.plot(c["timesteps"], c["strehl"], color=colour, lw=1.5, label=label)
        ax_sr.plot(c["timesteps"], c["limit"], color=colour, lw=1, ls="--")
        ax_frac.plot(c["timesteps"], c["fraction"], color=colour, lw=1.5, label=label)
    for target in TARGETS:
        ax_frac.axhline(target, color="0.5", lw=0.8, ls=":")
    ax_sr.set_ylabel("mean benchmark SR (dashed: fitting limit)")
    ax_frac.set_ylabel("mean SR / fitting-limit SR")
    for ax in (ax_sr, ax_frac):
        ax.set_xlabel("environment steps")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    ax_frac.legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
