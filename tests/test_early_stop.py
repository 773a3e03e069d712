"""Early stopping of sweep runs whose verdict is clear (runs/early_stop.py, the rule of reproduction/catalogue.py)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wavefront_rl.reproduction import catalogue, plots, readers
from wavefront_rl.reproduction.catalogue import LATER_GAIN
from wavefront_rl.runs import rundir, trainer
from wavefront_rl.runs import sweep as sweep_engine
from wavefront_rl.runs.early_stop import EarlyStopRule, curve, read_decision

RESULTS = Path(__file__).resolve().parents[1] / "results"
#: The complete 10 M-step runs with the decaying learning rate the rule is measured on.
RULE_RUNS = ("reference", "n_modes_10", "wide_action_scale", "rms_lambda6", "rms_lambda3",
             "uncontrolled_modes")


def _seed_curves(name):
    """``[(timesteps, SR)]`` per seed of a committed run."""
    by_seed = {}
    for r in rundir.read_metrics(RESULTS / name):
        by_seed.setdefault(int(r["seed"]), []).append((int(r["timesteps"]), float(r["bench_strehl_mean"])))
    out = []
    for rows in by_seed.values():
        rows.sort()
        out.append((np.array([t for t, _ in rows], float), np.array([v for _, v in rows], float)))
    return out


def measured_later_gain(window=3, chunk=1_000_000):
    """``{steps: G}``: the largest final SR minus the ``window``-update average at a point in
    ``[steps, steps + chunk)``, over every seed of :data:`RULE_RUNS` (how LATER_GAIN was made)."""
    gains = {}
    for name in RULE_RUNS:
        for ts, sr in _seed_curves(name):
            avg = np.array([sr[max(0, i - window + 1):i + 1].mean() for i in range(len(sr))])
            for s, _ in LATER_GAIN:
                m = (ts >= s) & (ts < s + chunk)
                if m.any():
                    gains[s] = max(gains.get(s, -1.0), float((sr[-1] - avg[m]).max()))
    return gains


def test_rule_decides_ok_x_and_waits():
    rule = catalogue.PV_TABLE_EARLY_STOP
    ts = np.arange(1, 401) * 8000.0  # 3.2 M steps
    assert rule.decide(ts[:200], np.full(200, 0.99)) is None  # before 2 M: nothing is decided
    ok = rule.decide(ts[:260], np.full(260, 0.975))
    assert ok["verdict"] == "OK" and ok["timesteps"] == 2_080_000
    assert rule.decide(ts[:260], np.full(260, 0.96)) is None  # above 0.95, not yet clear
    # at 3.2 M the X line is 0.95 - 2 * 0.135 = 0.68
    assert rule.x_below(3_200_000) == pytest.approx(0.68)
    x = rule.decide(ts, np.full(400, 0.6))
    assert x["verdict"] == "X" and x["x_below"] == pytest.approx(0.68)
    assert rule.decide(ts, np.full(400, 0.7)) is None
    # the average of the last 3 updates decides, not the last one alone
    sr = np.full(400, 0.975)
    sr[-1] = 0.94
    assert rule.decide(ts, sr) is None
    assert rule.x_below(9_500_000) == pytest.approx(0.92)  # the margin's floor, not 2 * 0.004
    assert rule.next_check(2_080_000) == 3_000_000 and rule.next_check(0) == 1_000_000


@pytest.mark.parametrize("kwargs, match", [
    ({"threshold": 1.5}, "threshold must be in"),
    ({"ok_strehl": 0.9}, r"ok_strehl must be in \[threshold, 1\]"),
    ({"chunk_steps": 0}, "chunk_steps"),
    ({"safety": -1.0}, "safety and min_margin must be"),
    ({"min_margin": -0.1}, "safety and min_margin must be"),
    ({"later_gain": ((2, 0.1), (1, 0.1))}, "increasing steps"),
])
def test_rule_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EarlyStopRule(**kwargs)


def test_later_gain_table_covers_the_committed_runs():
    measured = measured_later_gain()
    assert set(measured) == {s for s, _ in LATER_GAIN}
    for s, g in LATER_GAIN:
        # the table is what the runs give, to its 3 decimals, never below it
        assert g >= measured[s] - 5e-4 and g - measured[s] < 0.002, (s, g, measured[s])


def test_rule_decides_no_committed_run_wrongly():
    """At every check (each 1 M steps) of every seed curve of the rule's runs and of the
    constant-learning-rate run, a decision agrees with the final SR's verdict."""
    rule = catalogue.PV_TABLE_EARLY_STOP
    decided = {"OK": 0, "X": 0}
    for name in RULE_RUNS + ("no_lr_decay",):
        for ts, sr in _seed_curves(name):
            final_ok = sr[-1] > rule.threshold
            for check in range(1_000_000, 10_000_000, 1_000_000):
                n = int(np.searchsorted(ts, check, side="right"))
                d = rule.decide(ts[:n], sr[:n])
                if d is not None:
                    decided[d["verdict"]] += 1
                    assert (d["verdict"] == "OK") == final_ok, (name, check, d, sr[-1])
    assert decided["OK"] > 10 and decided["X"] > 10  # the rule does decide


def _early_sweep():
    extra = ("n_modes=3", "n_actuators=3") + catalogue.QUICK_PPO  # 32 steps per update
    rule = EarlyStopRule(threshold=0.5, ok_strehl=0.9, min_steps=0, later_gain=(), chunk_steps=32)
    return sweep_engine.Sweep("tiny_early", "test", "a run that is clear at once and one that is not", (
        sweep_engine.SweepRun("easy", extra + ("rms_nm=5.0",), (0,), 64, "quick"),
        sweep_engine.SweepRun("hard", extra + ("rms_nm=125.0",), (0,), 64, "quick"),
    ), early_stop=rule)


@pytest.mark.slow  # three small trainings in chunks: about half a minute of CPU
def test_sweep_stops_runs_whose_verdict_is_clear(tmp_path, monkeypatch, capsys):
    sweep = _early_sweep()
    trained = []
    real = trainer.train_runs
    monkeypatch.setattr(trainer, "train_runs", lambda runs, **kw: trained.append(
        ([d.name for _, d in runs], kw.get("stop_at_timesteps"))) or real(runs, **kw))
    planned = sweep_engine.run_sweep(sweep, tmp_path, progress=False)
    # both train to the first check (32 steps = 1 update); "easy" is then clear, "hard" goes on alone
    assert trained == [(["easy", "hard"], 32), (["hard"], 64)]
    status = {p.run.name: (p.status, p.update) for p in planned}
    assert status == {"easy": ("decided", 1), "hard": ("complete", 2)}
    decision = read_decision(tmp_path / "easy")
    ts, sr = curve(tmp_path / "easy")
    assert decision["verdict"] == "OK" and decision["timesteps"] == 32
    assert decision["strehl_avg"] == pytest.approx(sr[-1]) and sr[-1] >= 0.9
    assert read_decision(tmp_path / "hard") is None
    assert [int(r["update"]) for r in rundir.read_metrics(tmp_path / "hard")] == [1, 2]
    # a second pass trains nothing; without the rule the decided run resumes to its end
    trained.clear()
    sweep_engine.run_sweep(sweep, tmp_path, progress=False)
    assert trained == []
    planned = sweep_engine.run_sweep(sweep, tmp_path, progress=False, early_stop=False)
    assert trained == [(["easy"], None)]
    assert {p.status for p in planned} == {"complete"}
    assert [int(r["update"]) for r in rundir.read_metrics(tmp_path / "easy")] == [1, 2]
    assert "was stopped early and has no checkpoint" not in capsys.readouterr().err
    # a decided run as committed (no checkpoint): --no-early-stop says it starts over, and does
    (tmp_path / "easy" / "checkpoint.json").unlink()
    (tmp_path / "easy" / "checkpoint.msgpack").unlink()
    summary = json.loads((tmp_path / "easy" / "summary.json").read_text())
    (tmp_path / "easy" / "summary.json").write_text(json.dumps({**summary, "complete": False, "updates": 1}))
    trained.clear()
    sweep_engine.run_sweep(sweep, tmp_path, progress=False, early_stop=False)
    assert "easy was stopped early and has no checkpoint; --no-early-stop trains it again from " \
        "update 0" in capsys.readouterr().err
    assert trained == [(["easy"], None)]
    assert [int(r["update"]) for r in rundir.read_metrics(tmp_path / "easy")] == [1, 2]


def test_episode_length_table_reads_early_verdicts(tiny_run, tmp_path):
    """A cell stopped early shows its recorded verdict and SR, and where it stopped."""
    cell = tmp_path / "pv_rms35_length2"
    shutil.copytree(tiny_run, cell)
    summary = json.loads((cell / "summary.json").read_text())
    (cell / "summary.json").write_text(json.dumps({**summary, "complete": False}))
    metrics = (cell / "metrics.csv").read_text()
    head, *rows = metrics.splitlines(keepends=True)  # stopped after its first update
    (cell / "metrics.csv").write_text(head + "".join(r for r in rows if r.split(",")[0] == "1"))
    (cell / "early_stop.json").write_text(json.dumps(
        {"verdict": "OK", "timesteps": 3_000_000, "strehl_avg": 0.981}))
    (row,) = readers.pv_table(None, tmp_path, rms_values=(35.0,))
    assert row["cells"] == {2: (0.981, "OK")} and row["stopped_early"] == {2: 3_000_000}
    assert plots.pv_table_grid(None, tmp_path / "grid.png", tmp_path, (35.0,)).is_file()
    assert catalogue.cell_verdict(cell) == "OK"
    # a decided cell trained on to its end (--no-early-stop) is judged on its end, not the verdict
    (cell / "summary.json").write_text(json.dumps(summary))
    (cell / "metrics.csv").write_text(metrics)
    (row,) = readers.pv_table(None, tmp_path, rms_values=(35.0,))
    sr, verdict = row["cells"][2]
    assert verdict == "X" and sr < 0.95  # the tiny run's end, far below the recorded 0.981
    assert row["stopped_early"] == {}
    assert catalogue.cell_verdict(cell) == "X"


@pytest.mark.parametrize("verdicts, rule, boundary, status, train", [
    ({}, 3, None, "open", {2, 3}),                       # nothing known: the rule's length and below
    ({}, 1, None, "open", {1}),
    ({2: "X"}, 3, None, "open", {3}),                    # 3 still training stays wanted
    ({2: "X", 3: "OK"}, 3, 3, "found", set()),           # the rule holds
    ({2: "OK", 3: "OK"}, 3, None, "open", {1}),          # OK below the rule: look further down
    ({1: "OK"}, 1, 1, "found", set()),
    ({2: "X", 3: "X"}, 3, None, "open", {4}),            # X at the rule: look further up
    ({9: "X", 10: "X"}, 10, None, "none", set()),        # nothing up to 10 works
    ({2: "OK", 3: "X"}, 3, 2, "not monotone", set()),    # a longer episode failed: stop, report it
])
def test_table_boundary_search(verdicts, rule, boundary, status, train):
    assert catalogue.table_boundary(verdicts) == (boundary, status)
    assert catalogue.boundary_lengths(verdicts, rule) == train


def test_rule_lengths_match_the_committed_wrappings():
    data = json.loads((RESULTS / "sweeps" / "pv_table" / "pv_wrappings.json").read_text())
    assert data["n_screens"] == 1_000_000
    rule = {r["rms_nm"]: r["min_episode_length_paper_rule"] for r in data["per_rms"]}
    assert tuple(rule[r] for r in catalogue.PV_TABLE_RMS_NM) == catalogue.PV_TABLE_RULE_LENGTHS


def _fake_cell(root, rms, n, verdict):
    d = root / catalogue.pv_cell_name(rms, n)
    d.mkdir()
    (d / "early_stop.json").write_text(json.dumps({"verdict": verdict, "timesteps": 3_000_000,
                                                   "strehl_avg": 0.98 if verdict == "OK" else 0.3}))


def test_pv_table_selects_the_boundary_cells_first(tmp_path):
    names = catalogue.pv_cells_to_train(tmp_path)
    assert names == {catalogue.pv_cell_name(r, n) for r, rule in
                     zip(catalogue.PV_TABLE_RMS_NM, catalogue.PV_TABLE_RULE_LENGTHS)
                     for n in (rule - 1, rule) if n >= 1}
    assert len(names) == 9
    # the 115 nm row: 2 is X and 3 is OK, the row is decided; 75 nm: 1 is OK, so 1 is the answer
    _fake_cell(tmp_path, 115.0, 2, "X")
    _fake_cell(tmp_path, 115.0, 3, "OK")
    _fake_cell(tmp_path, 75.0, 1, "OK")
    after = catalogue.pv_cells_to_train(tmp_path)
    assert not any(n.startswith(("pv_rms115_", "pv_rms75_")) for n in after)
    assert catalogue.pv_cell_name(155.0, 4) in after and len(after) == 5
    # the plan trains the selected cells and lists the others as waiting (--all-runs: every cell)
    sweep = catalogue.get_sweep("pv_table")
    planned, programs = sweep_engine.plan(sweep, tmp_path / "empty")
    assert sum(len(p) for p in programs) == 9
    assert sum(p.status == "waiting" for p in planned) == 41
    planned, programs = sweep_engine.plan(sweep, tmp_path / "empty", all_runs=True)
    assert sum(len(p) for p in programs) == 50


def test_interrupted_sweep_stops_instead_of_training_on(tmp_path, monkeypatch):
    """A SIGTERM or Ctrl-C inside a chunk ends the sweep with SweepInterrupted (the command
    line exits 130); it does not go on to the next chunk."""
    from wavefront_rl.runs import executors

    calls = []

    def interrupted(programs, **kw):
        calls.append(kw["stop_at_steps"])
        return [[{"interrupted": True} for _ in prog] for prog in programs]

    monkeypatch.setattr(executors, "run_programs", interrupted)
    with pytest.raises(sweep_engine.SweepInterrupted, match="run it again to resume"):
        sweep_engine.run_sweep(_early_sweep(), tmp_path, progress=False)
    assert calls == [[32]]
    planned, _ = sweep_engine.plan(_early_sweep(), tmp_path)
    assert {p.status for p in planned} == {"new"}


def test_rule_judges_the_fraction_of_the_fitting_limit_on_the_committed_mirror_runs():
    """The dm_scaling rule reads ``bench_strehl_fraction_of_limit_mean`` where a run has it (the
    actuator mirror) and the SR where it has no limit (the ideal mirror, limit 1): the 8 x 8
    modal run (0.75 of its limit at 300 k steps) is not decided, a bad metric name is refused."""
    from wavefront_rl.runs.early_stop import FRACTION_OF_LIMIT
    from wavefront_rl.studies.dm_scaling import EARLY_STOP

    ts, frac = curve(RESULTS / "agents" / "naf_dm8_modes40", FRACTION_OF_LIMIT)
    _, sr = curve(RESULTS / "agents" / "naf_dm8_modes40")
    assert len(ts) == 30 and 0.74 < frac[-1] < 0.76 and np.all(frac > sr)
    assert EARLY_STOP.decide(ts, frac) is None
    ok = EARLY_STOP.decide(ts, np.full(len(ts), 0.96))
    assert ok["verdict"] == "OK" and ok["metric"] == FRACTION_OF_LIMIT
    ts_z, frac_z = curve(RESULTS / "agents" / "naf_1M", FRACTION_OF_LIMIT)
    np.testing.assert_array_equal(frac_z, curve(RESULTS / "agents" / "naf_1M")[1])
    with pytest.raises(ValueError, match="metric must be a column of"):
        curve(RESULTS / "agents" / "naf_1M", "bench_nothing")
