"""A run directory: its layout, and the files in it a person reads.

A run directory holds

* ``config.toml``: the fully resolved configuration (seeds, ``agent``, ``[env]``, the agent's
  hyperparameter section), written when the run starts (:func:`prepare_run_dir`);
* ``metrics.csv``: one row per update and seed (:func:`csv_columns`: the run's columns, the
  benchmark's, then the agent's own), appended as the run trains;
* ``summary.json``: final benchmark Strehl statistics per seed and across seeds, steps, wall
  time, package / JAX versions and device (:func:`write_summary`);
* ``policy.msgpack``, ``checkpoint.msgpack`` and ``checkpoint.json``: see
  :mod:`wavefront_rl.runs.checkpoint`;
* ``learning_curve.png`` (:func:`wavefront_rl.runs.plots.plot_learning_curve`);
* ``tensorboard/seed_<s>/`` with ``tensorboard=True`` (:mod:`wavefront_rl.runs.trainer`).

Every file is written atomically (:func:`atomic_write`: a temporary file, then a rename), so an
interrupted run never leaves a half-written one, except ``metrics.csv`` whose last line
:func:`read_metrics` drops when it is damaged.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import json
import os
import platform
import shutil
import sys
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from .._version import __version__
from ..env.benchmark import LIMIT_COLUMNS, summary_stats
from .config import ConfigError, RunConfig, read_config_file, resolve

#: The run's own columns of ``metrics.csv``, first in every run.
RUN_COLUMNS = ("update", "seed", "timesteps", "wall_s")
#: Columns of the benchmark, after the run's: the deterministic policy on the 100 benchmark
#: screens (:func:`wavefront_rl.env.benchmark.benchmark_metrics`), the Strehl under the run's
#: ``strehl_definition`` and, as ``bench_strehl_on_axis_mean`` / ``bench_strehl_peak_mean``,
#: under both; ``*_tiptilt`` / ``*_higher``: Noll 2-3 and the other modes apart.
BENCH_COLUMNS = (
    "bench_strehl_mean", "bench_strehl_median", "bench_strehl_p25", "bench_strehl_p75",
    "bench_strehl_measured_mean", "bench_strehl_on_axis_mean", "bench_strehl_peak_mean",
    "bench_residual_rms_nm", "bench_residual_rms_nm_no_tiptilt", "bench_image_offset_px",
    "bench_clip_fraction_tiptilt", "bench_clip_fraction_higher",
)
#: Metrics that are legitimately undefined for some configurations (no mode beyond tip/tilt);
#: written as an empty field rather than NaN.
#: (``bench_clip_fraction_tiptilt``: an actuator mirror commanded on actuators has no tip/tilt
#: command.)
OPTIONAL_COLUMNS = frozenset({"bench_clip_fraction_higher", "bench_clip_fraction_tiptilt",
                              "std_higher", "approx_kl_higher"})


def csv_columns(cfg: RunConfig) -> tuple:
    """The ``metrics.csv`` columns of a run: the run's, the benchmark's (on a mirror with a
    fitting limit, ``dm="gaussian"``, also :data:`~wavefront_rl.env.benchmark.LIMIT_COLUMNS`),
    then its agent's."""
    limit = LIMIT_COLUMNS if cfg.env.mirror.has_fitting_limit else ()
    return RUN_COLUMNS + BENCH_COLUMNS + limit + cfg.agent.metrics_columns


def fingerprint(cfg: RunConfig) -> str:
    """Short hash of the resolved configuration (ties a checkpoint to its run)."""
    return hashlib.sha256(cfg.to_toml().encode()).hexdigest()[:16]


def file_fingerprint(run_dir: Path) -> str | None:
    """Fingerprint of the ``config.toml`` text on disk (what the run wrote when it started)."""
    path = run_dir / "config.toml"
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else None


#: The lock file of a run directory while a process trains in it (:func:`training_lock`).
LOCK_FILE = "train.lock"


@contextlib.contextmanager
def training_lock(run_dirs):
    """Hold an exclusive lock (``fcntl.flock`` of :data:`LOCK_FILE`) on each run directory
    while the block runs, so that two processes never train in one folder (their rows would
    interleave in metrics.csv); :class:`ConfigError` naming the other process if one does.
    The system releases the lock when the process ends, however it ends."""
    held = []
    try:
        for d in run_dirs:
            path = Path(d) / LOCK_FILE
            while True:
                try:
                    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
                except OSError as e:
                    raise ConfigError(f"cannot write {path}: {e.strerror or e}") from None
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    other = os.read(fd, 32).decode(errors="replace").strip() or "?"
                    os.close(fd)
                    raise ConfigError(f"{d} is being trained by another process (pid {other}, "
                                      f"{LOCK_FILE}): wait for it to end or stop it") from None
                try:  # the holder before may have removed the file as we opened it: again
                    same = os.fstat(fd).st_ino == os.stat(path).st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    break
                os.close(fd)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            held.append((fd, path))
        yield
    finally:
        for fd, path in held:
            path.unlink(missing_ok=True)
            os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (never half-written).
    :class:`ConfigError` (one line: the path, the reason, the free space) if it cannot be
    written, a full disk say; the temporary file is then removed and ``path`` left as it was."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        try:
            free = f"; {shutil.disk_usage(path.parent).free / 1e6:.1f} MB free there"
        except OSError:
            free = ""
        raise ConfigError(f"cannot write {path} ({len(data) / 1e6:.1f} MB): "
                          f"{e.strerror or e}{free}") from None


def load_json(path) -> Optional[dict]:
    """A JSON object from ``path``, or ``None`` if it is missing, corrupt or not an object."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) else None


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


#: What a run writes into its directory (the files a fresh start may replace).
RUN_FILES = ("config.toml", "metrics.csv", "summary.json", "checkpoint.msgpack", "checkpoint.json",
             "policy.msgpack", "policy.sha256", "learning_curve.png")


def never_trained(run_dir: Path) -> bool:
    """Whether a run directory holds a run that never completed an update (killed, out of
    memory or stopped during its first update): nothing in it is worth keeping."""
    if read_metrics(run_dir):
        return False
    meta = load_json(run_dir / "checkpoint.json")
    return meta is None or meta.get("update") == 0


def prepare_run_dir(output: Path, cfg: RunConfig) -> None:
    """Create a new run directory, or refuse one that already holds a different run.

    A directory whose run never completed an update is taken over (its files replaced), so
    that a corrected retry of a run that failed at once is not refused."""
    if output.exists() and not output.is_dir():
        raise ConfigError(f"output {output} is a file, not a directory")
    if output.exists() and any(output.iterdir()):
        existing = output / "config.toml"
        if not existing.is_file():
            raise ConfigError(f"output directory {output} is not empty and holds no wavefront-rl run")
        if never_trained(output):
            print(f"{output} holds a run that never completed an update: starting it afresh",
                  file=sys.stderr)
            for name in RUN_FILES:
                (output / name).unlink(missing_ok=True)
        elif existing.read_text() != cfg.to_toml():
            raise ConfigError(f"output directory {output} already holds a different run; "
                              "choose another --output or --resume it")
        else:
            raise ConfigError(f"output directory {output} already holds this run; use --resume {output}")
    try:
        output.mkdir(parents=True, exist_ok=True)
        (output / "config.toml").write_text(cfg.to_toml())
    except OSError as e:
        raise ConfigError(f"cannot write the run directory {output}: {e.strerror or e}") from None


class TrainingDiverged(RuntimeError):
    """A metric became NaN or infinite: the run stops, keeping its last finite checkpoint."""


def metrics_rows(metrics: dict, seeds, update: int, wall_s: float,
                 columns: tuple) -> list[dict]:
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


def float_stats(x) -> dict:
    """:func:`~wavefront_rl.env.benchmark.summary_stats` of all of ``x`` as Python floats."""
    return {k: float(v) for k, v in summary_stats(np.asarray(x, np.float64).ravel()).items()}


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
    keys = ("bench_strehl_mean", "bench_strehl_median", "bench_strehl_p25", "bench_strehl_p75")
    if cfg.env.mirror.has_fitting_limit:
        keys += LIMIT_COLUMNS
    per_seed = {r["seed"]: {k: float(r[k]) for k in keys} for r in final}
    means = [v["bench_strehl_mean"] for v in per_seed.values()]
    summary = {
        "updates": last_update,
        "timesteps": int(final[0]["timesteps"]) if final else 0,
        "total_timesteps": cfg.algo.total_timesteps,
        "complete": last_update >= cfg.algo.num_updates,
        "agent": cfg.agent.name,
        "interrupted": interrupted,
        "wall_s": wall_s,
        "action_scale_nm": cfg.env.resolved_action_scale_nm,
        "strehl_definition": cfg.env.strehl_definition,
        "final_benchmark_strehl_per_seed": per_seed,
        "final_benchmark_strehl_across_seeds": float_stats(means) if means else None,
        **(_limit_summary(per_seed) if cfg.env.mirror.has_fitting_limit else {}),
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
    atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2, allow_nan=False).encode())
    return summary


def _limit_summary(per_seed: dict) -> dict:
    """The summary's entries of an actuator-mirror run: across seeds, the final benchmark SR as
    a fraction of the fitting limit's (each screen's SR over its limit's, averaged), and the
    limit's mean SR (the same for every seed: the benchmark's screens)."""
    fractions = [v["bench_strehl_fraction_of_limit_mean"] for v in per_seed.values()]
    limits = [v["bench_fitting_limit_strehl_mean"] for v in per_seed.values()]
    return {"final_benchmark_fraction_of_limit_across_seeds":
            float_stats(fractions) if fractions else None,
            "benchmark_fitting_limit_strehl_mean": float(np.mean(limits)) if limits else None}


def read_summary(run_dir) -> Optional[dict]:
    """``summary.json`` of a run directory, or ``None`` when it is missing or unreadable."""
    return load_json(Path(run_dir) / "summary.json")


def is_complete(run_dir) -> bool:
    """Whether a run directory's summary says it trained to its end."""
    return (read_summary(run_dir) or {}).get("complete") is True


def check_output_dir(path) -> None:
    """:class:`ConfigError` unless ``path`` can be made a writable folder: it is a folder, or
    does not exist yet under a folder, and a file can be written there. Nothing is created."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"output {path} is a file, not a folder")
    probe_dir = path
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise ConfigError(f"cannot create the output folder {path}: {probe_dir} is a file")
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=probe_dir):
            pass
    except OSError as e:
        raise ConfigError(f"cannot write the output folder {path}: {e.strerror or e}") from None


def make_output_dir(path) -> Path:
    """Create the output folder ``path`` (checked by :func:`check_output_dir`)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create the output folder {path}: {e.strerror or e}") from None
    return path


def _update_order_damage(rows: list[dict]) -> Optional[str]:
    """Rows out of order, repeated or missing, seed by seed, or ``None``. The trainer writes
    every update: a file whose updates mostly follow one another must have none missing; a
    thinned file (a test fixture keeps a few updates) is only checked for order."""
    by_seed: dict[int, list[int]] = {}
    for r in rows:
        by_seed.setdefault(int(r["seed"]), []).append(int(r["update"]))
    for seed, updates in sorted(by_seed.items()):
        steps = np.diff(updates)
        bad = np.flatnonzero(steps <= 0)
        if bad.size:
            i = int(bad[0])
            return (f"metrics.csv has update {updates[i + 1]} of seed {seed} after update "
                    f"{updates[i]} (rows repeated or out of order)")
        if steps.size and np.median(steps) == 1:
            gaps = np.flatnonzero(steps > 1)
            if updates[0] != 1 or gaps.size:
                a, b = (0, updates[0]) if updates[0] != 1 else (updates[gaps[0]], updates[gaps[0] + 1])
                return f"metrics.csv lacks updates {a + 1}-{b - 1} of seed {seed}"
    return None


def run_damage(run_dir) -> Optional[str]:
    """What is wrong with a finished run's files, or ``None``: ``metrics.csv`` cross-checked
    against ``summary.json`` (its last update is the summary's, with a row of every seed there
    holding the final values the summary records) and the seeds of ``config.toml``. (A run's
    rows may be thinned, as in a test fixture; a file cut short is not.) A run without a summary (still
    training) is not judged."""
    run_dir = Path(run_dir)
    summary = read_summary(run_dir)
    updates = (summary or {}).get("updates")
    if not isinstance(updates, int) or updates <= 0:
        return None
    try:
        config_seeds = read_config_file(str(run_dir / "config.toml")).get("seeds") or [0]
    except ConfigError as e:
        return str(e)
    seeds = summary.get("seeds") or config_seeds  # older summaries do not list their seeds
    if sorted(seeds) != sorted(config_seeds):
        return f"summary.json lists seeds {sorted(seeds)}, config.toml {sorted(config_seeds)}"
    rows = read_metrics(run_dir)
    if not rows:
        return f"metrics.csv has no rows, but summary.json records {updates} updates"
    last = max(int(r["update"]) for r in rows)
    at_last = {int(r["seed"]) for r in rows if int(r["update"]) == last}
    if last != updates or at_last != set(seeds):
        return (f"metrics.csv has {len(rows)} rows up to update {last} (seeds {sorted(at_last)} "
                f"there); summary.json records {updates} updates of seeds {sorted(seeds)}")
    row_seeds = sorted({int(r["seed"]) for r in rows})
    if row_seeds != sorted(seeds):
        return f"metrics.csv holds seeds {row_seeds}, config.toml {sorted(config_seeds)}"
    order = _update_order_damage(rows)
    if order is not None:
        return order
    final = {str(r["seed"]): float(r["bench_strehl_mean"]) for r in rows if int(r["update"]) == last}
    for seed, values in (summary.get("final_benchmark_strehl_per_seed") or {}).items():
        want = values.get("bench_strehl_mean") if isinstance(values, dict) else None
        if want is not None and (seed not in final or abs(final[seed] - want) > 1e-9):
            return (f"the final benchmark SR of seed {seed} in metrics.csv "
                    f"({final.get(seed)}) differs from summary.json ({want})")
    return None
