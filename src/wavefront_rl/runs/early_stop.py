"""Stopping a sweep run once its verdict is clear.

Some sweeps judge each run on one number: is its final mean benchmark Strehl ratio above a
``threshold``? Many runs answer long before their end. A sweep with an :class:`EarlyStopRule`
trains in chunks of ``chunk_steps``; after each chunk every run still training is checked, and
a run whose verdict is clear is recorded as decided in ``RUN_DIR/early_stop.json``
(:func:`check_run`) and trained no further. Its checkpoint stays, so ``wavefront-rl sweep NAME
--no-early-stop`` resumes it to its full length (its learning-rate schedule was always that of
the full length); a run without its checkpoint trains again from update 0 (the sweep says so).
A run trained on to its end is judged on its end, its early verdict kept only as a record.

The rule reads the benchmark SR (``bench_strehl_mean`` of ``metrics.csv``, mean over seeds)
averaged over the last ``window`` updates, ``SR_avg``, at ``s`` steps per seed:

* **OK** when ``s >= min_steps`` and ``SR_avg >= ok_strehl``.
* **X** when ``s >= min_steps`` and ``SR_avg < threshold - max(safety * G(s), min_margin)``,
  ``G(s)`` the largest gain still to come from ``s`` to the end, measured on complete runs of
  the same kind (``later_gain``; without it, no run is declared X).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Optional

import numpy as np

from .rundir import atomic_write, load_json, read_metrics, read_summary

#: The actuator mirror's metric: SR as a fraction of each screen's fitting limit. A run of the
#: ideal Zernike mirror has no such column (it corrects every mode of its screens: its limit is
#: 1), so there the fraction is read as its benchmark SR.
FRACTION_OF_LIMIT = "bench_strehl_fraction_of_limit_mean"
#: File recording a run's early verdict (JSON, see :func:`write_decision`).
DECISION_FILE = "early_stop.json"

@dataclasses.dataclass(frozen=True)
class EarlyStopRule:
    """When a run's verdict "final mean SR above ``threshold``" is clear before its end.

    Parameters
    ----------
    threshold : float
        The verdict's SR threshold (the table's 0.95).
    ok_strehl : float
        Averaged SR from which a run is declared OK (default 0.97).
    min_steps : int
        Steps per seed before any decision (default 2 M: before it, SR swings by up to 0.1).
    later_gain : tuple of (int, float)
        ``(steps, G)`` pairs, increasing steps: the largest gain still to come from ``steps``
        on, measured on complete runs; a step before the first pair decides no X (default
        empty: no X at all).
    safety : float
        Factor on ``G`` in the X rule (default 2).
    min_margin : float
        Smallest distance below ``threshold`` for an X (default 0.03).
    window : int
        Updates averaged (default 3).
    chunk_steps : int
        Steps per seed between two checks (default 1 M).
    metric : str
        The ``metrics.csv`` column judged (default ``"bench_strehl_mean"``; the actuator
        mirror's sweeps judge ``"bench_strehl_fraction_of_limit_mean"``, SR as a fraction of
        each screen's fitting limit).
    """

    threshold: float = 0.95
    ok_strehl: float = 0.97
    min_steps: int = 2_000_000
    later_gain: tuple = ()
    safety: float = 2.0
    min_margin: float = 0.03
    window: int = 3
    chunk_steps: int = 1_000_000
    metric: str = "bench_strehl_mean"

    def __post_init__(self):
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if not self.threshold <= self.ok_strehl <= 1.0:
            raise ValueError(f"ok_strehl must be in [threshold, 1] = [{self.threshold}, 1], "
                             f"got {self.ok_strehl}")
        if self.min_steps < 0 or self.chunk_steps < 1 or self.window < 1:
            raise ValueError("min_steps must be >= 0, chunk_steps >= 1 and window >= 1; got "
                             f"{self.min_steps}, {self.chunk_steps}, {self.window}")
        if self.safety < 0 or self.min_margin < 0:
            raise ValueError(f"safety and min_margin must be >= 0, got {self.safety}, "
                             f"{self.min_margin}")
        steps = [s for s, _ in self.later_gain]
        if steps != sorted(steps) or any(g < 0 for _, g in self.later_gain):
            raise ValueError("later_gain must be (steps, gain >= 0) pairs in increasing steps")

    def gain(self, steps: float) -> Optional[float]:
        """``G(steps)``: the gain of the last pair at or before ``steps`` (``None`` before the
        first)."""
        g = None
        for s, v in self.later_gain:
            if steps >= s:
                g = v
        return g

    def x_below(self, steps: float) -> Optional[float]:
        """The averaged SR under which a run at ``steps`` is declared X (``None``: no X yet)."""
        g = self.gain(steps)
        if g is None or steps < self.min_steps:
            return None
        return self.threshold - max(self.safety * g, self.min_margin)

    def next_check(self, steps: int) -> int:
        """The first chunk boundary (multiple of ``chunk_steps``) after ``steps``."""
        return (int(steps) // self.chunk_steps + 1) * self.chunk_steps

    def decide(self, timesteps, strehl) -> Optional[dict]:
        """The verdict of a learning curve, or ``None`` while it is not clear.

        ``timesteps``: steps per seed at each update (increasing); ``strehl``: the mean
        benchmark SR at those updates. Returns ``{"verdict": "OK" | "X", "timesteps",
        "strehl_avg", "x_below", "ok_strehl"}``, judged at the last update.
        """
        ts = np.asarray(timesteps, float)
        sr = np.asarray(strehl, float)
        if ts.size == 0 or ts[-1] < self.min_steps:
            return None
        avg = float(np.mean(sr[-self.window:]))
        if not math.isfinite(avg):
            return None
        x_below = self.x_below(ts[-1])
        verdict = ("OK" if avg >= self.ok_strehl
                   else "X" if x_below is not None and avg < x_below else None)
        if verdict is None:
            return None
        return {"verdict": verdict, "timesteps": int(ts[-1]), "strehl_avg": avg,
                "x_below": x_below, "ok_strehl": self.ok_strehl, "threshold": self.threshold,
                "window": self.window, "metric": self.metric}


def curve(run_dir, metric: str = "bench_strehl_mean") -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps, mean of metric over seeds)`` per update of ``RUN_DIR/metrics.csv``
    (updates every seed has written); ``metric`` a column of it (default the benchmark SR)."""
    by_update: dict = {}
    for r in read_metrics(Path(run_dir)):
        if metric == FRACTION_OF_LIMIT and metric not in r and "bench_fitting_limit_strehl_mean" not in r:
            metric = "bench_strehl_mean"  # the ideal mirror: its limit is 1 (module docstring)
        if metric not in r:
            raise ValueError(f"metric must be a column of {Path(run_dir) / 'metrics.csv'}, "
                             f"got {metric!r}")
        by_update.setdefault(int(r["update"]), []).append(
            (int(r["timesteps"]), float(r[metric])))
    if not by_update:
        return np.zeros(0), np.zeros(0)
    n_seeds = max(len(v) for v in by_update.values())
    ups = [u for u in sorted(by_update) if len(by_update[u]) == n_seeds]
    return (np.array([by_update[u][0][0] for u in ups], float),
            np.array([np.mean([v for _, v in by_update[u]]) for u in ups], float))


def read_decision(run_dir) -> Optional[dict]:
    """The early verdict recorded in ``RUN_DIR/early_stop.json``, or ``None``."""
    d = load_json(Path(run_dir) / DECISION_FILE)
    return d if d is not None and d.get("verdict") in ("OK", "X") else None


def write_decision(run_dir, decision: dict) -> None:
    """Write ``decision`` (from :meth:`EarlyStopRule.decide`) to ``RUN_DIR/early_stop.json``
    atomically."""
    atomic_write(Path(run_dir) / DECISION_FILE,
                  (json.dumps(decision, indent=2, allow_nan=False) + "\n").encode())


def check_run(run_dir, rule: EarlyStopRule) -> Optional[dict]:
    """Decide a run from its curve and record the verdict; returns it, or ``None`` if unclear
    (an already recorded verdict is returned as is)."""
    done = read_decision(run_dir)
    if done is not None:
        return done
    ts, sr = curve(run_dir, rule.metric)
    decision = rule.decide(ts, sr)
    if decision is not None:
        write_decision(run_dir, decision)
    return decision


def run_verdict(run_dir, threshold: float) -> Optional[str]:
    """``"OK"`` / ``"X"`` of a run: once complete, whether its final mean benchmark SR
    (``summary.json``) exceeds ``threshold`` (also for a run trained on past an early verdict
    with ``--no-early-stop``), else its recorded early verdict; ``None`` while it is neither
    (not trained, training, or unreadable)."""
    summary = read_summary(run_dir)
    decision = read_decision(run_dir)
    if decision is not None and (summary or {}).get("complete") is not True:
        return decision["verdict"]
    if summary is None:
        return None
    across = summary.get("final_benchmark_strehl_across_seeds") or {}
    mean = across.get("mean")
    if summary.get("complete") is not True or not isinstance(mean, (int, float)):
        return None
    return "OK" if mean > threshold else "X"
