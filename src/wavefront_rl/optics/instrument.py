"""The simulated instrument: pupil, Zernike basis, diversity and detector, as precomputed arrays.

An :class:`Instrument` is built once per static configuration (it is cached) and holds only
numpy arrays, which become compile-time constants when a function using them is jit-compiled.
The functions in this module are pure JAX and accept any number of leading batch axes.

Units: Zernike coefficients in nm RMS (Noll 2 onwards, see :mod:`wavefront_rl.optics.zernike`);
phases in radians; images in units of the unaberrated in-focus peak (see ``normalization``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from .mft import mft_blocks, mft_intensity, mft_matrix, pupil_coordinates
from .trig import sincos
from .zernike import zernike_basis

#: Image normalisations. ``"common"``: both images divided by the unaberrated *in-focus* peak
#: (the default; the defocused image of a perfect wavefront then peaks near 0.05).
#: ``"per_image"``: each image divided by its own unaberrated peak, which scales the diversity
#: image up about 20x relative to ``"common"``.
NORMALIZATIONS = ("common", "per_image")


@dataclasses.dataclass(frozen=True, eq=False)
class Instrument:
    """Precomputed optics of one configuration. Build it with :func:`make_instrument`.

    Attributes
    ----------
    n_pupil, detector_pixels, pixels_per_lambda_over_d, n_modes, wavelength_nm,
    diversity_pv_waves, normalization
        The configuration it was built from.
    aperture : ndarray, (N, N) float32
        Circular unobstructed pupil, 1 inside ``r <= D/2``, 0 outside.
    basis_rad_per_nm : ndarray, (n_modes, N*N) float32
        Zernike modes (Noll 2 ..) times ``2 pi / wavelength_nm``: coefficients in nm to phase in rad.
    diversity : ndarray, (N, N) complex64
        ``exp(i theta)`` of the diversity defocus (peak-to-valley ``diversity_pv_waves``).
    mft : ndarray, (M, N) complex64
        MFT matrix (see :func:`wavefront_rl.optics.mft.mft_matrix`).
    mft_right, mft_left : ndarray, float32
        Its real block forms (see :func:`wavefront_rl.optics.mft.mft_blocks`), used by the images.
    intensity_to_peak : float
        ``1 / (sum of aperture)**2``: turns raw MFT intensity into units of the unaberrated
        in-focus peak (which sits exactly on pixel ``(M/2, M/2)``).
    diversity_reference_peak : float
        Peak of the unaberrated diversity image in in-focus peak units (about 0.048 by default).
    channel_scale : ndarray, (2,) float32
        Factor applied to each channel after normalising by the in-focus peak: ``(1, 1)`` for
        ``"common"``, ``(1, 1 / diversity_reference_peak)`` for ``"per_image"``.
    """

    n_pupil: int
    detector_pixels: int
    pixels_per_lambda_over_d: float
    n_modes: int
    wavelength_nm: float
    diversity_pv_waves: float
    normalization: str
    aperture: np.ndarray
    basis_rad_per_nm: np.ndarray
    diversity: np.ndarray
    mft: np.ndarray
    mft_right: np.ndarray
    mft_left: np.ndarray
    intensity_to_peak: float
    diversity_reference_peak: float
    channel_scale: np.ndarray


def circular_aperture(n_pupil: int) -> np.ndarray:
    """Unobstructed circular pupil filling the ``n_pupil`` samples (HCIPy's ``circular_aperture``)."""
    x = pupil_coordinates(n_pupil)
    xx, yy = np.meshgrid(x, x)  # yy varies along axis 0, xx along axis 1 (x last)
    return (xx**2 + yy**2 <= 0.25).astype(np.float64)


def pupil_polar(n_pupil: int) -> tuple[np.ndarray, np.ndarray]:
    """Pupil sample coordinates ``(x, y)`` in units of the pupil radius, each ``(N, N)``."""
    x = 2.0 * pupil_coordinates(n_pupil)
    xx, yy = np.meshgrid(x, x)
    return xx, yy


@functools.lru_cache(maxsize=32)
def make_instrument(
    n_pupil: int = 36,
    detector_pixels: int = 16,
    pixels_per_lambda_over_d: float = 2.0,
    n_modes: int = 21,
    wavelength_nm: float = 500.0,
    diversity_pv_waves: float = 1.0,
    normalization: str = "common",
) -> Instrument:
    """Build (and cache) the precomputed optics for one configuration."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    aperture = circular_aperture(n_pupil)
    xx, yy = pupil_polar(n_pupil)
    basis = zernike_basis(max(n_modes, 3), xx, yy)  # at least up to defocus (Noll 4)
    defocus = basis[2]  # Noll 4, unit RMS; peak-to-valley 2 sqrt(3) over the disk
    theta = 2 * np.pi * diversity_pv_waves / (2 * np.sqrt(3)) * defocus
    a = mft_matrix(n_pupil, detector_pixels, pixels_per_lambda_over_d)
    intensity_to_peak = 1.0 / aperture.sum() ** 2
    field = aperture * np.exp(1j * theta)
    div_img = np.abs(a @ field @ a.T) ** 2 * intensity_to_peak
    div_peak = float(div_img.max())
    scale = np.array([1.0, 1.0 if normalization == "common" else 1.0 / div_peak])
    f32 = np.float32
    right, left = mft_blocks(a)
    return Instrument(
        n_pupil=n_pupil,
        detector_pixels=detector_pixels,
        pixels_per_lambda_over_d=float(pixels_per_lambda_over_d),
        n_modes=n_modes,
        wavelength_nm=float(wavelength_nm),
        diversity_pv_waves=float(diversity_pv_waves),
        normalization=normalization,
        aperture=aperture.astype(f32),
        basis_rad_per_nm=(basis[:n_modes] * (2 * np.pi / wavelength_nm))
        .reshape(n_modes, -1)
        .astype(f32),
        diversity=np.exp(1j * theta).astype(np.complex64),
        mft=a.astype(np.complex64),
        mft_right=right,
        mft_left=left,
        intensity_to_peak=float(intensity_to_peak),
        diversity_reference_peak=div_peak,
        channel_scale=scale.astype(f32),
    )


def pupil_phase(inst: Instrument, coeffs_nm):
    """Pupil phase in radians, shape ``(..., N, N)``, of coefficients ``(..., n_modes)`` in nm."""
    coeffs_nm = jnp.asarray(coeffs_nm, jnp.float32)
    batch = coeffs_nm.shape[:-1]
    phase = coeffs_nm.reshape(-1, inst.n_modes) @ inst.basis_rad_per_nm
    return phase.reshape(batch + (inst.n_pupil, inst.n_pupil))


def images_peak_units(inst: Instrument, coeffs_nm):
    """Noise-free in-focus and diversity images in units of the unaberrated in-focus peak.

    Parameters
    ----------
    inst : Instrument
    coeffs_nm : array, shape ``(..., n_modes)``
        Total pupil aberration (entrance aberration plus DM shape), nm RMS, Noll 2 onwards.

    Returns
    -------
    array, shape ``(..., 2, M, M)``
        Channel 0 in focus, channel 1 with the diversity defocus. Both carry the same photon
        flux, so the unaberrated in-focus centre pixel is exactly 1 and no pixel can exceed 1.
        Use :func:`normalize_channels` for the configured normalisation.
    """
    return images_of_phase(inst, pupil_phase(inst, coeffs_nm))


def images_of_phase(inst: Instrument, phase):
    """:func:`images_peak_units` of an in-focus pupil phase ``(..., N, N)`` in radians (any
    wavefront, not only Zernike coefficients: the actuator mirror's), ``(..., 2, M, M)``."""
    p = jnp.asarray(inst.aperture)
    sin, cos = sincos(phase)
    ur, ui = p * cos, p * sin
    # diversity field U exp(i theta): one complex product instead of a second sin/cos
    dr, di = inst.diversity.real, inst.diversity.imag
    re = jnp.stack([ur, ur * dr - ui * di], axis=-3)
    im = jnp.stack([ui, ur * di + ui * dr], axis=-3)
    inten = mft_intensity(re, im, jnp.asarray(inst.mft_right), jnp.asarray(inst.mft_left))
    return inten * jnp.float32(inst.intensity_to_peak)


def normalize_channels(inst: Instrument, images_peak):
    """Apply the configured per-channel normalisation to images in in-focus peak units."""
    return images_peak * jnp.asarray(inst.channel_scale)[:, None, None]


#: Strehl-ratio definitions read from an in-focus image (see :func:`strehl_from_images`).
STREHL_DEFINITIONS = ("on_axis", "peak")


def strehl_on_axis(images_peak):
    """Strehl ratio read on the optical axis: the in-focus pixel ``(M/2, M/2)`` over the unaberrated peak.

    ``images_peak`` has shape ``(..., 2, M, M)`` in in-focus peak units (noisy or not; ``M`` even,
    so that the optical axis is the centre of that pixel); the result has shape ``(...)``.
    Noise-free it equals ``|<exp(i phi)>|^2`` over the pupil (:func:`strehl_exact`), the
    classical definition, which drops with *every* aberration, tip and tilt included.
    """
    m = images_peak.shape[-1]
    return images_peak[..., 0, m // 2, m // 2]


def strehl_peak(images_peak):
    """Strehl ratio read as the brightest in-focus pixel over the unaberrated peak.

    Shape ``(..., 2, M, M)`` to ``(...)``. Blind to image motion: a PSF moved by a whole number
    of pixels keeps almost all of its peak, so this reading hardly penalises tip and tilt
    (see ``docs/physics.md``). Kept for comparison and for runs made with it.
    """
    return jnp.max(images_peak[..., 0, :, :], axis=(-2, -1))


def strehl_from_images(images_peak, definition: str = "on_axis"):
    """Strehl ratio of in-focus images under one of :data:`STREHL_DEFINITIONS`.

    ``"on_axis"`` (default): :func:`strehl_on_axis`; ``"peak"``: :func:`strehl_peak`.
    Noise-free neither exceeds 1; measured on a noisy image either can.
    """
    if definition == "on_axis":
        return strehl_on_axis(images_peak)
    if definition == "peak":
        return strehl_peak(images_peak)
    raise ValueError(f"strehl_definition must be one of {STREHL_DEFINITIONS}, got {definition!r}")


def wrap_phase(phase_rad, aperture):
    """The pupil phase with its piston removed, and the same taken modulo 2 pi.

    Parameters
    ----------
    phase_rad : array ``(..., N, N)``
        Pupil phase, radians.
    aperture : array ``(N, N)``
        Pupil amplitude (0 outside); means are weighted by it.

    Returns
    -------
    phase, wrapped : arrays ``(..., N, N)``, radians
        ``phase`` minus its mean, and that phase minus a whole number of turns so that it lies
        in ``[-pi, pi]`` around the phase of the mean field ``<exp(i phi)>`` (JAX gives that
        phase 0 when the mean field is exactly 0, where any centre is as good).
    """
    phase = jnp.asarray(phase_rad, jnp.float32)
    a = jnp.asarray(aperture, jnp.float32)
    n = a.sum()
    mean = lambda x: (jnp.sum(a * x, axis=(-2, -1)) / n)[..., None, None]
    phase = phase - mean(phase)
    centre = jnp.arctan2(mean(jnp.sin(phase)), mean(jnp.cos(phase)))
    d = phase - centre
    return phase, d - 2 * jnp.pi * jnp.round(d / (2 * jnp.pi)) + centre


def wrapped_phase_stats(phase_rad, aperture):
    """A pupil phase's RMS against its RMS modulo 2 pi, and the pupil fraction where they differ.

    A focal-plane image depends on the phase only through ``exp(i phi)``: a residual made of a
    small phase plus whole waves on part of the pupil gives the images (and Strehl ratio) of
    the small phase, however large its RMS. ``docs/training.md`` shows agents ending so.

    Parameters
    ----------
    phase_rad : array ``(..., N, N)``
        Pupil phase, radians.
    aperture : array ``(N, N)``
        Pupil amplitude (0 outside); the statistics are weighted by it.

    Returns
    -------
    dict of arrays ``(...)``
        ``rms_rad``: RMS of the phase about its mean (piston removed).
        ``wrapped_rms_rad``: RMS, about its mean, of the phase modulo 2 pi (:func:`wrap_phase`):
        equal to ``rms_rad`` when nothing wraps. While it is small (below about 1 rad),
        Marechal's ``exp(-wrapped_rms_rad**2)`` approximates the Strehl ratio whether or not
        the phase wraps; a phase spread evenly over whole waves gives ``pi / sqrt(3)``.
        ``wrapped_fraction``: fraction of the pupil where the two differ, i.e. where the phase
        is more than pi from that of the mean field: any residual that reaches half a wave
        there, wrapped or merely large.
    """
    a = jnp.asarray(aperture, jnp.float32)
    n = a.sum()
    mean = lambda x: jnp.sum(a * x, axis=(-2, -1)) / n
    phase, wrapped = wrap_phase(phase_rad, a)
    # two passes: the RMS about its own mean, so that a phase that does not wrap gets exactly its RMS
    w = wrapped - mean(wrapped)[..., None, None]
    return {"rms_rad": jnp.sqrt(mean(phase * phase)),
            "wrapped_rms_rad": jnp.sqrt(mean(w * w)),
            "wrapped_fraction": mean((jnp.abs(wrapped - phase) > jnp.pi).astype(jnp.float32))}


def phase_wrapping(inst: Instrument, coeffs_nm):
    """:func:`wrapped_phase_stats` of the wavefront ``coeffs_nm`` (nm RMS, Noll 2 ..), in nm.

    Returns ``{"rms_nm", "wrapped_rms_nm", "wrapped_fraction"}``, each of shape ``(...)``:
    the wavefront RMS (equal to the coefficient norm up to the pixelated pupil's
    non-orthogonality, a few per cent), its RMS modulo one wavelength, and the fraction of the
    pupil where the two differ.
    """
    s = wrapped_phase_stats(pupil_phase(inst, coeffs_nm), inst.aperture)
    nm_per_rad = inst.wavelength_nm / (2 * np.pi)
    return {"rms_nm": s["rms_rad"] * nm_per_rad, "wrapped_rms_nm": s["wrapped_rms_rad"] * nm_per_rad,
            "wrapped_fraction": s["wrapped_fraction"]}


def strehl_exact(inst: Instrument, coeffs_nm):
    """On-axis Strehl ``|mean over the pupil of exp(i phi)|^2`` (equals the centre pixel)."""
    phase = pupil_phase(inst, coeffs_nm)
    p = jnp.asarray(inst.aperture)
    n = p.sum()
    re = jnp.sum(p * jnp.cos(phase), axis=(-2, -1)) / n
    im = jnp.sum(p * jnp.sin(phase), axis=(-2, -1)) / n
    return re * re + im * im
