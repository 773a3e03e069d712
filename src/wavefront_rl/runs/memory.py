"""Refuse a training that cannot fit in memory, before anything is allocated.

A configuration such as ``buffer_size=1000000000`` would otherwise allocate until XLA fails with
a ``RESOURCE_EXHAUSTED`` traceback, possibly after minutes of compilation. Each agent estimates
its largest arrays from the configuration (:meth:`wavefront_rl.agents.Agent.memory_estimate`);
the estimate is compared with the memory this machine has available.
"""

from __future__ import annotations

import os

from .config import ConfigError

#: Fraction of the available memory a training may plan to use (XLA needs working space too).
USABLE_FRACTION = 0.8


def available_bytes() -> int:
    """Memory available to a new allocation: ``MemAvailable`` of ``/proc/meminfo`` where the
    system has one, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB"


def check_memory(agent, envs: list, cfg, available: int | None = None) -> None:
    """:class:`ConfigError` naming the parameter when the members' largest arrays cannot fit.

    ``envs``: the environment of every member; ``cfg``: the agent's hyperparameters (the
    structural ones, which set the sizes, are shared by the members of one program)."""
    items = agent.memory_estimate(envs[0], cfg, len(envs))
    need = sum(nbytes for nbytes, _, _ in items)
    have = available_bytes() if available is None else available
    if need > USABLE_FRACTION * have:
        nbytes, what, param = max(items)
        raise ConfigError(
            f"this training needs about {_gb(need)} of memory ({what}: {_gb(nbytes)}) but "
            f"{_gb(have)} is available; lower {param}")


def check_run_memory(cfg) -> None:
    """:func:`check_memory` of one run configuration (a :class:`~wavefront_rl.runs.config.RunConfig`)."""
    check_memory(cfg.agent, [cfg.env] * len(cfg.seeds), cfg.algo)
