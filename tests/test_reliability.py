"""What users rely on when things go wrong: interruptions, damaged files, bad input.

Each bad input must give a one-line ``wavefront-rl: error: ...`` naming the problem (exit 2),
never a traceback; interrupted work must resume to exactly the uninterrupted result.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from wavefront_rl import load_policy
from wavefront_rl.cli import main
from wavefront_rl.runs.rundir import read_metrics
from conftest import trained_once

TINY = ["--config", "quick", "--no-progress", "--set", "ppo.num_envs=8", "--set", "ppo.num_steps=50",
        "--set", "ppo.minibatch_size=100"]


@pytest.fixture(scope="module")
def run_dir(tiny_run, tmp_path_factory):
    """A copy of the session's shared tiny run (conftest.py): no training of its own, and the
    tests that train it again reuse its compiled update."""
    out = tmp_path_factory.mktemp("reliability") / "run"
    shutil.copytree(tiny_run, out)
    return out


def one_line_error(capsys, argv, match):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    errors = [line for line in err.splitlines() if line.startswith("wavefront-rl: error:")]
    assert len(errors) == 1 and "Traceback" not in err and err.endswith(errors[0]), err
    assert match in errors[0], err


def test_bad_train_inputs_get_one_line_errors(capsys, tmp_path):
    one_line_error(capsys, ["train", *TINY, "--output", "README.md"], "is a file")
    one_line_error(capsys, ["train", *TINY, "--checkpoint-every", "0", "--output", str(tmp_path / "a")],
                   "--checkpoint-every must be an integer >= 1")
    one_line_error(capsys, ["train", *TINY, "--checkpoint-every", "-3", "--output", str(tmp_path / "a")],
                   "--checkpoint-every must be an integer >= 1")
    one_line_error(capsys, ["train", *TINY, "--set", "ppo.hidden_sizes=64"], "hidden_sizes must be a non-empty list")
    one_line_error(capsys, ["train", *TINY, "--set", "env.gamma=0.5"], "'gamma' is a [ppo] parameter")
    one_line_error(capsys, ["train", "--config", "/tmp"], "is a directory")
    one_line_error(capsys, ["train", *TINY, "--set", "n_modes=1000"], "n_modes must be at most 189")
    one_line_error(capsys, ["train", *TINY, "--set", "detector_pixels=15"], "detector_pixels must be an even")
    if os.geteuid() != 0:  # root writes anywhere; the read-only case only applies to users
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        one_line_error(capsys, ["train", *TINY, "--output", str(ro / "run")], "cannot write")
    one_line_error(capsys, ["train", *TINY, "--output", "/proc/wavefront-rl-run"], "cannot write")


def test_bad_evaluate_inputs_get_one_line_errors(capsys, run_dir, tmp_path):
    one_line_error(capsys, ["evaluate", str(run_dir), "--screens", "0"], "--screens must be an integer >= 1")
    one_line_error(capsys, ["evaluate", str(run_dir), "--snr", "abc"], "--snr must be a number")
    one_line_error(capsys, ["evaluate", str(run_dir), "--output", "/proc/x.json"], "cannot write --output")
    one_line_error(capsys, ["evaluate", str(run_dir), "--episode-length", "0"], "episode_length must be")
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(run_dir / "config.toml", empty / "config.toml")
    one_line_error(capsys, ["evaluate", str(empty)], "has no checkpoint yet")


def test_resume_rejects_options_it_would_ignore(capsys, run_dir):
    one_line_error(capsys, ["train", "--resume", str(run_dir), "--config", "quick"], "takes no --config")
    one_line_error(capsys, ["train", "--resume", str(run_dir), "--output", "x"], "takes no --output")


def test_checkpoint_of_another_configuration_is_refused(capsys, run_dir, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(run_dir, other)
    text = (other / "config.toml").read_text().replace("snr = 100.0", "snr = 30.0")
    (other / "config.toml").write_text(text)
    one_line_error(capsys, ["train", "--resume", str(other)], "different configuration")
    one_line_error(capsys, ["evaluate", str(other)], "different configuration")


def test_folder_without_checkpoint_restarts_on_resume(tmp_path, run_dir):
    """A run killed before its first checkpoint (only config.toml): --resume starts it anew
    and gives the same result as the uninterrupted run."""
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(run_dir / "config.toml", out / "config.toml")
    (out / "metrics.csv").write_text("update,seed\n1,0")  # a half-written file from the kill
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert (out / "checkpoint.msgpack").read_bytes() == (run_dir / "checkpoint.msgpack").read_bytes()


def test_damaged_last_metrics_line_is_dropped_on_resume(tmp_path, run_dir):
    out = tmp_path / "run"
    shutil.copytree(run_dir, out)
    rows = read_metrics(out)
    with open(out / "metrics.csv", "a") as f:
        f.write("3,0,2400,1.5,0.2")  # a line cut short by a crash
    assert len(read_metrics(out)) == len(rows)
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert len(read_metrics(out)) == len(rows)
    # the training's own Ctrl-C / SIGTERM handlers are gone once it returns
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers


def _metrics_without_wall(path):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_metrics(path)]


#: The training that the interruption tests stop: 50 updates, a checkpoint every 5 (they stop
#: it once 12 updates are written, so the signal lands in the middle).
INTERRUPTED_ARGS = [*TINY, "--total-steps", "20000", "--checkpoint-every", "5"]


#: The interrupted training runs in a child process that takes at least 0.25 s per update. An
#: update of this tiny problem takes about 0.1 s, so without it the child could finish all 50
#: updates between two looks of a busy test process at its metrics, and the signal would find
#: it gone. The wait changes nothing else: the results must still equal those of the
#: uninterrupted run. The child also starts with Ctrl-C's default handling, as from a terminal:
#: under pytest-xdist the SIGINT child sometimes trained to its end untouched (exit 0, no
#: message), as if it had inherited SIGINT ignored from its test worker (which the CLI then
#: honours, as a background job should); it prints what it inherited, for the failure message.
SLOW_CHILD = """
import signal, sys, time
print("inherited SIGINT handler:", signal.getsignal(signal.SIGINT), "blocked:",
      sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])), file=sys.stderr, flush=True)
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
from wavefront_rl.cli import main
from wavefront_rl.runs import checkpoint, rundir, trainer
rows = rundir.metrics_rows
def slow_rows(*args, **kwargs):
    time.sleep(0.25)
    return rows(*args, **kwargs)
rundir.metrics_rows = slow_rows
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory):
    """The uninterrupted run of :data:`INTERRUPTED_ARGS`, trained once for the three signals."""
    return trained_once(tmp_path_factory, "uninterrupted", INTERRUPTED_ARGS)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_interrupted_training_resumes_to_the_uninterrupted_result(tmp_path, sig, uninterrupted):
    """Ctrl-C, SIGTERM or SIGKILL in the middle of a training, then --resume: metrics.csv
    (except wall time) and the final checkpoint equal those of an uninterrupted run."""
    args, ref = INTERRUPTED_ARGS, uninterrupted
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_CHILD, "train", *args, "--output", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and (len(read_metrics(out)) < 12 or not (out / "checkpoint.json").is_file()):
        time.sleep(0.2)
    proc.send_signal(sig)
    stdout, err = proc.communicate(timeout=120)
    expected_rc = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGKILL: -signal.SIGKILL}[sig]
    assert proc.returncode == expected_rc, (stdout + err).decode(errors="replace")[-3000:]
    stopped_at = json.loads((out / "checkpoint.json").read_text())["update"]
    assert 0 < stopped_at < 50  # stopped before the end
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert _metrics_without_wall(out) == _metrics_without_wall(ref)
    assert (out / "checkpoint.msgpack").read_bytes() == (ref / "checkpoint.msgpack").read_bytes()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and not summary["interrupted"]


def test_evaluate_keeps_the_trained_dm_scale_and_strehl_definition(run_dir, tmp_path):
    out = tmp_path / "ev.json"
    assert main(["evaluate", str(run_dir), "--snr", "none", "--episode-length", "2", "--rms-nm", "60",
                 "--screens", "10", "--output", str(out)]) == 0
    r = json.loads(out.read_text())["results"][0]
    trained = load_policy(run_dir).env_params
    assert r["env"]["action_scale_nm"] == trained.resolved_action_scale_nm
    assert r["env"]["snr"] is None and r["env"]["episode_length"] == 2 and r["env"]["rms_nm"] == 60.0
    assert len(r["strehl_per_step_mean"]) == 2
    assert r["strehl_definition"] == trained.strehl_definition


def test_dm_scale_is_resolved_in_the_run_files(run_dir):
    """The DM gain is written as a number (config.toml, summary.json, checkpoint.json), so that a
    later change of rms_nm or psd_exponent cannot silently change it."""
    text = (run_dir / "config.toml").read_text()
    line = [x for x in text.splitlines() if x.startswith("action_scale_nm")][0]
    scale = float(line.split("=")[1])
    assert scale > 0
    assert json.loads((run_dir / "summary.json").read_text())["action_scale_nm"] == scale
    assert json.loads((run_dir / "checkpoint.json").read_text())["action_scale_nm"] == scale
    from wavefront_rl.runs.config import read_config_file, resolve

    changed = resolve(read_config_file(str(run_dir / "config.toml")), ["rms_nm=200"])
    assert changed.env.action_scale_nm == scale


def test_command_nm_is_the_command_times_the_trained_scale(run_dir):
    policy = load_policy(run_dir)
    rng = np.random.default_rng(0)
    a, b, prev = rng.random((16, 16)), rng.random((16, 16)) * 0.05, rng.uniform(-1, 1, 3)
    np.testing.assert_allclose(policy.command_nm(a, b, prev),
                               policy(a, b, prev) * policy.env_params.resolved_action_scale_nm, rtol=1e-6)
    batch = policy.act_batch(policy.observation(a, b, prev)[None])
    np.testing.assert_allclose(batch[0], policy(a, b, prev), atol=1e-5)


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_training_with_other_readings(tmp_path):
    """The noise-free reward and per-image normalisation train, in one run (one compiled update
    for both readings instead of one each), and the run keeps both."""
    changes = {"reward_strehl": "noise_free", "normalization": "per_image"}
    out = tmp_path / "run"
    sets = [a for k, v in changes.items() for a in ("--set", f"{k}={v}")]
    assert main(["train", *TINY, "--total-steps", "1600", *sets, "--output", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and 0 < summary["final_benchmark_strehl_across_seeds"]["mean"] <= 1
    env = load_policy(out).env_params
    assert {k: getattr(env, k) for k in changes} == changes


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_non_finite_metric_fails_the_run(tmp_path, monkeypatch, capsys):
    """A NaN metric stops the run with a one-line error; nothing non-finite reaches the files."""
    from wavefront_rl.runs import trainer

    real = trainer.metrics_rows

    def poisoned(metrics, seeds, update, wall_s, *columns):
        if update == 2:
            metrics = dict(metrics, policy_loss=np.full(len(seeds), np.nan))
        return real(metrics, seeds, update, wall_s, *columns)

    monkeypatch.setattr(trainer, "metrics_rows", poisoned)
    out = tmp_path / "run"
    one_line_error(capsys, ["train", *TINY, "--total-steps", "2400", "--output", str(out)], "training diverged")
    assert json.loads((out / "checkpoint.json").read_text())["update"] == 1
    assert "nan" not in (out / "metrics.csv").read_text().lower()
    json.loads((out / "summary.json").read_text())  # valid JSON
