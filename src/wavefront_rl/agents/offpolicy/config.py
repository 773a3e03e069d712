"""The off-policy agents' hyperparameters (:class:`OffPolicyConfig`) and their validation.

What differs between TD3, SAC and NAF is each one's strategy
(:mod:`~wavefront_rl.agents.offpolicy.strategies`): a configuration names it by ``algorithm``
(the agent's name) and reaches it as :attr:`OffPolicyConfig.strategy`; the validation asks the
strategy what it allows (its own exploration, a shared encoder, a precision) instead of
comparing names.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Optional

from ..._checks import is_int, is_real, require, to_python_scalars
from ..common import AgentConfigMethods, linear_schedule_flag, step_count
from .strategies import STRATEGIES, Strategy

#: The algorithms, each a strategy (:data:`~wavefront_rl.agents.offpolicy.strategies.STRATEGIES`).
ALGORITHMS = tuple(STRATEGIES)
REWARD_TRANSFORMS = ("identity", "log_strehl")
OBS_TRANSFORMS = ("identity", "sqrt", "log")
ENCODERS = ("mlp", "cnn", "shared")
NAF_PRECISIONS = ("diagonal", "low_rank", "full")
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
    def strategy(self) -> Strategy:
        """What this ``algorithm`` does its own way: its actor's output, critic, losses and
        exploration (:mod:`~wavefront_rl.agents.offpolicy.strategies`)."""
        return STRATEGIES[self.algorithm]

    @property
    def batch_size(self) -> int:
        """Environment steps per update, ``num_envs * steps_per_update``."""
        return self.num_envs * self.steps_per_update

    @property
    def replay_ratio(self) -> float:
        """Times each transition is drawn on average, ``gradient_steps * minibatch_size / num_envs``."""
        return self.gradient_steps * self.minibatch_size / self.num_envs


def _validate_config(c: OffPolicyConfig) -> None:
    """Raise ``ValueError`` naming the first bad parameter and its allowed range (the checks in
    the order of the fields' groups: sizes, learning, exploration, inputs and networks)."""
    require(c.algorithm in ALGORITHMS, "algorithm", f"one of {ALGORITHMS}", c.algorithm)
    strategy = STRATEGIES[c.algorithm]
    _check_sizes(c)
    _check_learning(c)
    _check_exploration(c, strategy)
    _check_inputs_and_networks(c, strategy)
    require(is_int(c.total_timesteps) and c.batch_size <= c.total_timesteps < 2**31,
            "total_timesteps",
            f"an integer in [num_envs * steps_per_update = {c.batch_size}, 2**31)",
            c.total_timesteps)
    if c.learning_starts < c.minibatch_size:
        warnings.warn(f"learning_starts = {c.learning_starts} is below minibatch_size = "
                      f"{c.minibatch_size}: the first minibatches repeat the few transitions "
                      "collected (raise learning_starts to at least minibatch_size)",
                      stacklevel=4)


def _check_sizes(c: OffPolicyConfig) -> None:
    """Environments, iterations, gradient steps, minibatches and the buffer."""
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


def _check_learning(c: OffPolicyConfig) -> None:
    """Learning rates, their schedule and the networks' widths."""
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


def _check_exploration(c: OffPolicyConfig, strategy: Strategy) -> None:
    """The noise std, its schedule and ladder (not for a strategy that learns its own
    exploration), and SAC's entropy target and temperature."""
    require(is_real(c.exploration_std) and 0 <= c.exploration_std <= 1, "exploration_std",
            "a number in [0, 1] (action units)", c.exploration_std)
    if c.exploration_std_final is not None:
        require(not strategy.learns_exploration, "exploration_std_final",
                f"None for {c.algorithm} (its policy's own std explores)",
                c.exploration_std_final)
        require(is_real(c.exploration_std_final) and 0 <= c.exploration_std_final <= c.exploration_std,
                "exploration_std_final",
                f"None or a number in [0, exploration_std = {c.exploration_std}]",
                c.exploration_std_final)
    if c.exploration_std_min is not None:
        require(not strategy.learns_exploration, "exploration_std_min",
                f"None for {c.algorithm} (its policy's own std explores)", c.exploration_std_min)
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


def _check_inputs_and_networks(c: OffPolicyConfig, strategy: Strategy) -> None:
    """Observation and reward transforms, the encoder and NAF's precision (what the strategy
    allows)."""
    require(c.obs_transform in OBS_TRANSFORMS, "obs_transform", f"one of {OBS_TRANSFORMS}",
            c.obs_transform)
    for name in ("normalize_observations", "normalize_rewards", "residual_actor"):
        require(isinstance(getattr(c, name), bool), name, "a bool", getattr(c, name))
    require(c.encoder in ENCODERS, "encoder", f"one of {ENCODERS}", c.encoder)
    require(c.encoder != "shared" or strategy.joint_loss, "encoder",
            "'mlp' or 'cnn' unless algorithm = 'naf' ('shared' needs NAF's single loss)",
            c.encoder)
    if c.naf_precision is not None:
        require(strategy.quadratic_advantage, "naf_precision", "None unless algorithm = 'naf'",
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
