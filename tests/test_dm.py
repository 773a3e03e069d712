"""The actuator deformable mirror (optics/dm.py): against HCIPy, its modes, its fitting limit,
its errors and its parameter checks."""

import hcipy
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from wavefront_rl.optics import dm
from wavefront_rl.optics.instrument import pupil_polar
from wavefront_rl.optics.zernike import zernike_basis

#: The issue's tolerance: surfaces agree with HCIPy's to 1e-3 of their RMS.
HCIPY_RTOL = 1e-3


def hcipy_influence(n_pupil, n_across, coupling=0.15, spacing_scale=1.0, z_tilt=0.0,
                    shift=(0.0, 0.0)):
    """HCIPy's Gaussian influence functions ``(N^2, n_pupil^2)`` on our pupil grid (D = 1)."""
    grid = hcipy.make_pupil_grid(n_pupil, 1.0)
    if shift != (0.0, 0.0):  # the mirror moved by +shift: evaluate it at x - shift
        grid = grid.shifted(-np.asarray(shift))
    ifs = hcipy.make_gaussian_influence_functions(grid, n_across, spacing_scale / n_across,
                                                  crosstalk=coupling, z_tilt=z_tilt)
    return np.asarray(ifs.transformation_matrix.todense()).T, ifs


def rel_err(a, b):
    """Largest difference over the RMS of the reference."""
    return np.abs(a - b).max() / np.sqrt(np.mean(b**2))


@pytest.mark.parametrize("n_across, n_pupil, coupling", [(8, 36, 0.15), (12, 36, 0.15),
                                                         (5, 20, 0.3), (12, 40, 0.05)])
def test_influence_functions_match_hcipy(n_across, n_pupil, coupling):
    ref, _ = hcipy_influence(n_pupil, n_across, coupling)
    ours = dm.gaussian_influence(n_pupil, n_across, coupling)
    assert ours.shape == ref.shape == (n_across**2, n_pupil**2)
    assert rel_err(ours, ref) < HCIPY_RTOL
    mirror = dm.make_mirror(n_pupil, n_across, coupling)
    assert rel_err(mirror.influence, ref[mirror.active]) < HCIPY_RTOL


@pytest.mark.parametrize("n_across, n_pupil", [(8, 36), (12, 36)])
def test_surfaces_match_hcipy_deformable_mirror(n_across, n_pupil):
    """Random commands: our wavefront is HCIPy's ``opd`` with ``actuators`` = command / 2 (surface)."""
    mirror = dm.make_mirror(n_pupil, n_across)
    _, ifs = hcipy_influence(n_pupil, n_across)
    hdm = hcipy.DeformableMirror(ifs)
    rng = np.random.default_rng(0)
    for _ in range(5):
        command = rng.uniform(-300, 300, mirror.n_active)
        full = np.zeros(n_across**2)
        full[mirror.active] = command
        hdm.actuators = full * 1e-9 / 2  # metres of surface
        opd_nm = np.asarray(hdm.opd) * 1e9
        ours = np.asarray(dm.mirror_wavefront_nm(mirror, command), np.float64).ravel()
        assert rel_err(ours, opd_nm) < HCIPY_RTOL  # float32 in JAX: about 1e-7
        assert rel_err(command @ mirror.influence, opd_nm) < 1e-12  # float64 on the host


def test_misregistration_matches_hcipy():
    """Rotation is HCIPy's z_tilt, magnification its actuator spacing, shift its grid shifted."""
    n_across, n_pupil = 8, 36
    ref, _ = hcipy_influence(n_pupil, n_across, z_tilt=np.deg2rad(7.0))
    assert rel_err(dm.gaussian_influence(n_pupil, n_across, rotation_deg=7.0), ref) < HCIPY_RTOL
    ref, _ = hcipy_influence(n_pupil, n_across, spacing_scale=1.05)
    assert rel_err(dm.gaussian_influence(n_pupil, n_across, magnification=0.05), ref) < HCIPY_RTOL
    ref, _ = hcipy_influence(n_pupil, n_across, shift=(0.3 / n_across, -0.2 / n_across))
    got = dm.gaussian_influence(n_pupil, n_across, shift_pitch=(0.3, -0.2))
    assert rel_err(got, ref) < HCIPY_RTOL
    # all three together: T x = (1 + m) R x + s
    ref, _ = hcipy_influence(n_pupil, n_across, spacing_scale=0.97, z_tilt=np.deg2rad(-4.0),
                             shift=(0.1 / n_across, 0.25 / n_across))
    got = dm.gaussian_influence(n_pupil, n_across, shift_pitch=(0.1, 0.25), rotation_deg=-4.0,
                                magnification=-0.03)
    assert rel_err(got, ref) < HCIPY_RTOL


def test_geometry_coupling_and_active_set():
    # with 3 samples per pitch the pupil samples fall on the actuator centres
    n_across = 8
    influence = dm.gaussian_influence(3 * n_across, n_across, 0.2)
    offset = 0.2**9  # the truncation at 3 pitches subtracts g(3 p) = c^9
    k = 3 * n_across + 3  # actuator (3, 3)
    f = influence[k].reshape(3 * n_across, 3 * n_across)
    centre = (3 * 3 + 1, 3 * 3 + 1)
    assert f[centre] == pytest.approx(1 - offset, abs=1e-12)
    for dy, dx in ((0, 3), (3, 0), (0, -3), (-3, 0)):  # the four nearest actuators
        assert f[centre[0] + dy, centre[1] + dx] == pytest.approx(0.2 - offset, abs=1e-12)
    assert f[centre[0] + 3, centre[1] + 3] == pytest.approx(0.2**2 - offset, abs=1e-12)
    assert f[centre[0], centre[1] + 10] == 0.0  # beyond 3 pitches
    counts = {n: int(dm.active_actuators(n).sum()) for n in (8, 12, 24)}
    assert counts == {8: 60, 12: 124, 24: 484}
    # the active ones are those within half a pitch of the pupil
    pos = dm.actuator_positions(12)
    r = np.hypot(pos[:, 0], pos[:, 1]) * 12
    assert np.all(r[dm.active_actuators(12)] <= 6.5) and np.all(r[~dm.active_actuators(12)] > 6.5)


def zernike_maps(n_pupil, n_modes):
    xx, yy = pupil_polar(n_pupil)
    return zernike_basis(n_modes, xx, yy).reshape(n_modes, -1)


def test_mirror_modes_orthonormal_and_ordered_by_spatial_frequency():
    mirror = dm.make_mirror(36, 8)
    pupil = mirror.pupil
    m = mirror.modes[:, pupil]
    gram = m @ m.T / pupil.sum()
    np.testing.assert_allclose(gram, np.eye(mirror.n_active), atol=1e-9)
    np.testing.assert_allclose(m.mean(axis=1), 0, atol=1e-12)  # piston removed
    assert np.all(mirror.modes[:, ~pupil] == 0)
    # each mode is what the mirror makes for its commands
    surfaces = mirror.mode_to_command.T @ mirror.influence
    surfaces = surfaces[:, pupil] - surfaces[:, pupil].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(surfaces, m, atol=1e-9)
    # ordered by RMS spatial frequency: tip and tilt first, then defocus and the astigmatisms
    assert np.all(np.diff(mirror.mode_frequency) >= -1e-9)
    z = zernike_maps(36, 5)[:, pupil]
    z = z - z.mean(axis=1, keepdims=True)
    z = z / np.sqrt(np.mean(z**2, axis=1, keepdims=True))
    overlap = m[:5] @ z.T / pupil.sum()
    assert overlap[0, 0] > 0.95 and overlap[1, 1] > 0.95  # tip along +x, tilt along +y
    assert np.sum(overlap[2:5, 2:5] ** 2, axis=1).min() > 0.85  # defocus and astigmatisms
    assert mirror.mode_frequency[0] < 1.0 < 0.5 * 8 * 0.9 < mirror.mode_frequency[-1]
    # the modes are pinned down (degenerate pairs split by parity): tip is odd in x, even in y
    tip = mirror.modes[0].reshape(36, 36)
    np.testing.assert_allclose(tip[:, ::-1], -tip, atol=1e-9)
    np.testing.assert_allclose(tip[::-1, :], tip, atol=1e-9)


def test_fitting_limit_of_a_mirror_shape_is_zero():
    mirror = dm.make_mirror(36, 8)
    command = np.random.default_rng(1).uniform(-400, 400, mirror.n_active)
    wavefront = -(command @ mirror.influence) + 37.0  # any piston
    fit = dm.fitting_limit(mirror, wavefront, 500.0)
    assert fit["input_rms_nm"] > 100
    assert fit["rms_nm"] < 1e-6
    assert fit["strehl"] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(fit["command_nm"], command, atol=1e-6)
    assert fit["saturated"] == 0


def test_fitting_limit_of_a_high_order_wavefront():
    mirror = dm.make_mirror(36, 8)
    z = zernike_maps(36, 150)
    wavefront = 40.0 * z[140]  # radial order 16: far beyond 8 actuators' control radius
    fit = dm.fitting_limit(mirror, wavefront, 500.0)
    assert 0.8 * fit["input_rms_nm"] < fit["rms_nm"] < fit["input_rms_nm"]
    assert fit["strehl"] < 0.95
    low = dm.fitting_limit(mirror, 40.0 * z[2], 500.0)  # defocus: nearly made
    assert low["rms_nm"] < 0.1 * low["input_rms_nm"]
    # least squares: no other command does better
    other = low["command_nm"] + np.random.default_rng(2).normal(0, 1.0, mirror.n_active)
    res = 40.0 * z[2] + other @ mirror.influence
    res = res[mirror.pupil] - res[mirror.pupil].mean()
    assert np.sqrt(np.mean(res**2)) > low["rms_nm"]


def test_fitting_limit_within_the_stroke_and_box_least_squares():
    """A small stroke binds: the bounded fit keeps every command within it, does worse than the
    unbounded one, and the JAX solver finds the same commands."""
    wavefront = 150.0 * zernike_maps(36, 10)[[0, 2, 9]].sum(axis=0)
    free = dm.fitting_limit(dm.make_mirror(36, 8, stroke_nm=1e5), wavefront, 500.0)
    mirror = dm.make_mirror(36, 8, stroke_nm=200.0)
    fit = dm.fitting_limit(mirror, wavefront, 500.0)
    assert np.abs(fit["command_nm"]).max() <= 200.0 + 1e-9
    assert fit["saturated"] >= 3
    assert fit["rms_nm"] > free["rms_nm"] + 1.0
    # the same problem in JAX: x^T H x / 2 + b^T x in units of the stroke
    pupil = mirror.pupil
    a = mirror.influence[:, pupil] - mirror.influence[:, pupil].mean(axis=1, keepdims=True)
    w = wavefront[pupil] - wavefront[pupil].mean()
    s = mirror.stroke_nm
    h, b = s * s * a @ a.T / pupil.sum(), s * a @ w / pupil.sum()
    x0 = np.clip(-np.linalg.solve(h, b), -1, 1)
    x = np.asarray(dm.box_least_squares(jnp.asarray(h), jnp.asarray(b), 1.0, jnp.asarray(x0),
                                        iterations=300))
    ref = lsq_linear(a.T * s, -w, bounds=(-1, 1), method="bvls").x
    np.testing.assert_allclose(ref * s, fit["command_nm"], atol=1e-6)
    np.testing.assert_allclose(x * s, fit["command_nm"], atol=0.1)  # float32
    res = w + (x * s) @ a
    assert np.sqrt(np.mean(res**2)) == pytest.approx(fit["rms_nm"], rel=1e-3)


def test_fitting_limit_on_mirror_modes():
    mirror = dm.make_mirror(36, 8)
    target = 30.0 * mirror.modes[0] - 20.0 * mirror.modes[7] + 10.0 * mirror.modes[20]
    fit = dm.fitting_limit(mirror, target, 500.0, n_controlled=21)
    np.testing.assert_allclose(fit["modal_nm"][[0, 7, 20]], [-30.0, 20.0, -10.0], atol=1e-9)
    assert fit["rms_nm"] < 1e-9
    assert dm.fitting_limit(mirror, target, 500.0, n_controlled=20)["rms_nm"] == pytest.approx(
        10.0, rel=1e-9)


def test_jax_surfaces_and_modes_to_command():
    mirror = dm.make_mirror(36, 8)
    rng = np.random.default_rng(3)
    command = rng.uniform(-500, 500, (2, 3, mirror.n_active))
    got = np.asarray(dm.mirror_wavefront_nm(mirror, command))
    assert got.shape == (2, 3, 36, 36)
    np.testing.assert_allclose(got.reshape(2, 3, -1), command @ mirror.influence, atol=2e-3)
    modal = rng.normal(0, 20, 10)
    c = np.asarray(dm.modes_to_command(mirror, modal))
    np.testing.assert_allclose(c, mirror.mode_to_command[:, :10] @ modal, rtol=1e-5, atol=1e-3)
    clipped = np.asarray(dm.clip_to_stroke(mirror, np.array([2e3, -2e3, 10.0])))
    np.testing.assert_array_equal(clipped, [1000.0, -1000.0, 10.0])


def test_no_misregistration_is_the_nominal_mirror():
    nominal = dm.make_mirror(36, 8)
    zero = dm.make_mirror(36, 8, errors=dm.MirrorErrors(shift_pitch=(0.0, 0.0), rotation_deg=0,
                                                         magnification=0.0))
    np.testing.assert_array_equal(zero.influence, nominal.influence)
    np.testing.assert_array_equal(zero.offset_nm, 0.0)
    np.testing.assert_array_equal(zero.mode_to_command, nominal.mode_to_command)


def test_misregistration_moves_the_mirror():
    n = 8
    full = dm.gaussian_influence(36, n)
    # one pitch along +x: actuator (i, j) lands where (i, j + 1) was
    shifted = dm.gaussian_influence(36, n, shift_pitch=(1.0, 0.0))
    for i, j in ((3, 2), (4, 5), (0, 0)):
        np.testing.assert_allclose(shifted[i * n + j], full[i * n + j + 1], atol=1e-12)
    # 90 degrees counter-clockwise: (x, y) -> (-y, x); actuator (i, j) lands on (j, n - 1 - i)
    rotated = dm.gaussian_influence(36, n, rotation_deg=90.0)
    for i, j in ((1, 2), (5, 7)):
        np.testing.assert_allclose(rotated[i * n + j], full[j * n + (n - 1 - i)], atol=1e-12)
    # misregistered mirror keeps the nominal active set and modes, but not the nominal surfaces
    m = dm.make_mirror(36, n, errors=dm.MirrorErrors(magnification=0.05))
    nominal = dm.make_mirror(36, n)
    np.testing.assert_array_equal(m.mode_to_command, nominal.mode_to_command)
    assert rel_err(m.influence, nominal.influence) > 0.05


def test_dead_stuck_and_gain_errors():
    nominal = dm.make_mirror(36, 8)
    errors = dm.MirrorErrors(dead=(5, 30), stuck=[(12, 150.0)], gain_rms=0.1, seed=4)
    m = dm.make_mirror(36, 8, errors=errors)
    rng = np.random.default_rng(5)
    command = rng.uniform(-300, 300, m.n_active)
    surface = np.asarray(dm.mirror_wavefront_nm(m, command), np.float64).ravel()
    # a dead actuator contributes nothing: its command does not matter
    other = command.copy()
    other[[5, 30, 12]] = [999.0, -999.0, 500.0]
    np.testing.assert_allclose(np.asarray(dm.mirror_wavefront_nm(m, other)).ravel(), surface,
                               atol=1e-3)
    assert np.all(m.influence[[5, 30, 12]] == 0)
    # the stuck actuator sits at its value; the live ones move (1 + g) times their command
    np.testing.assert_allclose(m.offset_nm, 150.0 * nominal.influence[12], atol=1e-12)
    expected = (m.gains * command) @ nominal.influence + m.offset_nm
    np.testing.assert_allclose(surface, expected, atol=2e-3)
    live = np.ones(m.n_active, bool)
    live[[5, 30, 12]] = False
    assert 0.07 < np.std(m.gains[live] - 1) < 0.13
    again = dm.make_mirror(36, 8, errors=dm.MirrorErrors(dead=(5, 30), stuck=((12, 150.0),),
                                                         gain_rms=0.1, seed=4))
    np.testing.assert_array_equal(again.gains, m.gains)
    assert errors == again.errors and hash(errors) == hash(again.errors)
    # the fitting limit with a dead actuator is worse than without, and never commands it
    wavefront = 60.0 * zernike_maps(36, 6)[[0, 4]].sum(axis=0)
    fit = dm.fitting_limit(m, wavefront, 500.0)
    assert fit["command_nm"][[5, 30, 12]].tolist() == [0.0, 0.0, 0.0]
    assert fit["rms_nm"] > dm.fitting_limit(nominal, wavefront, 500.0)["rms_nm"]


@pytest.mark.parametrize("kwargs, name, allowed", [
    (dict(actuators_across=1), "actuators_across", "an integer >= 2"),
    (dict(actuators_across=8.0), "actuators_across", "an integer >= 2"),
    (dict(coupling=0.0), "coupling", "in (0, 1)"),
    (dict(coupling=1.0), "coupling", "in (0, 1)"),
    (dict(coupling=-0.2), "coupling", "in (0, 1)"),
    (dict(stroke_nm=0.0), "stroke_nm", "> 0"),
    (dict(stroke_nm=-5.0), "stroke_nm", "> 0"),
    (dict(stroke_nm=float("inf")), "stroke_nm", "> 0"),
    (dict(n_pupil=19), "n_pupil", ">= 2.5 samples per actuator pitch x 8 actuators = 20"),
])
def test_bad_mirror_parameters(kwargs, name, allowed):
    args = dict(n_pupil=36, actuators_across=8, coupling=0.15, stroke_nm=1000.0)
    args.update(kwargs)
    with pytest.raises(ValueError) as e:
        dm.make_mirror(**args)
    msg = str(e.value)
    assert msg.startswith(f"{name} must be") and allowed in msg and "\n" not in msg


def test_bad_n_controlled_and_errors():
    mirror = dm.make_mirror(36, 8)
    for bad in (0, 61, 2.0, -1):
        with pytest.raises(ValueError, match=r"^n_controlled must be None \(actuators\) or an "
                                             r"integer in \[1, 60\]"):
            dm.check_n_controlled(bad, mirror)
    dm.check_n_controlled(None, mirror)
    dm.check_n_controlled(60, mirror)
    for kwargs, name in [(dict(gain_rms=0.6), "gain_rms"), (dict(dead=(-1,)), "dead"),
                         (dict(dead=(3, 3)), "dead"), (dict(dead=(3,), stuck=((3, 1.0),)), "dead"),
                         (dict(shift_pitch=(3.0, 0.0)), "shift_pitch"),
                         (dict(rotation_deg=50.0), "rotation_deg"),
                         (dict(magnification=0.3), "magnification"), (dict(seed=-1), "seed")]:
        with pytest.raises(ValueError, match=f"^{name} must be"):
            dm.MirrorErrors(**kwargs)
    with pytest.raises(ValueError, match=r"^dead must be indices among the 60 active"):
        dm.make_mirror(36, 8, errors=dm.MirrorErrors(dead=(60,)))
    with pytest.raises(ValueError, match=r"^stuck must be values within the stroke"):
        dm.make_mirror(36, 8, stroke_nm=100.0, errors=dm.MirrorErrors(stuck=((0, 150.0),)))


def test_zernike_fit_basis_refuses_modes_the_mirror_cannot_tell_apart():
    """4 x 4 actuators (12 active) cannot hold 21 independent Zernike fits: a one-line error
    naming n_modes; 5 modes are fine and unit RMS."""
    with pytest.raises(ValueError) as e:
        dm.make_zernike_fit_mirror(36, 4, n_modes=21)
    msg = str(e.value)
    assert msg.startswith("n_modes must be at most the Zernike modes this 4 x 4 mirror tells apart")
    assert "\n" not in msg
    m = dm.make_zernike_fit_mirror(36, 4, n_modes=5)
    rms = np.sqrt(np.mean(m.modes[:, m.pupil] ** 2, axis=1))
    np.testing.assert_allclose(rms, 1.0, atol=1e-12)
