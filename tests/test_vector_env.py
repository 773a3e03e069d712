"""The Gymnasium vector environment against the functional core, and its infos on the autoreset step.

The throughput side (the vector environment at >= 70 % of ``jax.jit(jax.vmap(core.step))``) is
measured by ``benchmarks/simulator_throughput.py``; these tests pin the values and the Gymnasium
structure that its faster step must keep.
"""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wavefront_rl  # noqa: F401  (registers the environment)
from wavefront_rl.env import core
from wavefront_rl.env.gym_env import ENV_ID
from wavefront_rl.env.params import EnvParams

SMALL = dict(n_modes=6, n_actuators=5, episode_length=3)  # noisy (SNR 100), 3-step episodes
INFO_KEYS = ("strehl", "strehl_measured", "strehl_on_axis", "strehl_peak", "residual_rms_nm")


def core_reference(params: EnvParams, seed: int, n: int, actions):
    """What an ``n``-environment vector env reset with ``seed`` and stepped with ``actions`` must
    return, from the functional core and the documented keys (``env/gym_env.py``).

    The wrapper's key starts at ``PRNGKey(seed)`` and every reset and step consumes
    ``key, sub = split(key)``. A reset gives environment ``i`` the key ``split(sub, n)[i]``,
    split into ``k_screen, k_noise``: the screen is ``core.sample_screen(k_screen)``, the first
    observation ``core.reset_to(k_noise, screen)``. A step splits ``k_step, k_reset = split(sub)``,
    steps with ``split(k_step, n)`` and resets the finished episodes the same way from
    ``k_reset`` (SAME_STEP autoreset).

    Returns the first observation and, for each step, a dict of numpy arrays: ``obs`` (after any
    autoreset), ``reward``, ``done``, ``final_obs`` (before the autoreset), ``aberration_nm`` (the
    screens after the step) and the info entries.
    """
    screens = jax.jit(jax.vmap(lambda k: core.sample_screen(k, params)))
    reset_to = jax.jit(jax.vmap(lambda k, c: core.reset_to(k, c, params)[:2]))
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, params)))

    def reset(key):
        k_screen, k_noise = jnp.moveaxis(jax.vmap(jax.random.split)(jax.random.split(key, n)), 1, 0)
        return reset_to(k_noise, screens(k_screen))

    key = jax.random.PRNGKey(seed)
    key, sub = jax.random.split(key)
    obs, state = reset(sub)
    first, out = np.asarray(obs), []
    for a in actions:
        key, sub = jax.random.split(key)
        k_step, k_reset = jax.random.split(sub)
        obs, state, reward, term, trunc, info = step(jax.random.split(k_step, n), state, a)
        done = np.asarray(term | trunc)
        rec = {"reward": np.asarray(reward), "done": done, "final_obs": np.asarray(obs),
               **{k: np.asarray(v) for k, v in info.items()}}
        if done.any():
            obs, state = reset(k_reset)
            assert done.all()  # the episodes run in lockstep
        rec["obs"], rec["aberration_nm"] = np.asarray(obs), np.asarray(state.aberration_nm)
        out.append(rec)
    return first, out


@pytest.mark.parametrize("kwargs", [{}, SMALL], ids=["registered_defaults", "small"])
def test_vector_env_equals_the_functional_core(kwargs):
    """Two whole episodes and two steps of a third: the same observations, rewards, infos,
    ``final_obs`` and new screens as the core for the same keys, bit for bit (the same jit-compiled
    functions of the core, so the same float32 rounding), including both autoreset steps."""
    n, seed = 4, 11
    venv = gym.make_vec(ENV_ID, n, vectorization_mode="vector_entry_point", **kwargs)
    params = venv.unwrapped.params
    rng = np.random.default_rng(0)
    # beyond +-1 on purpose: clipped by the core, and the clipped command is in the observation
    actions = [rng.uniform(-1.5, 1.5, (n, params.n_actuators)).astype(np.float32)
               for _ in range(2 * params.episode_length + 2)]
    first, ref = core_reference(params, seed, n, actions)

    obs, info = venv.reset(seed=seed)
    np.testing.assert_array_equal(obs, first)
    n_done = 0
    for t, (a, r) in enumerate(zip(actions, ref)):
        obs, reward, term, trunc, infos = venv.step(a)
        assert obs.dtype == np.float32 and obs.shape == (n, params.observation_size), t
        np.testing.assert_array_equal(obs, r["obs"], err_msg=f"obs {t}")
        np.testing.assert_array_equal(reward, r["reward"], err_msg=f"reward {t}")
        np.testing.assert_array_equal(term | trunc, r["done"], err_msg=f"done {t}")
        assert not term.any()  # episodes are only ever truncated
        for k in INFO_KEYS:
            np.testing.assert_array_equal(infos[k], r[k], err_msg=f"{k} {t}")
        if not r["done"].any():
            assert not {"final_obs", "final_info", "aberration_nm"} & set(infos), t
            continue
        n_done += 1
        final = infos["final_obs"]
        assert final.dtype == object and final.shape == (n,)
        np.testing.assert_array_equal(np.stack(list(final)), r["final_obs"], err_msg=f"final_obs {t}")
        np.testing.assert_array_equal(infos["_final_obs"], True)
        np.testing.assert_array_equal(infos["aberration_nm"], r["aberration_nm"])
        np.testing.assert_array_equal(infos["_aberration_nm"], True)
        np.testing.assert_array_equal(infos["_final_info"], True)
        assert set(infos["final_info"]) == set(INFO_KEYS) | {f"_{k}" for k in INFO_KEYS}
        for k in INFO_KEYS:
            np.testing.assert_array_equal(infos["final_info"][k], r[k])
            np.testing.assert_array_equal(infos["final_info"][f"_{k}"], True)
        np.testing.assert_array_equal(obs[:, -params.n_actuators:], 0.0)  # already a new episode
        np.testing.assert_array_equal(final[0][-params.n_actuators:], np.clip(a[0], -1, 1))
    assert n_done == 2  # after steps episode_length and 2 episode_length


def test_partial_autoreset_leaves_the_other_environments():
    """Episodes out of step (only possible by setting the state by hand): the finished ones are
    reset and get their ``final_obs``, the others go on with ``None`` and a ``False`` mask."""
    n = 3
    venv = gym.make_vec(ENV_ID, n, vectorization_mode="vector_entry_point", **SMALL).unwrapped
    venv.reset(seed=0)
    venv._state = venv.state.replace(time=jnp.asarray([2, 0, 2], jnp.int32))
    old_screens = np.asarray(venv.state.aberration_nm)
    obs, _, _, trunc, infos = venv.step(np.full((n, 5), 0.25, np.float32))
    np.testing.assert_array_equal(trunc, [True, False, True])
    np.testing.assert_array_equal(infos["_final_obs"], trunc)
    assert infos["final_obs"][1] is None
    for i in (0, 2):
        np.testing.assert_allclose(infos["final_obs"][i][-5:], 0.25)
        np.testing.assert_array_equal(obs[i, -5:], 0.0)
    np.testing.assert_allclose(obs[1, -5:], 0.25)  # still the old episode
    np.testing.assert_array_equal(infos["aberration_nm"][1], old_screens[1])
    assert np.abs(infos["aberration_nm"][[0, 2]] - old_screens[[0, 2]]).max() > 1.0
    np.testing.assert_array_equal(np.asarray(venv.state.time), [0, 1, 0])


def test_step_rejects_bad_actions_before_stepping():
    """A bad action raises and consumes no key: the next good step is the one it would have been."""
    a = np.full((2, 5), 0.1, np.float32)
    ref = gym.make_vec(ENV_ID, 2, vectorization_mode="vector_entry_point", **SMALL)
    ref.reset(seed=3)
    expected = ref.step(a)[0]
    venv = gym.make_vec(ENV_ID, 2, vectorization_mode="vector_entry_point", **SMALL)
    venv.reset(seed=3)
    for bad, match in ((np.full((2, 5), np.nan, np.float32), "finite"),
                       (np.zeros((3, 5), np.float32), "num_envs=2"),
                       (np.zeros((2, 4), np.float32), "n_actuators=5")):
        with pytest.raises(ValueError, match=match):
            venv.step(bad)
    np.testing.assert_array_equal(venv.step(a)[0], expected)
