"""What a testbed driver implements: the :class:`Bench` protocol, its frames and its description.

A bench is a camera that sees two images of a point source (in focus and with a known
defocus, the phase diversity) and a deformable mirror driven in Zernike modes. Everything
above this module (the server, the client environment, the safety layer, the frame log, the
closed loop with a trained policy) talks to a bench only through these four methods, so a real
camera and mirror need nothing more than a class that provides them (``docs/testbed.md``).

Units, everywhere:

* DM commands and aberrations: Zernike coefficients in nm RMS on the Noll modes 2, 3, ..
  (piston excluded), ``n_actuators`` of them for a command.
* Images: float32 ``M x M``, in units of the *unaberrated in-focus peak* (the bench's flux
  calibration: an unaberrated in-focus image peaks at 1.0 on pixel ``(M/2, M/2)``), the
  normalisation ``"common"`` of :class:`~wavefront_rl.env.params.EnvParams`.
* Times: seconds; timestamps are Unix time (``time.time()``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

#: Version of the description (:meth:`Bench.describe`) and of the message schema of
#: :mod:`wavefront_rl.bench.messages`; a client and a server must agree on it.
SCHEMA_VERSION = 1

#: The keys every description holds, and what they mean (units in the names).
DESCRIPTION_KEYS = {
    "schema_version": "int, SCHEMA_VERSION",
    "name": "str, the driver, e.g. 'simulated'",
    "detector_pixels": "int M, an even number: images are M x M, optical axis at pixel (M/2, M/2)",
    "pixels_per_lambda_over_d": "float, focal-plane sampling (2 is Nyquist)",
    "wavelength_nm": "float, observing wavelength",
    "diversity_pv_waves": "float, peak-to-valley defocus of the diversity image, waves",
    "normalization": "str, 'common': both images in units of the unaberrated in-focus peak",
    "dm_kind": "str, 'zernike': commands are Zernike coefficients, Noll 2 ..",
    "n_actuators": "int, length of a command",
    "stroke_limit_nm": "float > 0, largest |coefficient| the DM accepts, nm RMS",
    "frame_rate_hz": "float > 0, or None when frames come as fast as they are asked for",
    "saturation_level": "float, pixel value (normalised units) at which the detector saturates",
    "supports_aberration": "bool, whether introduce_aberration works",
    "n_aberration_modes": "int, length of an aberration for introduce_aberration (0 if none)",
}

#: DM kinds a client understands.
DM_KINDS = ("zernike",)


class FrameDropped(RuntimeError):
    """The camera lost a frame (a timeout, a missed trigger): ask for the next one."""


class BenchFault(RuntimeError):
    """The hardware refused or failed an operation; the message says what, in one line."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One exposure: both images and when and how they were taken.

    Attributes
    ----------
    in_focus, diversity : ndarray, (M, M) float32
        The in-focus and the diversity image, in units of the unaberrated in-focus peak.
    timestamp_s : float
        Unix time of the end of the exposure, s.
    exposure_s : float
        Exposure time, s.
    frame_index : int
        The camera's frame counter (increases by one per frame taken, dropped ones included).
    """

    in_focus: np.ndarray
    diversity: np.ndarray
    timestamp_s: float
    exposure_s: float
    frame_index: int


@runtime_checkable
class Bench(Protocol):
    """A testbed: a camera with phase diversity and a Zernike deformable mirror.

    A driver implements these methods; raise :class:`FrameDropped` from :meth:`grab` for a lost
    frame, :class:`BenchFault` (one line) for a hardware failure, ``ValueError`` (one line,
    naming the argument and its allowed range) for a command it refuses.
    """

    def apply(self, command_nm: np.ndarray) -> None:
        """Set the DM to an absolute shape.

        Parameters
        ----------
        command_nm : ndarray, (n_actuators,) float
            Zernike coefficients in nm RMS, Noll 2 .. n_actuators+1, each within
            ``[-stroke_limit_nm, stroke_limit_nm]``; finite. All zeros is the flat (safe) DM.
        """
        ...

    def grab(self) -> Frame:
        """Take the next exposure with the DM as last applied and return it as a :class:`Frame`.

        Paced by the camera (``frame_rate_hz``); may raise :class:`FrameDropped`.
        """
        ...

    def introduce_aberration(self, coeffs_nm: np.ndarray) -> None:
        """Set the static entrance aberration (a second corrector, a phase plate), if the bench
        has a way to (``describe()["supports_aberration"]``), else raise ``NotImplementedError``.

        Parameters
        ----------
        coeffs_nm : ndarray, (n_aberration_modes,) float
            Zernike coefficients in nm RMS, Noll 2 ..
        """
        ...

    def describe(self) -> dict[str, Any]:
        """The bench's fixed properties: every key of :data:`DESCRIPTION_KEYS` (JSON values)."""
        ...


def _check(ok: bool, key: str, allowed: str, value) -> None:
    if not ok:
        raise ValueError(f"bench description {key!r} must be {allowed}, got {value!r}")


def validate_description(desc: dict) -> dict:
    """Check a description (from a driver or a server): every key present and in range.

    Returns it unchanged; raises ``ValueError`` naming the first bad key and its allowed range.
    """
    missing = sorted(set(DESCRIPTION_KEYS) - set(desc))
    if missing:
        raise ValueError(f"bench description lacks {missing}; a description needs "
                         f"{', '.join(DESCRIPTION_KEYS)}")
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    whole = lambda v: isinstance(v, int) and not isinstance(v, bool)
    _check(desc["schema_version"] == SCHEMA_VERSION, "schema_version", str(SCHEMA_VERSION),
           desc["schema_version"])
    m = desc["detector_pixels"]
    _check(whole(m) and m >= 2 and m % 2 == 0, "detector_pixels", "an even integer >= 2", m)
    for key in ("pixels_per_lambda_over_d", "wavelength_nm", "stroke_limit_nm", "saturation_level"):
        _check(num(desc[key]) and desc[key] > 0, key, "a finite number > 0", desc[key])
    _check(num(desc["diversity_pv_waves"]), "diversity_pv_waves", "a finite number (waves)",
           desc["diversity_pv_waves"])
    _check(desc["normalization"] == "common", "normalization", "'common'", desc["normalization"])
    _check(desc["dm_kind"] in DM_KINDS, "dm_kind", f"one of {DM_KINDS}", desc["dm_kind"])
    _check(whole(desc["n_actuators"]) and desc["n_actuators"] >= 1, "n_actuators",
           "an integer >= 1", desc["n_actuators"])
    rate = desc["frame_rate_hz"]
    _check(rate is None or (num(rate) and rate > 0), "frame_rate_hz", "None or a number > 0", rate)
    _check(isinstance(desc["supports_aberration"], bool), "supports_aberration", "a bool",
           desc["supports_aberration"])
    _check(whole(desc["n_aberration_modes"]) and desc["n_aberration_modes"] >= 0,
           "n_aberration_modes", "an integer >= 0", desc["n_aberration_modes"])
    return desc


def check_command(command_nm, n_actuators: int, stroke_limit_nm: float,
                  name: str = "command_nm") -> np.ndarray:
    """A DM command as float32, or ``ValueError`` (one line) if it is not one the DM may take.

    Parameters
    ----------
    command_nm : array_like, (n_actuators,)
        Zernike coefficients, nm RMS.
    n_actuators : int
    stroke_limit_nm : float
        Largest allowed ``|coefficient|``, nm RMS.
    name : str
        The argument's name in the message.
    """
    c = np.asarray(command_nm, np.float32)
    if c.shape != (n_actuators,):
        raise ValueError(f"{name} must have shape ({n_actuators},) (n_actuators, nm RMS, Noll 2..), "
                         f"got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    worst = float(np.max(np.abs(c))) if c.size else 0.0
    if worst > stroke_limit_nm * (1 + 1e-6):
        raise ValueError(f"{name} must lie in [-{stroke_limit_nm:g}, {stroke_limit_nm:g}] nm "
                         f"(stroke limit), got a coefficient of {worst:g} nm")
    return c
