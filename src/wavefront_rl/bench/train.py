"""Training through a bench, one frame at a time (``wavefront-rl train --agent naf --bench ADDRESS``).

An agent that trains through the Gymnasium interface (the off-policy agents:
:meth:`wavefront_rl.agents.Agent.train_gymnasium_state`) trains on
:class:`~wavefront_rl.bench.gym_env.BenchEnv`. Where the bench can introduce aberrations (a
simulated bench), every episode starts on a fresh screen drawn with the configuration's
``rms_nm`` and ``psd_exponent``.

The run directory holds

* ``config.toml``: the configuration with the bench's layout (detector, DM, optics);
* ``frames.h5``: the frame log of every frame the bench gave (:mod:`~wavefront_rl.bench.framelog`),
  appended to by every session of the run;
* ``metrics.csv``: one row per learning iteration (every ``num_envs`` frames), flushed as it
  is written; its columns are :data:`METRICS_COLUMNS`;
* ``checkpoint.msgpack`` and ``checkpoint.json``, every ``checkpoint_frames`` frames (rounded
  up to whole learning iterations), every :data:`~wavefront_rl.runs.checkpoint.CHECKPOINT_SECONDS`,
  at the end, and when the training stops early (Ctrl-C, SIGTERM, a bench that stopped
  answering: the last completed iteration): the parameters (actor and critic), optimiser
  states, observation and reward statistics, PRNG key, frames and episodes done, in the
  agent's ``gymnasium_checkpoint_format`` (:func:`wavefront_rl.runs.checkpoint.save_gymnasium_checkpoint`),
  and in ``checkpoint.json`` also ``log_segments``, the row ranges of ``frames.h5`` whose
  transitions the replay buffer held. The buffer itself is not stored: :func:`resume_on_bench`
  rebuilds it from those rows of the frame log, exactly;
* ``policy.msgpack`` and its checksum, written with every checkpoint, so that
  ``wavefront_rl.load_policy`` and ``wavefront-rl correct`` use the run as any other.

:func:`resume_on_bench` continues a run from its checkpoint: the rows of ``metrics.csv`` after
it are dropped, the replay buffer is refilled from the frame log, the episode in progress when
the checkpoint was written is cut off (the bench is reset) and the new frames are appended to
the log (the frames logged after the checkpoint stay in it, unused by the buffer).
``train_on_bench(..., initial=...)`` starts from a trained run's parameters
(:func:`initial_params_from`) to fine-tune it on the bench.

The agent learns between frames (``gradient_steps`` every ``num_envs`` steps); a pause longer
than the server's watchdog flattens the DM, and the safety layer sends the next command again
from the flat DM (:mod:`wavefront_rl.bench.safety`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import signal
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import jax
import numpy as np

from .. import agents
from ..env.params import EnvParams
from ..runs.checkpoint import (CHECKPOINT_SECONDS, load_gymnasium_checkpoint, load_policy_params,
                               save_gymnasium_checkpoint, save_policy)
from ..runs.config import ConfigError, RunConfig, read_config_file
from ..runs.rundir import (LEGACY_ENV_DEFAULTS, TrainingDiverged, atomic_write, load_run_config,
                           prepare_run_dir)
from . import layout
from .client import BenchClient
from .framelog import replay_batch
from .gym_env import BenchEnv

#: The frame log of a bench run, in its run directory.
FRAME_LOG = "frames.h5"
#: Frames between checkpoints by default (20 learning iterations of 100 frames at the agents'
#: defaults); a checkpoint is also written every ``CHECKPOINT_SECONDS``.
CHECKPOINT_FRAMES = 2000
#: Columns of a bench run's ``metrics.csv``, one row per learning iteration:
#:
#: * ``iteration``: learning iterations done (1, 2, ...; continued by a resumed run);
#: * ``frames``: bench frames (environment steps) done, reset frames not counted;
#: * ``episodes``: episodes finished;
#: * ``log_frames``: rows of ``frames.h5`` (reset frames included, every session's);
#: * ``wall_s``: training time of the run so far, s (every session's);
#: * ``reward_mean``, ``strehl_measured_mean``: mean reward and Strehl estimate of the
#:   iteration's ``num_envs`` frames, as the agent saw them (exploring);
#: * ``critic_loss``, ``q_mean``, ``actor_loss``, ``entropy``: means over the iteration's
#:   gradient steps, as :func:`wavefront_rl.agents.offpolicy.update` (computed on the buffer's
#:   minibatches before ``learning_starts`` too, when no step is applied);
#: * ``exploration_std``: mean noise std of the iteration's frames, action units;
#: * ``critic_learning_rate``, ``actor_learning_rate``: the Adam rates of its gradient steps.
METRICS_COLUMNS = ("iteration", "frames", "episodes", "log_frames", "wall_s", "reward_mean",
                   "strehl_measured_mean", "critic_loss", "q_mean", "actor_loss", "entropy",
                   "exploration_std", "critic_learning_rate", "actor_learning_rate")
#: The layout a policy's networks depend on: a fine-tuning or a resumed run needs the same.
LAYOUT_FIELDS = ("detector_pixels", "n_actuators", "normalization")


def require_gymnasium(agent: agents.Agent) -> None:
    """``ConfigError`` naming the agents that can, unless ``agent`` trains frame by frame
    through the Gymnasium interface."""
    if not agent.trains_through_gymnasium:
        raise ConfigError(f"agent {agent.name!r} cannot train through a bench (frame by frame); "
                          f"--agent must be one of {', '.join(_gymnasium_agents())}")


def _gymnasium_agents() -> list:
    return [n for n, a in agents.AGENTS.items() if a.trains_through_gymnasium]


@dataclasses.dataclass(frozen=True)
class InitialParams:
    """Parameters of one seed of a trained run, to start a bench training from.

    Attributes
    ----------
    run : Path
        The run directory they come from.
    cfg : RunConfig
        Its configuration (its layout and networks).
    seed : int
        The seed they were trained with.
    params : dict
        The parameters (no member axis): all of them, or only what acting needs.
    """

    run: Path
    cfg: RunConfig
    seed: int
    params: Any


def run_config_raw(run_dir: Path) -> dict:
    """The raw configuration of a run directory (its ``config.toml``; older runs: with
    :data:`~wavefront_rl.runs.rundir.LEGACY_ENV_DEFAULTS`), to build another from it."""
    load_run_config(run_dir)  # one line if it is no run
    raw = read_config_file(str(Path(run_dir) / "config.toml"))
    return {**raw, "env": {**LEGACY_ENV_DEFAULTS, **raw.get("env", {})}}


def initial_params_from(run: Path, seed_index: int = 0) -> InitialParams:
    """The parameters of seed number ``seed_index`` of the run ``run``: its checkpoint's where
    it has one (everything, the critic included), else its ``policy.msgpack`` (everything in
    older files, what acting needs in newer ones); checksums verified. ``ConfigError`` (one
    line) for a run of an agent that cannot train through a bench or a seed index out of range.
    """
    run = Path(run)
    cfg = load_run_config(run)
    if not cfg.agent.trains_through_gymnasium:
        raise ConfigError(f"--init-from {run} is a {cfg.agent.name} run; a bench training starts only "
                          f"from a run of {', '.join(_gymnasium_agents())}")
    n = len(cfg.seeds)
    if not (isinstance(seed_index, int) and 0 <= seed_index < n):
        raise ConfigError(f"--init-seed-index must be an integer in [0, {n - 1}] (the seeds of "
                          f"{run}), got {seed_index}")
    params = load_policy_params(run, cfg, everything=True)
    return InitialParams(run, cfg, cfg.seeds[seed_index],
                         jax.tree.map(lambda x: np.asarray(x)[seed_index], params))


def _layout_mismatch(run_env: EnvParams, bench_env: EnvParams, what: str) -> str | None:
    """A one-line message naming the first layout field that differs, or ``None``."""
    for name in LAYOUT_FIELDS:
        have, want = getattr(bench_env, name), getattr(run_env, name)
        if have != want:
            return f"the bench's {name} is {have!r} but {what} {want!r}"
    return None


def train_on_bench(cfg: RunConfig, address: str, run_dir: Path, timeout_s: float = 1.0,
                   on_update: Callable[[int, dict], None] | None = None, *,
                   checkpoint_frames: int = CHECKPOINT_FRAMES, initial: InitialParams | None = None,
                   client=None) -> dict:
    """Train ``cfg``'s agent (its one seed) through the bench at ``address`` into ``run_dir``.

    Parameters
    ----------
    cfg : RunConfig
        The run (one seed; ``algo.total_timesteps`` steps, one frame each).
    address : str
        The bench server, e.g. ``"tcp://127.0.0.1:5555"``.
    run_dir : Path
        A new run directory (:func:`~wavefront_rl.runs.rundir.prepare_run_dir`).
    timeout_s : float
        Reply timeout per request, s.
    on_update : callable, optional
        ``on_update(frames, info)`` after each learning iteration (``info``: its row of
        ``metrics.csv`` as numbers).
    checkpoint_frames : int
        Frames between checkpoints (>= 1; rounded up to whole learning iterations).
    initial : InitialParams, optional
        Start from a trained run's parameters (:func:`initial_params_from`); the parts its
        file lacks (an actor-only policy file: the critic) start fresh, and a line says so.
        ``ConfigError`` if its layout or networks differ from this run's on this bench.
    client : optional
        A client to use instead of connecting to ``address``
        (:class:`~wavefront_rl.bench.client.LocalClient`: a bench in this process).

    Returns
    -------
    dict
        ``frames`` (done in all), ``session_frames`` (in this call), ``wall_s`` (this call's
        training time), ``frames_per_s``, ``iterations``, ``log_frames`` and ``config``
        (the :class:`RunConfig` written, with the bench's layout).
    """
    require_gymnasium(cfg.agent)
    if len(cfg.seeds) != 1:
        raise ConfigError(f"training through a bench takes one seed, got {list(cfg.seeds)}")
    _check_checkpoint_frames(checkpoint_frames)
    client = BenchClient(address, timeout_s) if client is None else client
    start = _Start(iteration=0, wall_s=0.0, segments=[], state=None, replay=None, initial=None)
    try:
        description = client.describe()
        params = layout.bench_params(description, cfg.env.resolved_action_scale_nm, base=cfg.env)
        run_cfg = dataclasses.replace(cfg, env=params)
        if initial is not None:
            start = dataclasses.replace(start, initial=_initial(initial, run_cfg))
        prepare_run_dir(run_dir, run_cfg)
    except BaseException:
        client.close()
        raise
    _write_metrics_header(run_dir)
    return _train(run_cfg, address, run_dir, timeout_s, on_update, checkpoint_frames, start,
                  client)


def _initial(initial: InitialParams, cfg: RunConfig) -> dict:
    """``initial``'s parameters as a whole set for ``cfg`` on its bench, the parts its file
    lacks fresh (and a line that says so); ``ConfigError`` naming what differs."""
    bad = _layout_mismatch(initial.cfg.env, cfg.env, f"{initial.run} was trained with")
    if bad:
        raise ConfigError(f"--init-from {initial.run}: {bad}")
    if initial.cfg.agent != cfg.agent:
        raise ConfigError(f"--init-from {initial.run} is a {initial.cfg.agent.name} run; "
                          f"--agent must be {initial.cfg.agent.name} (or left out)")
    try:
        full, fresh = cfg.agent.complete_params(initial.params, cfg.env.observation_size,
                                                cfg.env.n_actuators, cfg.algo, cfg.seeds[0],
                                                f"--init-from {initial.run} (seed {initial.seed})")
    except ValueError as e:
        raise ConfigError(f"{e} (its [{cfg.agent.section}] differs from this run's)") from None
    if fresh:
        print(f"--init-from {initial.run}: its policy file holds the actor only (with its "
              f"observation statistics); the {_listed(_parts(fresh))} start fresh",
              file=sys.stderr, flush=True)
    return full


def _listed(words: list) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def _parts(names: list) -> list:
    words = {"critic": "critic", "log_alpha": "temperature", "reward_norm": "reward statistics",
             "obs_norm": "observation statistics", "actor": "actor"}
    return [words.get(n, n) for n in names]


def resume_on_bench(run_dir: Path, address: str, timeout_s: float = 1.0,
                    on_update: Callable[[int, dict], None] | None = None, *,
                    checkpoint_frames: int | None = None, client=None) -> dict:
    """Continue the bench run in ``run_dir`` from its checkpoint (module docstring).

    The checkpoint's SHA-256 is verified before the bench is reached; the bench must have the
    run's layout (``ConfigError`` naming the field otherwise). ``checkpoint_frames``: default
    the run's own. The other parameters and the result are :func:`train_on_bench`'s.
    """
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    require_gymnasium(cfg.agent)
    meta, raw = load_gymnasium_checkpoint(run_dir, cfg)
    try:
        state = cfg.agent.from_checkpoint_dict(raw, cfg.env.observation_size,
                                               cfg.env.n_actuators, cfg.algo)
        segments = [[int(a), int(b)] for a, b in meta["log_segments"]]
        wall0 = float(meta["wall_s"])
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{run_dir / 'checkpoint.msgpack'} does not match the run "
                          f"({type(e).__name__}: {e})") from None
    total = cfg.algo.total_timesteps
    if state.steps >= total:
        raise ConfigError(f"{run_dir} has done all its {total:,} frames: nothing to resume "
                          "(train a new run, e.g. with --init-from)")
    checkpoint_frames = meta.get("checkpoint_frames", CHECKPOINT_FRAMES) if checkpoint_frames is None \
        else checkpoint_frames
    _check_checkpoint_frames(checkpoint_frames)
    log = run_dir / FRAME_LOG
    if not log.is_file():
        raise ConfigError(f"{run_dir} has no frame log {FRAME_LOG}: its replay buffer cannot be "
                          "refilled (bench runs write one; was it moved?)")
    try:
        replay = replay_batch(log, segments)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{log}: {e}") from None
    if len(replay["reward"]) != state.steps:
        raise ConfigError(f"{log} holds {len(replay['reward'])} transitions in the rows the "
                          f"checkpoint names, but the checkpoint was written after {state.steps} "
                          "frames: the log is not this run's")
    client = BenchClient(address, timeout_s) if client is None else client
    try:
        bench = layout.bench_params(client.describe(), cfg.env.resolved_action_scale_nm, base=cfg.env)
        bad = _layout_mismatch(cfg.env, bench, "the run was trained with")
        if bad is None and bench != cfg.env:
            name = next(f for f in EnvParams.field_names() if getattr(bench, f) != getattr(cfg.env, f))
            bad = (f"the bench's {name} is {getattr(bench, name)!r} but the run was trained with "
                   f"{getattr(cfg.env, name)!r}")
        if bad:
            raise ConfigError(f"--resume {run_dir}: {bad}")
    except BaseException:
        client.close()
        raise
    _keep_metrics(run_dir, meta["update"])  # once the bench is there: a refused resume keeps them
    start = _Start(iteration=meta["update"], wall_s=wall0, segments=segments, state=state,
                   replay=replay, initial=None)
    return _train(cfg, address, run_dir, timeout_s, on_update, checkpoint_frames, start, client)


@dataclasses.dataclass(frozen=True)
class _Start:
    """Where a session of a bench run starts: a fresh run, a fine-tuning or a resumed run."""

    iteration: int
    wall_s: float
    segments: list
    state: Any
    replay: Any
    initial: Any


@contextlib.contextmanager
def _signals_held():
    """SIGINT and SIGTERM held back (delivered when the block ends), in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def _check_checkpoint_frames(n) -> None:
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise ConfigError(f"checkpoint_frames must be an integer >= 1 (frames), got {n!r}")


def _write_metrics_header(run_dir: Path) -> None:
    atomic_write(run_dir / "metrics.csv", (",".join(METRICS_COLUMNS) + "\r\n").encode())


def _keep_metrics(run_dir: Path, iteration: int) -> None:
    """``metrics.csv`` cut to the rows up to ``iteration`` (those after a checkpoint are
    written again by the resumed run), a damaged last line dropped."""
    path = run_dir / "metrics.csv"
    rows = []
    if path.is_file():
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                try:
                    if None in r or any(v is None for v in r.values()) or int(r["iteration"]) > iteration:
                        continue
                except (KeyError, TypeError, ValueError):
                    continue
                rows.append(r)
    out = io.StringIO()
    writer = csv.DictWriter(out, METRICS_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(path, out.getvalue().encode())


def _train(cfg: RunConfig, address: str, run_dir: Path, timeout_s: float, on_update,
           checkpoint_frames: int, start: _Start, client) -> dict:
    """The session of a bench run: connect, train, write rows and checkpoints (module docstring)."""
    require_gymnasium(cfg.agent)
    agent = cfg.agent
    total = cfg.algo.total_timesteps
    env = BenchEnv(address, episode_length=cfg.env.episode_length,
                   action_scale_nm=cfg.env.resolved_action_scale_nm,
                   strehl_definition=cfg.env.strehl_definition, timeout_s=timeout_s,
                   log=run_dir / FRAME_LOG, rms_nm=cfg.env.rms_nm,
                   psd_exponent=cfg.env.psd_exponent, random_aberrations=None, client=client)
    log_start = env.log.frames
    frames0 = 0 if start.state is None else start.state.steps
    done = {"iteration": start.iteration, "saved_iteration": start.iteration,
            "saved_frames": frames0, "saved_at": time.perf_counter(), "state": None}
    t0 = time.perf_counter()
    csv_file = open(run_dir / "metrics.csv", "a", newline="")
    writer = csv.DictWriter(csv_file, METRICS_COLUMNS)

    def wall() -> float:
        return start.wall_s + time.perf_counter() - t0

    def segments() -> list:
        """The log rows the buffer holds now: earlier sessions', then this one's so far."""
        return [list(s) for s in start.segments] + [[log_start, env.log.frames]]

    def save(state, iteration, segs) -> None:
        blob = {**agent.checkpoint_dict(state), "update": np.array([iteration], np.int64)}
        with _signals_held():  # checkpoint.msgpack and its checkpoint.json, both or neither
            save_gymnasium_checkpoint(run_dir, blob, cfg, frames=int(state.steps),
                                      episodes=int(state.episode), log=FRAME_LOG,
                                      log_segments=segs, wall_s=wall(),
                                      checkpoint_frames=checkpoint_frames, address=address)
            save_policy(run_dir, SimpleNamespace(params=blob["params"], update=blob["update"]), cfg)
        done.update(saved_iteration=iteration, saved_frames=int(state.steps),
                    saved_at=time.perf_counter())

    def on_iteration(frames, info):
        done["iteration"] += 1
        row = {"iteration": done["iteration"], "frames": frames, "episodes": info["episodes"],
               "log_frames": env.log.frames, "wall_s": round(wall(), 3)}
        for k in METRICS_COLUMNS[5:]:
            x = float(info[k])
            if not np.isfinite(x) and not (k == "strehl_measured_mean" and np.isnan(x)):
                raise TrainingDiverged(f"{k} is {x} at frame {frames}: training diverged (the "
                                       "last checkpoint before it is kept)")
            row[k] = repr(x)
        writer.writerow(row)
        csv_file.flush()
        if on_update is not None:
            on_update(frames, {**row, **info})

    def on_state(state):
        done["state"] = (state, done["iteration"], segments())
        if (state.steps // checkpoint_frames > done["saved_frames"] // checkpoint_frames
                or time.perf_counter() - done["saved_at"] >= CHECKPOINT_SECONDS):
            save(*done["state"])

    print(f"{run_dir}: {cfg.agent.name.upper()} through {address}, DM action scale "
          f"{cfg.env.resolved_action_scale_nm:.4g} nm per unit, Strehl {cfg.env.strehl_definition}, "
          f"from frame {frames0:,} of {total:,} (frame log {env.log.path.name}: "
          f"{log_start:,} frames)", file=sys.stderr, flush=True)
    try:
        with env, env.bench.on_signals():
            try:
                final = agent.train_gymnasium_state(
                    env, cfg.algo, total, cfg.seeds[0], on_iteration, start.initial,
                    resume_from=start.state, replay=start.replay, checkpoint=on_state)
            except BaseException:
                last = done["state"]
                if last is not None and last[1] > done["saved_iteration"]:
                    save(*last)  # the last completed iteration, consistent with the log
                if done["saved_iteration"] > 0:
                    print(f"{run_dir}: stopped; its checkpoint (learning iteration "
                          f"{done['saved_iteration']}) is kept; resume with: wavefront-rl train "
                          f"--resume {run_dir} --bench {address}", file=sys.stderr, flush=True)
                raise
            log_frames = env.log.frames
            save(final, done["iteration"], segments())
    finally:
        csv_file.close()
    session = final.steps - frames0
    seconds = time.perf_counter() - t0
    return {"frames": int(final.steps), "session_frames": int(session), "wall_s": seconds,
            "frames_per_s": session / seconds if seconds > 0 else float("inf"),
            "iterations": done["iteration"], "log_frames": int(log_frames), "config": cfg}
