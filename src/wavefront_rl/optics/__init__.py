"""Optics: pupil, Zernike basis, MFT imaging, detector noise, the aberration sampler and the
deformable mirrors (:mod:`.mirror`; importing the package registers every mirror kind)."""

from .aberrations import mode_bounds_nm, power_law_variance, sample_aberrations, tiptilt_cap_nm
from .instrument import (
    STREHL_DEFINITIONS,
    Instrument,
    images_peak_units,
    make_instrument,
    normalize_channels,
    phase_wrapping,
    pupil_phase,
    strehl_exact,
    strehl_from_images,
    strehl_on_axis,
    strehl_peak,
    wrap_phase,
    wrapped_phase_stats,
)
from .actuator_mirror import ActuatorMirror
from .mirror import DeformableMirror, ZernikeMirror, mirror_of
from .noise import add_detector_noise, noisy_images, peak_photons

__all__ = [
    "Instrument", "make_instrument", "images_peak_units", "normalize_channels", "pupil_phase",
    "phase_wrapping", "wrap_phase", "wrapped_phase_stats", "strehl_exact", "strehl_from_images",
    "strehl_on_axis", "strehl_peak",
    "STREHL_DEFINITIONS", "add_detector_noise", "noisy_images", "peak_photons",
    "DeformableMirror", "ZernikeMirror", "ActuatorMirror", "mirror_of",
    "mode_bounds_nm", "power_law_variance", "sample_aberrations", "tiptilt_cap_nm",
]
