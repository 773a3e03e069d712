"""``wavefront-rl train --bench``: through a server process the same training as in-process,
the replay buffer refilled from the frame log bit for bit, ``--resume`` with every logged frame
kept, ``--init-from`` a trained run, and one-line errors.

Every training here is the quick config's NAF with the tiny networks of the train test in
``test_bench_env.py`` (the same compiled programs: their learning rates and length are traced)."""

import csv
import json
import shutil

import flax.serialization
import jax
import numpy as np
import pytest

from bench_support import CONFIG, SEED, Server, free_port
from wavefront_rl.agents import offpolicy
from wavefront_rl.bench.client import LocalClient
from wavefront_rl.bench.framelog import read_log, replay_batch
from wavefront_rl.bench.gym_env import BenchEnv
from wavefront_rl.bench.simulated import SimulatedBench
from wavefront_rl.bench.train import (METRICS_COLUMNS, initial_params_from, resume_on_bench,
                                      train_on_bench)
from wavefront_rl.cli import main
from wavefront_rl.runs.config import ConfigError, read_config_file, resolve
from wavefront_rl.runs.rundir import prepare_run_dir

#: The networks and buffer of every training here (8 frames per learning iteration, a buffer
#: of 64 transitions: it wraps round within the trainings).
SMALL = ["offpolicy.num_envs=8", "offpolicy.steps_per_update=1", "offpolicy.learning_starts=8",
         "offpolicy.minibatch_size=8", "offpolicy.buffer_size=64", "offpolicy.gradient_steps=2",
         "episode_length=4", "offpolicy.n_critics=1", "offpolicy.critic_hidden_sizes=[32]",
         "offpolicy.actor_hidden_sizes=[32]"]


def _cfg(frames: int, *more):
    return resolve(read_config_file(CONFIG), SMALL + list(more), [0], frames, "naf")


def _local(cfg) -> LocalClient:
    """The bench of the tests' servers, in this process (its frame counter at 0)."""
    return LocalClient(SimulatedBench(cfg.env, seed=SEED))


def _rows(run) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _checkpoint(run) -> tuple[dict, dict]:
    meta = json.loads((run / "checkpoint.json").read_text())
    return meta, flax.serialization.msgpack_restore((run / "checkpoint.msgpack").read_bytes())


def _assert_trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def own_server(tmp_path_factory):
    """A server of this module's own, started with the module (its imports overlap the first
    test): its bench's frame counter starts at 0, as an in-process bench's does."""
    server = Server(tmp_path_factory.mktemp("own_server"))
    yield server
    server.stop()


@pytest.mark.slow  # 15-25 s on 2 busy cores: two trainings and a server start
def test_a_training_through_a_server_process_is_the_training_in_process(own_server, tmp_path):
    """Same seeds, same frames: the server adds latency, nothing else. Every row of
    metrics.csv but its wall time, every frame of the log but its times, and the final
    parameters, optimiser states and key are equal, bit for bit."""
    cfg = _cfg(200)
    local = train_on_bench(cfg, "in-process", tmp_path / "local", client=_local(cfg))
    own_server.wait_up()
    served = train_on_bench(cfg, own_server.address, tmp_path / "served", timeout_s=2.0)
    assert local["frames"] == served["frames"] == 200 and local["iterations"] == 25
    rows = [_rows(tmp_path / d) for d in ("local", "served")]
    assert [int(r["frames"]) for r in rows[0]] == list(range(8, 201, 8))
    for r in rows[0] + rows[1]:
        del r["wall_s"]
    assert rows[0] == rows[1]
    assert len({r["reward_mean"] for r in rows[0]}) > 20  # a curve, not a constant
    (la, aa), (lb, ab) = (read_log(tmp_path / d / "frames.h5") for d in ("local", "served"))
    assert aa["frames"] == ab["frames"] == 200 + 50 + 1  # a reset frame per episode, one after
    for name in ("in_focus", "diversity", "command_nm", "action", "reward", "strehl_measured",
                 "frame_index", "episode", "step", "truncated"):
        np.testing.assert_array_equal(la[name], lb[name], err_msg=name)
    assert not np.array_equal(la["timestamp_s"], lb["timestamp_s"])
    (ma, ca), (mb, cb) = (_checkpoint(tmp_path / d) for d in ("local", "served"))
    assert ma["frames"] == mb["frames"] == 200 and ma["update"] == mb["update"] == 25
    _assert_trees_equal(ca, cb)
    assert ma["log_segments"] == mb["log_segments"] == [[0, 251]]


def test_the_frame_log_refills_the_replay_buffer_bit_for_bit(tmp_path):
    """What a checkpoint leaves out, the log gives back: the buffer of the training at an
    iteration, before and after it wrapped round, from the log's rows up to there; and a
    checkpoint's state reads back as it was written."""
    cfg = _cfg(120)
    log = tmp_path / "frames.h5"
    env = BenchEnv(episode_length=4, action_scale_nm=cfg.env.resolved_action_scale_nm,
                   strehl_definition=cfg.env.strehl_definition, log=log, random_aberrations=True,
                   client=_local(cfg))
    seen = []
    with env:
        offpolicy.train_gymnasium_state(env, cfg.algo, 120, 0,
                                        checkpoint=lambda s: seen.append((s, env.log.frames)))
    assert [s.steps for s, _ in seen] == list(range(8, 121, 8))
    obs_size, n = cfg.env.observation_size, cfg.env.n_actuators
    for state, rows in (seen[3], seen[-1]):  # 32 transitions; 120 in a ring of 64
        batch = replay_batch(log, [(0, rows)])
        assert len(batch["reward"]) == state.steps
        refilled = offpolicy.fill_buffer(offpolicy.empty_buffer(obs_size, n, cfg.algo), batch)
        _assert_trees_equal(refilled, state.buffer)
    assert int(seen[-1][0].buffer.size) == 64 and int(seen[-1][0].buffer.position) == 120 % 64
    state = seen[5][0]
    raw = flax.serialization.msgpack_restore(flax.serialization.to_bytes(offpolicy.checkpoint_dict(state)))
    back = offpolicy.from_checkpoint_dict(raw, obs_size, n, cfg.algo)
    _assert_trees_equal((back.params, back.opt_state, back.key),
                        (state.params, state.opt_state, state.key))
    assert (back.steps, back.episode, back.episode_frames) == (48, 12, 0)


class _LearnerDied(Exception):
    pass


def test_resume_from_an_older_checkpoint_keeps_every_logged_frame(tmp_path, capsys):
    """A learner that died after its checkpoint of frame 40, with frames logged after it: the
    checkpoint's SHA-256 is checked, the resumed run refills its buffer from the rows before it
    only, appends to the log, and its metrics go on from the checkpoint's row."""
    cfg = _cfg(160)
    run, kept = tmp_path / "run", tmp_path / "kept"

    def on_update(frames, info):
        if frames == 48:  # the checkpoint of frame 40 is on disk: keep a copy of it
            kept.mkdir()
            for name in ("checkpoint.json", "checkpoint.msgpack", "policy.msgpack", "policy.sha256"):
                shutil.copy(run / name, kept / name)
        if frames == 96:
            raise _LearnerDied

    with pytest.raises(_LearnerDied):
        train_on_bench(cfg, "in-process", run, on_update=on_update, checkpoint_frames=40,
                       client=_local(cfg))
    err = capsys.readouterr().err
    assert (f"{run}: stopped; its checkpoint (learning iteration 11) is kept; resume with: "
            f"wavefront-rl train --resume {run} --bench in-process") in err
    meta, _ = _checkpoint(run)  # the last completed iteration was saved as it stopped
    assert (meta["frames"], meta["update"]) == (88, 11)
    # as if it had been killed right after its checkpoint of frame 40
    for f in kept.iterdir():
        shutil.copy(f, run / f.name)
    rows_before = _rows(run)
    log_before, attrs = read_log(run / "frames.h5")
    died_at = attrs["frames"]
    assert [int(r["iteration"]) for r in rows_before] == list(range(1, 13))

    good = (run / "checkpoint.msgpack").read_bytes()
    (run / "checkpoint.msgpack").write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    idle = f"tcp://127.0.0.1:{free_port()}"  # never reached: the checksum fails first
    assert main(["train", "--resume", str(run), "--bench", idle]) == 2
    assert capsys.readouterr().err.strip() == (
        f"wavefront-rl: error: {run / 'checkpoint.msgpack'} is corrupt: its SHA-256 differs from "
        "the one in checkpoint.json (the file was damaged after it was written)")
    (run / "checkpoint.msgpack").write_bytes(good)

    r = resume_on_bench(run, "in-process", client=_local(cfg))
    assert (r["frames"], r["session_frames"], r["iterations"]) == (160, 120, 20)
    assert f"from frame 40 of 160 (frame log frames.h5: {died_at} frames)" in capsys.readouterr().err
    meta, _ = _checkpoint(run)
    segments = meta["log_segments"]
    assert segments[0] == [0, int(rows_before[4]["log_frames"])] and segments[1][0] == died_at
    assert (meta["frames"], meta["update"]) == (160, 20)
    log, attrs = read_log(run / "frames.h5")
    assert attrs["frames"] == segments[1][1] > died_at
    for name in ("in_focus", "command_nm", "episode", "timestamp_s"):  # appended to, not rewritten
        np.testing.assert_array_equal(log[name][:died_at], log_before[name])
    assert log["step"][died_at] == 0 and log["episode"][died_at] == log["episode"][died_at - 1] + 1
    assert len(replay_batch(run / "frames.h5", segments)["reward"]) == 160
    rows = _rows(run)
    assert list(rows[0]) == list(METRICS_COLUMNS)
    assert [int(r["iteration"]) for r in rows] == list(range(1, 21))
    assert [int(r["frames"]) for r in rows] == list(range(8, 161, 8))
    assert rows[:5] == rows_before[:5]  # the rows up to the checkpoint, kept as they were
    assert all(float(b["wall_s"]) >= float(a["wall_s"]) for a, b in zip(rows, rows[1:]))
    assert int(rows[5]["log_frames"]) > died_at
    # a bench run resumed as a simulation run: told how to resume it
    assert main(["train", "--resume", str(run)]) == 2
    assert capsys.readouterr().err.strip().endswith(
        f"is the checkpoint of a training through a bench: resume it with wavefront-rl train "
        f"--resume {run} --bench ADDRESS")
    assert main(["train", "--resume", str(run), "--bench", idle]) == 2
    assert capsys.readouterr().err.strip() == (
        f"wavefront-rl: error: {run} has done all its 160 frames: nothing to resume (train a new "
        "run, e.g. with --init-from)")


def test_init_from_a_run_fine_tunes_its_parameters(bench_server, tmp_path, capsys):
    """From a checkpoint, the whole parameters; from a policy file of the actor only, a fresh
    critic and a line that says so. (Learning rates of 1e-12: the networks stay where they
    started, so that is what the fine-tuned run's checkpoint shows.)"""
    source = tmp_path / "source"
    train_on_bench(_cfg(16), "in-process", source, client=_local(_cfg(16)))
    _, src = _checkpoint(source)
    tiny = ["offpolicy.critic_learning_rate=1e-12", "offpolicy.actor_learning_rate=1e-12"]
    cfg = _cfg(8, *tiny)
    full = initial_params_from(source)
    assert set(full.params) == {"actor", "critic", "log_alpha", "obs_norm", "reward_norm"}
    train_on_bench(cfg, "in-process", tmp_path / "full", client=_local(cfg), initial=full)
    assert "start fresh" not in capsys.readouterr().err
    _, got = _checkpoint(tmp_path / "full")
    for part in ("actor", "critic"):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9),
                     got["params"][part], src["params"][part])

    wide = _cfg(8, "offpolicy.actor_hidden_sizes=[64]")
    with pytest.raises(ConfigError) as e:
        train_on_bench(wide, "in-process", tmp_path / "wide", client=_local(wide), initial=full)
    assert str(e.value) == (f"--init-from {source} (seed 0): 'actor/Dense_0/kernel' has shape "
                            "(515, 32), this agent's networks need (515, 64) (its [offpolicy] "
                            "differs from this run's)")
    assert not (tmp_path / "wide").exists()

    actor_only = tmp_path / "actor_only"  # as a committed run keeps it: no checkpoint
    shutil.copytree(source, actor_only, ignore=shutil.ignore_patterns("checkpoint.*"))
    out = tmp_path / "tuned"
    assert main(["train", "--bench", bench_server.address, "--init-from", str(actor_only),
                 "--total-steps", "8", "--output", str(out), "--no-progress",
                 *[x for t in tiny for x in ("--set", t)]]) == 0
    captured = capsys.readouterr()
    assert (f"--init-from {actor_only}: its policy file holds the actor only (with its "
            "observation statistics); the critic, temperature and reward statistics start "
            "fresh") in captured.err
    assert f"{out}: 8 frames through {bench_server.address}" in captured.out
    _, got = _checkpoint(out)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9),
                 got["params"]["actor"], src["params"]["actor"])
    fresh = offpolicy.init_params(jax.random.split(jax.random.PRNGKey(0))[0],
                                  cfg.env.observation_size, cfg.env.n_actuators, cfg.algo)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[0], b, rtol=1e-6, atol=1e-9),
                 got["params"]["critic"], fresh["critic"])
    assert not np.allclose(got["params"]["critic"]["value"]["Dense_0"]["kernel"],
                           src["params"]["critic"]["value"]["Dense_0"]["kernel"])


def test_bench_training_command_line_errors_are_one_line(bench_server, tmp_path, capsys):
    from pathlib import Path

    naf_1m = Path(__file__).resolve().parents[1] / "results" / "agents" / "naf_1M"
    configured = tmp_path / "configured"  # a run that never wrote a checkpoint
    prepare_run_dir(configured, _cfg(16))
    ppo = tmp_path / "ppo"
    prepare_run_dir(ppo, resolve(read_config_file(CONFIG), [], [0]))
    idle = f"tcp://127.0.0.1:{free_port()}"
    address = bench_server.address
    cases = [
        (["--resume", str(configured), "--bench", idle],
         f"{configured} has no checkpoint yet (checkpoint.msgpack + checkpoint.json)"),
        (["--resume", str(configured), "--bench", idle, "--init-from", str(naf_1m)],
         "--resume continues a bench run from its own checkpoint; it takes no --init-from (a run "
         "starts from another's parameters only when it begins)"),
        (["--resume", str(configured), "--bench", idle, "--total-steps", "8"],
         "--resume continues a run as configured; it takes no --total-steps"),
        (["--bench", idle, "--checkpoint-every", "3"],
         "--bench trains one seed frame by frame; it takes no --checkpoint-every "
         "(--checkpoint-frames sets its checkpoints)"),
        (["--bench", idle, "--checkpoint-frames", "0"], "--checkpoint-frames must be an integer >= 1, got 0"),
        (["--init-from", str(naf_1m)], "--init-from: only for a training through a bench (give --bench ADDRESS)"),
        (["--bench", idle, "--init-seed-index", "1"],
         "--init-seed-index picks a seed of --init-from RUN; give --init-from"),
        (["--bench", idle, "--init-from", str(naf_1m), "--init-seed-index", "3"],
         f"--init-seed-index must be an integer in [0, 2] (the seeds of {naf_1m}), got 3"),
        (["--bench", idle, "--init-from", str(ppo)],
         f"--init-from {ppo} is a ppo run; a bench training starts only from a run of td3, sac, naf"),
        (["--bench", address, "--init-from", str(naf_1m), "--output", str(tmp_path / "x")],
         f"--init-from {naf_1m}: the bench's n_actuators is 3 but {naf_1m} was trained with 21"),
    ]
    for argv, message in cases:
        assert main(["train", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1] == "wavefront-rl: error: " + message, err
    assert not (tmp_path / "x").exists()  # refused before the run directory was made
    assert main(["train", "--resume", str(configured), "--bench", idle, "--timeout-s", "-1"]) == 2
    assert capsys.readouterr().err.strip() == "wavefront-rl: error: --timeout-s must be a number > 0 (s), got -1.0"
