"""A bench that is not the model (optics/mismatch.py): each error against an analytic answer or
the nominal model it must reduce to. Tolerances: 1e-5 of the peak (float32 images)."""

import jax
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import images_peak_units, strehl_exact
from wavefront_rl.optics.mismatch import Mismatch, bench_images, bench_strehl
from wavefront_rl.runs.config import ConfigError, read_config_file, resolve

P = EnvParams(snr=None)
SCREENS = np.asarray(core.sample_screen(jax.random.PRNGKey(0), P, (6,)))


def _bench(**errors) -> EnvParams:
    return P.replace(mismatch=Mismatch(**errors))


def test_no_error_is_the_model():
    b = _bench()
    np.testing.assert_allclose(bench_images(b.bench_optics, SCREENS),
                               images_peak_units(P.instrument, SCREENS), atol=1e-6)
    np.testing.assert_allclose(bench_strehl(b.bench_optics, SCREENS),
                               strehl_exact(P.instrument, SCREENS), atol=1e-6)
    key = jax.random.PRNGKey(3)
    noisy = EnvParams()
    obs_m, _, info_m = core.reset_to(key, SCREENS[0], noisy)
    obs_b, _, info_b = core.reset_to(key, SCREENS[0], noisy.replace(mismatch=Mismatch()))
    np.testing.assert_allclose(obs_b, obs_m, atol=1e-5)
    for k in info_m:
        assert float(info_b[k]) == pytest.approx(float(info_m[k]), abs=1e-5), k


def test_defocus_error_is_a_larger_diversity():
    b = _bench(defocus_error=0.15)
    model = P.replace(diversity_pv_waves=1.15)
    np.testing.assert_allclose(bench_images(b.bench_optics, SCREENS),
                               images_peak_units(model.instrument, SCREENS), atol=1e-5)


def test_sampling_error_is_the_model_at_that_sampling():
    b = _bench(pixels_per_lambda_over_d=2.2)
    model = P.replace(pixels_per_lambda_over_d=2.2)
    np.testing.assert_allclose(bench_images(b.bench_optics, SCREENS),
                               images_peak_units(model.instrument, SCREENS), atol=1e-5)


def test_axis_offset_moves_the_spot_between_pixels():
    """Half a pixel in x: the flat wavefront's spot is centred between pixels M/2 and M/2+1,
    which then read the same; the true Strehl of the flat wavefront stays 1."""
    b = _bench(axis_offset_px=(0.5, 0.0))
    img = np.asarray(bench_images(b.bench_optics, np.zeros(P.n_modes)))[0]
    m = P.detector_pixels // 2
    assert img[m, m] == pytest.approx(img[m, m + 1], abs=1e-6)
    assert img[m, m] < 0.95 and img.max() == pytest.approx(img[m, m], abs=1e-6)
    assert float(bench_strehl(b.bench_optics, np.zeros(P.n_modes))) == pytest.approx(1.0, abs=1e-6)
    # the same shift as a tilt of the model: 0.5 px = 0.25 lambda/D, a ramp of 0.25 waves across D
    # (x tilt, Noll 2 of unit RMS, has peak slope 2 per radius: 0.25 waves / 4 of amplitude)
    tilt = np.zeros(P.n_modes)
    tilt[0] = 0.25 * P.wavelength_nm / 4
    np.testing.assert_allclose(img, np.asarray(images_peak_units(P.instrument, tilt))[0], atol=1e-5)


def test_obscured_pupil_peak_is_its_area_squared():
    b = _bench(obscuration=0.3, spiders=4, spider_width=0.03)
    optics = b.bench_optics
    nominal = P.instrument.aperture
    assert optics.aperture.sum() < 0.9 * nominal.sum()
    flat = np.asarray(bench_images(optics, np.zeros(P.n_modes)))[0]
    m = P.detector_pixels // 2
    assert flat[m, m] == pytest.approx((optics.aperture.sum() / nominal.sum()) ** 2, rel=1e-5)
    assert optics.flat_peak == pytest.approx(flat.max(), rel=1e-6)


def test_transmission_map_has_the_asked_rms():
    optics = _bench(transmission_rms=0.1, seed=7).bench_optics
    inside = P.instrument.aperture > 0
    amp = optics.aperture[inside]
    assert amp.mean() == pytest.approx(1.0, abs=2e-3)
    assert amp.std() == pytest.approx(0.1, rel=0.02)
    other = _bench(transmission_rms=0.1, seed=8).bench_optics
    assert not np.allclose(other.aperture, optics.aperture)


def test_bandwidth_is_the_mean_of_monochromatic_models():
    """Each wavelength lambda s of the band is the model at wavelength lambda s, sampling q s and
    diversity (PV in waves) 1 / s; the bench's images are their mean."""
    b = _bench(bandwidth=0.2, n_wavelengths=3)
    scales = b.bench_optics.scales
    assert np.allclose(scales, [1 - 0.2 / 3, 1.0, 1 + 0.2 / 3])
    mono = [images_peak_units(P.replace(wavelength_nm=500 * s, pixels_per_lambda_over_d=2 * s,
                                        diversity_pv_waves=1 / s).instrument, SCREENS)
            for s in scales]
    np.testing.assert_allclose(bench_images(b.bench_optics, SCREENS), np.mean(mono, axis=0),
                               atol=1e-5)
    strehl = np.mean([strehl_exact(P.replace(wavelength_nm=500 * s).instrument, SCREENS)
                      for s in scales], axis=0)
    np.testing.assert_allclose(bench_strehl(b.bench_optics, SCREENS), strehl, atol=1e-5)


def test_dm_errors_change_what_the_mirror_applies():
    b = EnvParams().replace(mismatch=Mismatch(dm_gain_rms=0.1, dm_crosstalk_rms=0.05, seed=1))
    g = b.bench_optics.dm_matrix
    assert g.shape == (21, 21)
    assert np.std(np.diag(g) - 1) == pytest.approx(0.1, rel=0.5)
    action = np.asarray(core.perfect_action(SCREENS[0], b))
    action = np.clip(action, -1, 1)
    expected = SCREENS[0] + (g @ action) * b.resolved_action_scale_nm
    np.testing.assert_allclose(core.residual_nm(SCREENS[0], action, b), expected, atol=1e-3)
    # the model's correction, which flattens the model's mirror, leaves a residual on the bench
    on_model = float(core.residual_rms_nm(SCREENS[0], action, EnvParams()))
    assert float(core.residual_rms_nm(SCREENS[0], action, b)) > on_model + 3.0


def test_ncpa_only_in_the_diversity_channel():
    b = _bench(ncpa_rms_nm=30.0, seed=2)
    ncpa = b.bench_optics.ncpa_nm
    assert np.linalg.norm(ncpa) == pytest.approx(30.0, rel=1e-9)
    bench = np.asarray(bench_images(b.bench_optics, SCREENS))
    model = np.asarray(images_peak_units(P.instrument, SCREENS))
    shifted = np.asarray(images_peak_units(P.instrument, SCREENS + ncpa))
    np.testing.assert_allclose(bench[:, 0], model[:, 0], atol=1e-5)
    np.testing.assert_allclose(bench[:, 1], shifted[:, 1], atol=1e-5)


def test_background_and_hot_pixels_add_to_the_noise_free_images():
    b = _bench(background=0.002, hot_pixel_fraction=0.05, hot_pixel_level=0.4, seed=5)
    obs_b, _, _ = core.reset_to(jax.random.PRNGKey(0), SCREENS[0], b)
    obs_m, _, _ = core.reset_to(jax.random.PRNGKey(0), SCREENS[0], P)
    m2 = P.image_size
    extra = np.asarray(obs_b - obs_m)[: 2 * m2].reshape(2, P.detector_pixels, P.detector_pixels)
    offset = b.bench_optics.detector_offset
    np.testing.assert_allclose(extra[0], offset, atol=1e-5)
    np.testing.assert_allclose(extra[1], offset, atol=1e-5)
    assert (offset > 0.3).sum() >= 1


def test_dark_current_raises_the_noisy_mean():
    screen = np.zeros(P.n_modes)
    noisy = EnvParams(snr=100.0)
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    mean = lambda p: float(np.mean(np.asarray(jax.vmap(lambda k: core.reset_to(k, screen, p)[0])(keys))[:, :50]))
    dark = noisy.replace(mismatch=Mismatch(dark_e=20.0))
    from wavefront_rl.optics.noise import peak_photons

    assert mean(dark) - mean(noisy) == pytest.approx(20.0 / peak_photons(100.0, 1.0), rel=0.1)


@pytest.mark.parametrize("errors, match", [
    ({"obscuration": -0.1}, "obscuration must be a fraction"),
    ({"obscuration": 0.7}, "obscuration must be a fraction"),
    ({"bandwidth": 0.2, "n_wavelengths": 0}, "n_wavelengths must be an integer in \\[1, 15\\]"),
    ({"defocus_error": -0.8}, "defocus_error must be"),
    ({"axis_offset_px": (0.5,)}, "axis_offset_px must be a pair"),
    ({"transmission_rms": -1.0}, "transmission_rms must be"),
    ({"spiders": 2.5}, "spiders must be an integer"),
    ({"background": float("nan")}, "background must be a finite number"),
])
def test_bad_errors_get_one_line_messages(errors, match):
    with pytest.raises(ValueError, match=match):
        Mismatch(**errors)


def test_unknown_field_is_named():
    with pytest.raises(ValueError, match="mismatch has no field\\(s\\) \\['defocus'\\]"):
        EnvParams(mismatch={"defocus": 0.1})


def test_config_overrides_and_round_trip():
    cfg = resolve(read_config_file("quick"), ["mismatch.defocus_error=0.1", "mismatch.obscuration=0.2"])
    assert cfg.env.mismatch == Mismatch(defocus_error=0.1, obscuration=0.2)
    text = cfg.to_toml()
    assert "[env.mismatch]" in text
    import tomllib

    assert resolve(tomllib.loads(text)) == cfg
    plain = resolve(read_config_file("quick"))
    assert "mismatch" not in plain.to_toml()  # a bench that is the model: as before it existed
    with pytest.raises(ConfigError, match="obscuration must be"):
        resolve(read_config_file("quick"), ["mismatch.obscuration=0.9"])


def test_estimators_keep_the_nominal_model():
    b = EnvParams().replace(mismatch=Mismatch(defocus_error=0.1))
    assert b.nominal().mismatch is None and b.nominal().instrument is b.instrument


# -- a bank of benches (domain randomisation) --------------------------------------------------

BANK = (Mismatch(defocus_error=0.1, obscuration=0.2, dm_gain_rms=0.1, background=0.001,
                 dark_e=1.0, seed=3),
        Mismatch(bandwidth=0.1, n_wavelengths=3, axis_offset_px=(0.2, -0.1),
                 pixels_per_lambda_over_d=2.1, ncpa_rms_nm=20.0, hot_pixel_fraction=0.01))


def test_each_bench_of_a_bank_is_that_bench():
    """Bench k of a bank gives the observations and every info value of that bench alone, noisy
    (SNR 100, dark current) and after a step (through its mirror's gain errors); the
    monochromatic bench shares the polychromatic one's three wavelengths, identical ones."""
    noisy = EnvParams()
    bank = noisy.replace(mismatch=BANK)
    key = jax.random.PRNGKey(1)
    action = np.full((6, noisy.n_actuators), 0.1, np.float32)
    for k, m in enumerate(BANK):
        single = noisy.replace(mismatch=m)
        o1, s1, i1 = core.reset_to(key, SCREENS, single)
        o2, s2, i2 = core.reset_to(key, SCREENS, bank, bench=k)
        np.testing.assert_allclose(o2, o1, atol=1e-5)
        assert np.all(np.asarray(s2.bench) == k) and s1.bench is None
        step1, step2 = core.step(key, s1, action, single), core.step(key, s2, action, bank)
        np.testing.assert_allclose(step2[0], step1[0], atol=1e-5)
        for name in step1[5]:
            np.testing.assert_allclose(step2[5][name], step1[5][name], atol=1e-5, err_msg=name)
        assert np.all(np.asarray(step2[1].bench) == k)  # a step keeps the episode's bench


def test_reset_draws_every_bench_of_the_bank():
    from wavefront_rl.optics.mismatch import randomized_benches

    bank = EnvParams().replace(mismatch=randomized_benches(8, seed=2))
    obs, state = jax.jit(lambda k: core.reset_batch(k, 400, bank))(jax.random.PRNGKey(0))
    counts = np.bincount(np.asarray(state.bench), minlength=8)
    assert counts.size == 8 and counts.min() > 20  # uniform: 50 expected each
    assert np.isfinite(np.asarray(obs)).all()


def test_randomized_benches_lie_in_their_ranges_and_are_seeded():
    from wavefront_rl.optics.mismatch import RANDOMIZATION_RANGES, randomized_benches

    benches = randomized_benches(32, seed=1)
    assert benches == randomized_benches(32, seed=1) and benches != randomized_benches(32, seed=2)
    for name, (lo, hi) in RANDOMIZATION_RANGES.items():
        values = np.ravel([getattr(m, name) for m in benches])
        assert lo <= values.min() and values.max() <= hi and values.std() > 0, name
    assert len({m.seed for m in benches}) == 32  # every bench its own realisation
    with pytest.raises(ValueError, match="n must be an integer in \\[1, 4096\\]"):
        randomized_benches(0)
    with pytest.raises(ValueError, match="ranges must be fields of Mismatch"):
        randomized_benches(4, ranges={"defocus": (0, 1)})


def test_bad_banks_get_one_line_messages():
    with pytest.raises(ValueError, match="mismatch must be a bank of 1 to 4096 benches"):
        EnvParams(mismatch=[])
    with pytest.raises(ValueError, match="no None"):
        EnvParams(mismatch=[Mismatch(), None])
    two_bands = EnvParams(mismatch=[Mismatch(bandwidth=0.1, n_wavelengths=3),
                                    Mismatch(bandwidth=0.1, n_wavelengths=5)])
    with pytest.raises(ValueError, match="share one n_wavelengths"):
        two_bands.bench_bank


def test_a_bank_round_trips_through_toml():
    import dataclasses
    import tomllib

    cfg = resolve(read_config_file("quick"))
    cfg = dataclasses.replace(cfg, env=cfg.env.replace(mismatch=BANK))
    text = cfg.to_toml()
    assert text.count("[[env.mismatch]]") == 2
    again = resolve(tomllib.loads(text))
    assert again == cfg and again.env.mismatch == BANK
    with pytest.raises(ConfigError, match="a bank of 2 benches"):
        resolve(tomllib.loads(text), ["mismatch.defocus_error=0.1"])


def test_a_policy_trained_on_a_bank_is_evaluated_on_it():
    """The committed agent trained on randomised benches, evaluated on its bank: every screen on
    its own bench (the residual through that bench's mirror); the Gymnasium env says which bench
    an episode runs on."""
    from pathlib import Path

    import gymnasium as gym

    import wavefront_rl
    from wavefront_rl.runs.policy import evaluate_policy

    run = Path(__file__).parent.parent / "results" / "agents" / "naf_randomized"
    policy = wavefront_rl.load_policy(run)
    bank = policy.env_params
    assert isinstance(bank.mismatch, tuple) and len(bank.mismatch) == 64
    r = evaluate_policy(policy, n_screens=8)
    assert r["n_screens"] == 8 and r["strehl"]["mean"] > r["strehl_initial_mean"] + 0.3
    assert abs(r["residual_wrapped_rms_nm"]["mean"] - r["residual_rms_nm"]["mean"]) < 1.0
    small = bank.replace(mismatch=BANK)
    env = gym.make("wavefront_rl/PhaseDiversity-v0", **{f: getattr(small, f) for f in small.field_names()})
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(small.n_actuators, np.float32))
    assert info["bench"] in (0, 1) and isinstance(info["bench"], int)
