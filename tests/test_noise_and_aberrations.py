"""Detector noise statistics and the aberration sampler."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from wavefront_rl.env.core import sample_screen
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.aberrations import mode_bounds_nm, power_law_variance, sample_aberrations
from wavefront_rl.optics.noise import (
    GAUSSIAN_THRESHOLD,
    add_detector_noise,
    noisy_images,
    peak_photons,
    poisson_inverse_cdf,
)
from wavefront_rl.optics.threefry import key_words, threefry2x32, uniform_and_normal
from wavefront_rl.optics.zernike import radial_orders, zernike_basis


def test_threefry_matches_jax():
    """Our unrolled hash is bit-for-bit JAX's Threefry-2x32 (public jax.extend.random API)."""
    import jax.extend.random

    for seed in (0, 7, 2**31 - 1):
        key = jax.random.PRNGKey(seed)
        lo = jnp.arange(1000, dtype=jnp.uint32) * jnp.uint32(2654435761)
        hi = jnp.arange(1000, dtype=jnp.uint32) ^ jnp.uint32(0xDEADBEEF)
        ref = np.asarray(jax.extend.random.threefry_2x32(key, jnp.concatenate([lo, hi])))
        w0, w1 = threefry2x32(*key_words(key), lo, hi)
        np.testing.assert_array_equal(np.concatenate([np.asarray(w0), np.asarray(w1)]), ref)
    typed = jax.random.key(3)
    assert [int(w) for w in key_words(typed)] == [int(w) for w in jax.random.key_data(typed)]
    with pytest.raises(ValueError, match="threefry2x32 key"):
        key_words(jnp.zeros(4, jnp.uint32))


def test_uniform_and_normal_distributions():
    """KS tests against U[0, 1) and N(0, 1) (p > 1e-4), no correlation between the two words,
    and different keys give different streams."""
    u, z = uniform_and_normal(jax.random.PRNGKey(5), (400, 500))
    u, z = np.asarray(u, np.float64).ravel(), np.asarray(z, np.float64).ravel()
    assert u.min() >= 0.0 and u.max() < 1.0 and np.all(np.isfinite(z))
    assert stats.kstest(u, "uniform").pvalue > 1e-4
    assert stats.kstest(z, "norm").pvalue > 1e-4
    assert abs(np.corrcoef(u, z)[0, 1]) < 5 / np.sqrt(u.size)
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 5 / np.sqrt(u.size)
    u2, _ = uniform_and_normal(jax.random.PRNGKey(6), (400, 500))
    assert np.mean(np.asarray(u2).ravel() == u.astype(np.float32)) < 1e-3


@pytest.mark.parametrize("snr", [1.0, 10.0, 100.0, 1000.0])
def test_peak_photons_gives_snr(snr):
    n = peak_photons(snr, 1.0)
    assert n / np.sqrt(n + 1.0) == pytest.approx(snr, rel=1e-12)


@pytest.mark.parametrize("lam", [0.5, 3.0, 12.0, GAUSSIAN_THRESHOLD - 0.5, GAUSSIAN_THRESHOLD, 60.0, 1e4])
def test_pixel_mean_and_variance(lam):
    """Mean lam and variance lam + s^2 on both sides of the Gaussian threshold (5 sigma bounds)."""
    n, s = 400_000, 1.0
    x = np.asarray(add_detector_noise(jax.random.PRNGKey(1), jnp.full((n,), lam, jnp.float32), s), np.float64)
    var = lam + s * s
    assert abs(x.mean() - lam) < 5 * np.sqrt(var / n)
    # variance of the sample variance ~ 2 var^2 / n (plus excess kurtosis 1/lam of the Poisson part)
    assert abs(x.var() - var) < 5 * var * np.sqrt((2 + 1 / lam) / n)


@pytest.mark.parametrize("lam", [0.7, 4.0, 15.0])
def test_small_counts_are_exactly_poisson(lam):
    """Without read noise, below the threshold the counts are integers distributed as Poisson(lam)
    (chi-square goodness of fit, p > 1e-4)."""
    x = np.asarray(add_detector_noise(jax.random.PRNGKey(2), jnp.full((200_000,), lam, jnp.float32), 0.0))
    assert np.all(x == np.round(x))
    kmax = int(lam + 6 * np.sqrt(lam) + 5)
    observed = np.bincount(x.astype(int), minlength=kmax + 1)[: kmax + 1].astype(float)
    expected = stats.poisson.pmf(np.arange(kmax + 1), lam) * x.size
    keep = expected > 20
    chi2 = ((observed[keep] - expected[keep]) ** 2 / expected[keep]).sum()
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-4


def test_poisson_search_never_returns_the_truncation_length():
    """The float32 CDF levels off about 1e-7 below 1; a uniform in that gap must give a far-tail
    count (the cap floor(lam + 6 sqrt(lam) + 6), whose Poisson tail is < 1e-9), not the 55 of a
    search that ran off the end."""
    lam = jnp.linspace(0.0, GAUSSIAN_THRESHOLD - 0.01, 20_000, dtype=jnp.float32)
    top = jnp.full_like(lam, np.float32(1 - 2**-23))  # the largest uniform
    k = np.asarray(poisson_inverse_cdf(top, lam))
    cap = np.floor(np.asarray(lam) + 6 * np.sqrt(np.asarray(lam)) + 6)
    assert np.all(k <= cap) and k.max() < 55
    assert stats.poisson.sf(cap, np.asarray(lam, np.float64)).max() < 1e-9
    # and at u = 0 the smallest count, 0
    assert np.all(np.asarray(poisson_inverse_cdf(jnp.zeros_like(lam), lam)) == 0)


def test_unaberrated_peak_reaches_configured_snr():
    for snr in (10.0, 100.0):
        img = jnp.ones((50_000, 2, 1, 1))  # the unaberrated peak pixel, many realisations
        x = np.asarray(noisy_images(jax.random.PRNGKey(3), img, snr, 1.0))[:, 0, 0, 0]
        assert x.mean() / x.std() == pytest.approx(snr, rel=0.02)


def test_noise_free_when_snr_is_none():
    img = jnp.linspace(0, 1, 10)
    assert noisy_images(jax.random.PRNGKey(0), img, None, 1.0) is img


def test_power_law_variance_closed_forms():
    n = np.arange(1, 8)
    np.testing.assert_allclose(power_law_variance(n, 2.0), 1.0 / (n * (n + 2)), rtol=1e-12)
    np.testing.assert_allclose(power_law_variance(n, 0.0) / power_law_variance(1, 0.0), 1.0, rtol=1e-12)
    with pytest.raises(ValueError, match="psd_exponent"):
        power_law_variance(1, 4.0)


@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_variance_formula_against_random_power_law_screens(alpha):
    """Project random f^-alpha phase screens (FFT method) on the Zernike basis and compare the
    per-order variance, relative to radial order 2, with the formula; orders 2..5, 12 % tolerance
    (statistical error about 3 %, plus pupil pixelisation and the finite screen size)."""
    rng = np.random.default_rng(0)
    big, d = 256, 64  # screen side and pupil diameter in samples; 16 pupils per screen
    f = np.fft.fftfreq(big)
    fr = np.hypot(*np.meshgrid(f, f))
    fr[0, 0] = np.inf
    amp = fr ** (-alpha / 2)
    x = (np.arange(d) - (d - 1) / 2) / (d / 2)
    xx, yy = np.meshgrid(x, x)
    inside = xx**2 + yy**2 <= 1
    basis = zernike_basis(20, xx, yy)[:, inside]  # Noll 2..21: orders 1..5
    proj = np.linalg.pinv(basis.T)
    orders = radial_orders(20)
    coeffs = []
    for _ in range(60):
        noise = rng.normal(size=(big, big)) + 1j * rng.normal(size=(big, big))
        screen = np.fft.ifft2(noise * amp).real
        for i in range(4):
            for j in range(4):
                patch = screen[i * d : (i + 1) * d, j * d : (j + 1) * d][inside]
                coeffs.append(proj @ patch)
    var = np.var(np.array(coeffs), axis=0)
    per_order = np.array([var[orders == n].mean() for n in range(2, 6)])
    theory = power_law_variance(np.arange(2, 6), alpha)
    np.testing.assert_allclose(per_order / per_order[0], theory / theory[0], rtol=0.12)


def test_sampler_rms_cap_and_action_scale():
    params = EnvParams()
    n = 100_000
    key = jax.random.PRNGKey(7)
    uncapped = np.asarray(sample_aberrations(key, (n,), 21, 21, 125.0, params.psd_exponent, 500.0,
                                             tiptilt_cap_lambda_over_d=1e9))
    np.testing.assert_allclose(np.sqrt((uncapped.astype(np.float64) ** 2).sum(-1)), 125.0, rtol=1e-5)
    c = np.asarray(sample_screen(key, params, (n,)))
    assert np.abs(c[:, :2]).max() <= 500.0 / 8 + 1e-4
    np.testing.assert_array_equal(c[:, 2:], uncapped[:, 2:])  # the cap touches only tip and tilt
    rms = np.sqrt((c**2).sum(-1))
    assert rms.max() <= 125.0 + 1e-3
    # the cap lowers the RMS of some screens (measured 9.8 % at the default exponent)
    assert 0.05 < np.mean(rms < 124.99) < 0.2
    # coefficients beyond the default action scale: rare (measured 3.0e-5 of coefficients, 0.06 %
    # of screens, docs/physics.md)
    rate = np.mean(np.abs(c[:, : params.n_actuators]) > params.resolved_action_scale_nm)
    assert 0 < rate < 2e-4


def test_mode_bounds_expected_rms():
    b = mode_bounds_nm(27, 21, 125.0, 1.0)
    assert np.sqrt((b[:21] ** 2 / 3).sum()) == pytest.approx(125.0)
    assert np.all(np.diff(b[radial_orders(27).argsort(kind="stable")]) <= 1e-12)  # non-increasing with order
