"""``wavefront_rl/Bench-v0`` on a real server: the Gymnasium checker, the simulator's layout, the
same images as a bench in this process, and ``wavefront-rl correct`` with a policy."""

import re
from types import SimpleNamespace

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

from bench_support import CONFIG, SEED
from wavefront_rl.bench import layout
from wavefront_rl.bench.client import BenchClient
from wavefront_rl.bench.framelog import read_log
from wavefront_rl.bench.gym_env import ENV_ID, BenchEnv
from wavefront_rl.bench.simulated import SimulatedBench
from wavefront_rl.cli import main
from wavefront_rl.env import core
from wavefront_rl.runs.checkpoint import save_policy
from wavefront_rl.runs.config import read_config_file, resolve
from wavefront_rl.runs.rundir import prepare_run_dir


def _cfg(*overrides):
    return resolve(read_config_file(CONFIG), list(overrides), [0])


def test_the_bench_env_passes_the_checker_with_the_simulators_spaces(bench_server):
    sim = gym.make("wavefront_rl/PhaseDiversity-v0", **vars(_cfg().env))
    env = gym.make(ENV_ID, address=bench_server.address, episode_length=3)
    try:
        # the render check makes a second environment while this one holds the bench: below
        check_env(env.unwrapped, skip_render_check=True)
        assert env.observation_space == sim.observation_space
        assert env.action_space == sim.action_space == gym.spaces.Box(-1, 1, (3,), np.float32)
        obs, info = env.reset()
        assert obs.shape == (2 * 16 * 16 + 3,) and not np.any(obs[-3:])
        truncs = [env.step(np.full(3, 0.1, np.float32))[3] for _ in range(3)]
        assert truncs == [False, False, True]
        with pytest.raises(ValueError, match="finite"):
            env.step(np.array([np.nan, 0, 0], np.float32))
    finally:
        env.close()
        sim.close()
    with gym.make(ENV_ID, address=bench_server.address, render_mode="rgb_array") as env:
        env.reset()
        env_render_passive_checker(env)
        assert env.render().shape == (16 * 8, 33 * 8, 3)


def test_the_client_gives_the_images_of_an_in_process_bench(bench_server):
    """Same seed, same commands: the server adds latency, nothing else."""
    params = _cfg().env
    local = SimulatedBench(params, seed=SEED)
    screen = np.asarray(core.sample_screen(jax.random.PRNGKey(11), params))
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, (3, 3)).astype(np.float32)
    env = BenchEnv(bench_server.address, episode_length=3)
    try:
        remote = [env.reset(options={"aberration_nm": screen})]
        remote += [env.step(a) for a in actions]
    finally:
        env.close()
    local.introduce_aberration(screen)
    local.frame_index = remote[0][1]["frame_index"]
    for (obs, *rest), action in zip(remote, [None, *actions]):
        info = rest[-1]
        command = np.zeros(3, np.float32) if action is None else layout.command_nm(action, env.params)
        np.testing.assert_array_equal(info["command_nm"], command)
        local.apply(command)
        frame = local.grab()
        assert frame.frame_index == info["frame_index"]
        np.testing.assert_array_equal(obs[:256], frame.in_focus.ravel())
        np.testing.assert_array_equal(obs[256:512], frame.diversity.ravel())
        np.testing.assert_array_equal(obs[512:], layout.action_of(command, env.params))
        if action is not None:
            assert rest[0] == layout.reward(layout.measured_strehl(obs, env.params))
    assert np.abs(actions).max() > 1  # the clipped actions were sent clipped, as the simulator does


def test_random_aberrations_follow_the_reset_seed(bench_server):
    env = BenchEnv(bench_server.address, random_aberrations=True, rms_nm=80.0)
    try:
        a = env.reset(seed=5)[1]["aberration_nm"]
        b = env.reset(seed=5)[1]["aberration_nm"]
        c = env.reset(seed=6)[1]["aberration_nm"]
    finally:
        env.close()
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3,) and not np.array_equal(a, c)


def _policy_run(path, cfg, bias) -> None:
    """A run directory whose policy outputs ``bias`` whatever it sees (no training needed)."""
    sizes = (cfg.env.observation_size, *cfg.algo.hidden_sizes, cfg.env.n_actuators)
    actor = {f"Dense_{i}": {"kernel": np.zeros((1, a, b), np.float32), "bias": np.zeros((1, b), np.float32)}
             for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))}
    actor[f"Dense_{len(sizes) - 2}"]["bias"] = np.asarray(bias, np.float32)[None]
    prepare_run_dir(path, cfg)
    state = SimpleNamespace(params={"actor": actor, "log_std": np.zeros((1, cfg.env.n_actuators))},
                            update=np.array([1]))
    save_policy(path, state, cfg)


def test_correct_closes_the_loop_with_a_policy_and_logs_every_frame(bench_server, tmp_path, capsys):
    cfg = _cfg()
    screen = np.asarray(core.sample_screen(jax.random.PRNGKey(12), cfg.env))
    perfect = np.asarray(core.perfect_action(screen, cfg.env))
    assert np.abs(perfect).max() <= 1
    _policy_run(tmp_path / "run", cfg, perfect)  # the correction of that screen
    c = BenchClient(bench_server.address)
    c.introduce_aberration(screen)
    c.release()
    log = tmp_path / "frames.h5"
    assert main(["correct", str(tmp_path / "run"), "--bench", bench_server.address,
                 "--frames", "4", "--log", str(log), "--no-progress"]) == 0
    line = capsys.readouterr().out
    flat, final = map(float, re.search(r"SR estimate ([\d.]+) flat -> ([\d.]+)", line).groups())
    assert flat < 0.5 and final > 0.9, line
    cols, attrs = read_log(log)
    assert attrs["frames"] == 5 and attrs["action_scale_nm"] == cfg.env.resolved_action_scale_nm
    assert np.all(cols["strehl_measured"][1:] > 0.9) and cols["strehl_measured"][0] < 0.5
    np.testing.assert_allclose(cols["command_nm"][1], layout.command_nm(perfect, cfg.env))
    state = c.state()
    assert state["controller"] is None and not np.any(state["command_nm"])  # flat after
    c.close()


def test_correct_refuses_a_policy_of_another_dm(bench_server, tmp_path, capsys):
    cfg = _cfg("n_modes=5", "n_actuators=5")
    _policy_run(tmp_path / "run", cfg, np.zeros(5))
    code = main(["correct", str(tmp_path / "run"), "--bench", bench_server.address,
                 "--frames", "2", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1] == ("wavefront-rl: error: the bench's n_actuators is 3 but the policy was "
                       "trained with 5")


@pytest.mark.slow  # 12-30 s on 2 busy cores: NAF's compilation
def test_train_through_the_bench_then_load_the_policy(bench_server, tmp_path, capsys):
    from wavefront_rl import load_policy

    observer = BenchClient(bench_server.address)
    before = observer.state()["frames"]
    out = tmp_path / "naf"
    small = ["--set", "offpolicy.num_envs=8", "--set", "offpolicy.steps_per_update=1",
             "--set", "offpolicy.learning_starts=8",
             "--set", "offpolicy.minibatch_size=8", "--set", "offpolicy.buffer_size=64",
             "--set", "offpolicy.gradient_steps=2", "--set", "episode_length=4",
             "--set", "offpolicy.n_critics=1",  # small networks: a quarter less to compile
             "--set", "offpolicy.critic_hidden_sizes=[32]", "--set", "offpolicy.actor_hidden_sizes=[32]"]
    assert main(["train", "--agent", "naf", "--config", CONFIG, "--bench", bench_server.address,
                 "--total-steps", "16", "--output", str(out), "--no-progress", *small]) == 0
    assert "16 frames through" in capsys.readouterr().out
    state = observer.state()
    assert state["frames"] - before >= 16 + 4  # 16 steps and a reset frame per episode of 4
    assert state["controller"] is None and not np.any(state["command_nm"])
    observer.close()
    policy = load_policy(out)
    assert policy.agent.name == "naf" and policy.env_params.observation_size == 2 * 256 + 3
    assert policy(np.zeros((16, 16)), np.zeros((16, 16)), np.zeros(3)).shape == (3,)


def test_train_through_the_bench_refuses_an_on_policy_agent(bench_server, capsys):
    assert main(["train", "--agent", "ppo", "--bench", bench_server.address]) == 2
    assert capsys.readouterr().err.strip() == (
        "wavefront-rl: error: agent 'ppo' cannot train through a bench (frame by frame); "
        "--agent must be one of td3, sac, naf")


def test_command_line_errors_are_one_line(tmp_path, capsys):
    from bench_support import free_port

    cases = [
        (["bench", "serve", "--config", CONFIG, "--watchdog-s", "0"],
         "watchdog_s must be a number > 0 (s), got 0.0"),
        (["bench", "serve", "--config", CONFIG, "--address", "nowhere"],
         "address must be a ZeroMQ endpoint this machine can bind (e.g. tcp://*:5555), got 'nowhere'"),
        (["bench", "serve", "--config", CONFIG, "--frame-rate-hz", "-1"],
         "frame_rate_hz must be None or a number > 0 (Hz), got -1.0"),
    ]
    cfg = _cfg()
    _policy_run(tmp_path / "run", cfg, np.zeros(3))
    idle = f"tcp://127.0.0.1:{free_port()}"
    cases.append((["correct", str(tmp_path / "run"), "--bench", idle, "--timeout-s", "0.2", "--no-progress"],
                  f"no reply from {idle} within 0.2 s (3 tries); is the bench server running?"))
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("wavefront-rl: error: " + message), err
