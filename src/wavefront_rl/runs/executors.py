"""Where a sweep's programs run: this process (``"local"``) or a Ray cluster (``"ray"``).

A *program* is a list of ``(RunConfig, run_dir)`` that train side by side in one compiled
program (:mod:`wavefront_rl.runs.programs`). Every executor writes the same run directories; a
program is always started with ``resume=True``, so a retried or restarted one continues from its
runs' checkpoints instead of starting over.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import signals
from .config import ConfigError, RunConfig
from .programs import per_program_stops, train_program

EXECUTORS = ("local", "ray")


def run_programs(programs: list[list[tuple[RunConfig, Path]]], executor: str = "local",
                 address: str | None = None, progress: bool = True,
                 stop_at_steps=None) -> list[list[dict]]:
    """Train every program; returns their summaries, in order.

    ``executor``: ``"local"`` (one after the other, here) or ``"ray"`` (one Ray task per
    program on the cluster at ``address``, or a local Ray when ``None``). ``stop_at_steps``:
    see :func:`train_program`; one value for every program or a sequence with one per program.
    A program interrupted by a signal ends the local loop: the summaries returned are then
    those of the programs up to it.
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if address is not None and executor != "ray":
        raise ConfigError(f"address {address!r} is for the ray executor; add --executor ray")
    stops = per_program_stops(stop_at_steps, len(programs))
    if executor == "ray":
        from .ray_executor import run_programs_ray

        return run_programs_ray(programs, address=address, stop_at_steps=stops)
    results = []
    for i, (program, stop) in enumerate(zip(programs, stops)):
        names = ", ".join(Path(d).name for _, d in program)
        print(f"[program {i + 1}/{len(programs)}] {names}", file=sys.stderr, flush=True)
        results.append(train_program(program, progress=progress, stop_at_steps=stop))
        stop = signals.current()
        if any(s.get("interrupted") for s in results[-1]) or (stop and stop.requested.is_set()):
            break  # Ctrl-C or SIGTERM: the programs not started yet wait for the next run
    return results
