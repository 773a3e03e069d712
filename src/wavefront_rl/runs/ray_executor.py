"""Run a sweep's programs as Ray tasks: on a cluster, or on a GPU machine.

Each program (a list of ``(RunConfig, run_dir)`` trained side by side in one compiled JAX
program, :func:`wavefront_rl.runs.programs.train_program`) becomes one Ray task. A user
with a Ray cluster, or with one machine and a GPU, trains the full suite with::

    pip install 'wavefront-rl[ray]'
    ray start --head                          # on the head node; `ray start --address=...` on the others
    wavefront-rl sweep NAME --executor ray --address ray://host:10001

(without ``--address``, a local Ray is started on this machine and stopped at the end). Each
task's JAX uses the GPU of its node when there is one: when the cluster reports GPUs, every task
asks Ray for one GPU, and Ray sets ``CUDA_VISIBLE_DEVICES`` so that the task sees only its own;
otherwise JAX runs on the node's CPUs. To keep a GPU node on its CPU, set ``JAX_PLATFORMS=cpu``
on that node (the workers of a cluster do not inherit the environment of the process that runs
``wavefront-rl sweep``; those of a local Ray do).

Assumptions:

* ``wavefront_rl`` (the same version) is installed on every node.
* The run directories are paths on a filesystem that every node shares, under the same path
  (an NFS mount, for example): a task writes its runs into the same layout as the local executor
  (``config.toml``, ``metrics.csv``, checkpoint, ``summary.json``, curve, one folder per run), and
  the sweep's analyses, which run here afterwards, read them from there.
* A program is trained with ``resume=True``: a task that Ray retries (after an exception or a
  lost worker) continues from the checkpoints its previous attempt left.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from .config import ConfigError, RunConfig
from .programs import ProgramsFailed, per_program_stops, train_program

#: The error when the ``ray`` extra is not installed.
RAY_MISSING = "the ray executor needs Ray: pip install 'wavefront-rl[ray]'"
#: The default CPU request of a task is the node's CPU count, capped at this: a JAX program
#: spreads over every core of its process anyway, and two CPUs keep a busy node from running
#: more programs than it has cores to compile them with.
DEFAULT_MAX_CPUS_PER_TASK = 2


def _import_ray():
    """Import and return :mod:`ray`; :class:`ConfigError` when it is not installed."""
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_MISSING) from None
    return ray


def _train_program_task(program: list, stop_at_steps: int | None = None) -> list[dict]:
    """The body of one Ray task: train one program (no progress bar) and return its summaries."""
    return train_program(program, progress=False, stop_at_steps=stop_at_steps)


def _largest_node_cpus(ray) -> float:
    """The CPU count of the cluster's largest live node (0 when none reports CPUs)."""
    cpus = [float(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
    return max(cpus, default=0.0)


def default_resources(ray, num_cpus_per_task: float | None = None,
                      num_gpus_per_task: float | None = None) -> tuple[float, float]:
    """The ``(num_cpus, num_gpus)`` request of each task on the connected cluster.

    Parameters
    ----------
    ray : module
        The :mod:`ray` module, already connected (``ray.init``).
    num_cpus_per_task, num_gpus_per_task : float, optional
        Explicit requests, returned as given. ``None`` picks the defaults: CPUs, the CPU count
        of the largest live node capped at :data:`DEFAULT_MAX_CPUS_PER_TASK` (at least 1, so
        that every task fits on some node); GPUs, 1 when the cluster reports any GPU, else 0.

    Returns
    -------
    tuple of float
        ``(num_cpus, num_gpus)``.
    """
    if num_cpus_per_task is None:
        num_cpus_per_task = max(1.0, min(float(DEFAULT_MAX_CPUS_PER_TASK), _largest_node_cpus(ray)))
    if num_gpus_per_task is None:
        num_gpus_per_task = 1.0 if ray.cluster_resources().get("GPU", 0) > 0 else 0.0
    for name, v in (("num_cpus_per_task", num_cpus_per_task), ("num_gpus_per_task", num_gpus_per_task)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            raise ConfigError(f"{name} must be a number >= 0, got {v!r}")
    return float(num_cpus_per_task), float(num_gpus_per_task)


def _run_names(program: list) -> str:
    return ", ".join(Path(d).name for _, d in program)


def _one_line(error: BaseException) -> str:
    """``"Type: first line of the message"`` of a task's error (the task's own exception when
    Ray wraps it in a ``RayTaskError``, whose text is the whole remote traceback)."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException):
        error = cause
    text = str(error).strip()
    first = text.splitlines()[0] if text else ""
    return f"{type(error).__name__}: {first}" if first else type(error).__name__


def run_programs_ray(programs: list[list[tuple[RunConfig, Path]]], address: str | None = None,
                     num_cpus_per_task: float | None = None, num_gpus_per_task: float | None = None,
                     max_retries: int = 2, stop_at_steps=None) -> list[list[dict]]:
    """Train every program as one Ray task and return their summaries, in order.

    Parameters
    ----------
    programs : list of list of (RunConfig, path)
        The programs; each one's runs train side by side in one compiled program
        (:func:`wavefront_rl.runs.programs.train_program`). The run directories must
        lie on a filesystem shared by every node, under the same path (see the module's notes).
    address : str, optional
        The Ray cluster to use, as ``ray.init(address=...)`` takes it (``"ray://host:10001"``,
        ``"auto"``, ...). ``None`` starts a local Ray for this call, stopped at the end. When
        Ray is already initialized in this process, that connection is used (``address`` is
        then ignored) and left running.
    num_cpus_per_task, num_gpus_per_task : float, optional
        Ray resources of each task (:func:`default_resources`: by default the largest node's CPU
        count capped at 2, since JAX uses every core of its process anyway, and one GPU when the
        cluster has GPUs).
    max_retries : int, default 2
        How many times Ray retries a task that failed, for an exception in it as well as for a
        lost worker or node; a retry resumes from the checkpoints the failed attempt left.
    stop_at_steps : int or sequence of int, optional
        Stop every run at this many environment steps per seed instead of at its end
        (:func:`wavefront_rl.runs.programs.train_program`), one value for all programs
        or one per program; running again resumes.

    Returns
    -------
    list of list of dict
        Each program's run summaries (``summary.json``), in the order of ``programs``.

    Raises
    ------
    ConfigError
        When Ray is not installed or cannot start.
    ProgramsFailed
        Once every task has finished, when some program still failed after its retries or was interrupted (one line per failed program: its run
        names and the error). The programs that succeeded keep their results on disk.
    """
    ray = _import_ray()
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise ConfigError(f"max_retries must be an integer >= 0, got {max_retries!r}")
    programs = [[(cfg, Path(d)) for cfg, d in program] for program in programs]
    if not programs:
        return []
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=address)
        except Exception as e:  # ConnectionError for a wrong address, a node that cannot start...
            where = f"connect to the Ray cluster at {address}" if address else "start a local Ray"
            raise ConfigError(f"cannot {where}: {_one_line(e)}") from None
    try:
        num_cpus, num_gpus = default_resources(ray, num_cpus_per_task, num_gpus_per_task)
        task = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=max_retries,
                          retry_exceptions=True)(_train_program_task)
        total_runs = sum(len(p) for p in programs)
        print(f"[ray] {len(programs)} program(s), {total_runs} run(s); each task asks for "
              f"{num_cpus:g} CPU(s), {num_gpus:g} GPU(s), up to {max_retries} retries",
              file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        stops = per_program_stops(stop_at_steps, len(programs))
        refs = [task.remote(program, stop) for program, stop in zip(programs, stops)]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(programs)
        failures: list[tuple[int, str]] = []
        pending, runs_done, finished = list(refs), 0, 0
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    i = index[ref]
                    finished += 1
                    try:
                        summaries = ray.get(ref)
                    except Exception as e:  # RayTaskError, WorkerCrashedError, NodeDiedError...
                        failures.append((i, _one_line(e)))
                        status = "FAILED"
                    else:
                        results[i] = summaries
                        stopped = [Path(d).name for (_, d), s in zip(programs[i], summaries)
                                   if s.get("interrupted")]
                        if stopped:  # interrupted inside the task (SIGTERM, ray.cancel)
                            failures.append((i, f"interrupted: {', '.join(stopped)} "
                                                "(run again to resume)"))
                            status = "INTERRUPTED"
                        else:
                            runs_done += len(programs[i])
                            status = "done"
                    print(f"[ray] program {i + 1}/{len(programs)} {status} ({_run_names(programs[i])}); "
                          f"programs finished {finished}/{len(programs)}, runs done "
                          f"{runs_done}/{total_runs}, {time.perf_counter() - t0:.1f} s",
                          file=sys.stderr, flush=True)
        except KeyboardInterrupt:
            # a Ctrl-C here reaches the tasks as a KeyboardInterrupt: their trainings save a
            # checkpoint and stop, so that running the sweep again resumes them
            for ref in pending:
                ray.cancel(ref)
            raise
        if failures:
            failures.sort()
            lines = [f"program {i + 1} ({_run_names(programs[i])}): {msg}" for i, msg in failures]
            raise ProgramsFailed(f"{len(failures)} of {len(programs)} program(s) failed under Ray "
                              f"(each tried up to {max_retries + 1} times; the other programs "
                              "finished):\n  " + "\n  ".join(lines))
        return results
    finally:
        if started_here:
            ray.shutdown()
