"""Sample-efficient off-policy actor-critics for the gamma = 0 problem (TD3- and SAC-style).

With ``gamma = 0`` (the paper's choice) every step is a contextual bandit: the best action
maximises the immediate reward, so the critic ``Q(o, a) = E[r | o, a]`` is a plain regression of
the reward, with no bootstrapping, no target networks and no overestimation feedback loop. What
makes these agents sample-efficient against PPO is that every transition is kept in a replay
buffer and reused many times (the replay ratio ``gradient_steps * minibatch_size / num_envs``,
about 10 by default), and that the actor follows the critic's action gradient instead of a
likelihood-ratio estimate.

Three algorithms (``algorithm``, set by the agent's name: ``--agent td3 | sac | naf``):

``"td3"``
    Deterministic actor ``a = mu(o)`` (tanh output), Gaussian exploration noise of fixed std
    ``exploration_std`` (action units), trained by the deterministic policy gradient: maximise
    the critic ensemble's value at ``(o, mu(o))``, one actor step every ``policy_delay`` critic
    steps (Fujimoto et al. 2018, TD3; its target networks and target-policy smoothing only serve
    the bootstrap and are left out).
``"sac"``
    Stochastic tanh-squashed Gaussian actor, entropy-regularised, with the temperature tuned to
    a target entropy (Haarnoja et al. 2018, SAC v2); the evaluation action is ``tanh(mean)``.
    Exploration is learned instead of set.

Both use an ensemble of ``n_critics`` layer-normalised MLP critics (layer normalisation keeps
high replay ratios stable: Ball et al. 2023, Hiraoka et al. 2022, DroQ) whose mean (or min,
``critic_reduce``) the actor maximises, observation preprocessing (square root or log of the
intensities, running normalisation) and an MLP or small CNN encoder.

One :func:`update` is ``steps_per_update`` iterations of: one step of the ``num_envs``
environments with the exploring policy, the transitions added to the buffer, then
``gradient_steps`` critic steps and ``gradient_steps / policy_delay`` actor steps on minibatches
drawn from the buffer; then the evaluation the caller passed to :func:`init` (the paper's
benchmark, in a training run). It is one jit-compiled XLA program (``lax.scan`` over
iterations and gradient steps), ``vmap``-ed over members (seeds x numeric parameters) exactly as
:mod:`wavefront_rl.agents.ppo`, whose :class:`~wavefront_rl.agents.ppo.TrainState` interface
this module's mirrors (``update``, ``params``, ``numbers``, ``swept``, ``cfg.batch_size``...).

The agent learns only from observations and rewards, through the same environment functions
as PPO, so it can train through the Gymnasium interface against a real instrument too (slowly:
one gradient step per few frames).

Typical use::

    from wavefront_rl.agents import offpolicy
    from wavefront_rl.env.benchmark import benchmark_evaluator
    from wavefront_rl.env.params import EnvParams

    cfg = offpolicy.OffPolicyConfig(algorithm="td3")
    env = EnvParams()
    state = offpolicy.init([0, 1, 2], env, cfg,
                           evaluate=benchmark_evaluator(offpolicy.policy_function(cfg), env))
    state, history = offpolicy.train(state)

The package, bottom to top: :mod:`.networks` (preprocessing, encoder, actor, critic),
:mod:`.strategies` (what TD3, SAC and NAF each do their own way: one small object per
algorithm, ``cfg.strategy``), :mod:`.config` (:class:`OffPolicyConfig` and its validation),
:mod:`.update` (the train state and the compiled update) and :mod:`.gymnasium` (training one
frame at a time on the host); this module holds the agent protocol
(:mod:`wavefront_rl.agents`) and names everything public.
"""

from __future__ import annotations

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from ...env.params import EnvParams
from .config import (ALGORITHMS, CRITIC_REDUCTIONS, ENCODERS, LR_SCHEDULES, NAF_PRECISIONS,
                     NUMBER_CONVERTERS, NUMERIC_FIELDS, OBS_TRANSFORMS, REWARD_TRANSFORMS,
                     SHARED_NUMERIC_FIELDS, OffPolicyConfig)
from .gymnasium import (GymnasiumState, checkpoint_dict, complete_params, empty_buffer,
                        fill_buffer, from_checkpoint_dict, train_gymnasium,
                        train_gymnasium_state)
from .networks import (LOG_FLOOR, STREHL_FLOOR, Actor, Critic, Encoder, acting_params,
                       actor_outputs, critic_loss, deterministic_action, init_normalizer,
                       init_params, n_actions_of, policy_function, preprocess, q_values,
                       reduce_q, scale_reward, transform_observation, transform_reward,
                       update_normalizer)
from .strategies import (DEFAULT_PRECISION_RANK, NAF, SAC, STRATEGIES, TD3, Strategy,
                         init_precision, naf_advantage, naf_precision_matrix, target_entropy)
from .update import (TrainState, explore, exploration_ladder, init, learning_rates,
                     scheduled_exploration_std, train, update)

# --------------------------------------------------------------------------------------------
# The agent protocol (wavefront_rl.agents): what runs, policies and sweeps call
# --------------------------------------------------------------------------------------------

Config = OffPolicyConfig
#: ``algorithm`` is the agent's name (td3, sac, naf), not written in a run's configuration.
IMPLIED_FIELDS = ("algorithm",)
#: The off-policy agents' columns of ``metrics.csv`` (after the run's and the benchmark's):
#: see :func:`update`.
METRICS_COLUMNS = (
    "train_reward_mean", "train_strehl_mean",
    "critic_loss", "critic_error_fresh", "q_mean", "actor_loss", "entropy", "temperature",
    "exploration_std", "critic_learning_rate", "actor_learning_rate", "gradient_steps",
)


def make_config(name: str, **fields) -> OffPolicyConfig:
    """A validated :class:`OffPolicyConfig` for the agent ``name`` (its ``algorithm``)."""
    return OffPolicyConfig(algorithm=name, **fields)


def host_policy(params, cfg: OffPolicyConfig):
    """None: the off-policy actors act through their jitted :func:`policy_function`."""
    return None


def restore_params(params, env_params: EnvParams, cfg: OffPolicyConfig, n_members: int) -> dict:
    """Parameters read from a file (leading axis members) in the structure and shapes of the
    run's networks: the acting part (:func:`acting_params`) and, where the file has them, the
    rest (``ValueError`` otherwise)."""
    obs, act = env_params.observation_size, env_params.n_actuators
    full = jax.eval_shape(jax.vmap(lambda k: init_params(k, obs, act, cfg)),
                          jnp.zeros((n_members, 2), jnp.uint32))
    missing = [k for k in acting_params(full) if k not in params]
    if missing:
        raise ValueError(f"no {', '.join(missing)} parameters")
    template = {k: v for k, v in full.items() if k in params}
    restored = flax.serialization.from_state_dict(template, params)
    for want, got in zip(jax.tree.leaves(template), jax.tree.leaves(restored)):
        if tuple(want.shape) != tuple(np.shape(got)):
            raise ValueError(f"a parameter has shape {np.shape(got)}, expected {want.shape}")
    return restored


def memory_estimate(env_params: EnvParams, cfg: OffPolicyConfig, n_members: int) -> list:
    """The replay buffer of every member (float32 observation, action, reward per transition),
    the minibatches of one gradient step and the environments' states."""
    per_transition = env_params.observation_size + env_params.n_actuators + 1
    buffer = 4 * n_members * cfg.buffer_size * per_transition
    # a minibatch is gathered, preprocessed and differentiated through: a few copies of it
    minibatch = 4 * 4 * n_members * cfg.minibatch_size * per_transition
    envs = 4 * n_members * cfg.num_envs * (env_params.observation_size + 4 * env_params.n_modes)
    return [(buffer, f"the replay buffers of {n_members} member(s)", "buffer_size"),
            (minibatch, "the minibatches", "minibatch_size"),
            (envs, "the environments", "num_envs")]
