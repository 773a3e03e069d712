"""Command line, run directories, checkpoints, resume and the loaded policy.

The tests that only read a finished run share one training (the session fixture ``tiny_run`` of
``tests/conftest.py``); those that write into a run copy it first; the tests of training itself
(resume) train their own runs.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import TINY, TINY_SEEDS

from wavefront_rl import load_policy
from wavefront_rl.cli import main
from wavefront_rl.runs.config import ConfigError, read_config_file, resolve
from wavefront_rl.runs.rundir import read_metrics


def test_train_writes_a_complete_run(tiny_run):
    for name in ("config.toml", "metrics.csv", "summary.json", "checkpoint.msgpack", "learning_curve.png"):
        assert (tiny_run / name).is_file(), name
    rows = read_metrics(tiny_run)
    assert len(rows) == 10 * 2 and {r["seed"] for r in rows} == {"0", "1"}
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["complete"] and summary["timesteps"] == 4000
    assert set(summary["final_benchmark_strehl_per_seed"]) == {"0", "1"}


def test_evaluate_on_fresh_screens_keeps_the_action_scale(tiny_run, tmp_path):
    out = shutil.copytree(tiny_run, tmp_path / "run")  # evaluate writes into the run directory
    # evaluate on fresh screens at another RMS, keeping the trained action scale
    assert main(["evaluate", str(out), "--screens", "20", "--rms-nm", "50"]) == 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert len(ev["results"]) == 2
    assert ev["results"][0]["n_screens"] == 20 and ev["results"][0]["env"]["rms_nm"] == 50.0


def test_loaded_policy_is_the_testbed_call(tiny_run):
    # the testbed call: two images and the previous command -> next command
    policy = load_policy(tiny_run)
    cmd = policy(np.zeros((16, 16)), np.zeros((16, 16)), np.zeros(3))
    assert cmd.shape == (3,) and np.all(np.abs(cmd) <= 1)
    with pytest.raises(ValueError, match="in_focus"):
        policy(np.zeros((8, 8)), np.zeros((16, 16)), np.zeros(3))


def _tensorboard_scalars(log_dir):
    """``{tag: {step: value}}`` read back from TFRecord event files (length, crc, proto, crc)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    out = {}
    for path in sorted(log_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos:pos + 8])
            event = Event.FromString(data[pos + 12:pos + 12 + n])
            pos += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, {})[event.step] = v.simple_value
    return out


def test_tensorboard_scalars_match_metrics_csv(tiny_run):
    rows = read_metrics(tiny_run)
    for seed in ("0", "1"):
        tb = _tensorboard_scalars(tiny_run / "tensorboard" / f"seed_{seed}")
        mine = [r for r in rows if r["seed"] == seed]
        for tag in ("bench_strehl_mean", "approx_kl", "learning_rate", "minibatch_steps"):
            assert set(tb[tag]) == {int(r["timesteps"]) for r in mine}
            for r in mine:
                assert tb[tag][int(r["timesteps"])] == pytest.approx(float(r[tag]), rel=1e-6)


def test_resume_is_bitwise_and_metrics_identical(tmp_path):
    # its own runs (it tests training), of seeds other than the shared run's but as many of
    # them, so that the compiled update of the shared run is reused
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["train", *TINY, "--seeds", "3,4", "--output", str(a)]) == 0
    from wavefront_rl.runs import rundir, trainer

    cfg = resolve(read_config_file("quick"), ["ppo.num_envs=8", "ppo.num_steps=50", "ppo.minibatch_size=100"],
                  [3, 4], 4000)
    rundir.prepare_run_dir(b, cfg)
    trainer.train_run(cfg, b, progress=False, max_updates=4, checkpoint_every=2)
    # pretend a crash after update 4 left extra rows behind the checkpoint: resume must drop them
    with open(b / "metrics.csv", "a") as f:
        f.write("5,3,5000,0.0" + ",0" * 14 + "\n")
    assert main(["train", "--resume", str(b), "--no-progress"]) == 0
    assert (a / "checkpoint.msgpack").read_bytes() == (b / "checkpoint.msgpack").read_bytes()
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    assert strip(read_metrics(a)) == strip(read_metrics(b))


def test_bad_input_one_line_errors(tiny_run, tmp_path, capsys):
    assert main(["train", "--config", "nonexistent", "--no-progress"]) == 2
    assert "unknown config 'nonexistent'" in capsys.readouterr().err
    assert main(["train", *TINY, "--set", "snrr=3", "--output", str(tmp_path / "x")]) == 2
    assert "did you mean 'snr'" in capsys.readouterr().err
    assert main(["train", *TINY, "--set", "snr=-1", "--output", str(tmp_path / "x")]) == 2
    assert "snr must be" in capsys.readouterr().err
    out = shutil.copytree(tiny_run, tmp_path / "r")  # corrupted below
    before = (out / "metrics.csv").read_bytes()
    assert main(["train", *TINY, "--seeds", TINY_SEEDS, "--set", "gamma=0.5", "--output", str(out)]) == 2
    assert "different run" in capsys.readouterr().err
    assert (out / "metrics.csv").read_bytes() == before  # nothing overwritten
    (out / "checkpoint.msgpack").write_bytes(b"not a checkpoint")
    assert main(["train", "--resume", str(out), "--no-progress"]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--no-progress"]) == 2
    assert "not a wavefront-rl run directory" in capsys.readouterr().err


@pytest.mark.parametrize("args", [["sweep", "--list"], ["sweep", "reference", "--dry-run", "--output", "x"]])
def test_a_closed_pipe_ends_the_command_quietly(args, tmp_path):
    # `wavefront-rl sweep --list | head`: the reader is gone before the command writes (the
    # parent closes its end at once, while the child still imports JAX), so every write fails;
    # with Python's block-buffered stdout, the short dry run's 200 bytes only fail at the flush
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    proc = subprocess.Popen([sys.executable, "-m", "wavefront_rl.cli", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_override_parsing():
    cfg = resolve(read_config_file("reference"), ["snr=none", "ppo.gamma=0.5", "normalization=per_image"])
    assert cfg.env.snr is None and cfg.algo.gamma == 0.5 and cfg.env.normalization == "per_image"
    # the resolved config round-trips through its TOML, None included
    import tomllib

    again = resolve(tomllib.loads(cfg.to_toml()))
    assert again == cfg
    with pytest.raises(ConfigError, match="unknown parameter"):
        resolve({}, ["nothing=1"])
    # optional algorithm keys: an int is read as a float, "none" switches it off, and an off key
    # is left out of the TOML (so the fingerprint of runs made before it existed is unchanged)
    kl = resolve(read_config_file("reference"), ["ppo.target_kl=1"])
    assert kl.algo.target_kl == 1.0 and "target_kl = 1.0" in kl.to_toml()
    assert resolve(tomllib.loads(kl.to_toml())) == kl
    off = resolve(read_config_file("reference"), ["target_kl=none"])
    assert off.algo.target_kl is None and "target_kl" not in off.to_toml()
    with pytest.raises(ConfigError, match="target_kl"):
        resolve({}, ["ppo.target_kl=-0.1"])


def test_policy_numpy_path_matches_jax(tmp_path):
    import jax

    from wavefront_rl.agents import ppo
    from wavefront_rl.env.params import EnvParams
    from wavefront_rl.runs.policy import Policy

    p = EnvParams()
    params = ppo.init_params(jax.random.PRNGKey(1), p.observation_size, p.n_actuators, ppo.PPOConfig())
    params["actor"]["Dense_2"]["kernel"] = params["actor"]["Dense_2"]["kernel"] * 300  # non-trivial output
    policy = Policy(params, p)
    rng = np.random.default_rng(0)
    a, b, prev = rng.random((16, 16)), rng.random((16, 16)) * 0.05, rng.uniform(-1, 1, 21)
    fast = policy(a, b, prev)
    ref = np.asarray(ppo.deterministic_action(params, policy.observation(a, b, prev)))
    np.testing.assert_allclose(fast, ref, atol=1e-5)
    assert np.abs(fast).max() > 0.1
