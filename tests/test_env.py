"""The functional environment, the Gymnasium wrappers and their bad-input errors."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import wavefront_rl  # noqa: F401  (registers the environment)
from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_screens, classify_wrapping, wrapping_summary
from wavefront_rl.env.gym_env import ENV_ID, PhaseDiversityEnv
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import images_peak_units, strehl_from_images


def test_perfect_correction_noise_free():
    params = EnvParams(snr=None)
    screens = np.asarray(benchmark_screens(params))
    action = np.asarray(core.perfect_action(screens, params))
    ok = np.all(np.abs(action) <= 1, axis=1)  # the rare screens beyond the action scale are skipped
    assert ok.sum() >= 95
    _, state, _ = jax.vmap(lambda c: core.reset_to(jax.random.PRNGKey(0), c, params))(screens[ok])
    _, _, reward, _, _, info = jax.vmap(lambda s, a: core.step(jax.random.PRNGKey(1), s, a, params))(
        state, action[ok])
    np.testing.assert_allclose(np.asarray(info["strehl"]), 1.0, atol=1e-5)
    assert np.all(np.asarray(reward) > -1e-2) and np.all(np.asarray(reward) <= 0)
    np.testing.assert_allclose(np.asarray(info["residual_rms_nm"]), 0.0, atol=1e-3)


def test_uncorrectable_remainder_sets_the_strehl():
    params = EnvParams(n_modes=27, n_actuators=21, snr=None)
    screens = np.asarray(benchmark_screens(params))[:20]
    action = np.clip(np.asarray(core.perfect_action(screens, params)), -1, 1)
    _, state, _ = jax.vmap(lambda c: core.reset_to(jax.random.PRNGKey(0), c, params))(screens)
    _, _, _, _, _, info = jax.vmap(lambda s, a: core.step(jax.random.PRNGKey(1), s, a, params))(state, action)
    remainder = screens + np.asarray(core.dm_shape_nm(action, params))
    expected = np.asarray(strehl_from_images(images_peak_units(params.instrument, remainder)))
    np.testing.assert_allclose(np.asarray(info["strehl"]), expected, atol=1e-5)
    assert np.all(expected < 0.99)  # the 6 extra modes really degrade the image


def test_residual_wrapping_matches_numpy_and_tells_wrapped_from_large():
    params = EnvParams(snr=None, action_scale_nm=400.0)
    screens = np.asarray(benchmark_screens(params))[:8]
    # corrected: nothing left, nothing wrapped
    done = core.residual_wrapping(screens, core.perfect_action(screens, params), params)
    np.testing.assert_allclose(np.asarray(done["rms_nm"]), 0.0, atol=1e-2)
    assert np.all(np.asarray(done["wrapped_fraction"]) == 0)
    # the entrance screens and, on a flat wavefront, 400 nm RMS of defocus on the DM (2.8 waves
    # peak to valley): against a numpy computation of the same definitions, in float64
    action = np.zeros((9, params.n_actuators), np.float32)
    action[8, 2] = 1.0  # Noll 4
    aberration = np.concatenate([screens, np.zeros((1, params.n_modes), np.float32)])
    got = {k: np.asarray(v) for k, v in core.residual_wrapping(aberration, action, params).items()}
    inst = params.instrument
    res = aberration.astype(np.float64) + action * params.resolved_action_scale_nm
    inside = inst.aperture > 0.5
    phase = (res @ inst.basis_rad_per_nm.astype(np.float64))[:, inside.ravel()]
    phase -= phase.mean(axis=1, keepdims=True)
    centre = np.angle(np.exp(1j * phase).mean(axis=1, keepdims=True))
    wrapped = np.angle(np.exp(1j * (phase - centre))) + centre
    nm = params.wavelength_nm / (2 * np.pi)
    np.testing.assert_allclose(got["rms_nm"], phase.std(axis=1) * nm, rtol=1e-4)
    np.testing.assert_allclose(got["wrapped_rms_nm"], wrapped.std(axis=1) * nm, rtol=1e-3)
    np.testing.assert_allclose(got["wrapped_fraction"], (np.abs(phase - centre) > np.pi).mean(axis=1),
                               atol=2.0 / inside.sum())
    # the defocus spreads over several waves: it reaches half a wave but is not wrapped (its
    # images are far from corrected: the wrapped RMS is above lambda/8); nor are the entrance screens
    is_wrapped, half_wave = (np.asarray(x) for x in classify_wrapping(got, params.wavelength_nm))
    assert got["rms_nm"][8] == pytest.approx(400.0, rel=0.05) and half_wave[8] and not is_wrapped[8]
    assert not is_wrapped.any()


def test_wrapping_classification_and_summary():
    w = {"rms_nm": np.array([120.0, 125.0, 40.0, 130.0]), "wrapped_rms_nm": np.array([40.0, 120.0, 40.0, 70.0]),
         "wrapped_fraction": np.array([0.03, 0.3, 0.0, 0.05])}
    # wrapped: at most half the RMS modulo one wave, and at most lambda/8 (62.5 nm) of it
    wrapped, half_wave = classify_wrapping(w, 500.0)
    assert list(wrapped) == [True, False, False, False] and list(half_wave) == [True, True, False, True]
    s = wrapping_summary(wrapped, half_wave, np.array([0.8, 0.2, 0.9, 0.3]))
    assert s["wrapped_screens"] == 0.25 and s["half_wave_screens"] == 0.75
    assert s["strehl_wrapped_mean"] == pytest.approx(0.8)
    assert s["strehl_unwrapped_mean"] == pytest.approx((0.2 + 0.9 + 0.3) / 3)
    assert s["strehl_half_wave_mean"] == pytest.approx((0.8 + 0.2 + 0.3) / 3)
    none = wrapping_summary(np.zeros(3, bool), np.zeros(3, bool), np.ones(3))
    assert none["strehl_wrapped_mean"] is None and none["wrapped_screens"] == 0.0


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_reward_finite_and_bounded_even_at_low_snr():
    params = EnvParams(snr=1.0)
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    obs, state = jax.vmap(core.reset, in_axes=(0, None))(keys, params)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (256, 21), minval=-3, maxval=3)
    obs, _, reward, _, _, info = jax.vmap(lambda k, s, a: core.step(k, s, a, params))(keys, state, acts)
    r = np.asarray(reward)
    assert np.all(np.isfinite(r)) and r.min() >= -1 and r.max() <= 0
    low, high = core.observation_bounds(params)
    o = np.asarray(obs)
    assert np.all(o >= low) and np.all(o <= high)
    np.testing.assert_array_equal(o[:, -21:], np.clip(np.asarray(acts), -1, 1))  # previous command


@pytest.mark.parametrize("definition", ["on_axis", "peak"])
@pytest.mark.parametrize("normalization", ["common", "per_image"])
def test_measured_strehl_is_read_from_the_observed_in_focus_image(normalization, definition):
    """strehl_measured = the observed in-focus pixel on the optical axis ("on_axis") or the
    observed in-focus maximum ("peak"; channel 0 is never rescaled); at SNR 1e4 it is within
    2 % of the noise-free SR, at SNR 3 it scatters but stays <= 3."""
    for snr, tol in ((1e4, 0.02), (3.0, None)):
        params = EnvParams(snr=snr, normalization=normalization, strehl_definition=definition)
        keys = jax.random.split(jax.random.PRNGKey(4), 128)
        obs, state = jax.vmap(core.reset, in_axes=(0, None))(keys, params)
        zero = jnp.zeros((128, params.n_actuators))
        obs, strehls = jax.vmap(lambda k, c, a: core.observe(k, c, a, params))(
            keys, state.aberration_nm, zero)
        sr, sr_meas = np.asarray(strehls["strehl"]), np.asarray(strehls["strehl_measured"])
        m = params.detector_pixels
        in_focus = np.asarray(obs)[:, : m * m]
        expected = in_focus[:, (m // 2) * m + m // 2] if definition == "on_axis" else in_focus.max(axis=1)
        np.testing.assert_array_equal(sr_meas, expected)
        np.testing.assert_array_equal(sr, np.asarray(strehls[f"strehl_{definition}"]))
        if tol is not None:
            np.testing.assert_allclose(sr_meas, sr, rtol=tol, atol=2e-3)
        else:
            assert sr_meas.max() <= core.IMAGE_HIGH
            assert np.std(sr_meas - sr) > 0.05


def test_episodes_truncate_and_screens_are_static():
    env = gym.make(ENV_ID, episode_length=3)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs[-21:], 0.0)
    first = info["aberration_nm"]
    for t in range(3):
        obs, r, term, trunc, info = env.step(np.zeros(21, np.float32))
        assert not term and trunc == (t == 2)
    assert info["residual_rms_nm"] == pytest.approx(np.linalg.norm(first), rel=1e-5)
    _, info2 = env.reset()
    assert np.abs(info2["aberration_nm"] - first).max() > 1.0  # a new screen at each reset


@pytest.mark.slow  # op-by-op (eager) core calls: about 14 s of CPU; make test-all and CI run it
def test_functional_core_and_wrappers_agree():
    params = EnvParams()
    env = PhaseDiversityEnv()
    obs_w, _ = env.reset(seed=42)
    key = jax.random.PRNGKey(42)
    key, sub = jax.random.split(key)
    obs_c, state = core.reset(sub, params)
    # same screen and noise; jit-compiled and eager XLA may round float32 sums differently
    np.testing.assert_allclose(obs_w, np.asarray(obs_c), rtol=0, atol=1e-6)
    a = np.linspace(-0.5, 0.5, 21).astype(np.float32)
    obs_w, r_w, *_ = env.step(a)
    key, sub = jax.random.split(key)
    obs_c, state, r_c, *_ = core.step(sub, state, a, params)
    np.testing.assert_allclose(obs_w, np.asarray(obs_c), rtol=0, atol=1e-6)
    assert r_w == pytest.approx(float(r_c))
    # the vector environment: same core, same keys
    venv = gym.make_vec(ENV_ID, 3, vectorization_mode="vector_entry_point")
    obs_v, _ = venv.reset(seed=5)
    key, sub = jax.random.split(jax.random.PRNGKey(5))
    keys = jax.random.split(sub, 3)
    def single(k):
        k_screen, k_noise = jax.random.split(k)
        return core.reset_to(k_noise, core.sample_screen(k_screen, params), params)[0]
    # same screens and noise; the batched GEMM may sum in another order (float32 rounding only)
    np.testing.assert_allclose(obs_v, np.asarray(jax.vmap(single)(keys)), rtol=0, atol=1e-6)


def test_replayed_aberration():
    env = PhaseDiversityEnv(snr=None)
    c = np.asarray(benchmark_screens(EnvParams()))[0]
    obs, info = env.reset(seed=0, options={"aberration_nm": c})
    np.testing.assert_allclose(info["aberration_nm"], c)
    expected = np.asarray(images_peak_units(env.params.instrument, c)).ravel()
    np.testing.assert_allclose(obs[:512], expected, atol=1e-6)


def test_gymnasium_checker_and_registration():
    env = gym.make(ENV_ID, n_modes=10, n_actuators=10, snr=30.0)
    check_env(env.unwrapped)
    assert env.observation_space.shape == (2 * 256 + 10,)
    assert env.action_space.shape == (10,)
    frame = PhaseDiversityEnv(render_mode="rgb_array")
    frame.reset(seed=0)
    assert frame.render().shape == (128, 264, 3)


def test_vector_env_autoreset_same_step():
    venv = gym.make_vec(ENV_ID, 4, vectorization_mode="vector_entry_point", episode_length=2)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, info = venv.reset(seed=1)
    first = info["aberration_nm"].copy()
    obs1, _, _, trunc, info = venv.step(np.zeros((4, 21), np.float32))
    assert not trunc.any() and "final_obs" not in info
    obs2, rew, term, trunc, info = venv.step(np.full((4, 21), 0.1, np.float32))
    assert trunc.all() and not term.any()
    assert info["final_obs"][0].shape == (533,)
    np.testing.assert_allclose(info["final_obs"][0][-21:], 0.1)
    np.testing.assert_array_equal(obs2[:, -21:], 0.0)  # already the first observation of a new episode
    assert np.abs(info["aberration_nm"] - first).max() > 1.0
    assert info["final_info"]["strehl"].shape == (4,)


def test_benchmark_is_deterministic():
    a = np.asarray(benchmark_screens(EnvParams()))
    b = np.asarray(benchmark_screens(EnvParams()))
    assert a.shape == (100, 21)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - np.asarray(benchmark_screens(EnvParams(), seed=1))).max() > 1.0


def test_numpy_scalars_become_python_numbers():
    """A value read from an array is accepted and stored as a Python number, so the parameters
    hash, compare and serialise like the defaults; a numpy bool or a non-integral float is not."""
    from wavefront_rl.agents.ppo import PPOConfig

    p = EnvParams(n_modes=np.int64(21), rms_nm=np.float32(125.0), snr=np.float64(100.0))
    assert p == EnvParams() and hash(p) == hash(EnvParams())
    assert type(p.n_modes) is int and type(p.rms_nm) is float
    c = PPOConfig(num_envs=np.int32(800), learning_rate=np.float64(1e-3))
    assert c == PPOConfig() and type(c.num_envs) is int
    with pytest.raises(ValueError, match="n_modes"):
        EnvParams(n_modes=np.float64(2.5))
    with pytest.raises(ValueError, match="episode_length"):
        EnvParams(episode_length=np.bool_(True))


@pytest.mark.parametrize("kwargs,name", [
    ({"n_actuators": 22}, "n_actuators"),
    ({"n_modes": 0}, "n_modes"),
    ({"n_modes": -3}, "n_modes"),
    ({"rms_nm": -1.0}, "rms_nm"),
    ({"rms_nm": 6e4}, "rms_nm"),  # above 100 wavelengths
    ({"action_scale_nm": 1e5}, "action_scale_nm"),
    ({"snr": 0.0}, "snr"),
    ({"snr": -5.0}, "snr"),
    ({"episode_length": 0}, "episode_length"),
    ({"detector_pixels": 1}, "detector_pixels"),
    ({"pixels_per_lambda_over_d": 0.0}, "pixels_per_lambda_over_d"),
    ({"normalization": "sum"}, "normalization"),
    ({"rms_nm": float("nan")}, "rms_nm"),
    ({"not_a_parameter": 1}, "unknown environment parameter"),
])
def test_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        gym.make(ENV_ID, **kwargs)


def test_bad_actions_and_aberrations():
    env = PhaseDiversityEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="n_actuators=21"):
        env.step(np.zeros(20))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(21, np.nan))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(21, np.inf))
    obs, *_ = env.step(np.full(21, 5.0))  # finite out-of-range: clipped
    np.testing.assert_array_equal(obs[-21:], 1.0)
    with pytest.raises(ValueError, match="n_modes=21"):
        env.reset(options={"aberration_nm": np.zeros(20)})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"aberration_nm": np.full(21, np.nan)})
    with pytest.raises(ValueError, match="at most 100 wavelengths"):
        env.reset(options={"aberration_nm": np.full(21, 2e4)})  # 92 um RMS
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"screen": 1})
    venv = gym.make_vec(ENV_ID, 2, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="num_envs=2"):
        venv.step(np.zeros((3, 21)))


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_host_and_jax_evaluators_see_the_same_episode():
    """The SB3-style host evaluator and the in-training JAX evaluator share screens and noise."""
    from wavefront_rl.env.benchmark import benchmark_keys, evaluate_host_policy, run_episode

    params = EnvParams(n_modes=6, n_actuators=6)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(params.observation_size, 6)) * 0.05, jnp.float32)
    act = lambda obs: jnp.tanh(obs @ w)
    screens = benchmark_screens(params)
    _, infos = jax.jit(lambda s, k: run_episode(act, params, s, k))(screens, benchmark_keys()[1])
    host = evaluate_host_policy(lambda o: np.asarray(act(jnp.asarray(o))), params)
    np.testing.assert_allclose(host["strehl"], np.asarray(infos["strehl"][-1]), atol=1e-5)
    np.testing.assert_allclose(host["strehl_measured"], np.asarray(infos["strehl_measured"][-1]), atol=1e-5)
    assert host["strehl_per_step"].shape == (4, 100)
