"""A bench that is not the model: named instrument errors the nominal model does not know.

The nominal model (:mod:`wavefront_rl.optics.instrument`) is what phase diversity, the supervised
networks and pre-trained agents assume. A real bench differs from it; :class:`Mismatch` names
how, each error with a magnitude and, where it is random, a seeded realisation (``seed``):

1. **Diversity defocus error** ``defocus_error`` = e: the bench's diversity defocus is
   ``(1 + e)`` times the nominal one (on NAOS-CONICA a 5 % error of the diversity distance
   moved the estimated defocus by about 55 nm).
2. **Detector sampling and axis**: ``pixels_per_lambda_over_d``, the bench's sampling (the
   model's when ``None``), and ``axis_offset_px = (dx, dy)``, the optical axis off the pixel
   centre ``(M/2, M/2)`` by a fraction of a pixel (x along the last image axis).
3. **Pupil**: a central obscuration (``obscuration``, fraction of the diameter), ``spiders``
   vanes of width ``spider_width`` (fraction of the diameter), and an amplitude
   non-uniformity of RMS ``transmission_rms`` (a smooth random map, mean 1).
4. **Spectral bandwidth** ``bandwidth`` = delta lambda / lambda: the images are the mean over
   ``n_wavelengths`` wavelengths spread evenly across the band (a flat photon spectrum), each
   with its own phase (``2 pi W / lambda``) and its own image scale (lambda / D grows with lambda).
5. **Deformable mirror**: per-mode gain errors of RMS ``dm_gain_rms`` and cross-talk between
   modes of RMS ``dm_crosstalk_rms``: the mirror applies ``G d`` for a command ``d``, with
   ``G = diag(1 + g) + C``, ``g ~ N(0, dm_gain_rms^2)``, ``C`` off-diagonal with
   ``C_ij ~ N(0, dm_crosstalk_rms^2 / n)`` (so that ``||C d|| ~ dm_crosstalk_rms ||d||``).
6. **Non-common-path aberration** of RMS ``ncpa_rms_nm`` in the diversity channel only (the two
   images no longer share one aberration): a random wavefront with an ``f^-2`` phase spectrum
   (:data:`NCPA_PSD_EXPONENT`, that of polished optics), scaled to that RMS.
7. **Detector**: a uniform ``background`` per pixel (in units of the nominal unaberrated
   in-focus peak, both images), dark current ``dark_e`` (electrons per pixel and frame, noisy
   images only) and hot pixels (a ``hot_pixel_fraction`` of the pixels, at fixed places, each
   ``hot_pixel_level`` peak units brighter).

Units and conventions. The bench's images are in the *nominal* model's units: the same star
and exposure (the same photon budget per unit pupil area), divided by the nominal unaberrated
in-focus peak, as an operator who calibrates with the model would scale them; so an obscured
pupil also gives fainter images. The bench's true Strehl ratio (:func:`bench_strehl`) is the
noise-free on-axis Strehl against the bench's *own* unaberrated pupil, polychromatic where the
bench is: ``mean_k |<exp(i phi / s_k)>_A|^2`` over the band (``s_k = lambda_k / lambda``),
the amplitude ``A`` weighting the mean. It is what every contender is scored with, whatever
signal it learned from. With every error at zero the bench's images and Strehl are the
model's (``tests/test_mismatch.py``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_int, is_real, require, to_python_scalars
from .aberrations import power_law_variance
from .instrument import Instrument, pupil_polar
from .mft import focal_coordinates, pupil_coordinates
from .zernike import radial_orders

#: Largest magnitudes accepted (beyond them the bench is no longer "a bench near the model").
MAX_DEFOCUS_ERROR = 0.5
MAX_OBSCURATION = 0.6
MAX_SPIDERS = 8
MAX_SPIDER_WIDTH = 0.1
MAX_TRANSMISSION_RMS = 0.5
MAX_BANDWIDTH = 0.5
MAX_DM_ERROR_RMS = 0.5
MAX_NCPA_NM = 200.0
#: Exponent alpha of the ``f^-alpha`` phase spectrum of the non-common-path aberration.
NCPA_PSD_EXPONENT = 2.0


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """How a bench differs from the nominal model (every default: no difference).

    Parameters
    ----------
    defocus_error : float
        Relative error e of the diversity defocus, in [-0.5, 0.5]: the bench's is ``(1 + e)``
        times the nominal peak-to-valley.
    pixels_per_lambda_over_d : float or None
        The bench's focal-plane sampling (pixels per lambda/D), in [1, 4]; ``None``: the
        model's.
    axis_offset_px : (float, float)
        ``(dx, dy)``: the optical axis sits at pixel ``(M/2 + dy, M/2 + dx)`` (x is the last
        image axis), each in [-1, 1] pixels.
    obscuration : float
        Central obscuration, fraction of the pupil diameter, in [0, 0.6).
    spiders : int
        Number of spider vanes, 0 to 8, evenly spaced in angle (the first along +x).
    spider_width : float
        Width of each vane, fraction of the pupil diameter, in [0, 0.1].
    transmission_rms : float
        RMS of the pupil amplitude about its mean of 1 (a smooth seeded map), in [0, 0.5].
    bandwidth : float
        delta lambda / lambda of the bench's light, in [0, 0.5]; 0: monochromatic.
    n_wavelengths : int
        Wavelengths sampling the band (1 to 15); used when ``bandwidth > 0``.
    dm_gain_rms, dm_crosstalk_rms : float
        RMS of the per-mode DM gain errors and of the cross-talk coefficients, each in [0, 0.5].
    ncpa_rms_nm : float
        RMS of the static aberration in the diversity channel only, nm, in [0, 200].
    background : float
        Uniform background per pixel, units of the nominal unaberrated in-focus peak, >= 0.
    dark_e : float
        Dark current, electrons per pixel per frame (noisy images only), >= 0.
    hot_pixel_fraction : float
        Fraction of hot pixels, in [0, 0.1].
    hot_pixel_level : float
        Excess of a hot pixel, units of the nominal unaberrated in-focus peak, >= 0.
    seed : int
        Seed of every random realisation (transmission map, DM gains and cross-talk, NCPA, hot
        pixels), in [0, 2**31).
    """

    defocus_error: float = 0.0
    pixels_per_lambda_over_d: Optional[float] = None
    axis_offset_px: tuple[float, float] = (0.0, 0.0)
    obscuration: float = 0.0
    spiders: int = 0
    spider_width: float = 0.0
    transmission_rms: float = 0.0
    bandwidth: float = 0.0
    n_wavelengths: int = 5
    dm_gain_rms: float = 0.0
    dm_crosstalk_rms: float = 0.0
    ncpa_rms_nm: float = 0.0
    background: float = 0.0
    dark_e: float = 0.0
    hot_pixel_fraction: float = 0.0
    hot_pixel_level: float = 0.5
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.axis_offset_px, list):  # as read from TOML
            object.__setattr__(self, "axis_offset_px", tuple(self.axis_offset_px))
        to_python_scalars(self)
        for f in dataclasses.fields(self):  # 0 and 0.0 are one value: written the same way
            v = getattr(self, f.name)
            if f.type in ("float", "Optional[float]") and is_int(v):
                object.__setattr__(self, f.name, float(v))
            if f.name == "axis_offset_px" and isinstance(v, tuple):
                object.__setattr__(self, f.name, tuple(float(x) if is_int(x) else x for x in v))
        _validate(self)

    def replace(self, **changes) -> "Mismatch":
        return dataclasses.replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @property
    def polychromatic(self) -> bool:
        return self.bandwidth > 0 and self.n_wavelengths > 1

    @property
    def dm_error(self) -> bool:
        return self.dm_gain_rms > 0 or self.dm_crosstalk_rms > 0


def _in(name, v, lo, hi, what="a number", closed_hi=True):
    ok = is_real(v) and lo <= v and (v <= hi if closed_hi else v < hi)
    require(ok, name, f"{what} in [{lo}, {hi}{']' if closed_hi else ')'}", v)


def _validate(m: Mismatch) -> None:
    """``ValueError`` naming the first bad field and its allowed range."""
    _in("defocus_error", m.defocus_error, -MAX_DEFOCUS_ERROR, MAX_DEFOCUS_ERROR,
        "a relative error")
    if m.pixels_per_lambda_over_d is not None:
        _in("pixels_per_lambda_over_d", m.pixels_per_lambda_over_d, 1.0, 4.0,
            "None or pixels per lambda/D")
    require(isinstance(m.axis_offset_px, tuple) and len(m.axis_offset_px) == 2
            and all(is_real(v) and -1.0 <= v <= 1.0 for v in m.axis_offset_px),
            "axis_offset_px", "a pair (dx, dy) of pixels, each in [-1, 1]", m.axis_offset_px)
    _in("obscuration", m.obscuration, 0.0, MAX_OBSCURATION,
        "a fraction of the pupil diameter (some pupil must remain)", closed_hi=False)
    require(is_int(m.spiders) and 0 <= m.spiders <= MAX_SPIDERS, "spiders",
            f"an integer in [0, {MAX_SPIDERS}]", m.spiders)
    _in("spider_width", m.spider_width, 0.0, MAX_SPIDER_WIDTH, "a fraction of the pupil diameter")
    _in("transmission_rms", m.transmission_rms, 0.0, MAX_TRANSMISSION_RMS)
    _in("bandwidth", m.bandwidth, 0.0, MAX_BANDWIDTH, "delta lambda / lambda")
    require(is_int(m.n_wavelengths) and 1 <= m.n_wavelengths <= 15, "n_wavelengths",
            "an integer in [1, 15] (wavelengths sampling the band)", m.n_wavelengths)
    _in("dm_gain_rms", m.dm_gain_rms, 0.0, MAX_DM_ERROR_RMS)
    _in("dm_crosstalk_rms", m.dm_crosstalk_rms, 0.0, MAX_DM_ERROR_RMS)
    _in("ncpa_rms_nm", m.ncpa_rms_nm, 0.0, MAX_NCPA_NM, "nm RMS")
    for name in ("background", "dark_e", "hot_pixel_level"):
        v = getattr(m, name)
        require(is_real(v) and v >= 0, name, "a finite number >= 0", v)
    _in("hot_pixel_fraction", m.hot_pixel_fraction, 0.0, 0.1, "a fraction of the pixels")
    require(is_int(m.seed) and 0 <= m.seed < 2**31, "seed", "an integer in [0, 2**31)", m.seed)


#: Most benches in a bank (:func:`as_mismatch` with a sequence).
MAX_BANK = 4096


def as_mismatch(value):
    """A :class:`Mismatch` from itself, a dict of its fields (a TOML table) or ``None``; a
    *bank* of benches (a tuple of :class:`Mismatch`, each episode on one of them: domain
    randomisation) from a list or tuple of those (a TOML array of tables). ``ValueError``
    naming an unknown field or a bad bank."""
    if isinstance(value, (list, tuple)) and not isinstance(value, Mismatch):
        require(1 <= len(value) <= MAX_BANK, "mismatch",
                f"a bank of 1 to {MAX_BANK} benches", f"{len(value)} benches")
        bank = tuple(as_mismatch(v) for v in value)
        require(all(isinstance(m, Mismatch) for m in bank), "mismatch",
                "a bank of Mismatch records or tables of their fields (no None)", value)
        return bank
    if value is None or isinstance(value, Mismatch):
        return value
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(Mismatch.field_names()))
        if unknown:
            raise ValueError(f"mismatch has no field(s) {unknown}; fields: "
                             f"{', '.join(Mismatch.field_names())}")
        return Mismatch(**value)
    raise ValueError(f"mismatch must be None, a Mismatch or a table of its fields, got {value!r}")


# ------------------------------------------------------------------------------------------------
# The bench's optics, precomputed
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class BenchOptics:
    """The bench's precomputed optics (build with :func:`make_bench_optics`).

    Attributes
    ----------
    aperture : (N, N) float32
        The bench's pupil amplitude (obscuration, spiders, transmission).
    scales : (K,) float64
        ``lambda_k / lambda`` of the wavelengths sampling the band.
    mft : (K, M, N) complex64
        MFT matrix of each wavelength (its image scale and the axis offset included).
    basis_rad_per_nm : (n_modes, N*N) float32
        The model's Zernike basis at the central wavelength (phase in rad per nm).
    diversity_rad : (N, N) float32
        The bench's diversity phase at the central wavelength (defocus error and NCPA included).
    dm_matrix : (n_actuators, n_actuators) float32 or None
        ``G``: the mirror applies ``G d`` for the command ``d`` (``None``: the ideal ``d``).
    detector_offset : (M, M) float32
        Background plus hot pixels, nominal peak units (added to both images).
    intensity_to_peak : float
        The model's ``1 / (sum of its aperture)^2``: images in nominal peak units.
    flat_peak : float
        Brightest pixel of the bench's unaberrated in-focus image (nominal peak units): the
        denominator of the bench's brightest-pixel Strehl.
    ncpa_nm : (n_modes,) float64
        The diversity channel's static aberration, nm (Noll 2 ..).
    """

    mismatch: Mismatch
    n_modes: int
    aperture: np.ndarray
    scales: np.ndarray
    mft: np.ndarray
    basis_rad_per_nm: np.ndarray
    diversity_rad: np.ndarray
    dm_matrix: Optional[np.ndarray]
    detector_offset: np.ndarray
    intensity_to_peak: float
    flat_peak: float
    ncpa_nm: np.ndarray


def bench_pupil(n_pupil: int, m: Mismatch) -> np.ndarray:
    """The bench's pupil amplitude ``(N, N)``: the model's disk less the obscuration and the
    spiders, times the transmission map (mean 1 over the pupil, RMS ``transmission_rms``)."""
    xx, yy = pupil_polar(n_pupil)  # units of the pupil radius
    r = np.hypot(xx, yy)
    amp = ((r <= 1.0) & (r >= m.obscuration)).astype(np.float64)
    half_width = m.spider_width  # a width w of the diameter is 2 w of the radius: half of it is w
    for k in range(m.spiders):
        angle = np.pi * 2 * k / m.spiders
        along = xx * np.cos(angle) + yy * np.sin(angle)
        across = -xx * np.sin(angle) + yy * np.cos(angle)
        amp[(np.abs(across) <= half_width) & (along >= 0)] = 0.0
    if m.transmission_rms > 0:
        rng = np.random.default_rng([m.seed, 1])
        noise = rng.standard_normal((n_pupil, n_pupil))
        # smooth: keep spatial frequencies below about 4 cycles across the pupil
        f = np.fft.fftfreq(n_pupil) * n_pupil
        ff = np.hypot(*np.meshgrid(f, f))
        smooth = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.exp(-0.5 * (ff / 2.0) ** 2)))
        inside = amp > 0
        smooth = smooth - smooth[inside].mean()
        smooth = smooth / smooth[inside].std()
        amp = amp * np.clip(1.0 + m.transmission_rms * smooth, 0.0, None)
    require(amp.sum() > 0, "obscuration", "small enough to leave some pupil", m.obscuration)
    return amp


def band_scales(m: Mismatch) -> np.ndarray:
    """``lambda_k / lambda`` of the wavelengths sampling the band (midpoints of equal parts)."""
    if not m.polychromatic:
        return np.ones(1)
    k = m.n_wavelengths
    return 1.0 + m.bandwidth * ((np.arange(k) + 0.5) / k - 0.5)


def bench_mft(n_pupil: int, n_pixels: int, sampling: float, scale: float,
              offset_px: tuple[float, float]) -> np.ndarray:
    """The ``(2, M, N)`` MFT matrices ``(A_y, A_x)`` of one wavelength ``scale * lambda``: its
    image is ``scale`` times larger (lambda / D covers ``sampling * scale`` pixels) and the
    optical axis sits ``offset_px`` = ``(dx, dy)`` pixels off the centre of pixel ``(M/2, M/2)``."""
    x = pupil_coordinates(n_pupil)
    mats = []
    for d in (offset_px[1], offset_px[0]):  # rows (y), then columns (x)
        u = focal_coordinates(n_pixels, sampling * scale) - d / (sampling * scale)
        mats.append(np.exp(-2j * np.pi * np.outer(u, x)))
    return np.stack(mats)


def ncpa_coefficients(n_modes: int, rms_nm: float, seed: int) -> np.ndarray:
    """A seeded wavefront ``(n_modes,)`` nm (Noll 2 ..) with an ``f^-2`` spectrum, RMS ``rms_nm``."""
    if rms_nm == 0:
        return np.zeros(n_modes)
    rng = np.random.default_rng([seed, 2])
    std = np.sqrt(power_law_variance(radial_orders(n_modes), NCPA_PSD_EXPONENT))
    c = rng.standard_normal(n_modes) * std
    return c * (rms_nm / np.linalg.norm(c))


def dm_matrix(n_actuators: int, m: Mismatch) -> Optional[np.ndarray]:
    """``G = diag(1 + g) + C`` of the mirror's errors (``None`` when it has none)."""
    if not m.dm_error:
        return None
    rng = np.random.default_rng([m.seed, 3])
    g = m.dm_gain_rms * rng.standard_normal(n_actuators)
    c = m.dm_crosstalk_rms / np.sqrt(n_actuators) * rng.standard_normal((n_actuators, n_actuators))
    np.fill_diagonal(c, 0.0)
    return np.diag(1.0 + g) + c


def detector_offset(n_pixels: int, m: Mismatch) -> np.ndarray:
    """Background plus hot pixels ``(M, M)``, nominal peak units."""
    out = np.full((n_pixels, n_pixels), float(m.background))
    if m.hot_pixel_fraction > 0:
        rng = np.random.default_rng([m.seed, 4])
        out = out + m.hot_pixel_level * (rng.random((n_pixels, n_pixels)) < m.hot_pixel_fraction)
    return out


@functools.lru_cache(maxsize=32)
def make_bench_optics(inst: Instrument, mismatch: Mismatch, n_actuators: int) -> BenchOptics:
    """Build (and cache) the bench of the model ``inst`` with the errors ``mismatch``."""
    m = mismatch
    n, px = inst.n_pupil, inst.detector_pixels
    sampling = inst.pixels_per_lambda_over_d if m.pixels_per_lambda_over_d is None \
        else m.pixels_per_lambda_over_d
    aperture = bench_pupil(n, m)
    scales = band_scales(m)
    mft = np.stack([bench_mft(n, px, sampling, s, m.axis_offset_px) for s in scales])
    basis = inst.basis_rad_per_nm.astype(np.float64)
    defocus_rad = _nominal_diversity_phase(inst)
    ncpa = ncpa_coefficients(inst.n_modes, m.ncpa_rms_nm, m.seed)
    diversity = (1.0 + m.defocus_error) * defocus_rad + (ncpa @ basis).reshape(n, n)
    offset = detector_offset(px, m)
    optics = BenchOptics(
        mismatch=m, n_modes=inst.n_modes, aperture=aperture.astype(np.float32), scales=scales,
        mft=mft.astype(np.complex64), basis_rad_per_nm=inst.basis_rad_per_nm,
        diversity_rad=diversity.astype(np.float32),
        dm_matrix=None if (g := dm_matrix(n_actuators, m)) is None else g.astype(np.float32),
        detector_offset=offset.astype(np.float32), intensity_to_peak=inst.intensity_to_peak,
        flat_peak=1.0, ncpa_nm=ncpa)
    with jax.ensure_compile_time_eval():  # a constant, also when first built inside a trace
        flat = np.asarray(bench_images(optics, np.zeros(inst.n_modes, np.float32)))
    return dataclasses.replace(optics, flat_peak=float(flat[0].max()))


def _nominal_diversity_phase(inst: Instrument) -> np.ndarray:
    """The model's diversity defocus phase ``(N, N)`` in rad (rebuilt: the instrument keeps only
    ``exp(i theta)``)."""
    from .zernike import zernike_basis

    xx, yy = pupil_polar(inst.n_pupil)
    defocus = zernike_basis(3, xx, yy)[2]
    return 2 * np.pi * inst.diversity_pv_waves / (2 * np.sqrt(3)) * defocus


# ------------------------------------------------------------------------------------------------
# The bench's images and Strehl ratio (pure JAX, any leading batch axes)
# ------------------------------------------------------------------------------------------------


def _phase(basis_rad_per_nm, n_pupil: int, coeffs_nm):
    c = jnp.asarray(coeffs_nm, jnp.float32)
    basis = jnp.asarray(basis_rad_per_nm)
    return (c.reshape(-1, basis.shape[0]) @ basis).reshape(c.shape[:-1] + (n_pupil, n_pupil))


def _images(aperture, mft, diversity_rad, scales, phase):
    """Noise-free images ``(..., 2, M, M)`` (intensity, not yet in peak units) of the pupil
    phase ``(..., N, N)`` rad through one bench's arrays (:class:`BenchOptics`' fields)."""
    amp = jnp.asarray(aperture)
    div = jnp.asarray(diversity_rad)
    out = 0.0
    for k in range(len(scales)):
        a = jnp.asarray(mft[k])  # (2, M, N): rows, columns
        channels = jnp.stack([phase, phase + div], axis=-3) / jnp.float32(scales[k])
        field = amp * jnp.exp(1j * channels.astype(jnp.complex64))
        img = jnp.einsum("kn,...nm,lm->...kl", a[0], field, a[1])
        out = out + jnp.real(img * jnp.conj(img))
    return out


def _strehl(aperture, scales, phase):
    """The true Strehl ratio ``(...)`` of the phase ``(..., N, N)`` rad through one bench's
    pupil and band."""
    amp = jnp.asarray(aperture)
    total = amp.sum()
    out = 0.0
    for k in range(len(scales)):
        p = phase / jnp.float32(scales[k])
        re = jnp.sum(amp * jnp.cos(p), axis=(-2, -1)) / total
        im = jnp.sum(amp * jnp.sin(p), axis=(-2, -1)) / total
        out = out + re * re + im * im
    return out / len(scales)


def bench_images(optics: BenchOptics, coeffs_nm):
    """The bench's noise-free in-focus and diversity images ``(..., 2, M, M)``, nominal peak
    units, of the in-focus wavefront ``coeffs_nm`` (``(..., n_modes)`` nm: aberration plus the
    mirror's actual shape); detector background and hot pixels not included
    (:func:`with_detector_offset`)."""
    phase = _phase(optics.basis_rad_per_nm, optics.aperture.shape[0], coeffs_nm)
    out = _images(optics.aperture, optics.mft, optics.diversity_rad, optics.scales, phase)
    return out * jnp.float32(optics.intensity_to_peak / len(optics.scales))


def with_detector_offset(optics: BenchOptics, images):
    """Images ``(..., 2, M, M)`` plus the bench's background and hot pixels."""
    return images + jnp.asarray(optics.detector_offset)


def bench_strehl(optics: BenchOptics, coeffs_nm):
    """The bench's true Strehl ratio ``(...)`` of the in-focus wavefront ``coeffs_nm``: noise-free,
    on the optical axis, against its own unaberrated pupil, averaged over the band."""
    phase = _phase(optics.basis_rad_per_nm, optics.aperture.shape[0], coeffs_nm)
    return _strehl(optics.aperture, optics.scales, phase)


def bench_dm_command(optics: BenchOptics, command):
    """What the mirror applies for the command ``(..., n_actuators)`` (action units): ``G d``."""
    if optics.dm_matrix is None:
        return command
    return command @ jnp.asarray(optics.dm_matrix).T


# ------------------------------------------------------------------------------------------------
# A bank of benches: domain randomisation, one compiled program
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class BenchBank:
    """K benches' optics stacked on a leading axis (build with :func:`make_bench_bank`): each
    episode runs on one of them (its index in ``EnvState.bench``), so that an agent trained on
    the bank has seen every one, in one compiled program (domain randomisation).

    The arrays are those of :class:`BenchOptics` with a leading axis of K. Every bench is
    sampled with as many wavelengths as the most finely sampled one (a monochromatic bench
    repeats its one wavelength: the same images); a bench without mirror errors has ``G = I``.
    """

    mismatches: tuple
    n_modes: int
    basis_rad_per_nm: np.ndarray
    intensity_to_peak: float
    aperture: np.ndarray
    scales: np.ndarray
    mft: np.ndarray
    diversity_rad: np.ndarray
    dm_matrix: np.ndarray
    detector_offset: np.ndarray
    flat_peak: np.ndarray
    dark_e: np.ndarray


@functools.lru_cache(maxsize=8)
def make_bench_bank(inst: Instrument, mismatches: tuple, n_actuators: int) -> BenchBank:
    """Build (and cache) the bank of the model ``inst`` with each bench of ``mismatches``."""
    benches = [make_bench_optics(inst, m, n_actuators) for m in mismatches]
    n_wl = max(len(b.scales) for b in benches)

    def spread(x):  # a bench's (L, ...) per-wavelength array, L = 1 or n_wl, over n_wl of them
        return np.repeat(x, n_wl // len(x), axis=0)

    for b in benches:
        require(len(b.scales) in (1, n_wl), "mismatch",
                f"a bank whose polychromatic benches share one n_wavelengths (here {n_wl})",
                f"a bench with {len(b.scales)}")
    eye = np.eye(n_actuators, dtype=np.float32)
    return BenchBank(
        mismatches=tuple(mismatches), n_modes=inst.n_modes,
        basis_rad_per_nm=inst.basis_rad_per_nm, intensity_to_peak=inst.intensity_to_peak,
        aperture=np.stack([b.aperture for b in benches]),
        scales=np.stack([spread(b.scales) for b in benches]).astype(np.float32),
        mft=np.stack([spread(b.mft) for b in benches]),
        diversity_rad=np.stack([b.diversity_rad for b in benches]),
        dm_matrix=np.stack([eye if b.dm_matrix is None else b.dm_matrix for b in benches]),
        detector_offset=np.stack([b.detector_offset for b in benches]),
        flat_peak=np.array([b.flat_peak for b in benches], np.float32),
        dark_e=np.array([m.dark_e for m in mismatches], np.float32))


def _gather(bank: BenchBank, index, name: str):
    return jnp.asarray(getattr(bank, name))[index]


def _bank_phase(bank: BenchBank, index, coeffs_nm):
    """The phase ``(B, N, N)`` of ``coeffs_nm`` flattened over its batch shape, each entry's
    bench index ``(B,)``, and the batch shape."""
    n = bank.aperture.shape[-1]
    phase = _phase(bank.basis_rad_per_nm, n, coeffs_nm)
    batch = phase.shape[:-2]
    idx = jnp.broadcast_to(jnp.asarray(index, jnp.int32), batch).reshape(-1)
    return phase.reshape((-1, n, n)), idx, batch


def bank_images(bank: BenchBank, index, coeffs_nm):
    """:func:`bench_images` on bench ``index`` (int array, the batch shape of ``coeffs_nm``
    less its last axis) of the bank."""
    phase, idx, batch = _bank_phase(bank, index, coeffs_nm)
    arrays = [_gather(bank, idx, f) for f in ("aperture", "mft", "diversity_rad", "scales")]
    out = jax.vmap(_images)(*arrays, phase)
    out = out * jnp.float32(bank.intensity_to_peak / bank.scales.shape[1])
    return out.reshape(batch + out.shape[-3:])


def bank_strehl(bank: BenchBank, index, coeffs_nm):
    """:func:`bench_strehl` on bench ``index`` of the bank."""
    phase, idx, batch = _bank_phase(bank, index, coeffs_nm)
    out = jax.vmap(_strehl)(_gather(bank, idx, "aperture"), _gather(bank, idx, "scales"), phase)
    return out.reshape(batch)


def bank_dm_command(bank: BenchBank, index, command):
    """What bench ``index``'s mirror applies for ``command (..., n_actuators)``: ``G_k d``."""
    g = _gather(bank, jnp.asarray(index, jnp.int32), "dm_matrix")  # (..., n, n)
    return jnp.einsum("...ij,...j->...i", g, command)


def bank_detector(bank: BenchBank, index, name: str):
    """Bench ``index``'s ``detector_offset`` ``(..., M, M)``, ``flat_peak`` or ``dark_e`` ``(...)``."""
    return _gather(bank, jnp.asarray(index, jnp.int32), name)


#: Default ranges of :func:`randomized_benches`: each error up to the largest magnitude of the
#: model-mismatch study (docs/model_mismatch.md), the axis offset within a quarter pixel.
RANDOMIZATION_RANGES = {
    "defocus_error": (-0.2, 0.2), "pixels_per_lambda_over_d": (1.8, 2.2),
    "axis_offset_px": (-0.25, 0.25), "obscuration": (0.0, 0.3), "transmission_rms": (0.0, 0.2),
    "bandwidth": (0.0, 0.2), "dm_gain_rms": (0.0, 0.2), "dm_crosstalk_rms": (0.0, 0.05),
    "ncpa_rms_nm": (0.0, 30.0), "background": (0.0, 0.002), "dark_e": (0.0, 2.0),
    "hot_pixel_fraction": (0.0, 0.01),
}


def randomized_benches(n: int, seed: int = 0, ranges: Optional[dict] = None,
                       fixed: Optional[dict] = None) -> tuple:
    """``n`` benches with each error drawn uniformly in its range (a bank for
    ``EnvParams(mismatch=...)``: domain randomisation).

    Parameters
    ----------
    n : int
        Benches in the bank, in [1, MAX_BANK].
    seed : int
        Seed of the draws; bench ``k`` has realisation seed ``seed * MAX_BANK + k`` (its
        transmission map, mirror errors, NCPA and hot pixels).
    ranges : dict, optional
        ``{field: (low, high)}`` of :class:`Mismatch` fields (default
        :data:`RANDOMIZATION_RANGES`); ``axis_offset_px`` draws dx and dy each in the range.
    fixed : dict, optional
        Fields every bench shares (default: 3 wavelengths across the band, four spiders of
        1 % of the diameter, hot pixels at 5 % of the peak).
    """
    require(is_int(n) and 1 <= n <= MAX_BANK, "n", f"an integer in [1, {MAX_BANK}]", n)
    require(is_int(seed) and 0 <= seed < 2**31 // MAX_BANK, "seed",
            f"an integer in [0, {2**31 // MAX_BANK})", seed)
    ranges = RANDOMIZATION_RANGES if ranges is None else ranges
    unknown = sorted(set(ranges) - set(Mismatch.field_names()))
    require(not unknown, "ranges", f"fields of Mismatch ({', '.join(Mismatch.field_names())})",
            unknown)
    fixed = {"n_wavelengths": 3, "spiders": 4, "spider_width": 0.01, "hot_pixel_level": 0.05,
             **(fixed or {})}
    rng = np.random.default_rng([seed, 5])
    out = []
    for k in range(n):
        fields = dict(fixed, seed=seed * MAX_BANK + k)
        for name, (lo, hi) in ranges.items():
            if name == "axis_offset_px":
                fields[name] = tuple(float(v) for v in rng.uniform(lo, hi, 2))
            else:
                fields[name] = float(rng.uniform(lo, hi))
        out.append(Mismatch(**fields))
    return tuple(out)


__all__ = ["Mismatch", "BenchOptics", "as_mismatch", "make_bench_optics", "bench_images",
           "with_detector_offset", "bench_strehl", "bench_dm_command", "bench_pupil",
           "BenchBank", "make_bench_bank", "bank_images", "bank_strehl", "bank_dm_command",
           "randomized_benches"]
