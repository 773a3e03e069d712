"""Trained policies outside training: load one in a line, apply it to images, score it.

    >>> from wavefront_rl import load_policy
    >>> policy = load_policy("runs/reference")          # doctest: +SKIP
    >>> command_nm = policy.command_nm(in_focus, diversity, previous_command)   # doctest: +SKIP

That is the call a testbed would make: two images (``M x M``, in the run's normalisation, i.e.
divided by the unaberrated in-focus peak for ``"common"``) and the previous command in action
units, returning the next absolute DM command.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import agents
from ..env import core
from ..env.benchmark import (benchmark_keys, benchmark_screens, classify_wrapping, run_episode, summary_stats,
                             wrapping_summary)
from ..env.params import EnvParams
from .config import ConfigError


class Policy:
    """A trained deterministic policy and the parameters it was trained on.

    ``agent``: the :class:`~wavefront_rl.agents.Agent` (:data:`wavefront_rl.agents.AGENTS`);
    ``agent_config`` its hyperparameters (default: the agent's defaults).
    """

    def __init__(self, params, env_params: EnvParams, seed: int | None = None,
                 agent: agents.Agent = agents.DEFAULT_AGENT, agent_config=None):
        spec = agent
        agent_config = spec.make_config() if agent_config is None else agent_config
        self.params = params
        self.env_params = env_params
        self.seed = seed
        self.agent = agent
        #: ``act_fn(params, obs) -> command``: the agent's deterministic policy, a pure
        #: (hashable) function to jit or trace, the one its training benchmarked; the
        #: environment clips its command to ``[-1, 1]``, and so do :meth:`__call__` and
        #: :meth:`act_batch`.
        self.act_fn = spec.policy_function(agent_config)
        self._act = jax.jit(self.act_fn)
        # For one observation at a time a numpy forward pass avoids JAX's dispatch cost (the
        # latency a testbed sees), where the agent has one (PPO's tanh MLP); else jitted.
        self._host_act = spec.host_policy(params, agent_config)

    @property
    def action_scale_nm(self) -> float:
        return self.env_params.resolved_action_scale_nm

    def observation(self, in_focus, diversity, previous_command) -> np.ndarray:
        """The observation vector from two images and the previous command (validated):
        :func:`~wavefront_rl.env.core.host_observation`."""
        return core.host_observation(in_focus, diversity, previous_command, self.env_params)

    def __call__(self, in_focus, diversity, previous_command) -> np.ndarray:
        """Next DM command in action units ``[-1, 1]^n_actuators``."""
        x = self.observation(in_focus, diversity, previous_command)
        if self._host_act is None:
            out = np.asarray(self._act(self.params, jnp.asarray(x[None], jnp.float32)))[0]
        else:
            out = self._host_act(x)
        return np.clip(out, -1.0, 1.0)

    def act_batch(self, obs) -> np.ndarray:
        """Commands in ``[-1, 1]`` for a batch of observation vectors ``(n, obs_size)``, finite
        (``ValueError`` otherwise, naming the rows)."""
        obs = np.asarray(obs, np.float32)
        size = self.env_params.observation_size
        if obs.ndim != 2 or obs.shape[1] != size:
            raise ValueError(f"obs must have shape (n, {size}) (two {self.env_params.detector_pixels}"
                             f"x{self.env_params.detector_pixels} images and {self.env_params.n_actuators} "
                             f"commands per row), got {obs.shape}")
        if not np.all(np.isfinite(obs)):  # as the single-frame call: no NaN command out
            rows = np.flatnonzero(~np.isfinite(obs).all(axis=1))
            raise ValueError(f"obs must be finite; rows {rows[:5].tolist()}"
                             f"{' ...' if rows.size > 5 else ''} are not")
        return np.clip(np.asarray(self._act(self.params, jnp.asarray(obs))), -1.0, 1.0)

    def command_nm(self, in_focus, diversity, previous_command) -> np.ndarray:
        """Next DM command as Zernike coefficients in nm RMS (Noll 2 ..)."""
        return self(in_focus, diversity, previous_command) * self.action_scale_nm


def load_policies(run_dir) -> list[Policy]:
    """Every seed's policy of a run directory's latest checkpoint, from one read of it.

    Only the policy parameters are read (:func:`~wavefront_rl.runs.checkpoint.load_policy_params`):
    no train state, environments or compilation are built.
    """
    from .checkpoint import load_policy_params
    from .rundir import load_run_config

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    params = load_policy_params(run_dir, cfg)
    return [Policy(jax.tree.map(lambda x: x[i], params), cfg.env, seed, cfg.agent, cfg.algo)
            for i, seed in enumerate(cfg.seeds)]


def load_policy(run_dir, seed_index: int = 0) -> Policy:
    """Load the policy of seed number ``seed_index`` of a run directory's latest checkpoint."""
    policies = load_policies(run_dir)
    if not (isinstance(seed_index, int) and 0 <= seed_index < len(policies)):
        raise ConfigError(f"seed_index must be in [0, {len(policies) - 1}], got {seed_index}")
    return policies[seed_index]


def evaluation_params(env_params: EnvParams, trained: EnvParams) -> EnvParams:
    """``env_params`` with what an agent was trained with kept: its DM action scale (paper,
    section 5.4: the trained gain, whatever RMS is evaluated) and its Strehl definition;
    :class:`ConfigError` if they change what the policy's networks take or give (the number of
    actuators, the detector size)."""
    p = env_params.replace(action_scale_nm=trained.resolved_action_scale_nm,
                           strehl_definition=trained.strehl_definition)
    if p.n_actuators != trained.n_actuators or p.observation_size != trained.observation_size:
        raise ConfigError("evaluation parameters must keep the trained n_actuators and detector size")
    return p


@functools.partial(jax.jit, static_argnums=(0, 2))
def _episode(act_fn, params, env_params: EnvParams, screens, noise_key):
    return run_episode(lambda obs: act_fn(params, obs), env_params, screens, noise_key)


def run_policy_episode(policy: Policy, env_params: EnvParams | None = None, n_screens: int | None = None,
                       seed: int = 0):
    """One episode of ``policy`` per screen: the benchmark (default) or ``n_screens`` fresh ones.

    ``env_params`` defaults to the training ones; the agent's trained action scale and Strehl
    definition are always kept (paper, section 5.4). Fresh screens and their noise come from
    ``split(PRNGKey(seed))``. Returns ``(params, screens, info0, infos)``: the parameters the
    episode ran with, the screens ``(n, n_modes)`` in nm, and
    :func:`~wavefront_rl.env.benchmark.run_episode`'s infos (``infos`` stacked over steps).
    """
    p = evaluation_params(env_params or policy.env_params, policy.env_params)
    if n_screens is None:
        screens = benchmark_screens(p)
        noise_key = benchmark_keys()[1]
    else:
        if not (isinstance(n_screens, int) and n_screens >= 1):
            raise ConfigError(f"screens must be an integer >= 1, got {n_screens!r}")
        k_screen, noise_key = jax.random.split(jax.random.PRNGKey(seed))
        screens = core.sample_screen(k_screen, p, (n_screens,))
    info0, infos = _episode(policy.act_fn, policy.params, p, screens, noise_key)
    return p, screens, info0, infos


def evaluate_policy(policy: Policy, env_params: EnvParams | None = None, n_screens: int | None = None,
                    seed: int = 0) -> dict:
    """Score a policy for one episode per screen: the benchmark (default) or ``n_screens`` fresh ones.

    The episode is :func:`run_policy_episode`'s: the agent's trained action scale is always
    kept (paper, section 5.4), whatever ``rms_nm`` is evaluated, and so is its Strehl definition
    (``strehl`` and ``strehl_measured`` are read as the run was trained; ``strehl_on_axis`` and
    ``strehl_peak`` give both definitions, noise-free). Returns summary statistics (mean,
    median, 25 and 75 %) of these end-of-episode values, of ``residual_rms_nm`` and of
    ``residual_wrapped_rms_nm`` (the residual modulo one wavelength, what the images see), and
    under ``wrapping`` the :func:`~wavefront_rl.env.benchmark.wrapping_summary` of the end
    states (wrapped ones, and ones that reach half a wave). With ``dm="gaussian"`` also
    ``fitting_limit_strehl`` (statistics of each screen's fitting-limit SR,
    :func:`~wavefront_rl.env.core.fitting_limit_strehl`), ``strehl_fraction_of_limit`` (of each
    screen's SR over its limit's) and ``fitting_limit_strehl_per_screen``.
    """
    p, screens, info0, infos = run_policy_episode(policy, env_params, n_screens, seed)
    sr = np.asarray(infos["strehl"])
    out = {
        "n_screens": int(sr.shape[1]),
        "screens": "benchmark" if n_screens is None else f"{n_screens} fresh (seed {seed})",
        "env": {k: getattr(p, k) for k in p.field_names()},
        "strehl_initial_mean": float(np.asarray(info0["strehl"]).mean()),
        "strehl_per_step_mean": [float(x) for x in sr.mean(axis=1)],
    }
    last = {k: np.asarray(infos[k])[-1] for k in ("strehl", "strehl_measured", "strehl_on_axis",
                                                  "strehl_peak", "residual_rms_nm")}
    bench = infos["bench"][-1] if "bench" in infos else None  # a bank's bench of each screen
    wrap = core.residual_wrapping(screens, infos["action"][-1], p, bench)
    last["residual_wrapped_rms_nm"] = np.asarray(wrap["wrapped_rms_nm"])
    out["strehl_definition"] = p.strehl_definition
    for name, x in last.items():
        out[name] = {k: float(v) for k, v in summary_stats(x).items()}
    out["wrapping"] = wrapping_summary(*classify_wrapping(wrap, p.wavelength_nm), last["strehl"])
    if p.mirror.has_fitting_limit:  # the actuator mirror: results as a fraction of each screen's limit
        limit = np.asarray(_fitting_limit_strehl(jnp.asarray(screens), p), np.float64)
        out["fitting_limit_strehl"] = {k: float(v) for k, v in summary_stats(limit).items()}
        out["strehl_fraction_of_limit"] = {k: float(v) for k, v in
                                           summary_stats(last["strehl"] / limit).items()}
        out["fitting_limit_strehl_per_screen"] = [float(x) for x in limit]
    return out


_fitting_limit_strehl = jax.jit(core.fitting_limit_strehl, static_argnums=1)
