"""The mirror interface (optics/mirror.py): both mirrors implement it, the ideal Zernike mirror
agrees with an independent influence-basis model of itself, and a third mirror kind defined
here runs through ``core.reset`` / ``core.step`` with no change in ``env/`` (the environment
asks the mirror, never its kind)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.actuator_mirror import ActuatorMirror
from wavefront_rl.optics.instrument import images_of_phase, images_peak_units, pupil_polar
from wavefront_rl.optics.mirror import (MIRROR_KINDS, DeformableMirror, ZernikeMirror, mirror_for,
                                        register_mirror_kind)
from wavefront_rl.optics.zernike import zernike_basis

ZERNIKE = EnvParams(snr=None)
GAUSSIAN = EnvParams(dm="gaussian", dm_actuators_across=6, detector_pixels=16, snr=None)
MODAL = GAUSSIAN.replace(dm_n_controlled=10, dm_basis="zernike")
INTERFACE = ("screen_modes", "command_nm", "shape_nm",
             "applied_shape_nm", "residual_nm", "residual_rms_nm", "residual_wrapping",
             "clean_images", "perfect_action")


def _screens(p, n=3):
    return core.sample_screen(jax.random.PRNGKey(3), p, (n,))


@pytest.mark.parametrize("p", [ZERNIKE, GAUSSIAN, MODAL], ids=["zernike", "actuators", "modes"])
def test_both_mirrors_implement_the_interface(p):
    m = p.mirror
    assert isinstance(m, DeformableMirror) and m.kind == p.dm and p.mirror is m  # cached
    for name in INTERFACE:  # every method is the kind's own, not the interface's
        assert getattr(type(m), name) is not getattr(DeformableMirror, name), name
    c = _screens(p)
    action = 0.3 * jnp.ones((3, p.n_actuators))
    assert m.command_nm(action, p).shape[:-1] == (3,)
    assert m.clean_images(c, action, p).shape == (3, 2, p.detector_pixels, p.detector_pixels)
    assert m.perfect_action(c, p).shape == (3, p.n_actuators)
    rms = m.residual_rms_nm(c, action, p)
    assert rms.shape == (3,) and np.all(np.isfinite(rms))
    wrap = m.residual_wrapping(c, action, p)
    # the wrapping's RMS is the sampled map's: on the Zernike mirror within the 36-sample
    # pupil's departure from orthonormal modes (0.2 % here) of the coefficients' norm
    np.testing.assert_allclose(wrap["rms_nm"], rms, rtol=5e-3)
    # the model's best action leaves less than no action (the correctable part removed)
    best = m.residual_rms_nm(c, m.perfect_action(c, p), p)
    assert np.all(best < m.residual_rms_nm(c, jnp.zeros_like(action), p))
    assert m.nominal() is m and m.is_nominal
    assert p.screen_modes == m.screen_modes(p) == (p.n_modes if m.has_fitting_limit else p.n_actuators)


def test_capabilities_and_refusals_are_the_mirrors():
    z, g = ZERNIKE.mirror, GAUSSIAN.mirror
    assert isinstance(z, ZernikeMirror) and isinstance(g, ActuatorMirror)
    assert (z.zernike_residual, z.has_fitting_limit, z.derives_command_length) == (True, False, False)
    assert (g.zernike_residual, g.has_fitting_limit, g.derives_command_length) == (False, True, True)
    assert z.config_fields == () and "dm_errors" not in g.config_fields
    assert z.default_action_scale_nm(ZERNIKE) is None
    assert g.default_action_scale_nm(GAUSSIAN) == GAUSSIAN.dm_stroke_nm == GAUSSIAN.resolved_action_scale_nm
    with pytest.raises(ValueError, match=r"^fitting_limit_strehl needs dm='gaussian' \(an actuator "
                       r"mirror\), got dm='zernike'$"):
        z.fitting_limit_strehl(_screens(ZERNIKE), ZERNIKE)
    with pytest.raises(ValueError, match=r"^dm must be 'zernike' for X \(with dm='gaussian' use Y\), "
                       r"got 'gaussian'$"):
        g.require_zernike_residual("X", "Y")
    z.require_zernike_residual("X", "Y")  # no error


def test_a_bench_is_the_mirror_with_its_errors_and_nominal_drops_them():
    """Either kind: the mirror carries the bench's errors (``dm_errors`` or ``mismatch``),
    ``nominal()`` is the model's mirror, ``EnvParams.nominal()`` the model's record."""
    q = GAUSSIAN.replace(dm_errors={"dead": [3], "gain_rms": 0.1})
    m = q.mirror
    assert m.has_errors and not m.is_nominal and m.errors == q.dm_errors
    assert m.model is GAUSSIAN.mirror.model and m.bench_optics(q.instrument) is None
    assert m.nominal() is GAUSSIAN.mirror is q.nominal().mirror
    assert m.actual is not m.model and m.actual.gains[3] == 0.0
    same = GAUSSIAN.replace(dm_errors={})  # errors that change nothing: nominal, another record
    assert same.mirror.has_errors and same.mirror.is_nominal and same.nominal() == GAUSSIAN
    z = ZERNIKE.replace(mismatch={"defocus_error": 0.1, "dm_gain_rms": 0.05})
    assert z.mirror.has_errors and z.mirror.errors is z.mismatch
    assert z.mirror.nominal() is ZERNIKE.mirror is z.nominal().mirror and z.nominal() == ZERNIKE
    assert z.bench_optics is z.mirror.bench_optics(z.instrument) is not None and z.bench_bank is None
    bank = ZERNIKE.replace(mismatch=[{"defocus_error": 0.1}, {"dm_gain_rms": 0.05}])
    assert bank.bench_optics is None and len(bank.bench_bank.mismatches) == 2
    # the bench's shape is the gains applied to the action; the model's is the action's
    a = jnp.full((ZERNIKE.n_actuators,), 0.5)
    assert not np.allclose(z.mirror.applied_shape_nm(a, z), z.mirror.shape_nm(a, z))
    np.testing.assert_array_equal(z.mirror.shape_nm(a, z), ZERNIKE.mirror.applied_shape_nm(a, ZERNIKE))


def _influence_images_and_strehl(c, action, p):
    """The ideal Zernike mirror written as an influence basis: actuator k's influence is the
    map of Zernike Noll k+2 on the pupil (nm per nm, from zernike_basis itself, float64); the
    in-focus phase is the aberration's map plus the sum of the influences times the commands."""
    xx, yy = pupil_polar(p.n_pupil)
    maps = zernike_basis(p.n_modes, xx, yy).reshape(p.n_modes, -1)  # nm per nm
    influence = maps[: p.n_actuators]
    command = np.asarray(action, np.float64) * p.resolved_action_scale_nm
    wavefront = np.asarray(c, np.float64) @ maps + command @ influence
    phase = (2 * np.pi / p.wavelength_nm * wavefront).reshape(-1, p.n_pupil, p.n_pupil)
    a = np.asarray(p.instrument.aperture, np.float64)
    strehl = np.abs(np.sum(a * np.exp(1j * phase), axis=(-2, -1)) / a.sum()) ** 2
    return images_of_phase(p.instrument, jnp.asarray(phase, jnp.float32)), strehl


def test_zernike_mirror_equals_its_influence_basis_model():
    """Images within 1e-6 peak units and on-axis Strehl within 1e-6 (float32 phases and MFT
    against float64 maps and an exact pupil mean; measured 5e-8 and 2e-9), for a partial
    correction (0.8 of the perfect action plus a random 0.05)."""
    p = ZERNIKE
    c = _screens(p)
    noise = jax.random.uniform(jax.random.PRNGKey(5), (3, p.n_actuators), minval=-1, maxval=1)
    action = jnp.clip(0.8 * p.mirror.perfect_action(c, p) + 0.05 * noise, -1.0, 1.0)
    want_images, want_strehl = _influence_images_and_strehl(c, action, p)
    assert np.all(want_strehl > 0.3) and np.all(want_strehl < 0.99)
    np.testing.assert_allclose(p.mirror.clean_images(c, action, p), want_images, atol=1e-6)
    _, state, _ = jax.vmap(lambda k, x: core.reset_to(k, x, p))(jax.random.split(jax.random.PRNGKey(1), 3), c)
    obs, _, _, _, _, info = jax.vmap(lambda k, s, a: core.step(k, s, a, p))(
        jax.random.split(jax.random.PRNGKey(2), 3), state, action)
    m2 = p.image_size
    np.testing.assert_allclose(obs[:, :m2].reshape(3, p.detector_pixels, -1), want_images[:, 0], atol=1e-6)
    np.testing.assert_allclose(info["strehl"], want_strehl, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# A third mirror kind: env/ runs it without knowing it
# ------------------------------------------------------------------------------------------------


class TipTiltMirror(DeformableMirror):
    """A test mirror: a fast steering mirror that only makes tip and tilt (Noll 2, 3), at a
    fixed 200 nm per action unit, whatever ``n_actuators`` says (its command length is 2)."""

    kind = "tiptilt_test"
    fields = ("n_modes",)
    derives_command_length = True
    zernike_residual = True
    SCALE_NM = 200.0

    def __init__(self, n_modes):
        self.n_modes = n_modes

    @classmethod
    def from_fields(cls, n_modes):
        return cls(n_modes)

    @classmethod
    def command_length(cls, params):
        return 2

    def screen_modes(self, params):
        return params.n_modes

    def default_action_scale_nm(self, params):
        return self.SCALE_NM

    def command_nm(self, action, params):
        return jnp.asarray(action, jnp.float32) * jnp.float32(params.resolved_action_scale_nm)

    def shape_nm(self, action, params):
        d = self.command_nm(action, params)
        return jnp.pad(d, [(0, 0)] * (d.ndim - 1) + [(0, self.n_modes - 2)])

    def applied_shape_nm(self, action, params, bench=None):
        return self.shape_nm(action, params)

    def residual_nm(self, aberration_nm, action, params, bench=None):
        return aberration_nm + self.shape_nm(jnp.clip(action, -1.0, 1.0), params)

    def residual_rms_nm(self, aberration_nm, action, params, bench=None):
        r = self.residual_nm(aberration_nm, action, params)
        return jnp.sqrt(jnp.sum(r * r, axis=-1))

    def residual_wrapping(self, aberration_nm, action, params, bench=None):
        r = self.residual_rms_nm(aberration_nm, action, params)
        return {"rms_nm": r, "wrapped_rms_nm": r, "wrapped_fraction": jnp.zeros_like(r)}

    def clean_images(self, aberration_nm, action, params):
        return images_peak_units(params.instrument, aberration_nm + self.shape_nm(action, params))

    def perfect_action(self, aberration_nm, params):
        return -jnp.asarray(aberration_nm)[..., :2] / params.resolved_action_scale_nm


@pytest.fixture
def tiptilt_kind():
    register_mirror_kind(TipTiltMirror)
    yield TipTiltMirror
    del MIRROR_KINDS[TipTiltMirror.kind]
    mirror_for.cache_clear()


def test_a_new_mirror_kind_runs_through_reset_and_step(tiptilt_kind):
    p = EnvParams(dm="tiptilt_test", snr=None)
    assert isinstance(p.mirror, TipTiltMirror) and p.n_actuators == 2
    assert p.resolved_action_scale_nm == 200.0 and p.observation_size == 2 * p.image_size + 2
    obs, state = jax.jit(lambda k: core.reset_batch(k, 4, p))(jax.random.PRNGKey(0))
    assert obs.shape == (4, p.observation_size) and state.dm_command.shape == (4, 2)
    c = state.aberration_nm
    assert np.all(c[:, -1] != 0)  # screens of all n_modes (the mirror's screen_modes)
    action = p.mirror.perfect_action(c, p)
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, p)))
    obs, state, reward, _, _, info = step(jax.random.split(jax.random.PRNGKey(1), 4), state, action)
    # tip and tilt cancelled (where within the range): the residual is the other modes
    within = np.all(np.abs(action) <= 1.0, axis=-1)
    assert within.any()
    np.testing.assert_allclose(info["residual_rms_nm"][within],
                               jnp.sqrt(jnp.sum(c[:, 2:] ** 2, axis=-1))[within], rtol=1e-5)
    flat = c.at[:, :2].set(0.0)
    np.testing.assert_allclose(info["strehl"][within],
                               images_peak_units(p.instrument, flat)[within, 0, 8, 8], atol=1e-5)
    np.testing.assert_array_equal(state.dm_command, jnp.clip(action, -1, 1))
    assert np.all(reward <= 0)
