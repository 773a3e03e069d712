"""The readers of the files the reproduction report (paper section 5) rests on.

All knowledge of the file layouts under ``results/`` is in this module, so that it can be
aligned with :mod:`wavefront_rl.reproduction.analyses` (which writes the analyses) in one
place; :mod:`~wavefront_rl.reproduction.plots` draws what these return and
:mod:`~wavefront_rl.reproduction.report` judges it:

* run directories (:func:`read_run`): ``config.toml`` (seeds, ``[ppo] total_timesteps``,
  ``[env] rms_nm``...), ``metrics.csv`` (``timesteps``, ``seed``, ``bench_strehl_mean``),
  ``summary.json`` (``complete``);
* the analyses ``RESULTS/sweeps/<sweep>/<analysis>.json`` (:func:`read_analysis`), a missing
  file or one with ``"status": "missing runs"`` reading as absent, and their normalisers
  (:func:`rms_generalisation_series`, :func:`snr_generalisation_series`, :func:`crossover_snr`,
  :func:`pixel_snr_stats`, :func:`pixel_snr_examples`, :func:`limit_stats`, :func:`pv_rows`,
  :func:`longer_episode_series`; :func:`pv_table` joins ``pv_wrappings.json`` with the run
  directories; :func:`analysis_data` takes a path or an already read dict).
  They read the layouts :mod:`~wavefront_rl.reproduction.analyses` writes (``runs: {run:
  {label, trained_rms_nm | trained_snr, results: [{rms_nm | snr, strehl: {mean, median, p25,
  p75}}]}}``, ``crossover: {snr}``, ``per_snr: [{snr, max_pixel_snr_in_focus}]``, ``examples:
  {"<snr>": {in_focus, diversity}}`` with ``example_noise_free`` / ``example_phase_rad``,
  ``strehl`` of the limit, ``per_rms: [{rms_nm, histogram, wrappings_of_max_pv,
  min_episode_length_paper_rule, cells: [{episode_length, final_strehl_mean, verdict}]}]``)
  and a few close variants (a dict keyed by the test value instead of a list of records,
  statistics inline instead of under ``strehl``); they raise :class:`Unreadable`, naming what
  they looked for, when they find none of them.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from ..runs.rundir import load_json, read_summary
from .catalogue import PAPER_STEPS, pv_cell_name, sr_verdict
from .catalogue import PV_TABLE_LENGTHS as TABLE_LENGTHS


class Unreadable(ValueError):
    """An analysis file whose layout the readers do not understand (the message says what)."""


def msteps(steps: float) -> str:
    """``10_000_000`` -> ``"10 M"``, ``3_656_000`` -> ``"3.66 M"``."""
    return f"{steps / 1e6:.3g} M"


@dataclasses.dataclass
class RunData:
    """One run directory as the report reads it.

    ``steps``: the sorted timesteps of ``metrics.csv``; ``values``: ``bench_strehl_mean`` per
    step (rows) and seed (columns, in ``seeds`` order), NaN where a seed has no row.
    """

    name: str
    path: Path
    seeds: tuple
    steps: np.ndarray
    values: np.ndarray
    total_steps: int
    complete: bool
    config: dict

    @property
    def steps_done(self) -> int:
        return int(self.steps[-1]) if len(self.steps) else 0

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def at(self, step: float) -> Optional[float]:
        """Mean over seeds of ``bench_strehl_mean`` at each seed's row with the largest
        timesteps <= ``step``; ``None`` when no seed has such a row."""
        vals = []
        for j in range(self.values.shape[1]):
            ok = np.flatnonzero(~np.isnan(self.values[:, j]) & (self.steps <= step))
            if len(ok):
                vals.append(self.values[ok[-1], j])
        return float(np.mean(vals)) if vals else None

    def final(self) -> Optional[float]:
        """The mean over seeds at the last step written."""
        return self.at(self.steps_done) if len(self.steps) else None

    def band(self):
        """``(steps, mean, p25, p75)`` across seeds at every step."""
        with warnings.catch_warnings():  # a step no seed has reached yet reads as NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(self.values, axis=1)
            p25 = np.nanpercentile(self.values, 25, axis=1)
            p75 = np.nanpercentile(self.values, 75, axis=1)
        return self.steps, mean, p25, p75

    def env(self, key: str, default=None):
        return self.config.get("env", {}).get(key, default)

    def describe(self) -> str:
        """``"5 seeds, 10 M"``, or ``"2 seeds, 3.66 M of 10 M steps"`` for a run not at its end."""
        s = f"{self.n_seeds} seed{'s' if self.n_seeds != 1 else ''}, "
        if self.complete:
            return s + msteps(self.steps_done)
        return s + f"{msteps(self.steps_done)} of {msteps(self.total_steps)} steps"


_RUN_CACHE: dict = {}


def read_run(results_dir, name: str) -> Optional[RunData]:
    """The run ``results_dir/name``, or ``None`` when it has no ``metrics.csv`` rows yet (read
    once per version of its files: several figures and claims share one read)."""
    path = Path(results_dir) / name
    if not (path / "config.toml").is_file():
        return None
    key = (str(path.resolve()),) + tuple(
        (f.stat().st_mtime_ns, f.stat().st_size) if f.is_file() else None
        for f in (path / "metrics.csv", path / "summary.json", path / "config.toml"))
    if key not in _RUN_CACHE:
        if len(_RUN_CACHE) > 256:
            _RUN_CACHE.clear()
        _RUN_CACHE[key] = _read_run(path, name)
    return _RUN_CACHE[key]


def _read_run(path: Path, name: str) -> Optional[RunData]:
    from ..runs.rundir import read_metrics

    try:
        config = tomllib.loads((path / "config.toml").read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError):
        config = {}
    rows = read_metrics(path)
    if not rows:
        return None
    seeds = tuple(sorted({int(r["seed"]) for r in rows}))
    steps = np.array(sorted({int(r["timesteps"]) for r in rows}))
    index = {s: i for i, s in enumerate(steps)}
    col = {s: j for j, s in enumerate(seeds)}
    values = np.full((len(steps), len(seeds)), np.nan)
    for r in rows:
        values[index[int(r["timesteps"])], col[int(r["seed"])]] = float(r["bench_strehl_mean"])
    summary = read_summary(path) or {}
    total = int(summary.get("total_timesteps") or config.get("ppo", {}).get("total_timesteps")
                or PAPER_STEPS)
    complete = bool(summary.get("complete")) or int(steps[-1]) >= total
    return RunData(name, path, seeds, steps, values, total, complete, config)


def analysis_path(results_dir, sweep: str, name: str) -> Path:
    return Path(results_dir) / "sweeps" / sweep / f"{name}.json"


_OK_STATUS = ("ok", "complete", "done")


def read_analysis(results_dir, sweep: str, name: str, partial: bool = False) -> tuple[Optional[dict], str]:
    """``(data, "")``, or ``(None, why)`` when the analysis is absent, unreadable or waits for
    its runs (``"status": "missing runs"``, or any status other than ok; ``partial``: accept
    ``"missing runs"``, whose available runs are evaluated, e.g. to plot them)."""
    path = analysis_path(results_dir, sweep, name)
    if not path.is_file():
        return None, f"{sweep}/{name}.json not written yet"
    data = load_json(path)
    if data is None:
        return None, f"{sweep}/{name}.json is not a readable JSON object"
    status = data.get("status")
    accepted = _OK_STATUS + (("missing runs",) if partial else ())
    if status is not None and str(status).lower() not in accepted:
        missing = data.get("missing_runs") or data.get("missing")
        extra = f": {', '.join(map(str, missing))}" if isinstance(missing, list) and missing else ""
        return None, f"{sweep}/{name}.json: {status}{extra}"
    return data, ""


def analysis_data(obj) -> Optional[dict]:
    """A figure's JSON argument: a path (read) or a dict; ``None`` if absent, or with a status
    other than ok or "missing runs" (whose available runs are plotted)."""
    data = obj if obj is None or isinstance(obj, dict) else load_json(obj)
    if data is None or str(data.get("status", "ok")).lower() not in _OK_STATUS + ("missing runs",):
        return None
    return data


_META = {"status", "sweep", "quick", "screens", "n_screens", "seed", "seeds", "version", "note",
         "notes", "paper", "description", "missing", "missing_runs", "env", "config", "examples",
         "crossover_snr", "crossover", "test_rms_nm", "test_snr", "wall_s", "units"}
_CONTAINERS = ("results", "points", "per_rms", "by_rms", "per_snr", "by_snr", "per_test", "tests",
               "test", "values", "strehl_by_rms", "strehl_by_snr", "sr")


def _num(key) -> Optional[float]:
    """A test value written as a key: ``"62.5"`` -> 62.5, ``"none"``/``"inf"`` -> inf."""
    if isinstance(key, (int, float)) and not isinstance(key, bool):
        return float(key)
    if isinstance(key, str):
        if key.strip().lower() in ("none", "inf", "infinity", "noise_free", "noise-free"):
            return math.inf
        try:
            return float(key)
        except ValueError:
            return None
    return None


def _stats_record(v) -> Optional[dict]:
    """``{"mean", "median", "p25", "p75"}`` (those present) of a statistics record."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return {"mean": float(v)}
    if not isinstance(v, dict):
        return None
    for inner in ("strehl", "sr", "stats", "max_pixel_snr", "limit"):
        if isinstance(v.get(inner), dict):
            s = _stats_record(v[inner])
            if s:
                return s
    names = {"mean": ("mean", "sr_mean", "strehl_mean", "avg"),
             "median": ("median", "p50", "q50"),
             "p25": ("p25", "q25", "percentile_25", "25"),
             "p75": ("p75", "q75", "percentile_75", "75")}
    out = {}
    for k, keys in names.items():
        for key in keys:
            x = v.get(key)
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                out[k] = float(x)
                break
    return out if ("mean" in out or "median" in out) else None


def _points(obj, xkeys) -> list:
    """``[(x, stats)]`` sorted by x, from a dict keyed by x, a list of records naming x under
    one of ``xkeys``, or either of those under a container key."""
    if isinstance(obj, dict):
        for c in _CONTAINERS:
            if c in obj:
                p = _points(obj[c], xkeys)
                if p:
                    return p
        out = [(_num(k), _stats_record(v)) for k, v in obj.items() if _num(k) is not None]
        out = [(x, s) for x, s in out if s]
        if out:
            return sorted(out, key=lambda t: t[0])
        # parallel arrays: {"rms_nm": [...], "mean": [...], "p25": [...], ...}
        for xk in xkeys:
            xs = obj.get(xk)
            if isinstance(xs, list) and isinstance(obj.get("mean"), list):
                out = []
                for i, x in enumerate(xs):
                    rec = {k: obj[k][i] for k in ("mean", "median", "p25", "p75")
                           if isinstance(obj.get(k), list) and i < len(obj[k])}
                    if _num(x) is not None and _stats_record(rec):
                        out.append((_num(x), _stats_record(rec)))
                return sorted(out, key=lambda t: t[0])
        return []
    if isinstance(obj, list):
        out = []
        for item in obj:
            if not isinstance(item, dict):
                continue
            x = next((_num(item[k]) for k in xkeys if k in item and _num(item[k]) is not None), None)
            if x is None and any(k in item and item[k] is None for k in xkeys):
                x = math.inf  # snr: null means noise-free
            s = _stats_record(item)
            if x is not None and s:
                out.append((x, s))
        return sorted(out, key=lambda t: t[0])
    return []


def _runs(data: dict, xkeys) -> dict:
    """``{run: {"label", "train": float | None, "points": [(x, stats)]}}`` of a generalisation
    analysis (runs under ``"runs"``/``"agents"`` or at the top level)."""
    obj = data.get("runs", data.get("agents", data))
    items = []
    if isinstance(obj, list):
        for item in obj:
            if isinstance(item, dict):
                items.append((str(item.get("run") or item.get("name") or item.get("label")), item))
    elif isinstance(obj, dict):
        items = [(k, v) for k, v in obj.items() if k not in _META and isinstance(v, (dict, list))]
    out = {}
    for name, v in items:
        p = _points(v, xkeys)
        if not p:
            continue
        meta = v if isinstance(v, dict) else {}
        train = next((meta[k] for k in ("train_rms_nm", "trained_rms_nm", "train_snr", "trained_snr",
                                         "training_rms_nm", "training_snr") if k in meta), None)
        out[name] = {"label": meta.get("label") or name, "train": train, "points": p}
    return out


def rms_generalisation_series(data: dict) -> dict:
    """Per trained run: ``{"label", "train", "points": [(test RMS nm, stats)]}``."""
    out = _runs(data, ("rms_nm", "test_rms_nm", "rms", "x"))
    if not out:
        raise Unreadable("rms_generalisation.json: no per-run, per-test-RMS statistics found")
    return out


def snr_generalisation_series(data: dict) -> dict:
    """Per trained run: ``{"label", "train", "points": [(test SNR, stats)]}``."""
    out = _runs(data, ("snr", "test_snr", "x"))
    if not out:
        raise Unreadable("snr_generalisation.json: no per-run, per-test-SNR statistics found")
    return out


def log_crossover(xs: list, diff: list) -> Optional[float]:
    """The ``x`` above which ``diff`` (one method's mean SR minus another's, at increasing
    ``xs``) stays positive, interpolated linearly in ``log x`` between the last ``x`` where it
    is not and the next; ``None`` if it is positive everywhere or not at the last ``x``."""
    behind = [i for i, d in enumerate(diff) if d <= 0]
    if not behind or behind[-1] == len(xs) - 1:
        return None
    i = behind[-1]
    la, lb = math.log(xs[i]), math.log(xs[i + 1])
    t = diff[i] / (diff[i] - diff[i + 1]) if diff[i] != diff[i + 1] else 0.0
    return float(math.exp(la + t * (lb - la)))


def _interpolated_crossover(a: list, b: list) -> Optional[float]:
    """The SNR above which ``a`` leads ``b`` (mean SR) at every tested SNR, interpolated in log
    SNR (:func:`log_crossover`, as ``analyses.snr_generalisation``)."""
    da = {x: s["mean"] for x, s in a if "mean" in s and math.isfinite(x) and x > 0}
    db = {x: s["mean"] for x, s in b if "mean" in s and math.isfinite(x) and x > 0}
    xs = sorted(set(da) & set(db))
    return log_crossover(xs, [da[x] - db[x] for x in xs])


def crossover_snr(data: dict, high: str = "reference", low: str = "snr_10") -> Optional[float]:
    """The SNR above which the agent trained at SNR 100 beats the one trained at SNR 10: the
    analysis' ``crossover_snr`` (a number, or a dict holding one), else interpolated from the
    two runs' mean SR."""
    c = data.get("crossover_snr", data.get("crossover"))
    if isinstance(c, dict) and "snr" in c:  # analyses.snr_generalisation: {"snr": value | null, ...}
        return float(c["snr"]) if isinstance(c["snr"], (int, float)) else None
    if isinstance(c, (int, float)) and not isinstance(c, bool):
        return float(c)
    series = snr_generalisation_series(data)
    if high in series and low in series:
        return _interpolated_crossover(series[high]["points"], series[low]["points"])
    return None


def pixel_snr_stats(data: dict, image: str = "in_focus") -> list:
    """``[(SNR, {"median", "p25", "p75"...})]`` of the maximum pixel SNR before correction,
    of the ``image`` (``in_focus``, the brighter one, or ``diversity``) where the analysis
    gives both (``analyses.pixel_snr``: ``per_snr`` records with ``max_pixel_snr_<image>``)."""
    per = data.get("per_snr")
    if isinstance(per, list):
        out = []
        for rec in per:
            if isinstance(rec, dict) and _num(rec.get("snr")) is not None:
                s = _stats_record(rec.get(f"max_pixel_snr_{image}")) or _stats_record(rec.get("max_pixel_snr"))
                if s:
                    out.append((_num(rec["snr"]), s))
        if out:
            return sorted(out, key=lambda t: t[0])
    for key in ("max_pixel_snr", "per_snr", "stats", "snr", "by_snr"):
        if key in data:
            p = _points(data[key], ("snr", "x"))
            if p:
                return p
    p = _points({k: v for k, v in data.items() if k not in _META}, ("snr", "x"))
    if not p:
        raise Unreadable("pixel_snr.json: no per-SNR statistics of the max pixel SNR found")
    return p


def _array2d(v) -> Optional[np.ndarray]:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.size else None


def _pair(v) -> Optional[tuple]:
    """``(in_focus, diversity)`` images of a record: a dict with keys like ``in_focus`` /
    ``diversity``, a list of two images or an array of shape (2, H, W)."""
    if isinstance(v, dict):
        focus = next((v[k] for k in v if "focus" in k.lower() and "div" not in k.lower()), None)
        div = next((v[k] for k in v if "div" in k.lower()), None)
        for inner in ("images", "observation", "observations", "noisy"):
            if (focus is None or div is None) and isinstance(v.get(inner), (dict, list)):
                return _pair(v[inner])
        a, b = _array2d(focus), _array2d(div)
        return (a, b) if a is not None and b is not None else None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    return (a[0], a[1]) if a.ndim == 3 and a.shape[0] == 2 else None


def pixel_snr_examples(data: dict) -> dict:
    """``{"phase": 2-D array (rad) | None, "noise_free": pair | None, "snr": {SNR: pair}}`` of
    the ``examples`` of ``pixel_snr.json`` (pairs: ``(in_focus, diversity)``)."""
    ex = data.get("examples")
    if isinstance(ex, list) and ex and isinstance(ex[0], dict):
        ex = ex[0]
    if not isinstance(ex, dict):
        raise Unreadable("pixel_snr.json: no 'examples' object")
    # the phase and noise-free images inside "examples" or beside it (``example_phase_rad``,
    # ``example_noise_free``: analyses.pixel_snr); null outside the aperture reads as NaN
    where = {**{k: v for k, v in data.items() if k.lower().startswith("example_")}, **ex}
    phase = next((_array2d(where[k]) for k in where if "phase" in k.lower()
                  and _array2d(where[k]) is not None), None)
    noise_free = next((_pair(where[k]) for k in where if any(w in k.lower() for w in
                       ("noise_free", "noise-free", "noiseless", "clean", "no_noise"))
                       and _pair(where[k]) is not None), None)
    per = {}
    for src in [ex] + [ex[k] for k in ("per_snr", "snr", "by_snr", "images", "observations")
                       if isinstance(ex.get(k), (dict, list))]:
        if isinstance(src, dict):
            for k, v in src.items():
                x = _num(k)
                if x is not None and math.isfinite(x) and _pair(v) is not None:
                    per[x] = _pair(v)
        elif isinstance(src, list):
            for item in src:
                if isinstance(item, dict) and _num(item.get("snr")) is not None and _pair(item):
                    per[_num(item["snr"])] = _pair(item)
    if not per and phase is None:
        raise Unreadable("pixel_snr.json: 'examples' holds no per-SNR image pairs")
    return {"phase": phase, "noise_free": noise_free, "snr": dict(sorted(per.items()))}


def limit_stats(data: dict) -> dict:
    """``{"median", "mean", "p25", "p75"}`` (those present) of the uncontrolled-modes limit SR."""
    for key in ("limit", "limit_strehl", "strehl", "sr", "stats"):
        if isinstance(data.get(key), dict) and _stats_record(data[key]):
            return _stats_record(data[key])
    s = _stats_record(data)
    if not s:
        raise Unreadable("uncontrolled_limit.json: no median/mean of the limit SR found")
    return s


def _int(v) -> Optional[int]:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)) and math.isfinite(v):
        return int(round(v))
    return None


def _cells(obj) -> dict:
    """``{length: (final SR | None, verdict | None)}`` of a row's cells."""
    out = {}
    items = []
    if isinstance(obj, dict):
        items = [(_num(k), v) for k, v in obj.items()]
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, dict):
                n = next((v[k] for k in ("episode_length", "length", "n") if k in v), None)
                items.append((_num(n), v))
    for n, v in items:
        if n is None:
            continue
        sr = verdict = None
        if isinstance(v, dict):
            keys = ("final_strehl_mean", "final_sr", "final_strehl", "sr", "strehl", "mean",
                    "final_benchmark_strehl")
            sr = next((float(v[k]) for k in keys if isinstance(v.get(k), (int, float))), None)
            verdict = v.get("verdict") or v.get("result")
        elif isinstance(v, (int, float)):
            sr = float(v)
        elif isinstance(v, str):
            verdict = v
        out[int(n)] = (sr, verdict)
    return out


def pv_rows(data: dict) -> list:
    """Rows of the peak-to-valley table: ``[{"rms_nm", "max_wrappings", "paper_min_length",
    "our_min_length", "histogram", "cells": {length: (SR, verdict)}}]`` sorted by RMS."""
    obj = next((data[k] for k in ("per_rms", "rows", "rms", "by_rms", "table") if k in data), data)
    entries = []
    if isinstance(obj, dict):
        entries = [(_num(k), v) for k, v in obj.items() if _num(k) is not None and isinstance(v, dict)]
    elif isinstance(obj, list):
        entries = [(next((_num(v[k]) for k in ("rms_nm", "rms") if k in v), None), v)
                   for v in obj if isinstance(v, dict)]
    rows = []
    for rms, v in entries:
        if rms is None:
            continue
        wraps = next((_int(v[k]) for k in v if "wrap" in k.lower() and "max" in k.lower()
                      and _int(v[k]) is not None), None)
        paper = next((_int(v[k]) for k in v if "paper" in k.lower() and _int(v[k]) is not None), None)
        if paper is None and wraps is not None:
            paper = wraps + 1
        ours = next((_int(v[k]) for k in v if ("our_rule" in k.lower() or k.lower().startswith("our"))
                     and _int(v[k]) is not None), None)
        hist = next((v[k] for k in v if "hist" in k.lower()), None)
        cells = _cells(next((v[k] for k in ("cells", "lengths", "per_length", "episode_lengths")
                             if k in v), {}))
        rows.append({"rms_nm": rms, "max_wrappings": wraps, "paper_min_length": paper,
                     "our_min_length": ours, "histogram": hist, "cells": cells})
    # cells given apart, as records naming their RMS and length
    flat = data.get("cells")
    if isinstance(flat, list):
        by_rms = {r["rms_nm"]: r for r in rows}
        for c in flat:
            if not isinstance(c, dict):
                continue
            rms = next((_num(c[k]) for k in ("rms_nm", "rms") if k in c), None)
            if rms is None:
                continue
            row = by_rms.setdefault(rms, {"rms_nm": rms, "max_wrappings": None, "paper_min_length": None,
                                          "our_min_length": None, "histogram": None, "cells": {}})
            row["cells"].update(_cells([c]))
        rows = list(by_rms.values())
    if not rows:
        raise Unreadable("pv_wrappings.json: no per-RMS rows found")
    return sorted(rows, key=lambda r: r["rms_nm"])


def pv_table(pv_json=None, results_dir=None, rms_values=(), lengths=TABLE_LENGTHS) -> list:
    """The rows of the episode-length table, cells from the run directories
    ``pv_rms<RMS>_length<n>`` where they exist (complete runs, and runs stopped early with a
    recorded verdict, listed in the row's ``stopped_early`` as ``{length: steps}``; in-progress
    ones as ``(SR, "running")``), else from ``pv_json``; ``rms_values``: rows to show even when
    empty."""
    data = analysis_data(pv_json)
    rows = {}
    if data is not None:
        try:
            rows = {r["rms_nm"]: r for r in pv_rows(data)}
        except Unreadable:
            rows = {}
    for rms in rms_values:
        rows.setdefault(float(rms), {"rms_nm": float(rms), "max_wrappings": None, "paper_min_length": None,
                                     "our_min_length": None, "histogram": None, "cells": {}})
    if results_dir is not None:
        from ..runs.early_stop import read_decision

        for rms, row in rows.items():
            row.setdefault("stopped_early", {})
            for n in lengths:
                run = read_run(results_dir, pv_cell_name(rms, n))
                if run is None:
                    continue
                sr = run.final()
                decision = read_decision(run.path)
                if run.complete:  # judged on its end, also when trained on past an early verdict
                    row["cells"][n] = (sr, sr_verdict(sr))
                elif decision is not None:  # stopped once its verdict was clear (early_stop.py)
                    row["cells"][n] = (decision["strehl_avg"], decision["verdict"])
                    row["stopped_early"][n] = decision["timesteps"]
                else:
                    row["cells"][n] = (sr, "running")
    return [rows[k] for k in sorted(rows)]

def longer_episode_series(data: dict) -> dict:
    """Per run of ``longer_episodes.json``: ``{"label", "trained_length", "trained_rms_nm",
    "points": [(step, mean SR)]}`` with step 0 the SR before any correction."""
    out = {}
    for name, rec in (data.get("runs") or {}).items():
        if not isinstance(rec, dict) or not isinstance(rec.get("strehl_per_step"), list):
            continue
        pts = [(0, rec.get("strehl_initial_mean"))] + [
            (s.get("step"), (s.get("strehl") or {}).get("mean")) for s in rec["strehl_per_step"]
            if isinstance(s, dict)]
        pts = [(int(x), float(y)) for x, y in pts if isinstance(x, int) and isinstance(y, (int, float))]
        if pts:
            out[name] = {"label": rec.get("label") or name, "trained_length": rec.get("trained_length"),
                         "trained_rms_nm": rec.get("trained_rms_nm"), "points": pts}
    return out
