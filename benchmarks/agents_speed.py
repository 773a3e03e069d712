"""PPO against the off-policy agents on the same machine, in one run: the cost of an environment
step, and the wall-clock time to a benchmark SR that this makes of each run's learning curve.

For every agent (PPO with the paper's configuration; TD3, SAC and NAF with their defaults, or
the configuration of a trained run given with ``--run``), the reference problem is set up with
``--seeds`` seeds trained side by side (one compiled program, as ``wavefront-rl train --seeds``
does), one update is run to compile, and ``--updates`` more are timed, back to back, on this
machine. Reported: seconds per update, environment steps per second (all seeds), and
seconds per million steps per seed.

With ``--run DIR`` (repeatable), the time a trained run took to first reach each ``--threshold``
(mean benchmark SR across its seeds, read from its ``metrics.csv``) is converted with the
throughput just measured for that run's agent and seed count: ``steps to threshold / steps per
second``. That is the side-by-side wall-clock comparison (the runs' own recorded ``wall_s`` come
from different machine loads); ``-`` marks a threshold the run never reached.

Usage::

    python benchmarks/agents_speed.py --seeds 3 --updates 3 \\
        --run results/reference --run results/agents/naf
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from wavefront_rl.runs.config import read_config_file, resolve
from wavefront_rl.runs.trainer import init_state
from wavefront_rl.runs.rundir import load_run_config, read_metrics


def steps_to(run_dir: Path, threshold: float):
    """First step count at which the mean over seeds of ``bench_strehl_mean`` reaches it."""
    rows = read_metrics(run_dir)
    by_step: dict = {}
    for r in rows:
        by_step.setdefault(int(r["timesteps"]), []).append(float(r["bench_strehl_mean"]))
    for step in sorted(by_step):
        if np.mean(by_step[step]) >= threshold:
            return step
    return None


def measure(cfg, updates: int) -> dict:
    """Seconds per update of ``cfg`` (compiled first), median of ``updates`` timed ones."""
    agent = cfg.agent
    state = init_state(cfg)
    t0 = time.perf_counter()
    state, m = agent.update(state)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        state, m = agent.update(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    per_update = statistics.median(times)
    steps = cfg.algo.batch_size * len(cfg.seeds)
    return {"compile_s": compile_s, "update_s": per_update, "steps_per_s": steps / per_update,
            "s_per_M_per_seed": per_update / cfg.algo.batch_size * 1e6}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds trained side by side (default 3)")
    ap.add_argument("--updates", type=int, default=3, help="timed updates per agent (default 3)")
    ap.add_argument("--agents", default="ppo,td3,sac,naf",
                    help="agents with their default configuration (default ppo,td3,sac,naf)")
    ap.add_argument("--run", action="append", type=Path, default=[],
                    help="a trained run: its configuration is timed and its curve converted")
    ap.add_argument("--json", type=Path, help="also write the throughputs here, per agent "
                    "(a run's configuration first, else the defaults): scripts/agents_figure.py --speed")
    ap.add_argument("--threshold", action="append", type=float,
                    help="mean benchmark SR thresholds (default 0.9, 0.95, 0.99)")
    args = ap.parse_args(argv)
    thresholds = args.threshold or [0.9, 0.95, 0.99]
    seeds = list(range(args.seeds))

    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"JAX {jax.__version__} on {jax.devices()[0]}; {args.seeds} seeds side by side")
    configs = []
    for run_dir in args.run:
        cfg = load_run_config(run_dir)
        configs.append((str(run_dir), resolve({**_raw(cfg), "seeds": seeds}), run_dir))
    for name in [a for a in args.agents.split(",") if a]:
        configs.append((f"{name} (defaults)", resolve(read_config_file("reference"), seeds=seeds,
                                                      agent=name), None))
    print(f"{'configuration':34s} {'agent':5s} {'steps/update':>12s} {'s/update':>9s} "
          f"{'steps/s':>9s} {'s per 1 M steps/seed':>21s} {'compile s':>9s}")
    measured = {}
    for label, cfg, run_dir in configs:
        r = measure(cfg, args.updates)
        measured[label] = (cfg, r, run_dir)
        print(f"{label:34s} {cfg.agent.name:5s} {cfg.algo.batch_size:12d} {r['update_s']:9.3f} "
              f"{r['steps_per_s']:9.0f} {r['s_per_M_per_seed']:21.1f} {r['compile_s']:9.1f}",
              flush=True)
    if args.json:
        import json

        by_agent: dict = {}
        for label, (cfg, r, run_dir) in measured.items():  # runs come first: they win
            by_agent.setdefault(cfg.agent.name, {**r, "configuration": label, "seeds": args.seeds,
                                            "steps_per_s_per_seed": r["steps_per_s"] / args.seeds})
        args.json.write_text(json.dumps({"machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
                                         "jax": jax.__version__, "by_agent": by_agent}, indent=1))
    if args.run:
        print()
        print("wall-clock to the mean benchmark SR, at the throughput measured above "
              f"({args.seeds} seeds side by side; steps per seed in brackets)")
        print(f"{'run':34s} " + " ".join(f"{'SR ' + format(t, 'g'):>22s}" for t in thresholds))
        for label, (cfg, r, run_dir) in measured.items():
            if run_dir is None:
                continue
            cells = []
            for t in thresholds:
                s = steps_to(run_dir, t)
                cells.append("-" if s is None else
                             f"{s / cfg.algo.batch_size * r['update_s']:8.0f} s ({s / 1e6:.3g} M)")
            print(f"{label:34s} " + " ".join(f"{c:>22s}" for c in cells))


def _raw(cfg) -> dict:
    """A run's configuration as the raw dictionary :func:`resolve` reads."""
    import tomllib

    return tomllib.loads(cfg.to_toml())


if __name__ == "__main__":
    main()
