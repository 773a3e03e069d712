"""The Strehl-ratio definition: on the optical axis (default) or the brightest pixel."""

import json

import jax
import numpy as np
import pytest
from test_optics import hcipy_images

from wavefront_rl import load_policy
from wavefront_rl.cli import main
from wavefront_rl.env import core
from wavefront_rl.env.core import sample_screen
from wavefront_rl.env.params import EnvParams
from wavefront_rl.runs.config import ConfigError, resolve
from wavefront_rl.runs.policy import evaluate_policy
from wavefront_rl.runs.rundir import fingerprint, load_run_config
from wavefront_rl.optics.instrument import (
    images_peak_units,
    strehl_exact,
    strehl_from_images,
    strehl_on_axis,
    strehl_peak,
)


def test_noise_free_on_axis_is_the_exact_strehl_and_hcipy_on_axis_intensity():
    """Screens with tip and tilt (the peak is then off axis): the on-axis pixel equals
    |<exp(i phi)>|^2 to 1e-5 and HCIPy's intensity at the optical axis to 1e-4 (peak units)."""
    params = EnvParams()
    c = np.asarray(sample_screen(jax.random.PRNGKey(11), params, (16,)))
    assert np.abs(c[:, :2]).max() > 20.0  # real tip/tilt in the test screens
    img = images_peak_units(params.instrument, c)
    on_axis = np.asarray(strehl_on_axis(img))
    np.testing.assert_allclose(on_axis, np.asarray(strehl_exact(params.instrument, c)), atol=1e-5)
    ref = hcipy_images(c, params.n_pupil)  # HCIPy focal grid: pixel (8, 8) is on the axis
    np.testing.assert_allclose(on_axis, ref[:, 0, 8, 8], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(strehl_from_images(img)), on_axis)  # the default
    assert np.all(np.asarray(strehl_peak(img)) >= on_axis)


def test_whole_pixel_tip_lowers_on_axis_but_barely_peak():
    """Tip of lambda/8 RMS moves the spot by 0.5 lambda/D = 1 pixel at Nyquist: the peak keeps
    its height (1 to 1e-4), the optical-axis pixel falls to the Airy profile there (0.47)."""
    params = EnvParams(snr=None)
    c = np.zeros(21, np.float32)
    c[0] = params.wavelength_nm / 8
    img = images_peak_units(params.instrument, c)
    assert float(strehl_peak(img)) == pytest.approx(1.0, abs=1e-4)
    assert 0.4 < float(strehl_on_axis(img)) < 0.55
    # and in the environment: info carries both readings, "strehl" follows the definition
    for definition in ("on_axis", "peak"):
        p = params.replace(strehl_definition=definition)
        _, _, info = core.reset_to(jax.random.PRNGKey(0), c, p)
        assert float(info["strehl_on_axis"]) < 0.55 and float(info["strehl_peak"]) > 0.9999
        assert float(info["strehl"]) == float(info[f"strehl_{definition}"])


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
@pytest.mark.parametrize("reward_strehl", ["measured", "noise_free"])
def test_reward_follows_the_selected_definition(reward_strehl):
    """Screens of pure tip/tilt moving the spot by whole pixels (multiples of lambda/8): the
    reward is -(1 - SR)^0.4 of the definition in use."""
    params = EnvParams(snr=1000.0, reward_strehl=reward_strehl)
    c = np.zeros((64, 21), np.float32)
    shifts = np.random.default_rng(2).choice([-2, -1, 1, 2], size=(64, 2))
    c[:, :2] = shifts * params.wavelength_nm / 8
    rewards = {}
    for definition in ("on_axis", "peak"):
        p = params.replace(strehl_definition=definition)
        _, state, _ = jax.vmap(lambda k, x: core.reset_to(k, x, p))(
            jax.random.split(jax.random.PRNGKey(0), 64), c)
        _, _, reward, _, _, info = jax.vmap(lambda k, s, a: core.step(k, s, a, p))(
            jax.random.split(jax.random.PRNGKey(1), 64), state, np.zeros((64, 21), np.float32))
        key = "strehl" if reward_strehl == "noise_free" else "strehl_measured"
        np.testing.assert_allclose(np.asarray(reward),
                                   np.asarray(core.reward_from_strehl(info[key])), atol=1e-6)
        rewards[definition] = np.asarray(reward)
    # a whole-pixel shift costs reward on axis, hardly any as the brightest pixel
    assert rewards["on_axis"].max() < -0.7 and rewards["peak"].mean() > -0.25


def test_bad_strehl_definition_gets_a_one_line_error(capsys):
    with pytest.raises(ValueError, match=r"strehl_definition must be one of \('on_axis', 'peak'\)"):
        EnvParams(strehl_definition="max")
    with pytest.raises(ValueError, match="strehl_definition"):
        strehl_from_images(np.zeros((2, 16, 16)), "max")
    assert main(["train", "--config", "quick", "--set", "strehl_definition=brightest"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "strehl_definition must be one of" in err
    with pytest.raises(ValueError, match="detector_pixels must be an even integer"):
        EnvParams(detector_pixels=15)


TINY = ["--config", "quick", "--total-steps", "2000", "--no-progress", "--set", "ppo.num_envs=8",
        "--set", "ppo.num_steps=50", "--set", "ppo.minibatch_size=100"]


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_a_peak_run_loads_and_evaluates_with_its_own_definition(tmp_path):
    out = tmp_path / "peak"
    assert main(["train", *TINY, "--set", "strehl_definition=peak", "--output", str(out)]) == 0
    policy = load_policy(out)
    assert policy.env_params.strehl_definition == "peak"
    r = evaluate_policy(policy, policy.env_params.replace(strehl_definition="on_axis"))
    assert r["strehl_definition"] == "peak"  # the run's own definition is kept
    assert r["strehl"] == r["strehl_peak"] and r["strehl"]["mean"] > r["strehl_on_axis"]["mean"]
    assert main(["evaluate", str(out)]) == 0
    ev = json.loads((out / "evaluation.json").read_text())["results"][0]
    assert ev["strehl_definition"] == "peak"

    # A run written before the parameter existed (no strehl_definition in config.toml, the
    # fingerprint of that file): read with the brightest-pixel Strehl it was trained with.
    legacy = "".join(line for line in (out / "config.toml").read_text().splitlines(keepends=True)
                     if not line.startswith("strehl_definition"))
    (out / "config.toml").write_text(legacy)
    meta = json.loads((out / "checkpoint.json").read_text())
    import hashlib

    meta["fingerprint"] = hashlib.sha256(legacy.encode()).hexdigest()[:16]
    (out / "checkpoint.json").write_text(json.dumps(meta))
    cfg = load_run_config(out)
    assert cfg.env.strehl_definition == "peak" and fingerprint(cfg) != meta["fingerprint"]
    assert load_policy(out).env_params.strehl_definition == "peak"
    # a foreign fingerprint is still refused
    meta["fingerprint"] = "0" * 16
    (out / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="different configuration"):
        load_policy(out)


def test_new_runs_default_to_on_axis():
    assert EnvParams().strehl_definition == "on_axis"
    cfg = resolve({"env": {}})
    assert 'strehl_definition = "on_axis"' in cfg.to_toml()
