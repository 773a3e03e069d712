"""Myopic phase diversity (estimators/myopic.py): its model is the bench's, and it recovers the
instrument errors it fits where nominal phase diversity is biased by them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import run_episode, run_episode_stepwise
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import MyopicConfig, PhaseDiversityConfig, fit_myopic
from wavefront_rl.estimators.closed_loop import images_from_observation
from wavefront_rl.estimators.myopic import myopic_model_images
from wavefront_rl.estimators.phase_diversity import fit_phase_diversity, model_images
from wavefront_rl.optics.mismatch import Mismatch, bench_images

P = EnvParams(n_modes=6, n_actuators=6, snr=None, rms_nm=60.0)
SCREENS = np.asarray(core.sample_screen(jax.random.PRNGKey(0), P, (3,)))


def test_model_is_the_nominal_one_at_zero_and_the_bench_elsewhere():
    x = jnp.asarray(SCREENS[0])
    np.testing.assert_allclose(myopic_model_images(x, jnp.zeros(3), P), model_images(x, P), atol=1e-6)
    bench = P.replace(mismatch=Mismatch(defocus_error=0.1, pixels_per_lambda_over_d=2.1,
                                        background=0.003))
    theta = jnp.array([0.1, np.log(2.1 / 2.0), 0.003])
    np.testing.assert_allclose(myopic_model_images(x, theta, P),
                               bench_images(bench.bench_optics, SCREENS[0]) + 0.003, atol=1e-6)


@pytest.mark.slow  # two compiled fits: about 20 s
def test_recovers_the_diversity_error_and_sampling_that_bias_nominal_pd():
    bench = P.replace(mismatch=Mismatch(defocus_error=0.1, pixels_per_lambda_over_d=2.1))
    obs = jax.vmap(lambda k, s: core.reset_to(k, s, bench)[0])(
        jax.random.split(jax.random.PRNGKey(1), 3), jnp.asarray(SCREENS))
    images = images_from_observation(obs, P)
    pd = PhaseDiversityConfig(n_starts=2, start_iterations=10, iterations=40)
    x_nominal, _ = jax.jit(lambda i: fit_phase_diversity(i, P, pd))(images)
    x, theta, _ = jax.jit(lambda i: fit_myopic(i, P, MyopicConfig(pd, iterations=160)))(images)
    theta = np.asarray(theta)
    np.testing.assert_allclose(theta[:, 0], 0.1, atol=0.01)
    np.testing.assert_allclose(np.exp(theta[:, 1]) * 2.0, 2.1, atol=0.01)
    err = np.linalg.norm(np.asarray(x) - SCREENS, axis=1)
    err_nominal = np.linalg.norm(np.asarray(x_nominal) - SCREENS, axis=1)
    # noise-free: the nominal fit is biased by 7-15 nm, the myopic one within 2.5 nm (below 0.002
    # nm after 160 iterations with jax 0.10.2; after 80, the slowest screen was still at 6.2 nm
    # with a diversity error of 0.065, where earlier jax versions had it at 1.9 nm)
    assert np.all(err < 2.5) and np.all(err_nominal > 3 * err), (err, err_nominal)


def test_stepwise_episode_is_the_compiled_one():
    p = EnvParams(n_modes=3, n_actuators=3)
    screens = core.sample_screen(jax.random.PRNGKey(2), p, (5,))
    act = jax.jit(lambda obs: -0.5 * obs[:, -3:] + 0.1)
    key = jax.random.PRNGKey(3)
    info0, infos = run_episode(act, p, screens, key)
    info0_s, infos_s = run_episode_stepwise(act, p, screens, key)
    for k in infos:
        np.testing.assert_allclose(infos_s[k], infos[k], atol=1e-6, err_msg=k)
    np.testing.assert_allclose(info0_s["strehl"], info0["strehl"], atol=1e-7)
