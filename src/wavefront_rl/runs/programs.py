"""Programs: the runs that train side by side in one compiled program, and training one.

A *program* is a list of ``(RunConfig, run_dir)`` with equal
:func:`~wavefront_rl.runs.trainer.program_key` (:func:`wavefront_rl.runs.trainer.train_runs`
trains them together). Every executor (:mod:`wavefront_rl.runs.executors`) trains programs with
:func:`train_program`, which always resumes, so that a retried or restarted program continues
from its runs' checkpoints instead of starting over.
"""

from __future__ import annotations

from pathlib import Path

from .config import ConfigError


class ProgramsFailed(RuntimeError):
    """Some programs failed on an executor (after their retries); the message has one line per
    failed program. The programs that succeeded keep their results on disk."""


def prepare_program(program: list) -> None:
    """Create the run directories of a program that do not exist yet (their ``config.toml``)."""
    from .rundir import prepare_run_dir

    for cfg, run_dir in program:
        if not (Path(run_dir) / "config.toml").is_file():
            prepare_run_dir(Path(run_dir), cfg)


def train_program(program: list, progress: bool = True, stop_at_steps: int | None = None) -> list[dict]:
    """Train one program to completion, or to ``stop_at_steps`` per seed (resuming its runs'
    checkpoints); returns the summaries."""
    from .trainer import train_runs

    prepare_program(program)
    # interrupted, a program is resumed by running its sweep again: the caller says how
    return train_runs([(cfg, Path(d)) for cfg, d in program], resume=True, progress=progress,
                      stop_at_timesteps=stop_at_steps, resume_hint=False)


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
