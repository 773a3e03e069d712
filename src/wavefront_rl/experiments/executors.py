"""Where a sweep's programs run: this process (``"local"``) or a Ray cluster (``"ray"``).

A *program* is a list of ``(RunConfig, run_dir)`` that train side by side in one compiled
program (:func:`wavefront_rl.experiments.run.train_runs`). Every executor writes the same run
directories; a program is always started with ``resume=True``, so a retried or restarted one
continues from its runs' checkpoints instead of starting over.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .config import ConfigError, RunConfig

EXECUTORS = ("local", "ray")


def prepare_program(program: list) -> None:
    """Create the run directories of a program that do not exist yet (their ``config.toml``)."""
    from .run import prepare_run_dir

    for cfg, run_dir in program:
        if not (Path(run_dir) / "config.toml").is_file():
            prepare_run_dir(Path(run_dir), cfg)


def train_program(program: list, progress: bool = True, stop_at_steps: int | None = None) -> list[dict]:
    """Train one program to completion, or to ``stop_at_steps`` per seed (resuming its runs'
    checkpoints); returns the summaries."""
    from .run import train_runs

    prepare_program(program)
    return train_runs([(cfg, Path(d)) for cfg, d in program], resume=True, progress=progress,
                      stop_at_timesteps=stop_at_steps)


def per_program_stops(stop_at_steps, n_programs: int) -> list:
    """``stop_at_steps`` as one value per program: ``None`` or an int for all, or a sequence
    of ``n_programs`` of them."""
    if stop_at_steps is None or isinstance(stop_at_steps, int):
        return [stop_at_steps] * n_programs
    stops = list(stop_at_steps)
    if len(stops) != n_programs:
        raise ConfigError(f"stop_at_steps must give one value per program ({n_programs}), "
                          f"got {len(stops)}")
    return stops


def run_programs(programs: list[list[tuple[RunConfig, Path]]], executor: str = "local",
                 address: str | None = None, progress: bool = True,
                 stop_at_steps=None) -> list[list[dict]]:
    """Train every program; returns their summaries, in order.

    ``executor``: ``"local"`` (one after the other, here) or ``"ray"`` (one Ray task per
    program on the cluster at ``address``, or a local Ray when ``None``). ``stop_at_steps``:
    see :func:`train_program`; one value for every program or a sequence with one per program.
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    stops = per_program_stops(stop_at_steps, len(programs))
    if executor == "ray":
        from .ray_executor import run_programs_ray

        return run_programs_ray(programs, address=address, stop_at_steps=stops)
    results = []
    for i, (program, stop) in enumerate(zip(programs, stops)):
        names = ", ".join(Path(d).name for _, d in program)
        print(f"[program {i + 1}/{len(programs)}] {names}", file=sys.stderr, flush=True)
        results.append(train_program(program, progress=progress, stop_at_steps=stop))
    return results
