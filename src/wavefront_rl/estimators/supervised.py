"""A supervised-regression baseline: a network trained to read Zernike coefficients off the images.

The network maps the two images of a pupil (in focus and defocused, in units of the unaberrated
in-focus peak) to the residual wavefront (aberration plus DM) on the controllable Zernike modes,
in action units. It is trained by mean squared error on labelled pairs drawn from the sampler the
RL agent trains on (:func:`~wavefront_rl.env.core.sample_screen`, then the noisy observation at
the environment's SNR), fresh pairs every batch, generated inside one jit-compiled
``lax.scan``; no data set is stored. In closed loop
(:func:`~wavefront_rl.estimators.closed_loop.closed_loop_policy`) the estimate of the residual
is subtracted from the previous command at every step.

Which pupils it learns from is :attr:`SupervisedConfig.training_states`. By default
(``"mixed"``) half of every batch is the states of whole episodes of the network's own closed
loop with its current parameters (DAgger without a stored data set): the partly corrected pupils
that it meets after the first step, in the proportions it meets them; the other half is screens
partly corrected by a random fraction of themselves. Trained on first-step
images only (``"first_step"``, the screens with a zero DM command, how this baseline was first
built) the network never sees a small residual and stops at SR 0.78 on the reference benchmark;
``docs/supervised_closed_loop.md`` has the measurements.

Typical use::

    est = train_supervised(EnvParams(), SupervisedConfig(architecture="cnn"), progress=True)
    score = jax.jit(lambda: benchmark_metrics(est.policy(), est.env_params))()
    est.save("runs/supervised_cnn")
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .._checks import is_int, is_real, require, to_python_scalars
from ..networks import CNN, MLP
from ..env import core
from ..env.params import EnvParams
from .closed_loop import closed_loop_policy, images_from_observation
from .phase_diversity import require_zernike_mirror

ARCHITECTURES = ("mlp", "cnn")
INPUT_TRANSFORMS = ("none", "sqrt")
#: The states a network trains on (:attr:`SupervisedConfig.training_states`).
TRAINING_STATES = ("first_step", "scaled", "closed_loop", "mixed")
#: ``training_states`` of an ``estimator.json`` written before the field existed: such networks
#: were all trained on first-step images.
LEGACY_TRAINING_STATES = "first_step"
LOSSES = ("mse", "relative")
#: The floor of the ``"relative"`` loss's normalisation, nm RMS: about the Cramer-Rao bound of
#: the reference case at SNR 100 (1.26 nm), below which no estimate can be asked to be relative.
RELATIVE_LOSS_FLOOR_NM = 2.0
#: Points of :attr:`SupervisedEstimator.history` (at most; fewer when there are fewer batches).
HISTORY_POINTS = 100
#: Scan segments of a training with ``progress=True`` (one tqdm tick each).
PROGRESS_SEGMENTS = 20


@dataclasses.dataclass(frozen=True)
class SupervisedConfig:
    """Hyperparameters of the supervised baseline.

    Parameters
    ----------
    architecture : {"mlp", "cnn"}
        ``"mlp"``: the agent's actor network on the flattened images (tanh, orthogonal init,
        output gain 0.01, :class:`~wavefront_rl.agents.ppo.MLP`). ``"cnn"``: two 3x3
        convolutions of 16 and 32 channels, each with stride 2 (16x16 -> 8x8 -> 4x4 pixels), a
        64-unit dense layer, ReLU throughout, flax's default (LeCun-normal) init (:class:`CNN`).
    hidden_sizes : tuple of int
        Hidden widths of the ``"mlp"``; unused by ``"cnn"``. Default ``(256, 256)``; the agent's
        actor is ``(64, 64)``, which reaches SR 0.9917 where ``(256, 256)`` reaches 0.9932 (2 M
        closed-loop samples, sqrt input, ``docs/supervised_closed_loop.md``).
    n_samples : int
        Environment samples (labelled image pairs) to train on; rounded *up* to a whole number
        of batches, ``ceil(n_samples / batch_size)``. Default 10 000 000, the RL reference
        training's 10 M environment steps.
    batch_size : int
        Samples per gradient step. Default 1024.
    learning_rate : float
        Initial Adam learning rate, cosine-decayed to 0 over the training. Default 1e-3.
    seed : int
        Seeds the initial parameters and every sample; the same seed gives the same network.
    input_transform : {"none", "sqrt"}
        ``"sqrt"`` feeds ``sqrt(max(I, 0))`` instead of the intensities ``I``, which compresses
        the dynamic range between the core and the faint wings of the images. Default
        ``"sqrt"`` (measured: SR 0.9932 against 0.9900 with ``"none"``, same training).
    training_states : {"mixed", "closed_loop", "scaled", "first_step"}
        The pupils whose images the network learns to read; the label is always the true
        residual (aberration plus DM) on the controllable modes, in action units.
        ``"closed_loop"`` (DAgger on the network's own policy): every batch runs
        ``ceil(batch_size / episode_length)`` fresh screens through a whole episode of the
        closed loop with the *current* parameters (no gradient through the rollout) and trains
        on the ``batch_size`` states of it (a random subset when the division is not exact), so
        that the network sees the partly corrected pupils it meets in closed loop, in their
        proportions. ``"scaled"``: each screen is partly corrected by a DM command
        ``-(1 - u)`` times its controllable part, ``u`` uniform in [0, 1] per sample (clipped to
        the DM range; the uncontrolled modes keep their value): residuals of every size from 0
        up to the screen's. ``"first_step"``: the screens with a zero DM command only, the
        reset state (how every network was trained before this option existed; SR 0.78 on the
        reference benchmark, ``docs/supervised_closed_loop.md``). ``"mixed"`` (default): half of
        every batch ``"closed_loop"``, the other half ``"scaled"``: the closed loop's states and
        the small residuals of every shape that ``"scaled"`` adds (measured on the reference
        case, 10 M samples: SR 0.9987, residual 2.8 nm; ``docs/supervised_closed_loop.md``).
    loss : {"mse", "relative"}
        ``"mse"``: the mean squared error of the residual in action units. ``"relative"``: each
        sample's squared error divided by its residual's squared norm plus
        :data:`RELATIVE_LOSS_FLOOR_NM` squared, so that a 10 nm residual counts as much as a
        100 nm one: what closes the loop is the estimate's *relative* error, the factor by
        which each step shrinks the residual.
    """

    architecture: str = "mlp"
    hidden_sizes: tuple[int, ...] = (256, 256)
    n_samples: int = 10_000_000
    batch_size: int = 1024
    learning_rate: float = 1e-3
    seed: int = 0
    input_transform: str = "sqrt"
    training_states: str = "mixed"
    loss: str = "mse"

    def __post_init__(self):
        if isinstance(self.hidden_sizes, list):  # as read back from JSON
            object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        to_python_scalars(self)
        require(self.architecture in ARCHITECTURES, "architecture", f"one of {ARCHITECTURES}",
                self.architecture)
        require(isinstance(self.hidden_sizes, tuple) and len(self.hidden_sizes) >= 1
                and all(is_int(h) and h >= 1 for h in self.hidden_sizes), "hidden_sizes",
                "a non-empty tuple of integers >= 1", self.hidden_sizes)
        require(is_int(self.batch_size) and self.batch_size >= 1, "batch_size",
                "an integer >= 1", self.batch_size)
        # batch indices are folded into the key as int32
        require(is_int(self.n_samples) and 1 <= self.n_samples < 2**31, "n_samples",
                "an integer in [1, 2**31)", self.n_samples)
        require(is_real(self.learning_rate) and self.learning_rate > 0, "learning_rate",
                "a finite number > 0", self.learning_rate)
        require(is_int(self.seed) and 0 <= self.seed < 2**31, "seed",
                "an integer in [0, 2**31)", self.seed)
        require(self.input_transform in INPUT_TRANSFORMS, "input_transform",
                f"one of {INPUT_TRANSFORMS}", self.input_transform)
        require(self.training_states in TRAINING_STATES, "training_states",
                f"one of {TRAINING_STATES}", self.training_states)
        require(self.loss in LOSSES, "loss", f"one of {LOSSES}", self.loss)

    @property
    def n_batches(self) -> int:
        """Gradient steps, ``ceil(n_samples / batch_size)``."""
        return -(-self.n_samples // self.batch_size)


def _network(config: SupervisedConfig, n_out: int) -> nn.Module:
    if config.architecture == "mlp":
        return MLP(config.hidden_sizes, n_out, 0.01)
    return CNN(n_out)


def _features(config: SupervisedConfig, images):
    """The network input of images ``(n, 2, M, M)`` in peak units."""
    x = jnp.asarray(images, jnp.float32)
    if config.input_transform == "sqrt":
        x = jnp.sqrt(jnp.maximum(x, 0.0))  # noise makes pixels negative
    return x.reshape(x.shape[:-3] + (-1,)) if config.architecture == "mlp" else x


def _forward(config: SupervisedConfig, n_out: int, params, images):
    """Network output in action units, ``(n, n_out)``, for images ``(n, 2, M, M)``."""
    return _network(config, n_out).apply({"params": params}, _features(config, images))


_forward_jit = jax.jit(_forward, static_argnums=(0, 1))


def _optimizer(config: SupervisedConfig):
    return optax.adam(optax.cosine_decay_schedule(config.learning_rate, config.n_batches))


def _init_params(config: SupervisedConfig, env_params: EnvParams, key):
    # eager, on the host: the MLP's orthogonal init runs its QR in numpy (see ppo.orthogonal_init)
    m = env_params.detector_pixels
    x = _features(config, jnp.zeros((1, 2, m, m), jnp.float32))
    return _network(config, env_params.n_actuators).init(key, x)["params"]


def _observe_images(key, aberration_nm, action, env_params: EnvParams):
    """Noisy images ``(n, 2, M, M)`` (peak units) of the pupils ``aberration + DM(action)``,
    ``action`` already clipped: what the closed loop's estimator reads."""
    obs, _ = core.observe(key, aberration_nm, action, env_params)
    return images_from_observation(obs, env_params)


def _batch_states(config: SupervisedConfig, env_params: EnvParams, key, params):
    """``(images, target)`` of one batch: ``(batch, 2, M, M)`` and ``(batch, n_actuators)``,
    the target being the residual on the controllable modes in action units."""
    n_act, batch = env_params.n_actuators, config.batch_size
    scale = jnp.float32(env_params.resolved_action_scale_nm)
    if config.training_states == "mixed":
        half = batch // 2
        parts = [_batch_states(dataclasses.replace(config, batch_size=b, training_states=t),
                               env_params, jax.random.fold_in(key, j), params)
                 for j, (b, t) in enumerate(((half, "closed_loop"), (batch - half, "scaled")))
                 if b > 0]
        return tuple(jnp.concatenate(x) for x in zip(*parts))
    k_screen, k_noise = jax.random.split(key)  # those of first-step training before the option
    k_other = jax.random.fold_in(key, 1)
    if config.training_states == "first_step":
        screens = core.sample_screen(k_screen, env_params, (batch,))
        obs, _, _ = jax.vmap(lambda k, c: core.reset_to(k, c, env_params))(
            jax.random.split(k_noise, batch), screens)
        return images_from_observation(obs, env_params), screens[:, :n_act] / scale
    if config.training_states == "scaled":
        screens = core.sample_screen(k_screen, env_params, (batch,))
        u = jax.random.uniform(k_other, (batch, 1), jnp.float32)
        action = jnp.clip(-(1.0 - u) * screens[:, :n_act] / scale, -1.0, 1.0)
        images = _observe_images(k_noise, screens, action, env_params)
        return images, screens[:, :n_act] / scale + action
    # "closed_loop": whole episodes of the current network, every state before each action
    length = int(env_params.episode_length)
    n_screens = -(-batch // length)
    screens = core.sample_screen(k_screen, env_params, (n_screens,))
    params = jax.lax.stop_gradient(params)

    def one_step(action, k):
        images = _observe_images(k, screens, action, env_params)
        target = screens[:, :n_act] / scale + action
        new = jnp.clip(action - _forward(config, n_act, params, images), -1.0, 1.0)
        return new, (images, target)

    zero = jnp.zeros((n_screens, n_act), jnp.float32)
    _, (images, target) = jax.lax.scan(one_step, zero, jax.random.split(k_noise, length))
    images = images.reshape((-1,) + images.shape[2:])
    target = target.reshape((-1, n_act))
    if length * n_screens != batch:  # a random subset of the states
        keep = jax.random.permutation(k_other, length * n_screens)[:batch]
        images, target = images[keep], target[keep]
    return images, target


@functools.partial(jax.jit, static_argnums=(0, 1))
def _train_segment(env_params: EnvParams, config: SupervisedConfig, key, params, opt_state,
                   batch_indices):
    """Gradient steps on batches ``batch_indices``: ``(params, opt_state, losses)``."""
    n_act = env_params.n_actuators
    tx = _optimizer(config)

    def one_batch(carry, i):
        params, opt_state = carry
        # keyed by the batch index, so that splitting the scan into segments changes nothing
        images, target = _batch_states(config, env_params, jax.random.fold_in(key, i), params)

        if config.loss == "relative":
            floor = RELATIVE_LOSS_FLOOR_NM / env_params.resolved_action_scale_nm
            weight = 1.0 / (jnp.sum(target * target, -1, keepdims=True) + jnp.float32(floor) ** 2)
            weight = weight / jnp.mean(weight)  # the same mean step size as "mse"
        else:
            weight = jnp.float32(1.0)

        def loss_fn(p):
            return (weight * optax.squared_error(_forward(config, n_act, p, images), target)).mean()

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(one_batch, (params, opt_state), batch_indices)
    return params, opt_state, losses


def train_supervised(env_params: EnvParams, config: SupervisedConfig = SupervisedConfig(),
                     progress: bool = False) -> "SupervisedEstimator":
    """Train the regression network on ``config.n_batches`` fresh batches of ``env_params``.

    Parameters
    ----------
    env_params : EnvParams
        The environment whose sampler, noise, images and action scale the network learns.
    config : SupervisedConfig
    progress : bool
        Split the one jit-compiled scan into about :data:`PROGRESS_SEGMENTS` scans in a row and
        show a tqdm bar over samples; the result is the same bit for bit (batch keys depend on
        the batch index only), at the cost of a second compilation when the last segment is
        shorter.

    Returns
    -------
    SupervisedEstimator
        Zernike mirror only (``ValueError`` naming ``dm`` with ``dm="gaussian"``).
    """
    require_zernike_mirror(env_params, "the supervised estimator")
    k_init, k_data = jax.random.split(jax.random.PRNGKey(config.seed))
    params = _init_params(config, env_params, k_init)
    opt_state = _optimizer(config).init(params)
    static = dataclasses.replace(config, seed=0)  # the seed enters as a key: one compilation
    n, batch = config.n_batches, config.batch_size
    length = -(-n // PROGRESS_SEGMENTS) if progress else n
    losses = []
    with tqdm(total=n * batch, desc="supervised", unit="sample", unit_scale=True,
              disable=not progress) as bar:
        for s in range(0, n, length):
            idx = jnp.arange(s, min(s + length, n), dtype=jnp.int32)
            params, opt_state, seg = _train_segment(env_params, static, k_data, params,
                                                    opt_state, idx)
            losses.append(np.asarray(seg))
            bar.update(len(idx) * batch)
    losses = np.concatenate(losses)
    block = -(-n // HISTORY_POINTS)
    history = np.array([losses[i:i + block].mean() for i in range(0, n, block)])
    return SupervisedEstimator(config, env_params, params, history, n * batch)


class SupervisedEstimator:
    """A trained regression network as a closed-loop estimator.

    Attributes
    ----------
    config : SupervisedConfig
    env_params : EnvParams
        The environment it was trained on (its images, modes and action scale).
    params : flax parameters
    history : numpy array
        Mean training loss (MSE of the target in action units, squared) over consecutive blocks
        of ``ceil(n_batches / HISTORY_POINTS)`` batches, in training order.
    n_samples : int
        Environment samples used in training, ``n_batches * batch_size``.
    """

    def __init__(self, config, env_params, params, history, n_samples):
        self.config, self.env_params, self.params = config, env_params, params
        self.history, self.n_samples = np.asarray(history, np.float64), int(n_samples)

    def estimate_residual_nm(self, images_peak):
        """Residual on the controllable modes, ``(n, n_actuators)`` nm RMS (Noll 2 ..), of
        images ``(n, 2, M, M)`` in in-focus peak units. JAX-traceable; a concrete argument has
        its shape checked (``ValueError``)."""
        p, n_act = self.env_params, self.env_params.n_actuators
        if isinstance(images_peak, jax.core.Tracer):
            out = _forward(self.config, n_act, self.params, images_peak)
        else:
            m, shape = p.detector_pixels, np.shape(images_peak)
            if len(shape) != 4 or shape[1:] != (2, m, m):
                raise ValueError(f"images_peak must have shape (n, 2, {m}, {m}) (in-focus and "
                                 f"diversity images, peak units), got {shape}")
            out = _forward_jit(self.config, n_act, self.params, images_peak)
        return out * jnp.float32(p.resolved_action_scale_nm)

    def policy(self, env_params: EnvParams | None = None):
        """``act(obs)`` subtracting the estimate from the previous command (traceable)."""
        return closed_loop_policy(self.estimate_residual_nm, env_params or self.env_params)

    def save(self, directory) -> None:
        """Write ``params.msgpack`` and ``estimator.json`` into ``directory`` (created)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        (d / "params.msgpack").write_bytes(flax.serialization.to_bytes(self.params))
        meta = {"config": dataclasses.asdict(self.config),
                "env_params": {k: getattr(self.env_params, k) for k in EnvParams.field_names()},
                "n_samples": self.n_samples, "history": self.history.tolist()}
        (d / "estimator.json").write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, directory) -> "SupervisedEstimator":
        """Read what :meth:`save` wrote; ``ValueError`` if missing or inconsistent."""
        d = Path(directory)
        params_path, meta_path = d / "params.msgpack", d / "estimator.json"
        require(params_path.is_file() and meta_path.is_file(), "directory",
                "a directory holding params.msgpack and estimator.json", str(d))
        try:
            meta = json.loads(meta_path.read_text())
            # written before training_states existed: trained on first-step images
            config = SupervisedConfig(**{"training_states": LEGACY_TRAINING_STATES,
                                         **meta["config"]})
            env_params = EnvParams(**meta["env_params"])
            params = flax.serialization.msgpack_restore(params_path.read_bytes())
            n_samples, history = meta["n_samples"], meta["history"]
        except (ValueError, TypeError, KeyError) as e:  # JSONDecodeError is a ValueError
            raise ValueError(f"{d} does not hold a readable supervised estimator: {e}") from None
        params = jax.tree_util.tree_map(jnp.asarray, params)
        # the parameters must fit this environment's images and actuators
        expected = jax.eval_shape(lambda: _init_params(config, env_params, jax.random.PRNGKey(0)))
        shapes = lambda t: jax.tree_util.tree_map(lambda a: tuple(a.shape), t)
        require(shapes(params) == shapes(expected), "params.msgpack",
                f"parameters for images (n, 2, {env_params.detector_pixels}, "
                f"{env_params.detector_pixels}) and {env_params.n_actuators} actuators "
                f"(as in {meta_path.name})", str(params_path))
        return cls(config, env_params, params, history, n_samples)
