"""Training the off-policy agents through the Gymnasium interface, one frame at a time on
the host (a testbed): :func:`train_gymnasium_state`, its resumable state
(:class:`GymnasiumState`), what its checkpoints hold, and the parameters of a file made a whole
set to train from.

A frame costs one dispatch of a compiled function (:func:`_host_act`), a learning iteration
another (:func:`_host_learn`): the update's own gradient steps and schedules
(:mod:`~wavefront_rl.agents.offpolicy.update`).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable, Optional

import flax.serialization
import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from ..._checks import is_int, require
from .. import replay
from .config import OffPolicyConfig
from .networks import (acting_params, init_params, n_actions_of, preprocess, transform_observation,
                       transform_reward, update_normalizer)
from .update import (exploration_ladder, explore, gradient_steps, init_optimizers,
                     learning_rates, scheduled_exploration_std, transition_example,
                     with_learning_rates)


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
    action, std = explore(params, x, obs[..., -n_act:], key, cfg, std)
    return params, action, std[0]


@functools.partial(jax.jit, static_argnums=(6,))
def _host_learn(params, opt_state, buffer, transitions, key, lrs, cfg: OffPolicyConfig):
    """Add ``transitions`` to the buffer and run one iteration's gradient blocks."""
    n_act = n_actions_of(params["actor"])
    if cfg.normalize_rewards:
        params = dict(params, reward_norm=update_normalizer(
            params["reward_norm"], transform_reward(transitions["reward"], cfg)[:, None]))
    buffer = replay.add(buffer, transitions)
    opt_state = with_learning_rates(opt_state, *lrs)
    params, opt_state, aux = gradient_steps(params, opt_state, buffer, key, cfg, n_act)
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
    return replay.init(cfg.buffer_size, transition_example(obs_size, n_actions))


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
    opt_state = flax.serialization.from_state_dict(init_optimizers(params), raw["opt_state"])
    for want, got in zip(jax.tree.leaves(init_optimizers(params)), jax.tree.leaves(opt_state)):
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

    The algorithm is that of :func:`~wavefront_rl.agents.offpolicy.update.update` with one
    environment: every step draws an exploring action, and every ``cfg.num_envs`` steps the
    transitions join the buffer and ``cfg.gradient_steps`` critic steps run (the same compiled
    functions). Episodes end when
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
    state, reset_seed = _starting_state(env, cfg, total, seed, initial_params, resume_from)
    params, opt_state, key, buffer = state.params, state.opt_state, state.key, state.buffer
    start, episode = state.steps, state.episode
    if replay is not None:
        buffer = fill_buffer(buffer, replay)
    hyper = {k: jnp.float32(v) for k, v in cfg.numbers().items()}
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
            info = _iteration_info(aux, pending, lrs, episode)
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


def _starting_state(env, cfg: OffPolicyConfig, total: int, seed: int,
                    initial_params: Optional[dict], resume_from: Optional[GymnasiumState]):
    """Where :func:`train_gymnasium_state` starts, as a :class:`GymnasiumState` (its buffer
    empty or ``resume_from``'s; ``episode``: the number of the first episode it plays), and
    the seed of the environment's first reset."""
    n_act = int(np.prod(env.action_space.shape))
    obs_size = int(np.prod(env.observation_space.shape))
    key = jax.random.PRNGKey(seed)
    k_net, key = jax.random.split(key)
    params = init_params(k_net, obs_size, n_act, cfg)
    if resume_from is None:
        if initial_params is not None:
            params = _checked_params(initial_params, params,
                                     f"initial_params (obs_size={obs_size}, n_actions={n_act})")
        return GymnasiumState(params, init_optimizers(params), key, 0, 0, 0,
                              empty_buffer(obs_size, n_act, cfg)), seed
    s = resume_from
    require(is_int(s.steps) and 0 <= s.steps <= total, "resume_from.steps",
            f"an integer in [0, total_steps = {total}]", s.steps)
    params = _checked_params(s.params, params,
                             f"resume_from.params (obs_size={obs_size}, n_actions={n_act})")
    buffer = empty_buffer(obs_size, n_act, cfg) if s.buffer is None else s.buffer
    # the episode in progress is cut off: it counts as finished if it had begun
    episode = s.episode + (1 if s.episode_frames else 0)
    reset_seed = int(np.random.SeedSequence([seed, s.steps]).generate_state(1)[0] >> 1)
    return GymnasiumState(params, s.opt_state, jnp.asarray(s.key), s.steps, episode, 0,
                          buffer), reset_seed


def _iteration_info(aux: dict, pending: dict, lrs, episode: int) -> dict:
    """What the callback gets after a learning iteration (:func:`train_gymnasium`)."""
    info = {k: float(v) for k, v in aux.items()}
    info.update(reward_mean=float(np.mean(pending["reward"])),
                strehl_measured_mean=float(np.mean(pending["strehl"])),
                exploration_std=float(np.mean(pending["std"])),
                critic_learning_rate=float(lrs[0]), actor_learning_rate=float(lrs[1]),
                episodes=episode)
    return info
