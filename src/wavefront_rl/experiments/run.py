"""Training runs on disk: a directory a person can read, resume and compare.

A run directory holds

* ``config.toml``: the fully resolved configuration (seeds, ``[env]``, ``[ppo]``);
* ``metrics.csv``: one row per update and seed (columns in :data:`CSV_COLUMNS`);
* ``summary.json``: final benchmark Strehl statistics per seed and across seeds, steps, wall
  time, package / JAX versions and device;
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
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from .. import __version__
from ..agents import ppo
from .config import ConfigError, RunConfig, read_config_file, resolve

CHECKPOINT_FORMAT = "wavefront-rl/ppo-checkpoint/1"
#: Columns of ``metrics.csv``. ``bench_*``: the deterministic policy on the 100 benchmark
#: screens (:func:`wavefront_rl.agents.ppo.benchmark_metrics`), the Strehl under the run's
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


def save_checkpoint(run_dir: Path, state: ppo.TrainState, cfg: RunConfig) -> None:
    """Write the train state atomically, then its description."""
    _atomic_write(run_dir / "checkpoint.msgpack", flax.serialization.to_bytes(state))
    meta = {"format": CHECKPOINT_FORMAT, "update": int(np.asarray(state.update).max()),
            "fingerprint": fingerprint(cfg), "version": __version__}
    _atomic_write(run_dir / "checkpoint.json", json.dumps(meta, indent=1).encode())


#: Environment fields added after runs were first written, with the value those runs used.
#: A ``config.toml`` without one of them is read with that value (so an old run keeps its own
#: definitions), and its checkpoint fingerprint is checked without it.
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


def _legacy_fingerprints(cfg: RunConfig) -> set[str]:
    """Fingerprints the same run had when written before the fields of LEGACY_ENV_DEFAULTS."""
    text = cfg.to_toml()
    legacy = "".join(line for line in text.splitlines(keepends=True)
                     if not any(line == f'{k} = "{v}"\n' for k, v in LEGACY_ENV_DEFAULTS.items()))
    return {hashlib.sha256(legacy.encode()).hexdigest()[:16]} if legacy != text else set()


def load_checkpoint(run_dir: Path, cfg: RunConfig) -> ppo.TrainState:
    """Restore a checkpoint, checking that it belongs to this run; :class:`ConfigError` if not."""
    meta_path, ckpt = run_dir / "checkpoint.json", run_dir / "checkpoint.msgpack"
    if not ckpt.is_file() or not meta_path.is_file():
        raise ConfigError(f"{run_dir} has no checkpoint to resume from")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ConfigError(f"{meta_path} is corrupt") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{ckpt} is not a wavefront-rl PPO checkpoint (format {meta.get('format')!r})")
    if meta.get("fingerprint") not in {fingerprint(cfg)} | _legacy_fingerprints(cfg):
        raise ConfigError(f"{ckpt} was written by a different configuration than {run_dir}/config.toml")
    template = ppo.init(list(cfg.seeds), cfg.env, cfg.ppo)
    try:
        state = flax.serialization.from_bytes(template, ckpt.read_bytes())
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    if int(np.asarray(state.update).max()) != meta["update"]:
        raise ConfigError(f"{ckpt} does not match {meta_path} (update counter differs)")
    return state


def metrics_rows(metrics: dict, seeds, update: int, wall_s: float) -> list[dict]:
    rows = []
    for i, seed in enumerate(seeds):
        row = {"update": update, "seed": seed, "wall_s": f"{wall_s:.3f}"}
        for k in CSV_COLUMNS[3:]:
            if k != "wall_s":
                row[k] = repr(float(np.asarray(metrics[k])[i]))
        row["timesteps"] = int(np.asarray(metrics["timesteps"])[i])
        rows.append(row)
    return rows


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class _Interrupted(Exception):
    pass


def prepare_run_dir(output: Path, cfg: RunConfig) -> None:
    """Create a new run directory, or refuse one that already holds a different run."""
    if output.exists() and any(output.iterdir()):
        existing = output / "config.toml"
        if not existing.is_file():
            raise ConfigError(f"output directory {output} is not empty and holds no wavefront-rl run")
        if existing.read_text() != cfg.to_toml():
            raise ConfigError(f"output directory {output} already holds a different run; "
                              "choose another --output or --resume it")
        raise ConfigError(f"output directory {output} already holds this run; use --resume {output}")
    output.mkdir(parents=True, exist_ok=True)
    (output / "config.toml").write_text(cfg.to_toml())


class _TensorBoard:
    """One TensorBoard writer per seed under ``run_dir/tensorboard``."""

    SCALARS = tuple(c for c in CSV_COLUMNS if c not in ("update", "seed", "timesteps", "wall_s"))

    def __init__(self, run_dir: Path, seeds, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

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


def train_run(cfg: RunConfig, run_dir: Path, resume: bool = False, checkpoint_every: int = 25,
              progress: bool = True, max_updates: int | None = None,
              tensorboard: bool | None = None, stop_at_timesteps: int | None = None) -> dict:
    """Train (or resume) a run in ``run_dir``; returns the summary dictionary.

    ``max_updates`` stops after that many updates in this call, ``stop_at_timesteps`` once the
    run has done that many steps per seed (rounded up to whole updates); either way the run
    stays resumable and its learning-rate schedule is still that of ``total_timesteps``.
    ``tensorboard``: also write TensorBoard scalars (default: only if ``run_dir/tensorboard``
    exists, i.e. when resuming a run that logged them).
    """
    run_dir = Path(run_dir)
    if tensorboard is None:
        tensorboard = (run_dir / "tensorboard").is_dir()
    if tensorboard:
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            raise ConfigError("TensorBoard logging needs tensorboardX: "
                              "pip install 'wavefront-rl[tensorboard]'") from None
    if resume:
        state = load_checkpoint(run_dir, cfg)
        done = int(np.asarray(state.update).max())
        rows = [r for r in read_metrics(run_dir) if int(r["update"]) <= done]
        wall0 = float(rows[-1]["wall_s"]) if rows else 0.0
    else:
        state = ppo.init(list(cfg.seeds), cfg.env, cfg.ppo)
        done, rows, wall0 = 0, [], 0.0
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    total = cfg.ppo.num_updates
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.ppo.total_timesteps, initial=min(done * cfg.ppo.batch_size, cfg.ppo.total_timesteps),
                   unit="step", unit_scale=True, dynamic_ncols=True, desc="train")
    t_start = time.perf_counter()
    last = {"state": state, "update": done}

    def on_signal(signum, frame):
        raise _Interrupted()

    old = signal.signal(signal.SIGTERM, on_signal)
    csv_file = open(run_dir / "metrics.csv", "a", newline="")
    writer = csv.DictWriter(csv_file, CSV_COLUMNS)
    interrupted = False
    tb = None

    def on_update(state, metrics):
        u = int(np.asarray(state.update).max())
        wall = wall0 + time.perf_counter() - t_start
        rows = metrics_rows(metrics, cfg.seeds, u, wall)
        writer.writerows(rows)
        csv_file.flush()
        if tb is not None:
            tb.write(rows)
        last.update(state=state, update=u)
        if u % checkpoint_every == 0 or u == total:
            save_checkpoint(run_dir, state, cfg)
        if bar is not None:
            bar.update(min(cfg.ppo.batch_size, cfg.ppo.total_timesteps - bar.n))
            bar.set_postfix(SR=f"{np.mean(metrics['bench_strehl_mean']):.4f}")

    try:
        if tensorboard:  # events after the checkpoint are purged, like the CSV rows
            tb = _TensorBoard(run_dir, cfg.seeds, purge_step=done * cfg.ppo.batch_size + 1 if done else None)
        todo = total - done if max_updates is None else min(total - done, max_updates)
        if stop_at_timesteps is not None:
            todo = min(todo, max(-(-stop_at_timesteps // cfg.ppo.batch_size) - done, 0))
        # ppo.train keeps the next update in flight while this host-side callback runs
        ppo.train(state, num_updates=todo, callback=on_update)
    except (KeyboardInterrupt, _Interrupted):
        interrupted = True
    finally:
        csv_file.close()
        if tb is not None:
            tb.close()
        signal.signal(signal.SIGTERM, old)
        if bar is not None:
            bar.close()
        # the last completed update is a consistent state: keep it
        save_checkpoint(run_dir, last["state"], cfg)
    summary = write_summary(run_dir, cfg, wall0 + time.perf_counter() - t_start, interrupted)
    if read_metrics(run_dir):
        plot_learning_curve(run_dir)
    if interrupted:
        print(f"interrupted after update {last['update']}; resume with: wavefront-rl train --resume {run_dir}")
    return summary


def _stats(x) -> dict:
    x = np.asarray(x, float)
    return {"mean": float(x.mean()), "median": float(np.median(x)),
            "p25": float(np.percentile(x, 25)), "p75": float(np.percentile(x, 75))}


def write_summary(run_dir: Path, cfg: RunConfig, wall_s: float, interrupted: bool = False) -> dict:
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
        "total_timesteps": cfg.ppo.total_timesteps,
        "complete": last_update >= cfg.ppo.num_updates,
        "interrupted": interrupted,
        "wall_s": wall_s,
        "final_benchmark_strehl_per_seed": per_seed,
        "final_benchmark_strehl_across_seeds": _stats(means) if means else None,
        "wavefront_rl_version": __version__,
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
        "platform": platform.platform(),
    }
    _atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2).encode())
    return summary


def plot_learning_curve(run_dir: Path, path: Path | None = None) -> Path:
    """Mean benchmark SR across seeds against steps, 25-75 % band across seeds (paper style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    steps = sorted({int(r["timesteps"]) for r in rows})
    by_step = {s: [float(r["bench_strehl_mean"]) for r in rows if int(r["timesteps"]) == s] for s in steps}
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
