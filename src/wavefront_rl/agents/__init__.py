"""Agents: the registry of trainable agents and the protocol every agent module follows.

``agents.get(name)`` returns the :class:`Agent` of a name (``"ppo"``, ``"td3"``, ``"sac"``,
``"naf"``); everything outside this package trains, loads and acts through it, never by
comparing agent names. An agent's module provides:

``Config``
    Its frozen hyperparameter dataclass (:class:`~wavefront_rl.agents.common.AgentConfigMethods`).
``make_config(name, **fields)``
    A validated ``Config`` for the agent ``name`` (one module may serve several agents, as
    :mod:`~wavefront_rl.agents.offpolicy` serves TD3, SAC and NAF).
``IMPLIED_FIELDS``
    ``Config`` fields set by the agent's name, not written in a run's configuration.
``init(seeds, env_params, cfg, evaluate=None)``, ``update(state)`` and ``train(state,
num_updates, callback)``
    The batched train state of several members, one compiled update of them all, and the host
    loop over updates.
``policy_function(cfg)``
    ``act(params, obs) -> command`` of one member, the deterministic policy (hashable, what the
    benchmark and a loaded policy both run; the environment clips the command to ``[-1, 1]``).
``host_policy(params, cfg)``
    A numpy version of the policy for one observation at a time (a testbed's latency), or
    ``None`` when the agent has none.
``restore_params(params, env_params, cfg, n_members)``
    Policy parameters read from a file, checked against the run's shapes (``ValueError``).
``acting_params(params)``
    The part of the parameters that acting needs (what a policy file keeps).
``memory_estimate(env_params, cfg, n_members)``
    Its largest arrays as ``[(bytes, what, parameter to lower), ...]``, from the configuration
    alone (a training that cannot fit is refused before it allocates).
``METRICS_COLUMNS``
    Its columns of ``metrics.csv`` after the run's and the benchmark's.

An agent that trains frame by frame through the Gymnasium interface (a testbed; its
``gymnasium_checkpoint_format`` is set) also provides ``train_gymnasium_state(env, cfg,
total_steps, seed, callback, initial_params, *, resume_from, replay, checkpoint)``,
``checkpoint_dict(state)`` and ``from_checkpoint_dict(raw, obs_size, n_actions, cfg)`` (what
its checkpoints hold, the replay buffer left out), ``complete_params(given, obs_size,
n_actions, cfg, seed, what)`` (a policy file's parameters as a whole set to train from) and
``fill_buffer`` / ``empty_buffer``. Callers reach all of them through the :class:`Agent`'s
methods of the same names (:mod:`wavefront_rl.bench.train` does), which refuse, in one line,
an agent that cannot train so.

Adding an agent means adding its module and one line to :data:`AGENTS` (with a function that
imports the module: the registry itself imports no agent, nor flax or optax).
"""

from __future__ import annotations

import dataclasses
from types import ModuleType
from typing import Callable


@dataclasses.dataclass(frozen=True)
class Agent:
    """One trainable agent: its name, the module that implements it, and its file formats.

    ``load`` imports and returns the implementing module (called on first use, so that the
    registry stays cheap to import). ``section`` is the name of its hyperparameter table in a
    run's ``config.toml``; the formats are the strings written into its checkpoints and policy
    files (kept as runs have always written them, so that committed runs still load). ``gymnasium_checkpoint_format``:
    that of the checkpoints of a training frame by frame through the Gymnasium interface
    (``train_gymnasium_state``; ``wavefront-rl train --bench``), ``None`` for an agent that
    cannot train so. ``predates_agents``: the agent of the runs written before there were
    several (the paper's PPO): a configuration that names no agent is its, and its
    configurations are written without an ``agent`` key, so that those runs keep their
    fingerprints.
    """

    name: str
    load: Callable[[], ModuleType] = dataclasses.field(repr=False)
    section: str
    checkpoint_format: str
    policy_format: str
    summary: str
    gymnasium_checkpoint_format: str | None = None
    predates_agents: bool = False

    @property
    def module(self) -> ModuleType:
        """The implementing module (imported on first use: the registry itself is light)."""
        return self.load()

    @property
    def config_class(self) -> type:
        return self.module.Config

    @property
    def implied_fields(self) -> tuple[str, ...]:
        return tuple(self.module.IMPLIED_FIELDS)

    @property
    def config_fields(self) -> tuple[str, ...]:
        """The fields a configuration may set (those of ``Config`` less the implied ones)."""
        return tuple(f.name for f in dataclasses.fields(self.config_class)
                     if f.name not in self.implied_fields)

    @property
    def metrics_columns(self) -> tuple[str, ...]:
        return tuple(self.module.METRICS_COLUMNS)

    def make_config(self, **fields):
        """A validated hyperparameter record for this agent (``ValueError`` naming a bad field)."""
        return self.module.make_config(self.name, **fields)

    def init(self, seeds, env_params, cfg, evaluate=None):
        return self.module.init(seeds, env_params, cfg, evaluate=evaluate)

    def update(self, state):
        """One update of every member of ``state``: ``(state, metrics)``."""
        return self.module.update(state)

    def train(self, state, num_updates=None, callback=None):
        return self.module.train(state, num_updates=num_updates, callback=callback)

    def policy_function(self, cfg):
        return self.module.policy_function(cfg)

    def host_policy(self, params, cfg):
        return self.module.host_policy(params, cfg)

    def restore_params(self, params, env_params, cfg, n_members: int):
        return self.module.restore_params(params, env_params, cfg, n_members)

    def acting_params(self, params):
        return self.module.acting_params(params)

    def memory_estimate(self, env_params, cfg, n_members: int) -> list:
        return self.module.memory_estimate(env_params, cfg, n_members)

    # The Gymnasium half of the protocol: a training frame by frame (a testbed)

    @property
    def trains_through_gymnasium(self) -> bool:
        return self.gymnasium_checkpoint_format is not None

    def _gymnasium_module(self) -> ModuleType:
        """The module, if this agent trains through the Gymnasium interface; else the one-line
        ``ValueError`` naming the agents that do."""
        if not self.trains_through_gymnasium:
            able = ", ".join(a.name for a in AGENTS.values() if a.trains_through_gymnasium)
            raise ValueError(f"agent {self.name!r} does not train through the Gymnasium "
                             f"interface (frame by frame); the agents that do: {able}")
        return self.module

    def train_gymnasium_state(self, env, cfg, total_steps=None, seed: int = 0, callback=None,
                              initial_params=None, **resumable):
        """A training frame by frame through the Gymnasium environment ``env``; returns its
        final state (``resumable``: ``resume_from``, ``replay``, ``checkpoint``)."""
        return self._gymnasium_module().train_gymnasium_state(
            env, cfg, total_steps, seed, callback, initial_params, **resumable)

    def checkpoint_dict(self, state) -> dict:
        """What a checkpoint of a Gymnasium training's state holds (its buffer left out)."""
        return self._gymnasium_module().checkpoint_dict(state)

    def from_checkpoint_dict(self, raw: dict, obs_size: int, n_actions: int, cfg):
        """The state of a :meth:`checkpoint_dict` read back (``ValueError`` if it does not fit)."""
        return self._gymnasium_module().from_checkpoint_dict(raw, obs_size, n_actions, cfg)

    def complete_params(self, given: dict, obs_size: int, n_actions: int, cfg, seed: int = 0,
                        what: str = "the parameters") -> tuple:
        """A file's parameters of one member as a whole set to train from, and the names of
        the parts it lacked (made fresh)."""
        return self._gymnasium_module().complete_params(given, obs_size, n_actions, cfg, seed,
                                                        what)

    def empty_buffer(self, obs_size: int, n_actions: int, cfg):
        return self._gymnasium_module().empty_buffer(obs_size, n_actions, cfg)

    def fill_buffer(self, buffer, transitions: dict):
        return self._gymnasium_module().fill_buffer(buffer, transitions)


def _ppo() -> ModuleType:
    from . import ppo
    return ppo


def _offpolicy() -> ModuleType:
    from . import offpolicy
    return offpolicy


_OFF_CKPT, _OFF_POLICY = "wavefront-rl/offpolicy-checkpoint/1", "wavefront-rl/offpolicy-policy/1"
_OFF_GYM = "wavefront-rl/offpolicy-gymnasium-checkpoint/1"

#: Every agent a run can train, by name.
AGENTS: dict[str, Agent] = {a.name: a for a in (
    Agent("ppo", _ppo, "ppo", "wavefront-rl/ppo-checkpoint/1", "wavefront-rl/ppo-policy/1",
          "PPO as Stable-Baselines3 2.x, the paper's agent", predates_agents=True),
    Agent("td3", _offpolicy, "offpolicy", _OFF_CKPT, _OFF_POLICY,
          "deterministic actor, critic ensemble (gamma = 0 TD3)", _OFF_GYM),
    Agent("sac", _offpolicy, "offpolicy", _OFF_CKPT, _OFF_POLICY,
          "entropy-regularised actor, critic ensemble (gamma = 0 SAC)", _OFF_GYM),
    Agent("naf", _offpolicy, "offpolicy", _OFF_CKPT, _OFF_POLICY,
          "quadratic-advantage critic whose maximiser is the policy", _OFF_GYM),
)}
#: The agent of a configuration that names none (the paper's: the one that predates agents).
DEFAULT_AGENT: Agent = next(a for a in AGENTS.values() if a.predates_agents)


def names() -> tuple[str, ...]:
    return tuple(AGENTS)


def sections() -> tuple[str, ...]:
    """The hyperparameter sections of all agents, each once, in registry order."""
    return tuple(dict.fromkeys(a.section for a in AGENTS.values()))


def get(name: str) -> Agent:
    """The :class:`Agent` called ``name``; ``ValueError`` naming the agents otherwise."""
    if name not in AGENTS:
        raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {name!r}")
    return AGENTS[name]
