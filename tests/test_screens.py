"""High-order screens for the actuator mirror: the Zernike power-law screens within their band,
and the stationary FFT screens (optics/aberrations.py: stationary_screens)."""

import jax
import numpy as np
import pytest

from wavefront_rl.optics.aberrations import power_law_variance, stationary_screens
from wavefront_rl.optics.instrument import circular_aperture, pupil_polar
from wavefront_rl.optics.zernike import radial_orders, zernike_basis

N_PUPIL = 36


def radial_psd(maps, bands):
    """Mean power of the pupil maps ``(k, N, N)`` in bands of spatial frequency (cycles per D)."""
    pad = 4 * N_PUPIL
    power = (np.abs(np.fft.fft2(maps, s=(pad, pad))) ** 2).mean(axis=0)
    f = np.fft.fftfreq(pad, d=1.0 / N_PUPIL)
    ff = np.hypot(*np.meshgrid(f, f))
    return np.array([power[(ff >= lo) & (ff < hi)].mean() for lo, hi in bands])


BANDS = [(1.0, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 6.0)]
CENTRES = np.array([1.5, 2.5, 3.5, 5.0])


def log_slopes(psd):
    return np.diff(np.log(psd)) / np.diff(np.log(CENTRES))


def edge_to_centre(maps):
    xx, yy = pupil_polar(N_PUPIL)
    r = np.hypot(xx, yy)
    var = (maps ** 2).mean(axis=0)
    return np.sqrt(var[(r > 0.9) & (r <= 1.0)].mean() / var[r < 0.3].mean())


def zernike_screens(n_modes, alpha, n, seed=0):
    """Screens as the paper's sampler draws them (independent uniform coefficients)."""
    std = np.sqrt(power_law_variance(radial_orders(n_modes), alpha))
    c = np.random.default_rng(seed).uniform(-1, 1, (n, n_modes)) * std
    xx, yy = pupil_polar(N_PUPIL)
    return np.einsum("km,mij->kij", c, zernike_basis(n_modes, xx, yy)) * circular_aperture(N_PUPIL)


@pytest.mark.parametrize("alpha", [2.0, 3.0])
def test_stationary_screens(alpha):
    maps = np.asarray(stationary_screens(jax.random.PRNGKey(0), (300,), N_PUPIL, 125.0, alpha),
                      np.float64)
    pupil = circular_aperture(N_PUPIL) > 0
    assert maps.shape == (300, N_PUPIL, N_PUPIL)
    assert np.all(maps[:, ~pupil] == 0)
    inside = maps[:, pupil]
    np.testing.assert_allclose(inside.mean(axis=1), 0, atol=1e-3)
    np.testing.assert_allclose(np.sqrt((inside ** 2).mean(axis=1)), 125.0, rtol=1e-5)
    np.testing.assert_allclose(log_slopes(radial_psd(maps, BANDS)), -alpha, atol=0.25)
    assert edge_to_centre(maps) < 1.6  # stationary: about as strong at the edge as at the centre
    again = np.asarray(stationary_screens(jax.random.PRNGKey(0), (300,), N_PUPIL, 125.0, alpha))
    np.testing.assert_array_equal(again, maps.astype(np.float32))


@pytest.mark.parametrize("alpha", [2.0, 3.0])
def test_zernike_screens_follow_the_power_law_in_their_band_but_not_at_the_edge(alpha):
    """The check behind stationary_screens' docstring: at the pupil's limit (189 modes on 36
    samples) the Zernike screens have the power-law slope from 1 to 6 cycles per D, and are
    twice as strong at the pupil's edge as at its centre."""
    maps = zernike_screens(189, alpha, 300)
    np.testing.assert_allclose(log_slopes(radial_psd(maps, BANDS)), -alpha, atol=0.25)
    assert edge_to_centre(maps) > 1.8


def test_bad_stationary_screen_parameters():
    with pytest.raises(ValueError, match=r"^psd_exponent must be a number in \[0, 4\]"):
        stationary_screens(jax.random.PRNGKey(0), (1,), N_PUPIL, 10.0, 4.5)
    with pytest.raises(ValueError, match=r"^oversize must be an integer >= 1"):
        stationary_screens(jax.random.PRNGKey(0), (1,), N_PUPIL, 10.0, 2.0, oversize=0)
