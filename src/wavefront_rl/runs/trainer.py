"""Training runs: train (or resume) one or several run directories in one compiled program.

:func:`train_run` trains one run directory (:mod:`wavefront_rl.runs.rundir`), :func:`train_runs`
several that share a compiled program (:func:`program_key`: they differ only in numbers the
program traces). Each update's metrics are appended to ``metrics.csv``; checkpoints are written
every ``checkpoint_every`` updates, every minute and on interruption
(:mod:`wavefront_rl.runs.checkpoint`); at the end the policy, the summary and the learning curve.

``--resume DIR`` reloads the checkpoint and continues; rows of ``metrics.csv`` written after it
are dropped first, so the file is the same as an uninterrupted run's (except wall time), and the
final parameters are bitwise identical on the same machine (same compiled program, same inputs).

Signals (:mod:`wavefront_rl.runs.signals`). The compiled updates run in a worker thread, and a
thread of their own receives Ctrl-C and SIGTERM, so that each is acknowledged at once, even
during a long update or XLA's compilation. The first SIGINT stops the training after the update
in hand (its checkpoint, policy and summary written); the first SIGTERM too when that update
ends within :data:`~wavefront_rl.runs.signals.GRACE_S`, else at that time without it; a second
signal stops now. Stopping now keeps the last completed update (the one in flight is abandoned
on its thread) and raises :class:`StoppedNow`.
"""

from __future__ import annotations

import contextlib
import csv
import os
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np

from ..env.benchmark import benchmark_evaluator
from .checkpoint import CHECKPOINT_SECONDS, load_checkpoint, read_checkpoint_meta, save_checkpoint, save_policy
from .config import ConfigError, RunConfig
from .memory import check_memory
from .plots import plot_learning_curve
from . import signals
from .rundir import (TrainingDiverged, csv_columns, metrics_rows, read_metrics, training_lock,
                     write_summary)


class StoppedNow(KeyboardInterrupt):
    """A second Ctrl-C / SIGTERM: the training stopped at once, keeping its last completed update
    (checkpoint, policy and summary written). A ``KeyboardInterrupt``, so that callers that do
    not handle it stop as on Ctrl-C."""


def init_state(cfg: RunConfig):
    """A fresh train state of a run, scored on the benchmark after every update."""
    agent = cfg.agent
    return agent.init(list(cfg.seeds), cfg.env, cfg.algo,
                      evaluate=benchmark_evaluator(agent.policy_function(cfg.algo), cfg.env.canonical()))


class _TensorBoard:
    """One TensorBoard writer per seed under ``run_dir/tensorboard``."""

    def __init__(self, run_dir: Path, seeds, columns: tuple, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.SCALARS = tuple(c for c in columns if c not in ("update", "seed", "timesteps", "wall_s"))
        self.writers = [SummaryWriter(str(run_dir / "tensorboard" / f"seed_{s}"), purge_step=purge_step)
                        for s in seeds]

    def write(self, rows: list[dict]) -> None:
        for w, row in zip(self.writers, rows):
            for k in self.SCALARS:
                w.add_scalar(k, float(row[k]), int(row["timesteps"]))
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


def train_run(cfg: RunConfig, run_dir: Path, resume: bool = False, checkpoint_every: int | None = None,
              progress: bool = True, max_updates: int | None = None,
              tensorboard: bool | None = None, stop_at_timesteps: int | None = None,
              resume_hint: bool = True) -> dict:
    """Train (or resume) a run in ``run_dir``; returns the summary dictionary.

    ``checkpoint_every``: updates between checkpoints (default 25; on resume, the run's own
    value); a checkpoint is also written every :data:`CHECKPOINT_SECONDS`, at the end and on
    Ctrl-C / SIGTERM. ``max_updates`` stops after that many updates in this call,
    ``stop_at_timesteps`` once the run has done that many steps per seed (rounded up to whole
    updates); either way the run stays resumable and its learning-rate schedule is still that
    of ``total_timesteps``. ``tensorboard``: also write TensorBoard scalars (default: only if
    ``run_dir/tensorboard`` exists, i.e. when resuming a run that logged them). Resuming a
    directory that has a configuration but no checkpoint yet (killed before its first one)
    starts it from update 0. ``resume_hint``: on interruption, print the ``train --resume``
    command that continues it (a sweep says instead that running it again resumes it).
    """
    return train_runs([(cfg, Path(run_dir))], resume, checkpoint_every, progress, max_updates,
                      tensorboard, stop_at_timesteps, resume_hint)[0]


def program_key(cfg: RunConfig) -> tuple:
    """Runs with equal keys can train side by side in one compiled program (:func:`train_runs`):
    they differ only in numbers the program traces (SNR, RMS, episode length, learning rate...)."""
    return (cfg.env.structure_key, cfg.agent, cfg.algo.structure_key)


def _concat_states(template, states: list):
    """The leaves of per-run states joined along the member axis, in ``template``'s structure."""
    leaves = [jax.tree.leaves(s) for s in states]
    joined = [np.concatenate([np.asarray(x) for x in xs]) for xs in zip(*leaves)]
    return jax.tree.unflatten(jax.tree.structure(template), [jax.numpy.asarray(x) for x in joined])


def train_runs(runs: list, resume: bool = False, checkpoint_every: int | None = None,
               progress: bool = True, max_updates: int | None = None,
               tensorboard: bool | None = None, stop_at_timesteps: int | None = None,
               resume_hint: bool = True) -> list[dict]:
    """Train (or resume) several runs side by side in one compiled program.

    ``runs``: ``[(RunConfig, run_dir), ...]`` with equal :func:`program_key` (the same shapes
    and code; they may differ in the traced numbers and the seeds). Every run directory is
    exactly what :func:`train_run` of it alone writes (config, metrics, checkpoint of its own
    seeds, summary, curve), so each can later be resumed, evaluated or compared on its own; the
    numbers match a separate run to float rounding. Resumed runs must stand at the same update.
    The other arguments are :func:`train_run`'s; returns the summaries, in order.
    """
    runs = [(cfg, Path(d)) for cfg, d in runs]
    with training_lock([d for _, d in runs]):  # one process at a time in a run directory
        return _train_runs(runs, resume, checkpoint_every, progress, max_updates, tensorboard,
                           stop_at_timesteps, resume_hint)


def _train_runs(runs, resume, checkpoint_every, progress, max_updates, tensorboard,
                stop_at_timesteps, resume_hint) -> list[dict]:
    if not runs:
        raise ValueError("runs must name at least one run")
    keys = {program_key(cfg) for cfg, _ in runs}
    if len(keys) > 1:
        raise ConfigError("runs trained in one program must differ only in numeric parameters "
                          "(SNR, RMS, episode length, learning rate, ...)")
    if tensorboard is None:
        tensorboard = all((d / "tensorboard").is_dir() for _, d in runs)
    if tensorboard:
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            raise ConfigError("TensorBoard logging needs tensorboardX: "
                              "pip install 'wavefront-rl[tensorboard]'") from None
    cfg0 = runs[0][0]
    algo, agent, columns = cfg0.algo, cfg0.agent, csv_columns(cfg0)
    seeds = [s for cfg, _ in runs for s in cfg.seeds]
    bounds = np.cumsum([0] + [len(cfg.seeds) for cfg, _ in runs])
    check_memory(agent, [cfg.env for cfg, _ in runs for _ in cfg.seeds], algo)

    def run_slice(state, i):
        return jax.tree.map(lambda x: x[bounds[i]:bounds[i + 1]], state)

    has_ckpt = [(d / "checkpoint.msgpack").is_file() or (d / "checkpoint.json").is_file()
                for _, d in runs]
    resuming = resume and any(has_ckpt)
    if resuming:  # checked before the train state is built (seconds): a bad checkpoint fails at once
        if not all(has_ckpt):
            raise ConfigError("runs resumed together must all have a checkpoint")
        metas = [read_checkpoint_meta(d, cfg) for cfg, d in runs]
        if len({m["update"] for m in metas}) > 1:
            raise ConfigError("runs resumed together must stand at the same update; got "
                              + ", ".join(f"{d}: {m['update']}" for (_, d), m in zip(runs, metas)))
    # built on the numbers' placeholders: the member's own numbers are traced in
    evaluate = benchmark_evaluator(agent.policy_function(algo), cfg0.env.canonical())
    fresh = agent.init(seeds, [cfg.env for cfg, _ in runs for _ in cfg.seeds],
                       [cfg.algo for cfg, _ in runs for _ in cfg.seeds], evaluate=evaluate)
    if resuming:
        if checkpoint_every is None:
            checkpoint_every = metas[0].get("checkpoint_every")
        if len(runs) == 1:
            # one run: its checkpoint is the whole state. Joining slices would hold the fresh
            # state, its slice, the file's bytes, the restored arrays and their join at once,
            # five copies of an off-policy replay buffer (3.4 GB each at 64 px: out of memory)
            cfg, d = runs[0]
            state = jax.tree.map(jax.numpy.asarray, load_checkpoint(d, cfg, fresh))
        else:
            state = _concat_states(fresh, [load_checkpoint(d, cfg, run_slice(fresh, i))
                                           for i, (cfg, d) in enumerate(runs)])
        del fresh
        done = int(np.asarray(state.update).max())
        rows_of = [[r for r in read_metrics(d) if int(r["update"]) <= done] for _, d in runs]
        wall0 = max((float(rows[-1]["wall_s"]) for rows in rows_of if rows), default=0.0)
    else:
        if resume:
            print(", ".join(str(d) for _, d in runs) + " has no checkpoint yet: starting from update 0",
                  file=sys.stderr)
        state, done, rows_of, wall0 = fresh, 0, [[] for _ in runs], 0.0
    checkpoint_every = 25 if checkpoint_every is None else checkpoint_every
    if not (isinstance(checkpoint_every, int) and checkpoint_every >= 1):
        raise ConfigError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
    stop = signals.current()
    for (_, d), rows in zip(runs, rows_of):
        try:  # whole or not at all: an exit on a signal may come at any time
            with stop.writing() if stop is not None else contextlib.nullcontext():
                with open(d / "metrics.csv.tmp", "w", newline="") as f:
                    writer = csv.DictWriter(f, columns)
                    writer.writeheader()
                    writer.writerows(rows)
                os.replace(d / "metrics.csv.tmp", d / "metrics.csv")
        except OSError as e:
            raise ConfigError(f"cannot write {d / 'metrics.csv'}: {e.strerror or e}") from None
    total = algo.num_updates
    for cfg, d in runs:
        print(f"{d}: {cfg.agent.name.upper()}, {len(cfg.seeds)} seed(s), DM action scale {cfg.env.resolved_action_scale_nm:.4g} nm "
              f"per unit, Strehl {cfg.env.strehl_definition}, from update {done} of {total}", file=sys.stderr)
    if len(runs) > 1:
        print(f"{len(runs)} runs ({len(seeds)} members) in one program; traced numbers that differ: "
              f"{', '.join(state.swept) or 'none (seeds only)'}", file=sys.stderr)
    todo = total - done if max_updates is None else min(total - done, max_updates)
    if stop_at_timesteps is not None:
        todo = min(todo, max(-(-stop_at_timesteps // algo.batch_size) - done, 0))
    loop = _TrainingLoop(runs, state, done, wall0, columns, bounds, checkpoint_every, total,
                         algo, progress, tensorboard, run_slice, resume_hint)
    return loop.run(agent, todo)


class _TrainingLoop:
    """The host side of :func:`train_runs` once its state is built: the updates in a worker
    thread, their metrics and checkpoints written by its callback, the signals handled by the
    main thread, the results saved once the updates stop (see the module docstring)."""

    def __init__(self, runs, state, done, wall0, columns, bounds, checkpoint_every, total, algo,
                 progress, tensorboard, run_slice, resume_hint=True):
        self.runs, self.columns, self.bounds = runs, columns, bounds
        self.checkpoint_every, self.total, self.algo = checkpoint_every, total, algo
        self.progress, self.run_slice, self.wall0 = progress, run_slice, wall0
        self.tensorboard, self.done, self.resume_hint = tensorboard, done, resume_hint
        # "on_disk": the update the checkpoints hold (update 0 needs none: a resume without a
        # checkpoint starts from the same initial state)
        self.last = {"state": state, "update": done, "saved_at": time.perf_counter(),
                     "on_disk": done}
        self.stop = signals.Stop()   # the signals received (replaced by the listener's in run)
        self.abandoned = False       # a second signal: the worker's results are no longer used
        self.lock = threading.Lock()  # the worker's writes against the main thread's final save
        self.bar = None
        self.tbs = []
        self.csv_files, self.writers = [], []
        self.t_start = time.perf_counter()

    def save_all(self, state) -> None:
        for i, (cfg, d) in enumerate(self.runs):
            save_checkpoint(d, self.run_slice(state, i), cfg, self.checkpoint_every)
        self.last["on_disk"] = int(np.asarray(state.update).max())

    def on_update(self, state, metrics):
        """The worker's callback after each update: rows, TensorBoard, checkpoints, progress."""
        with self.lock:
            if self.abandoned:
                return False
            u = int(np.asarray(state.update).max())
            wall = self.wall0 + time.perf_counter() - self.t_start
            for i, (cfg, _) in enumerate(self.runs):
                b0, b1 = self.bounds[i], self.bounds[i + 1]
                part = {k: np.asarray(v)[b0:b1] for k, v in metrics.items()}
                rows = metrics_rows(part, cfg.seeds, u, wall, self.columns)
                self.writers[i].writerows(rows)
                self.csv_files[i].flush()
                if self.tbs:
                    self.tbs[i].write(rows)
            self.last.update(state=state, update=u)
            self.stop.last_update = u
            if (u % self.checkpoint_every == 0 or u == self.total
                    or time.perf_counter() - self.last["saved_at"] >= CHECKPOINT_SECONDS):
                self.save_all(state)
                self.last["saved_at"] = time.perf_counter()
            if self.progress:
                self._progress(u, metrics)
        if self.stop.requested.is_set():
            return False  # Ctrl-C or SIGTERM: stop here (the update dispatched ahead is dropped)

    def _progress(self, u, metrics):
        algo = self.algo
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=algo.total_timesteps,
                            initial=min((u - 1) * algo.batch_size, algo.total_timesteps),
                            unit="step", unit_scale=True, dynamic_ncols=True, desc="train")
        self.bar.update(min(algo.batch_size, algo.total_timesteps - self.bar.n))
        self.bar.set_postfix(SR=f"{np.mean(metrics['bench_strehl_mean']):.4f}")

    def _work(self, agent, todo, outcome):
        try:
            agent.train(self.last["state"], num_updates=todo, callback=self.on_update)
        except BaseException as e:  # handed to the main thread
            outcome["error"] = e

    def run(self, agent, todo) -> list[dict]:
        with signals.listening() as stop:
            if stop is not None:  # else not the main thread, and no listener: no signals
                self.stop = stop
            return self._run(agent, todo)

    def _run(self, agent, todo) -> list[dict]:
        stop, runs = self.stop, self.runs
        stop.last_update = self.done
        stop.set_phase("training")
        self.csv_files = [open(d / "metrics.csv", "a", newline="") for _, d in runs]
        self.writers = [csv.DictWriter(f, self.columns) for f in self.csv_files]
        interrupted, stopped_now, failure = False, False, None
        if self.progress:
            # the first update includes XLA's compilation: say so, and start the bar (and its
            # rate estimate) only when it has arrived
            print("compiling the training program (first update)...", file=sys.stderr, flush=True)
        outcome = {}
        try:
            if self.tensorboard:  # events after the checkpoint are purged, like the CSV rows
                purge = self.done * self.algo.batch_size + 1 if self.done else None
                self.tbs = [_TensorBoard(d, cfg.seeds, purge_step=purge, columns=self.columns)
                            for cfg, d in runs]
            # The updates run in a daemon thread; the main thread waits in short joins and
            # stops at once when a signal asks it to (the update in flight is then abandoned).
            if not stop.requested.is_set():  # a signal before the training: no update at all
                worker = threading.Thread(target=self._work, args=(agent, todo, outcome),
                                          name="wavefront-rl-training", daemon=True)
                worker.start()
                while worker.is_alive():
                    worker.join(0.1)
                    if stop.now.is_set():
                        raise StoppedNow()
            if isinstance(outcome.get("error"), TrainingDiverged):
                failure = outcome["error"]
            elif "error" in outcome:
                raise outcome["error"]
            interrupted = stop.requested.is_set()
        except StoppedNow:
            interrupted = stopped_now = True
        except KeyboardInterrupt:  # not a signal: raised in this thread (a Ray task cancelled)
            interrupted = True
        finally:
            # a further signal while the results are being saved must not leave them
            # half-written: the listener only acknowledges it until they are on disk
            stop.set_phase("saving")
            try:
                with self.lock:
                    self.abandoned = True
                    summaries = self._save_results(interrupted)
            finally:
                stop.set_phase("setup")
        if failure is not None:
            raise failure
        if interrupted and self.resume_hint:
            print(f"interrupted after update {self.last['update']}; resume with: wavefront-rl train "
                  "--resume " + " / ".join(str(d) for _, d in runs))
        if stopped_now:
            raise StoppedNow()
        return summaries

    def _save_results(self, interrupted: bool) -> list[dict]:
        for f in self.csv_files:
            f.close()
        for tb in self.tbs:
            tb.close()
        if self.bar is not None:
            self.bar.close()
        last = self.last["state"]
        # the last completed update is a consistent state: keep it (unless already on disk:
        # an off-policy checkpoint, with its replay buffer, takes seconds to write)
        if self.last["update"] != self.last["on_disk"]:
            self.save_all(last)
        summaries = []
        for i, (cfg, d) in enumerate(self.runs):
            save_policy(d, self.run_slice(last, i), cfg)
        for cfg, d in self.runs:
            others = [o.name for _, o in self.runs if o != d]
            summaries.append(write_summary(d, cfg, self.wall0 + time.perf_counter() - self.t_start,
                                           interrupted, others))
            if read_metrics(d):
                plot_learning_curve(d)
        return summaries
