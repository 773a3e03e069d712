"""The compiled update of the off-policy agents: the train state of several members, one
update (``steps_per_update`` iterations of an environment step, the buffer, the gradient
steps; then the evaluation), and the host loop over updates.

The gradient steps are the strategy's (``cfg.strategy.gradient_block``,
:mod:`~wavefront_rl.agents.offpolicy.strategies`); the exploration noise schedule, its ladder
over environments and the learning-rate schedule are shared (the Gymnasium trainer uses them
too).
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from .. import replay
from ..common import (MemberStateMethods, member_setup, split_seed_key, train_loop,
                      update_members, update_then_evaluate)
from ...env import core
from ...env.params import EnvParams
from .config import OffPolicyConfig
from .networks import (actor_outputs, init_params, preprocess, q_values, reduce_q,
                       scale_reward, transform_observation, transform_reward, update_normalizer)
from .strategies import optimizer


@struct.dataclass
class TrainState(MemberStateMethods):
    """Everything needed to resume a run bitwise (leading axis: members, once :func:`init`-ed).

    Attributes
    ----------
    params : dict
        ``{"actor", "critic", "log_alpha", "obs_norm"}``: networks, SAC temperature (log) and
        the running observation statistics (part of the policy: the actor sees normalised
        observations).
    opt_state : dict
        Adam states ``{"actor", "critic", "alpha"}``, learning rates in ``hyperparams``.
    buffer : replay.ReplayBuffer
        ``{"obs", "action", "reward"}`` of the last ``buffer_size`` transitions.
    env_state, obs, key, update, numbers, env_params, cfg, evaluate, swept, horizon
        As :class:`wavefront_rl.agents.ppo.TrainState`.
    """

    params: Any
    opt_state: Any
    buffer: replay.ReplayBuffer
    env_state: core.EnvState
    obs: jax.Array
    key: jax.Array
    update: jax.Array
    numbers: Any
    env_params: EnvParams = struct.field(pytree_node=False)
    cfg: OffPolicyConfig = struct.field(pytree_node=False)
    evaluate: Optional[Callable[..., dict]] = struct.field(pytree_node=False, default=None)
    swept: tuple = struct.field(pytree_node=False, default=())
    horizon: int = struct.field(pytree_node=False, default=4)


def init(seeds: Sequence[int], env_params=EnvParams(), cfg=OffPolicyConfig(),
         evaluate: Optional[Callable[..., dict]] = None) -> TrainState:
    """Initial train state of several members (leading axis ``len(seeds)``); the arguments are
    those of :func:`wavefront_rl.agents.ppo.init` (``cfg``: :class:`OffPolicyConfig`)."""
    m = member_setup(seeds, env_params, cfg, OffPolicyConfig, evaluate, "offpolicy")
    obs_size, n_act = m.envs[0].observation_size, m.envs[0].n_actuators
    params = jax.vmap(lambda k: init_params(split_seed_key(k)[0], obs_size, n_act, m.cfg))(m.keys)
    opt_state = jax.vmap(init_optimizers)(params)
    example = transition_example(obs_size, n_act)
    buffer = jax.vmap(lambda _: replay.init(m.cfg.buffer_size, example))(jnp.arange(len(m.seeds)))
    return TrainState(params, opt_state, buffer, m.env_state, m.obs, m.key,
                      jnp.zeros((len(m.seeds),), jnp.int32), m.numbers, m.env_params, m.cfg,
                      evaluate, m.swept, m.horizon)


def init_optimizers(params) -> dict:
    """The Adam states of one member: actor, critic, temperature."""
    tx = optimizer()
    return {"actor": tx.init(params["actor"]), "critic": tx.init(params["critic"]),
            "alpha": tx.init(params["log_alpha"])}


def transition_example(obs_size: int, n_act: int) -> dict:
    """One transition as the replay buffer stores it (zeros)."""
    return {"obs": jnp.zeros((obs_size,), jnp.float32),
            "action": jnp.zeros((n_act,), jnp.float32), "reward": jnp.zeros((), jnp.float32)}


def scheduled_exploration_std(steps_done, total_steps, cfg: OffPolicyConfig, exploration_std):
    """The noise std once ``steps_done`` of ``total_steps`` environment steps are collected:
    ``exploration_std``, or linear from it to ``cfg.exploration_std_final`` at the end."""
    std = jnp.asarray(exploration_std, jnp.float32)
    if cfg.exploration_std_final is None:
        return std
    progress = jnp.minimum(jnp.asarray(steps_done, jnp.float32)
                           / jnp.asarray(total_steps).astype(jnp.float32), 1.0)
    return std + (cfg.exploration_std_final - std) * progress


def exploration_ladder(exploration_std, cfg: OffPolicyConfig):
    """Noise std of each of the ``cfg.num_envs`` environments, shape ``(num_envs,)``:
    ``exploration_std`` for all, or geometrically spaced from it down to
    ``cfg.exploration_std_min`` (``exploration_std`` may be traced)."""
    std = jnp.asarray(exploration_std, jnp.float32)
    if cfg.exploration_std_min is None or cfg.num_envs == 1:
        return jnp.full((cfg.num_envs,), std)
    frac = jnp.arange(cfg.num_envs, dtype=jnp.float32) / (cfg.num_envs - 1)
    return std * (cfg.exploration_std_min / std) ** frac


def explore(params, x, prev, key, cfg: OffPolicyConfig, exploration_std):
    """An exploring action for preprocessed observations ``x`` (``prev``: the previous
    commands), the strategy's (``cfg.strategy.explore``): ``(action, std)``."""
    return cfg.strategy.explore(actor_outputs(params["actor"], x, prev, cfg), key,
                                exploration_std)


def learning_rates(steps_done, total_steps, cfg: OffPolicyConfig, hyper: dict) -> tuple:
    """``(critic_lr, actor_lr)`` once ``steps_done`` of ``total_steps`` environment steps are
    collected (``"linear"``: both rates times ``1 - steps_done / total_steps``, floored at 0).
    ``hyper``: the traced numbers (:meth:`OffPolicyConfig.numbers`); its ``lr_schedule`` (1 or
    0) picks the schedule, and ``total_steps`` may be traced."""
    linear = jnp.maximum(1.0 - jnp.asarray(steps_done, jnp.float32)
                         / jnp.asarray(total_steps).astype(jnp.float32), 0.0)
    frac = jnp.where(jnp.asarray(hyper["lr_schedule"]) > 0.5, linear, jnp.float32(1.0))
    return hyper["critic_learning_rate"] * frac, hyper["actor_learning_rate"] * frac


def _set_lr(opt_state, lr):
    return opt_state._replace(hyperparams=dict(opt_state.hyperparams,
                                               learning_rate=jnp.asarray(lr, jnp.float32)))


def with_learning_rates(opt_state: dict, critic_lr, actor_lr) -> dict:
    """The three Adam states with these rates (the temperature follows the actor's)."""
    return {"actor": _set_lr(opt_state["actor"], actor_lr),
            "critic": _set_lr(opt_state["critic"], critic_lr),
            "alpha": _set_lr(opt_state["alpha"], actor_lr)}


def gradient_steps(params, opt_state, buffer, key, cfg: OffPolicyConfig, n_actions: int):
    """One iteration's ``gradient_steps / policy_delay`` gradient blocks on the buffer (none
    applied before it holds ``learning_starts`` transitions); aux metrics averaged."""
    ready = buffer.size >= max(cfg.learning_starts, 1)

    def block(c, k):
        p, o, a = cfg.strategy.gradient_block(c[0], c[1], buffer, k, cfg, n_actions, ready)
        return (p, o), a

    (params, opt_state), aux = jax.lax.scan(
        block, (params, opt_state), jax.random.split(key, cfg.gradient_steps // cfg.policy_delay))
    return params, opt_state, jax.tree.map(jnp.mean, aux)


def _update_one(state: TrainState, t):
    """One update of one member; ``t`` the in-episode step shared by its environments."""
    cfg = state.cfg
    env = state.env_params.with_numbers(state.numbers["env"])
    hyper = state.numbers["offpolicy"]
    n, n_act = cfg.num_envs, env.n_actuators
    # the noise of an update: its progress when it starts
    exploration_std = scheduled_exploration_std(state.update * cfg.batch_size,
                                                hyper["total_timesteps"], cfg,
                                                hyper["exploration_std"])
    # the rates of an update: its progress once it is done
    critic_lr, actor_lr = learning_rates((state.update + 1) * cfg.batch_size,
                                         hyper["total_timesteps"], cfg, hyper)
    opt_state = with_learning_rates(state.opt_state, critic_lr, actor_lr)
    step_envs = jax.vmap(lambda k, s, a: core.step(k, s, a, env))
    key, k_iter = jax.random.split(state.key)

    def iteration(carry, k):
        params, opt_state, buffer, env_state, obs, t = carry
        k_act, k_step, k_reset, k_grad = jax.random.split(k, 4)
        if cfg.normalize_observations:
            params = dict(params, obs_norm=update_normalizer(
                params["obs_norm"], transform_observation(obs, n_act, cfg)))
        x = preprocess(params["obs_norm"], obs, n_act, cfg)
        action, std = explore(params, x, obs[..., -n_act:], k_act, cfg,
                               exploration_ladder(exploration_std, cfg))
        next_obs, next_state, reward, terminated, truncated, info = step_envs(
            jax.random.split(k_step, n), env_state, action)
        # the critic's error on transitions it has not been trained on yet
        q_fresh = reduce_q(q_values(params["critic"], x, action, cfg, params["actor"],
                                    obs[..., -n_act:]), cfg)
        target_fresh = scale_reward(params["reward_norm"], reward, cfg)
        if cfg.normalize_rewards:
            params = dict(params, reward_norm=update_normalizer(
                params["reward_norm"], transform_reward(reward, cfg)[:, None]))
        buffer = replay.add(buffer, {"obs": obs, "action": action, "reward": reward})
        t_next = t + 1
        episode_over = t_next >= env.episode_length
        next_obs, next_state = core.autoreset(k_reset, terminated | truncated, next_obs,
                                              next_state, env, any_done=episode_over)
        t_next = jnp.where(episode_over, 0, t_next)
        params, opt_state, aux = gradient_steps(params, opt_state, buffer, k_grad, cfg, n_act)
        aux.update(train_reward_mean=reward.mean(), train_strehl_mean=info["strehl"].mean(),
                   critic_error_fresh=jnp.sqrt(jnp.mean((q_fresh - target_fresh) ** 2)),
                   exploration_std=std.mean())
        return (params, opt_state, buffer, next_state, next_obs, t_next), aux

    carry = (state.params, opt_state, state.buffer, state.env_state, state.obs, t)
    (params, opt_state, buffer, env_state, obs, _), aux = jax.lax.scan(
        iteration, carry, jax.random.split(k_iter, cfg.steps_per_update))
    metrics = {k: v.mean() for k, v in aux.items()}
    metrics.update(timesteps=(state.update + 1) * cfg.batch_size,
                   critic_learning_rate=critic_lr, actor_learning_rate=actor_lr,
                   temperature=jnp.exp(params["log_alpha"]),
                   gradient_steps=jnp.float32(cfg.steps_per_update * cfg.gradient_steps))
    new_state = state.replace(params=params, opt_state=opt_state, buffer=buffer,
                              env_state=env_state, obs=obs, key=key, update=state.update + 1)
    return new_state, metrics


def update(state: TrainState):
    """One update of every member (see the package docstring), then ``state.evaluate``: two
    compiled programs (:func:`~wavefront_rl.agents.common.update_then_evaluate`).

    Returns ``(state, metrics)``; ``metrics`` (leading axis members): ``timesteps``,
    ``train_reward_mean``, ``train_strehl_mean`` (of the exploring policy), ``critic_loss``
    (reward MSE on replayed minibatches), ``critic_error_fresh`` (RMS error of ``Q`` on each
    iteration's new transitions before it trains on them: the critic's generalisation error),
    ``q_mean``, ``actor_loss``, ``entropy`` (SAC: ``-log pi`` of its samples), ``temperature``,
    ``exploration_std`` (TD3: the noise std; SAC: the mean policy std before the squash), the
    two learning rates, ``gradient_steps`` (critic steps in the update) and the entries of
    ``state.evaluate``.
    """
    return update_then_evaluate(_update_all, state)


@jax.jit
def _update_all(state: TrainState):
    return update_members(_update_one, state)


def train(state: TrainState, num_updates: Optional[int] = None,
          callback: Optional[Callable[[TrainState, dict], Optional[bool]]] = None):
    """Run :func:`update` until ``cfg.num_updates`` (or ``num_updates`` more) on the host: see
    :func:`wavefront_rl.agents.common.run_updates`."""
    return train_loop(update, state, num_updates, callback)
