"""Stable-Baselines3 works unchanged on the Gymnasium environment and through the batched adapter.

The adapter is tested for what it returns, step by step, against the functional core (a few
seconds); the one test that trains SB3 long enough to learn (4096 steps of the 3-mode problem)
is marked ``slow``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the optional extra; CI installs it
import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import VecCheckNan, VecEnv, VecMonitor

import wavefront_rl  # noqa: F401
from wavefront_rl.env import core
from wavefront_rl.env.benchmark import evaluate_host_policy
from wavefront_rl.env.gym_env import ENV_ID
from wavefront_rl.env.params import EnvParams
from wavefront_rl.env.sb3 import SB3VecEnv

#: The paper's PPO hyperparameters in SB3's names. Its learning rate decays linearly from 1e-3
#: over 10 M steps; over the few thousand steps of these tests that is 1e-3 to within 0.1 %.
PAPER_PPO = dict(
    n_steps=500, batch_size=500, n_epochs=10, gamma=0.0, gae_lambda=0.95, clip_range=0.2,
    ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, learning_rate=1e-3,
    policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
    device="cpu", verbose=0,
)


def test_sb3_on_gymnasium_env():
    env = gym.make(ENV_ID, n_modes=3, n_actuators=3)
    sb3_check_env(env.unwrapped)
    model = PPO("MlpPolicy", env, seed=0, **{**PAPER_PPO, "n_steps": 64, "batch_size": 32, "n_epochs": 1})
    model.learn(128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == (3,)


SMALL = dict(n_modes=3, n_actuators=3, episode_length=3)  # noisy (SNR 100), 3-step episodes
INFO_KEYS = ("strehl", "strehl_measured", "strehl_on_axis", "strehl_peak", "residual_rms_nm")


def core_reference(params, seed, n, plan):
    """What an ``n``-environment vector env seeded with ``seed`` must return, from the functional
    core and the key convention of ``env/gym_env.py``: the wrapper's key starts at
    ``PRNGKey(seed)`` and every reset and step consumes ``key, sub = split(key)`` (its module
    docstring); a reset hands ``split(sub, n)`` to ``core.reset``; a step splits
    ``k_step, k_reset = split(sub)``, steps with ``split(k_step, n)`` and resets the finished
    episodes (SAME_STEP autoreset) with ``split(k_reset, n)`` (its ``vec_step``). ``plan`` is a
    list of ``"reset"`` or ``(n, n_actuators)`` actions.

    Returns a list with, for each entry of ``plan`` and the first reset, a dict of numpy arrays:
    ``obs`` (after any autoreset), and for steps ``reward``, ``done``, ``final_obs`` (before
    the autoreset) and the info entries.
    """
    reset = jax.jit(jax.vmap(lambda k: core.reset(k, params)))
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, params)))
    key = jax.random.PRNGKey(seed)

    def next_key():
        nonlocal key
        key, sub = jax.random.split(key)
        return sub

    obs, state = reset(jax.random.split(next_key(), n))
    out = [{"obs": np.asarray(obs)}]
    for item in plan:
        if isinstance(item, str):
            obs, state = reset(jax.random.split(next_key(), n))
            out.append({"obs": np.asarray(obs)})
            continue
        k_step, k_reset = jax.random.split(next_key())
        obs, state, reward, term, trunc, info = step(jax.random.split(k_step, n), state,
                                                     jnp.asarray(item))
        done = np.asarray(term | trunc)
        rec = {"reward": np.asarray(reward), "done": done, "final_obs": np.asarray(obs),
               **{k: np.asarray(v) for k, v in info.items()}}
        if done.any():
            r_obs, r_state = reset(jax.random.split(k_reset, n))
            pick = lambda new, old: jnp.where(done.reshape((n,) + (1,) * (old.ndim - 1)), new, old)
            obs, state = pick(r_obs, obs), jax.tree.map(pick, r_state, state)
        rec["obs"] = np.asarray(obs)
        out.append(rec)
    return out


def test_adapter_equals_the_functional_core():
    """Same observations, rewards, dones, infos and resets as the core for the same keys,
    SB3's conventions on the last step of an episode, and SB3's VecEnv API."""
    n, seed = 4, 7
    venv = SB3VecEnv(n, **SMALL)
    params = venv.params
    assert isinstance(venv, VecEnv) and venv.num_envs == n
    assert venv.observation_space.shape == (params.observation_size,)
    assert venv.action_space.shape == (3,) and venv.action_space.low.min() == -1.0
    rng = np.random.default_rng(0)
    act = lambda: rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)  # beyond +-1: clipped
    # two whole episodes and one step, a reset mid-episode (the key stream goes on), two steps
    plan = [act() for _ in range(7)] + ["reset"] + [act() for _ in range(2)]
    ref = core_reference(params, seed, n, plan)

    assert venv.seed(seed) == [seed] * n  # SB3 seeds, then resets
    got = [venv.reset()]
    for item in plan:
        got.append(venv.reset() if isinstance(item, str) else venv.step(item))
    n_done = 0
    for t, (g, r) in enumerate(zip(got, ref)):
        obs = g if isinstance(g, np.ndarray) else g[0]
        assert obs.dtype == np.float32 and obs.shape == (n, params.observation_size), t
        assert obs.flags.writeable, t  # torch refuses read-only buffers
        # same screens and noise; another compiled program may round float32 sums differently
        np.testing.assert_allclose(obs, r["obs"], rtol=0, atol=1e-6, err_msg=f"obs {t}")
        assert all(venv.observation_space.contains(o) for o in obs), t
        if isinstance(g, np.ndarray):  # a reset
            np.testing.assert_array_equal(obs[:, -3:], 0.0)
            continue
        _, rewards, dones, infos = g
        assert rewards.dtype == np.float32 and dones.dtype == bool, t
        np.testing.assert_allclose(rewards, r["reward"], rtol=0, atol=1e-6, err_msg=f"reward {t}")
        np.testing.assert_array_equal(dones, r["done"], err_msg=f"dones {t}")
        assert isinstance(infos, list) and len(infos) == n
        for i, info in enumerate(infos):
            for k in INFO_KEYS:
                assert isinstance(info[k], float), (t, i, k)
                np.testing.assert_allclose(info[k], r[k][i], rtol=1e-5, atol=1e-6, err_msg=f"{k} {t}")
            if dones[i]:
                n_done += 1
                np.testing.assert_allclose(info["terminal_observation"], r["final_obs"][i], rtol=0,
                                           atol=1e-6, err_msg=f"terminal_observation {t}")
                assert info["TimeLimit.truncated"] is True  # truncated, never terminated
                np.testing.assert_array_equal(obs[i, -3:], 0.0)  # already the new episode
                assert np.abs(info["terminal_observation"][-3:]).max() > 0  # the last command
            else:
                assert "terminal_observation" not in info and "TimeLimit.truncated" not in info
    assert n_done == 2 * n  # the episodes ended after steps 3 and 6
    assert venv.get_attr("params") == [params] * n
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * n


def test_sb3_ppo_runs_on_the_adapter():
    """SB3's PPO accepts the adapter (behind SB3's own NaN check and monitor wrappers): a few
    hundred steps, just to show that the API fits; learning is the slow test's business."""
    venv = VecMonitor(VecCheckNan(SB3VecEnv(4, **SMALL), raise_exception=True))
    model = PPO("MlpPolicy", venv, seed=0, **{**PAPER_PPO, "n_steps": 32,
                                             "batch_size": 64, "n_epochs": 2})
    model.learn(256)
    assert model.num_timesteps == 256
    lengths = [ep["l"] for ep in model.ep_info_buffer]
    assert len(lengths) == 4 * (64 // 3) and set(lengths) == {3}  # 64 steps per env: 21 episodes
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (4, 3)


@pytest.mark.slow
def test_sb3_ppo_through_adapter_improves_benchmark():
    """SB3's PPO learns through the adapter: the paper's hyperparameters (gamma 0, 10 epochs, clip
    0.2, 64-64 tanh networks, learning rate 1e-3) on the 3-mode problem, 16 envs x 64 steps per
    update (the paper's 500 would make each update 8x longer), 4 updates (4096 steps).
    Measured: 0.228 -> 0.737 (seed 0), 0.228 -> 0.700 (seed 1), in about 25 s with the compile;
    10 updates reach 0.93-0.94."""
    torch.manual_seed(0)
    small = dict(n_modes=3, n_actuators=3)
    venv = SB3VecEnv(16, seed=0, **small)
    model = PPO("MlpPolicy", venv, seed=0, **{**PAPER_PPO, "n_steps": 64, "batch_size": 256})
    params = EnvParams(**small)
    act = lambda obs: model.predict(obs, deterministic=True)[0]
    before = evaluate_host_policy(act, params)["strehl"].mean()
    model.learn(4 * 16 * 64)
    after = evaluate_host_policy(act, params)["strehl"].mean()
    print(f"SB3 benchmark SR before {before:.4f} after {after:.4f}")
    assert after >= before + 0.3
