"""Proximal Policy Optimisation in one file (PureJaxRL style), matching Stable-Baselines3 2.x.

The whole algorithm is here, top to bottom: configuration, networks, the Gaussian policy, the
pure loss / GAE pieces, the rollout with auto-reset and the PPO epochs. One call of
:func:`update` is one SB3 iteration (``collect_rollouts`` then ``train``) followed by the
evaluation the caller passed to :func:`init` (the paper's benchmark, in a training run): the
update is jit-compiled as one XLA program (``lax.scan`` over rollout steps, epochs and
minibatches) and ``vmap``-ed over seeds, the evaluation as a second one that every config on
the same environment shares. What is not the algorithm lives elsewhere: the benchmark in
:mod:`wavefront_rl.env.benchmark`, the host loop in :mod:`wavefront_rl.agents.common`, run
directories in :mod:`wavefront_rl.runs.trainer` and the testbed controller in
:mod:`wavefront_rl.runs.policy`.

Behaviour reproduced from SB3 ``PPO`` (``MlpPolicy``, defaults except those of the paper,
section 3.3: ``n_steps * n_envs = 8000``, ``batch_size = 500``, ``learning_rate`` 1e-3 decayed
linearly, ``gamma = 0``):

* separate actor and critic MLPs (``net_arch=dict(pi=[64, 64], vf=[64, 64])``), tanh, orthogonal
  init (gain ``sqrt 2`` hidden, 0.01 action mean, 1 value), zero biases;
* diagonal Gaussian with a state-independent learned ``log_std`` initialised to 0; sampled
  actions are clipped to ``[-1, 1]`` for the environment while the *unclipped* action and its
  log-probability are stored;
* on truncation ``reward += gamma * V(terminal_obs)``; GAE(lambda) with SB3's done handling;
* per epoch a fresh permutation of the buffer; per minibatch advantages normalised with the
  unbiased std (``ddof=1``) plus 1e-8; loss = clipped surrogate ``+ vf_coef * MSE(V, returns)
  - ent_coef * entropy`` (no value clipping); one global gradient-norm clip (torch's
  ``clip_grad_norm_``: factor ``max_norm / (norm + 1e-6)`` capped at 1) over all parameters,
  then Adam (eps 1e-5, SB3's PPO default; betas 0.9, 0.999);
* learning rate set before each update from SB3's progress remaining, counting the rollout just
  collected: ``lr = lr0 * (1 - timesteps_done / total_timesteps)``;
* logged metrics averaged like SB3's logger (``approx_kl`` over the last epoch only).

Known differences from SB3: random numbers (JAX threefry, not numpy/torch); the learning rate
of a last, partial update is clamped at 0 (SB3 would make it negative when ``total_timesteps`` is
not a multiple of the buffer size). ``target_kl`` early stopping is available and, as in SB3, off
by default; when on, a stopped update still computes the remaining minibatch gradients (and
discards them), because a compiled scan has a fixed length.

The environment is synchronous: every environment of every seed starts together and the
episodes have a fixed length and never terminate, so all environments truncate on the same step.
The auto-reset therefore runs under a ``lax.cond`` on that shared step (costing one extra
observation every ``episode_length`` steps instead of every step).

XLA:CPU caveat (jaxlib 0.10.2): programs holding LAPACK custom calls (QR) inside ``vmap``, or
such programs running concurrently, intermittently deadlock (every thread idle, the result never
ready). The orthogonal init therefore runs its QR in numpy (:func:`orthogonal_init`) and no
compiled program here contains one. The XLA flag
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` also avoided the hang in our tests.

Typical use::

    from wavefront_rl.agents import ppo
    from wavefront_rl.env.benchmark import benchmark_evaluator
    from wavefront_rl.env.params import EnvParams

    env = EnvParams()
    state = ppo.init([0, 1, 2], env, ppo.PPOConfig(),
                     evaluate=benchmark_evaluator(ppo.policy_mean, env))
    state, history = ppo.train(state, callback=lambda s, m: print(m["bench_strehl_mean"]))
    action = ppo.deterministic_action(common.seed_params(state, 0), observations)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from .._checks import is_int, is_real, require, to_python_scalars
from .common import (AgentConfigMethods, MemberStateMethods, gaussian_log_prob,
                     linear_schedule_flag, member_setup,
                     split_seed_key, step_count, train_loop, update_members, update_then_evaluate)
from ..networks import MLP, mlp_of
from ..env import core
from ..env.params import EnvParams

LR_SCHEDULES = ("linear", "constant")
#: PPOConfig fields that are only numbers: traced, so members of one program may differ in them
#: (``lr_schedule`` is traced as 1 for "linear", 0 for "constant": the reference and its
#: constant-rate variant train in one program).
NUMERIC_FIELDS = ("learning_rate", "clip_range", "lr_schedule")
#: Traced as well, but shared by the members of a program (the host loop runs
#: :attr:`PPOConfig.num_updates`): trainings of different lengths compile the same update, which
#: JAX's persistent compilation cache then serves.
SHARED_NUMERIC_FIELDS = ("total_timesteps",)
#: How the traced fields that are not floats become numbers.
NUMBER_CONVERTERS = {"lr_schedule": linear_schedule_flag, "total_timesteps": step_count}

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PPOConfig(AgentConfigMethods):
    """PPO hyperparameters (defaults: the paper's, i.e. SB3's PPO defaults except where noted).

    Parameters
    ----------
    num_envs : int
        Parallel environments per seed (SB3 ``n_envs``). Default 800.
    num_steps : int
        Steps per environment per rollout (SB3 ``n_steps``). Default 10, so the rollout buffer
        holds ``num_envs * num_steps = 8000`` transitions (paper). Only the product is the
        paper's; the split is free. With ``gamma = 0`` it does not change the algorithm at all
        (the advantage is ``r - V(s)``); with ``gamma > 0`` it sets how often a partial episode
        is bootstrapped at the end of a rollout. 800 x 10 rolls out about 20 % faster than
        80 x 100 on 2 CPU cores (larger batched environment steps, fewer scan iterations);
        episodes may span rollouts (10 is not a multiple of ``episode_length`` 4), as in SB3.
    minibatch_size : int
        Transitions per gradient step (SB3 ``batch_size``); must divide the buffer. Default 500.
    n_epochs : int
        Passes over the buffer per update. Default 10.
    learning_rate : float
        Initial Adam learning rate ``lr0``. Default 1e-3.
    lr_schedule : {"linear", "constant"}
        ``"linear"``: ``lr0 * (1 - timesteps_done / total_timesteps)`` (SB3 progress remaining,
        paper); ``"constant"``: ``lr0``.
    gamma : float
        Discount in [0, 1]. Default 0 (paper).
    gae_lambda : float
        GAE lambda in [0, 1]. Default 0.95.
    clip_range : float
        PPO ratio clip epsilon, > 0. Default 0.2.
    vf_coef : float
        Weight of the value MSE in the loss, >= 0. Default 0.5.
    ent_coef : float
        Weight of the entropy bonus, >= 0. Default 0.
    max_grad_norm : float
        Global gradient-norm clip over all parameters, > 0. Default 0.5.
    adam_eps : float
        Adam epsilon, > 0. Default 1e-5 (what SB3 passes to Adam for PPO).
    total_timesteps : int
        Training length in environment steps; sets the learning-rate decay and
        :attr:`num_updates`. Default 10 000 000 (paper).
    hidden_sizes : tuple of int
        Hidden layer widths, the same for actor and critic. Default ``(64, 64)``.
    log_std_init : float
        Initial value of the learned ``log_std``. Default 0.
    normalize_advantage : bool
        Normalise advantages per minibatch (SB3 default True).
    target_kl : float or None
        SB3's early stopping: within an update, the first minibatch whose approximate KL to the
        rollout policy exceeds ``1.5 * target_kl`` is not applied and the update ends there
        (a NaN KL also ends it; SB3 would go on).
        Default None (off, as in SB3 and the paper); an ablation knob, see docs/training.md.
    """

    num_envs: int = 800
    num_steps: int = 10
    minibatch_size: int = 500
    n_epochs: int = 10
    learning_rate: float = 1e-3
    lr_schedule: str = "linear"
    gamma: float = 0.0
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    total_timesteps: int = 10_000_000
    hidden_sizes: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0
    normalize_advantage: bool = True
    target_kl: Optional[float] = None

    numeric_fields = NUMERIC_FIELDS  # class attributes (unannotated: not fields)
    shared_numeric_fields = SHARED_NUMERIC_FIELDS
    number_converters = NUMBER_CONVERTERS

    def __post_init__(self):
        if isinstance(self.hidden_sizes, list):
            object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        to_python_scalars(self)
        _validate_config(self)

    @property
    def batch_size(self) -> int:
        """Transitions per rollout, ``num_envs * num_steps`` (SB3's buffer size)."""
        return self.num_envs * self.num_steps

    @property
    def num_minibatches(self) -> int:
        return self.batch_size // self.minibatch_size


def _validate_config(c: PPOConfig) -> None:
    """Raise ``ValueError`` naming the first bad parameter and its allowed range."""
    for name in ("num_envs", "num_steps", "n_epochs"):
        v = getattr(c, name)
        require(is_int(v) and v >= 1, name, "an integer >= 1", v)
    require(is_int(c.minibatch_size) and c.minibatch_size >= 2, "minibatch_size",
             "an integer >= 2 (advantages are normalised with ddof=1)", c.minibatch_size)
    require(c.batch_size % c.minibatch_size == 0, "minibatch_size",
             f"a divisor of num_envs * num_steps = {c.batch_size}", c.minibatch_size)
    require(is_real(c.learning_rate) and c.learning_rate > 0, "learning_rate",
             "a finite number > 0", c.learning_rate)
    require(c.lr_schedule in LR_SCHEDULES, "lr_schedule", f"one of {LR_SCHEDULES}",
             c.lr_schedule)
    for name in ("gamma", "gae_lambda"):
        v = getattr(c, name)
        require(is_real(v) and 0 <= v <= 1, name, "a number in [0, 1]", v)
    require(is_real(c.clip_range) and c.clip_range > 0, "clip_range", "a finite number > 0",
             c.clip_range)
    for name in ("vf_coef", "ent_coef"):
        v = getattr(c, name)
        require(is_real(v) and v >= 0, name, "a finite number >= 0", v)
    for name in ("max_grad_norm", "adam_eps"):
        v = getattr(c, name)
        require(is_real(v) and v > 0, name, "a finite number > 0", v)
    require(is_int(c.total_timesteps) and c.batch_size <= c.total_timesteps < 2**31,
             "total_timesteps", f"an integer in [num_envs * num_steps = {c.batch_size}, 2**31)",
             c.total_timesteps)
    require(isinstance(c.hidden_sizes, tuple) and len(c.hidden_sizes) >= 1
             and all(is_int(h) and h >= 1 for h in c.hidden_sizes), "hidden_sizes",
             "a non-empty tuple of integers >= 1", c.hidden_sizes)
    require(is_real(c.log_std_init), "log_std_init", "a finite number", c.log_std_init)
    require(isinstance(c.normalize_advantage, bool), "normalize_advantage", "a bool",
             c.normalize_advantage)
    require(c.target_kl is None or (is_real(c.target_kl) and c.target_kl > 0), "target_kl",
             "None (off) or a finite number > 0", c.target_kl)


# --------------------------------------------------------------------------------------------
# Networks and the Gaussian policy
# --------------------------------------------------------------------------------------------


def init_params(key, obs_size: int, action_size: int, cfg: PPOConfig):
    """Fresh policy parameters ``{"actor", "critic", "log_std"}`` for one seed (eager, host)."""
    k_actor, k_critic = jax.random.split(key)
    dummy = jnp.zeros((1, obs_size), jnp.float32)
    actor = MLP(cfg.hidden_sizes, action_size, 0.01).init(k_actor, dummy)["params"]
    critic = MLP(cfg.hidden_sizes, 1, 1.0).init(k_critic, dummy)["params"]
    log_std = jnp.full((action_size,), cfg.log_std_init, jnp.float32)
    return {"actor": actor, "critic": critic, "log_std": log_std}


def policy_mean(params, obs):
    """Mean action (unclipped) of the actor for observations ``(..., obs_size)``."""
    return mlp_of(params["actor"]).apply({"params": params["actor"]}, obs)


def value(params, obs):
    """Critic value ``V(obs)`` for observations ``(..., obs_size)``, shape ``(...)``."""
    return mlp_of(params["critic"]).apply({"params": params["critic"]}, obs)[..., 0]


def deterministic_action(params, obs):
    """The evaluation action: the policy mean clipped to ``[-1, 1]``."""
    return jnp.clip(policy_mean(params, obs), -1.0, 1.0)


def gaussian_entropy(log_std):
    """Entropy of a diagonal Gaussian, summed over the last axis."""
    return jnp.sum(0.5 + 0.5 * math.log(2.0 * math.pi) + log_std, axis=-1)


# --------------------------------------------------------------------------------------------
# Pure algorithm pieces (tested against numpy)
# --------------------------------------------------------------------------------------------


def gae(rewards, values, dones, last_value, gamma: float, gae_lambda: float):
    """GAE(lambda) advantages and returns, SB3's ``compute_returns_and_advantage``.

    Parameters
    ----------
    rewards, values, dones : arrays, shape ``(T, ...)``
        Per step: reward (already bootstrapped on truncation), ``V(obs_t)``, and whether the
        episode ended *after* step ``t`` (SB3's ``episode_starts[t + 1]``; ``dones`` for the
        last step).
    last_value : array, shape ``(...)``
        ``V`` of the observation following the last step.

    Returns
    -------
    advantages, returns : arrays, shape ``(T, ...)``; ``returns = advantages + values``.
    """
    not_done = 1.0 - dones.astype(rewards.dtype)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    deltas = rewards + gamma * next_values * not_done - values

    def back(carry, x):
        delta, nd = x
        carry = delta + gamma * gae_lambda * nd * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return adv, adv + values


def normalize_advantages(adv, eps: float = 1e-8):
    """``(adv - mean) / (std + eps)`` with the unbiased std (``ddof=1``), as SB3 (torch.std)."""
    return (adv - adv.mean()) / (jnp.std(adv, ddof=1) + eps)


def ppo_loss_terms(log_prob, old_log_prob, advantages, values, returns, entropy,
                   clip_range: float, vf_coef: float, ent_coef: float):
    """PPO loss of one minibatch from its per-sample terms (SB3 ``PPO.train``).

    ``advantages`` are used as given (normalise them first). ``entropy`` is per sample.

    Returns
    -------
    loss : scalar
        ``policy_loss + vf_coef * value_loss - ent_coef * mean(entropy)``.
    aux : dict
        ``policy_loss``, ``value_loss``, ``entropy`` (mean), ``approx_kl``
        (``mean(exp(r) - 1 - r)``, ``r`` the log-ratio) and ``clip_fraction``.
    """
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(advantages * ratio,
                            advantages * jnp.clip(ratio, 1.0 - clip_range, 1.0 + clip_range))
    policy_loss = -jnp.mean(surrogate)
    value_loss = jnp.mean((returns - values) ** 2)
    mean_entropy = jnp.mean(entropy)
    loss = policy_loss + vf_coef * value_loss - ent_coef * mean_entropy
    log_ratio = jax.lax.stop_gradient(log_ratio)
    ratio = jax.lax.stop_gradient(ratio)
    aux = {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": mean_entropy,
        "approx_kl": jnp.mean((jnp.exp(log_ratio) - 1.0) - log_ratio),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > clip_range).astype(jnp.float32)),
    }
    return loss, aux


def learning_rate_at(update_index, cfg: PPOConfig, numbers: Optional[dict] = None):
    """Learning rate of update ``update_index`` (0-based), SB3 progress-remaining semantics.

    ``lr0 * (1 - (update_index + 1) * batch_size / total_timesteps)`` for ``"linear"``
    (clamped at 0), ``lr0`` for ``"constant"``. ``numbers``: a member's traced
    ``learning_rate``, ``lr_schedule`` and ``total_timesteps`` (:meth:`PPOConfig.numbers`),
    default those of ``cfg``. Works on ints and (traced) arrays; the same float32 operations
    either way, so a traced schedule gives bit for bit the rate of a compiled-in one.
    """
    n = cfg.numbers() if numbers is None else numbers
    lr0 = jnp.asarray(n["learning_rate"], jnp.float32)
    total = jnp.asarray(n["total_timesteps"], jnp.int32)
    done = (jnp.asarray(update_index, jnp.int32) + 1) * cfg.batch_size
    remaining = jnp.maximum(total - done, 0).astype(jnp.float32)
    linear = lr0 * remaining / total.astype(jnp.float32)
    return jnp.where(jnp.asarray(n["lr_schedule"]) > 0.5, linear,
                     jnp.broadcast_to(lr0, jnp.shape(linear))).astype(jnp.float32)


def clip_by_global_norm_torch(max_norm: float) -> optax.GradientTransformation:
    """torch's ``clip_grad_norm_``: scale by ``min(1, max_norm / (global_norm + 1e-6))``."""

    def init_fn(params):
        del params
        return optax.EmptyState()

    def update_fn(updates, state, params=None):
        del params
        norm = optax.tree.norm(updates)
        scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
        return jax.tree.map(lambda g: g * scale.astype(g.dtype), updates), state

    return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    """Gradient clip then Adam, with the learning rate injected (``opt_state.hyperparams``)."""

    def chain(learning_rate):
        return optax.chain(clip_by_global_norm_torch(cfg.max_grad_norm),
                           optax.adam(learning_rate, b1=0.9, b2=0.999, eps=cfg.adam_eps))

    return optax.inject_hyperparams(chain)(learning_rate=jnp.float32(cfg.learning_rate))


# --------------------------------------------------------------------------------------------
# Train state
# --------------------------------------------------------------------------------------------


@struct.dataclass
class TrainState(MemberStateMethods):
    """Everything needed to resume a run bitwise (leading axis: seeds, once :func:`init`-ed).

    Attributes
    ----------
    params : dict
        ``{"actor", "critic", "log_std"}`` policy parameters.
    opt_state : optax state
        Gradient clip + Adam state, with the current learning rate in ``hyperparams``.
    env_state : EnvState
        The ``num_envs`` training environments.
    obs : (num_envs, obs_size) float32
        Their current observations.
    key : (2,) uint32
        Random key of the run (consumed and replaced each update).
    update : int32
        Updates done so far; ``timesteps = update * batch_size``.
    numbers : dict
        ``{"env": EnvParams.numbers(), "ppo": PPOConfig.numbers()}`` of every member (leading
        axis): the numeric parameters, traced, so members may differ in them.
    env_params, cfg
        Static configuration (part of the pytree structure, not leaves) shared by the members,
        with placeholders for the numbers (:meth:`EnvParams.canonical`): read those from
        ``numbers`` (:func:`member_env` inside a trace).
    evaluate : callable or None
        Static: ``evaluate(params, env, horizon) -> dict`` of scalar metrics for one member's
        parameters and environment (numbers traced), run after every update inside the compiled program
        (the caller chooses it, e.g. :func:`wavefront_rl.env.benchmark.benchmark_evaluator`);
        ``None``: none.
    swept : tuple of str
        Static: the ``"env.NAME"`` / ``"ppo.NAME"`` numbers that differ between members (the
        others enter the program unbatched, which keeps the shared auto-reset a real branch).
    horizon : int
        Static: the longest episode of the members (steps of the compiled evaluation).
    """

    params: Any
    opt_state: Any
    env_state: core.EnvState
    obs: jax.Array
    key: jax.Array
    update: jax.Array
    numbers: Any
    env_params: EnvParams = struct.field(pytree_node=False)
    cfg: PPOConfig = struct.field(pytree_node=False)
    evaluate: Optional[Callable[..., dict]] = struct.field(pytree_node=False, default=None)
    swept: tuple = struct.field(pytree_node=False, default=())
    horizon: int = struct.field(pytree_node=False, default=4)


def _init_networks(key, env_params: EnvParams, cfg: PPOConfig):
    """Parameters and optimiser state of one seed (eager: see :func:`orthogonal_init`)."""
    k_net, _, _ = split_seed_key(key)
    params = init_params(k_net, env_params.observation_size, env_params.n_actuators, cfg)
    return params, make_optimizer(cfg).init(params)


def init(seeds: Sequence[int], env_params=EnvParams(), cfg=PPOConfig(),
         evaluate: Optional[Callable[..., dict]] = None) -> TrainState:
    """Initial train state of several members (leading axis ``len(seeds)``).

    A member is a seed with its environment and hyperparameters; all members train side by side
    in one compiled program. They may differ in the numeric fields
    (:data:`wavefront_rl.env.params.NUMERIC_FIELDS`, :data:`NUMERIC_FIELDS`), which the program
    traces: a sweep over SNR, RMS, episode length, action scale or learning rate, times seeds,
    is one ``init`` and one compilation.

    Parameters
    ----------
    seeds : sequence of int
        Non-negative integers, one per member; seed ``s`` uses ``jax.random.PRNGKey(s)`` for
        the network init, the environments and the training randomness. Members with the
        same parameters must have distinct seeds.
    env_params : EnvParams or sequence of EnvParams
        One for every member, or one per member. An ``action_scale_nm`` of ``None`` is
        resolved here (:attr:`~wavefront_rl.env.params.EnvParams.resolved_action_scale_nm`).
    cfg : PPOConfig or sequence of PPOConfig
        Likewise.
    evaluate : callable, optional
        ``evaluate(params, env, horizon) -> dict`` for one member's parameters and
        environment (its numbers traced; ``horizon`` the longest episode of the members), run
        after every update (its entries join the update's metrics), e.g.
        ``benchmark_evaluator(ppo.policy_mean, env_params)`` for the paper's benchmark. It must be hashable and the same object for the same evaluation, since it
        is part of the compiled program's static structure.
    """
    m = member_setup(seeds, env_params, cfg, PPOConfig, evaluate, "ppo")
    # Members with the same seed and config start from the same networks: initialise each pair
    # once (a sweep such as pv_table has 50 members of one seed; each init is eager, ~0.3 s).
    pairs = [(int(s), c) for s, c in zip(m.seeds, m.cfgs)]
    nets = {}
    for pair, k in zip(pairs, m.keys):
        if pair not in nets:
            nets[pair] = _init_networks(k, m.envs[0], pair[1])
    params, opt_state = jax.tree.map(lambda *xs: jnp.stack(xs), *[nets[p] for p in pairs])
    update = jnp.zeros((len(m.seeds),), jnp.int32)
    return TrainState(params, opt_state, m.env_state, m.obs, m.key, update, m.numbers,
                      m.env_params, m.cfg, evaluate, m.swept, m.horizon)


# --------------------------------------------------------------------------------------------
# Rollout
# --------------------------------------------------------------------------------------------


class Transition(NamedTuple):
    """One rollout step of ``num_envs`` environments (stacked to ``(num_steps, num_envs, ...)``)."""

    obs: jax.Array         # observation the action was taken from
    action: jax.Array      # UNCLIPPED sampled action
    log_prob: jax.Array    # its log-probability
    log_prob_tiptilt: jax.Array  # the tip/tilt part of it (Noll 2, 3), for the KL diagnostics
    value: jax.Array       # V(obs)
    reward: jax.Array      # reward, + gamma * V(terminal obs) on truncation
    raw_reward: jax.Array  # the environment's reward
    done: jax.Array        # episode ended after this step (terminated or truncated)
    strehl: jax.Array      # noise-free Strehl after the step


def rollout(params, env_state, obs, key, t, env_params: EnvParams, cfg: PPOConfig):
    """Collect ``num_steps`` steps of ``num_envs`` environments with the stochastic policy.

    ``t`` is the step index within the episode shared by all environments: it must equal every
    ``env_state.time`` (true for states from :func:`init` / :func:`update`) and must not carry a
    batch axis under ``vmap``, since it drives the auto-reset ``lax.cond``. Truncated
    environments are reset to fresh screens (``core.reset``); the terminal observation is only
    used for the ``gamma * V(terminal_obs)`` bootstrap, skipped when ``gamma == 0``.

    Returns ``(traj, env_state, obs, t, last_done)``: the stacked :class:`Transition`, the
    environments and observations after the last step, and the updated shared step index.
    """
    n = cfg.num_envs
    step_envs = jax.vmap(lambda k, s, a: core.step(k, s, a, env_params))

    def one_step(carry, k):
        env_state, obs, t = carry
        k_act, k_step, k_reset = jax.random.split(k, 3)
        mean = policy_mean(params, obs)
        log_std = params["log_std"]
        v = value(params, obs)
        action = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape, mean.dtype)
        log_prob = gaussian_log_prob(action, mean, log_std)
        log_prob_tt = gaussian_log_prob(action[..., :2], mean[..., :2], log_std[:2])
        next_obs, next_state, reward, terminated, truncated, info = step_envs(
            jax.random.split(k_step, n), env_state, jnp.clip(action, -1.0, 1.0))
        done = terminated | truncated
        t_next = t + 1
        # the same for every environment (and, unless episode_length is swept, every member)
        episode_over = t_next >= env_params.episode_length

        boot_reward = reward
        if cfg.gamma != 0.0:  # SB3 timeout bootstrap on the terminal observation
            boot = truncated & ~terminated
            boot_reward = reward + jnp.where(boot, cfg.gamma * value(params, next_obs), 0.0)
        # every environment ends on the same step: the shared t (no seed axis) drives the reset
        next_obs, next_state = core.autoreset(k_reset, done, next_obs, next_state, env_params,
                                              any_done=episode_over)
        t_next = jnp.where(episode_over, 0, t_next)
        tr = Transition(obs, action, log_prob, log_prob_tt, v, boot_reward, reward, done,
                        info["strehl"])
        return (next_state, next_obs, t_next), tr

    keys = jax.random.split(key, cfg.num_steps)
    (env_state, obs, t), traj = jax.lax.scan(one_step, (env_state, obs, t), keys)
    return traj, env_state, obs, t, traj.done[-1]


def member_env(state: TrainState, numbers=None) -> EnvParams:
    """The environment of one member inside a trace: the static record with ``numbers``
    (default ``state.numbers["env"]``, unbatched) as its numeric fields."""
    return state.env_params.with_numbers(state.numbers["env"] if numbers is None else numbers)


# --------------------------------------------------------------------------------------------
# One update: rollout, GAE, epochs of minibatch Adam steps, evaluation
# --------------------------------------------------------------------------------------------


def _loss(params, batch, clip_range, cfg: PPOConfig):
    obs, action, old_log_prob, old_log_prob_tt, advantages, returns = batch
    mean = policy_mean(params, obs)
    log_std = params["log_std"]
    log_prob = gaussian_log_prob(action, mean, log_std)
    entropy = jnp.broadcast_to(gaussian_entropy(log_std), log_prob.shape)
    if cfg.normalize_advantage:
        advantages = normalize_advantages(advantages)
    loss, aux = ppo_loss_terms(log_prob, old_log_prob, advantages, value(params, obs), returns,
                               entropy, clip_range, cfg.vf_coef, cfg.ent_coef)
    # The diagonal Gaussian factorises, so the log-ratio splits into a tip/tilt part and the
    # rest; SB3's approximate KL of each part says which modes the update moves most.
    log_prob_tt = jax.lax.stop_gradient(
        gaussian_log_prob(action[..., :2], mean[..., :2], log_std[:2]))
    r_tt = log_prob_tt - old_log_prob_tt
    r_hi = jax.lax.stop_gradient(log_prob - old_log_prob) - r_tt
    aux["approx_kl_tiptilt"] = jnp.mean(jnp.expm1(r_tt) - r_tt)
    aux["approx_kl_higher"] = jnp.mean(jnp.expm1(r_hi) - r_hi)
    return loss, aux


def learn(params, opt_state, traj: Transition, last_value, key, learning_rate, cfg: PPOConfig,
          clip_range=None):
    """SB3's ``train()`` for one seed: GAE, then ``n_epochs`` passes of minibatch Adam steps.

    Parameters
    ----------
    params, opt_state
        Policy parameters and optimiser state before the update.
    traj : Transition
        The rollout, ``(num_steps, num_envs, ...)``.
    last_value : array ``(num_envs,)``
        ``V`` of the observations after the rollout.
    key : PRNG key
        For the per-epoch permutations.
    learning_rate : scalar
        Learning rate of this update (:func:`learning_rate_at`).
    clip_range : scalar, optional
        PPO clip epsilon (default ``cfg.clip_range``; traced for a sweep member).

    Returns
    -------
    params, opt_state
        After the update.
    aux : dict
        :func:`ppo_loss_terms` statistics, each ``(n_epochs, num_minibatches)``; with
        ``target_kl`` also ``evaluated`` and ``applied`` (1 where the minibatch was reached,
        resp. its step applied).
    returns : array ``(num_steps, num_envs)``
        GAE returns (targets of the critic).
    """
    advantages, returns = gae(traj.reward, traj.value, traj.done, last_value, cfg.gamma,
                              cfg.gae_lambda)
    hyper = dict(opt_state.hyperparams, learning_rate=jnp.asarray(learning_rate, jnp.float32))
    opt_state = opt_state._replace(hyperparams=hyper)
    tx = make_optimizer(cfg)
    clip_range = cfg.clip_range if clip_range is None else clip_range

    flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])
    data = (flat(traj.obs), flat(traj.action), flat(traj.log_prob), flat(traj.log_prob_tiptilt),
            flat(advantages), flat(returns))

    def minibatch_step(carry, idx):
        params, opt_state = carry
        batch = jax.tree.map(lambda x: x[idx], data)
        grads, aux = jax.grad(_loss, has_aux=True)(params, batch, clip_range, cfg)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), aux

    def minibatch_step_kl(carry, idx):
        # SB3's target_kl: stop at the first minibatch whose KL (before its step) is too large.
        params, opt_state, going = carry
        (new_params, new_opt), aux = minibatch_step((params, opt_state), idx)
        aux["evaluated"] = going.astype(jnp.float32)
        going = going & (aux["approx_kl"] <= 1.5 * cfg.target_kl)
        aux["applied"] = going.astype(jnp.float32)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(going, a, b), new, old)
        return (keep(new_params, params), keep(new_opt, opt_state), going), aux

    def epoch(carry, k):  # a fresh permutation of the whole buffer every epoch
        perm = jax.random.permutation(k, cfg.batch_size)
        step = minibatch_step if cfg.target_kl is None else minibatch_step_kl
        return jax.lax.scan(step, carry, perm.reshape(cfg.num_minibatches, cfg.minibatch_size))

    keys = jax.random.split(key, cfg.n_epochs)
    if cfg.target_kl is None:
        (params, opt_state), aux = jax.lax.scan(epoch, (params, opt_state), keys)
    else:
        (params, opt_state, _), aux = jax.lax.scan(epoch, (params, opt_state, jnp.array(True)),
                                                   keys)
    return params, opt_state, aux, returns


def _update_one(state: TrainState, t):
    """One SB3 iteration for one member; ``t`` is the in-episode step shared by its
    environments (unbatched unless ``episode_length`` is swept)."""
    cfg = state.cfg
    env_params = member_env(state)
    hyper = state.numbers["ppo"]
    key, k_roll, k_epochs = jax.random.split(state.key, 3)

    traj, env_state, obs, _, _ = rollout(state.params, state.env_state, state.obs, k_roll, t,
                                         env_params, cfg)
    # Learning rate for this update, from the timesteps including the rollout just collected.
    lr = learning_rate_at(state.update, cfg, hyper)
    params, opt_state, aux, returns = learn(state.params, state.opt_state, traj,
                                            value(state.params, obs), k_epochs, lr, cfg,
                                            hyper["clip_range"])

    y, v = returns.ravel(), traj.value.ravel()
    var_y = jnp.var(y)
    if cfg.target_kl is None:
        # Averaged over every minibatch of every epoch, except approx_kl: the last epoch (SB3).
        losses = {k: aux[k].mean() for k in ("policy_loss", "value_loss", "entropy", "clip_fraction")}
        for k in ("approx_kl", "approx_kl_tiptilt", "approx_kl_higher"):
            losses[k] = aux[k][-1].mean()
        losses["minibatch_steps"] = jnp.float32(cfg.n_epochs * cfg.num_minibatches)
    else:
        # As SB3 logs an early-stopped update: every minibatch evaluated (the stopping one
        # included); approx_kl over the last epoch that evaluated any.
        w = aux["evaluated"]
        losses = {k: (aux[k] * w).sum() / w.sum()
                  for k in ("policy_loss", "value_loss", "entropy", "clip_fraction")}
        last = jnp.max(jnp.where(w.sum(axis=1) > 0, jnp.arange(cfg.n_epochs), 0))
        for k in ("approx_kl", "approx_kl_tiptilt", "approx_kl_higher"):
            losses[k] = (aux[k][last] * w[last]).sum() / w[last].sum()
        losses["minibatch_steps"] = aux["applied"].sum()
    metrics = {
        "timesteps": (state.update + 1) * cfg.batch_size,
        "learning_rate": lr,
        "train_reward_mean": traj.raw_reward.mean(),
        "train_strehl_mean": traj.strehl.mean(),
        **losses,
        "explained_variance": jnp.where(var_y == 0, jnp.nan, 1.0 - jnp.var(y - v) / var_y),
        "std": jnp.exp(params["log_std"]).mean(),
        "std_tiptilt": jnp.exp(params["log_std"][:2]).mean(),
        "std_higher": (jnp.exp(params["log_std"][2:]).mean() if env_params.n_actuators > 2
                       else jnp.float32(jnp.nan)),
    }
    new_state = state.replace(params=params, opt_state=opt_state, env_state=env_state, obs=obs,
                              key=key, update=state.update + 1)
    return new_state, metrics


def update(state: TrainState):
    """One PPO update of every seed: rollout, GAE, ``n_epochs`` epochs, then ``state.evaluate``.

    Two compiled programs, dispatched asynchronously: the update, then the evaluation
    (:func:`~wavefront_rl.agents.common.update_then_evaluate`).

    Parameters
    ----------
    state : TrainState
        Batched over seeds (from :func:`init` or a previous :func:`update`). Not modified.

    Returns
    -------
    state : TrainState
    metrics : dict of arrays, leading axis seeds
        ``timesteps``, ``learning_rate``, ``train_reward_mean``, ``train_strehl_mean``,
        ``policy_loss``, ``value_loss``, ``entropy``, ``approx_kl`` (and its tip/tilt and
        higher-order parts ``approx_kl_tiptilt``, ``approx_kl_higher``), ``clip_fraction``,
        ``explained_variance``, ``std`` (the mean policy std, action units; ``std_tiptilt`` and
        ``std_higher`` per group) and the entries of ``state.evaluate``, if any.
    """
    return update_then_evaluate(_update_all, state)


@jax.jit
def _update_all(state: TrainState):
    return update_members(_update_one, state)


def train(state: TrainState, num_updates: Optional[int] = None,
          callback: Optional[Callable[[TrainState, dict], Optional[bool]]] = None):
    """Run :func:`update` from ``state.update`` until ``cfg.num_updates`` (or ``num_updates``
    more), on the host, with one update in flight ahead: see
    :func:`wavefront_rl.agents.common.run_updates` for ``callback`` and the return values."""
    return train_loop(update, state, num_updates, callback)


# --------------------------------------------------------------------------------------------
# The agent protocol (wavefront_rl.agents): what runs, policies and sweeps call
# --------------------------------------------------------------------------------------------

Config = PPOConfig
IMPLIED_FIELDS: tuple[str, ...] = ()
#: PPO's columns of ``metrics.csv`` (after the run's and the benchmark's): see :func:`update`.
METRICS_COLUMNS = (
    "train_reward_mean", "train_strehl_mean",
    "policy_loss", "value_loss", "entropy", "approx_kl", "approx_kl_tiptilt", "approx_kl_higher",
    "clip_fraction", "learning_rate", "std", "std_tiptilt", "std_higher",
    "minibatch_steps",
)


def make_config(name: str, **fields) -> PPOConfig:
    """A validated :class:`PPOConfig` (``name``: the agent's, ``"ppo"``)."""
    return PPOConfig(**fields)


def policy_function(cfg: PPOConfig):
    """The deterministic policy: :func:`policy_mean`, the unclipped mean (the environment clips
    it; the benchmark's clip fractions count the commands beyond ``[-1, 1]``)."""
    return policy_mean


def host_policy(params, cfg: PPOConfig):
    """The actor's tanh MLP in numpy float32 for one observation at a time: no JAX dispatch
    (the latency a testbed sees). Returns ``act(obs) -> unclipped command``."""
    actor = params["actor"]
    layers = [(np.asarray(actor[f"Dense_{i}"]["kernel"], np.float32),
               np.asarray(actor[f"Dense_{i}"]["bias"], np.float32)) for i in range(len(actor))]

    def act(x):
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i < len(layers) - 1:
                x = np.tanh(x)
        return x
    return act


def acting_params(params) -> dict:
    """What acting needs: the actor and its ``log_std`` (the critic only trains)."""
    return {"actor": params["actor"], "log_std": params["log_std"]}


def restore_params(params, env_params: EnvParams, cfg: PPOConfig, n_members: int) -> dict:
    """Parameters read from a file (leading axis members), checked against the run's networks:
    the actor and ``log_std``, and the critic where the file has one (``ValueError``)."""
    obs, act = env_params.observation_size, env_params.n_actuators
    sizes = (obs, *cfg.hidden_sizes)
    nets = [("actor", act)] + ([("critic", 1)] if "critic" in params else [])
    for net, out in nets:
        layers = [params[net][f"Dense_{i}"] for i in range(len(sizes))]
        if len(params[net]) != len(sizes):
            raise ValueError(f"{net} has {len(params[net])} layers, expected {len(sizes)}")
        for i, layer in enumerate(layers):
            width = sizes[i + 1] if i + 1 < len(sizes) else out
            ok = (np.shape(layer["kernel"]) == (n_members, sizes[i], width)
                  and np.shape(layer["bias"]) == (n_members, width))
            if not ok:
                raise ValueError(f"{net} layer {i} shape")
    if np.shape(params["log_std"]) != (n_members, act):
        raise ValueError("log_std shape")
    return params


def memory_estimate(env_params: EnvParams, cfg: PPOConfig, n_members: int) -> list:
    """The rollout buffer (observations, actions, log-probabilities, values, rewards) of every
    member, float32, and the environments' states."""
    per_step = env_params.observation_size + env_params.n_actuators + 6
    rollout = 4 * n_members * cfg.batch_size * per_step
    envs = 4 * n_members * cfg.num_envs * (env_params.observation_size + 4 * env_params.n_modes)
    return [(rollout, f"the rollout buffers of {n_members} member(s)", "num_envs or num_steps"),
            (envs, "the environments", "num_envs")]
