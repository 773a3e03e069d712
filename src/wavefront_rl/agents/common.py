"""What the agents share: members, the host loop over compiled updates, schedules, the Gaussian.

*Members.* An agent trains several members (seeds times numeric parameters) side by side in one
compiled program: :func:`member_setup` checks them and builds what every agent's train state
holds (their traced numbers, environments and keys), :func:`update_members` vmaps one member's
update over them, and :func:`evaluate_members` scores them.

*The host loop.* An agent provides ``update(state) -> (state, metrics)``, one jit-compiled
program per update (every member at once); :func:`run_updates` calls it repeatedly on the host
and hands each update's metrics, as numpy, to a callback (progress, logs, checkpoints) while the
next update already computes; :func:`train_loop` runs it to the end of the training.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_int, require
from ..env.params import EnvParams


def linear_schedule_flag(lr_schedule: str) -> np.ndarray:
    """A learning-rate schedule's name as the number the trainer traces: 1 for "linear"
    (decay to 0 over the training), 0 for "constant" (float32)."""
    return np.asarray(1.0 if lr_schedule == "linear" else 0.0, np.float32)


def step_count(total_timesteps: int) -> np.ndarray:
    """A step count as the number the trainer traces (int32: exact, unlike float32 above 2^24)."""
    return np.asarray(total_timesteps, np.int32)


class AgentConfigMethods:
    """What an agent's frozen config dataclass shares: copies, update count, traced numbers.

    The subclass sets ``numeric_fields`` (its fields that are traced numbers, so members of one
    program may differ in them), ``shared_numeric_fields`` (traced too, so that configs that
    differ only in them compile to the same program, but shared by the members of one program
    because the host loop depends on them: the training length), ``number_converters`` (for a
    traced field that is not a float, the function that turns its value into the number traced,
    e.g. :func:`linear_schedule_flag`) and a ``batch_size`` property (environment steps per
    update).
    """

    numeric_fields: tuple = ()
    shared_numeric_fields: tuple = ()
    number_converters: dict = {}

    def replace(self, **changes):
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def num_updates(self) -> int:
        """Updates of a full training, ``ceil(total_timesteps / batch_size)``."""
        return -(-self.total_timesteps // self.batch_size)

    def number(self, name: str) -> np.ndarray:
        """Field ``name`` as the numpy scalar the trainer traces: through its entry of
        ``number_converters`` if it has one, else float32."""
        convert = self.number_converters.get(name)
        value = getattr(self, name)
        return convert(value) if convert is not None else np.asarray(value, np.float32)

    def numbers(self) -> dict:
        """The ``numeric_fields`` and ``shared_numeric_fields`` as numpy scalars (:meth:`number`),
        traced by the trainer."""
        return {k: self.number(k) for k in self.numeric_fields + self.shared_numeric_fields}

    @property
    def structure_key(self) -> tuple:
        """Every field but the ``numeric_fields``: configs with the same key may be members of
        one program (their compiled update is also the same when they differ only in
        ``shared_numeric_fields``)."""
        return tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                     if f.name not in self.numeric_fields)


class MemberStateMethods:
    """What the agents' train states share (fields ``update`` with a leading member axis and
    ``cfg`` with a ``batch_size``)."""

    @property
    def num_seeds(self) -> int:
        """Members (seeds or sweep cells) trained together."""
        return int(self.update.shape[0])

    @property
    def timesteps(self):
        """Environment steps done so far, per member."""
        return self.update * self.cfg.batch_size


def run_updates(update: Callable[[Any], tuple[Any, dict]], state, remaining: int,
                num_updates: Optional[int] = None,
                callback: Optional[Callable[[Any, dict], Optional[bool]]] = None):
    """Run ``update`` up to ``remaining`` times (at most ``num_updates`` now).

    Parameters
    ----------
    update : callable
        ``update(state) -> (state, metrics)``, asynchronous (jit-compiled).
    state
        The agent's train state; never donated, so a callback may keep or serialise it.
    remaining : int
        Updates left in the run (the loop never goes beyond them).
    num_updates : int, optional
        Updates to run in this call (default: all remaining).
    callback : callable, optional
        ``callback(state, metrics)`` after each update, ``metrics`` as numpy arrays (leading
        axis seeds); return ``False`` to stop early (the update dispatched ahead is discarded).

    Returns
    -------
    state
        After the last update whose callback ran.
    history : list of dict
        The metrics of each update run, as numpy.
    """
    if num_updates is not None:
        require(is_int(num_updates) and num_updates >= 0, "num_updates", "an integer >= 0",
                num_updates)
        remaining = min(remaining, num_updates)
    history = []
    # One update in flight ahead: update k+1 is dispatched (asynchronously) before the metrics
    # of update k are fetched and the callback runs, so host work overlaps the computation.
    pending = update(state) if remaining else None
    for i in range(remaining):
        new_state, metrics = pending
        pending = update(new_state) if i + 1 < remaining else None
        metrics = jax.device_get(metrics)
        history.append(metrics)
        state = new_state
        if callback is not None and callback(state, metrics) is False:
            break
    return state, history


# --------------------------------------------------------------------------------------------
# Members: what every agent's train state shares (seeds x numeric parameters, vmapped)
# --------------------------------------------------------------------------------------------


def member_list(value, n: int, cls, name: str) -> list:
    """``value`` (one record, or one per member) as a list of ``n`` records of type ``cls``,
    checked to share their structure (they may differ only in numeric fields)."""
    items = list(value) if isinstance(value, (list, tuple)) else [value] * n
    if len(items) != n:
        raise ValueError(f"{name} must be one {cls.__name__} or one per seed ({n}), got {len(items)}")
    for x in items:
        if not isinstance(x, cls):
            raise TypeError(f"{name} must be an {cls.__name__}, got {type(x).__name__}")
    keys = {x.structure_key for x in items}
    if len(keys) > 1:
        a, b = sorted(keys, key=repr)[:2]
        diff = sorted(k for (k, va), (_, vb) in zip(a, b) if va != vb)
        raise ValueError(f"{name} of one program may differ only in numeric fields; they differ "
                         f"in {diff} (train those as separate programs)")
    return items


def members(seeds, env_params, cfg, cfg_cls, evaluate=None) -> tuple[list, list, list]:
    """The checked ``(seeds, envs, cfgs)`` of an agent's ``init``: one of each per member,
    sharing their structure, the DM gain of each environment resolved (an ``action_scale_nm``
    of ``None`` becomes :attr:`~wavefront_rl.env.params.EnvParams.resolved_action_scale_nm`);
    ``ValueError`` / ``TypeError`` naming the bad argument otherwise."""
    seeds = list(seeds) if not isinstance(seeds, (int, np.integer)) else seeds
    require(isinstance(seeds, list) and len(seeds) >= 1, "seeds", "a non-empty list of ints",
            seeds)
    require(all(is_int(s) and 0 <= s < 2**32 for s in seeds), "seeds",
            "integers in [0, 2**32)", seeds)
    n = len(seeds)
    envs = member_list(env_params, n, EnvParams, "env_params")
    envs = [e if e.action_scale_nm is not None
            else e.replace(action_scale_nm=e.resolved_action_scale_nm) for e in envs]
    cfgs = member_list(cfg, n, cfg_cls, "cfg")
    require(len(set(zip((int(s) for s in seeds), envs, cfgs))) == n, "seeds",
            "distinct for members with the same parameters", seeds)
    if evaluate is not None and not callable(evaluate):
        raise TypeError(f"evaluate must be callable or None, got {type(evaluate).__name__}")
    return seeds, envs, cfgs


def stack_numbers(dicts: list[dict]) -> dict:
    """Per-member ``{name: value}`` dicts as one dict of stacked numpy arrays."""
    return {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}


def swept_numbers(numbers: dict) -> tuple:
    """The ``"group.name"`` numbers that differ between members."""
    return tuple(f"{group}.{k}" for group in numbers for k, v in numbers[group].items()
                 if np.any(v != v[0]))


def split_seed_key(key):
    """``(k_net, k_env, k_run)`` of a seed's root key."""
    return jax.random.split(key, 3)


@functools.partial(jax.jit, static_argnums=(2, 3))
def init_member_envs(keys, env_numbers, env_params, num_envs: int):
    """``num_envs`` fresh environments, their observations and the run key of every member
    (leading axis members; the members' numbers traced into ``env_params``)."""
    from ..env import core

    def one(key, numbers):
        env = env_params.with_numbers(numbers)
        _, k_env, k_run = split_seed_key(key)
        obs, env_state = core.reset_batch(k_env, num_envs, env)
        return env_state, obs, k_run
    return jax.vmap(one)(keys, env_numbers)


def update_members(update_one: Callable, state):
    """``update_one(member_state, t) -> (member_state, metrics)`` of every member, vmapped.

    All environments of all members are at the same in-episode step ``t`` (synchronous
    episodes) unless the members' episode lengths differ. Numbers that no member changes enter
    the vmap unbatched, so that conditions on them (the shared auto-reset) stay real branches.
    ``state`` needs ``numbers``, ``swept`` and ``env_state.time`` (members x environments).
    """
    per_member = "env.episode_length" in state.swept
    t = state.env_state.time[:, 0] if per_member else state.env_state.time[0, 0]
    batched = {g: {k: v for k, v in d.items() if f"{g}.{k}" in state.swept}
               for g, d in state.numbers.items()}
    shared = {g: {k: v[0] for k, v in d.items() if f"{g}.{k}" not in state.swept}
              for g, d in state.numbers.items()}

    def one(member, batched, t):
        numbers = {g: {**shared[g], **batched[g]} for g in shared}
        new_state, metrics = update_one(member.replace(numbers=numbers), t)
        return new_state.replace(numbers=None), metrics

    new_state, metrics = jax.vmap(one, in_axes=(0, 0, 0 if per_member else None))(
        state.replace(numbers=None), batched, t)
    return new_state.replace(numbers=state.numbers), metrics


def evaluate_members(state):
    """``state.evaluate`` of every member of a batched state (leading axis: members).

    Compiled on its own, as a function of the parameters and the environment numbers only:
    the program depends on the environment, the policy's shapes and the evaluation, not on
    the agent's config, so trainings that differ only in hyperparameters (and the ``evaluate``
    command) share it, in memory and in JAX's persistent compilation cache.
    """
    if state.evaluate is None:
        raise ValueError("this train state has no evaluate function (pass evaluate= to init)")
    return _evaluate_members(state.evaluate, state.env_params, state.horizon, state.params,
                             state.numbers["env"])


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _evaluate_members(evaluate, env_params: EnvParams, horizon, params, env_numbers):
    return jax.vmap(lambda p, nums: evaluate(p, env_params.with_numbers(nums), horizon))(
        params, env_numbers)


def update_then_evaluate(update_all: Callable, state):
    """``update_all(state)`` (jit-compiled, without the evaluation), then
    :func:`evaluate_members` of the new state, its entries joined to the update's metrics.

    Why two programs: the update is the part that changes with the agent's config. Apart,
    the two compile in about the time of the fused program (19.5 s against 20.3 s for the
    reference environment on 2 cores), and the evaluation is compiled once for every config
    on the same environment: two configs 32.7 s against 40.5 s (``benchmarks/compile_time.py``).
    The training runs as fast (``benchmarks/train_speed.py``). Both are dispatched
    asynchronously, so the host loop still runs one update ahead. ``update_all`` sees the state
    without its ``evaluate`` (so that its program does not depend on it either).
    """
    new_state, metrics = update_all(state.replace(evaluate=None))
    new_state = new_state.replace(evaluate=state.evaluate)
    if state.evaluate is not None:
        metrics = {**metrics, **evaluate_members(new_state)}
    return new_state, metrics


def seed_params(state, i: int):
    """Policy parameters of member number ``i`` (its position in ``seeds``) of a batched state."""
    return jax.tree.map(lambda x: x[i], state.params)


def train_loop(update: Callable, state, num_updates: Optional[int] = None,
               callback: Optional[Callable[[Any, dict], Optional[bool]]] = None):
    """Run ``update`` from ``state.update`` until ``state.cfg.num_updates`` (or ``num_updates``
    more), on the host, with one update in flight ahead: see :func:`run_updates` for
    ``callback`` and the return values."""
    done = int(np.asarray(state.update).max())
    return run_updates(update, state, max(state.cfg.num_updates - done, 0), num_updates, callback)


class MemberSetup(NamedTuple):
    """What :func:`member_setup` builds for an agent's ``init``."""

    seeds: list
    envs: list
    cfgs: list
    keys: jax.Array           #: root key of every member
    numbers: dict             #: ``{"env": ..., section: ...}``, traced, leading axis members
    swept: tuple              #: the numbers that differ between members
    horizon: int              #: the longest episode of the members
    env_params: Any           #: the static environment record (placeholders for the numbers)
    cfg: Any                  #: the static agent config (placeholders for the numbers)
    env_state: Any            #: ``num_envs`` fresh environments of every member
    obs: jax.Array
    key: jax.Array            #: the run key of every member


def member_setup(seeds, env_params, cfg, cfg_cls, evaluate, section: str) -> MemberSetup:
    """Check the members of an agent's ``init`` (:func:`members`) and build their numbers,
    keys and fresh environments. ``section``: the key of the agent's numbers in
    ``state.numbers`` (what its checkpoints hold)."""
    seeds, envs, cfgs = members(seeds, env_params, cfg, cfg_cls, evaluate)
    numbers = {"env": stack_numbers([e.numbers() for e in envs]),
               section: stack_numbers([c.numbers() for c in cfgs])}
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    # The static parts hold placeholders for the numbers, so that runs differing only in
    # numbers (SNR, RMS, learning rate...) reuse one compiled update.
    static_cfg = cfgs[0].replace(**{k: getattr(cfg_cls, k) for k in cfg_cls.numeric_fields})
    traced = jax.tree.map(jnp.asarray, numbers)
    env_state, obs, key = init_member_envs(keys, traced["env"], envs[0].canonical(),
                                           static_cfg.num_envs)
    return MemberSetup(seeds, envs, cfgs, keys, traced, swept_numbers(numbers),
                       max(e.episode_length for e in envs), envs[0].canonical(), static_cfg,
                       env_state, obs, key)


def gaussian_log_prob(action, mean, log_std):
    """Log-density of a diagonal Gaussian, summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)
