"""Training through a bench, one frame at a time (``wavefront-rl train --agent naf --bench ADDRESS``).

An agent whose module provides ``train_gymnasium(env, cfg, total_steps, seed, callback)``
(the off-policy agents, :func:`wavefront_rl.agents.offpolicy.train_gymnasium`) trains on
:class:`~wavefront_rl.bench.gym_env.BenchEnv`. The run directory holds ``config.toml`` (the
configuration with the bench's layout: detector, DM, optics) and, at the end, ``policy.msgpack``
and its checksum, so that ``wavefront_rl.load_policy`` and ``wavefront-rl correct`` use it as
any other run. Where the bench can introduce aberrations (a simulated bench), every episode
starts on a fresh screen drawn with the configuration's ``rms_nm`` and ``psd_exponent``.

The agent learns between frames (``gradient_steps`` every ``num_envs`` steps); a pause longer
than the server's watchdog flattens the DM, and the safety layer sends the next command again
from the flat DM (:mod:`wavefront_rl.bench.safety`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import jax
import numpy as np

from .. import agents
from ..runs.checkpoint import save_policy
from ..runs.config import ConfigError, RunConfig
from ..runs.rundir import prepare_run_dir
from . import layout
from .gym_env import BenchEnv


def gymnasium_trainer(agent: str) -> Callable:
    """The agent's ``train_gymnasium``, or ``ConfigError`` naming the agents that have one."""
    train = getattr(agents.get(agent).module, "train_gymnasium", None)
    if train is None:
        able = [n for n, a in agents.AGENTS.items() if hasattr(a.module, "train_gymnasium")]
        raise ConfigError(f"agent {agent!r} cannot train through a bench (frame by frame); "
                          f"--agent must be one of {', '.join(able)}")
    return train


def train_on_bench(cfg: RunConfig, address: str, run_dir: Path, timeout_s: float = 1.0,
                   log=None, on_update: Callable[[int, dict], None] | None = None) -> RunConfig:
    """Train ``cfg``'s agent (first seed) through the bench at ``address`` into ``run_dir``.

    Parameters
    ----------
    cfg : RunConfig
        The run (one seed; ``algo.total_timesteps`` steps, one frame each).
    address : str
        The bench server.
    run_dir : Path
        A new run directory (:func:`~wavefront_rl.runs.rundir.prepare_run_dir`).
    timeout_s : float
        Reply timeout per request, s.
    log : str or Path, optional
        HDF5 frame log of every frame.
    on_update : callable, optional
        ``on_update(steps, info)`` after each learning iteration (``info``: losses, mean reward).

    Returns
    -------
    RunConfig
        The configuration written, with the bench's layout.
    """
    train = gymnasium_trainer(cfg.agent)
    if len(cfg.seeds) != 1:
        raise ConfigError(f"training through a bench takes one seed, got {list(cfg.seeds)}")
    env = BenchEnv(address, episode_length=cfg.env.episode_length,
                   action_scale_nm=cfg.env.resolved_action_scale_nm,
                   strehl_definition=cfg.env.strehl_definition, timeout_s=timeout_s, log=log,
                   rms_nm=cfg.env.rms_nm, psd_exponent=cfg.env.psd_exponent,
                   random_aberrations=None)
    with env, env.bench.on_signals():
        params = layout.bench_params(env.description, cfg.env.resolved_action_scale_nm, base=cfg.env)
        run_cfg = dataclasses.replace(cfg, env=params)
        prepare_run_dir(run_dir, run_cfg)
        callback = None if on_update is None else (lambda steps, info: on_update(steps, info))
        start = time.perf_counter()
        trained = train(env, cfg.algo, cfg.algo.total_timesteps, cfg.seeds[0], callback)
        wall = time.perf_counter() - start
    members = jax.tree.map(lambda x: np.asarray(x)[None], trained)  # one member, as a run stores
    save_policy(run_dir, SimpleNamespace(params=members, update=np.array([1])), run_cfg)
    print(f"{run_dir}: {cfg.algo.total_timesteps:,} frames through {address} in {wall:.0f} s")
    return run_cfg
