"""What TD3, SAC and NAF each do their own way, as one small strategy object per algorithm.

Everything else (preprocessing, networks, the replay buffer, the update's scan, the Gymnasium
trainer) is shared and asks ``cfg.strategy`` (:data:`STRATEGIES` ``[cfg.algorithm]``) for:

* ``actor_head(out, base)``: the actor network's output made an action (``tanh``), or SAC's
  ``(mean, log_std)`` before its squash; ``evaluation_action(out)``: the deterministic policy;
* ``explore(out, key, std)``: the exploring action and its noise std;
* ``init_critic(key, obs, act, cfg)`` and ``q_values(...)``: the critic's parameters and its
  values (an ensemble of ``Q(o, a)`` networks; NAF: value networks plus a quadratic advantage);
* ``gradient_block(...)``: ``policy_delay`` critic steps then one actor step (TD3, SAC: the
  actor's loss ``actor_loss`` and SAC's temperature step ``temperature_step``), or NAF's one
  regression through the critic and the actor at once;
* flags the configuration's validation reads: ``learns_exploration`` (SAC: its policy's std
  explores, no noise schedule), ``joint_loss`` (NAF: one loss, so the actor's first layer can
  be the value networks' encoder), ``quadratic_advantage`` (NAF: a learned precision).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax

from .. import replay
from ..common import gaussian_log_prob
from .networks import (actor_network, actor_outputs, critic_loss, critic_network, preprocess,
                       q_values, reduce_q, residual_base, scale_reward)

#: Rank of the low-rank part of NAF's ``"low_rank"`` precision when ``naf_precision_rank`` is None.
DEFAULT_PRECISION_RANK = 8


def optimizer() -> optax.GradientTransformation:
    """Adam with its learning rate a hyperparameter of its state (set every update)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=1.0)


def _keep_if(ready, new, old):
    """``new`` where ``ready`` (enough transitions collected), else ``old``, leaf by leaf."""
    return jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)


@dataclasses.dataclass(frozen=True)
class Strategy:
    """A deterministic actor ``mu(o) = tanh(net(o) + base)`` explored with Gaussian noise of a
    set std, and an ensemble of ``Q(o, a)`` critics: what TD3 is, and what SAC and NAF change
    in part (their subclasses)."""

    name: str
    gaussian_actor = False
    learns_exploration = False
    joint_loss = False
    quadratic_advantage = False

    # the actor's output ---------------------------------------------------------------------

    def actor_head(self, out, base):
        """The action in ``[-1, 1]`` from the network's output and the residual base."""
        return jnp.tanh(out + base)

    def evaluation_action(self, out):
        """The deterministic policy's action from :meth:`actor_head`'s."""
        return out

    def explore(self, out, key, exploration_std):
        """An exploring action from :meth:`actor_head`'s output ``(n, n_actions)``: Gaussian
        noise of std ``exploration_std`` (one per row), clipped to ``[-1, 1]``. Returns
        ``(action, std)``."""
        std = jnp.broadcast_to(jnp.asarray(exploration_std)[..., None], out.shape)
        noise = std * jax.random.normal(key, out.shape)
        return jnp.clip(out + noise, -1.0, 1.0), std[..., 0]

    # the critic -----------------------------------------------------------------------------

    def init_critic(self, key, obs, act, cfg) -> dict:
        """The ensemble's parameters, stacked: ``cfg.n_critics`` independent inits."""
        return jax.vmap(lambda k: critic_network(cfg, act.shape[-1]).init(k, obs, act)["params"])(
            jax.random.split(key, cfg.n_critics))

    def q_values(self, critic_params, x, action, cfg, actor_params=None, prev=None):
        """Every critic's ``Q(o, a)``; with ``cfg.residual_actor`` and ``prev`` given the
        critic sees the change of command ``a - prev`` rather than ``a`` (what moves the
        residual wavefront, whatever the previous command was)."""
        a_in = action - prev if (cfg.residual_actor and prev is not None) else action
        return jax.vmap(lambda p: critic_network(cfg, action.shape[-1]).apply(
            {"params": p}, x, a_in))(critic_params)

    # the losses -----------------------------------------------------------------------------

    def actor_loss(self, actor_params, critic_params, log_alpha, x, key, cfg, n_actions: int,
                   prev=None):
        """``-Q(o, mu(o))``, the ensemble reduced by ``cfg.critic_reduce``. Returns ``(loss,
        log_prob)`` (``log_prob`` zero: a deterministic actor)."""
        out = actor_outputs(actor_params, x, prev, cfg)
        q = reduce_q(q_values(critic_params, x, out, cfg, prev=prev), cfg)
        return -q.mean(), jnp.zeros(x.shape[:-1])

    def temperature_step(self, tx, log_alpha, alpha_opt, log_prob, cfg, n_actions: int):
        """The entropy temperature after an actor step: unchanged (no temperature)."""
        return log_alpha, alpha_opt

    def gradient_block(self, params, opt_state, buffer, key, cfg, n_actions: int, ready):
        """``policy_delay`` critic steps then one actor (and temperature) step; parameters
        change only if ``ready`` (enough transitions collected)."""
        tx = optimizer()
        k_critic, k_actor, k_pi = jax.random.split(key, 3)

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
        (a_loss, log_prob), grads = jax.value_and_grad(self.actor_loss, has_aux=True)(
            params["actor"], critic, params["log_alpha"], x, k_pi, cfg, n_actions,
            b["obs"][..., -n_actions:])
        updates, actor_opt = tx.update(grads, opt_state["actor"], params["actor"])
        actor = optax.apply_updates(params["actor"], updates)
        log_alpha, alpha_opt = self.temperature_step(tx, params["log_alpha"], opt_state["alpha"],
                                                     log_prob, cfg, n_actions)

        new_params = dict(params, actor=actor, critic=critic, log_alpha=log_alpha)
        new_opt = {"actor": actor_opt, "critic": critic_opt, "alpha": alpha_opt}
        aux = {"critic_loss": c_loss.mean(), "q_mean": q_mean.mean(), "actor_loss": a_loss,
               "entropy": -log_prob.mean()}
        return _keep_if(ready, new_params, params), _keep_if(ready, new_opt, opt_state), aux


@dataclasses.dataclass(frozen=True)
class TD3(Strategy):
    """Deterministic policy gradient with Gaussian exploration noise (Fujimoto et al. 2018;
    with gamma = 0 its target networks and target-policy smoothing have nothing to do)."""


def _squash_log_prob(u, mean, log_std):
    """Log-density of ``a = tanh(u)``, ``u ~ N(mean, std)``, summed over the last axis."""
    log_gauss = gaussian_log_prob(u, mean, log_std)
    # log(1 - tanh(u)^2), written stably
    log_det = jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return log_gauss - log_det


def target_entropy(cfg, n_actions: int) -> float:
    """SAC's target entropy, nats: ``cfg.target_entropy`` (default -1) per action dimension."""
    per_dim = -1.0 if cfg.target_entropy is None else cfg.target_entropy
    return per_dim * n_actions


@dataclasses.dataclass(frozen=True)
class SAC(Strategy):
    """Stochastic tanh-squashed Gaussian actor, entropy-regularised, its temperature tuned to a
    target entropy (Haarnoja et al. 2018, SAC v2); it explores with its own std."""

    gaussian_actor = True
    learns_exploration = True

    def actor_head(self, out, base):
        """``(mean, log_std)`` before the squash, the mean shifted by the residual base."""
        return out[0] + base, out[1]

    def evaluation_action(self, out):
        return jnp.tanh(out[0])

    def explore(self, out, key, exploration_std):
        """A draw of the policy, ``tanh(mean + std * N(0, 1))``; its std is the policy's (mean
        over actions), ``exploration_std`` unused."""
        mean, log_std = out
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return jnp.tanh(u), jnp.exp(log_std).mean(axis=-1)

    def actor_loss(self, actor_params, critic_params, log_alpha, x, key, cfg, n_actions: int,
                   prev=None):
        """``alpha log pi(a|o) - Q(o, a)``, ``a`` reparametrised. Returns ``(loss, log_prob)``."""
        mean, log_std = actor_outputs(actor_params, x, prev, cfg)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        a = jnp.tanh(u)
        log_prob = _squash_log_prob(u, mean, log_std)
        q = reduce_q(q_values(critic_params, x, a, cfg, prev=prev), cfg)
        return jnp.mean(jnp.exp(log_alpha) * log_prob - q), log_prob

    def temperature_step(self, tx, log_alpha, alpha_opt, log_prob, cfg, n_actions: int):
        """One Adam step of ``log alpha`` towards the target entropy."""
        h = target_entropy(cfg, n_actions)
        g = jax.grad(lambda la: -la * jnp.mean(jax.lax.stop_gradient(log_prob) + h))(log_alpha)
        upd, alpha_opt = tx.update(g, alpha_opt, log_alpha)
        return optax.apply_updates(log_alpha, upd), alpha_opt


def init_precision(key, n_actions: int, cfg) -> dict:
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


def naf_advantage(critic_params, delta, cfg):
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


def naf_precision_matrix(critic_params, cfg):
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


@dataclasses.dataclass(frozen=True)
class NAF(Strategy):
    """Normalised advantage functions (Gu et al. 2016): ``Q(o, a) = V(o) - (a - mu(o))^T P
    (a - mu(o))``, whose maximiser ``mu`` is the policy, all learned by one regression of the
    reward; ``P`` is learned and constant over observations (an ideal DM has the same curvature
    everywhere): diagonal by default, low-rank plus diagonal, or full (``cfg.naf_precision``)."""

    joint_loss = True
    quadratic_advantage = True

    def init_critic(self, key, obs, act, cfg) -> dict:
        """Value networks ``V(o)`` (the critic on an empty action; ``encoder="shared"``: on the
        actor's first hidden layer) and the precision."""
        k_critic, k_precision = jax.random.split(key)
        v_in = (obs if cfg.encoder != "shared"
                else jnp.zeros((1, cfg.actor_hidden_sizes[0]), jnp.float32))
        n_actions = act.shape[-1]
        value_network = critic_network(cfg, n_actions)
        value = jax.vmap(lambda k: value_network.init(k, v_in, act[:, :0])["params"])(
            jax.random.split(k_critic, cfg.n_critics))
        return {"value": value, **init_precision(k_precision, n_actions, cfg)}

    def q_values(self, critic_params, x, action, cfg, actor_params=None, prev=None):
        """``V(o) + naf_advantage(a - mu(o))`` of every value network (``actor_params``
        needed: ``mu`` is the centre of the quadratic)."""
        n_actions = action.shape[-1]
        if cfg.encoder == "shared":  # one pass through the first layer for mu and every V
            x, raw = actor_network(cfg, n_actions, with_features=True).apply(
                {"params": actor_params}, x)
            mu = jnp.tanh(raw + residual_base(prev, cfg))
        else:
            mu = actor_outputs(actor_params, x, prev, cfg)
        value_network = critic_network(cfg, n_actions)
        v = jax.vmap(lambda p: value_network.apply({"params": p}, x, action[..., :0]))(
            critic_params["value"])
        return v + naf_advantage(critic_params, action - mu, cfg)

    def actor_loss(self, *args, **kwargs):
        raise TypeError("NAF has no actor loss: its actor learns through the critic's regression")

    def gradient_block(self, params, opt_state, buffer, key, cfg, n_actions: int, ready):
        """``policy_delay`` steps of the one regression loss, through the value networks, the
        precision and the actor (``mu`` is the critic's argmax) at once."""
        tx = optimizer()
        k_critic = jax.random.split(key, 3)[0]  # the first of the actor-critic block's keys

        def step(carry, k):
            critic, actor, c_opt, a_opt = carry
            b = replay.sample(buffer, k, cfg.minibatch_size)
            x = preprocess(params["obs_norm"], b["obs"], n_actions, cfg)
            target = scale_reward(params["reward_norm"], b["reward"], cfg)
            (loss, q_mean), (g_c, g_a) = jax.value_and_grad(
                lambda c, a: critic_loss(c, x, b["action"], target, cfg, a,
                                         b["obs"][..., -n_actions:]),
                argnums=(0, 1),
                has_aux=True)(critic, actor)
            u_c, c_opt = tx.update(g_c, c_opt, critic)
            u_a, a_opt = tx.update(g_a, a_opt, actor)
            return (optax.apply_updates(critic, u_c), optax.apply_updates(actor, u_a), c_opt,
                    a_opt), (loss, q_mean)

        (critic, actor, c_opt, a_opt), (c_loss, q_mean) = jax.lax.scan(
            step, (params["critic"], params["actor"], opt_state["critic"], opt_state["actor"]),
            jax.random.split(k_critic, cfg.policy_delay))
        new_params = dict(params, actor=actor, critic=critic)
        new_opt = dict(opt_state, actor=a_opt, critic=c_opt)
        aux = {"critic_loss": c_loss.mean(), "q_mean": q_mean.mean(),
               "actor_loss": jnp.float32(0.0), "entropy": jnp.float32(0.0)}
        return _keep_if(ready, new_params, params), _keep_if(ready, new_opt, opt_state), aux


#: The strategy of each algorithm (``OffPolicyConfig.algorithm``, the agent's name).
STRATEGIES: dict[str, Strategy] = {s.name: s for s in (TD3("td3"), SAC("sac"), NAF("naf"))}
