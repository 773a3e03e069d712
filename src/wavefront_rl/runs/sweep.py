"""Sweeps: named lists of runs, planned against what a results folder holds, and trained.

A :class:`Sweep` is a list of :class:`SweepRun`, each a named configuration (a shipped config
plus ``key=value`` changes, as ``wavefront-rl train --set``) with its seeds and length, trained
into ``OUTPUT/RUN_NAME/`` (a run shared by several sweeps is trained once). :func:`plan` reads
the folder: runs already complete (or decided by the sweep's early-stop rule,
:mod:`wavefront_rl.runs.early_stop`) are skipped, interrupted ones resume, and the rest are
grouped into programs, the runs that differ only in numbers the trainer traces
(:func:`wavefront_rl.runs.trainer.program_key`: SNR, RMS, episode length, action scale, learning
rate...) training side by side in one compiled program. :func:`run_sweep` trains the programs on
an executor (:mod:`wavefront_rl.runs.executors`), then runs the analyses it is given.

A sweep's ``--quick`` profile (:class:`QuickProfile`) is a minutes-long version of the same
sweep for smoke tests. The engine knows no particular experiment: the paper's sweeps are
:mod:`wavefront_rl.reproduction.catalogue`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from . import signals
from .config import ConfigError, RunConfig, read_config_file, resolve
from .early_stop import EarlyStopRule, check_run, read_decision
from .rundir import is_complete, load_run_config, read_summary


class SweepInterrupted(Exception):
    """A sweep stopped by Ctrl-C / SIGTERM before its end (its runs resume when it runs again)."""


#: Steps of a sweep run that names none.
FULL_STEPS = 10_000_000


@dataclasses.dataclass(frozen=True)
class QuickProfile:
    """A sweep's ``--quick`` version: extra overrides (small buffers), steps and seeds per run."""

    overrides: tuple[str, ...] = ()
    steps: Optional[int] = None
    seeds: tuple[int, ...] = (0,)


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One training of a sweep: ``config`` plus ``overrides``, trained into ``OUTPUT/name``."""

    name: str
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0, 1)
    total_steps: int = FULL_STEPS
    config: str = "reference"
    label: str = ""
    #: The agent to train (``None``: the config's, else PPO), as ``wavefront-rl train --agent``.
    agent: Optional[str] = None

    def resolve(self, seeds=None, total_steps=None, quick: Optional[QuickProfile] = None) -> RunConfig:
        """The run's :class:`RunConfig` (``quick``: under that quick profile)."""
        overrides = list(self.overrides) + (list(quick.overrides) if quick else [])
        if quick:
            seeds, total_steps = seeds or quick.seeds, total_steps or quick.steps
        return resolve(read_config_file(self.config), overrides,
                       seeds=list(seeds or self.seeds), total_steps=total_steps or self.total_steps,
                       agent=self.agent)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A named experiment: its runs, the paper section, and the analyses run after them."""

    name: str
    section: str
    description: str
    runs: tuple[SweepRun, ...]
    analyses: tuple[str, ...] = ()
    #: Stop a run once its verdict is clear (:mod:`wavefront_rl.runs.early_stop`);
    #: ``None``: every run trains to its end.
    early_stop: Optional[EarlyStopRule] = None
    #: ``select(output) -> set of run names | None``: the runs to train now, from what
    #: ``output`` holds (the runs deciding the sweep's claims first; ``None``: every run);
    #: ``select=None``: every run at once.
    select: Optional[Callable] = None
    #: The ``--quick`` profile.
    quick: QuickProfile = QuickProfile()


def in_stages(*stages) -> Callable:
    """A ``select`` that trains a sweep in stages: the runs of the first stage (a tuple of run
    names) not all complete in ``output``, then the next; every run once they all are. The
    runs a sweep's claims rest on go first, the rest of its figure after."""
    def select(output) -> Optional[set]:
        for stage in stages:
            if not all(is_complete(Path(output) / name) for name in stage):
                return set(stage)
        return None
    return select


@dataclasses.dataclass
class PlannedRun:
    run: SweepRun
    cfg: RunConfig
    run_dir: Path
    status: str  # "complete", "decided" (stopped early), "resume" (with its update), "new"
    update: int = 0

    @property
    def timesteps(self) -> int:
        """Steps per seed done."""
        return self.update * self.cfg.algo.batch_size


#: Statuses of runs that train no further.
FINISHED = ("complete", "decided")


def run_status(cfg: RunConfig, run_dir: Path, early_stop: bool = False) -> tuple[str, int]:
    """``("complete" | "decided" | "resume" | "new", update)`` of a run directory for ``cfg``
    (``"decided"``: stopped early with a recorded verdict, only with ``early_stop``);
    :class:`ConfigError` if it holds another run."""
    from .checkpoint import read_checkpoint_meta

    if not (run_dir / "config.toml").is_file():
        if run_dir.exists() and any(run_dir.iterdir()):
            raise ConfigError(f"{run_dir} is not empty and holds no wavefront-rl run")
        return "new", 0
    existing = load_run_config(run_dir)
    if existing != cfg:
        raise ConfigError(f"{run_dir} already holds a different run than the sweep's (other "
                          "seeds, steps or parameters); choose another --output")
    summary = read_summary(run_dir) or {}
    if summary.get("complete"):
        return "complete", cfg.algo.num_updates
    if early_stop and read_decision(run_dir) is not None and isinstance(summary.get("updates"), int):
        return "decided", summary["updates"]  # committed results keep no checkpoint
    if (run_dir / "checkpoint.json").is_file():
        return "resume", int(read_checkpoint_meta(run_dir, cfg)["update"])
    return "new", 0


def plan(sweep: Sweep, output: Path, seeds=None, total_steps=None, quick: bool = False,
         early_stop: bool = True, all_runs: bool = False):
    """The sweep's runs with their status, and the programs to train: lists of runs that share
    a compiled program (same :func:`~wavefront_rl.runs.trainer.program_key` and update).

    ``early_stop``: runs with a recorded early verdict count as finished (``"decided"``) when
    the sweep has an early-stop rule. Unless ``all_runs`` (or ``quick``), a sweep with a
    ``select`` trains only the runs it selects now; the others are ``"waiting"``.
    """
    from .trainer import program_key

    early_stop = early_stop and sweep.early_stop is not None
    selected = None if (all_runs or quick or sweep.select is None) else sweep.select(output)
    planned = []
    for r in sweep.runs:
        cfg = r.resolve(seeds, total_steps, sweep.quick if quick else None)
        run_dir = Path(output) / r.name
        status, update = run_status(cfg, run_dir, early_stop)
        if status not in FINISHED and selected is not None and r.name not in selected:
            status = "waiting"
        planned.append(PlannedRun(r, cfg, run_dir, status, update))
    groups: dict = {}
    for p in planned:
        if p.status not in FINISHED + ("waiting",):
            groups.setdefault((program_key(p.cfg), p.update), []).append(p)
    return planned, list(groups.values())


def describe(sweep: Sweep) -> str:
    """A few lines on a sweep: its runs and what they change."""
    where = f" ({sweep.section})" if sweep.section else ""
    lines = [f"{sweep.name}{where}: {sweep.description}"]
    for r in sweep.runs:
        agent = f"{r.agent.upper()} " if r.agent else ""
        lines.append(f"  {r.name:28s} seeds {','.join(map(str, r.seeds)):10s} "
                     f"{r.total_steps / 1e6:g} M steps  {agent}"
                     f"{' '.join(r.overrides) or '(reference)'}")
    if sweep.analyses:
        lines.append(f"  analyses: {', '.join(sweep.analyses)}")
    return "\n".join(lines)


def run_sweep(sweep: Sweep, output: Path | str = "results", seeds=None, total_steps=None,
              quick: bool = False, executor: str = "local", address: Optional[str] = None,
              progress: bool = True, analyse: Optional[Callable] = None,
              stop_at_steps: Optional[int] = None, early_stop: bool = True,
              all_runs: bool = False) -> list[PlannedRun]:
    """Train every run of the sweep not yet finished, then its analyses; returns the plan.

    ``executor="local"`` trains the programs one after the other in this process; ``"ray"``
    sends each program to a Ray cluster (:mod:`wavefront_rl.runs.executors`). ``stop_at_steps``: stop every run there
    (resumable, its learning-rate schedule still that of its full length), to train a sweep
    in chunks. ``early_stop``: when the sweep has an early-stop rule, train in chunks of its
    ``chunk_steps`` and stop each run once its verdict is clear
    (:mod:`wavefront_rl.runs.early_stop`); ``False`` trains every run to its end,
    decided ones included. ``all_runs``: train every run, not only those the sweep's
    ``select`` asks for (which it asks again after each chunk). ``analyse(sweep, output,
    quick)``: the evaluations to run after the trainings (``None``: none). Raises :class:`SweepInterrupted` when a training was
    interrupted (Ctrl-C, SIGTERM): running the sweep again resumes it.
    """
    output = Path(output)
    rule = sweep.early_stop if early_stop else None
    planned, programs = plan(sweep, output, seeds, total_steps, quick, early_stop, all_runs)
    count = {s: sum(p.status == s for p in planned) for s in FINISHED + ("waiting",)}
    print(f"sweep {sweep.name}: {len(planned)} runs, {count['complete']} complete, "
          + (f"{count['decided']} decided early, " if rule is not None else "")
          + (f"{count['waiting']} not needed yet, " if count["waiting"] else "")
          + f"{len(planned) - sum(count.values())} to train in {len(programs)} program(s) -> {output}",
          file=sys.stderr)
    if rule is None and sweep.early_stop is not None:
        # a decided run keeps no checkpoint once committed: without one it cannot resume
        for p in planned:
            if p.status == "new" and read_decision(p.run_dir) is not None:
                print(f"sweep {sweep.name}: {p.run.name} was stopped early and has no checkpoint; "
                      "--no-early-stop trains it again from update 0", file=sys.stderr)
    t0 = time.perf_counter()
    from .executors import run_programs

    while programs:
        targets = []
        for prog in programs:  # each program to its next check, then decide what is clear
            target = stop_at_steps
            if rule is not None:
                check = rule.next_check(min(p.timesteps for p in prog))
                target = check if target is None else min(target, check)
            targets.append(target)
        before = sorted((p.run.name, p.update) for prog in programs for p in prog)
        again = (f"run it again to resume: wavefront-rl sweep {sweep.name}"
                 + (" --quick" if quick else "") + f" --output {output}")
        try:
            summaries = run_programs([[(p.cfg, p.run_dir) for p in prog] for prog in programs],
                                     executor=executor, address=address, progress=progress,
                                     stop_at_steps=targets)
        except KeyboardInterrupt:  # a second signal: stopped now, the last updates kept
            print(f"sweep {sweep.name}: interrupted; {again}", file=sys.stderr, flush=True)
            raise
        stop = signals.current()  # a signal while the last program was saving its results
        if (any(s.get("interrupted") for prog in summaries for s in prog)
                or (stop is not None and stop.requested.is_set())):
            print(f"sweep {sweep.name}: interrupted; {again}", file=sys.stderr)
            raise SweepInterrupted(f"sweep {sweep.name} interrupted; {again}")
        if rule is not None:
            for prog in programs:
                for p in prog:
                    decision = check_run(p.run_dir, rule)
                    if decision is not None:
                        print(f"sweep {sweep.name}: {p.run.name} stopped early, "
                              f"{decision['verdict']} at {decision['timesteps'] / 1e6:g} M steps "
                              f"(SR {decision['strehl_avg']:.4f})", file=sys.stderr)
        if stop_at_steps is not None and all(t is not None and t >= stop_at_steps for t in targets):
            break  # the requested chunk is done
        planned, programs = plan(sweep, output, seeds, total_steps, quick, early_stop, all_runs)
        if sorted((p.run.name, p.update) for prog in programs for p in prog) == before:
            break  # no progress: the runs stopped on an error
    if analyse is not None:
        analyse(sweep, output, quick)
    print(f"sweep {sweep.name}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return plan(sweep, output, seeds, total_steps, quick, early_stop, all_runs)[0]
