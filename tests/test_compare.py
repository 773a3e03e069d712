"""``wavefront-rl compare``: agents and baselines on the same screens, written as a table and plots."""

import csv
import json

import numpy as np
import pytest

from wavefront_rl.cli import main
from wavefront_rl.runs.rundir import load_run_config


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_compare_agent_and_estimators_on_the_same_screens(tiny_run, tmp_path):
    out = tmp_path / "cmp"
    args = ["compare", str(tiny_run), "--estimators", "linear,oracle", "--screens", "6",
            "--snr-sweep", "30,none", "--output", str(out), "--no-progress"]
    assert main(args) == 0
    for name in ("comparison.md", "comparison.csv", "comparison.json", "per_step.png", "snr_sweep.csv",
                 "snr_sweep.png"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(out / "comparison.csv")))
    assert [r["method"] for r in rows] == ["agent run (2 seeds)", "linear phase diversity",
                                           "oracle (perfect controllable modes)"]
    assert int(rows[0]["n_screens"]) == 12  # 2 seeds x 6 screens, pooled
    oracle = rows[2]
    assert float(oracle["sr_mean"]) == pytest.approx(1.0, abs=1e-5)  # quick config: every mode controlled
    result = json.loads((out / "comparison.json").read_text())
    per_step = result["per_step_mean_sr"]
    # the same screens for every method: the same Strehl before any correction
    starts = {round(v[0], 6) for v in per_step.values()}
    assert len(starts) == 1
    trained = load_run_config(tiny_run).env
    assert result["env"]["action_scale_nm"] == pytest.approx(trained.resolved_action_scale_nm)
    sweep = list(csv.DictReader(open(out / "snr_sweep.csv")))
    assert {r["snr"] for r in sweep} == {"30.0", "none"}
    assert any(r["method"].startswith("Cramer-Rao") for r in sweep)
    assert np.isfinite(float(result["cramer_rao_at_zero_residual"]["residual_nm"]))


def test_compare_bad_input_one_line_errors(tiny_run, tmp_path, capsys):
    for args, msg in ((["--estimators", "pd,magic"], "--estimators must be"),
                      (["--snr", "abc"], "--snr must be a number"),
                      (["--snr-sweep", "10,-3"], "--snr-sweep must be a number"),
                      (["--screens", "0"], "--screens must be"),
                      (["--pd-starts", "0"], "n_starts must be")):
        assert main(["compare", "--output", str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_compare_trains_again_a_cached_network_of_the_old_training(tmp_path, monkeypatch):
    # results/estimators/baselines/supervised_mlp: the reference environment, 10 M samples, trained on
    # first-step images before training_states existed; compare's default trains on closed-loop
    # states now, so the cached network is not reused for it
    import shutil
    from pathlib import Path

    legacy = Path(__file__).resolve().parents[1] / "results" / "estimators" / "baselines" / "supervised_mlp"
    out = tmp_path / "cmp"
    shutil.copytree(legacy, out / "supervised_mlp")

    class Trained(Exception):
        pass

    def train(env, config, progress=False):
        assert config.training_states == "mixed" and config.n_samples == 1024  # the default
        raise Trained

    monkeypatch.setattr("wavefront_rl.estimators.supervised.train_supervised", train)
    with pytest.raises(Trained):
        main(["compare", "--estimators", "supervised", "--screens", "2", "--no-progress",
              "--supervised-samples", "1024", "--output", str(out)])


def test_compare_refuses_runs_of_different_observation_shapes_before_any_work(tiny_run, tmp_path,
                                                                              capsys):
    """The quick run (3 modes) beside the committed reference (64 px detector): this gave a
    39-93 line flax traceback and left an empty output folder."""
    from pathlib import Path

    reference = Path(__file__).resolve().parents[1] / "results" / "reference"
    out = tmp_path / "cmp"
    assert main(["compare", str(tiny_run), str(reference), "--estimators", "oracle",
                 "--screens", "2", "--output", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"run {reference} takes observations of" in err and "same detector and mirror" in err
    assert not out.exists()
