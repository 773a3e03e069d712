"""Physics of the simulator against HCIPy and analytic results (tolerances stated per test)."""

import warnings

import hcipy
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import j1

from wavefront_rl.env.core import sample_screen
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.instrument import (
    images_peak_units,
    make_instrument,
    normalize_channels,
    phase_wrapping,
    strehl_exact,
    strehl_from_images,
    wrapped_phase_stats,
)
from wavefront_rl.optics.mft import mft_blocks, mft_intensity, mft_matrix
from wavefront_rl.optics.trig import sincos
from wavefront_rl.optics.zernike import gram_matrix, noll_to_nm

N_DEFAULT = EnvParams().n_pupil


def hcipy_images(coeffs_nm, n_pupil, n_modes=21, wavelength_nm=500.0, m=16, q=2):
    """Both noise-free images by HCIPy, divided by the unaberrated in-focus peak."""
    pg = hcipy.make_pupil_grid(n_pupil, 1.0)
    fg = hcipy.make_focal_grid(q, m / (2 * q), spatial_resolution=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ap = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(1.0), pg, 1)
    zb = hcipy.make_zernike_basis(n_modes, 1.0, pg, starting_mode=2)
    prop = hcipy.FraunhoferPropagator(pg, fg)
    ref = prop(hcipy.Wavefront(ap + 0j, 1.0)).power.max()
    defocus = zb.transformation_matrix[:, 2] * 2 * np.pi / (2 * np.sqrt(3))
    out = []
    for c in np.atleast_2d(coeffs_nm):
        phase = zb.transformation_matrix @ c * 2 * np.pi / wavelength_nm
        imgs = [prop(hcipy.Wavefront(ap * np.exp(1j * (phase + d)), 1.0)).power.shaped / ref
                for d in (0.0, defocus)]
        out.append(np.stack(imgs))
    return np.array(out)


def test_sincos_accuracy():
    """The fast polynomial sin/cos: absolute error < 6e-7 against float64 for |x| <= 1000 rad."""
    x = np.concatenate([np.linspace(-1000, 1000, 2_000_001), np.pi * np.arange(-20, 21) / 2])
    x = x.astype(np.float32)
    s, c = jax.jit(sincos)(x)
    xd = x.astype(np.float64)
    assert np.abs(np.asarray(s, np.float64) - np.sin(xd)).max() < 6e-7
    assert np.abs(np.asarray(c, np.float64) - np.cos(xd)).max() < 6e-7
    s0, c0 = sincos(np.float32(0.0))
    assert float(s0) == 0.0 and float(c0) == 1.0


def test_real_block_mft_equals_complex_transform():
    """mft_intensity (real block products) equals |A U A^T|^2 in complex128 to 1e-5 of the peak,
    for random fields with a batch axis, at a non-square pixel count and an odd pupil."""
    rng = np.random.default_rng(0)
    for n, m, q in ((36, 16, 2.0), (21, 10, 1.5)):
        a = mft_matrix(n, m, q)
        u = rng.normal(size=(3, n, n)) + 1j * rng.normal(size=(3, n, n))
        ref = np.abs(a @ u @ a.T) ** 2
        right, left = mft_blocks(a)
        got = np.asarray(mft_intensity(u.real.astype(np.float32), u.imag.astype(np.float32), right, left))
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() < 1e-5 * ref.max()


def test_noll_indices_match_hcipy():
    for j in range(1, 67):
        assert noll_to_nm(j) == tuple(hcipy.mode_basis.noll_to_zernike(j)), j


def test_zernike_basis_matches_hcipy_sampling():
    inst = make_instrument(n_pupil=N_DEFAULT, n_modes=36)
    pg = hcipy.make_pupil_grid(N_DEFAULT, 1.0)
    zb = np.asarray(hcipy.make_zernike_basis(36, 1.0, pg, starting_mode=2).transformation_matrix).T
    ours = inst.basis_rad_per_nm / (2 * np.pi / 500.0)
    inside = inst.aperture.ravel() > 0
    np.testing.assert_allclose(ours[:, inside], zb[:, inside], atol=2e-5)


def test_gram_matrix_close_to_identity():
    inst = make_instrument(n_pupil=N_DEFAULT)
    basis = inst.basis_rad_per_nm.reshape(21, N_DEFAULT, N_DEFAULT) / (2 * np.pi / 500.0)
    g = gram_matrix(basis.astype(np.float64), inst.aperture)
    off = np.abs(g - np.diag(np.diag(g))).max()
    # measured 3.2e-2 at 36 samples (docs/physics.md); well above float error, far below 1
    assert 1e-3 < off < 0.05
    assert np.abs(np.diag(g) - 1).max() < 0.05


def test_images_match_hcipy():
    params = EnvParams()
    c = np.asarray(sample_screen(jax.random.PRNGKey(3), params, (8,)))
    ours = np.asarray(images_peak_units(params.instrument, c))
    ref = hcipy_images(c, params.n_pupil)
    assert np.abs(ours - ref).max() <= 1e-4


def test_centre_pixel_is_mean_of_exp_i_phi():
    params = EnvParams()
    c = np.array(sample_screen(jax.random.PRNGKey(4), params, (64,)))
    c[:, :2] = 0.0  # no tip/tilt: the peak need not be on axis, but the centre pixel is exact
    inst = params.instrument
    img = np.asarray(images_peak_units(inst, c))
    m = params.detector_pixels // 2
    phase = (c.astype(np.float64) @ inst.basis_rad_per_nm.astype(np.float64)).reshape(-1, N_DEFAULT, N_DEFAULT)
    p = inst.aperture.astype(np.float64)
    expected = np.abs((p * np.exp(1j * phase)).sum(axis=(1, 2)) / p.sum()) ** 2
    np.testing.assert_allclose(img[:, 0, m, m], expected, rtol=2e-5, atol=2e-7)
    np.testing.assert_allclose(np.asarray(strehl_exact(inst, c)), expected, rtol=2e-5, atol=2e-7)


def test_phase_wrapping_of_a_small_wavefront_is_its_rms():
    # within +-pi everywhere nothing wraps: both RMS equal the coefficient norm, to the
    # pixelated pupil's non-orthogonality (Gram matrix within 0.05 of the identity, above)
    params = EnvParams()
    c = np.asarray(sample_screen(jax.random.PRNGKey(5), params, (16,))) * (30.0 / params.rms_nm)
    w = {k: np.asarray(v) for k, v in phase_wrapping(params.instrument, c).items()}
    norm = np.sqrt((c.astype(np.float64) ** 2).sum(axis=1))
    np.testing.assert_allclose(w["rms_nm"], norm, rtol=0.05)
    np.testing.assert_allclose(w["wrapped_rms_nm"], w["rms_nm"], rtol=1e-4)
    assert np.all(w["wrapped_fraction"] == 0)


def test_wrapped_phase_stats_see_through_2pi_jumps():
    # a small phase plus 2 pi on part of the pupil: the images (and exp(i phi)) are those of the
    # small phase, so its wrapped statistics are; the RMS is not, and the jump's area is counted
    inst = make_instrument(n_pupil=N_DEFAULT)
    a = inst.aperture
    y, x = np.mgrid[-1:1:N_DEFAULT * 1j, -1:1:N_DEFAULT * 1j]
    small = 0.3 * np.sin(3 * x) * np.cos(2 * y)
    region = (x > 0.3).astype(np.float64)
    jumped = small + 2 * np.pi * region
    s, j = (wrapped_phase_stats(ph, a) for ph in (small, jumped))
    np.testing.assert_allclose(float(j["wrapped_rms_rad"]), float(s["wrapped_rms_rad"]), rtol=1e-4)
    assert float(s["wrapped_fraction"]) == 0
    np.testing.assert_allclose(float(j["wrapped_fraction"]), (a * region).sum() / a.sum(), rtol=1e-6)
    assert float(j["rms_rad"]) > 5 * float(s["rms_rad"])
    # Marechal on the wrapped RMS, not on the RMS, gives the Strehl ratio of the jumped phase
    sr = abs((a * np.exp(1j * jumped)).sum() / a.sum()) ** 2
    assert abs(np.exp(-float(j["wrapped_rms_rad"]) ** 2) - sr) < 0.01
    assert np.exp(-float(j["rms_rad"]) ** 2) < 0.01


def test_unaberrated_peak_on_axis_and_strehl_never_exceeds_one():
    params = EnvParams()
    inst = params.instrument
    img0 = np.asarray(images_peak_units(inst, np.zeros(21)))
    m = params.detector_pixels // 2
    assert np.unravel_index(img0[0].argmax(), img0[0].shape) == (m, m)
    assert img0[0, m, m] == pytest.approx(1.0, abs=1e-6)
    # the defocused reference image: dark centre, peak near 0.05 of the in-focus peak
    assert 0.04 < img0[1].max() < 0.05 and img0[1, m, m] < 0.2 * img0[1].max()
    c = sample_screen(jax.random.PRNGKey(5), params, (500,))
    assert float(strehl_from_images(images_peak_units(inst, c)).max()) <= 1.0 + 1e-6


@pytest.mark.parametrize("a_waves,axis,sign", [(0.25, 1, +1), (-0.25, 1, -1), (0.25, 0, +1)])
def test_tip_tilt_orientation(a_waves, axis, sign):
    """A Noll 2 (tip) coefficient of a waves RMS moves the spot +4a lambda/D along x (last axis);
    Noll 3 (tilt) along y (first axis). At 2 pixels per lambda/D, a = 1/4 wave is 2 pixels."""
    inst = make_instrument()
    c = np.zeros(21)
    c[0 if axis == 1 else 1] = a_waves * 500.0
    img = np.asarray(images_peak_units(inst, c))[0]
    peak = np.array(np.unravel_index(img.argmax(), img.shape))
    expected = np.array([8, 8])
    expected[axis] += sign * 2
    assert tuple(peak) == tuple(expected)
    assert img.max() == pytest.approx(1.0, abs=1e-5)  # a pure tilt keeps the Strehl


def test_exponent_sign_matches_hcipy_for_odd_aberration():
    """Coma-like (odd) aberration: flipping the Fourier sign would rotate the image by 180 deg."""
    c = np.zeros(21)
    c[5] = 60.0  # Noll 7, coma
    ours = np.asarray(images_peak_units(make_instrument(), c))
    ref = hcipy_images(c, N_DEFAULT)[0]
    assert np.abs(ours - ref).max() < 1e-5
    assert np.abs(ours[0] - ours[0][::-1, ::-1]).max() > 1e-2  # the test can see the sign


def test_airy_pattern():
    """Unaberrated image against the analytic Airy pattern [2 J1(pi r) / (pi r)]^2 (finely sampled
    pupil; the residual is the pupil pixelisation, 1e-3 of the peak at 256 samples)."""
    inst = make_instrument(n_pupil=256, detector_pixels=32)
    img = np.asarray(images_peak_units(inst, np.zeros(21)))[0]
    u = (np.arange(32) - 16) / 2.0
    r = np.pi * np.hypot(*np.meshgrid(u, u))
    with np.errstate(invalid="ignore", divide="ignore"):
        airy = np.where(r == 0, 1.0, (2 * j1(r) / r) ** 2)
    assert np.abs(img - airy).max() < 2e-3


def test_parseval_energy_in_window():
    """Sum of the peak-normalised image times sum(P) / (q N)^2 is the fraction of the light in the
    window (Parseval): about 0.954 for 8 x 8 lambda/D and close to 1 for 32 x 32 lambda/D."""
    # the field must stay within one period of the sampled pupil spectrum (N lambda/D)
    for m, low, high in [(16, 0.945, 0.962), (64, 0.98, 1.0)]:
        inst = make_instrument(detector_pixels=m)
        img = np.asarray(images_peak_units(inst, np.zeros(21)))[0]
        frac = img.sum() * inst.aperture.sum() / (2 * N_DEFAULT) ** 2
        assert low < frac < high, (m, frac)


def test_per_image_normalisation_scales_diversity():
    common = make_instrument(normalization="common")
    per = make_instrument(normalization="per_image")
    c = np.asarray(sample_screen(jax.random.PRNGKey(6), EnvParams(), (4,)))
    a = np.asarray(normalize_channels(common, images_peak_units(common, c)))
    b = np.asarray(normalize_channels(per, images_peak_units(per, c)))
    np.testing.assert_allclose(b[:, 0], a[:, 0])
    ratio = b[:, 1].max() / a[:, 1].max()
    assert 19 < ratio < 24  # 1 / 0.046
    flat = np.asarray(normalize_channels(per, images_peak_units(per, np.zeros(21))))
    assert flat[1].max() == pytest.approx(1.0, rel=1e-5)


def test_batching_over_leading_axes():
    inst = make_instrument()
    c = jnp.asarray(np.random.default_rng(0).normal(size=(3, 2, 21)) * 20, jnp.float32)
    batched = np.asarray(images_peak_units(inst, c))
    assert batched.shape == (3, 2, 2, 16, 16)
    np.testing.assert_allclose(batched[2, 1], np.asarray(images_peak_units(inst, c[2, 1])), atol=1e-6)
