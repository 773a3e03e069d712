"""The reproduction report: the paper's claims of section 5 against the results on disk.

``build_report(RESULTS_DIR, OUTPUT_MD)`` (``wavefront-rl report``) reads the run directories
and the sweep analyses of ``RESULTS_DIR`` (:mod:`wavefront_rl.reproduction.readers` holds every
reader), draws the figures of sections 5.1-5.6 and writes a Markdown file with

* a table of claims (:data:`CLAIMS`): the paper's claim and number, ours (with the seeds and
  steps it rests on) and a verdict, "reproduced", "not reproduced (measured difference)" or
  "not run yet" (run absent or still training, analysis absent or waiting for its runs), each
  with the tolerance that decides it; where a run has fewer seeds (paper: 5 for the reference)
  or steps (paper: 10 M) than the paper, the verdict says so;
* one section per paper section with its figures (relative links) and its claims;
* the other run directories found.

Learning-curve numbers come from ``metrics.csv``: the value at a step is the mean over seeds of
``bench_strehl_mean`` at each seed's row with the largest ``timesteps`` <= that step
(:meth:`~wavefront_rl.reproduction.readers.RunData.at`); "final" is the value at the last row
of a complete run.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import plots, readers
from ..runs.config import ConfigError
from ..runs.rundir import run_damage
from .catalogue import PAPER_STEPS, TABLE_OK_SR
from .readers import RunData, Unreadable, msteps

#: Seeds of the paper's reference learning curve (section 5.1).
PAPER_REFERENCE_SEEDS = 5


class NotRunYet(Exception):
    """A claim that cannot be decided yet; ``value`` is what can be said already (or "-")."""

    def __init__(self, reason: str, value: str = "-"):
        super().__init__(reason)
        self.reason, self.value = reason, value


class DamagedRun(Exception):
    """A run whose files contradict each other (:func:`~wavefront_rl.runs.rundir.run_damage`):
    the claims resting on it are not judged."""


class Results:
    """A results folder, its runs and analyses read once (what the claims compute from)."""

    def __init__(self, root):
        self.root = Path(root)
        self._runs: dict = {}
        self._analyses: dict = {}
        self._damage: dict = {}

    def run(self, name: str) -> Optional[RunData]:
        if name not in self._runs:
            self._runs[name] = readers.read_run(self.root, name)
        return self._runs[name]

    def need(self, name: str) -> RunData:
        # a run whose files contradict each other is named as damaged, never scored (checked
        # once per run: the claims ask for the same runs many times)
        if name not in self._damage:
            run_dir = self.root / name
            self._damage[name] = run_damage(run_dir) if (run_dir / "config.toml").is_file() else None
        damage = self._damage[name]
        if damage is not None:
            raise DamagedRun(f"{name} is damaged: {damage}")
        run = self.run(name)
        if run is None:
            raise NotRunYet(f"{name} not trained yet")
        return run

    def at(self, name: str, step: float) -> tuple[float, RunData]:
        """The mean SR over seeds at ``step`` (:class:`NotRunYet` if the run has not got there)."""
        run = self.need(name)
        if run.steps_done < step:
            why = (f"{name} trained for {msteps(run.total_steps)} steps only" if run.complete else
                   f"{name} at {msteps(run.steps_done)} of {msteps(run.total_steps)} steps")
            raise NotRunYet(why, f"{run.final():.4f} at {msteps(run.steps_done)} ({run.describe()})")
        return run.at(step), run

    def final(self, name: str) -> tuple[float, RunData]:
        """The final mean SR over seeds of a complete run (:class:`NotRunYet` before)."""
        run = self.need(name)
        if not run.complete:
            raise NotRunYet(f"{name} still training, {msteps(run.steps_done)} of "
                            f"{msteps(run.total_steps)} steps", f"{run.final():.4f} now ({run.describe()})")
        return run.final(), run

    def analysis(self, sweep: str, name: str, needs: Optional[tuple] = None) -> dict:
        """A sweep analysis; :class:`NotRunYet` while it waits for its runs. ``needs``: the
        runs a claim rests on; the analysis is then accepted once those are in it, even if
        other runs of it are still missing."""
        key = (sweep, name, needs is not None)
        if key not in self._analyses:
            self._analyses[key] = readers.read_analysis(self.root, sweep, name, partial=needs is not None)
        data, why = self._analyses[key]
        if data is None:
            raise NotRunYet(why)
        missing = [r for r in (needs or ()) if r in (data.get("missing_runs") or [])]
        if missing:
            raise NotRunYet(f"{sweep}/{name}.json: missing runs: {', '.join(missing)}")
        return data


def _notes(*runs: RunData, paper_seeds: Optional[int] = None, steps: bool = True) -> list[str]:
    """What a result rests on that is less than the paper's: fewer seeds, fewer steps."""
    notes = []
    for run in runs:
        if paper_seeds is not None and run.n_seeds < paper_seeds:
            notes.append(f"{run.name}: {run.n_seeds} seed{'s' if run.n_seeds != 1 else ''} (paper {paper_seeds})")
        if steps and run.total_steps < PAPER_STEPS:
            notes.append(f"{run.name}: {msteps(run.total_steps)} steps (paper {msteps(PAPER_STEPS)})")
    return list(dict.fromkeys(notes))


def verdict(ok: bool, difference: str, notes=()) -> str:
    """``"reproduced"`` or ``"not reproduced (difference)"``, with the notes on seeds / steps."""
    notes = "; ".join(notes)
    if ok:
        return "reproduced" + (f" ({notes})" if notes else "")
    return f"not reproduced ({difference}" + (f"; {notes}" if notes else "") + ")"


def _v(x: float, run: RunData) -> str:
    return f"{x:.4f} ({run.describe()})"


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim of the paper: where (``section``), what (``text``, with ``paper``: its number),
    when it counts as reproduced (``tolerance``), and ``compute``: ``Results -> (ours, verdict)``
    (raising :class:`NotRunYet` when it cannot be decided yet)."""

    id: str
    section: str
    text: str
    paper: str
    tolerance: str
    compute: Callable[[Results], tuple[str, str]]

    def evaluate(self, results) -> tuple[str, str]:
        """``(ours, verdict)`` from a :class:`Results` or a results folder."""
        res = results if isinstance(results, Results) else Results(results)
        try:
            return self.compute(res)
        except NotRunYet as e:
            return e.value, f"not run yet ({e.reason})"
        except DamagedRun as e:
            return "-", f"not run yet (damaged run: {e})"
        except Unreadable as e:
            return "-", f"not run yet (analysis unreadable: {e})"


# ------------------------------------------------------------------------------------------------
# The claims' computations
# ------------------------------------------------------------------------------------------------


def _ref_2m(res: Results):
    v, run = res.at("reference", 2e6)
    d = v - 0.9
    return (f"{v:.4f} at 2 M ({run.describe()})",
            verdict(abs(d) <= 0.05, f"{d:+.4f} from 0.9", _notes(run, paper_seeds=PAPER_REFERENCE_SEEDS,
                                                                    steps=False)))


def _longer_record(res: Results, sweep: str, run_name: str) -> tuple[Optional[dict], dict]:
    """``(record of run_name, whole analysis)`` of a sweep's ``longer_episodes`` analysis;
    ``(None, ...)`` when it is not on disk or lacks the run."""
    data = readers.read_analysis(res.root, sweep, "longer_episodes", partial=True)[0] or {}
    rec = (data.get("runs") or {}).get(run_name)
    return (rec if isinstance(rec, dict) else None), data


def _step_means(rec: dict) -> dict:
    """``{step: mean SR}`` of a ``longer_episodes`` record."""
    return {s["step"]: s["strehl"]["mean"] for s in rec.get("strehl_per_step") or []
            if isinstance(s, dict) and isinstance(s.get("strehl"), dict) and "mean" in s["strehl"]}


def _fresh_screens(res: Results, run_name: str, sweep: str = "episode_length") -> Optional[dict]:
    """The ``longer_episodes`` record of ``run_name`` (in ``sweep``'s analysis) at its trained
    length (fresh screens, with their number as ``n_screens``), or ``None`` when that analysis
    is not on disk."""
    rec, data = _longer_record(res, sweep, run_name)
    if rec is None:
        return None
    step = next((s for s in rec.get("strehl_per_step") or []
                 if isinstance(s, dict) and s.get("step") == rec.get("trained_length")), None)
    return None if step is None else {**step, "n_screens": data.get("n_screens")}


def _wrapped_text(step: Optional[dict]) -> str:
    """``"x % of the screens end wrapped ..."`` from a ``longer_episodes`` step record with
    :func:`~wavefront_rl.env.benchmark.wrapping_summary` fields; ``""`` without them."""
    if not step or not step.get("wrapped_screens") or step.get("strehl_wrapped_mean") is None:
        return ""
    other = step.get("strehl_unwrapped_mean")
    return (f"{100 * step['wrapped_screens']:.1f} % of the screens end wrapped (images of a nearly "
            f"corrected wavefront, whole waves hiding the rest; mean SR {step['strehl_wrapped_mean']:.3f}"
            + (f", the others {other:.3f})" if other is not None else ")"))


def _ref_10m(res: Results):
    v, run = res.final("reference")
    text = _v(v, run)
    # The benchmark is one draw of 100 screens: say how far its mean may sit from that of
    # the screen distribution (the verdict stays on the benchmark, the paper's measure).
    fresh = _fresh_screens(res, "reference")
    if fresh is not None and isinstance(fresh.get("screen_std"), float):
        from ..env.benchmark import BENCHMARK_SIZE

        text += (f"; on the {fresh['n_screens']} fresh screens of `longer_episodes`: "
                 f"{fresh['strehl']['mean']:.4f}; standard error of a {BENCHMARK_SIZE}-screen mean: "
                 f"{fresh['screen_std'] / BENCHMARK_SIZE ** 0.5:.4f}")
    return text, verdict(v > 0.99, f"{v - 0.99:+.4f} from 0.99",
                         _notes(run, paper_seeds=PAPER_REFERENCE_SEEDS))


def smoothed_drop(run: RunData, after: float = 2e6, window: int = 10) -> float:
    """The largest fall of a seed's curve (running mean over ``window`` updates) below its
    running maximum at steps >= ``after``: a collapse, not one noisy benchmark."""
    worst = 0.0
    for j in range(run.values.shape[1]):
        ok = ~np.isnan(run.values[:, j])
        x, y = run.steps[ok], run.values[ok, j]
        if len(y) < window:
            continue
        sm = np.convolve(y, np.ones(window) / window, mode="valid")
        xs = x[window - 1:]
        drop = np.maximum.accumulate(sm) - sm
        if np.any(xs >= after):
            worst = max(worst, float(drop[xs >= after].max()))
    return worst


def _no_lr_decay(res: Results):
    ref, ref_run = res.final("reference")
    run = res.need("no_lr_decay")
    text = (f"{'final' if run.complete else 'now'} {run.final():.4f} vs reference {ref:.4f}; "
            "largest fall below its maximum after "
            f"2 M: {smoothed_drop(run):.3f} (reference {smoothed_drop(ref_run):.3f}) ({run.describe()})")
    if not run.complete:
        raise NotRunYet(f"no_lr_decay still training, {msteps(run.steps_done)} of "
                        f"{msteps(run.total_steps)} steps", text)
    fin, drop = run.final(), smoothed_drop(run)
    ok = drop >= 0.10 or fin <= ref - 0.02
    how = [f"collapse: fall {drop:.3f}" if drop >= 0.10 else
           f"final {fin - ref:+.4f} from the reference, but no collapse (fall {drop:.3f} < 0.10)"] if ok else []
    return text, verdict(ok, f"final {fin - ref:+.4f} from the reference, fall {drop:.3f} < 0.10",
                         how + _notes(run))


def _finals(res: Results, names) -> dict:
    """``{name: (final, run)}`` of complete runs; :class:`NotRunYet` naming those missing."""
    out, missing = {}, []
    for name in names:
        try:
            out[name] = res.final(name)
        except NotRunYet as e:
            missing.append(e.reason)
    if missing:
        have = ", ".join(f"{n}: {v:.4f}" for n, (v, _) in out.items())
        raise NotRunYet("; ".join(missing), have or "-")
    return out


def _lengths_below_4(res: Results):
    f = _finals(res, ["episode_length_1", "episode_length_2", "episode_length_3", "reference"])
    ref = f["reference"][0]
    worse = {n: ref - f[f"episode_length_{n}"][0] for n in (1, 2, 3)}
    steps = lambda n: f"{n} step{'s' if n > 1 else ''}"
    text = ", ".join(f"{steps(n)}: {f[f'episode_length_{n}'][0]:.4f}" for n in (1, 2, 3)) + \
        f"; 4 steps: {ref:.4f} ({f['reference'][1].describe()} / {f['episode_length_1'][1].describe()})"
    # The claim's "instability", shown beside the verdict (which rests on the finals): the
    # largest fall of a seed's smoothed curve below its running maximum after 2 M steps.
    falls = {n: smoothed_drop(f[f"episode_length_{n}"][1]) for n in (1, 2, 3)}
    text += ("; largest fall below its maximum after 2 M: "
             + ", ".join(f"{steps(n)} {d:.3f}" for n, d in falls.items())
             + f", 4 steps {smoothed_drop(f['reference'][1]):.3f}")
    bad = [n for n, d in worse.items() if d < 0.01]
    return text, verdict(not bad, ", ".join(f"{n} steps only {worse[n]:+.4f} below 4" for n in bad),
                         _notes(*(r for _, r in f.values())))


def _lengths_above_4(res: Results):
    f = _finals(res, ["episode_length_5", "reference"])
    five, ref = f["episode_length_5"][0], f["reference"][0]
    d = five - ref
    return (f"5 steps: {_v(five, f['episode_length_5'][1])}; 4 steps: {ref:.4f}",
            verdict(abs(d) <= 0.01, f"5 steps {d:+.4f} from 4 steps",
                    _notes(*(r for _, r in f.values()))))


def _small_aberrations(res: Results):
    v, run = res.final("small_aberrations")
    return _v(v, run), verdict(v > TABLE_OK_SR, f"{v - TABLE_OK_SR:+.4f} from {TABLE_OK_SR}", _notes(run))


def _min_ok_length(row: dict) -> tuple[Optional[int], bool, str]:
    """``(smallest OK length, decided, status)`` of a table row
    (:func:`~wavefront_rl.reproduction.catalogue.table_boundary`: a longer episode taken to do no
    worse, as the paper's untested cells are)."""
    from .catalogue import table_boundary

    verdicts = {n: v for n, (_, v) in row["cells"].items() if v in ("OK", "X")}
    ours, status = table_boundary(verdicts, readers.TABLE_LENGTHS)
    return ours, status != "open", status


def _pv_rule(res: Results):
    from .catalogue import PV_TABLE_RMS_NM

    data = res.analysis("pv_table", "pv_wrappings")
    rows = [r for r in readers.pv_table(data, res.root, PV_TABLE_RMS_NM) if r["rms_nm"] <= 167.0]
    parts, pending, wrong = [], [], []
    tested = untested = 0
    for r in rows:
        ours, decided, status = _min_ok_length(r)
        rule = r["paper_min_length"]
        x_lengths = sorted(n for n, (_, v) in r["cells"].items() if v == "X")
        # the rule's own length failed: the row's answer is longer than the rule whatever its
        # open cells give (a longer episode taken to do no worse), so the rule is already wrong
        rule_failed = not decided and rule is not None and rule in x_lengths
        shown = (ours if ours is not None else '>10' if decided
                 else f">{max(x_lengths)} so far" if rule_failed else '?')
        parts.append(f"{r['rms_nm']:g} nm: {shown} (rule {rule if rule is not None else '?'}"
                     + (", not monotone in length" if status == "not monotone" else "") + ")")
        n_tested = sum(v in ("OK", "X") for _, v in r["cells"].values())
        tested, untested = tested + n_tested, untested + len(readers.TABLE_LENGTHS) - n_tested
        if rule_failed:
            wrong.append(f"{r['rms_nm']:g} nm: >{max(x_lengths)} vs {rule}")
        elif not decided or rule is None:
            pending.append(f"{r['rms_nm']:g} nm")
        elif ours != rule:
            wrong.append(f"{r['rms_nm']:g} nm: {ours or '>10'} vs {rule}")
    early = sum(len(r.get("stopped_early", {})) for r in rows)
    notes = ["1 seed per cell"] + ([f"{early} cell{'s' if early != 1 else ''} stopped once the "
                                     "verdict was clear (early_stop.py)"] if early else [])
    if untested and not pending:
        notes.append(f"{tested} cells tested, {untested} not: a longer episode taken to do no "
                     "worse, as the paper's N/T cells")
    if pending and wrong:  # one row against the rule decides the claim
        notes.append(f"still open: {', '.join(pending)}")
    text = "; ".join(parts) + f" ({'; '.join(notes)})"
    if pending and not wrong:
        raise NotRunYet(f"table cells missing at {', '.join(pending)}", text)
    return text, verdict(not wrong, "; ".join(wrong), notes)


def _first_reach(run: RunData, threshold: float) -> Optional[int]:
    x, mean, _, _ = run.band()
    hit = np.flatnonzero(mean >= threshold)
    return int(x[hit[0]]) if len(hit) else None


def _modes_10(res: Results):
    run = res.need("n_modes_10")
    first98 = _first_reach(run, 0.98)
    first = _first_reach(run, 0.99)
    text = (f"mean SR first >= 0.98 at {msteps(first98) if first98 else 'never'}, >= 0.99 at "
            f"{msteps(first) if first else 'never'}; final {run.final():.4f} ({run.describe()})")
    if first is not None and first <= 5e6:
        return text, verdict(True, "", _notes(run))
    if not run.complete and run.steps_done < 5e6:
        raise NotRunYet(f"n_modes_10 at {msteps(run.steps_done)} of {msteps(run.total_steps)} steps", text)
    return text, verdict(False, "0.99 not reached by 5 M", _notes(run))


def _steps_text(res: Results, sweep: str, run_name: str, at) -> str:
    """``"; run for N steps on K fresh screens (`longer_episodes`): x after step a, ..."`` for
    the steps ``at`` (and the last) of ``run_name``'s record, or ``""`` when it is not on disk."""
    rec, data = _longer_record(res, sweep, run_name)
    steps = _step_means(rec) if rec is not None else {}
    if not steps:
        return ""
    shown = sorted({k for k in at if k in steps} | {max(steps)})
    return (f"; run for {max(steps)} steps on {data.get('n_screens')} fresh screens (`longer_episodes`): "
            + ", ".join(f"{steps[k]:.4f} after step {k}" for k in shown))


def _modes_36(res: Results):
    v, run = res.final("n_modes_36")
    # Whether four corrections or the policy is what falls short: the same agents run for
    # longer on fresh screens (the verdict stays on the benchmark, the paper's measure).
    text = _v(v, run) + _steps_text(res, "n_modes", "n_modes_36", (4, 10))
    return text, verdict(v <= TABLE_OK_SR, f"{v:.4f} > {TABLE_OK_SR}: acceptable already", _notes(run))


#: The mean benchmark SR whose first crossing says how fast a 36-mode agent learns.
MODES_36_SPEED_SR = 0.8


def _modes_36_longer(res: Results):
    names = ["n_modes_36"] + [f"n_modes_36_length_{n}" for n in range(5, 11)]
    f = _finals(res, ["n_modes_36", "n_modes_36_length_10"])
    four, ten = f["n_modes_36"][0], f["n_modes_36_length_10"][0]
    others = []
    for n, name in zip(range(4, 11), names):
        run = res.run(name)
        if run is not None and run.complete:
            # "learn faster": when the mean first reaches 0.8, which the 4-step agent reaches
            # only late (the verdict stays on the final SR, the criterion set before the runs)
            first = _first_reach(run, MODES_36_SPEED_SR)
            others.append(f"{n}: {run.final():.4f} ({msteps(first) if first else 'never'})")
    d = ten - four
    # step for step: both agents given 10 steps, so that training, not the horizon, differs
    rec4, _ = _longer_record(res, "n_modes", "n_modes_36")
    rec10, _ = _longer_record(res, "n_modes", "n_modes_36_length_10")
    at10 = [_step_means(r).get(10) if r is not None else None for r in (rec4, rec10)]
    step_for_step = (f"; both run for 10 steps on fresh screens (`longer_episodes`): trained with 4 "
                     f"{at10[0]:.4f}, with 10 {at10[1]:.4f}" if None not in at10 else "")
    # the tail the mean hides: end states whose images look nearly corrected while whole waves remain
    wrapped = _wrapped_text(_fresh_screens(res, "n_modes_36_length_10", "n_modes"))
    step_for_step += f"; with 10 steps, {wrapped}" if wrapped else ""
    return (f"final SR by steps/episode (in brackets: steps to a mean SR of {MODES_36_SPEED_SR}) "
            + ", ".join(others) + f" ({f['n_modes_36'][1].describe()})"
            + step_for_step,
            verdict(d >= 0.02, f"10 steps {d:+.4f} from 4 steps", _notes(*(r for _, r in f.values()))))


def _wide_scale(res: Results):
    v, run = res.final("wide_action_scale")
    return _v(v, run), verdict(v >= 0.985, f"{v - 0.99:+.4f} from 0.99", _notes(run))


def _rms_agents(res: Results):
    """Per agent of the RMS analysis: ``(name, training RMS, {test RMS: stats}, run)``."""
    data = res.analysis("rms_generalisation", "rms_generalisation")
    out = []
    for name, s in readers.rms_generalisation_series(data).items():
        run = res.run(name)
        train = run.env("rms_nm") if run is not None else None
        train = train if isinstance(train, (int, float)) else s["train"]
        if not isinstance(train, (int, float)):
            raise Unreadable(f"rms_generalisation.json: no training RMS for {name}")
        out.append((name, float(train), dict(s["points"]), run))
    return out


def _at_train(points: dict, train: float):
    near = [x for x in points if abs(x - train) <= 1.0]
    return points[near[0]]["mean"] if near else None


def _rms_generalisation(res: Results, lower: bool):
    agents = _rms_agents(res)
    parts, bad, runs = [], [], []
    for name, train, points, run in agents:
        own = _at_train(points, train)
        if own is None:
            parts.append(f"{name}: not tested at its training RMS {train:.0f} nm")
            continue
        if run is not None:
            runs.append(run)
        tests = sorted(x for x in points if (x < train - 1.0 if lower else x > train + 1.0))
        if not tests:
            continue
        vals = ", ".join(f"{x:.0f} nm {points[x]['mean']:.3f}" for x in tests)
        parts.append(f"{name} (trained {train:.0f} nm: {own:.3f}): {vals}")
        for x in tests:
            d = points[x]["mean"] - own
            if (lower and d < -0.01) or (not lower and d > -0.05):
                bad.append(f"{name} at {x:.0f} nm {d:+.3f}")
    seeds = ", ".join(sorted({f"{r.name} {r.describe()}" for r in runs}))
    text = "; ".join(parts) + (f" [{seeds}]" if seeds else "")
    return text, verdict(not bad, "; ".join(bad), _notes(*runs))


def _snr_order(res: Results):
    names = [("snr_10", 10), ("snr_30", 30), ("reference", 100), ("snr_300", 300), ("snr_1000", 1000),
             ("snr_none", "no noise")]
    f = _finals(res, [n for n, _ in names])
    vals = [f[n][0] for n, _ in names]
    bad = [f"SNR {names[i + 1][1]} {vals[i + 1] - vals[i]:+.4f} from SNR {names[i][1]}"
           for i in range(len(vals) - 1) if vals[i + 1] < vals[i] - 0.005]
    text = ", ".join(f"{s}: {v:.4f}" for (_, s), v in zip(names, vals)) + f" ({f['snr_10'][1].describe()})"
    # A second measure beside the 100 benchmark screens: the same agents on 1000 fresh screens,
    # each at its own SNR and trained length (the verdict stays on the benchmark).
    fresh = [_fresh_screens(res, name, "snr") for name, _ in names]
    if all(r is not None and "mean" in (r.get("strehl") or {}) for r in fresh):
        text += (f"; on the {fresh[0]['n_screens']} fresh screens of `longer_episodes`, after the "
                 "trained number of steps: "
                 + ", ".join(f"{snr}: {r['strehl']['mean']:.4f}" for (_, snr), r in zip(names, fresh)))
    return text, verdict(not bad, "; ".join(bad), _notes(*(r for _, r in f.values())))


def _snr_10(res: Results):
    v, run = res.final("snr_10")
    return _v(v, run), verdict(abs(v - 0.8) <= 0.05, f"{v - 0.8:+.4f} from 0.8", _notes(run))


def _pixel_snr(res: Results):
    data = res.analysis("snr", "pixel_snr")
    stats = dict(readers.pixel_snr_stats(data))
    parts, bad = [], []
    for snr, paper in ((10.0, 4.0), (100.0, 43.0)):
        s = next((v for k, v in stats.items() if abs(k - snr) < 1e-6 * snr), None)
        if s is None:
            raise Unreadable(f"pixel_snr.json: no statistics at SNR {snr:g}")
        m = s.get("median", s.get("mean"))
        parts.append(f"SNR {snr:g}: {m:.3g}" + (f" (25-75 %: {s['p25']:.3g}-{s['p75']:.3g})"
                                                 if "p25" in s and "p75" in s else ""))
        if abs(m - paper) > 0.2 * paper:
            bad.append(f"SNR {snr:g}: {m:.3g} vs {paper:g} ({(m - paper) / paper:+.0%})")
    return "; ".join(parts) + " (median over screens, in-focus image)", verdict(not bad, "; ".join(bad))


def _crossover(res: Results):
    data = res.analysis("snr", "snr_generalisation", needs=("reference", "snr_10"))
    c = readers.crossover_snr(data)
    runs = [r for r in (res.run("reference"), res.run("snr_10")) if r is not None]
    if c is None:
        return "no crossover in the tested SNRs", verdict(False, "no crossover found", _notes(*runs))
    ok = 20 / 1.5 <= c <= 20 * 1.5
    return f"crossover at SNR {c:.3g}", verdict(ok, f"SNR {c:.3g} vs about 20", _notes(*runs))


def _limit(res: Results):
    data = res.analysis("uncontrolled_modes", "uncontrolled_limit")
    s = readers.limit_stats(data)
    m = s.get("median")
    if m is None:
        raise Unreadable("uncontrolled_limit.json: no median")
    text = f"median {m:.3f}" + (f", mean {s['mean']:.3f}" if "mean" in s else "") + \
        (f", 25-75 %: {s['p25']:.3f}-{s['p75']:.3f}" if "p25" in s and "p75" in s else "")
    # The limit is the SR of the 6 uncontrolled modes, so it is set by how the aberration
    # spectrum shares the RMS between orders: say that the screens match the paper's total.
    total = data.get("total_rms_nm")
    if isinstance(total, dict) and "mean" in total:
        text += (f"; these screens' 27-mode RMS: mean {total['mean']:.1f} nm (paper: about 135 nm); "
                 "the limit depends on the aberration exponent (docs/physics.md)")
    return text, verdict(abs(m - 0.72) <= 0.03, f"{m - 0.72:+.3f} from 0.72")


def _near_limit(res: Results):
    s = readers.limit_stats(res.analysis("uncontrolled_modes", "uncontrolled_limit"))
    limit = s.get("mean", s.get("median"))
    which = "mean" if "mean" in s else "median"
    v, run = res.final("uncontrolled_modes")
    d = v - limit
    text = f"{_v(v, run)} vs limit {which} {limit:.4f}"
    # Whether the distance is the policy or its four steps: the same agents run for longer on
    # fresh screens, against those screens' own limit (the verdict stays on the benchmark).
    rec, _ = _longer_record(res, "uncontrolled_modes", "uncontrolled_modes")
    n = rec.get("trained_length") if rec is not None else None
    limit_there = rec.get("limit_strehl") if rec is not None else None
    if n is not None and isinstance(limit_there, dict) and "mean" in limit_there:
        steps = _steps_text(res, "uncontrolled_modes", "uncontrolled_modes", (n,))
        if steps:
            text += f"{steps}, against those screens' limit mean {limit_there['mean']:.4f}"
    return text, verdict(d >= -0.03, f"{d:+.4f} from the limit", _notes(run))


#: The paper's claims of section 5, in its order. ``tolerance`` is what ``compute`` checks.
CLAIMS: list[Claim] = [
    Claim("ref_2M", "5.1", "The agent consistently reaches an average SR of about 0.9 on the benchmark "
          "after 2 M time steps (5 runs).", "about 0.9 at 2 M",
          "mean over seeds at 2 M within 0.05 of 0.9", _ref_2m),
    Claim("ref_10M", "5.1", "The SR eventually exceeds 0.99 near the end of training (10 M steps, 5 runs).",
          "> 0.99 at 10 M", "final mean > 0.99 (the paper's words: exceeds)", _ref_10m),
    Claim("no_lr_decay", "5.1", "Without the linear learning-rate decay, training becomes unstable after "
          "the first 2 M steps and often collapses (catastrophic forgetting).",
          "unstable after about 2 M",
          "a seed's curve (mean of 10 updates) falls >= 0.10 below its running maximum after 2 M, "
          "or the final mean is >= 0.02 below the reference's", _no_lr_decay),
    Claim("length_below_4", "5.2", "Episode lengths below 4 steps lead to more instability and a lower "
          "overall performance.", "lengths 1-3 worse than 4",
          "final mean of each of lengths 1, 2, 3 at least 0.01 below length 4's (the reference); "
          "the instability is shown, not judged",
          _lengths_below_4),
    Claim("length_above_4", "5.2", "Increasing the episode length beyond 4 steps only leads to marginal "
          "improvements.", "5 steps about as good as 4",
          "final mean of length 5 within 0.01 of length 4's", _lengths_above_4),
    Claim("small_aberrations", "5.2", "With small aberrations (50 nm, lambda/10, peak-to-valley below "
          "2 pi) the agent learns an effective strategy with 1 step per episode.",
          "effective with 1 step at 50 nm", f"final mean > {TABLE_OK_SR} (the table's OK)",
          _small_aberrations),
    Claim("pv_rule", "5.2 (table)", "Up to 167 nm RMS (lambda/3), the minimum episode length is about the "
          "maximum number of 2 pi wrappings of the peak-to-valley, plus one.",
          "min length = max wrappings + 1 up to 167 nm",
          f"at every table RMS <= 167 nm, the shortest length with final SR > {TABLE_OK_SR} equals the "
          "rule (exactly)", _pv_rule),
    Claim("modes_10", "5.3", "With 10 modes the SR exceeds 0.99 long before the end of training.",
          "> 0.99 well before 10 M", "mean over seeds reaches 0.99 by 5 M steps (half the training)",
          _modes_10),
    Claim("modes_36", "5.3", "With 36 modes (4 steps per episode), training is too slow to reach an "
          "acceptable performance after 10 M steps.", "not acceptable at 10 M",
          f"final mean <= {TABLE_OK_SR}", _modes_36),
    Claim("modes_36_longer", "5.3", "Longer episodes (4 to 10 steps) let the 36-mode agent learn faster "
          "and reach a higher SR by the end of training.", "10 steps better than 4 for 36 modes",
          "final mean at 10 steps per episode >= 0.02 above that at 4", _modes_36_longer),
    Claim("wide_scale", "5.4", "With the DM scale widened to cover lambda/3, the lambda/4 agent still "
          "reaches 0.99 on its benchmark.", "0.99 at 10 M", "final mean >= 0.985 (0.99 to two decimals)",
          _wide_scale),
    Claim("rms_lower", "5.4", "Agents generalise well to RMS values lower than their training one.",
          "good at lower RMS", "each agent's mean SR at every lower test RMS >= its SR at its training "
          "RMS - 0.01", lambda res: _rms_generalisation(res, lower=True)),
    Claim("rms_higher", "5.4", "Agents struggle to generalise beyond the RMS they were trained on.",
          "worse at higher RMS", "each agent's mean SR at every higher test RMS >= 0.05 below its SR at "
          "its training RMS", lambda res: _rms_generalisation(res, lower=False)),
    Claim("snr_order", "5.5", "The agent's performance gradually improves as the training SNR increases "
          "(10, 30, 100, 300, 1000, no noise).", "SR increasing with SNR",
          "final mean non-decreasing with the SNR (each within 0.005 of the previous or above)", _snr_order),
    Claim("snr_10", "5.5", "At SNR 10 the agent barely obtains an average SR of 0.8 by the end of "
          "training.", "about 0.8 at 10 M", "final mean within 0.05 of 0.8", _snr_10),
    Claim("pixel_snr", "5.5", "The typical maximum pixel SNR of the observations before correction is 4 "
          "at SNR 10 and 43 at SNR 100.", "4 (SNR 10), 43 (SNR 100)",
          "median within 20 % of each", _pixel_snr),
    Claim("crossover", "5.5", "The agent trained at SNR 100 outperforms the one trained at SNR 10 above "
          "SNR 20, and the other way round below.", "crossover near SNR 20",
          "crossover SNR within a factor 1.5 of 20 (13-30)", _crossover),
    Claim("limit", "5.6", "With the first 21 of 27 modes removed, the median benchmark SR (the limit) "
          "is 0.72.", "median 0.72", "median within 0.03 of 0.72", _limit),
    Claim("near_limit", "5.6", "Towards the end of training the agent almost reaches the average SR "
          "limit.", "almost the limit at 10 M", "final mean >= the limit's mean - 0.03", _near_limit),
]


# ------------------------------------------------------------------------------------------------
# Sections and their figures
# ------------------------------------------------------------------------------------------------


def _labels(sweep: str, relabel: Optional[dict] = None, skip=()) -> list:
    from .catalogue import SWEEPS

    relabel = relabel or {}
    return [(r.name, relabel.get(r.name, r.label or r.name)) for r in SWEEPS[sweep].runs
            if r.name not in skip]


def _figures_5_1(res, d):
    return [(lambda: plots.learning_curves(res.root, _labels("reference"), d / "5_1_reference.png",
                                "Reference (21 modes, lambda/4, SNR 100, 4 steps/episode)"),
             "Mean benchmark SR against steps, reference with and without the learning-rate decay "
             "(paper Fig. learningcurve).")]


def _figures_5_2(res, d):
    from .catalogue import PV_TABLE_RMS_NM

    curves = _labels("episode_length", {"reference": "4 steps/episode (reference)"},
                     skip=("small_aberrations",))
    pv_data = readers.read_analysis(res.root, "pv_table", "pv_wrappings", partial=True)[0]
    longer = readers.read_analysis(res.root, "episode_length", "longer_episodes", partial=True)[0]
    return [
        (lambda: plots.learning_curves(res.root, curves, d / "5_2_episode_length.png", "Episode length"),
         "Learning curves for episode lengths 1 to 5 (paper Fig. epsizes)."),
        (lambda: plots.learning_curves(res.root, [("small_aberrations", "50 nm RMS, 1 step/episode")],
                            d / "5_2_small_aberrations.png", "Small aberrations (lambda/10), 1 step per episode"),
         "Small aberrations with one step per episode."),
        (lambda: plots.pv_table_grid(pv_data, d / "5_2_pv_table.png", res.root, PV_TABLE_RMS_NM),
         "Episode length needed against the RMS (paper Table pv_epsize); outlined: the paper's rule."),
        (lambda: plots.per_step_curves(longer, d / "5_2_longer_episodes.png", LONGER_LABELS,
                                    "Episode-length agents run past their training length "
                                    "(ringed; dashed beyond)"),
         _longer_caption(longer)),
    ]


#: Labels of the ``longer_episodes`` runs where the sweep's own label would mislead.
LONGER_LABELS = {"reference": "4 steps/episode (reference)"}


def _longer_caption(data: Optional[dict]) -> str:
    """The ``longer_episodes`` figure's caption, with the SR of each agent at steps 3 to 5."""
    text = ("Beyond the paper: each episode-length agent run for "
            f"{(data or {}).get('n_steps', 'more')} steps on "
            f"{(data or {}).get('n_screens', 'fresh')} fresh screens (analysis `longer_episodes`). "
            "With gamma = 0 every step is the same task, so this separates how good a policy is from "
            "how many steps the end-of-episode score lets it use.")
    series = readers.longer_episode_series(data) if data else {}
    rows = []
    for name, s in series.items():
        at = dict(s["points"])
        rows.append(f"{LONGER_LABELS.get(name, s['label'])}: " + ", ".join(f"{at[k]:.4f}" for k in (3, 4, 5) if k in at))
    return text + (" Mean SR after steps 3, 4, 5: " + "; ".join(rows) + "." if rows else "")


def _figures_5_3(res, d):
    from .catalogue import SWEEPS

    runs = [(r.name, r.label) for r in SWEEPS["n_modes"].runs]
    modes = [(n, {"reference": "21 modes"}.get(n, lab)) for n, lab in runs
             if n in ("n_modes_10", "reference", "n_modes_36")]
    longer = [(n, lab) for n, lab in runs if n.startswith("n_modes_36")]
    per_step = readers.read_analysis(res.root, "n_modes", "longer_episodes", partial=True)[0]
    return [
        (lambda: plots.learning_curves(res.root, modes, d / "5_3_n_modes.png",
                                    "Number of modes (4 steps/episode)"),
         "Learning curves for 10, 21 and 36 modes (paper Fig. nmodes)."),
        (lambda: plots.learning_curves(res.root, longer, d / "5_3_36_modes_lengths.png",
                                    "36 modes, 4 to 10 steps/episode", ordered=True),
         "36 modes with longer episodes (paper Fig. 36modes)."),
        (lambda: plots.per_step_curves(per_step, d / "5_3_longer_episodes.png", {"reference": "21 modes"},
                                    "Agents of 5.3 run past their training length (ringed; dashed beyond)",
                                    only=("n_modes_10", "reference", "n_modes_36", "n_modes_36_length_10")),
         "Beyond the paper: the agents with 10, 21 and 36 modes (4 steps/episode) and with 36 modes "
         "and 10 steps/episode, run for "
         f"{(per_step or {}).get('n_steps', 'more')} steps on {(per_step or {}).get('n_screens', 'fresh')} "
         "fresh screens (analysis `longer_episodes`): whether an agent lacks training or only steps."),
    ]


def _figures_5_4(res, d):
    curves = _labels("rms_generalisation", {"wide_action_scale": "λ/4, DM scale covering λ/3",
                                            "rms_lambda6": "λ/6, DM scale covering λ/2",
                                            "rms_lambda3": "λ/3, DM scale covering λ/2"})
    curves += [("reference", "λ/4, reference DM scale")]
    rms = readers.read_analysis(res.root, "rms_generalisation", "rms_generalisation", partial=True)[0]
    return [
        (lambda: plots.learning_curves(res.root, curves, d / "5_4_training.png",
                                    "Training of the RMS-generalisation agents (each on its own RMS)"),
         "Learning curves of the three agents (each benchmark at its own RMS) and the reference."),
        (lambda: plots.sr_vs_rms(rms, d / "5_4_sr_vs_rms.png", res.root),
         "SR against the test RMS (paper Fig. rms)."),
    ]


def _figures_5_5(res, d):
    curves = _labels("snr", {"reference": "SNR 100 (reference)"}, skip=("snr_drawn",))
    pix = readers.read_analysis(res.root, "snr", "pixel_snr", partial=True)[0]
    gen = readers.read_analysis(res.root, "snr", "snr_generalisation", partial=True)[0]
    longer = readers.read_analysis(res.root, "snr", "longer_episodes", partial=True)[0]
    return [
        (lambda: plots.learning_curves(res.root, curves + [("snr_drawn", "SNR drawn in 10-1000 "
                                                                      "(benchmark at SNR 10)")],
                            d / "5_5_snr_training.png", "Training SNR (Strehl read before the noise)"),
         "Learning curves for training SNRs from 10 to no noise (paper Fig. snr_training), and of "
         "the agent trained with the SNR drawn per episode, whose benchmark is read at the lowest "
         "SNR of its range (10)."),
        (lambda: plots.observation_examples(pix, d / "5_5_observations.png"),
         "Observations of one screen at SNR 10, 30, 100, 300, 1000 (paper Fig. snr_examples)."),
        (lambda: plots.sr_vs_snr(gen, d / "5_5_sr_vs_snr.png"), _snr_test_caption(gen)),
        (lambda: plots.per_step_curves(longer, d / "5_5_longer_episodes.png",
                                    {"reference": "SNR 100 (reference)",
                                     "snr_drawn": "SNR drawn in 10-1000, tested at 10"},
                                    "Agents of 5.5 run for 8 steps at their own SNR (trained for 4, ringed)"),
         "Beyond the paper: each training-SNR agent run for "
         f"{(longer or {}).get('n_steps', 'more')} steps on {(longer or {}).get('n_screens', 'fresh')} "
         "fresh screens at its own SNR (analysis `longer_episodes`): whether more corrections make "
         "up for noisier images."),
    ]


def _snr_test_caption(data: Optional[dict]) -> str:
    """The SR-against-SNR figure's caption, with what the agent trained on drawn SNRs gives at
    each test SNR against the better of the two fixed-SNR agents there (the paper's future work)."""
    text = "SR against the test SNR for agents trained at SNR 100, 10 and drawn (paper Fig. snr_test)."
    try:
        series = readers.snr_generalisation_series(data) if data else {}
    except Unreadable:
        return text
    fixed = [series[n] for n in ("reference", "snr_10") if n in series]
    if not fixed:
        return text
    if "snr_drawn" not in series:
        return text + " The agent trained with the SNR drawn per episode is not on disk yet."
    best: dict = {}
    for s in fixed:
        for x, st in s["points"]:
            if "mean" in st:
                best[x] = max(best.get(x, -np.inf), st["mean"])
    rows = [f"SNR {x:g}: {st['mean']:.3f} ({st['mean'] - best[x]:+.3f})"
            for x, st in series["snr_drawn"]["points"] if x in best and "mean" in st and np.isfinite(x)]
    return (text + " Beyond the paper (its future work): the agent trained with the SNR drawn "
            "log-uniformly in 10-1000 per episode; its mean SR at each test SNR and, in brackets, its "
            "difference from the better of the two fixed-SNR agents at that SNR: " + "; ".join(rows) + ".")


def _figures_5_6(res, d):
    lim = readers.read_analysis(res.root, "uncontrolled_modes", "uncontrolled_limit", partial=True)[0]
    longer = readers.read_analysis(res.root, "uncontrolled_modes", "longer_episodes", partial=True)[0]
    return [(lambda: plots.uncontrolled_curve(res.root, lim, d / "5_6_uncontrolled_modes.png"),
             "Learning curve with 27 aberrated modes and 21 controlled, against the limit "
             "(paper Fig. more_modes)."),
            (lambda: plots.per_step_curves(longer, d / "5_6_longer_episodes.png",
                                        title="27 modes, 21 controlled: the trained agents run "
                                        "for 8 steps (trained for 4, ringed)"),
             "Beyond the paper: the agents of the learning curve above run for "
             f"{(longer or {}).get('n_steps', 'more')} steps on {(longer or {}).get('n_screens', 'fresh')} "
             "fresh screens (analysis `longer_episodes`), against the limit of the same screens.")]


#: ``(section, title, what was run, figures(res, figures_dir) -> [(draw() -> png | None, caption)])``.
SECTIONS = [
    ("5.1", "Reference experiment", "The control case, 5 seeds, and the same with a constant learning rate "
     "(sweep `reference`).", _figures_5_1),
    ("5.2", "Episode length", "Episode lengths 1 to 5 (sweep `episode_length`), 50 nm with one step, and the "
     "table of RMS against episode lengths 1 to 10, one seed per cell (sweep `pv_table`; a cell is OK when "
     f"its final mean SR exceeds {TABLE_OK_SR}).", _figures_5_2),
    ("5.3", "Scaling to higher order aberrations", "10, 21, 36 modes at 4 steps; 36 modes at 4 to 10 steps "
     "(sweep `n_modes`).", _figures_5_3),
    ("5.4", "Generalisation to higher or lower aberration levels", "Agents trained at lambda/4 (DM scale "
     "covering lambda/3), lambda/6 and lambda/3, tested at five RMS values (sweep `rms_generalisation`).",
     _figures_5_4),
    ("5.5", "Impact of noise level on performance", "Training SNRs 10 to no noise, an agent with the SNR "
     "drawn per episode, and tests over SNRs (sweep `snr`).", _figures_5_5),
    ("5.6", "Robustness to uncontrollable modes", "27 aberrated modes, 21 controlled (sweep "
     "`uncontrolled_modes`).", _figures_5_6),
]


# ------------------------------------------------------------------------------------------------
# The Markdown
# ------------------------------------------------------------------------------------------------


def _cell(text: str) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def _status(v: str) -> str:
    """``"reproduced"``, ``"not reproduced"`` or ``"not run yet"`` of a verdict."""
    return next(k for k in ("reproduced", "not run yet", "not reproduced") if v.startswith(k))


def _other_runs(res: Results) -> list:
    from .catalogue import SWEEPS

    known = {r.name for s in SWEEPS.values() for r in s.runs}
    out = []
    for d in sorted(p for p in res.root.iterdir() if p.is_dir()):
        if d.name in known or d.name == "sweeps" or not (d / "config.toml").is_file():
            continue
        run = res.run(d.name)
        if run is not None:
            out.append(run)
    return out


def build_report(results_dir, output_md, figures_dir=None) -> Path:
    """Write the reproduction report of ``results_dir`` to ``output_md`` (figures into
    ``figures_dir``, default ``figures/reproduction/`` next to it); returns its path."""
    root = Path(results_dir)
    if not root.is_dir():
        raise ConfigError(f"results folder {root} does not exist" if not root.exists()
                          else f"results folder {root} is not a directory")
    output_md = Path(output_md)
    if output_md.is_dir():
        raise ConfigError(f"--output {output_md} is a directory; give a .md file path")
    figures_dir = Path(figures_dir) if figures_dir is not None else output_md.parent / "figures" / "reproduction"
    try:
        figures_dir.mkdir(parents=True, exist_ok=True)
        output_md.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot write the report: {e.strerror or e}") from None

    res = Results(root)
    outcomes = {c.id: c.evaluate(res) for c in CLAIMS}
    counts = {k: sum(_status(v) == k for _, v in outcomes.values())
              for k in ("reproduced", "not reproduced", "not run yet")}

    def link(png: Path) -> str:
        return Path(os.path.relpath(png.resolve(), output_md.parent.resolve())).as_posix()

    lines = [
        "# Reproduction of the paper's results (section 5)",
        "",
        f"Generated by `wavefront-rl report {root}` from the runs and sweep analyses in `{root}/`. "
        "Numbers are the mean over seeds of the benchmark SR (100 fixed screens, deterministic policy) "
        "read in `metrics.csv` at the last row at or before the step named; \"final\" is the last row of "
        "a complete run. Each value says the seeds and steps it rests on; the paper used 5 seeds for "
        "the reference and 10 M steps per training.",
        "",
        f"**{counts['reproduced']} reproduced, {counts['not reproduced']} not reproduced, "
        f"{counts['not run yet']} not run yet** (of {len(CLAIMS)} claims).",
        "",
        "## Claims",
        "",
        "| § | claim (paper) | paper | ours | verdict | reproduced if |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for c in CLAIMS:
        ours, v = outcomes[c.id]
        lines.append(f"| {c.section} | {_cell(c.text)} | {_cell(c.paper)} | {_cell(ours)} | "
                     f"{_cell(v)} | {_cell(c.tolerance)} |")
    for section, title, what, figs in SECTIONS:
        lines += ["", f"## {section} {title}", "", what, ""]
        drawn = 0
        for draw, caption in figs(res, figures_dir):
            try:
                png = draw()
            except (ValueError, TypeError, KeyError, IndexError) as e:  # Unreadable included
                lines += [f"Figure not drawn ({caption}): {type(e).__name__}: {e}", ""]
                continue
            if png is not None:
                lines += [f"![{caption}]({link(png)})", "", f"*{caption}*", ""]
                drawn += 1
        if not drawn:
            lines += ["No figure yet: none of its runs or analyses is on disk.", ""]
        for c in CLAIMS:
            if c.section.split(" ")[0] == section:
                ours, v = outcomes[c.id]
                lines.append(f"- **{c.text}** (paper: {c.paper}). Ours: {ours}. **{v}** "
                             f"(reproduced if {c.tolerance}).")
    others = _other_runs(res)
    if others:
        lines += ["", "## Other runs in the results folder", "",
                  "| run | seeds, steps | final mean SR | changes from the reference |", "| --- | --- | --- | --- |"]
        ref_cfg = res.run("reference").config if res.run("reference") is not None else {}
        for run in others:
            diff = [f"{k}={v}" for k, v in run.config.get("env", {}).items()
                    if ref_cfg and ref_cfg.get("env", {}).get(k) != v]
            diff += [f"ppo.{k}={v}" for k, v in run.config.get("ppo", {}).items()
                     if ref_cfg and ref_cfg.get("ppo", {}).get(k) != v and k != "total_timesteps"]
            lines.append(f"| {run.name} | {run.describe()} | {run.final():.4f} | {_cell(', '.join(diff) or '-')} |")
    text = "\n".join(lines).rstrip() + "\n"
    try:
        output_md.write_text(text)
    except OSError as e:
        raise ConfigError(f"cannot write {output_md}: {e.strerror or e}") from None
    return output_md
