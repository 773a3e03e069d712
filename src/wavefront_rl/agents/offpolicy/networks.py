"""The off-policy agents' observation preprocessing and networks: encoder, actor, critic,
their initial parameters and the deterministic policy.

The pieces that differ by algorithm (the actor's output, the critic's form, the evaluation
action) are asked of ``cfg.strategy`` (:mod:`~wavefront_rl.agents.offpolicy.strategies`).
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from ...networks import image_patches

#: Floor of the log transform, in units of the channel's normalisation peak.
LOG_FLOOR = 1e-3
#: Floor of the Strehl ratio read back from the reward by the ``log_strehl`` transform.
STREHL_FLOOR = 1e-3


def _n_image(obs_size: int, n_actions: int) -> int:
    return obs_size - n_actions


def transform_observation(obs, n_actions: int, cfg):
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


def transform_reward(reward, cfg):
    """The reward through ``cfg.reward_transform`` (``"log_strehl"``: ``ln SR`` read back from
    ``r = -(1 - SR)^(2/5)``)."""
    if cfg.reward_transform == "identity":
        return reward
    strehl = 1.0 - jnp.power(jnp.clip(-reward, 0.0, 1.0), 2.5)
    return jnp.log(jnp.maximum(strehl, STREHL_FLOOR))


def scale_reward(reward_norm: dict, reward, cfg):
    """The critic's regression target: the (transformed) reward standardised by its running
    statistics (``cfg.normalize_rewards``), else the transformed reward itself."""
    y = transform_reward(reward, cfg)
    if not cfg.normalize_rewards:
        return y
    # before any statistics exist (the first iteration's diagnostics) the scale is 1
    var = jnp.where(reward_norm["count"] >= 2,
                    reward_norm["m2"][0] / jnp.maximum(reward_norm["count"], 1.0), 1.0)
    return (y - reward_norm["mean"][0]) * jax.lax.rsqrt(var + 1e-12)


def preprocess(obs_norm: dict, obs, n_actions: int, cfg):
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
    """ReLU MLP; the action before its ``tanh``, or (``gaussian``: SAC's) the pre-squash
    ``(mean, log_std)`` (see :func:`actor_outputs` for the residual form)."""

    hidden_sizes: tuple[int, ...]
    n_actions: int
    gaussian: bool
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
        if not self.gaussian:  # TD3, NAF: the deterministic action before its tanh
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


def actor_network(cfg, n_actions: int, with_features: bool = False) -> Actor:
    return Actor(cfg.actor_hidden_sizes, n_actions, cfg.strategy.gaussian_actor, cfg.encoder,
                 with_features)


def residual_base(prev, cfg):
    """What the actor's output is added to before its ``tanh``: ``atanh(0.999 prev)`` with
    ``cfg.residual_actor``, else 0."""
    return (0.0 if (prev is None or not cfg.residual_actor)
            else jnp.arctanh(0.999 * jnp.clip(prev, -1.0, 1.0)))


def actor_outputs(actor_params, x, prev, cfg):
    """The actor on preprocessed observations ``x``: TD3 / NAF ``mu(o)`` in ``[-1, 1]``; SAC
    ``(mean, log_std)`` before the squash.

    With ``cfg.residual_actor`` the network outputs a change of the previous command ``prev``
    (the raw last ``n_actions`` observation entries): ``mu = tanh(atanh(0.999 prev) + net(x))``,
    so that keeping the command costs the network nothing and it only has to learn the
    correction from the images (``prev=None``: no residual)."""
    out = actor_network(cfg, n_actions_of(actor_params)).apply({"params": actor_params}, x)
    return cfg.strategy.actor_head(out, residual_base(prev, cfg))


def n_actions_of(actor_params) -> int:
    """Width of the actor's output layer (its last ``Dense``)."""
    dense = sorted((k for k in actor_params if k.startswith("Dense_")), key=lambda k: int(k[6:]))
    return int(actor_params[dense[-1]]["kernel"].shape[-1])


def critic_network(cfg, n_actions: int) -> Critic:
    return Critic(cfg.critic_hidden_sizes, cfg.critic_layer_norm, cfg.encoder, n_actions)


def init_params(key, obs_size: int, n_actions: int, cfg) -> dict:
    """Fresh parameters of one seed: ``{"actor", "critic" (the strategy's: a stacked
    ensemble), "log_alpha", "obs_norm", "reward_norm"}``."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, n_actions), jnp.float32)
    actor = actor_network(cfg, n_actions).init(k_actor, obs)["params"]
    critic = cfg.strategy.init_critic(k_critic, obs, act, cfg)
    return {"actor": actor, "critic": critic,
            "log_alpha": jnp.asarray(math.log(cfg.init_temperature), jnp.float32),
            "obs_norm": init_normalizer(obs_size), "reward_norm": init_normalizer(1)}

def q_values(critic_params, x, action, cfg, actor_params=None, prev=None):
    """Every critic's ``Q`` of preprocessed observations ``x``: ``(n_critics, ...)``, as the
    strategy's critic computes it (NAF's needs ``actor_params``: ``mu`` is the centre of its
    quadratic; TD3 / SAC with ``cfg.residual_actor`` and ``prev`` given see the change of
    command ``a - prev``)."""
    return cfg.strategy.q_values(critic_params, x, action, cfg, actor_params, prev)


def reduce_q(q, cfg):
    return q.mean(axis=0) if cfg.critic_reduce == "mean" else q.min(axis=0)


def critic_loss(critic_params, x, action, reward, cfg, actor_params=None,
                prev=None):
    """Mean over the ensemble of the squared error of ``Q(o, a)`` against the (scaled) reward;
    for NAF also a function of the actor, ``mu`` being the centre of its quadratic."""
    q = q_values(critic_params, x, action, cfg, actor_params, prev)
    return jnp.mean((q - reward) ** 2), q.mean()


def deterministic_action(params, obs, cfg):
    """The evaluation action for raw observations ``(..., obs_size)``: TD3's and NAF's
    ``mu(o)``, SAC's ``tanh(mean)``, in ``[-1, 1]``."""
    n_actions = n_actions_of(params["actor"])
    x = preprocess(params["obs_norm"], obs, n_actions, cfg)
    out = actor_outputs(params["actor"], x, obs[..., -n_actions:], cfg)
    return cfg.strategy.evaluation_action(out)


@functools.lru_cache(maxsize=64)
def policy_function(cfg):
    """``policy(params, obs)``: :func:`deterministic_action` for ``cfg``, the same (hashable)
    object for the same configuration (what :func:`benchmark_evaluator` needs)."""
    return functools.partial(deterministic_action, cfg=cfg)


def acting_params(params) -> dict:
    """What acting needs: the actor and the observation statistics it normalises with."""
    return {"actor": params["actor"], "obs_norm": params["obs_norm"]}

