"""The environment with the actuator mirror (EnvParams(dm="gaussian")): reset, step, the perfect
command at the fitting limit, modal control, the Gymnasium env and the parameter checks."""

import tomllib

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wavefront_rl  # noqa: F401  (registers the environment)
from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import images_of_phase, images_peak_units, strehl_exact
from wavefront_rl.runs.config import read_config_file, resolve

P = EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=32)


@pytest.fixture(scope="module")
def episode():
    """Five environments reset, then stepped with the perfect command."""
    obs, state = jax.jit(lambda k: core.reset_batch(k, 5, P))(jax.random.PRNGKey(0))
    action = core.perfect_action(state.aberration_nm, P)
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, P)))
    out = step(jax.random.split(jax.random.PRNGKey(1), 5), state, action)
    return obs, state, action, out


def test_reset_and_step_shapes_and_finite(episode):
    obs, state, action, (obs2, state2, reward, term, trunc, info) = episode
    assert P.n_actuators == P.mirror.model.n_active == 60
    assert P.observation_size == 2 * 32 * 32 + 60
    assert obs.shape == obs2.shape == (5, P.observation_size)
    assert state.aberration_nm.shape == (5, P.n_modes) and state.dm_command.shape == (5, 60)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(obs2))
    np.testing.assert_array_equal(obs[:, -60:], 0.0)  # no command yet
    np.testing.assert_allclose(obs2[:, -60:], np.clip(action, -1, 1))  # the previous command
    assert np.all((reward <= 0) & (reward >= -1)) and not np.any(term) and not np.any(trunc)
    low, high = core.observation_bounds(P)
    assert np.all(obs2 >= low) and np.all(obs2 <= high)


def test_perfect_command_reaches_the_fitting_limit(episode):
    obs, state, action, (_, _, _, _, _, info) = episode
    assert np.abs(action).max() <= 1.0  # within the stroke: the action's range
    for i in range(5):
        fit = core.fitting_limit(state.aberration_nm[i], P)
        assert 0.3 < fit["strehl"] < 0.999  # a real fitting error
        assert float(info["strehl"][i]) == pytest.approx(fit["strehl"], abs=2e-4)
        assert float(info["residual_rms_nm"][i]) == pytest.approx(fit["rms_nm"], rel=1e-3)
        np.testing.assert_allclose(action[i], fit["action"], atol=1e-3)
    # any other command does worse
    other = action + 0.02 * jax.random.normal(jax.random.PRNGKey(2), action.shape)
    worse = core.residual_rms_nm(state.aberration_nm, other, P)
    assert np.all(np.asarray(worse) > np.asarray(info["residual_rms_nm"]))


def test_images_are_those_of_the_aberration_plus_the_mirror(episode):
    _, state, _, _ = episode
    inst = P.instrument
    c = state.aberration_nm[:2]
    zero = jnp.zeros((2, P.n_actuators))
    # no command: exactly the Zernike model's images and Strehl
    np.testing.assert_allclose(images_of_phase(inst, P.mirror.phase_rad(c, zero, P)),
                               images_peak_units(inst, c), atol=2e-6)
    zernike_dm = P.replace(dm="zernike", n_actuators=21)
    np.testing.assert_allclose(core.residual_rms_nm(c, zero, P),
                               core.residual_rms_nm(c, jnp.zeros((2, 21)), zernike_dm),
                               rtol=0.1)  # map RMS against coefficient norm
    _, _, _, _, _, info = core.step(jax.random.PRNGKey(3), core.reset_to(
        jax.random.PRNGKey(4), c[0], P)[1], zero[0], P)
    assert float(info["strehl"]) == pytest.approx(float(strehl_exact(inst, c[0])), abs=1e-5)
    # a command: the Zernike wavefront plus the mirror's, built independently
    action = jax.random.uniform(jax.random.PRNGKey(5), (P.n_actuators,), minval=-0.2, maxval=0.2)
    zernike = (np.asarray(c[0], np.float64) @ inst.basis_rad_per_nm.astype(np.float64)
               * P.wavelength_nm / (2 * np.pi))
    mirror = (np.asarray(action, np.float64) * 1000.0) @ P.mirror.model.influence
    phase = 2 * np.pi * (zernike + mirror).reshape(36, 36) / P.wavelength_nm
    np.testing.assert_allclose(images_of_phase(inst, P.mirror.phase_rad(c[0], action, P)),
                               images_of_phase(inst, jnp.asarray(phase, jnp.float32)), atol=1e-4)
    np.testing.assert_allclose(core.dm_shape_nm(action, P), mirror.reshape(36, 36), atol=1e-3)


def test_stroke_and_action_scale():
    assert P.resolved_action_scale_nm == P.dm_stroke_nm == 1000.0  # the action's range is the stroke
    wide = P.replace(action_scale_nm=2500.0)
    cmd = np.asarray(core.dm_command_nm(jnp.array([1.0, -0.2] + [0.0] * 58), wide))
    np.testing.assert_allclose(cmd[:2], [1000.0, -500.0])  # clipped to the stroke
    # the perfect action keeps within the stroke too: |a| <= stroke / scale
    c = core.sample_screen(jax.random.PRNGKey(6), wide, (3,)) * 4.0
    a = np.asarray(core.perfect_action(c, wide))
    assert np.abs(a).max() <= 0.4 + 1e-6
    assert np.abs(a).max() == pytest.approx(0.4, abs=1e-6)  # and the big screens reach it
    # screens: rms_nm is the RMS of all n_modes modes (before the tip/tilt cap)
    q = EnvParams(dm="gaussian", n_modes=55, detector_pixels=32, tiptilt_cap_lambda_over_d=10.0)
    norms = np.linalg.norm(core.sample_screen(jax.random.PRNGKey(7), q, (50,)), axis=-1)
    np.testing.assert_allclose(norms, 125.0, rtol=1e-5)
    assert EnvParams(n_modes=55).screen_modes == 21


def test_modal_control():
    q = P.replace(dm_n_controlled=20)
    assert q.n_actuators == 20 and q.observation_size == 2 * 32 * 32 + 20
    assert q.resolved_action_scale_nm == pytest.approx(EnvParams().resolved_action_scale_nm)
    c = core.sample_screen(jax.random.PRNGKey(8), q, (3,))
    a = core.perfect_action(c, q)
    strehl = jax.vmap(lambda s, x: core.step(jax.random.PRNGKey(9), core.reset_to(
        jax.random.PRNGKey(10), s, q)[1], x, q)[5]["strehl"])(c, a)
    for i in range(3):
        fit = core.fitting_limit(c[i], q)
        assert fit["saturated"] == 0
        assert float(strehl[i]) == pytest.approx(fit["strehl"], abs=2e-4)
        # 20 modes do worse than all 60 actuators
        assert fit["rms_nm"] > core.fitting_limit(c[i], P)["rms_nm"]
    # mode k at 1 action unit is that mode, scaled: unit RMS per nm
    k = 3
    action = jnp.zeros(20).at[k].set(0.5)
    shape = np.asarray(core.dm_shape_nm(action, q), np.float64).ravel()[P.mirror.model.pupil]
    mode = P.mirror.model.modes[k][P.mirror.model.pupil] * 0.5 * q.resolved_action_scale_nm
    np.testing.assert_allclose(shape - shape.mean(), mode, atol=1e-3)


def test_zernike_fit_basis_reaches_the_whole_mirrors_limit_with_n_modes_commands():
    """``dm_basis="zernike"``: the mirror's fits of Noll 2..22, orthonormal over the pupil, each
    close to its Zernike (tip and tilt > 0.97 overlap at 8 x 8); on the environment's 21-mode
    screens their 21 commands reach the 60 actuators' unconstrained fitting limit (the
    correction lies in the fits' span), where 21 frequency-ordered modes leave far more."""
    q = P.replace(dm_n_controlled=21, dm_basis="zernike")
    m = q.mirror.model
    assert q.n_actuators == 21 and m.mode_to_command.shape == (60, 21)
    pupil = m.pupil
    gram = m.modes[:, pupil] @ m.modes[:, pupil].T / pupil.sum()
    np.testing.assert_allclose(gram, np.eye(21), atol=1e-10)
    z = q.instrument.basis_rad_per_nm[:, pupil].astype(np.float64)
    z = z - z.mean(axis=1, keepdims=True)
    z = z / np.sqrt(np.mean(z**2, axis=1, keepdims=True))
    overlap = np.sum(m.modes[:, pupil] * z, axis=1) / pupil.sum()
    assert np.all(overlap[:2] > 0.97) and np.all(overlap > 0.5), overlap
    # the commands make the modes: mirror_wavefront of mode_to_command's columns
    shape = np.asarray(m.mode_to_command.T @ m.influence)[:, pupil]
    np.testing.assert_allclose(shape - shape.mean(axis=1, keepdims=True), m.modes[:, pupil],
                               atol=1e-9)
    c = core.sample_screen(jax.random.PRNGKey(8), q, (4,))
    fits = [core.fitting_limit(c[i], q) for i in range(4)]
    whole = [core.fitting_limit(c[i], P) for i in range(4)]
    freq = [core.fitting_limit(c[i], P.replace(dm_n_controlled=21)) for i in range(4)]
    for f, w, g in zip(fits, whole, freq):
        assert f["rms_nm"] == pytest.approx(w["rms_nm"], rel=1e-6)
        assert g["rms_nm"] > 1.2 * w["rms_nm"]
    strehl = jax.vmap(lambda s, x: core.step(jax.random.PRNGKey(9), core.reset_to(
        jax.random.PRNGKey(10), s, q)[1], x, q)[5]["strehl"])(c, core.perfect_action(c, q))
    np.testing.assert_allclose(np.asarray(strehl), [f["strehl"] for f in fits], atol=2e-4)


def test_gymnasium_env():
    env = gym.make("wavefront_rl/PhaseDiversity-v0", dm="gaussian", dm_actuators_across=8,
                   detector_pixels=32)
    assert env.action_space.shape == (60,)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and np.all(np.isfinite(obs))
    aberration = info["aberration_nm"]
    perfect = np.asarray(core.perfect_action(aberration, P))
    obs, reward, term, trunc, info = env.step(perfect)
    assert np.all(np.isfinite(obs)) and -1 <= reward <= 0
    assert info["strehl"] == pytest.approx(core.fitting_limit(aberration, P)["strehl"], abs=2e-4)
    with pytest.raises(ValueError, match=r"n_actuators=60\), got \(21,\)"):
        env.step(np.zeros(21, np.float32))
    env.close()


def test_zernike_default_is_unchanged_and_configs_round_trip():
    p = EnvParams()
    assert (p.dm, p.n_actuators, p.dm_n_controlled) == ("zernike", 21, None)
    assert p.resolved_action_scale_nm == pytest.approx(68.86376, rel=1e-6)
    assert p.mirror.zernike_residual and not p.mirror.has_fitting_limit and p.screen_modes == 21
    plain = resolve(read_config_file("quick"))
    assert "dm" not in plain.to_dict()["env"]  # written as before the actuator mirror existed
    cfg = resolve(read_config_file("reference"), ["env.dm=gaussian", "env.detector_pixels=32",
                                              "env.dm_n_controlled=12"])
    assert cfg.env.n_actuators == 12 and cfg.env.dm == "gaussian"
    assert resolve(tomllib.loads(cfg.to_toml())) == cfg
    # a new mirror size derives its command length again
    big = P.replace(dm_actuators_across=12)
    assert big.n_actuators == 124 and big.mirror.model.n_active == 124


@pytest.mark.parametrize("changes, name, allowed", [
    (dict(dm="ideal"), "dm", "one of ('zernike', 'gaussian')"),
    (dict(dm_actuators_across=1), "dm_actuators_across", "an integer >= 2"),
    (dict(dm_coupling=1.0), "dm_coupling", "a number in (0, 1)"),
    (dict(dm_coupling=0.0), "dm_coupling", "a number in (0, 1)"),
    (dict(dm_stroke_nm=0.0), "dm_stroke_nm", "a finite number > 0"),
    (dict(dm_stroke_nm=1e6), "dm_stroke_nm", "100 wavelengths"),
    (dict(dm_actuators_across=16), "n_pupil",
     ">= 2.5 samples per actuator pitch x 16 actuators = 40"),
    (dict(dm_actuators_across=12, detector_pixels=16), "detector_pixels",
     "at least pixels_per_lambda_over_d x dm_actuators_across = 24"),
    (dict(dm_n_controlled=0), "dm_n_controlled", "None (actuators) or an integer in [1, 60]"),
    (dict(dm_n_controlled=61), "dm_n_controlled", "None (actuators) or an integer in [1, 60]"),
    (dict(n_actuators=30), "n_actuators", "the mirror's command length 60"),
    (dict(mismatch={"defocus_error": 0.1}), "mismatch", "None with dm='gaussian'"),
    (dict(dm="zernike", dm_n_controlled=10), "dm_n_controlled", "None with dm='zernike'"),
    (dict(dm="zernike", dm_basis="zernike"), "dm_basis", "'frequency' (its default) with dm='zernike'"),
    (dict(dm_basis="kl"), "dm_basis", "one of ('frequency', 'zernike')"),
    (dict(dm_basis="zernike"), "dm_n_controlled", "an integer (the modes commanded) with dm_basis='zernike'"),
    (dict(dm_basis="zernike", dm_n_controlled=22), "dm_n_controlled",
     "None (actuators) or an integer in [1, 21]"),
])
def test_bad_mirror_parameters_get_one_line_errors(changes, name, allowed):
    fields = dict(dm="gaussian", dm_actuators_across=8, detector_pixels=32)
    fields.update(changes)
    with pytest.raises(ValueError) as e:
        EnvParams(**fields)
    msg = str(e.value)
    assert msg.startswith(f"{name} must be") and allowed in msg and "\n" not in msg
