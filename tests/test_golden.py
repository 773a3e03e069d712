"""Golden values of the published benchmark: its 100 screens and its noise realisation.

Every run is scored on the same 100 screens and the same detector noise (``env/benchmark.py``),
drawn from JAX's Threefry streams: ``PRNGKey(2024)`` split into a screen key and a noise key,
``jax.random.uniform`` for the screens, ``fold_in`` / ``split`` for the per-step, per-screen noise
keys, and our Threefry helper (``optics/threefry.py``) for the per-pixel draws. A dependency
update that changed any of these (as JAX 0.5.0 did, by switching ``jax_threefry_partitionable``
on) would silently move every published number; these tests make it fail loudly.

The random draws are pinned exactly, by SHA-256: the keys, the random bits, the Threefry words
and the uniforms made of them (exact bit operations). What is computed from them in floating point
is pinned by rounded values: the screens (each is rescaled by its norm, a sum whose last bits
depend on the XLA version: JAX 0.5.0 and 0.10.2 draw the same uniforms but give 581 of the 2100
screen values 1-3 ulp apart), the normals and the observations (the optics' matrix products).
A new random stream moves these statistics by orders of magnitude more than their tolerances.
"""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import (BENCHMARK_SEED, BENCHMARK_SIZE, benchmark_keys,
                                        benchmark_screens, episode_noise_keys)
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.threefry import key_words, threefry2x32, uniform_and_normal

CHANGED = "JAX's random streams (or the sampler) changed: the benchmark is no longer the published one"

PARAMS = EnvParams()
#: The defaults the golden values below were computed for.
BENCHMARK_DEFAULTS = dict(n_modes=21, n_actuators=21, rms_nm=125.0, wavelength_nm=500.0, snr=100.0,
                          read_noise_e=1.0, episode_length=4, detector_pixels=16,
                          pixels_per_lambda_over_d=2.0, diversity_pv_waves=1.0, n_pupil=36,
                          psd_exponent=1.0, tiptilt_cap_lambda_over_d=0.5,
                          normalization="common")

# --- golden values, from jax 0.10.2 on x86-64 --------------------------------------------------
# The same checks recomputed on jax 0.5.0 pass; with jax_threefry_partitionable off (JAX's default
# before 0.5.0) every random-stream check fails.
BENCHMARK_KEYS = [[1982900149, 1742385569], [3049174127, 2820703232]]  # (screen, noise) key data
NOISE_KEYS_SHA256 = "51a4ec3c1a041684165909b68345c487163f1be8cb148cc4d52727c1af8888bb"
SCREEN_BITS_SHA256 = "0b5586bf72d638a765627b4b21a100b262fbbda2bc48e31231bf954d01beaea0"
SCREEN_UNIFORMS_SHA256 = "5d7c9bb59ca81de36a55033920691da5f3e7ff8f19d300e36e5df197d224e45f"
SCREENS_ROUNDED = dict(sum=-206.6988, abs_sum=48613.6378, sum_sq=1554770.255, weighted_sum=-126.5237,
                       first=[19.550692, 43.88101, 40.967316], last=-7.68988)
THREEFRY_WORDS_SHA256 = "29ef6fca0ae8bdef851a9bdd63c7ed3ec343a2260bcf380bf3334a42ae7257b6"
NOISE_UNIFORMS_SHA256 = "c867acb76f40bc37f137dfae78cf90766ab291ef8fa0f347536d784da3f42c5b"
NOISE_NORMALS_ROUNDED = dict(sum=-297.826416, first=[0.25350645, 0.6215098, 0.7030462])
RESET_ROUNDED = dict(strehl_mean=0.14071293, image_sum=778.99941, on_axis_mean=0.14082196,
                     on_axis=[0.09188851, 0.17002681, 0.22207257],
                     diversity_centre=[0.00355867, 0.00378019, 0.00770982])
# ----------------------------------------------------------------------------------------------


def sha256(x, dtype) -> str:
    """SHA-256 of the little-endian bytes of ``x`` as ``dtype`` (a ``uint32`` or ``float32``)."""
    return hashlib.sha256(np.ascontiguousarray(np.asarray(x), dtype=np.dtype(dtype).newbyteorder("<"))
                          .tobytes()).hexdigest()


def _msg(what: str) -> str:
    return f"{CHANGED} [{what}; jax {jax.__version__}]"


def assert_hash(what, x, dtype, pinned):
    got = sha256(x, dtype)
    assert got == pinned, f"{_msg(what)}: sha256 {got}, pinned {pinned}"


def assert_rounded(what, got, pinned, atol):
    np.testing.assert_allclose(np.asarray(got, np.float64), pinned, rtol=0, atol=atol,
                               err_msg=_msg(what))


@pytest.fixture(scope="module")
def noise_keys():
    """The benchmark's noise keys ``(episode_length + 1, 100)``, as ``run_episode`` uses them."""
    return episode_noise_keys(benchmark_keys()[1], BENCHMARK_SIZE, PARAMS.episode_length)


def test_golden_values_are_for_the_default_parameters():
    got = {k: getattr(PARAMS, k) for k in BENCHMARK_DEFAULTS}
    assert got == BENCHMARK_DEFAULTS, ("EnvParams' defaults changed, so the benchmark did: "
                                       "re-pin the golden values (and say so) if that is intended")
    assert BENCHMARK_SEED == 2024 and BENCHMARK_SIZE == 100


def test_benchmark_keys(noise_keys):
    """The key derivations: ``split(PRNGKey(2024))``, then ``fold_in`` and ``split`` per step."""
    got = np.asarray(jax.random.key_data(benchmark_keys())).tolist()
    assert got == BENCHMARK_KEYS, f"{_msg('benchmark_keys()')}: {got}, pinned {BENCHMARK_KEYS}"
    assert noise_keys.shape == (PARAMS.episode_length + 1, BENCHMARK_SIZE, 2)
    assert_hash("episode_noise_keys", jax.random.key_data(noise_keys), np.uint32, NOISE_KEYS_SHA256)


def test_benchmark_screens():
    """The 100 screens (nm) and the uniform draws they are made of."""
    screen_key = benchmark_keys()[0]
    bits = jax.random.bits(screen_key, (BENCHMARK_SIZE, PARAMS.n_modes), jnp.uint32)
    assert_hash("random bits of the screens", bits, np.uint32, SCREEN_BITS_SHA256)
    u = jax.random.uniform(screen_key, (BENCHMARK_SIZE, PARAMS.n_modes), jnp.float32, -1.0, 1.0)
    assert_hash("uniform draws of the screens", u, np.float32, SCREEN_UNIFORMS_SHA256)
    s = np.asarray(benchmark_screens(PARAMS))
    assert s.shape == (BENCHMARK_SIZE, PARAMS.n_modes) and s.dtype == np.float32
    s = s.astype(np.float64)
    weights = np.cos(np.arange(s.size)).reshape(s.shape)  # also sees modes or screens swapped
    r = SCREENS_ROUNDED
    # entries are tens of nm; a few ulp (1e-5 nm) apart on another XLA version
    assert_rounded("screens: sum", s.sum(), r["sum"], 0.01)
    assert_rounded("screens: sum of |c|", np.abs(s).sum(), r["abs_sum"], 0.01)
    assert_rounded("screens: sum of c^2", (s * s).sum(), r["sum_sq"], 0.1)
    assert_rounded("screens: weighted sum", (s * weights).sum(), r["weighted_sum"], 0.01)
    assert_rounded("screens[0, :3]", s[0, :3], r["first"], 1e-3)
    assert_rounded("screens[-1, -1]", s[-1, -1], r["last"], 1e-3)


def test_noise_draws(noise_keys):
    """The per-pixel draws of the detector noise: Threefry words of counters ``(i, 0)`` under
    each noise key (reset and every step), and the uniforms and normals made of them."""
    shape = (2, PARAMS.detector_pixels, PARAMS.detector_pixels)  # both images of one screen
    counter = jnp.arange(int(np.prod(shape)), dtype=jnp.uint32)

    def words(key):
        return jnp.stack(threefry2x32(*key_words(key), counter, jnp.zeros_like(counter)), axis=-1)

    w = jax.jit(jax.vmap(jax.vmap(words)))(noise_keys)
    assert w.shape == (PARAMS.episode_length + 1, BENCHMARK_SIZE, counter.size, 2)
    assert_hash("Threefry words of the noise", w, np.uint32, THREEFRY_WORDS_SHA256)
    u, z = jax.jit(jax.vmap(lambda k: uniform_and_normal(k, shape)))(noise_keys[0])
    assert_hash("uniforms of the reset noise", u, np.float32, NOISE_UNIFORMS_SHA256)
    assert_rounded("normals of the reset noise: sum", np.asarray(z, np.float64).sum(),
                   NOISE_NORMALS_ROUNDED["sum"], 0.01)
    assert_rounded("normals of the reset noise: [0, :3]", np.asarray(z)[0].ravel()[:3],
                   NOISE_NORMALS_ROUNDED["first"], 1e-6)


def test_benchmark_reset_observations(noise_keys):
    """The noisy observations of the benchmark reset (the first images every policy sees)."""
    screens = benchmark_screens(PARAMS)
    reset = jax.jit(jax.vmap(lambda k, c: core.reset_to(k, c, PARAMS)))
    obs, _, info = reset(noise_keys[0], screens)
    obs = np.asarray(obs, np.float64)
    m2, m = PARAMS.image_size, PARAMS.detector_pixels
    centre = (m // 2) * m + m // 2
    r = RESET_ROUNDED
    assert obs.shape == (BENCHMARK_SIZE, PARAMS.observation_size)
    np.testing.assert_array_equal(obs[:, 2 * m2:], 0.0)  # no command yet
    # noise-free first: on the pinned screens, a change here is the optics', not the streams'
    same_screens = abs(np.asarray(screens, np.float64).sum() - SCREENS_ROUNDED["sum"]) < 0.01
    np.testing.assert_allclose(
        np.asarray(info["strehl"], np.float64).mean(), r["strehl_mean"], rtol=0, atol=1e-6,
        err_msg=_msg("reset: noise-free Strehl of the screens") if not same_screens else
        "the noise-free images of the pinned benchmark screens changed (the optics, not the random "
        "streams): the benchmark is no longer the published one")
    # the noise: about 1e-4 of the peak per dark pixel, 5e-3 on the optical axis, 0.4 on the sum
    assert_rounded("reset observations: sum of both images", obs[:, : 2 * m2].sum(), r["image_sum"], 0.01)
    assert_rounded("reset observations: mean on-axis pixel", obs[:, centre].mean(), r["on_axis_mean"], 1e-6)
    assert_rounded("reset observations: on-axis pixel of screens 0-2", obs[:3, centre], r["on_axis"], 1e-5)
    assert_rounded("reset observations: diversity image centre of screens 0-2", obs[:3, m2 + centre],
                   r["diversity_centre"], 1e-5)
