"""The actuator mirror's errors on a bench (EnvParams(dm_errors=MirrorErrors(...))): the nominal
environment without them, the bench's images those of the erroneous mirror while the controller's
commands, modes and model stay nominal, the actual mirror's fitting limit, the configuration and
its one-line errors."""

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators import images_from_observation
from wavefront_rl.estimators.phase_diversity import command_zernike_nm, mirror_phase_rad
from wavefront_rl.optics import dm
from wavefront_rl.optics.dm import MirrorErrors
from wavefront_rl.optics.instrument import images_of_phase, strehl_on_axis
from wavefront_rl.runs.config import ConfigError, resolve

#: The smallest mirror, noise-free: 8 x 8 actuators (60 active), a 16-pixel detector.
P = EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=16, snr=None)
#: One of each error, then all of them together.
ERRORS = {
    "gains": MirrorErrors(gain_rms=0.2, seed=3),
    "dead": MirrorErrors(dead=(19, 40)),
    "stuck": MirrorErrors(stuck=((27, 200.0),)),
    "shift": MirrorErrors(shift_pitch=(0.25, -0.1)),
    "rotation": MirrorErrors(rotation_deg=2.0),
    "magnification": MirrorErrors(magnification=0.05),
    "all": MirrorErrors(gain_rms=0.1, dead=(19,), stuck=((27, -150.0),), shift_pitch=(0.2, 0.1),
                        rotation_deg=-1.5, magnification=-0.03, seed=1),
}


def _screens(p, n=4):
    return core.sample_screen(jax.random.PRNGKey(11), p, (n,))


def _command(p, n=4):
    """The nominal best command of the screens plus 0.05 (50 nm per actuator) of noise."""
    best = core.perfect_action(_screens(p, n), p)
    return jnp.clip(best + 0.05 * jax.random.normal(jax.random.PRNGKey(5), best.shape), -1.0, 1.0)


def _episode(p, n=4):
    """Reset on the screens, one step with :func:`_command`: ``(obs0, (obs, reward, info))``."""
    screens, action = _screens(p, n), _command(p, n)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    obs0, state, info0 = jax.vmap(lambda k, c: core.reset_to(k, c, p))(keys, screens)
    obs, _, reward, _, _, info = jax.vmap(lambda k, s, a: core.step(k, s, a, p))(
        jax.random.split(jax.random.PRNGKey(1), n), state, action)
    return obs0, (obs, reward, info), info0


@pytest.mark.parametrize("errors", [None, MirrorErrors(), MirrorErrors(seed=7)],
                         ids=["None", "MirrorErrors()", "seed only"])
def test_no_errors_is_the_nominal_environment_bit_for_bit(errors):
    q = P.replace(dm_errors=errors, snr=100.0)
    p = P.replace(snr=100.0)
    assert q.mirror.actual is p.mirror.model and q.mirror.nominal() is p.mirror
    a, b = _episode(p), _episode(q)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    s = _screens(p)
    for f in (core.fitting_limit_strehl, core.model_limit_strehl, core.bench_perfect_action):
        np.testing.assert_array_equal(f(s, q), f(s, p))
    np.testing.assert_array_equal(core.bench_perfect_action(s, p), core.perfect_action(s, p))


@pytest.mark.parametrize("name", list(ERRORS))
def test_bench_images_are_the_erroneous_mirrors_and_the_command_stays_nominal(name):
    errors = ERRORS[name]
    q = P.replace(dm_errors=errors)
    screens, action = _screens(q), _command(P)
    _, (obs, _, info), info0 = _episode(q)
    _, (obs_nominal, _, _), _ = _episode(P)
    # by hand: the erroneous mirror of make_mirror, driven by the nominal command
    mirror = dm.make_mirror(P.n_pupil, 8, errors=errors)
    optics = dm.make_mirror_optics(P.instrument, mirror)
    command_nm = core.dm_command_nm(action, P)
    phase = dm.mirror_phase(optics, screens, command_nm)
    images = images_of_phase(P.instrument, phase)
    np.testing.assert_allclose(images_from_observation(obs, q), images, atol=1e-6)
    np.testing.assert_allclose(info["strehl"], strehl_on_axis(images), atol=1e-6)
    residual = phase * P.wavelength_nm / (2 * np.pi)
    np.testing.assert_allclose(info["residual_rms_nm"], core.pupil_rms(residual, P), rtol=1e-5)
    # the errors show in the images (a stuck actuator also in the reset's, mirror flat)
    assert float(jnp.abs(obs[:, :-60] - obs_nominal[:, :-60]).max()) > 1e-3
    if name == "stuck":
        flat = dm.mirror_phase(optics, screens, jnp.zeros((4, 60)))
        np.testing.assert_allclose(info0["strehl"], strehl_on_axis(images_of_phase(P.instrument, flat)),
                                   atol=1e-6)
    # the observation's command is the one given (action units), the controller's mapping nominal
    np.testing.assert_array_equal(obs[:, -60:], action)
    np.testing.assert_array_equal(core.dm_command_nm(action, q), command_nm)
    np.testing.assert_allclose(core.applied_dm_shape_nm(action, q),
                               dm.mirror_wavefront_nm(mirror, command_nm), atol=1e-4)
    np.testing.assert_array_equal(core.dm_shape_nm(action, q), core.dm_shape_nm(action, P))


@pytest.mark.parametrize("fields", [dict(), dict(dm_n_controlled=30),
                                    dict(dm_n_controlled=21, dm_basis="zernike")],
                         ids=["actuators", "30 modes", "21 Zernike-fit modes"])
def test_the_controller_knows_only_the_nominal_mirror(fields):
    p = P.replace(**fields)
    q = p.replace(dm_errors=ERRORS["all"])
    assert q.mirror.model is p.mirror.model  # the controller's calibration
    assert q.mirror.nominal() is p.mirror and not q.mirror.is_nominal
    bench = q.mirror.actual
    assert bench is not p.mirror.model and bench.errors == ERRORS["all"]
    for name in ("mode_to_command", "modes", "mode_frequency", "active"):
        np.testing.assert_array_equal(getattr(bench, name), getattr(p.mirror.model, name))
    assert not np.allclose(bench.influence, p.mirror.model.influence)
    assert (q.n_actuators, q.observation_size, q.resolved_action_scale_nm) == \
        (p.n_actuators, p.observation_size, p.resolved_action_scale_nm)
    s = _screens(p)
    np.testing.assert_array_equal(core.perfect_action(s, q), core.perfect_action(s, p))
    # phase diversity's model: the nominal mirror
    command = jnp.clip(core.perfect_action(s, p), -1.0, 1.0)
    np.testing.assert_array_equal(mirror_phase_rad(command, q), mirror_phase_rad(command, p))
    np.testing.assert_array_equal(command_zernike_nm(command, q), command_zernike_nm(command, p))
    assert q.nominal() == p and p.nominal() is p


@pytest.mark.parametrize("name,fields", [("all", dict()), ("dead", dict()), ("stuck", dict()),
                                         ("all", dict(dm_n_controlled=30))],
                         ids=["all, actuators", "dead", "stuck", "all, 30 modes"])
def test_fitting_limit_is_the_actual_mirrors(name, fields):
    q = P.replace(dm_errors=ERRORS[name], **fields)
    s = _screens(q)
    limit = np.asarray(core.fitting_limit_strehl(s, q))
    model = np.asarray(core.model_limit_strehl(s, q))
    assert np.all(limit >= model - 1e-3)  # the actual mirror's best beats the model's command
    assert np.mean(limit - model) > 0.005  # by a margin, with these errors
    best = core.bench_perfect_action(s, q)
    for i in range(s.shape[0]):
        fit = core.fitting_limit(np.asarray(s[i]), q)  # host: lsq_linear on the actual mirror
        assert limit[i] == pytest.approx(fit["strehl"], abs=2e-3)
        if not fields:
            np.testing.assert_allclose(best[i], fit["action"], atol=2e-3)
            gone = list(ERRORS[name].dead) + [k for k, _ in ERRORS[name].stuck]
            np.testing.assert_array_equal(np.asarray(best)[i, gone], 0.0)
    # the environment's Strehl of that command is the limit
    _, state, _ = jax.vmap(lambda k, c: core.reset_to(k, c, q))(jax.random.split(jax.random.PRNGKey(0), 4), s)
    info = jax.vmap(lambda k, st, a: core.step(k, st, a, q))(
        jax.random.split(jax.random.PRNGKey(1), 4), state, best)[5]
    np.testing.assert_allclose(info["strehl"], limit, atol=1e-6)


def test_config_round_trip_and_overrides():
    base = {"env": {"dm": "gaussian", "detector_pixels": 16}}
    nominal = resolve(base)
    assert "dm_errors" not in nominal.to_toml()  # the nominal mirror: written as before
    cfg = resolve(base, ["dm_errors.gain_rms=0.1", "env.dm_errors.dead=[3, 17]",
                         "dm_errors.stuck=[[5, 200]]", "dm_errors.shift_pitch=[0.25, 0]",
                         "dm_errors.rotation_deg=2", "dm_errors.seed=4"])
    e = cfg.env.dm_errors
    assert e == MirrorErrors(gain_rms=0.1, dead=(3, 17), stuck=((5, 200.0),), shift_pitch=(0.25, 0.0),
                             rotation_deg=2.0, seed=4)
    assert isinstance(e.stuck[0][1], float) and isinstance(e.rotation_deg, float)
    text = cfg.to_toml()
    table = tomllib.loads(text)["env"]["dm_errors"]
    assert "magnification" not in table  # defaults are left out
    again = resolve(tomllib.loads(text))
    assert again.env == cfg.env and again.to_toml() == text
    assert again.env.structure_key != nominal.env.structure_key  # its own program
    empty = resolve({"env": {**base["env"], "dm_errors": {}}})
    assert empty.env.dm_errors == MirrorErrors() and resolve(tomllib.loads(empty.to_toml())).env == empty.env
    # an override on a file's table keeps its other fields
    on_file = resolve({"env": {**base["env"], "dm_errors": {"gain_rms": 0.05}}}, ["dm_errors.dead=[1]"])
    assert on_file.env.dm_errors == MirrorErrors(gain_rms=0.05, dead=(1,))


@pytest.mark.parametrize("override,message", [
    ("dm_errors.gain_rms=0.7", "dm_errors.gain_rms must be a number in [0, 0.5], got 0.7"),
    ("dm_errors.dead=[60]", "dm_errors.dead must be indices among the 60 active actuators"),
    ("dm_errors.stuck=[[5, 2000.0]]", "dm_errors.stuck must be (index, value_nm) pairs with "
                                     "|value_nm| <= dm_stroke_nm = 1000"),
    ("dm_errors.stuck=[5]", "dm_errors.stuck must be a list of [index, value_nm] pairs"),
    ("dm_errors.dead=3", "dm_errors.dead must be a list"),
    ("dm_errors.rotation_deg=60", "dm_errors.rotation_deg must be a number in [-45, 45]"),
    ("dm_errors.shift_pitch=[3, 0]", "dm_errors.shift_pitch must be a pair (dx, dy) of pitches"),
    ("dm_errors.magnification=0.5", "dm_errors.magnification must be a relative error"),
    ("dm_errors.foo=1", "unknown parameter dm_errors.foo; fields: gain_rms"),
])
def test_bad_errors_get_one_line_messages(override, message):
    with pytest.raises(ConfigError) as e:
        resolve({"env": {"dm": "gaussian", "detector_pixels": 16}}, [override])
    assert message in str(e.value) and "\n" not in str(e.value)


def test_refusals():
    with pytest.raises(ValueError, match=r"^dm_errors must be None with dm='zernike'"):
        EnvParams(dm_errors=MirrorErrors(gain_rms=0.1))
    with pytest.raises(ValueError, match=r"^dm_errors has no field\(s\) \['gains'\]"):
        P.replace(dm_errors={"gains": 0.1})
    with pytest.raises(ValueError, match=r"^dm_errors must be None, a MirrorErrors or a table"):
        P.replace(dm_errors=0.1)
    with pytest.raises(ValueError, match=r"^bench_perfect_action needs dm='gaussian'"):
        core.bench_perfect_action(jnp.zeros(21), EnvParams())
    # a dict is a MirrorErrors
    assert P.replace(dm_errors={"dead": [2]}).dm_errors == MirrorErrors(dead=(2,))
