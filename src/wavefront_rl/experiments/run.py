"""Training runs on disk: a directory a person can read, resume and compare.

A run directory holds

* ``config.toml``: the fully resolved configuration (seeds, ``[env]``, ``[ppo]``);
* ``metrics.csv``: one row per update and seed (columns in :data:`CSV_COLUMNS`);
* ``summary.json``: final benchmark Strehl statistics per seed and across seeds, steps, wall
  time, package / JAX versions and device;
* ``policy.msgpack``: the policy parameters of every seed alone (about 0.1 MB), written with
  the final checkpoint; enough to load, evaluate and compare the agents once the checkpoint is
  deleted (committed results keep only this file);
* ``checkpoint.msgpack``: the whole batched train state (parameters, optimiser state,
  environments, RNG key, update counter), written atomically (temporary file + rename) every
  ``checkpoint_every`` updates, at the end, and when the run is interrupted (Ctrl-C, SIGTERM);
  ``checkpoint.json`` beside it records its format, update and config fingerprint;
* ``learning_curve.png``: mean benchmark Strehl across seeds against steps, with the 25-75 % band;
* ``tensorboard/seed_<s>/`` (only with ``tensorboard=True``, needs the ``tensorboard`` extra):
  the ``metrics.csv`` columns as TensorBoard scalars against timesteps, one run per seed
  (``tensorboard --logdir RUN_DIR/tensorboard``). A resumed run keeps writing there, purging the
  events written after the checkpoint it resumes from (as it drops those rows of the CSV).

``--resume DIR`` reloads the checkpoint and continues; rows of ``metrics.csv`` written after it
are dropped first, so the file is the same as an uninterrupted run's (except wall time), and the
final parameters are bitwise identical on the same machine (same compiled program, same inputs).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
import signal
import sys
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from .. import __version__
from ..agents import offpolicy, ppo
from ..env.benchmark import benchmark_evaluator, summary_stats
from .config import AGENTS, ConfigError, RunConfig, read_config_file, resolve

CHECKPOINT_FORMAT = "wavefront-rl/ppo-checkpoint/1"
#: Checkpoint format of each agent (PPO's is the one runs have always written).
CHECKPOINT_FORMATS = {a: CHECKPOINT_FORMAT if a == "ppo" else "wavefront-rl/offpolicy-checkpoint/1"
                      for a in AGENTS}
#: Columns of ``metrics.csv``. ``bench_*``: the deterministic policy on the 100 benchmark
#: screens (:func:`wavefront_rl.env.benchmark.benchmark_metrics`), the Strehl under the run's
#: ``strehl_definition`` and, as ``bench_strehl_on_axis_mean`` / ``bench_strehl_peak_mean``,
#: under both; ``*_tiptilt`` / ``*_higher``: Noll 2-3 and the other modes apart.
CSV_COLUMNS = (
    "update", "seed", "timesteps", "wall_s",
    "bench_strehl_mean", "bench_strehl_median", "bench_strehl_p25", "bench_strehl_p75",
    "bench_strehl_measured_mean", "bench_strehl_on_axis_mean", "bench_strehl_peak_mean",
    "bench_residual_rms_nm", "bench_residual_rms_nm_no_tiptilt", "bench_image_offset_px",
    "bench_clip_fraction_tiptilt", "bench_clip_fraction_higher",
    "train_reward_mean", "train_strehl_mean",
    "policy_loss", "value_loss", "entropy", "approx_kl", "approx_kl_tiptilt", "approx_kl_higher",
    "clip_fraction", "learning_rate", "std", "std_tiptilt", "std_higher",
    "minibatch_steps",
)
#: Columns of ``metrics.csv`` for the off-policy agents (``td3``, ``sac``, ``naf``): the same
#: benchmark and training columns, then their own (see :func:`wavefront_rl.agents.offpolicy.update`).
OFFPOLICY_CSV_COLUMNS = CSV_COLUMNS[:18] + (
    "critic_loss", "critic_error_fresh", "q_mean", "actor_loss", "entropy", "temperature",
    "exploration_std", "critic_learning_rate", "actor_learning_rate", "gradient_steps",
)


def agent_module(cfg: RunConfig):
    """The module that trains ``cfg.agent``: :mod:`~wavefront_rl.agents.ppo` or
    :mod:`~wavefront_rl.agents.offpolicy` (same ``init`` / ``update`` / ``train`` interface)."""
    return ppo if cfg.agent == "ppo" else offpolicy


def policy_function(cfg: RunConfig):
    """``policy(params, obs) -> action`` of the run's agent (hashable; what the benchmark runs):
    PPO's unclipped mean, which the environment clips, or the off-policy deterministic action."""
    return ppo.policy_mean if cfg.agent == "ppo" else offpolicy.policy_function(cfg.offpolicy)


def csv_columns(cfg: RunConfig) -> tuple:
    """The ``metrics.csv`` columns of the run's agent."""
    return CSV_COLUMNS if cfg.agent == "ppo" else OFFPOLICY_CSV_COLUMNS


def fingerprint(cfg: RunConfig) -> str:
    """Short hash of the resolved configuration (ties a checkpoint to its run)."""
    return hashlib.sha256(cfg.to_toml().encode()).hexdigest()[:16]


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(run_dir: Path, state, cfg: RunConfig,
                    checkpoint_every: int | None = None) -> None:
    """Write the train state atomically, then its description (``checkpoint.json``)."""
    _atomic_write(run_dir / "checkpoint.msgpack", flax.serialization.to_bytes(state))
    meta = {"format": CHECKPOINT_FORMATS[cfg.agent], "update": int(np.asarray(state.update).max()),
            "fingerprint": _file_fingerprint(run_dir) or fingerprint(cfg), "version": __version__,
            "action_scale_nm": cfg.env.resolved_action_scale_nm,
            "strehl_definition": cfg.env.strehl_definition}
    if checkpoint_every is not None:
        meta["checkpoint_every"] = checkpoint_every
    _atomic_write(run_dir / "checkpoint.json", json.dumps(meta, indent=1).encode())


#: Environment fields added after runs were first written, with the value those runs used.
#: A ``config.toml`` without one of them is read with that value, so an old run keeps its own
#: definitions (its checkpoint still matches: fingerprints are those of the file on disk).
LEGACY_ENV_DEFAULTS = {"strehl_definition": "peak"}


def load_run_config(run_dir: Path) -> RunConfig:
    """The resolved configuration of a run directory (older runs: see :data:`LEGACY_ENV_DEFAULTS`)."""
    if not (run_dir / "config.toml").is_file():
        raise ConfigError(f"{run_dir} is not a wavefront-rl run directory (no config.toml)")
    raw = read_config_file(str(run_dir / "config.toml"))
    env = dict(raw.get("env", {}))
    for k, v in LEGACY_ENV_DEFAULTS.items():
        env.setdefault(k, v)
    return resolve({**raw, "env": env})


def _file_fingerprint(run_dir: Path) -> str | None:
    """Fingerprint of the ``config.toml`` text on disk (what the run wrote when it started)."""
    path = run_dir / "config.toml"
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else None


def init_state(cfg: RunConfig):
    """A fresh train state of a run, scored on the paper's benchmark after every update."""
    return agent_module(cfg).init(list(cfg.seeds), cfg.env, cfg.algo,
                                  evaluate=benchmark_evaluator(policy_function(cfg), cfg.env.canonical()))


def read_checkpoint_meta(run_dir: Path, cfg: RunConfig) -> dict:
    """``checkpoint.json`` of a run, checked against the run; :class:`ConfigError` if it is
    missing, corrupt, foreign or written by another configuration."""
    meta_path, ckpt = run_dir / "checkpoint.json", run_dir / "checkpoint.msgpack"
    if not ckpt.is_file() or not meta_path.is_file():
        raise ConfigError(f"{run_dir} has no checkpoint yet (checkpoint.msgpack + checkpoint.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ConfigError(f"{meta_path} is corrupt") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMATS[cfg.agent]:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise ConfigError(f"{ckpt} is not a wavefront-rl {cfg.agent.upper()} checkpoint "
                          f"(format {fmt!r})")
    # A checkpoint belongs to the config.toml beside it: the fingerprint is that of the file as
    # the run wrote it, which also holds for runs written by an older version of to_toml.
    if meta.get("fingerprint") not in {fingerprint(cfg), _file_fingerprint(run_dir)}:
        raise ConfigError(f"{ckpt} was written by a different configuration than {run_dir}/config.toml")
    if not isinstance(meta.get("update"), int):
        raise ConfigError(f"{meta_path} is corrupt (no update counter)")
    return meta


def load_checkpoint(run_dir: Path, cfg: RunConfig):
    """Restore the whole train state, checking that it belongs to this run (to resume it)."""
    meta = read_checkpoint_meta(run_dir, cfg)
    ckpt = run_dir / "checkpoint.msgpack"
    template = init_state(cfg)
    try:
        raw = flax.serialization.msgpack_restore(ckpt.read_bytes())
        # Checkpoints written before the numeric parameters were traced have no "numbers", and
        # older ones lack those traced since (lr_schedule, total_timesteps): they are those of
        # the configuration.
        expected = flax.serialization.to_state_dict(template.numbers)
        numbers = raw.setdefault("numbers", {})
        for group, values in expected.items():
            for name, value in values.items():
                numbers.setdefault(group, {}).setdefault(name, value)
        state = flax.serialization.from_state_dict(template, raw)
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    if int(np.asarray(state.update).max()) != meta["update"]:
        raise ConfigError(f"{ckpt} does not match checkpoint.json (update counter differs)")
    return state


POLICY_FORMAT = "wavefront-rl/ppo-policy/1"
POLICY_FORMATS = {a: POLICY_FORMAT if a == "ppo" else "wavefront-rl/offpolicy-policy/1" for a in AGENTS}


def save_policy(run_dir: Path, state, cfg: RunConfig) -> None:
    """Write ``policy.msgpack``: the policy parameters of every seed with the update and config
    fingerprint, about 0.1 MB against the checkpoint's megabytes (what a committed result
    keeps; :func:`load_policy_params` reads it when there is no checkpoint)."""
    blob = {"format": POLICY_FORMATS[cfg.agent], "update": int(np.asarray(state.update).max()),
            "fingerprint": _file_fingerprint(run_dir) or fingerprint(cfg),
            "params": jax.tree.map(np.asarray, state.params)}
    _atomic_write(run_dir / "policy.msgpack", flax.serialization.msgpack_serialize(blob))


def load_policy_params(run_dir: Path, cfg: RunConfig):
    """The policy parameters of every seed (leading axis seeds), read without building a train
    state: the checkpoint's ``params`` entry (or, without a checkpoint, ``policy.msgpack``), its
    shapes checked against the configuration.

    This is what loading a trained policy needs; it costs a file read, no environment resets
    and no compilation.
    """
    ckpt, policy = run_dir / "checkpoint.msgpack", run_dir / "policy.msgpack"
    policy_raw = None
    if policy.is_file() and (cfg.agent != "ppo" or not ckpt.is_file()):  # else unused
        try:
            policy_raw = flax.serialization.msgpack_restore(policy.read_bytes())
        except Exception:
            policy_raw = None
    # the policy file when there is no checkpoint; for an off-policy agent also when it is the
    # checkpoint's update, since that checkpoint holds the replay buffer (hundreds of MB)
    ckpt_meta = read_checkpoint_meta(run_dir, cfg) if ckpt.is_file() else None
    use_policy = policy.is_file() and (ckpt_meta is None or (
        cfg.agent != "ppo" and isinstance(policy_raw, dict)
        and policy_raw.get("update") == ckpt_meta["update"]))
    if use_policy:
        raw = policy_raw
        ok = isinstance(raw, dict) and raw.get("format") == POLICY_FORMATS[cfg.agent]
        if not ok:
            raise ConfigError(f"{policy} is corrupt or not a wavefront-rl policy file")
        if raw.get("fingerprint") not in {fingerprint(cfg), _file_fingerprint(run_dir)}:
            raise ConfigError(f"{policy} was written by a different configuration than "
                              f"{run_dir}/config.toml")
        meta = {"update": raw["update"]}
        path = policy
    else:
        meta = read_checkpoint_meta(run_dir, cfg) if ckpt_meta is None else ckpt_meta
        path = ckpt
        try:
            raw = flax.serialization.msgpack_restore(ckpt.read_bytes())
        except Exception as e:
            raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    try:
        params, update = raw["params"], np.asarray(raw["update"])
        if cfg.agent != "ppo":
            params = _checked_offpolicy_params(params, cfg)
        else:
            _check_ppo_params(params, cfg)
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{path} is corrupt or does not match the run ({type(e).__name__}: {e})") from None
    if int(update.max()) != meta["update"]:
        raise ConfigError(f"{path} does not match checkpoint.json (update counter differs)")
    return jax.tree.map(np.asarray, params)


def _checked_offpolicy_params(params, cfg: RunConfig):
    """``params`` read from a file, in the structure and shapes of the run's off-policy agent
    (``ValueError`` otherwise)."""
    n, obs, act = len(cfg.seeds), cfg.env.observation_size, cfg.env.n_actuators
    template = jax.eval_shape(jax.vmap(lambda k: offpolicy.init_params(k, obs, act, cfg.offpolicy)),
                              jax.numpy.zeros((n, 2), jax.numpy.uint32))
    restored = flax.serialization.from_state_dict(template, params)
    for want, got in zip(jax.tree.leaves(template), jax.tree.leaves(restored)):
        if tuple(want.shape) != tuple(np.shape(got)):
            raise ValueError(f"a parameter has shape {np.shape(got)}, expected {want.shape}")
    return restored


def _check_ppo_params(params, cfg: RunConfig) -> None:
    """``ValueError`` unless ``params`` has the shapes of the run's PPO networks."""
    n, obs, act = len(cfg.seeds), cfg.env.observation_size, cfg.env.n_actuators
    sizes = (obs, *cfg.ppo.hidden_sizes)
    for net, out in (("actor", act), ("critic", 1)):
        layers = [params[net][f"Dense_{i}"] for i in range(len(sizes))]
        for i, layer in enumerate(layers):
            width = sizes[i + 1] if i + 1 < len(sizes) else out
            ok = (np.shape(layer["kernel"]) == (n, sizes[i], width)
                  and np.shape(layer["bias"]) == (n, width))
            if not ok:
                raise ValueError(f"{net} layer {i} shape")
    if np.shape(params["log_std"]) != (n, act):
        raise ValueError("log_std shape")


#: Metrics that are legitimately undefined for some configurations (no mode beyond tip/tilt);
#: written as an empty field rather than NaN.
OPTIONAL_COLUMNS = frozenset({"bench_clip_fraction_higher", "std_higher", "approx_kl_higher"})


class TrainingDiverged(ConfigError):
    """A metric became NaN or infinite: the run stops, keeping its last finite checkpoint."""


def metrics_rows(metrics: dict, seeds, update: int, wall_s: float,
                 columns: tuple = CSV_COLUMNS) -> list[dict]:
    """One ``metrics.csv`` row per seed; :class:`TrainingDiverged` on a non-finite metric."""
    rows = []
    for i, seed in enumerate(seeds):
        row = {"update": update, "seed": seed, "wall_s": f"{wall_s:.3f}"}
        for k in columns[3:]:
            if k != "wall_s":
                x = float(np.asarray(metrics[k])[i])
                if not np.isfinite(x):
                    if k in OPTIONAL_COLUMNS and np.isnan(x):
                        x = ""
                    else:
                        raise TrainingDiverged(
                            f"{k} of seed {seed} is {x} at update {update}: training diverged "
                            "(the last checkpoint before it is kept)")
                row[k] = x if x == "" else repr(x)
        row["timesteps"] = int(np.asarray(metrics["timesteps"])[i])
        rows.append(row)
    return rows


def read_metrics(run_dir: Path) -> list[dict]:
    """Rows of ``metrics.csv`` (a damaged, half-written last line is dropped)."""
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def whole(r):
        try:
            int(r["update"]), int(r["timesteps"]), float(r["wall_s"]), float(r["bench_strehl_mean"])
        except (TypeError, ValueError, KeyError):
            return False
        return None not in r and all(v is not None for v in r.values())

    return [r for r in rows if whole(r)]


class _Interrupted(Exception):
    pass


def prepare_run_dir(output: Path, cfg: RunConfig) -> None:
    """Create a new run directory, or refuse one that already holds a different run."""
    if output.exists() and not output.is_dir():
        raise ConfigError(f"output {output} is a file, not a directory")
    if output.exists() and any(output.iterdir()):
        existing = output / "config.toml"
        if not existing.is_file():
            raise ConfigError(f"output directory {output} is not empty and holds no wavefront-rl run")
        if existing.read_text() != cfg.to_toml():
            raise ConfigError(f"output directory {output} already holds a different run; "
                              "choose another --output or --resume it")
        raise ConfigError(f"output directory {output} already holds this run; use --resume {output}")
    try:
        output.mkdir(parents=True, exist_ok=True)
        (output / "config.toml").write_text(cfg.to_toml())
    except OSError as e:
        raise ConfigError(f"cannot write the run directory {output}: {e.strerror or e}") from None


class _TensorBoard:
    """One TensorBoard writer per seed under ``run_dir/tensorboard``."""

    def __init__(self, run_dir: Path, seeds, purge_step: int | None = None,
                 columns: tuple = CSV_COLUMNS):
        from tensorboardX import SummaryWriter

        self.SCALARS = tuple(c for c in columns if c not in ("update", "seed", "timesteps", "wall_s"))
        self.writers = [SummaryWriter(str(run_dir / "tensorboard" / f"seed_{s}"), purge_step=purge_step)
                        for s in seeds]

    def write(self, rows: list[dict]) -> None:
        for w, row in zip(self.writers, rows):
            for k in self.SCALARS:
                w.add_scalar(k, float(row[k]), int(row["timesteps"]))
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


#: A checkpoint is also written when this many seconds passed since the last one, so that a
#: SIGKILL loses at most about a minute of training whatever ``checkpoint_every`` is.
CHECKPOINT_SECONDS = 60.0


def train_run(cfg: RunConfig, run_dir: Path, resume: bool = False, checkpoint_every: int | None = None,
              progress: bool = True, max_updates: int | None = None,
              tensorboard: bool | None = None, stop_at_timesteps: int | None = None) -> dict:
    """Train (or resume) a run in ``run_dir``; returns the summary dictionary.

    ``checkpoint_every``: updates between checkpoints (default 25; on resume, the run's own
    value); a checkpoint is also written every :data:`CHECKPOINT_SECONDS`, at the end and on
    Ctrl-C / SIGTERM. ``max_updates`` stops after that many updates in this call,
    ``stop_at_timesteps`` once the run has done that many steps per seed (rounded up to whole
    updates); either way the run stays resumable and its learning-rate schedule is still that
    of ``total_timesteps``. ``tensorboard``: also write TensorBoard scalars (default: only if
    ``run_dir/tensorboard`` exists, i.e. when resuming a run that logged them). Resuming a
    directory that has a configuration but no checkpoint yet (killed before its first one)
    starts it from update 0.
    """
    return train_runs([(cfg, Path(run_dir))], resume, checkpoint_every, progress, max_updates,
                      tensorboard, stop_at_timesteps)[0]


def program_key(cfg: RunConfig) -> tuple:
    """Runs with equal keys can train side by side in one compiled program (:func:`train_runs`):
    they differ only in numbers the program traces (SNR, RMS, episode length, learning rate...)."""
    return (cfg.env.structure_key, cfg.agent, cfg.algo.structure_key)


def _concat_states(template, states: list):
    """The leaves of per-run states joined along the member axis, in ``template``'s structure."""
    leaves = [jax.tree.leaves(s) for s in states]
    joined = [np.concatenate([np.asarray(x) for x in xs]) for xs in zip(*leaves)]
    return jax.tree.unflatten(jax.tree.structure(template), [jax.numpy.asarray(x) for x in joined])


def train_runs(runs: list, resume: bool = False, checkpoint_every: int | None = None,
               progress: bool = True, max_updates: int | None = None,
               tensorboard: bool | None = None, stop_at_timesteps: int | None = None) -> list[dict]:
    """Train (or resume) several runs side by side in one compiled program.

    ``runs``: ``[(RunConfig, run_dir), ...]`` with equal :func:`program_key` (the same shapes
    and code; they may differ in the traced numbers and the seeds). Every run directory is
    exactly what :func:`train_run` of it alone writes (config, metrics, checkpoint of its own
    seeds, summary, curve), so each can later be resumed, evaluated or compared on its own; the
    numbers match a separate run to float rounding. Resumed runs must stand at the same update.
    The other arguments are :func:`train_run`'s; returns the summaries, in order.
    """
    runs = [(cfg, Path(d)) for cfg, d in runs]
    if not runs:
        raise ValueError("runs must name at least one run")
    keys = {program_key(cfg) for cfg, _ in runs}
    if len(keys) > 1:
        raise ConfigError("runs trained in one program must differ only in numeric parameters "
                          "(SNR, RMS, episode length, learning rate, ...)")
    if tensorboard is None:
        tensorboard = all((d / "tensorboard").is_dir() for _, d in runs)
    if tensorboard:
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            raise ConfigError("TensorBoard logging needs tensorboardX: "
                              "pip install 'wavefront-rl[tensorboard]'") from None
    cfg0 = runs[0][0]
    ppo_cfg, agent, columns = cfg0.algo, agent_module(cfg0), csv_columns(cfg0)
    seeds = [s for cfg, _ in runs for s in cfg.seeds]
    bounds = np.cumsum([0] + [len(cfg.seeds) for cfg, _ in runs])
    # built on the numbers' placeholders: the member's own numbers are traced in
    evaluate = benchmark_evaluator(policy_function(cfg0), cfg0.env.canonical())
    fresh = agent.init(seeds, [cfg.env for cfg, _ in runs for _ in cfg.seeds],
                       [cfg.algo for cfg, _ in runs for _ in cfg.seeds], evaluate=evaluate)
    has_ckpt = [(d / "checkpoint.msgpack").is_file() or (d / "checkpoint.json").is_file()
                for _, d in runs]
    if resume and any(has_ckpt):
        if not all(has_ckpt):
            raise ConfigError("runs resumed together must all have a checkpoint")
        metas = [read_checkpoint_meta(d, cfg) for cfg, d in runs]
        if len({m["update"] for m in metas}) > 1:
            raise ConfigError("runs resumed together must stand at the same update; got "
                              + ", ".join(f"{d}: {m['update']}" for (_, d), m in zip(runs, metas)))
        if checkpoint_every is None:
            checkpoint_every = metas[0].get("checkpoint_every")
        state = _concat_states(fresh, [load_checkpoint(d, cfg) for cfg, d in runs])
        done = int(np.asarray(state.update).max())
        rows_of = [[r for r in read_metrics(d) if int(r["update"]) <= done] for _, d in runs]
        wall0 = max((float(rows[-1]["wall_s"]) for rows in rows_of if rows), default=0.0)
    else:
        if resume:
            print(", ".join(str(d) for _, d in runs) + " has no checkpoint yet: starting from update 0",
                  file=sys.stderr)
        state, done, rows_of, wall0 = fresh, 0, [[] for _ in runs], 0.0
    checkpoint_every = 25 if checkpoint_every is None else checkpoint_every
    if not (isinstance(checkpoint_every, int) and checkpoint_every >= 1):
        raise ConfigError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
    for (_, d), rows in zip(runs, rows_of):
        try:
            with open(d / "metrics.csv", "w", newline="") as f:
                writer = csv.DictWriter(f, columns)
                writer.writeheader()
                writer.writerows(rows)
        except OSError as e:
            raise ConfigError(f"cannot write {d / 'metrics.csv'}: {e.strerror or e}") from None
    total = ppo_cfg.num_updates
    for cfg, d in runs:
        print(f"{d}: {cfg.agent.upper()}, {len(cfg.seeds)} seed(s), DM action scale {cfg.env.resolved_action_scale_nm:.4g} nm "
              f"per unit, Strehl {cfg.env.strehl_definition}, from update {done} of {total}", file=sys.stderr)
    if len(runs) > 1:
        print(f"{len(runs)} runs ({len(seeds)} members) in one program; traced numbers that differ: "
              f"{', '.join(state.swept) or 'none (seeds only)'}", file=sys.stderr)
    bar = None
    t_start = time.perf_counter()
    last = {"state": state, "update": done, "saved_at": time.perf_counter()}

    stop = {"signal": None}

    def on_signal(signum, frame):
        # Only note the request: an exception raised from a signal handler lands wherever the
        # main thread happens to be, and one that lands in a finaliser (``__del__``, a weakref
        # callback) is printed and dropped, so that the training would go on. ``on_update``
        # ends the loop after the update in hand; a second signal stops at once.
        if stop["signal"] is not None:
            raise _Interrupted()
        stop["signal"] = signum
        print(f"{signal.Signals(signum).name}: stopping after the current update (again to stop "
              "now)", file=sys.stderr, flush=True)

    def run_slice(state, i):
        return jax.tree.map(lambda x: x[bounds[i]:bounds[i + 1]], state)

    def save_all(state):
        for i, (cfg, d) in enumerate(runs):
            save_checkpoint(d, run_slice(state, i), cfg, checkpoint_every)

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGTERM, on_signal)
    if handlers[signal.SIGINT] is signal.default_int_handler:  # not if the parent ignores it
        signal.signal(signal.SIGINT, on_signal)
    csv_files = [open(d / "metrics.csv", "a", newline="") for _, d in runs]
    writers = [csv.DictWriter(f, columns) for f in csv_files]
    interrupted = False
    tbs = []
    if progress:
        # the first update includes XLA's compilation: say so, and start the bar (and its rate
        # estimate) only when it has arrived
        print("compiling the training program (first update)...", file=sys.stderr, flush=True)

    def on_update(state, metrics):
        nonlocal bar
        u = int(np.asarray(state.update).max())
        wall = wall0 + time.perf_counter() - t_start
        for i, (cfg, _) in enumerate(runs):
            part = {k: np.asarray(v)[bounds[i]:bounds[i + 1]] for k, v in metrics.items()}
            rows = metrics_rows(part, cfg.seeds, u, wall, columns)
            writers[i].writerows(rows)
            csv_files[i].flush()
            if tbs:
                tbs[i].write(rows)
        last.update(state=state, update=u)
        if (u % checkpoint_every == 0 or u == total
                or time.perf_counter() - last["saved_at"] >= CHECKPOINT_SECONDS):
            save_all(state)
            last["saved_at"] = time.perf_counter()
        if progress:
            if bar is None:
                from tqdm import tqdm

                bar = tqdm(total=ppo_cfg.total_timesteps,
                           initial=min((u - 1) * ppo_cfg.batch_size, ppo_cfg.total_timesteps),
                           unit="step", unit_scale=True, dynamic_ncols=True, desc="train")
            bar.update(min(ppo_cfg.batch_size, ppo_cfg.total_timesteps - bar.n))
            bar.set_postfix(SR=f"{np.mean(metrics['bench_strehl_mean']):.4f}")
        if stop["signal"] is not None:
            return False  # Ctrl-C or SIGTERM: stop here (the update dispatched ahead is dropped)

    failure = None
    try:
        if tensorboard:  # events after the checkpoint are purged, like the CSV rows
            purge = done * ppo_cfg.batch_size + 1 if done else None
            tbs = [_TensorBoard(d, cfg.seeds, purge_step=purge, columns=columns) for cfg, d in runs]
        todo = total - done if max_updates is None else min(total - done, max_updates)
        if stop_at_timesteps is not None:
            todo = min(todo, max(-(-stop_at_timesteps // ppo_cfg.batch_size) - done, 0))
        # train keeps the next update in flight while this host-side callback runs
        agent.train(state, num_updates=todo, callback=on_update)
        interrupted = stop["signal"] is not None
    except (KeyboardInterrupt, _Interrupted):
        interrupted = True
    except TrainingDiverged as e:
        failure = e
    finally:
        # a second Ctrl-C (or SIGTERM) while the results are being saved must not leave them
        # half-written: ignore both until the checkpoint and the summary are on disk
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            for f in csv_files:
                f.close()
            for tb in tbs:
                tb.close()
            if bar is not None:
                bar.close()
            # the last completed update is a consistent state: keep it
            save_all(last["state"])
            for i, (cfg, d) in enumerate(runs):
                save_policy(d, run_slice(last["state"], i), cfg)
            summaries = []
            for cfg, d in runs:
                others = [o.name for _, o in runs if o != d]
                summaries.append(write_summary(d, cfg, wall0 + time.perf_counter() - t_start,
                                               interrupted, others))
                if read_metrics(d):
                    plot_learning_curve(d)
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
    if failure is not None:
        raise failure
    if interrupted:
        print(f"interrupted after update {last['update']}; resume with: wavefront-rl train --resume "
              + " / ".join(str(d) for _, d in runs))
    return summaries


def _stats(x) -> dict:
    return {k: float(v) for k, v in summary_stats(np.asarray(x, np.float64)).items()}


def code_version() -> str:
    """The package version and, when it runs from a git checkout, the commit (``+dirty`` if the
    tree has changes): what a result records of the code that made it."""
    import subprocess

    src = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(src), "describe", "--always", "--dirty", "--abbrev=12"],
                             capture_output=True, text=True, timeout=5)
        commit = out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{__version__}+{commit}" if commit else __version__


def write_summary(run_dir: Path, cfg: RunConfig, wall_s: float, interrupted: bool = False,
                  trained_with: list[str] | None = None) -> dict:
    rows = read_metrics(run_dir)
    last_update = max((int(r["update"]) for r in rows), default=0)
    final = [r for r in rows if int(r["update"]) == last_update]
    per_seed = {r["seed"]: {k: float(r[k]) for k in ("bench_strehl_mean", "bench_strehl_median",
                                                      "bench_strehl_p25", "bench_strehl_p75")}
                for r in final}
    means = [v["bench_strehl_mean"] for v in per_seed.values()]
    summary = {
        "updates": last_update,
        "timesteps": int(final[0]["timesteps"]) if final else 0,
        "total_timesteps": cfg.algo.total_timesteps,
        "complete": last_update >= cfg.algo.num_updates,
        "agent": cfg.agent,
        "interrupted": interrupted,
        "wall_s": wall_s,
        "action_scale_nm": cfg.env.resolved_action_scale_nm,
        "strehl_definition": cfg.env.strehl_definition,
        "final_benchmark_strehl_per_seed": per_seed,
        "final_benchmark_strehl_across_seeds": _stats(means) if means else None,
        "seeds": list(cfg.seeds),
        "wavefront_rl_version": __version__,
        "code_version": code_version(),
        # other runs trained in the same compiled program (wall_s is the program's)
        "trained_with": trained_with or [],
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
        "platform": platform.platform(),
    }
    # allow_nan=False: a non-finite number would make the file invalid JSON
    _atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2, allow_nan=False).encode())
    return summary


def plot_learning_curve(run_dir: Path, path: Path | None = None) -> Path:
    """Mean benchmark SR across seeds against steps, 25-75 % band across seeds (paper style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_step: dict[int, list[float]] = {}  # one pass: a 10 M-step run has 1250 updates x seeds rows
    for r in read_metrics(run_dir):
        by_step.setdefault(int(r["timesteps"]), []).append(float(r["bench_strehl_mean"]))
    steps = sorted(by_step)
    x = np.array(steps)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    p25 = np.array([np.percentile(by_step[s], 25) for s in steps])
    p75 = np.array([np.percentile(by_step[s], 75) for s in steps])
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.fill_between(x, p25, p75, alpha=0.3, label="25-75 % across seeds")
    ax.plot(x, mean, lw=1.5, label=f"mean over {len(by_step[steps[0]])} seed(s)")
    ax.axhline(1.0, color="red", ls="--", lw=1, label="optimal")
    ax.set_xlabel("training time steps")
    ax.set_ylabel("mean end-of-episode Strehl ratio (benchmark)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = Path(path or Path(run_dir) / "learning_curve.png")
    fig.savefig(path)
    plt.close(fig)
    return path
