"""Baselines: maximum-likelihood and linear phase diversity, the oracle and the Cramer-Rao bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_metrics, benchmark_screens, run_episode, benchmark_keys
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import (LinearPhaseDiversity, PhaseDiversity, PhaseDiversityConfig,
                                     cramer_rao_bound, fisher_information, images_from_observation,
                                     oracle_policy_for)
from wavefront_rl.estimators.phase_diversity import negative_log_likelihood
from wavefront_rl.optics.instrument import images_peak_units, strehl_exact
from wavefront_rl.optics.noise import noisy_images, peak_photons

SMALL = EnvParams(n_modes=6, n_actuators=6, rms_nm=60.0)


@pytest.mark.parametrize("likelihood", ["poisson", "gaussian", "least_squares"])
def test_likelihood_gradient_matches_finite_differences(likelihood):
    p = SMALL
    truth = benchmark_screens(p)[0]
    img = noisy_images(jax.random.PRNGKey(1), images_peak_units(p.instrument, truth), p.snr, p.read_noise_e)
    x = truth + jnp.array([5.0, -3.0, 4.0, 2.0, -6.0, 1.0])
    f = jax.jit(lambda c: negative_log_likelihood(c, img, p, likelihood))
    grad = np.asarray(jax.grad(lambda c: negative_log_likelihood(c, img, p, likelihood))(x))
    h = 0.25  # nm: float32 NLL differences stay far above rounding, curvature error is O(h^2)
    fd = np.array([(float(f(x + h * e)) - float(f(x - h * e))) / (2 * h) for e in np.eye(6, dtype=np.float32)])
    np.testing.assert_allclose(grad, fd, rtol=2e-2, atol=2e-3 * np.abs(fd).max())


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_phase_diversity_recovers_known_coefficients_noise_free():
    p = SMALL.replace(snr=None)
    truth = benchmark_screens(p)[:6]
    est = PhaseDiversity(p, PhaseDiversityConfig(n_starts=8, iterations=80))
    x = np.asarray(est.estimate_residual_nm(np.asarray(images_peak_units(p.instrument, truth))))
    err = np.sqrt(np.sum((x - np.asarray(truth)) ** 2, axis=1))
    assert err.max() < 0.1, err


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_phase_diversity_closed_loop_at_snr_100_reaches_the_noise():
    p = SMALL
    screens = benchmark_screens(p)[:12]
    act = PhaseDiversity(p, PhaseDiversityConfig(n_starts=4, iterations=40)).policy()
    info0, infos = jax.jit(lambda s: run_episode(act, p, s, benchmark_keys()[1]))(screens)
    assert float(info0["strehl"].mean()) < 0.6
    assert float(infos["strehl"][-1].mean()) > 0.995
    # the last estimate is made from noisy images: its error should be near the bound
    bound = cramer_rao_bound(p, 0.0)["residual_nm"]
    assert float(np.median(infos["residual_rms_nm"][-1])) < 3.0 * bound


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_linear_estimator_is_first_order_exact_and_converges_when_small():
    p = SMALL.replace(snr=None)
    est = LinearPhaseDiversity(p, regularization=1e-6)
    small = jnp.array([[1.0, -0.5, 0.8, 0.3, -0.7, 0.4]])  # nm: deep in the linear regime
    x = np.asarray(est.estimate_residual_nm(np.asarray(images_peak_units(p.instrument, small))))
    np.testing.assert_allclose(x, small, rtol=0.05, atol=0.02)
    p30 = SMALL.replace(rms_nm=20.0)
    m = jax.jit(lambda: benchmark_metrics(LinearPhaseDiversity(p30).policy(), p30))()
    per_step = np.asarray(m["bench_strehl_per_step"])
    assert per_step[-1] > 0.99 and per_step[-1] > per_step[0]


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_oracle_is_perfect_on_controllable_modes():
    p = EnvParams(n_modes=8, n_actuators=5, rms_nm=80.0)
    screens = benchmark_screens(p)[:10]
    _, infos = run_episode(oracle_policy_for(screens, p), p, screens, benchmark_keys()[1])
    uncontrolled = screens.at[:, :5].set(0.0)
    np.testing.assert_allclose(np.asarray(infos["strehl"][-1]), np.asarray(strehl_exact(p.instrument, uncontrolled)),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(infos["residual_rms_nm"][0]),
                               np.sqrt(np.sum(np.asarray(uncontrolled) ** 2, axis=1)), rtol=1e-4)


def _images_numpy(inst, coeffs_nm):
    """Both images in peak units, float64 numpy (independent of the JAX code path)."""
    basis = np.asarray(inst.basis_rad_per_nm, np.float64).reshape(-1, inst.n_pupil, inst.n_pupil)
    phase = np.tensordot(coeffs_nm, basis, axes=(0, 0))
    a = np.asarray(inst.mft, np.complex128)
    field = np.asarray(inst.aperture, np.float64) * np.exp(1j * phase)
    out = []
    for f in (field, field * np.asarray(inst.diversity, np.complex128)):
        out.append(np.abs(a @ f @ a.T) ** 2 * inst.intensity_to_peak)
    return np.stack(out)


def test_fisher_matrix_two_modes_against_direct_numerical_computation():
    p = EnvParams(n_modes=2, n_actuators=2, rms_nm=20.0, snr=50.0, read_noise_e=2.0)
    x = np.array([12.0, -7.0])
    n = peak_photons(50.0, 2.0)
    h = 1e-3
    d = [(_images_numpy(p.instrument, x + h * e) - _images_numpy(p.instrument, x - h * e)).ravel() * n / (2 * h)
         for e in np.eye(2)]
    var = _images_numpy(p.instrument, x).ravel() * n + 4.0
    direct = np.array([[np.sum(d[i] * d[j] / var) for j in range(2)] for i in range(2)])
    fim = np.asarray(fisher_information(jnp.asarray(x, jnp.float32), p), np.float64)
    np.testing.assert_allclose(fim, direct, rtol=2e-3)


def test_bound_variance_falls_as_one_over_snr_squared_when_photon_noise_dominates():
    p = EnvParams(n_modes=6, n_actuators=6)
    v = {s: cramer_rao_bound(p.replace(snr=s), 5.0, n_screens=8)["residual_nm"] ** 2 for s in (300.0, 1000.0)}
    assert v[300.0] / v[1000.0] == pytest.approx((1000.0 / 300.0) ** 2, rel=0.02)
    with pytest.raises(ValueError, match="snr"):
        fisher_information(jnp.zeros(6), p.replace(snr=None))


def test_estimators_reject_bad_images_and_settings():
    p = SMALL
    good = np.asarray(images_peak_units(p.instrument, jnp.zeros((1, 6))))
    for est in (PhaseDiversity(p, PhaseDiversityConfig(n_starts=2, iterations=2)), LinearPhaseDiversity(p)):
        with pytest.raises(ValueError, match=r"images_peak must have shape \(n, 2, 16, 16\)"):
            est.estimate_residual_nm(good[:, 0])
        bad = good.copy()
        bad[0, 0, 3, 3] = np.nan
        with pytest.raises(ValueError, match="finite"):
            est.estimate_residual_nm(bad)
    for kw, name in ((dict(n_starts=0), "n_starts"), (dict(likelihood="l2"), "likelihood"),
                     (dict(iterations=-1), "iterations"), (dict(linesearch="newton"), "linesearch")):
        with pytest.raises(ValueError, match=name):
            PhaseDiversityConfig(**kw)
    with pytest.raises(ValueError, match="regularization"):
        LinearPhaseDiversity(p, regularization=-1.0)


def test_images_from_observation_undoes_the_normalisation():
    p = SMALL.replace(normalization="per_image", snr=None)
    c = benchmark_screens(p)[:2]
    obs, _, _ = jax.vmap(lambda k, a: core.reset_to(k, a, p))(jax.random.split(jax.random.PRNGKey(0), 2), c)
    np.testing.assert_allclose(np.asarray(images_from_observation(obs, p)),
                               np.asarray(images_peak_units(p.instrument, c)), atol=1e-6)
