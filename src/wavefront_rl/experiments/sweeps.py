"""The paper's experiments as named sweeps: which runs, how they batch, and running them.

A sweep is a list of runs, each a named configuration (a shipped config plus ``key=value``
changes, as ``wavefront-rl train --set``) with its seeds and length, trained into
``OUTPUT/RUN_NAME/`` (default ``results/RUN_NAME/``; a run shared by several sweeps, such as
``reference``, is trained once). Runs that differ only in numbers the trainer traces
(:func:`wavefront_rl.experiments.run.program_key`: SNR, RMS, episode length, action scale,
learning rate...) train side by side in one compiled program; the others get a program each.

``wavefront-rl sweep NAME`` skips the runs already complete, resumes interrupted ones and trains
the rest; ``--quick`` is a minutes-long profile of the same sweep (tiny PPO buffers, one seed,
a few updates, small analyses) for smoke tests. After the trainings, a sweep's analyses (the
evaluations its figures need beyond the learning curves) are written to
``OUTPUT/sweeps/NAME/`` (:mod:`wavefront_rl.experiments.analyses`).

The sweeps (paper section in brackets):

* ``reference`` (5.1): the control case, 5 seeds; ``no_lr_decay``: a constant learning rate.
* ``episode_length`` (5.2): lengths 1 to 5; ``small_aberrations``: lambda/10 with length 1; each
  agent then run for 6 steps (analysis ``longer_episodes``, beyond the paper).
* ``pv_table`` (table of 5.2): RMS 35-195 nm (each step one more 2 pi "wrapping" of the
  maximum peak-to-valley) times episode lengths 1 to 10, one seed per cell.
* ``n_modes`` (5.3): 10, 21, 36 modes at length 4; 36 modes at lengths 4 to 10; each agent
  then run for 12 steps (analysis ``longer_episodes``, beyond the paper).
* ``rms_generalisation`` (5.4): agents trained at lambda/4 (DM scale covering lambda/3),
  lambda/6 and lambda/3 (DM scale covering lambda/2), tested at five RMS values.
* ``snr`` (5.5): training at SNR 10 to 1000 and noise-free; an agent with the SNR drawn per
  episode (log-uniform 10-1000); agents tested over a range of SNRs; each agent then run for
  8 steps at its own SNR (analysis ``longer_episodes``, beyond the paper).
* ``uncontrolled_modes`` (5.6): 27 aberrated modes, 21 controlled.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from ..env.params import EnvParams
from .config import ConfigError, RunConfig, read_config_file, resolve
from .early_stop import EarlyStopRule

#: Steps of a full training (paper).
FULL_STEPS = 10_000_000
#: The ``--quick`` profile: tiny PPO buffers and two updates per run, one seed.
QUICK_PPO = ("ppo.num_envs=8", "ppo.num_steps=4", "ppo.minibatch_size=16", "ppo.n_epochs=1")
QUICK_STEPS = 64
QUICK_SEEDS = (0,)

#: DM action scale (nm per unit) that covers screens of a given RMS: the largest per-mode bound
#: of the aberration law at that RMS (what the paper widens for section 5.4).
def covering_action_scale_nm(rms_nm: float) -> float:
    """The action scale whose range covers every mode of screens drawn at ``rms_nm`` (nm)."""
    return EnvParams(rms_nm=rms_nm).resolved_action_scale_nm


LAMBDA_NM = 500.0
#: RMS values of the episode-length table: each step raises the largest peak-to-valley of the
#: phase by one wave (2 pi). Over 10^6 screens the largest peak-to-valley grows as 1.0115 waves
#: per 40 nm (``analyses.pv_wrappings``; 3.16 waves at 125 nm), so 35 + 40 k nm puts it at
#: 0.89, 1.90, 2.91, 3.92, 4.93 waves: safely inside one "wrapping" each (a grid on multiples
#: of 40 nm would sit on the wrapping boundaries, decided by 1-2 screens in a million).
PV_TABLE_RMS_NM = (35.0, 75.0, 115.0, 155.0, 195.0)
PV_TABLE_LENGTHS = tuple(range(1, 11))
#: The paper's rule for each row of :data:`PV_TABLE_RMS_NM`: the wrappings of the largest
#: peak-to-valley over 10^6 screens, plus one (``results/sweeps/pv_table/pv_wrappings.json``:
#: 0.89, 1.90, 2.91, 3.92 and 4.93 waves; ``tests/test_early_stop.py`` pins it to that file).
PV_TABLE_RULE_LENGTHS = (1, 2, 3, 4, 5)
#: Test RMS values of section 5.4: lambda/8 to lambda/3.
RMS_TEST_NM = (LAMBDA_NM / 8, LAMBDA_NM / 6, LAMBDA_NM / 5, LAMBDA_NM / 4, LAMBDA_NM / 3)
#: Test SNRs of section 5.5.
SNR_TEST = (3.0, 5.0, 10.0, 20.0, 30.0, 50.0, 100.0, 300.0, 1000.0)


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One training of a sweep: ``config`` plus ``overrides``, trained into ``OUTPUT/name``."""

    name: str
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0, 1)
    total_steps: int = FULL_STEPS
    config: str = "reference"
    label: str = ""

    def resolve(self, seeds=None, total_steps=None, quick: bool = False) -> RunConfig:
        """The run's :class:`RunConfig` (``quick``: the quick profile's)."""
        overrides = list(self.overrides) + (list(QUICK_PPO) if quick else [])
        if quick:
            seeds, total_steps = seeds or QUICK_SEEDS, total_steps or QUICK_STEPS
        return resolve(read_config_file(self.config), overrides,
                       seeds=list(seeds or self.seeds), total_steps=total_steps or self.total_steps)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A named experiment: its runs, the paper section, and the analyses run after them."""

    name: str
    section: str
    description: str
    runs: tuple[SweepRun, ...]
    analyses: tuple[str, ...] = ()
    #: Stop a run once its verdict is clear (:mod:`wavefront_rl.experiments.early_stop`);
    #: ``None``: every run trains to its end.
    early_stop: Optional[EarlyStopRule] = None
    #: ``select(output) -> set of run names | None``: the runs to train now, from what
    #: ``output`` holds (the runs deciding the sweep's claims first; ``None``: every run);
    #: ``select=None``: every run at once.
    select: Optional[Callable] = None


def _length_runs(prefix: str, lengths, extra=(), seeds=(0, 1), same_as=None):
    runs = []
    for n in lengths:
        if same_as is not None and n in same_as:
            runs.append(same_as[n])
            continue
        runs.append(SweepRun(f"{prefix}{n}", tuple(extra) + (f"episode_length={n}",), seeds,
                             label=f"{n} step{'s' if n > 1 else ''}/episode"))
    return runs


REFERENCE = SweepRun("reference", (), (0, 1, 2, 3, 4), label="reference (lr decay)")
N_MODES_36 = SweepRun("n_modes_36", ("n_modes=36", "n_actuators=36"), label="36 modes, 4 steps")


def pv_cell_name(rms_nm: float, length: int) -> str:
    """Run name of a ``pv_table`` cell: ``pv_rms{rms:g}_length{length}``."""
    return f"pv_rms{rms_nm:g}_length{length}"


def _pv_cells():
    runs = []
    for rms in PV_TABLE_RMS_NM:
        for n in PV_TABLE_LENGTHS:
            runs.append(SweepRun(pv_cell_name(rms, n),
                                 (f"rms_nm={rms}", f"episode_length={n}"), (0,),
                                 label=f"{rms:g} nm, {n} steps"))
    return tuple(runs)


def table_boundary(verdicts: dict, lengths=PV_TABLE_LENGTHS) -> tuple[Optional[int], str]:
    """The shortest OK episode length of one row of the table, from the verdicts known.

    ``verdicts``: ``{length: "OK" | "X"}`` of the decided cells. A longer episode is taken to
    do no worse than a shorter one (the paper's untested "likely" cells make the same
    assumption), so the row's answer is known once some length is OK and the next shorter one
    is X (or is the first length). Returns ``(length, status)``: ``"found"`` with that length;
    ``"none"`` (``None``) when the longest length is X; ``"not monotone"`` (the shortest OK)
    when a longer length failed where a shorter one worked; ``"open"`` (``None``) otherwise.
    """
    ok = sorted(n for n, v in verdicts.items() if v == "OK")
    x = sorted(n for n, v in verdicts.items() if v == "X")
    if ok and x and max(x) > min(ok):
        return min(ok), "not monotone"
    if ok and (min(ok) == lengths[0] or (min(ok) - 1) in x):
        return min(ok), "found"
    if x and max(x) == lengths[-1]:
        return None, "none"
    return None, "open"


def boundary_lengths(verdicts: dict, rule_length: int, lengths=PV_TABLE_LENGTHS) -> set:
    """Episode lengths of one table row to train now to find its boundary
    (:func:`table_boundary`): the paper's rule's length and the one below it first; then,
    one length at a time, below the shortest OK or above the longest X; none once the row's
    answer is known. Cells still training stay in the set."""
    ok = [n for n, v in verdicts.items() if v == "OK"]
    x = [n for n, v in verdicts.items() if v == "X"]
    if table_boundary(verdicts, lengths)[1] != "open":
        return set()
    if not ok and not x:
        wanted = {rule_length - 1, rule_length}
    elif ok:
        wanted = {min(ok) - 1}
    else:
        wanted = {max(x) + 1}
    return {n for n in wanted if n in lengths}


def pv_cells_to_train(output) -> set:
    """Names of the ``pv_table`` cells its boundary search needs now, from the verdicts in
    ``output`` (:func:`~wavefront_rl.experiments.early_stop.run_verdict`)."""
    from .early_stop import run_verdict

    names = set()
    for rms, rule in zip(PV_TABLE_RMS_NM, PV_TABLE_RULE_LENGTHS):
        verdicts = {n: v for n in PV_TABLE_LENGTHS
                    if (v := run_verdict(Path(output) / pv_cell_name(rms, n))) is not None}
        names |= {pv_cell_name(rms, n) for n in boundary_lengths(verdicts, rule)}
    return names


def _complete(run_dir: Path) -> bool:
    from .figures import load_json

    return (load_json(run_dir / "summary.json") or {}).get("complete") is True


def in_stages(*stages) -> Callable:
    """A ``select`` that trains a sweep in stages: the runs of the first stage (a tuple of run
    names) not all complete in ``output``, then the next; every run once they all are. The
    runs a sweep's claims rest on go first, the rest of its figure after."""
    def select(output) -> Optional[set]:
        for stage in stages:
            if not all(_complete(Path(output) / name) for name in stage):
                return set(stage)
        return None
    return select


SWEEPS: dict[str, Sweep] = {s.name: s for s in (
    Sweep("reference", "5.1", "Control case (21 modes, lambda/4, SNR 100, 4 steps), 5 seeds, "
          "and the same with a constant learning rate (paper: unstable after about 2 M steps).",
          (REFERENCE, SweepRun("no_lr_decay", ("lr_schedule=constant",), label="constant lr"))),
    Sweep("episode_length", "5.2", "Episode lengths 1 to 5, everything else nominal; and "
          "lambda/10 (50 nm) aberrations with one step per episode.",
          tuple(_length_runs("episode_length_", range(1, 6), same_as={4: REFERENCE}))
          + (SweepRun("small_aberrations", ("rms_nm=50.0", "episode_length=1"),
                      label="50 nm, 1 step/episode"),),
          analyses=("longer_episodes",)),
    Sweep("pv_table", "5.2 (table)", "RMS values raising the maximum peak-to-valley of the "
          "phase by about 2 pi each, times episode lengths 1 to 10, one seed per cell; a cell is "
          "OK when its final mean SR exceeds 0.95. Compared with the paper's rule (minimum "
          "length = wrappings of the maximum peak-to-valley + 1). Each row trains the rule's "
          "length and the one below first, then one length at a time until its shortest OK "
          "length is found (--all-runs: every cell); a cell stops once its verdict is clear "
          "(early_stop.py; --no-early-stop: every cell to its end).",
          _pv_cells(), analyses=("pv_wrappings",), early_stop=EarlyStopRule(),
          select=pv_cells_to_train),
    Sweep("n_modes", "5.3", "10, 21 and 36 modes at 4 steps per episode; 36 modes at 4 to 10 "
          "steps. The 36-mode runs at 4 and 10 steps (the claims) train first, then lengths "
          "5-9 (--all-runs: together).",
          (SweepRun("n_modes_10", ("n_modes=10", "n_actuators=10"), label="10 modes"),
           REFERENCE, N_MODES_36)
          + tuple(SweepRun(f"n_modes_36_length_{n}",
                           ("n_modes=36", "n_actuators=36", f"episode_length={n}"),
                           label=f"36 modes, {n} steps") for n in range(5, 11)),
          analyses=("longer_episodes",),
          select=in_stages(("n_modes_10", "reference", "n_modes_36", "n_modes_36_length_10"))),
    Sweep("rms_generalisation", "5.4", "Agents trained at lambda/4 (DM scale covering lambda/3), "
          "lambda/6 and lambda/3 (DM scale covering lambda/2), each tested on 1000 screens at "
          "each of five RMS values from lambda/8 to lambda/3.",
          (SweepRun("wide_action_scale",
                    (f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 3)!r}",),
                    label="trained at lambda/4"),
           SweepRun("rms_lambda6", (f"rms_nm={LAMBDA_NM / 6!r}",
                                    f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 2)!r}"),
                    label="trained at lambda/6"),
           SweepRun("rms_lambda3", (f"rms_nm={LAMBDA_NM / 3!r}",
                                    f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 2)!r}"),
                    label="trained at lambda/3")),
          analyses=("rms_generalisation",)),
    Sweep("snr", "5.5", "Training at SNR 10, 30, 100, 300, 1000 and noise-free (Strehl read "
          "before the noise); an agent with the SNR drawn per episode, log-uniform over "
          "10-1000; the agents trained at SNR 100, 10 and drawn tested over a range of SNRs, "
          "and the typical maximum pixel SNR before correction. SNR 10 (two claims) trains "
          "first, then the rest (--all-runs: together).",
          (SweepRun("snr_10", ("snr=10.0",), label="SNR 10"),
           SweepRun("snr_30", ("snr=30.0",), label="SNR 30"),
           REFERENCE,
           SweepRun("snr_300", ("snr=300.0",), label="SNR 300"),
           SweepRun("snr_1000", ("snr=1000.0",), label="SNR 1000"),
           SweepRun("snr_none", ("snr=none",), label="noise-free"),
           SweepRun("snr_drawn", ("snr=10.0", "snr_max=1000.0"), label="SNR drawn in 10-1000")),
          analyses=("pixel_snr", "snr_generalisation", "longer_episodes"),
          select=in_stages(("reference", "snr_10"))),
    Sweep("uncontrolled_modes", "5.6", "27 aberrated modes, 21 controlled, the first 21 at 125 "
          "nm (about 135 nm in all), against the limit of the benchmark screens with their first "
          "21 modes removed (paper: median 0.72).",
          (SweepRun("uncontrolled_modes", ("n_modes=27", "n_actuators=21"),
                    label="27 modes, 21 controlled"),),
          analyses=("uncontrolled_limit", "longer_episodes")),
)}


def get_sweep(name: str) -> Sweep:
    if name not in SWEEPS:
        raise ConfigError(f"unknown sweep {name!r}; sweeps: {', '.join(SWEEPS)}")
    return SWEEPS[name]


# ------------------------------------------------------------------------------------------------
# Planning: which runs are done, which resume, which programs to compile
# ------------------------------------------------------------------------------------------------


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
    from . import run as run_mod
    from .early_stop import read_decision

    if not (run_dir / "config.toml").is_file():
        if run_dir.exists() and any(run_dir.iterdir()):
            raise ConfigError(f"{run_dir} is not empty and holds no wavefront-rl run")
        return "new", 0
    existing = run_mod.load_run_config(run_dir)
    if existing != cfg:
        raise ConfigError(f"{run_dir} already holds a different run than the sweep's (other "
                          "seeds, steps or parameters); choose another --output")
    summary_path = run_dir / "summary.json"
    summary = {}
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except json.JSONDecodeError:
            summary = {}
        if summary.get("complete"):
            return "complete", cfg.algo.num_updates
    if early_stop and read_decision(run_dir) is not None and isinstance(summary.get("updates"), int):
        return "decided", summary["updates"]  # committed results keep no checkpoint
    if (run_dir / "checkpoint.json").is_file():
        return "resume", int(run_mod.read_checkpoint_meta(run_dir, cfg)["update"])
    return "new", 0


def plan(sweep: Sweep, output: Path, seeds=None, total_steps=None, quick: bool = False,
         early_stop: bool = True, all_runs: bool = False):
    """The sweep's runs with their status, and the programs to train: lists of runs that share
    a compiled program (same :func:`~wavefront_rl.experiments.run.program_key` and update).

    ``early_stop``: runs with a recorded early verdict count as finished (``"decided"``) when
    the sweep has an early-stop rule. Unless ``all_runs`` (or ``quick``), a sweep with a
    ``select`` trains only the runs it selects now; the others are ``"waiting"``.
    """
    from .run import program_key

    early_stop = early_stop and sweep.early_stop is not None
    selected = None if (all_runs or quick or sweep.select is None) else sweep.select(output)
    planned = []
    for r in sweep.runs:
        cfg = r.resolve(seeds, total_steps, quick)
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
    lines = [f"{sweep.name} (paper {sweep.section}): {sweep.description}"]
    for r in sweep.runs:
        lines.append(f"  {r.name:28s} seeds {','.join(map(str, r.seeds)):10s} "
                     f"{r.total_steps / 1e6:g} M steps  {' '.join(r.overrides) or '(reference)'}")
    if sweep.analyses:
        lines.append(f"  analyses: {', '.join(sweep.analyses)}")
    return "\n".join(lines)


def run_sweep(name, output: Path | str = "results", seeds=None, total_steps=None,
              quick: bool = False, executor: str = "local", address: Optional[str] = None,
              progress: bool = True, analyses: bool = True,
              stop_at_steps: Optional[int] = None, early_stop: bool = True,
              all_runs: bool = False) -> list[PlannedRun]:
    """Train every run of the sweep not yet finished, then its analyses; returns the plan.

    ``name``: a sweep name or a :class:`Sweep`. ``executor="local"`` trains the programs one
    after the other in this process; ``"ray"`` sends each program to a Ray cluster
    (:mod:`wavefront_rl.experiments.executors`). ``stop_at_steps``: stop every run there
    (resumable, its learning-rate schedule still that of its full length), to train a sweep
    in chunks. ``early_stop``: when the sweep has an early-stop rule, train in chunks of its
    ``chunk_steps`` and stop each run once its verdict is clear
    (:mod:`wavefront_rl.experiments.early_stop`); ``False`` trains every run to its end,
    decided ones included. ``all_runs``: train every run, not only those the sweep's
    ``select`` asks for (which it asks again after each chunk).
    """
    from .early_stop import check_run

    sweep = name if isinstance(name, Sweep) else get_sweep(name)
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
        from .early_stop import read_decision

        # a decided run keeps no checkpoint once committed: without one it cannot resume
        for p in planned:
            if p.status == "new" and read_decision(p.run_dir) is not None:
                print(f"sweep {sweep.name}: {p.run.name} was stopped early and has no checkpoint; "
                      "--no-early-stop trains it again from update 0", file=sys.stderr)
    t0 = time.perf_counter()
    while programs:
        from .executors import run_programs

        targets = []
        for prog in programs:  # each program to its next check, then decide what is clear
            target = stop_at_steps
            if rule is not None:
                check = rule.next_check(min(p.timesteps for p in prog))
                target = check if target is None else min(target, check)
            targets.append(target)
        before = sorted((p.run.name, p.update) for prog in programs for p in prog)
        summaries = run_programs([[(p.cfg, p.run_dir) for p in prog] for prog in programs],
                                 executor=executor, address=address, progress=progress,
                                 stop_at_steps=targets)
        if any(s.get("interrupted") for prog in summaries for s in prog):
            print(f"sweep {sweep.name}: interrupted; run it again to resume", file=sys.stderr)
            return plan(sweep, output, seeds, total_steps, quick, early_stop, all_runs)[0]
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
    if analyses and sweep.analyses:
        from .analyses import run_analyses

        run_analyses(sweep, output, quick=quick)
    print(f"sweep {sweep.name}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return plan(sweep, output, seeds, total_steps, quick, early_stop, all_runs)[0]
