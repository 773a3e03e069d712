"""Maximum-likelihood phase diversity on the actuator mirror (EnvParams(dm="gaussian")): the model
images with the mirror's shape, the recovered aberration, the correction at the fitting limit,
the closed loop through the benchmark's episode runner, compare's "pd", and the refusals."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_keys, benchmark_screens, run_episode
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import (LinearPhaseDiversity, MyopicPhaseDiversity, PhaseDiversity,
                                     PhaseDiversityConfig, closed_loop_policy, cramer_rao_bound,
                                     images_from_observation)
from wavefront_rl.estimators.phase_diversity import (command_zernike_nm, fit_phase_diversity,
                                                     model_images)
from wavefront_rl.optics.instrument import images_peak_units

#: The smallest mirror: 8 x 8 actuators (60 active), a 16-pixel detector (its control radius).
P = EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=16, snr=None)
#: Noise-free fits of single image pairs: the default 32 starts pick the basin of these screens
#: of the benchmark with the mirror flat, half-way to correcting them or making them worse
#: (:func:`_command`); of the first eight, one to three others fall in a local minimum, which
#: the closed loop's next step leaves, as on the Zernike mirror. 150 iterations converge them
#: to float32 (1e-4 to 1e-3 nm measured).
SCREENS = (0, 1, 2)
FIT = PhaseDiversityConfig(n_starts=32, iterations=150)
#: Tolerances: the recovered coefficients (norm of the error over the 21 modes, nm) and the
#: Strehl of the correction against the fitting limit's.
COEFF_TOL_NM = 0.01
STREHL_TOL = 1e-4


def _step_images(screens, command, p):
    """Noise-free images (peak units) of screens with the mirror at ``command`` (action units),
    as the environment observes them after the step."""
    n = screens.shape[0]
    _, state, _ = jax.vmap(lambda k, c: core.reset_to(k, c, p))(jax.random.split(jax.random.PRNGKey(0), n), screens)
    obs, *_ = jax.vmap(lambda k, s, a: core.step(k, s, a, p))(jax.random.split(jax.random.PRNGKey(1), n),
                                                              state, command)
    return images_from_observation(obs, p), obs


def _strehl_after(screens, action, p):
    """The environment's noise-free Strehl after commanding ``action`` on each screen."""
    n = screens.shape[0]
    _, state, _ = jax.vmap(lambda k, c: core.reset_to(k, c, p))(jax.random.split(jax.random.PRNGKey(2), n), screens)
    return np.asarray(jax.vmap(lambda k, s, a: core.step(k, s, a, p))(
        jax.random.split(jax.random.PRNGKey(3), n), state, action)[5]["strehl"])


def _command(screens, p, fraction):
    """A command ``fraction`` of the way to the screens' best command plus random commands
    (50 nm per actuator; 1 nm per mirror mode): at 0.5 it leaves a residual of 70-90 nm RMS, at
    -0.5 (the mirror adds to the aberration) 165-195 nm."""
    best = core.perfect_action(screens, p)
    sigma = 0.05 if p.dm_n_controlled is None else 0.015
    return jnp.clip(fraction * best + sigma * jax.random.normal(jax.random.PRNGKey(7), best.shape), -1.0, 1.0)


def test_model_images_are_the_environments_with_the_mirror():
    screens = benchmark_screens(P)[:3]
    command = _command(screens, P, -0.5)
    images, _ = _step_images(screens, command, P)
    np.testing.assert_allclose(model_images(screens, P, command), images, atol=1e-5)
    # a flat mirror: the Zernike mirror's model of the same coefficients
    np.testing.assert_allclose(model_images(screens, P), images_peak_units(P.instrument, screens), atol=1e-6)
    assert float(jnp.abs(model_images(screens, P) - images).max()) > 0.05  # the mirror shows
    # the start: the aberration the best command corrects is (nearly) the screen itself
    fitted = -command_zernike_nm(core.perfect_action(screens, P), P)
    err = np.linalg.norm(np.asarray(fitted - screens), axis=1) / np.linalg.norm(np.asarray(screens), axis=1)
    assert np.all(err < 0.2), err


@pytest.mark.parametrize("modes", [None, 20], ids=["actuators", "20 mirror modes"])
def test_noise_free_fit_recovers_the_screen_and_corrects_to_the_fitting_limit(modes):
    p = P.replace(dm_n_controlled=modes)
    screens = benchmark_screens(p)[jnp.array(SCREENS)]
    pd = PhaseDiversity(p, FIT)
    limit = np.asarray(core.fitting_limit_strehl(screens, p))
    assert np.all(limit < 0.95)  # a real fitting error to reach
    commands = {"flat mirror": jnp.zeros((len(SCREENS), p.n_actuators)),
                "half-way command": _command(screens, p, 0.5),
                "command adding to the aberration": _command(screens, p, -0.5)}
    for what, command in commands.items():
        images, _ = _step_images(screens, command, p)
        x = np.asarray(pd.estimate_aberration_nm(np.asarray(images), np.asarray(command)))
        err = np.linalg.norm(x - np.asarray(screens), axis=1)
        assert np.all(err < COEFF_TOL_NM), (what, err)
        action = pd.correction(x)
        np.testing.assert_allclose(action, core.perfect_action(screens, p), atol=2e-4)
        np.testing.assert_allclose(_strehl_after(screens, action, p), limit, atol=STREHL_TOL)
    # the mirror's shape is accounted for: told the mirror was flat, the same fit is far off
    images, _ = _step_images(screens, commands["command adding to the aberration"], p)
    x_flat = np.asarray(pd.estimate_aberration_nm(np.asarray(images)))
    assert np.all(np.linalg.norm(x_flat - np.asarray(screens), axis=1) > 30.0)


def test_closed_loop_at_snr_100_reaches_the_fitting_limit():
    p = P.replace(snr=100.0)
    screens = benchmark_screens(p)[:4]
    act = PhaseDiversity(p, PhaseDiversityConfig(n_starts=8)).policy()
    info0, infos = jax.jit(lambda s: run_episode(act, p, s, benchmark_keys()[1]))(screens)
    limit = np.asarray(core.fitting_limit_strehl(screens, p))
    fraction = np.asarray(infos["strehl"][-1]) / limit
    assert float(np.max(np.asarray(info0["strehl"]) / limit)) < 0.6  # far from it at the start
    assert float(fraction.mean()) > 0.995 and float(fraction.min()) > 0.99, fraction
    assert np.all(np.abs(np.asarray(infos["action"][-1])) <= 1.0)  # within the stroke


@pytest.mark.slow  # three compilations of the 32-start fit (episode, 1 and 3 screens): about 60 s
def test_compare_pd_and_oracle_on_the_mirror(tmp_path):
    from wavefront_rl.runs.compare import compare

    changes = {"dm": "gaussian", "dm_actuators_across": 8, "detector_pixels": 16}
    result = compare((), ("pd", "oracle"), n_screens=3, env_changes=changes, output=tmp_path / "cmp",
                     progress=False)
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "cmp" / "comparison.csv"))}
    limit = result["fitting_limit_strehl_mean"]
    assert 0.5 < limit < 0.95
    assert float(rows["oracle (fitting limit)"]["sr_mean"]) == pytest.approx(limit, abs=1e-4)
    assert float(rows["phase diversity (ML, 32 starts)"]["sr_mean"]) > 0.99 * limit
    assert float(rows["phase diversity (ML, 32 starts)"]["ms_per_correction_single"]) > 0
    assert json.loads((tmp_path / "cmp" / "comparison.json").read_text())["cramer_rao_at_zero_residual"] is None
    assert "Fitting limit of the actuator mirror" in (tmp_path / "cmp" / "comparison.md").read_text()


def test_zernike_mirror_estimate_of_the_aberration():
    p = EnvParams(n_modes=6, n_actuators=6, rms_nm=60.0, snr=None)
    screens = benchmark_screens(p)[:2]
    command = jnp.full((2, 6), 0.1)
    images = images_peak_units(p.instrument, screens + command * p.resolved_action_scale_nm)
    pd = PhaseDiversity(p, PhaseDiversityConfig(n_starts=2, iterations=60))
    x = np.asarray(pd.estimate_aberration_nm(np.asarray(images), np.asarray(command)))
    np.testing.assert_allclose(x, screens, atol=0.05)
    np.testing.assert_allclose(pd.correction(x), core.perfect_action(screens, p), atol=1e-3)


def _one_line(excinfo, name):
    msg = str(excinfo.value)
    assert msg.startswith(f"{name} must ") and "\n" not in msg, msg
    return msg


def test_bad_inputs_and_what_the_mirror_refuses_get_one_line_errors(tmp_path):
    pd = PhaseDiversity(P, PhaseDiversityConfig(n_starts=2, iterations=2))
    good = np.zeros((1, 2, 16, 16), np.float32)
    with pytest.raises(ValueError) as e:
        pd.estimate_aberration_nm(good, np.zeros((1, 21)))
    assert "(1, 60)" in _one_line(e, "previous_command")
    with pytest.raises(ValueError) as e:
        pd.estimate_aberration_nm(good, np.full((1, 60), np.nan))
    assert "finite" in _one_line(e, "previous_command")
    with pytest.raises(ValueError) as e:
        pd.estimate_aberration_nm(good[:, 0])
    _one_line(e, "images_peak")
    with pytest.raises(ValueError) as e:
        pd.estimate_residual_nm(good)
    assert "estimate_aberration_nm" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError) as e:  # a policy for another mirror than the model's
        pd.policy(P.replace(dm_actuators_across=10, detector_pixels=20))
    assert "dm_actuators_across differs" in _one_line(e, "env_params")
    zernike = EnvParams(n_modes=6, n_actuators=6)
    with pytest.raises(ValueError) as e:
        fit_phase_diversity(jnp.zeros((1, 2, 16, 16)), zernike, PhaseDiversityConfig(n_starts=1),
                            jnp.zeros((1, 6)))
    _one_line(e, "previous_command")
    with pytest.raises(ValueError) as e:
        PhaseDiversity(zernike).policy(P)
    _one_line(e, "env_params")
    # the methods that model the mirror as Zernike modes
    for make in (lambda: LinearPhaseDiversity(P), lambda: MyopicPhaseDiversity(P),
                 lambda: cramer_rao_bound(P.replace(snr=100.0)), lambda: closed_loop_policy(lambda i: i, P)):
        with pytest.raises(ValueError) as e:
            make()
        assert "'gaussian'" in _one_line(e, "dm")
    from wavefront_rl.runs.compare import ConfigError, compare

    with pytest.raises(ConfigError) as e:
        compare((), ("pd", "linear"), n_screens=2, output=tmp_path / "cmp", progress=False,
                env_changes={"dm": "gaussian", "detector_pixels": 16})
    assert str(e.value).startswith("--estimators must be among pd,oracle") and "'linear'" in str(e.value)
    assert not (tmp_path / "cmp").exists()  # refused before any folder is made
