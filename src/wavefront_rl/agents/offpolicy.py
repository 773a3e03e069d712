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
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Any, Callable, Optional, Sequence

import flax.linen as nn
import flax.serialization
import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from .._checks import is_int, is_real, require, to_python_scalars
from . import replay
from .common import (AgentConfigMethods, MemberStateMethods, gaussian_log_prob,
                     linear_schedule_flag, member_setup, split_seed_key, step_count,
                     train_loop, update_members, update_then_evaluate)
from ..networks import image_patches
from ..env import core
from ..env.params import EnvParams

ALGORITHMS = ("td3", "sac", "naf")
REWARD_TRANSFORMS = ("identity", "log_strehl")
OBS_TRANSFORMS = ("identity", "sqrt", "log")
ENCODERS = ("mlp", "cnn", "shared")
NAF_PRECISIONS = ("diagonal", "low_rank", "full")
#: Rank of the low-rank part of NAF's ``"low_rank"`` precision when ``naf_precision_rank`` is None.
DEFAULT_PRECISION_RANK = 8
CRITIC_REDUCTIONS = ("mean", "min")
LR_SCHEDULES = ("constant", "linear")
#: OffPolicyConfig fields that are only numbers: traced, so members of one program may differ
#: (``lr_schedule`` is traced as 1 for "linear", 0 for "constant").
NUMERIC_FIELDS = ("critic_learning_rate", "actor_learning_rate", "exploration_std", "lr_schedule")
#: Traced as well, but shared by the members of a program (the host loop runs
#: ``num_updates``): trainings of different lengths compile the same update.
SHARED_NUMERIC_FIELDS = ("total_timesteps",)
#: How the traced fields that are not floats become numbers.
NUMBER_CONVERTERS = {"lr_schedule": linear_schedule_flag, "total_timesteps": step_count}
#: Floor of the log transform, in units of the channel's normalisation peak.
LOG_FLOOR = 1e-3
#: Floor of the Strehl ratio read back from the reward by the ``log_strehl`` transform.
STREHL_FLOOR = 1e-3

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig(AgentConfigMethods):
    """Hyperparameters of the off-policy agents (defaults: tuned on the reference problem,
    see docs/agents.md).

    Parameters
    ----------
    algorithm : {"td3", "sac", "naf"}
        Deterministic policy gradient with Gaussian exploration noise, entropy-regularised
        stochastic actor with a learned temperature, or the quadratic-advantage critic whose
        maximiser is the policy (docs/agents.md). Default "td3" (the CLI's ``--agent`` sets it).
    num_envs : int
        Environments per seed, stepped together. Default 100.
    steps_per_update : int
        Iterations (one step of every environment, then the gradient steps) per
        :func:`update`, i.e. per row of ``metrics.csv``. Default 100, so an update is
        ``num_envs * steps_per_update = 10 000`` environment steps.
    gradient_steps : int
        Critic steps per iteration (per ``num_envs`` new transitions). Default 8.
    policy_delay : int
        Critic steps per actor step; must divide ``gradient_steps``. Default 2.
    minibatch_size : int
        Transitions per gradient step. Default 256.
    buffer_size : int
        Replay capacity in transitions (the oldest are overwritten). Default 100 000.
    learning_starts : int
        Environment steps collected before the first gradient step. Default 2 000.
    critic_learning_rate, actor_learning_rate : float
        Adam learning rates (the temperature uses the actor's). Default 3e-4 both.
    lr_schedule : {"constant", "linear"}
        ``"linear"`` decays both rates to 0 at ``total_timesteps``. Default "linear".
    critic_hidden_sizes, actor_hidden_sizes : tuple of int
        Hidden widths (ReLU). Default ``(256, 256)`` both.
    n_critics : int
        Critics in the ensemble (independent inits, same minibatches). Default 2.
    critic_reduce : {"mean", "min"}
        How the actor combines the ensemble. Default "mean" (no bootstrap to bias).
    critic_layer_norm : bool
        LayerNorm after every hidden layer of the critics. Default True.
    exploration_std : float
        TD3: std of the Gaussian action noise, action units (the DM scale is
        ``action_scale_nm`` nm per unit). Default 0.1 (for NAF, 0.1 learned faster than
        0.05 and 0.2 on the reference problem).
    exploration_std_final : float or None
        TD3 and NAF: the noise std decays linearly with training progress (as the linear
        learning-rate schedule does) from ``exploration_std`` to this value at
        ``total_timesteps``, so that late in training, when the learning rates are small, the
        critic sees the states near the correction that the deterministic policy reaches.
        Default None: constant. (NAF, reference problem: 0.898 against 0.921 at 150 k steps
        decaying to 0.01, with better training frames; docs/agents.md.)
    exploration_std_min : float or None
        TD3 and NAF: give each of the ``num_envs`` environments its own noise std, spaced
        geometrically from ``exploration_std`` (environment 0) down to this value (the last),
        as Ape-X gives each actor its own epsilon (Horgan et al. 2018). The noise of a step
        sets the residual the next step starts from, so with one std the critic never sees
        states closer to the correction than that noise (31 nm RMS at 0.1 on the reference
        problem) while the deterministic policy's last steps end near 9 nm; the quiet
        environments fill that gap. Through :func:`train_gymnasium` (one environment) the
        std changes per episode, cycling through the same ladder. Default None: every
        environment uses ``exploration_std``. With ``exploration_std_final`` the ladder's top
        follows that schedule and its bottom stays here. (NAF, reference problem: a ladder
        down to 0.01 learned slower, 0.644 against 0.850 at 70 k steps; docs/agents.md.)
    target_entropy : float or None
        SAC: target entropy per action dimension (nats); None: ``-1`` per dimension, the usual
        ``-n_actions``. Lower asks for a narrower policy.
    init_temperature : float
        SAC: initial entropy temperature ``alpha``. Default 0.01.
    obs_transform : {"identity", "sqrt", "log"}
        Applied to the image pixels before normalisation: ``sign(x) sqrt(|x|)``, or
        ``log10(max(x, 1e-3))`` (intensities are in units of the unaberrated peak).
        Default "sqrt".
    normalize_observations : bool
        Running mean / std normalisation of the (transformed) observation, updated from the
        training observations, clipped to +-10 std. Default True.
    normalize_rewards : bool
        Fit the critics to the reward standardised by its running mean and std (the argmax
        is unchanged). Early rewards all lie near -1 (SR ~ 0.01 at 125 nm) and differ by a few
        thousandths, below an unscaled critic's error; PPO gets the same effect from its
        per-minibatch advantage normalisation. Default True.
    residual_actor : bool
        The actor outputs a change of the previous command (the last entries of the
        observation) instead of the command itself: ``mu = tanh(atanh(0.999 prev) + net(o))``.
        Keeping the command then costs nothing and the network learns only the correction
        from the images. Default True.
    reward_transform : {"identity", "log_strehl"}
        ``"log_strehl"``: the critics regress ``ln SR`` with ``SR = 1 - (-r)^(5/2)`` (the
        inverse of the environment's reward, floored at 1e-3), which the Marechal
        approximation ``SR ~ exp(-phase variance)`` makes a quadratic function of the command:
        the shape NAF's critic assumes. Uses the reward only. Default "log_strehl".
    encoder : {"mlp", "cnn", "shared"}
        ``"cnn"``: two 3x3 convolutions (16 and 32 channels, the second with stride 2) over the
        two images before the MLP, for actor and critic alike. ``"shared"`` (NAF only): the
        actor's first hidden layer is also the value networks' input (NAF's one network, as in
        Gu et al. 2016), so the observation's largest matrix product, ``obs_size x 256``, is
        done once instead of once per network: on large detectors the learner's cost
        (benchmarks/encoder_speed.py). Default "mlp".
    naf_precision : {None, "diagonal", "low_rank", "full"}
        NAF: the precision ``P`` of its quadratic advantage ``-(a - mu)^T P (a - mu)``, learned
        and constant over observations. ``"diagonal"`` (None, the default): ``diag(exp(l))``,
        decoupled coordinates, exact for an ideal mirror on orthonormal modes.
        ``"low_rank"``: ``diag(exp(l)) + U U^T``, ``U`` of ``naf_precision_rank`` columns.
        ``"full"``: ``L L^T``, ``L`` lower triangular with a positive diagonal (``n_actions^2 / 2``
        numbers). Coupled coordinates (the actuators of a mirror whose influence functions
        overlap: the Strehl's curvature is their Gram matrix) need one of the last two.
    naf_precision_rank : int or None
        Columns of ``U`` for ``naf_precision = "low_rank"``; None: 8.
    total_timesteps : int
        Environment steps per seed. Default 1 000 000.
    """

    algorithm: str = "td3"
    num_envs: int = 100
    steps_per_update: int = 100
    gradient_steps: int = 8
    policy_delay: int = 2
    minibatch_size: int = 256
    buffer_size: int = 100_000
    learning_starts: int = 2_000
    critic_learning_rate: float = 3e-4
    actor_learning_rate: float = 3e-4
    lr_schedule: str = "linear"
    critic_hidden_sizes: tuple[int, ...] = (256, 256)
    actor_hidden_sizes: tuple[int, ...] = (256, 256)
    n_critics: int = 2
    critic_reduce: str = "mean"
    critic_layer_norm: bool = True
    exploration_std: float = 0.1
    exploration_std_final: Optional[float] = None
    exploration_std_min: Optional[float] = None
    target_entropy: Optional[float] = None
    init_temperature: float = 0.01
    obs_transform: str = "sqrt"
    normalize_observations: bool = True
    normalize_rewards: bool = True
    residual_actor: bool = True
    reward_transform: str = "log_strehl"
    encoder: str = "mlp"
    naf_precision: Optional[str] = None
    naf_precision_rank: Optional[int] = None
    total_timesteps: int = 1_000_000

    numeric_fields = NUMERIC_FIELDS  # class attributes (unannotated: not fields)
    shared_numeric_fields = SHARED_NUMERIC_FIELDS
    number_converters = NUMBER_CONVERTERS

    def __post_init__(self):
        for name in ("critic_hidden_sizes", "actor_hidden_sizes"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        to_python_scalars(self)
        _validate_config(self)

    @property
    def batch_size(self) -> int:
        """Environment steps per update, ``num_envs * steps_per_update``."""
        return self.num_envs * self.steps_per_update

    @property
    def replay_ratio(self) -> float:
        """Times each transition is drawn on average, ``gradient_steps * minibatch_size / num_envs``."""
        return self.gradient_steps * self.minibatch_size / self.num_envs


def _validate_config(c: OffPolicyConfig) -> None:
    """Raise ``ValueError`` naming the first bad parameter and its allowed range."""
    require(c.algorithm in ALGORITHMS, "algorithm", f"one of {ALGORITHMS}", c.algorithm)
    for name in ("num_envs", "steps_per_update", "gradient_steps", "policy_delay", "n_critics"):
        v = getattr(c, name)
        require(is_int(v) and v >= 1, name, "an integer >= 1", v)
    require(c.gradient_steps % c.policy_delay == 0, "policy_delay",
            f"a divisor of gradient_steps = {c.gradient_steps}", c.policy_delay)
    require(is_int(c.minibatch_size) and c.minibatch_size >= 1, "minibatch_size",
            "an integer >= 1", c.minibatch_size)
    require(is_int(c.buffer_size) and c.buffer_size >= c.num_envs, "buffer_size",
            f"an integer >= num_envs = {c.num_envs}", c.buffer_size)
    require(c.minibatch_size <= c.buffer_size, "minibatch_size",
            f"an integer in [1, buffer_size = {c.buffer_size}] (a minibatch is drawn from the "
            "buffer)", c.minibatch_size)
    require(is_int(c.learning_starts) and 0 <= c.learning_starts <= c.buffer_size,
            "learning_starts", f"an integer in [0, buffer_size = {c.buffer_size}]",
            c.learning_starts)
    for name in ("critic_learning_rate", "actor_learning_rate"):
        v = getattr(c, name)
        require(is_real(v) and 0 < v < 1, name, "a number in (0, 1)", v)
    require(c.lr_schedule in LR_SCHEDULES, "lr_schedule", f"one of {LR_SCHEDULES}",
            c.lr_schedule)
    for name in ("critic_hidden_sizes", "actor_hidden_sizes"):
        v = getattr(c, name)
        require(isinstance(v, tuple) and len(v) >= 1 and all(is_int(h) and h >= 1 for h in v),
                name, "a non-empty tuple of integers >= 1", v)
    require(c.critic_reduce in CRITIC_REDUCTIONS, "critic_reduce",
            f"one of {CRITIC_REDUCTIONS}", c.critic_reduce)
    require(isinstance(c.critic_layer_norm, bool), "critic_layer_norm", "a bool",
            c.critic_layer_norm)
    require(is_real(c.exploration_std) and 0 <= c.exploration_std <= 1, "exploration_std",
            "a number in [0, 1] (action units)", c.exploration_std)
    if c.exploration_std_final is not None:
        require(c.algorithm != "sac", "exploration_std_final",
                "None for sac (its policy's own std explores)", c.exploration_std_final)
        require(is_real(c.exploration_std_final) and 0 <= c.exploration_std_final <= c.exploration_std,
                "exploration_std_final",
                f"None or a number in [0, exploration_std = {c.exploration_std}]",
                c.exploration_std_final)
    if c.exploration_std_min is not None:
        require(c.algorithm != "sac", "exploration_std_min",
                "None for sac (its policy's own std explores)", c.exploration_std_min)
        require(is_real(c.exploration_std_min) and 0 < c.exploration_std_min <= c.exploration_std,
                "exploration_std_min",
                f"None or a number in (0, exploration_std = {c.exploration_std}]",
                c.exploration_std_min)
        if c.exploration_std_final is not None:
            require(c.exploration_std_min <= c.exploration_std_final, "exploration_std_min",
                    f"at most exploration_std_final = {c.exploration_std_final}",
                    c.exploration_std_min)
    require(c.target_entropy is None or (is_real(c.target_entropy) and -20 <= c.target_entropy <= 2),
            "target_entropy", "None or a number in [-20, 2] (nats per action dimension)",
            c.target_entropy)
    require(is_real(c.init_temperature) and c.init_temperature > 0, "init_temperature",
            "a finite number > 0", c.init_temperature)
    require(c.obs_transform in OBS_TRANSFORMS, "obs_transform", f"one of {OBS_TRANSFORMS}",
            c.obs_transform)
    for name in ("normalize_observations", "normalize_rewards", "residual_actor"):
        require(isinstance(getattr(c, name), bool), name, "a bool", getattr(c, name))
    require(c.encoder in ENCODERS, "encoder", f"one of {ENCODERS}", c.encoder)
    require(c.encoder != "shared" or c.algorithm == "naf", "encoder",
            "'mlp' or 'cnn' unless algorithm = 'naf' ('shared' needs NAF's single loss)",
            c.encoder)
    if c.naf_precision is not None:
        require(c.algorithm == "naf", "naf_precision", "None unless algorithm = 'naf'",
                c.naf_precision)
        require(c.naf_precision in NAF_PRECISIONS, "naf_precision",
                f"None or one of {NAF_PRECISIONS}", c.naf_precision)
    if c.naf_precision_rank is not None:
        require(c.naf_precision == "low_rank", "naf_precision_rank",
                "None unless naf_precision = 'low_rank'", c.naf_precision_rank)
        require(is_int(c.naf_precision_rank) and 1 <= c.naf_precision_rank <= 4096,
                "naf_precision_rank", "an integer in [1, 4096]", c.naf_precision_rank)
    require(c.reward_transform in REWARD_TRANSFORMS, "reward_transform",
            f"one of {REWARD_TRANSFORMS}", c.reward_transform)
    require(is_int(c.total_timesteps) and c.batch_size <= c.total_timesteps < 2**31,
            "total_timesteps",
            f"an integer in [num_envs * steps_per_update = {c.batch_size}, 2**31)",
            c.total_timesteps)
    if c.learning_starts < c.minibatch_size:
        warnings.warn(f"learning_starts = {c.learning_starts} is below minibatch_size = "
                      f"{c.minibatch_size}: the first minibatches repeat the few transitions "
                      "collected (raise learning_starts to at least minibatch_size)",
                      stacklevel=4)


# --------------------------------------------------------------------------------------------
# Observation preprocessing and networks
# --------------------------------------------------------------------------------------------


def _n_image(obs_size: int, n_actions: int) -> int:
    return obs_size - n_actions


def transform_observation(obs, n_actions: int, cfg: OffPolicyConfig):
    """The image pixels of ``obs (..., obs_size)`` through ``cfg.obs_transform`` (the previous
    command, the last ``n_actions`` entries, is left as it is)."""
    if cfg.obs_transform == "identity":
        return obs
    n_img = _n_image(obs.shape[-1], n_actions)
    img, cmd = obs[..., :n_img], obs[..., n_img:]
    if cfg.obs_transform == "sqrt":
        img = jnp.sign(img) * jnp.sqrt(jnp.abs(img))
    else:
        img = jnp.log10(jnp.maximum(img, LOG_FLOOR))
    return jnp.concatenate([img, cmd], axis=-1)


def init_normalizer(obs_size: int) -> dict:
    """Running statistics ``{"mean", "m2", "count"}`` of nothing yet."""
    return {"mean": jnp.zeros((obs_size,), jnp.float32), "m2": jnp.zeros((obs_size,), jnp.float32),
            "count": jnp.zeros((), jnp.float32)}


def update_normalizer(stats: dict, x) -> dict:
    """Merge a batch ``x (n, obs_size)`` into the running statistics (Chan et al.'s parallel
    update of the mean and the sum of squared deviations)."""
    n = jnp.float32(x.shape[0])
    mean_b = x.mean(axis=0)
    m2_b = ((x - mean_b) ** 2).sum(axis=0)
    count = stats["count"] + n
    delta = mean_b - stats["mean"]
    mean = stats["mean"] + delta * n / count
    m2 = stats["m2"] + m2_b + delta**2 * stats["count"] * n / count
    return {"mean": mean, "m2": m2, "count": count}


def transform_reward(reward, cfg: OffPolicyConfig):
    """The reward through ``cfg.reward_transform`` (``"log_strehl"``: ``ln SR`` read back from
    ``r = -(1 - SR)^(2/5)``)."""
    if cfg.reward_transform == "identity":
        return reward
    strehl = 1.0 - jnp.power(jnp.clip(-reward, 0.0, 1.0), 2.5)
    return jnp.log(jnp.maximum(strehl, STREHL_FLOOR))


def scale_reward(reward_norm: dict, reward, cfg: OffPolicyConfig):
    """The critic's regression target: the (transformed) reward standardised by its running
    statistics (``cfg.normalize_rewards``), else the transformed reward itself."""
    y = transform_reward(reward, cfg)
    if not cfg.normalize_rewards:
        return y
    # before any statistics exist (the first iteration's diagnostics) the scale is 1
    var = jnp.where(reward_norm["count"] >= 2,
                    reward_norm["m2"][0] / jnp.maximum(reward_norm["count"], 1.0), 1.0)
    return (y - reward_norm["mean"][0]) * jax.lax.rsqrt(var + 1e-12)


def preprocess(obs_norm: dict, obs, n_actions: int, cfg: OffPolicyConfig):
    """What the networks see: the transformed observation, normalised by the running
    statistics (``cfg.normalize_observations``) and clipped to +-10 std."""
    x = transform_observation(obs, n_actions, cfg)
    if cfg.normalize_observations:
        var = obs_norm["m2"] / jnp.maximum(obs_norm["count"], 1.0)
        x = jnp.clip((x - obs_norm["mean"]) * jax.lax.rsqrt(var + 1e-8), -10.0, 10.0)
    return x


class Encoder(nn.Module):
    """``"mlp"``: the observation as it is; ``"cnn"``: two 3x3 convolutions over the two images
    (``(2, M, M)`` channels, 16 then 32 channels, the second of stride 2), flattened, then the
    previous command appended."""

    kind: str
    n_actions: int

    @nn.compact
    def __call__(self, x):
        if self.kind in ("mlp", "shared"):  # "shared": the actor's first layer is the encoder
            return x
        n_img = _n_image(x.shape[-1], self.n_actions)
        m = int(round(math.sqrt(n_img // 2)))
        img = x[..., :n_img].reshape(x.shape[:-1] + (2, m, m))
        img = jnp.moveaxis(img, -3, -1)  # channels last
        # two 3x3 convolutions (stride 1, then 2) as patches times a dense kernel: nn.Conv's
        # gradient inside the training scan is about 40x slower on XLA:CPU (wavefront_rl/networks.py)
        img = nn.relu(nn.Dense(16)(image_patches(img, 1)))
        img = nn.relu(nn.Dense(32)(image_patches(img, 2)))
        return jnp.concatenate([img.reshape(x.shape[:-1] + (-1,)), x[..., n_img:]], axis=-1)


class Actor(nn.Module):
    """ReLU MLP; TD3, NAF: the action before its ``tanh``; SAC: pre-squash ``(mean, log_std)``
    (see :func:`actor_outputs` for the residual form)."""

    hidden_sizes: tuple[int, ...]
    n_actions: int
    algorithm: str
    encoder: str
    #: also return the first hidden layer's output, ``(features, out)`` (``encoder="shared"``)
    with_features: bool = False

    @nn.compact
    def __call__(self, x):
        x = Encoder(self.encoder, self.n_actions)(x)
        features = None
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width)(x))
            features = x if features is None else features
        # a small last layer: the first commands are near zero (a flat mirror)
        small = nn.initializers.variance_scaling(1e-4, "fan_in", "uniform")
        if self.algorithm != "sac":  # TD3, NAF: the deterministic action before its tanh
            out = nn.Dense(self.n_actions, kernel_init=small)(x)
            return (features, out) if self.with_features else out
        mean = nn.Dense(self.n_actions, kernel_init=small)(x)
        log_std = nn.Dense(self.n_actions, kernel_init=small,
                           bias_init=nn.initializers.constant(-2.0))(x)
        return mean, jnp.clip(log_std, -10.0, 2.0)


class Critic(nn.Module):
    """``Q(o, a)``: ReLU MLP on the encoded observation and the action, LayerNorm optional."""

    hidden_sizes: tuple[int, ...]
    layer_norm: bool
    encoder: str
    n_actions: int

    @nn.compact
    def __call__(self, x, action):
        x = jnp.concatenate([Encoder(self.encoder, self.n_actions)(x), action], axis=-1)
        for width in self.hidden_sizes:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(1)(x)[..., 0]


def _actor(cfg: OffPolicyConfig, n_actions: int, with_features: bool = False) -> Actor:
    return Actor(cfg.actor_hidden_sizes, n_actions, cfg.algorithm, cfg.encoder, with_features)


def _residual_base(prev, cfg: OffPolicyConfig):
    return (0.0 if (prev is None or not cfg.residual_actor)
            else jnp.arctanh(0.999 * jnp.clip(prev, -1.0, 1.0)))


def actor_outputs(actor_params, x, prev, cfg: OffPolicyConfig):
    """The actor on preprocessed observations ``x``: TD3 / NAF ``mu(o)`` in ``[-1, 1]``; SAC
    ``(mean, log_std)`` before the squash.

    With ``cfg.residual_actor`` the network outputs a change of the previous command ``prev``
    (the raw last ``n_actions`` observation entries): ``mu = tanh(atanh(0.999 prev) + net(x))``,
    so that keeping the command costs the network nothing and it only has to learn the
    correction from the images (``prev=None``: no residual)."""
    out = _actor(cfg, n_actions_of(actor_params)).apply({"params": actor_params}, x)
    base = _residual_base(prev, cfg)
    if cfg.algorithm == "sac":
        return out[0] + base, out[1]
    return jnp.tanh(out + base)


def n_actions_of(actor_params) -> int:
    """Width of the actor's output layer (its last ``Dense``)."""
    dense = sorted((k for k in actor_params if k.startswith("Dense_")), key=lambda k: int(k[6:]))
    return int(actor_params[dense[-1]]["kernel"].shape[-1])


def _critic(cfg: OffPolicyConfig, n_actions: int) -> Critic:
    return Critic(cfg.critic_hidden_sizes, cfg.critic_layer_norm, cfg.encoder, n_actions)


def init_params(key, obs_size: int, n_actions: int, cfg: OffPolicyConfig) -> dict:
    """Fresh parameters of one seed: ``{"actor", "critic" (stacked ensemble), "log_alpha",
    "obs_norm"}``."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, n_actions), jnp.float32)
    actor = _actor(cfg, n_actions).init(k_actor, obs)["params"]
    if cfg.algorithm == "naf":  # value networks V(o) (the critic on an empty action) + precision
        k_critic, k_precision = jax.random.split(k_critic)
        # "shared": the value networks read the actor's first hidden layer
        v_in = (obs if cfg.encoder != "shared"
                else jnp.zeros((1, cfg.actor_hidden_sizes[0]), jnp.float32))
        critic = {"value": jax.vmap(lambda k: _critic(cfg, n_actions).init(k, v_in, act[:, :0])["params"])(
                      jax.random.split(k_critic, cfg.n_critics)),
                  **init_precision(k_precision, n_actions, cfg)}
    else:
        critic = jax.vmap(lambda k: _critic(cfg, n_actions).init(k, obs, act)["params"])(
            jax.random.split(k_critic, cfg.n_critics))
    return {"actor": actor, "critic": critic,
            "log_alpha": jnp.asarray(math.log(cfg.init_temperature), jnp.float32),
            "obs_norm": init_normalizer(obs_size), "reward_norm": init_normalizer(1)}


def init_precision(key, n_actions: int, cfg: OffPolicyConfig) -> dict:
    """NAF's precision parameters at the start: ``P = I`` for every ``cfg.naf_precision``.

    ``"log_precision"`` (the diagonal's log) always; ``"low_rank"`` adds ``"precision_factor"``
    ``U (n_actions, rank)``, small random entries (at ``U = 0`` the loss's gradient in ``U``
    vanishes, so it would stay there) of RMS ``0.01`` (``U U^T`` about 1e-4 r); ``"full"`` adds
    ``"precision_cholesky"``, the strictly lower triangle of ``L`` (zero: ``L = I``, the
    diagonal being ``exp(log_precision / 2)``)."""
    params = {"log_precision": jnp.zeros((n_actions,), jnp.float32)}
    if cfg.naf_precision == "low_rank":
        rank = cfg.naf_precision_rank or DEFAULT_PRECISION_RANK
        params["precision_factor"] = 0.01 * jax.random.normal(key, (n_actions, rank), jnp.float32)
    elif cfg.naf_precision == "full":
        params["precision_cholesky"] = jnp.zeros((n_actions, n_actions), jnp.float32)
    return params


def naf_advantage(critic_params, delta, cfg: OffPolicyConfig):
    """NAF's quadratic advantage ``-delta^T P delta`` of ``delta = a - mu`` ``(..., n)``, ``P``
    of ``cfg.naf_precision`` (:func:`init_precision`); ``P`` is positive definite by
    construction (a diagonal of exponentials plus a Gram matrix)."""
    diag = jnp.exp(critic_params["log_precision"])
    if cfg.naf_precision == "full":
        # L = strictly-lower(C) + diag(sqrt(diag)): delta^T L L^T delta = |L^T delta|^2
        lower = jnp.tril(critic_params["precision_cholesky"], -1) + jnp.diag(jnp.sqrt(diag))
        return -jnp.sum((delta @ lower) ** 2, axis=-1)
    adv = -jnp.sum(diag * delta**2, axis=-1)
    if cfg.naf_precision == "low_rank":
        adv = adv - jnp.sum((delta @ critic_params["precision_factor"]) ** 2, axis=-1)
    return adv


def naf_precision_matrix(critic_params, cfg: OffPolicyConfig):
    """The precision ``P (n, n)`` itself (for diagnostics: its eigenvalues, its couplings)."""
    diag = jnp.exp(critic_params["log_precision"])
    if cfg.naf_precision == "full":
        lower = jnp.tril(critic_params["precision_cholesky"], -1) + jnp.diag(jnp.sqrt(diag))
        return lower @ lower.T
    p = jnp.diag(diag)
    if cfg.naf_precision == "low_rank":
        u = critic_params["precision_factor"]
        p = p + u @ u.T
    return p


def q_values(critic_params, x, action, cfg: OffPolicyConfig, actor_params=None, prev=None):
    """Every critic's ``Q`` of preprocessed observations ``x``: ``(n_critics, ...)``.

    NAF (``actor_params`` needed): ``Q(o, a) = V(o) - sum_i p_i (a_i - mu_i(o))^2``, the
    quadratic advantage of Gu et al. (2016) with a learned precision, constant over observations
    (an ideal DM has the same curvature everywhere): diagonal ``p`` by default, or low-rank plus
    diagonal, or full (``cfg.naf_precision``, :func:`naf_advantage`).

    TD3 / SAC with ``cfg.residual_actor`` and ``prev`` given: the critic sees the change of
    command ``a - prev`` rather than ``a`` (what moves the residual wavefront, whatever the
    previous command was)."""
    n_actions = action.shape[-1]
    if cfg.algorithm != "naf":
        a_in = action - prev if (cfg.residual_actor and prev is not None) else action
        return jax.vmap(lambda p: _critic(cfg, n_actions).apply({"params": p}, x, a_in))(
            critic_params)
    if cfg.encoder == "shared":  # one pass through the first layer for mu and every V
        x, raw = _actor(cfg, n_actions, with_features=True).apply({"params": actor_params}, x)
        mu = jnp.tanh(raw + _residual_base(prev, cfg))
    else:
        mu = actor_outputs(actor_params, x, prev, cfg)
    v = jax.vmap(lambda p: _critic(cfg, n_actions).apply({"params": p}, x, action[..., :0]))(
        critic_params["value"])
    return v + naf_advantage(critic_params, action - mu, cfg)


def reduce_q(q, cfg: OffPolicyConfig):
    return q.mean(axis=0) if cfg.critic_reduce == "mean" else q.min(axis=0)


def _squash_log_prob(u, mean, log_std):
    """Log-density of ``a = tanh(u)``, ``u ~ N(mean, std)``, summed over the last axis."""
    log_gauss = gaussian_log_prob(u, mean, log_std)
    # log(1 - tanh(u)^2), written stably
    log_det = jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return log_gauss - log_det


def deterministic_action(params, obs, cfg: OffPolicyConfig):
    """The evaluation action for raw observations ``(..., obs_size)``: TD3's ``mu(o)``, SAC's
    ``tanh(mean)``, in ``[-1, 1]``."""
    n_actions = n_actions_of(params["actor"])
    x = preprocess(params["obs_norm"], obs, n_actions, cfg)
    out = actor_outputs(params["actor"], x, obs[..., -n_actions:], cfg)
    return out if cfg.algorithm != "sac" else jnp.tanh(out[0])


@functools.lru_cache(maxsize=64)
def policy_function(cfg: OffPolicyConfig):
    """``policy(params, obs)``: :func:`deterministic_action` for ``cfg``, the same (hashable)
    object for the same configuration (what :func:`benchmark_evaluator` needs)."""
    return functools.partial(deterministic_action, cfg=cfg)


# --------------------------------------------------------------------------------------------
# Train state
# --------------------------------------------------------------------------------------------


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


def _optimizer() -> optax.GradientTransformation:
    return optax.inject_hyperparams(optax.adam)(learning_rate=1.0)


def init(seeds: Sequence[int], env_params=EnvParams(), cfg=OffPolicyConfig(),
         evaluate: Optional[Callable[..., dict]] = None) -> TrainState:
    """Initial train state of several members (leading axis ``len(seeds)``); the arguments are
    those of :func:`wavefront_rl.agents.ppo.init` (``cfg``: :class:`OffPolicyConfig`)."""
    m = member_setup(seeds, env_params, cfg, OffPolicyConfig, evaluate, "offpolicy")
    obs_size, n_act = m.envs[0].observation_size, m.envs[0].n_actuators
    params = jax.vmap(lambda k: init_params(split_seed_key(k)[0], obs_size, n_act, m.cfg))(m.keys)
    opt_state = jax.vmap(_init_optimizers)(params)
    buffer = jax.vmap(lambda _: replay.init(m.cfg.buffer_size, _transition_example(obs_size, n_act)))(
        jnp.arange(len(m.seeds)))
    return TrainState(params, opt_state, buffer, m.env_state, m.obs, m.key,
                      jnp.zeros((len(m.seeds),), jnp.int32), m.numbers, m.env_params, m.cfg,
                      evaluate, m.swept, m.horizon)


def _init_optimizers(params) -> dict:
    """The Adam states of one member: actor, critic, temperature."""
    tx = _optimizer()
    return {"actor": tx.init(params["actor"]), "critic": tx.init(params["critic"]),
            "alpha": tx.init(params["log_alpha"])}


def _transition_example(obs_size: int, n_act: int) -> dict:
    """One transition as the replay buffer stores it (zeros)."""
    return {"obs": jnp.zeros((obs_size,), jnp.float32),
            "action": jnp.zeros((n_act,), jnp.float32), "reward": jnp.zeros((), jnp.float32)}


# --------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------


def critic_loss(critic_params, x, action, reward, cfg: OffPolicyConfig, actor_params=None,
                prev=None):
    """Mean over the ensemble of the squared error of ``Q(o, a)`` against the (scaled) reward;
    for NAF also a function of the actor, ``mu`` being the centre of its quadratic."""
    q = q_values(critic_params, x, action, cfg, actor_params, prev)
    return jnp.mean((q - reward) ** 2), q.mean()


def actor_loss(actor_params, critic_params, log_alpha, x, key, cfg: OffPolicyConfig,
               n_actions: int, prev=None):
    """TD3: ``-Q(o, mu(o))``; SAC: ``alpha log pi(a|o) - Q(o, a)``, ``a`` reparametrised.
    Returns ``(loss, log_prob)`` (``log_prob`` zero for TD3)."""
    out = actor_outputs(actor_params, x, prev, cfg)
    if cfg.algorithm == "td3":
        q = reduce_q(q_values(critic_params, x, out, cfg, prev=prev), cfg)
        return -q.mean(), jnp.zeros(x.shape[:-1])
    mean, log_std = out
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    a = jnp.tanh(u)
    log_prob = _squash_log_prob(u, mean, log_std)
    q = reduce_q(q_values(critic_params, x, a, cfg, prev=prev), cfg)
    return jnp.mean(jnp.exp(log_alpha) * log_prob - q), log_prob


def target_entropy(cfg: OffPolicyConfig, n_actions: int) -> float:
    per_dim = -1.0 if cfg.target_entropy is None else cfg.target_entropy
    return per_dim * n_actions


# --------------------------------------------------------------------------------------------
# One update: steps_per_update x (environment step, buffer, gradient steps), then evaluation
# --------------------------------------------------------------------------------------------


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


def _explore(params, x, prev, key, cfg: OffPolicyConfig, exploration_std):
    out = actor_outputs(params["actor"], x, prev, cfg)
    if cfg.algorithm != "sac":
        std = jnp.broadcast_to(jnp.asarray(exploration_std)[..., None], out.shape)
        noise = std * jax.random.normal(key, out.shape)
        return jnp.clip(out + noise, -1.0, 1.0), std[..., 0]
    mean, log_std = out
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jnp.tanh(u), jnp.exp(log_std).mean(axis=-1)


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


def _with_learning_rates(opt_state: dict, critic_lr, actor_lr) -> dict:
    """The three Adam states with these rates (the temperature follows the actor's)."""
    return {"actor": _set_lr(opt_state["actor"], actor_lr),
            "critic": _set_lr(opt_state["critic"], critic_lr),
            "alpha": _set_lr(opt_state["alpha"], actor_lr)}


def _gradient_steps(params, opt_state, buffer, key, cfg: OffPolicyConfig, n_actions: int):
    """One iteration's ``gradient_steps / policy_delay`` gradient blocks on the buffer (none
    applied before it holds ``learning_starts`` transitions); aux metrics averaged."""
    ready = buffer.size >= max(cfg.learning_starts, 1)

    def block(c, k):
        p, o, a = _gradient_block(c[0], c[1], buffer, k, cfg, n_actions, ready)
        return (p, o), a

    (params, opt_state), aux = jax.lax.scan(
        block, (params, opt_state), jax.random.split(key, cfg.gradient_steps // cfg.policy_delay))
    return params, opt_state, jax.tree.map(jnp.mean, aux)


def _gradient_block(params, opt_state, buffer, key, cfg: OffPolicyConfig, n_actions: int, ready):
    """``policy_delay`` critic steps then one actor (and temperature) step; parameters change
    only if ``ready`` (enough transitions collected)."""
    tx = _optimizer()
    k_critic, k_actor, k_pi = jax.random.split(key, 3)
    if cfg.algorithm == "naf":
        return _naf_block(params, opt_state, buffer, k_critic, cfg, n_actions, ready)

    def critic_step(carry, k):
        critic, opt = carry
        b = replay.sample(buffer, k, cfg.minibatch_size)
        x = preprocess(params["obs_norm"], b["obs"], n_actions, cfg)
        target = scale_reward(params["reward_norm"], b["reward"], cfg)
        (loss, q_mean), grads = jax.value_and_grad(critic_loss, has_aux=True)(
            critic, x, b["action"], target, cfg, None, b["obs"][..., -n_actions:])
        updates, opt = tx.update(grads, opt, critic)
        return (optax.apply_updates(critic, updates), opt), (loss, q_mean)

    (critic, critic_opt), (c_loss, q_mean) = jax.lax.scan(
        critic_step, (params["critic"], opt_state["critic"]),
        jax.random.split(k_critic, cfg.policy_delay))

    b = replay.sample(buffer, k_actor, cfg.minibatch_size)
    x = preprocess(params["obs_norm"], b["obs"], n_actions, cfg)
    (a_loss, log_prob), grads = jax.value_and_grad(actor_loss, has_aux=True)(
        params["actor"], critic, params["log_alpha"], x, k_pi, cfg, n_actions,
        b["obs"][..., -n_actions:])
    updates, actor_opt = tx.update(grads, opt_state["actor"], params["actor"])
    actor = optax.apply_updates(params["actor"], updates)
    log_alpha, alpha_opt = params["log_alpha"], opt_state["alpha"]
    if cfg.algorithm == "sac":
        h = target_entropy(cfg, n_actions)
        g = jax.grad(lambda la: -la * jnp.mean(jax.lax.stop_gradient(log_prob) + h))(log_alpha)
        upd, alpha_opt = tx.update(g, alpha_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, upd)

    new_params = dict(params, actor=actor, critic=critic, log_alpha=log_alpha)
    new_opt = {"actor": actor_opt, "critic": critic_opt, "alpha": alpha_opt}
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)
    aux = {"critic_loss": c_loss.mean(), "q_mean": q_mean.mean(), "actor_loss": a_loss,
           "entropy": -log_prob.mean()}
    return keep(new_params, params), keep(new_opt, opt_state), aux


def _naf_block(params, opt_state, buffer, key, cfg: OffPolicyConfig, n_actions: int, ready):
    """NAF: ``policy_delay`` steps of the one regression loss, through the value networks, the
    precision and the actor (``mu`` is the critic's argmax) at once."""
    tx = _optimizer()

    def step(carry, k):
        critic, actor, c_opt, a_opt = carry
        b = replay.sample(buffer, k, cfg.minibatch_size)
        x = preprocess(params["obs_norm"], b["obs"], n_actions, cfg)
        target = scale_reward(params["reward_norm"], b["reward"], cfg)
        (loss, q_mean), (g_c, g_a) = jax.value_and_grad(
            lambda c, a: critic_loss(c, x, b["action"], target, cfg, a, b["obs"][..., -n_actions:]),
            argnums=(0, 1),
            has_aux=True)(critic, actor)
        u_c, c_opt = tx.update(g_c, c_opt, critic)
        u_a, a_opt = tx.update(g_a, a_opt, actor)
        return (optax.apply_updates(critic, u_c), optax.apply_updates(actor, u_a), c_opt,
                a_opt), (loss, q_mean)

    (critic, actor, c_opt, a_opt), (c_loss, q_mean) = jax.lax.scan(
        step, (params["critic"], params["actor"], opt_state["critic"], opt_state["actor"]),
        jax.random.split(key, cfg.policy_delay))
    new_params = dict(params, actor=actor, critic=critic)
    new_opt = dict(opt_state, actor=a_opt, critic=c_opt)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)
    aux = {"critic_loss": c_loss.mean(), "q_mean": q_mean.mean(), "actor_loss": jnp.float32(0.0),
           "entropy": jnp.float32(0.0)}
    return keep(new_params, params), keep(new_opt, opt_state), aux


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
    opt_state = _with_learning_rates(state.opt_state, critic_lr, actor_lr)
    step_envs = jax.vmap(lambda k, s, a: core.step(k, s, a, env))
    key, k_iter = jax.random.split(state.key)

    def iteration(carry, k):
        params, opt_state, buffer, env_state, obs, t = carry
        k_act, k_step, k_reset, k_grad = jax.random.split(k, 4)
        if cfg.normalize_observations:
            params = dict(params, obs_norm=update_normalizer(
                params["obs_norm"], transform_observation(obs, n_act, cfg)))
        x = preprocess(params["obs_norm"], obs, n_act, cfg)
        action, std = _explore(params, x, obs[..., -n_act:], k_act, cfg,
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
        params, opt_state, aux = _gradient_steps(params, opt_state, buffer, k_grad, cfg, n_act)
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
    """One update of every member (see the module docstring), then ``state.evaluate``: two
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


# --------------------------------------------------------------------------------------------
# Training through the Gymnasium interface (a testbed: one frame at a time, on the host)
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=(7,))
def _host_act(params, obs, key, exploration_std, steps_done, total_steps, episode,
              cfg: OffPolicyConfig):
    """Update the observation statistics with ``obs (1, obs_size)`` and draw an exploring
    action, its noise std that of frame ``steps_done`` of ``total_steps`` in episode
    ``episode`` (the schedule and the ladder, computed here so a frame costs one dispatch).
    Returns ``(params, action, std)`` (``std``: the noise std, SAC: its policy's mean std)."""
    std = exploration_ladder(scheduled_exploration_std(steps_done, total_steps, cfg,
                                                       exploration_std), cfg)[episode % cfg.num_envs]
    n_act = n_actions_of(params["actor"])
    if cfg.normalize_observations:
        params = dict(params, obs_norm=update_normalizer(params["obs_norm"],
                                                         transform_observation(obs, n_act, cfg)))
    x = preprocess(params["obs_norm"], obs, n_act, cfg)
    action, std = _explore(params, x, obs[..., -n_act:], key, cfg, std)
    return params, action, std[0]


@functools.partial(jax.jit, static_argnums=(6,))
def _host_learn(params, opt_state, buffer, transitions, key, lrs, cfg: OffPolicyConfig):
    """Add ``transitions`` to the buffer and run one iteration's gradient blocks."""
    n_act = n_actions_of(params["actor"])
    if cfg.normalize_rewards:
        params = dict(params, reward_norm=update_normalizer(
            params["reward_norm"], transform_reward(transitions["reward"], cfg)[:, None]))
    buffer = replay.add(buffer, transitions)
    opt_state = _with_learning_rates(opt_state, *lrs)
    params, opt_state, aux = _gradient_steps(params, opt_state, buffer, key, cfg, n_act)
    return params, opt_state, buffer, aux


@dataclasses.dataclass(frozen=True)
class GymnasiumState:
    """Where a training through the Gymnasium interface (:func:`train_gymnasium_state`)
    stands between two learning iterations: everything needed to continue it.

    Attributes
    ----------
    params : dict
        One member's parameters, :func:`init_params`'s structure: actor, critic, SAC
        temperature, observation and reward statistics.
    opt_state : dict
        The Adam states ``{"actor", "critic", "alpha"}``.
    key : jax.Array
        The PRNG key of the next frame.
    steps : int
        Frames (environment steps) done.
    episode : int
        Episodes finished, i.e. the number of the episode in progress (it picks the noise std
        of ``exploration_std_min``'s ladder).
    episode_frames : int
        Frames of the episode in progress (0: it has just begun).
    buffer : replay.ReplayBuffer or None
        The replay buffer (every transition so far, up to ``buffer_size``). A checkpoint leaves
        it out: a testbed's frame log holds the same transitions
        (:func:`wavefront_rl.bench.framelog.replay_batch`), passed back as ``replay``.
    """

    params: Any
    opt_state: Any
    key: Any
    steps: int
    episode: int
    episode_frames: int = 0
    buffer: Optional[replay.ReplayBuffer] = None


def empty_buffer(obs_size: int, n_actions: int, cfg: OffPolicyConfig) -> replay.ReplayBuffer:
    """The empty replay buffer of one member (``cfg.buffer_size`` transitions)."""
    return replay.init(cfg.buffer_size, _transition_example(obs_size, n_actions))


def fill_buffer(buffer: replay.ReplayBuffer, transitions: dict) -> replay.ReplayBuffer:
    """``buffer`` with ``transitions`` (``{"obs", "action", "reward"}``, leading axis the
    transitions, oldest first) added in order: the state the buffer would be in had they been
    added one learning iteration at a time (a ring: only the last ``buffer_size`` stay)."""
    n = int(np.shape(transitions["reward"])[0])
    capacity = int(buffer.data["reward"].shape[0])
    for start in range(0, n, capacity):
        buffer = replay.add(buffer, {k: jnp.asarray(v[start:start + capacity], jnp.float32)
                                     for k, v in transitions.items()})
    return buffer


def _checked_params(given, template, what: str) -> dict:
    """``given`` as float32 in ``template``'s structure; ``ValueError`` (one line) naming the
    first entry whose structure or shape differs."""
    flat_t = flax.traverse_util.flatten_dict(flax.serialization.to_state_dict(template), sep="/")
    try:
        flat_g = flax.traverse_util.flatten_dict(flax.serialization.to_state_dict(given), sep="/")
    except Exception:  # not a nested dict of arrays
        raise ValueError(f"{what} must be a dict of parameters like init_params'") from None
    for name, want in flat_t.items():
        if name not in flat_g:
            raise ValueError(f"{what}: no {name!r} entry (shape {tuple(np.shape(want))})")
        if tuple(np.shape(flat_g[name])) != tuple(np.shape(want)):
            raise ValueError(f"{what}: {name!r} has shape {tuple(np.shape(flat_g[name]))}, this "
                             f"agent's networks need {tuple(np.shape(want))}")
    extra = sorted(set(flat_g) - set(flat_t))
    if extra:
        raise ValueError(f"{what}: entries this agent does not have: {extra[:3]}")
    restored = flax.serialization.from_state_dict(template, flax.serialization.to_state_dict(given))
    return jax.tree.map(lambda t, x: jnp.asarray(x, jnp.asarray(t).dtype), template, restored)


def complete_params(given: dict, obs_size: int, n_actions: int, cfg: OffPolicyConfig,
                    seed: int = 0, what: str = "the parameters") -> tuple[dict, list]:
    """Parameters of one member read from a file (a checkpoint's, or a policy file's) as a
    whole set to train from (``initial_params``).

    Newer policy files hold only :func:`acting_params` (the actor and the observation
    statistics), older ones and checkpoints everything; the parts ``given`` lacks (the critic,
    the temperature, the reward statistics) are fresh: those ``train_gymnasium(seed=seed)``
    starts with. ``ValueError`` (one line) for a missing actor
    or observation statistics, or an entry whose shape differs from this agent's for
    ``obs_size`` and ``n_actions`` (its message starts with ``what``). Returns ``(params, names
    of the fresh parts)``.
    """
    fresh = init_params(jax.random.split(jax.random.PRNGKey(seed))[0], obs_size, n_actions, cfg)
    lacking = [k for k in acting_params(fresh) if k not in given]
    if lacking:
        raise ValueError(f"{what}: no {', '.join(lacking)} parameters (what acting needs)")
    missing = [k for k in fresh if k not in given]
    full = {k: given[k] if k in given else fresh[k] for k in fresh}
    full.update({k: v for k, v in given.items() if k not in fresh})  # refused just below
    return _checked_params(full, fresh, what), missing


def checkpoint_dict(state: GymnasiumState) -> dict:
    """What a checkpoint of a :class:`GymnasiumState` stores: everything but the buffer, as
    host arrays, the parameters with a leading member axis of one (as a run's checkpoint holds
    them, so that :func:`wavefront_rl.runs.checkpoint.load_policy_params` reads them)."""
    host = lambda t: jax.tree.map(np.asarray, t)
    return {"params": jax.tree.map(lambda x: np.asarray(x)[None], state.params),
            "opt_state": flax.serialization.to_state_dict(host(state.opt_state)),
            "key": np.asarray(state.key), "steps": int(state.steps), "episode": int(state.episode),
            "episode_frames": int(state.episode_frames)}


def from_checkpoint_dict(raw: dict, obs_size: int, n_actions: int,
                         cfg: OffPolicyConfig) -> GymnasiumState:
    """The :class:`GymnasiumState` (no buffer) of a :func:`checkpoint_dict` read back
    (``flax.serialization.msgpack_restore``), in the structure of this agent's parameters for
    ``obs_size`` and ``n_actions``; ``ValueError`` if it does not fit."""
    params = init_params(jax.random.PRNGKey(0), obs_size, n_actions, cfg)
    member = jax.tree.map(lambda x: np.asarray(x)[0], raw["params"])
    params = _checked_params(member, params, "the checkpoint's parameters")
    opt_state = flax.serialization.from_state_dict(_init_optimizers(params), raw["opt_state"])
    for want, got in zip(jax.tree.leaves(_init_optimizers(params)), jax.tree.leaves(opt_state)):
        if np.shape(want) != np.shape(got):
            raise ValueError(f"the checkpoint's optimiser state has an entry of shape "
                             f"{np.shape(got)}, this agent needs {np.shape(want)}")
    opt_state = jax.tree.map(jnp.asarray, opt_state)
    key = np.asarray(raw["key"], np.uint32)
    if key.shape != (2,):
        raise ValueError(f"the checkpoint's PRNG key has shape {key.shape}, expected (2,)")
    return GymnasiumState(params, opt_state, jnp.asarray(key), int(raw["steps"]),
                          int(raw["episode"]), int(raw["episode_frames"]))


def _host_config(cfg: OffPolicyConfig) -> OffPolicyConfig:
    """``cfg`` with placeholders for the numbers the host loop passes to :func:`_host_act` and
    :func:`_host_learn` (the learning rates, their schedule, the training length), so that
    trainings that differ only in them share the two compiled programs (as
    :func:`~wavefront_rl.agents.common.member_setup` does for :func:`update`)."""
    with warnings.catch_warnings():  # warned once already, when cfg was made
        warnings.simplefilter("ignore")
        return cfg.replace(critic_learning_rate=OffPolicyConfig.critic_learning_rate,
                           actor_learning_rate=OffPolicyConfig.actor_learning_rate,
                           lr_schedule=OffPolicyConfig.lr_schedule, total_timesteps=cfg.batch_size)


def train_gymnasium(env, cfg: OffPolicyConfig = OffPolicyConfig(algorithm="naf"),
                    total_steps: Optional[int] = None, seed: int = 0,
                    callback: Optional[Callable[[int, dict], Optional[bool]]] = None,
                    initial_params: Optional[dict] = None, **resumable):
    """Train on any Gymnasium environment with this package's observation layout (the two
    images then the previous command) and ``Box(-1, 1, (n_actions,))`` actions, one frame at a
    time: a testbed behind a Gymnasium wrapper, or ``gym.make("wavefront_rl/PhaseDiversity-v0")``.

    The algorithm is that of :func:`update` with one environment: every step draws an exploring
    action, and every ``cfg.num_envs`` steps the transitions join the buffer and
    ``cfg.gradient_steps`` critic steps run (the same compiled functions). Episodes end when
    the environment says so (terminated or truncated). The learning-rate schedule runs over
    ``total_steps`` (default ``cfg.total_timesteps``).

    ``callback(steps, info)`` after each learning iteration (``info``: the iteration's losses,
    ``reward_mean`` of its transitions, ``strehl_measured_mean`` where the environment's
    ``info`` has ``strehl_measured``, ``exploration_std`` (mean over its frames), the two
    learning rates, ``episodes`` finished); return ``False`` to stop. Returns the parameters
    (``deterministic_action(params, obs, cfg)`` is the trained policy).

    ``initial_params``: start from these parameters of one member (a pre-trained agent, e.g. one
    seed of a run trained on the model, to fine-tune it on a bench), with fresh optimisers and
    an empty buffer; they must hold everything :func:`init_params` makes (the critic too: a
    checkpoint's parameters, or a policy file written before policy files kept the actor only).

    ``resumable``: the keyword arguments ``resume_from``, ``replay`` and ``checkpoint`` of
    :func:`train_gymnasium_state`, which this calls (it returns the whole final state).
    """
    return train_gymnasium_state(env, cfg, total_steps, seed, callback, initial_params,
                                 **resumable).params


def train_gymnasium_state(env, cfg: OffPolicyConfig = OffPolicyConfig(algorithm="naf"),
                          total_steps: Optional[int] = None, seed: int = 0,
                          callback: Optional[Callable[[int, dict], Optional[bool]]] = None,
                          initial_params: Optional[dict] = None, *,
                          resume_from: Optional[GymnasiumState] = None,
                          replay: Optional[dict] = None,
                          checkpoint: Optional[Callable[[GymnasiumState], None]] = None
                          ) -> GymnasiumState:
    """:func:`train_gymnasium`, resumable; returns the final :class:`GymnasiumState`.

    Parameters
    ----------
    env, cfg, total_steps, seed, callback, initial_params
        As :func:`train_gymnasium`.
    resume_from : GymnasiumState, optional
        Continue this state (parameters, optimisers, key, counters; its buffer, or an empty one
        if it has none) from frame ``resume_from.steps`` up to ``total_steps``. The episode in
        progress when it was taken is cut off (it counts as finished if it had begun): the
        environment is reset, with a seed drawn from ``seed`` and ``steps`` so that a resumed
        training does not replay its first aberrations. Exclusive with ``initial_params``.
    replay : dict, optional
        Transitions ``{"obs", "action", "reward"}`` (leading axis, oldest first) added to the
        buffer before the first frame (:func:`fill_buffer`): a frame log's, to resume a
        training whose checkpoint has no buffer, or to start with recorded frames.
    checkpoint : callable, optional
        ``checkpoint(state)`` after every learning iteration (after ``callback``), with the
        whole :class:`GymnasiumState` there (its buffer included); the caller keeps or writes
        what it needs. A ``callback`` that returns ``False`` stops the training after it.

    Returns
    -------
    GymnasiumState
        At the end (``steps == total_steps`` unless stopped). Frames of a last, incomplete
        iteration (``total_steps`` not a multiple of ``cfg.num_envs``) join the buffer
        without gradient steps.
    """
    total = cfg.total_timesteps if total_steps is None else total_steps
    require(is_int(total) and total >= 1, "total_steps", "an integer >= 1", total)
    if resume_from is not None and initial_params is not None:
        raise ValueError("initial_params and resume_from are exclusive: a resumed training "
                         "continues its own parameters")
    obs_space, act_space = env.observation_space, env.action_space
    n_act, obs_size = int(np.prod(act_space.shape)), int(np.prod(obs_space.shape))
    key = jax.random.PRNGKey(seed)
    k_net, key = jax.random.split(key)
    params = init_params(k_net, obs_size, n_act, cfg)
    hyper = {k: jnp.float32(v) for k, v in cfg.numbers().items()}
    if resume_from is None:
        if initial_params is not None:
            params = _checked_params(initial_params, params,
                                     f"initial_params (obs_size={obs_size}, n_actions={n_act})")
        opt_state = _init_optimizers(params)
        buffer, start, episode, reset_seed = empty_buffer(obs_size, n_act, cfg), 0, 0, seed
    else:
        s = resume_from
        require(is_int(s.steps) and 0 <= s.steps <= total, "resume_from.steps",
                f"an integer in [0, total_steps = {total}]", s.steps)
        params = _checked_params(s.params, params,
                                 f"resume_from.params (obs_size={obs_size}, n_actions={n_act})")
        opt_state, key = s.opt_state, jnp.asarray(s.key)
        buffer = empty_buffer(obs_size, n_act, cfg) if s.buffer is None else s.buffer
        start, episode = s.steps, s.episode + (1 if s.episode_frames else 0)
        reset_seed = int(np.random.SeedSequence([seed, s.steps]).generate_state(1)[0] >> 1)
    if replay is not None:
        buffer = fill_buffer(buffer, replay)
    static = _host_config(cfg)
    obs, _ = env.reset(seed=reset_seed)
    pending = {"obs": [], "action": [], "reward": [], "std": [], "strehl": []}
    steps, episode_frames = start, 0
    for step in range(start, total):
        key, k_act, k_learn = jax.random.split(key, 3)
        o = jnp.asarray(obs, jnp.float32).reshape(1, -1)
        params, action, std = _host_act(params, o, k_act, hyper["exploration_std"], step, total,
                                        episode, static)
        a = np.asarray(action[0])
        obs, reward, terminated, truncated, step_info = env.step(a)
        steps, episode_frames = step + 1, episode_frames + 1
        pending["obs"].append(np.asarray(o[0]))
        pending["action"].append(a)
        pending["reward"].append(np.float32(reward))
        pending["std"].append(std)
        pending["strehl"].append(step_info.get("strehl_measured", np.nan))
        if terminated or truncated:
            obs, _ = env.reset()
            episode, episode_frames = episode + 1, 0
        if len(pending["reward"]) == cfg.num_envs:
            lrs = learning_rates(steps, total, cfg, hyper)
            batch = {k: jnp.asarray(np.stack(pending[k])) for k in ("obs", "action", "reward")}
            params, opt_state, buffer, aux = _host_learn(params, opt_state, buffer, batch, k_learn,
                                                         lrs, static)
            info = {k: float(v) for k, v in aux.items()}
            info.update(reward_mean=float(np.mean(pending["reward"])),
                        strehl_measured_mean=float(np.mean(pending["strehl"])),
                        exploration_std=float(np.mean(pending["std"])),
                        critic_learning_rate=float(lrs[0]), actor_learning_rate=float(lrs[1]),
                        episodes=episode)
            pending = {k: [] for k in pending}
            go_on = True if callback is None else callback(steps, info) is not False
            if checkpoint is not None:
                checkpoint(GymnasiumState(params, opt_state, key, steps, episode, episode_frames,
                                          buffer))
            if not go_on:
                break
    if pending["reward"]:  # the frames of a last, incomplete iteration: kept, not learned from
        buffer = fill_buffer(buffer, {k: np.stack(pending[k]) for k in ("obs", "action", "reward")})
    return GymnasiumState(params, opt_state, key, steps, episode, episode_frames, buffer)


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


def acting_params(params) -> dict:
    """What acting needs: the actor and the observation statistics it normalises with."""
    return {"actor": params["actor"], "obs_norm": params["obs_norm"]}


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
