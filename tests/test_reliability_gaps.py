"""The reliability gaps a careful user found (issue 29), each with the case that showed it.

The signal cases, with a real process and a real signal, are in ``test_signals.py``.
"""

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from wavefront_rl.cli import main
from wavefront_rl.runs.config import ConfigError, read_config_file, resolve

RESULTS = Path(__file__).resolve().parents[1] / "results"


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    lines = [line for line in err.splitlines() if line.startswith("wavefront-rl: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# -- 2. an interrupted sweep says so in its exit status --------------------------------------


def test_interrupted_sweep_exits_130(tmp_path, monkeypatch):
    from wavefront_rl.runs import executors

    monkeypatch.setattr(executors, "run_programs", lambda programs, **kw: [
        [{"interrupted": True} for _ in prog] for prog in programs])
    assert main(["sweep", "uncontrolled_modes", "--quick", "--output", str(tmp_path),
                 "--no-progress"]) == 130


# -- 3. every output location is checked before any work --------------------------------------


def test_compare_refuses_an_unwritable_output_before_evaluating(tmp_path, capsys, monkeypatch):
    from wavefront_rl.runs import compare as compare_mod

    def never(*a, **k):
        raise AssertionError("the evaluation ran before the output was checked")

    monkeypatch.setattr(compare_mod, "evaluate_method", never)
    monkeypatch.setattr("wavefront_rl.estimators.supervised.train_supervised", never)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for estimators in ("oracle", "supervised"):
        assert main(["compare", "--estimators", estimators, "--screens", "2", "--no-progress",
                     "--output", str(blocker / "comparison")]) == 2
        assert "cannot create the output folder" in _error_line(capsys)


def test_bad_compare_inputs_leave_no_output_folder(tmp_path, capsys):
    not_a_run = tmp_path / "not_a_run"
    not_a_run.mkdir()
    for args in (["--snr", "inf"], [str(tmp_path / "missing_run")], [str(not_a_run)]):
        out = tmp_path / "out"
        assert main(["compare", *args, "--estimators", "oracle", "--screens", "2",
                     "--output", str(out), "--no-progress"]) == 2
        _error_line(capsys)
        assert not out.exists(), args


@pytest.mark.slow  # trains a tiny supervised network: about 20 s
def test_compare_reuses_its_cached_supervised_network(tmp_path, monkeypatch, capsys):
    args = ["compare", "--estimators", "supervised", "--screens", "2",
            "--supervised-samples", "1024", "--output", str(tmp_path / "cmp"), "--no-progress"]
    assert main(args) == 0
    assert (tmp_path / "cmp" / "supervised_mlp" / "estimator.json").is_file()

    def never(*a, **k):
        raise AssertionError("the cached network was trained again")

    monkeypatch.setattr("wavefront_rl.estimators.supervised.train_supervised", never)
    capsys.readouterr()
    assert main(args) == 0
    assert "reusing" in capsys.readouterr().out


# -- 4. memory estimated from the configuration; a failed first try does not block a retry ----


def test_a_replay_buffer_that_cannot_fit_is_refused_before_anything_is_made(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--agent", "naf", "--config", "quick", "--set", "buffer_size=1000000000",
                 "--total-steps", "20000", "--output", str(out), "--no-progress"]) == 2
    line = _error_line(capsys)
    assert "lower buffer_size" in line and "GB" in line
    assert not out.exists()


def test_memory_estimate_names_the_parameter_to_lower():
    from wavefront_rl import agents
    from wavefront_rl.runs.memory import check_memory

    cfg = resolve(read_config_file("quick"), ["buffer_size=1000000"], agent="naf")
    check_memory(agents.get("naf"), [cfg.env], cfg.algo, available=10**11)  # fits in 100 GB
    with pytest.raises(ConfigError, match="lower buffer_size"):
        check_memory(agents.get("naf"), [cfg.env] * 3, cfg.algo, available=10**9)
    ppo = resolve(read_config_file("quick"), ["num_envs=100000", "num_steps=100"], total_steps=10**7)
    with pytest.raises(ConfigError, match="lower num_envs or num_steps"):
        check_memory(agents.get("ppo"), [ppo.env], ppo.algo, available=10**9)


def test_a_run_that_never_completed_an_update_does_not_block_a_retry(tmp_path, capsys):
    from wavefront_rl.runs.rundir import prepare_run_dir

    first = resolve(read_config_file("quick"), ["buffer_size=900000"], agent="naf")
    second = resolve(read_config_file("quick"), ["buffer_size=90000"], agent="naf")
    out = tmp_path / "run"
    prepare_run_dir(out, first)  # as a run killed in its first update leaves it
    (out / "metrics.csv").write_text("update,seed,timesteps\n")
    prepare_run_dir(out, second)
    assert (out / "config.toml").read_text() == second.to_toml()
    assert not (out / "metrics.csv").exists()
    assert "never completed an update" in capsys.readouterr().err


def test_a_run_with_updates_is_still_protected(tiny_run, tmp_path):
    from wavefront_rl.runs.rundir import load_run_config, prepare_run_dir

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    other = load_run_config(run)
    other = resolve(read_config_file(str(run / "config.toml")), ["snr=30.0"])
    with pytest.raises(ConfigError, match="different run"):
        prepare_run_dir(run, other)


# -- 5. a minibatch larger than the buffer is refused, a short warm-up is warned about --------


def test_minibatch_larger_than_the_buffer_is_refused():
    with pytest.raises(ConfigError, match="minibatch_size must be an integer in \\[1, buffer_size = 100\\]"):
        resolve(read_config_file("quick"), ["buffer_size=100", "minibatch_size=100000",
                                            "learning_starts=0", "num_envs=100"], agent="td3")


def test_learning_starts_below_the_minibatch_is_warned_about():
    with pytest.warns(UserWarning, match="learning_starts = 100 is below minibatch_size = 256"):
        resolve(read_config_file("quick"), ["buffer_size=1000", "learning_starts=100"], agent="td3")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resolve(read_config_file("quick"), ["learning_starts=2000"], agent="td3")


# -- 6. --address without the ray executor -------------------------------------------------


def test_address_without_the_ray_executor_is_an_error(tmp_path, capsys):
    from wavefront_rl.runs.executors import run_programs

    assert main(["sweep", "snr", "--quick", "--address", "ray://head:10001",
                 "--output", str(tmp_path)]) == 2
    assert "--executor ray" in _error_line(capsys)
    assert not any(tmp_path.iterdir())
    with pytest.raises(ConfigError, match="add --executor ray"):
        run_programs([], executor="local", address="ray://head:10001")


# -- 7. damaged policy and checkpoint files are detected, not scored --------------------------


def _damage(path: Path, n_bytes: int = 2000):
    data = bytearray(path.read_bytes())
    start = len(data) // 3
    for i in range(start, min(start + n_bytes, len(data))):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


def test_a_damaged_policy_file_is_refused(tiny_run, tmp_path, capsys):
    from wavefront_rl.runs.policy import load_policies

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (run / "checkpoint.msgpack").unlink()
    (run / "checkpoint.json").unlink()
    assert len(load_policies(run)) == 2
    _damage(run / "policy.msgpack")
    with pytest.raises(ConfigError, match="policy.msgpack is corrupt: its SHA-256 differs"):
        load_policies(run)
    assert main(["evaluate", str(run), "--screens", "2"]) == 2
    assert "SHA-256" in _error_line(capsys)


def test_a_damaged_checkpoint_is_refused_on_resume(tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    _damage(run / "checkpoint.msgpack")
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    assert "checkpoint.msgpack is corrupt: its SHA-256 differs" in _error_line(capsys)


def test_committed_policies_have_checksums_that_match():
    from wavefront_rl.runs.checkpoint import sha256_of

    policies = sorted(RESULTS.rglob("policy.msgpack"))
    assert len(policies) > 40
    for p in policies:
        recorded = (p.parent / "policy.sha256").read_text().split()[0]
        assert recorded == sha256_of(p.read_bytes()), p


# -- 8. a run whose metrics contradict its summary is flagged, not judged ---------------------


@pytest.mark.parametrize("keep_rows", [100, 0])
def test_report_flags_a_run_with_cut_metrics_as_damaged(tmp_path, keep_rows):
    from wavefront_rl.reproduction.report import CLAIMS, Results

    results = tmp_path / "results"
    shutil.copytree(RESULTS / "reference", results / "reference")
    metrics = results / "reference" / "metrics.csv"
    lines = metrics.read_text().splitlines(keepends=True)
    metrics.write_text("".join(lines[:1 + keep_rows]))
    claim = next(c for c in CLAIMS if c.id == "ref_10M")
    ours, verdict = claim.evaluate(Results(results))
    assert verdict.startswith("not run yet (damaged run: reference is damaged: metrics.csv has")
    assert "reproduced" not in verdict and ours == "-"


def test_run_damage_reads_the_committed_runs_as_whole():
    from wavefront_rl.runs.rundir import run_damage

    runs = [d.parent for d in RESULTS.rglob("summary.json")]
    assert len(runs) > 40
    assert [str(d) for d in runs if run_damage(d) is not None] == []


# -- 9. small: named shape errors ------------------------------------------------------------


def test_act_batch_with_a_wrong_observation_width_names_the_shape(tiny_run):
    from wavefront_rl.runs.policy import load_policy

    policy = load_policy(tiny_run)
    size = policy.env_params.observation_size
    assert policy.act_batch(np.zeros((3, size))).shape == (3, policy.env_params.n_actuators)
    with pytest.raises(ValueError, match=f"obs must have shape \\(n, {size}\\)"):
        policy.act_batch(np.zeros((3, size - 1)))
    with pytest.raises(ValueError, match="obs must have shape"):
        policy.act_batch(np.zeros(size))


def test_policy_file_holds_only_what_acting_needs(tiny_run):
    import flax.serialization

    raw = flax.serialization.msgpack_restore((tiny_run / "policy.msgpack").read_bytes())
    assert set(raw["params"]) == {"actor", "log_std"}
    leaves = [np.asarray(x) for x in __import__("jax").tree.leaves(raw["params"])]
    assert all(x.dtype == np.float32 for x in leaves)


# -- issue 34: what a new user still found ------------------------------------------------------


def test_a_policy_without_its_checksum_is_refused(tiny_run, tmp_path, capsys):
    """Deleting policy.sha256 used to turn the check off: a damaged actor then loaded and
    evaluated with rc 0."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (run / "checkpoint.msgpack").unlink()
    (run / "checkpoint.json").unlink()
    (run / "policy.sha256").unlink()
    _damage(run / "policy.msgpack", n_bytes=200)
    assert main(["evaluate", str(run), "--screens", "2"]) == 2
    line = _error_line(capsys)
    assert "policy.sha256 is missing" in line and "sha256sum policy.msgpack" in line


def _reference_with_rows(tmp_path, edit) -> str:
    """The ref_10M claim's verdict on a copy of the committed reference run whose metrics.csv
    rows (header apart) went through ``edit``."""
    from wavefront_rl.reproduction.report import CLAIMS, Results

    results = tmp_path / "results"
    shutil.copytree(RESULTS / "reference", results / "reference")
    metrics = results / "reference" / "metrics.csv"
    lines = metrics.read_text().splitlines(keepends=True)
    metrics.write_text(lines[0] + "".join(edit(lines[1:])))
    claim = next(c for c in CLAIMS if c.id == "ref_10M")
    return claim.evaluate(Results(results))[1]


def test_report_flags_metrics_with_updates_missing_from_the_middle(tmp_path):
    """101 updates cut from the middle: the report said "0.8936 at 2 M ... reproduced"."""
    def cut(rows):
        return [r for r in rows if not 200 <= int(r.split(",")[0]) <= 300]

    verdict = _reference_with_rows(tmp_path, cut)
    assert verdict.startswith("not run yet (damaged run: reference is damaged: metrics.csv lacks "
                              "updates 200-300 of seed 0"), verdict


@pytest.mark.parametrize("edit", ["repeat", "swap"])
def test_report_flags_metrics_with_repeated_or_out_of_order_updates(tmp_path, edit):
    def change(rows):
        if edit == "repeat":
            return rows[:500] + rows[400:]
        return rows[:400] + rows[450:500] + rows[400:450] + rows[500:]

    verdict = _reference_with_rows(tmp_path, change)
    assert "(rows repeated or out of order)" in verdict and "reproduced" not in verdict, verdict


def test_a_run_directory_trains_in_one_process_at_a_time(tiny_run, tmp_path, capsys):
    """Two `train --resume` of one folder at once both exited 0, their rows interleaved."""
    import fcntl
    import os

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    fd = os.open(run / "train.lock", os.O_RDWR | os.O_CREAT)
    try:
        os.write(fd, b"4242\n")
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another process trains here
        before = (run / "metrics.csv").read_bytes()
        assert main(["train", "--resume", str(run), "--no-progress"]) == 2
        line = _error_line(capsys)
        assert f"{run} is being trained by another process (pid 4242, train.lock)" in line
        assert (run / "metrics.csv").read_bytes() == before
    finally:
        os.close(fd)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0  # released: it trains
    assert not (run / "train.lock").exists()


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_no_temporary_file(tiny_run, tmp_path,
                                                                              capsys, monkeypatch):
    """A full disk gave a 62-line OSError traceback and left checkpoint.msgpack.tmp."""
    import errno
    import os

    from wavefront_rl.runs import rundir

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    before = (run / "policy.msgpack").read_bytes()

    fsync = os.fsync

    def full(fd):  # the disk fills up for the run's files (TensorBoard's writer fsyncs too)
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        fsync(fd)

    monkeypatch.setattr(rundir.os, "fsync", full)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    line = _error_line(capsys)
    assert f"cannot write {run / 'policy.msgpack'}" in line, line
    assert "No space left on device" in line and "MB free there" in line
    assert not list(run.glob("*.tmp")) and (run / "policy.msgpack").read_bytes() == before


def test_a_mirror_with_every_actuator_dead_is_refused_at_configuration():
    """It trained, and reported fraction_of_limit = 1.0 (the limit being no correction)."""
    base = {"env": {"dm": "gaussian", "detector_pixels": 16}}
    every = ",".join(str(k) for k in range(60))
    with pytest.raises(ConfigError) as e:
        resolve(base, [f"dm_errors.dead=[{every}]"])
    assert "dm_errors.dead must be indices leaving at least one of the 60 active actuators live" \
        in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="dm_errors.dead must be indices leaving"):
        resolve(base, [f"dm_errors.dead=[{every[every.index(',') + 1:]}]",
                       "dm_errors.stuck=[[0, 10.0]]"])
    assert resolve(base, [f"dm_errors.dead=[{every[every.index(',') + 1:]}]"]).env.dm_errors.dead


def test_act_batch_refuses_non_finite_observations_as_the_single_frame_call(tiny_run):
    """NaN images gave NaN commands in a batch (the single-frame call refused them)."""
    from wavefront_rl.runs.policy import load_policy

    policy = load_policy(tiny_run)
    m = policy.env_params.detector_pixels
    with pytest.raises(ValueError, match="must be finite"):
        policy(np.full((m, m), np.nan), np.zeros((m, m)), np.zeros(policy.env_params.n_actuators))
    obs = np.zeros((3, policy.env_params.observation_size))
    obs[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"obs must be finite; rows \[1\] are not"):
        policy.act_batch(obs)


def test_the_model_mismatch_study_outside_the_root_names_where_it_looked(tmp_path, monkeypatch,
                                                                          capsys):
    """Run elsewhere it failed on results/reference without saying where it looked."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", "model_mismatch", "--quick", "--output", str(out), "--no-progress"]) == 2
    line = _error_line(capsys)
    assert f"looked in {out.resolve()} and {(tmp_path / 'results').resolve()}" in line, line
    assert "run it from the repository's root or give --output" in line


def test_an_interrupted_study_leaves_its_finetune_json_marked_partial(tmp_path, monkeypatch, capsys):
    """An interrupted fine-tuning study left a partial finetune.json unmarked."""
    import json

    from wavefront_rl.studies import mismatch_figures, model_mismatch

    from wavefront_rl.runs.rundir import load_run_config

    algo = load_run_config(RESULTS / model_mismatch.PRETRAINED_RUN).algo
    calls = []

    def fine_tune(results, env, frames, seed, pretrained):  # no training: the file is the test
        calls.append(frames)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C during the second case
        return None, algo, 1.0

    monkeypatch.setattr(model_mismatch, "fine_tune", fine_tune)
    monkeypatch.setattr(model_mismatch, "evaluate", lambda *a: {"strehl_mean": 0.5})
    benches = (("defocus_error", 0.1),)
    with pytest.raises(KeyboardInterrupt):
        model_mismatch.finetune_study(RESULTS, tmp_path, benches, (300,), n_screens=2,
                                      progress=False)
    data = json.loads((tmp_path / "finetune.json").read_text())
    assert data["partial"] is True and len(data["cases"]) == 1
    assert mismatch_figures._load(tmp_path / "finetune.json") == data
    assert "finetune.json is partial (its study was interrupted)" in capsys.readouterr().err
    # run again: the case done is kept, the other trained, the mark gone
    model_mismatch.finetune_study(RESULTS, tmp_path, benches, (300,), n_screens=2, progress=False)
    data = json.loads((tmp_path / "finetune.json").read_text())
    assert "partial" not in data and len(data["cases"]) == 2 and len(calls) == 3
