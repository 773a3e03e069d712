"""Environment parameters: one immutable, hashable, validated record.

The fields are of two kinds.

* **Structural** fields fix array shapes or the code itself (modes, actuators, detector, pupil
  sampling, wavelength, diversity, normalisation, reward and Strehl definitions) and whether an
  optional number is absent (``snr=None`` is noise-free, another program than any finite SNR).
* **Numeric** fields (:data:`NUMERIC_FIELDS`: SNR and its per-episode range, read noise, RMS,
  PSD exponent, tip/tilt cap, action scale, episode length) are only numbers. A compiled
  program may take them as *traced* values: :meth:`EnvParams.numbers` gives them as a dict of
  arrays and :meth:`EnvParams.with_numbers` rebuilds the record around (traced) arrays inside a
  trace, so that changing them does not recompile and a sweep over them is a ``vmap``
  (:func:`wavefront_rl.agents.ppo.init` with one ``EnvParams`` per member).

:class:`EnvParams` is registered as a *static* pytree: passed to a jitted function as a plain
argument it is part of the compiled program's structure (a Python-number record hashes and
compares by value). A record holding traced numbers (from :meth:`with_numbers`) is never
hashed or passed as an argument: it is only closed over inside the trace that built it.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np

from .._checks import is_int, is_real, require, to_python_scalars
from ..optics import dm as _dm
from ..optics.actuator_mirror import DM_FIELDS  # noqa: F401 (re-exported)
from ..optics.aberrations import mode_bounds_nm
from ..optics.instrument import NORMALIZATIONS, STREHL_DEFINITIONS, Instrument, make_instrument
from ..optics.mirror import DeformableMirror, mirror_kind, mirror_kinds, mirror_of
from ..optics.mismatch import BenchBank, BenchOptics, Mismatch, as_mismatch

REWARD_STREHL = ("measured", "noise_free")
# The mirror kinds (``dm``) are :func:`wavefront_rl.optics.mirror.mirror_kinds`; ``DM_FIELDS``
# (re-exported) are the fields that describe the actuator mirror (unused with ``dm="zernike"``).

#: Fields that are only numbers: traced (not compiled in) by the trainer, so a sweep over them
#: is one program. ``None`` (``snr``, ``snr_max``, ``action_scale_nm``) is structural.
NUMERIC_FIELDS = ("snr", "snr_max", "read_noise_e", "rms_nm", "psd_exponent",
                  "tiptilt_cap_lambda_over_d", "action_scale_nm", "episode_length")
#: Placeholders of the numeric fields in a program's static record (:meth:`EnvParams.canonical`).
CANONICAL_NUMBERS = {"snr": 100.0, "snr_max": 1000.0, "read_noise_e": 1.0, "rms_nm": 125.0,
                     "psd_exponent": 1.0, "tiptilt_cap_lambda_over_d": 0.5,
                     "action_scale_nm": 1.0, "episode_length": 4}


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class EnvParams:
    """Every parameter of the phase-diversity environment (defaults: the paper's control case).

    Parameters
    ----------
    n_modes : int
        Zernike modes in the entrance aberration, Noll 2 .. n_modes+1 (piston excluded).
    n_actuators : int
        Modes the ideal Zernike DM reproduces (the first ``n_actuators`` of them);
        ``n_actuators <= n_modes``.
    rms_nm : float
        RMS (in coefficient space) of the first ``n_actuators`` modes of each screen before the
        tip/tilt cap, nm. 125 nm is lambda/4 at 500 nm.
    wavelength_nm : float
        Observing wavelength, nm.
    snr : float or None
        Global SNR of the paper: ``N / sqrt(N + read_noise_e^2)`` for the unaberrated in-focus
        peak pixel. ``None`` gives noise-free images.
    snr_max : float or None
        ``None`` (default): every episode has SNR ``snr``. A number ``> snr``: each episode
        started by :func:`~wavefront_rl.env.core.reset` draws its SNR log-uniformly in
        ``[snr, snr_max]`` (kept in ``EnvState.snr``; the paper's section 5.5 future work).
        Episodes started on a given screen (:func:`~wavefront_rl.env.core.reset_to`, the
        benchmark) use ``snr``.
    read_noise_e : float
        Gaussian read-out noise, electrons RMS per pixel.
    episode_length : int
        Steps per episode; episodes are truncated (never terminated) after it.
    detector_pixels : int
        Detector side M in pixels; the optical axis is the centre of pixel (M/2, M/2).
    pixels_per_lambda_over_d : float
        Sampling q of the focal plane; 2 is Nyquist.
    diversity_pv_waves : float
        Peak-to-valley of the diversity defocus, waves (1 wave = lambda/(2 sqrt 3) RMS).
    n_pupil : int
        Pupil samples across the diameter. The default 36 keeps images within 1e-2 (worst case,
        peak units) of a 512-sample pupil; see ``docs/physics.md``.
    psd_exponent : float
        Exponent alpha of the aberration phase PSD ``f^-alpha``, see
        :mod:`wavefront_rl.optics.aberrations`. The default is calibrated on the paper's own numbers
        (``scripts/calibrate_psd_exponent.py``, ``docs/physics.md``).
    tiptilt_cap_lambda_over_d : float
        Cap on tip and tilt, lambda/D (0.5: ``|c| <= lambda/8``).
    action_scale_nm : float or None
        nm of DM command per action unit. ``None``: the largest per-mode bound ``max_i max(c_i)``
        (paper, section 3.3). See :attr:`resolved_action_scale_nm`.
    normalization : {"common", "per_image"}
        ``"common"``: both images divided by the unaberrated in-focus peak (default).
        ``"per_image"``: each image divided by its own unaberrated peak, which scales the
        diversity image about 20x.
    reward_strehl : {"measured", "noise_free"}
        Strehl used in the reward ``-(1 - SR)^(2/5)``: from the noisy in-focus image (clipped to
        [0, 1]) or the noise-free one.
    strehl_definition : {"on_axis", "peak"}
        How a Strehl ratio is read from an in-focus image, everywhere one is read: the reward,
        ``info["strehl"]`` / ``info["strehl_measured"]``, the benchmark and evaluation.
        ``"on_axis"`` (default): the pixel on the optical axis ``(M/2, M/2)`` over the
        unaberrated peak; noise-free it is ``|<exp(i phi)>|^2``, the Strehl of the residual
        phase *including* tip and tilt, as the paper's residual ``sigma_phi`` (summed from
        Noll 2) and Mahajan's law assume. ``"peak"``: the brightest pixel, which a whole-pixel
        image shift hardly lowers; an agent rewarded with it leaves tip and tilt uncorrected
        (reference run: 0.814 benchmark SR at 10 M steps read as peak, 0.094 read on axis;
        the same training with ``"on_axis"`` reached 0.92-0.93 at 2 M steps). Kept for
        comparison and for runs written before this parameter existed (see ``docs/physics.md``).
    mismatch : Mismatch or None
        ``None`` (default): the images are made by the nominal model itself. A
        :class:`~wavefront_rl.optics.mismatch.Mismatch` (or a dict of its fields, a TOML table
        ``[env.mismatch]``): the images are made by a *bench* that differs from the model in
        the named ways (diversity error, sampling, pupil, bandwidth, DM errors, NCPA, detector),
        ``info["strehl"]`` is the bench's true Strehl, and ``info["strehl_measured"]`` is read
        from its images in the model's units, as a real bench would (docs/model_mismatch.md).
        A tuple of them (a list of tables, ``[[env.mismatch]]``) is a *bank*: each episode
        runs on one bench of it, drawn at reset (``EnvState.bench``), so that an agent trains
        on all of them at once (domain randomisation, see
        :func:`~wavefront_rl.optics.mismatch.randomized_benches`).
        Structural: each mismatch is its own compiled program. Not with ``dm="gaussian"``,
        whose bench errors are ``dm_errors``.
    dm : {"zernike", "gaussian"}
        The deformable mirror. ``"zernike"`` (default, the paper's): an ideal corrector of the
        first ``n_actuators`` Zernike modes. ``"gaussian"``: ``dm_actuators_across`` squared
        actuators with Gaussian influence functions (:mod:`wavefront_rl.optics.dm`); the
        action is then the command of its active actuators, or of its first
        ``dm_n_controlled`` mirror modes, in units of :attr:`resolved_action_scale_nm`, and
        ``n_actuators`` is set to that command's length (given, it must be that length or the
        default 21); the screens' ``rms_nm`` is then that of all ``n_modes`` modes (there is no
        "correctable part" of them) and the residual RMS is measured over the pupil.
    dm_actuators_across : int
        N >= 2, actuators across the pupil (``dm="gaussian"``), pitch D / N; the pupil needs
        at least 2.5 samples per pitch (``n_pupil >= 2.5 N``) and the detector must reach the
        control radius N/2 lambda/D (``detector_pixels >= pixels_per_lambda_over_d * N``).
    dm_coupling : float
        Influence of an actuator at its nearest neighbour, in (0, 1) (HCIPy's 0.15 default).
    dm_stroke_nm : float
        Largest command of an actuator, nm of wavefront (twice the surface's stroke), > 0.
    dm_n_controlled : int or None
        ``None``: the action commands the active actuators directly. An integer in
        ``[1, n_active]``: the action is the coefficients (nm RMS per action unit) of the first
        ``dm_n_controlled`` mirror modes of ``dm_basis``, orthonormal over the pupil; the
        actuators' commands are clipped to the stroke.
    dm_basis : {"frequency", "zernike"}
        The mirror modes the action commands with ``dm_n_controlled``. ``"frequency"``
        (default): the mirror's own modes ordered by spatial frequency ("KL-like",
        :func:`~wavefront_rl.optics.dm.make_mirror`), ``n_active`` of them. ``"zernike"``:
        its least-squares fits of the Zernike modes Noll 2 .. ``n_modes + 1``, orthonormalised
        in Noll order (:func:`~wavefront_rl.optics.dm.make_zernike_fit_mirror`), ``n_modes``
        of them: for screens of those ``n_modes`` modes, all of them reach the whole mirror's
        unconstrained fitting limit. Needs ``dm_n_controlled``.
    dm_errors : MirrorErrors or None
        ``None`` (default): the bench's actuator mirror is the nominal one. A
        :class:`~wavefront_rl.optics.dm.MirrorErrors` (or a dict of its fields, a TOML table
        ``[env.dm_errors]``; ``dm="gaussian"`` only): the *bench's* mirror has those errors
        (per-actuator gains, dead and stuck actuators, misregistration), and everything the
        controller knows stays nominal. The images, ``info["strehl"]``, the residual and
        :func:`~wavefront_rl.env.core.fitting_limit_strehl` (the actual mirror's best) use the
        erroneous mirror (``mirror.actual``); the action's mapping to commands, the mirror
        modes, the active set, :attr:`resolved_action_scale_nm`,
        :func:`~wavefront_rl.env.core.perfect_action` and phase diversity's model use the
        nominal one (``mirror.model``). Errors that change nothing (``MirrorErrors()``) give the
        nominal environment exactly. Structural: each value is its own compiled program
        (``docs/actuator_dm.md``, "The mirror's errors on a bench").
    """

    n_modes: int = 21
    n_actuators: int = 21
    rms_nm: float = 125.0
    wavelength_nm: float = 500.0
    snr: Optional[float] = 100.0
    snr_max: Optional[float] = None
    read_noise_e: float = 1.0
    episode_length: int = 4
    detector_pixels: int = 16
    pixels_per_lambda_over_d: float = 2.0
    diversity_pv_waves: float = 1.0
    n_pupil: int = 36
    psd_exponent: float = 1.0
    tiptilt_cap_lambda_over_d: float = 0.5
    action_scale_nm: Optional[float] = None
    normalization: str = "common"
    reward_strehl: str = "measured"
    strehl_definition: str = "on_axis"
    mismatch: Optional[Mismatch | tuple[Mismatch, ...]] = None
    dm: str = "zernike"
    dm_actuators_across: int = 8
    dm_coupling: float = _dm.DEFAULT_COUPLING
    dm_stroke_nm: float = _dm.DEFAULT_STROKE_NM
    dm_n_controlled: Optional[int] = None
    dm_basis: str = "frequency"
    dm_errors: Optional[_dm.MirrorErrors] = None

    def __post_init__(self):
        to_python_scalars(self)
        object.__setattr__(self, "mismatch", as_mismatch(self.mismatch))
        object.__setattr__(self, "dm_errors", as_mirror_errors(self.dm_errors))
        kind = mirror_kind(self.dm)
        if kind is not None:  # an unknown kind: validate names it
            object.__setattr__(self, "n_actuators", kind.command_length(self))
        validate(self)

    # -- numeric fields as traced values -------------------------------------------------------

    def numbers(self) -> dict:
        """The numeric fields that are not ``None``, as float32 / int32 numpy scalars."""
        out = {}
        for name in NUMERIC_FIELDS:
            v = getattr(self, name)
            if v is not None:
                out[name] = np.asarray(v, np.int32 if name == "episode_length" else np.float32)
        return out

    def with_numbers(self, numbers: dict) -> "EnvParams":
        """A copy whose numeric fields are ``numbers`` (arrays, traced or not), *not validated*.

        For use inside a compiled function: the numbers were validated when the records they
        came from were built. Keys must be :meth:`numbers`' keys of this record.
        """
        if set(numbers) != set(self.numbers()):
            raise ValueError(f"numbers must have the keys {sorted(self.numbers())}, "
                             f"got {sorted(numbers)}")
        new = object.__new__(EnvParams)
        for f in dataclasses.fields(self):
            object.__setattr__(new, f.name, numbers.get(f.name, getattr(self, f.name)))
        return new

    def canonical(self) -> "EnvParams":
        """This record with every numeric field that is not ``None`` set to a fixed placeholder
        (:data:`CANONICAL_NUMBERS`), *not validated*: the static part of a compiled program, so
        that runs differing only in numbers share one compilation. Never use its numbers."""
        new = object.__new__(EnvParams)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in NUMERIC_FIELDS and v is not None:
                v = CANONICAL_NUMBERS[f.name]
            object.__setattr__(new, f.name, v)
        return new

    @property
    def structure_key(self) -> tuple:
        """What a compiled program is specialised to: the structural fields and which numeric
        fields are ``None``. Records with the same key run in one program, numbers traced."""
        return tuple((f.name, getattr(self, f.name) is None) if f.name in NUMERIC_FIELDS
                     else (f.name, getattr(self, f.name)) for f in dataclasses.fields(self))

    def replace(self, **changes) -> "EnvParams":
        """A copy with some fields changed (validated); unknown names raise ``TypeError``.

        A mirror that derives its command length (``dm="gaussian"``) derives ``n_actuators``
        again unless given.
        """
        kind = mirror_kind(changes.get("dm", self.dm))
        if kind is not None and kind.derives_command_length and "n_actuators" not in changes:
            changes["n_actuators"] = _N_ACTUATORS_DEFAULT
        return dataclasses.replace(self, **changes)

    @property
    def instrument(self) -> Instrument:
        """The cached precomputed optics of this configuration."""
        return make_instrument(
            n_pupil=self.n_pupil,
            detector_pixels=self.detector_pixels,
            pixels_per_lambda_over_d=float(self.pixels_per_lambda_over_d),
            n_modes=self.n_modes,
            wavelength_nm=float(self.wavelength_nm),
            diversity_pv_waves=float(self.diversity_pv_waves),
            normalization=self.normalization,
        )

    @property
    def mirror(self) -> DeformableMirror:
        """The cached mirror of ``dm`` and its fields
        (:func:`wavefront_rl.optics.mirror.mirror_of`): what the environment, the estimators
        and the runs ask about the corrector, never its kind. It carries ``dm_errors``
        (its :meth:`~wavefront_rl.optics.mirror.DeformableMirror.nominal` is the model's)."""
        return mirror_of(self)

    @property
    def screen_modes(self) -> int:
        """Modes whose RMS is ``rms_nm`` in each screen: the first ``n_actuators`` (the Zernike
        mirror's correctable part) or, with ``dm="gaussian"``, all ``n_modes``."""
        return self.mirror.screen_modes(self)

    @property
    def bench_optics(self) -> Optional[BenchOptics]:
        """The cached optics of the bench, the mirror's (``None`` when the bench's optics are
        the model's, or a bank's)."""
        return self.mirror.bench_optics(self.instrument)

    @property
    def bench_bank(self) -> Optional[BenchBank]:
        """The cached optics of the bank of benches, the mirror's (``None`` unless
        ``mismatch`` is a bank)."""
        return self.mirror.bench_bank(self.instrument)

    def nominal(self) -> "EnvParams":
        """The model that this record's bench differs from: itself when its mirror has no
        errors (no ``mismatch``, no ``dm_errors``), else this record without them (its
        :attr:`mirror` is then ``mirror.nominal()``)."""
        if not self.mirror.has_errors:
            return self
        return self.replace(mismatch=None, dm_errors=None)

    @property
    def mode_bounds_nm(self):
        """Per-mode uniform bounds ``max(c_i)``, nm (see :func:`mode_bounds_nm`)."""
        return mode_bounds_nm(self.n_modes, self.screen_modes, self.rms_nm, self.psd_exponent)

    @property
    def resolved_action_scale_nm(self) -> float:
        """DM nm per action unit: ``action_scale_nm`` or, when ``None``, ``max_i max(c_i)``;
        with ``dm="gaussian"`` on actuators (``dm_n_controlled=None``), ``dm_stroke_nm``, so
        that the action's range [-1, 1] is the stroke."""
        if self.action_scale_nm is not None:
            v = self.action_scale_nm
            return float(v) if isinstance(v, (int, float)) else v  # traced: as it is
        default = self.mirror.default_action_scale_nm(self)
        if default is not None:
            return default
        return float(self.mode_bounds_nm.max())

    @property
    def image_size(self) -> int:
        return self.detector_pixels * self.detector_pixels

    @property
    def observation_size(self) -> int:
        """Two flattened images then the previous DM command."""
        return 2 * self.image_size + self.n_actuators

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


#: Largest wavefront (RMS of an aberration, action scale) accepted, in wavelengths. Far beyond
#: anything the sampled pupil can represent; it keeps pupil phases inside the range where the
#: fast sine and cosine are accurate (:mod:`wavefront_rl.optics.trig`).
MAX_WAVEFRONT_WAVES = 100


def validate(p: EnvParams) -> None:
    """Raise ``ValueError`` naming the first out-of-range parameter and its allowed range."""
    require(is_int(p.n_modes) and p.n_modes >= 1, "n_modes", "an integer >= 1", p.n_modes)
    require(
        is_int(p.n_actuators) and 1 <= p.n_actuators <= p.n_modes
        or getattr(mirror_kind(p.dm), "derives_command_length", False),
        "n_actuators", f"an integer in [1, n_modes={p.n_modes}]", p.n_actuators,
    )
    require(is_real(p.wavelength_nm) and p.wavelength_nm > 0, "wavelength_nm",
             "a finite number > 0 (nm)", p.wavelength_nm)
    max_nm = MAX_WAVEFRONT_WAVES * p.wavelength_nm
    require(is_real(p.rms_nm) and 0 <= p.rms_nm <= max_nm, "rms_nm",
             f"a number in [0, {MAX_WAVEFRONT_WAVES} wavelengths = {max_nm:g}] (nm)", p.rms_nm)
    require(p.snr is None or (is_real(p.snr) and p.snr > 0), "snr",
             "None (noise-free) or a finite number > 0", p.snr)
    require(p.snr_max is None or (p.snr is not None and is_real(p.snr_max) and p.snr_max > p.snr),
             "snr_max", f"None or a finite number > snr={p.snr} (snr must not be None)", p.snr_max)
    require(is_real(p.read_noise_e) and p.read_noise_e >= 0, "read_noise_e",
             "a finite number >= 0 (electrons)", p.read_noise_e)
    require(is_int(p.episode_length) and p.episode_length >= 1, "episode_length",
             "an integer >= 1", p.episode_length)
    # even M: the optical axis is then the centre of pixel (M/2, M/2) (odd M would put it on a
    # pixel corner, where an unaberrated image peaks at 0.73)
    require(is_int(p.detector_pixels) and p.detector_pixels >= 2 and p.detector_pixels % 2 == 0,
             "detector_pixels", "an even integer >= 2", p.detector_pixels)
    require(is_real(p.pixels_per_lambda_over_d) and p.pixels_per_lambda_over_d > 0,
             "pixels_per_lambda_over_d", "a finite number > 0", p.pixels_per_lambda_over_d)
    require(is_real(p.diversity_pv_waves), "diversity_pv_waves", "a finite number (waves)",
             p.diversity_pv_waves)
    require(is_int(p.n_pupil) and 8 <= p.n_pupil <= 2048, "n_pupil", "an integer in [8, 2048]",
             p.n_pupil)
    # A Zernike mode of radial order n oscillates about n/2 times along a pupil radius; with
    # fewer than two pupil samples per oscillation across the diameter the sampled modes are
    # no longer what they claim to be (and far enough beyond, the images become NaN).
    max_order = p.n_pupil // 2
    max_modes = (max_order + 1) * (max_order + 2) // 2 - 1  # Noll 2 .. up to radial order max_order
    require(p.n_modes <= max_modes, "n_modes",
             f"at most {max_modes} for n_pupil={p.n_pupil} (radial order <= n_pupil/2 = "
             f"{max_order}; raise n_pupil for more modes)", p.n_modes)
    require(is_real(p.psd_exponent) and p.psd_exponent < 4, "psd_exponent",
             "a finite number < 4 (tip/tilt variance diverges at 4)", p.psd_exponent)
    require(is_real(p.tiptilt_cap_lambda_over_d) and p.tiptilt_cap_lambda_over_d >= 0,
             "tiptilt_cap_lambda_over_d", "a finite number >= 0", p.tiptilt_cap_lambda_over_d)
    require(p.action_scale_nm is None
             or (is_real(p.action_scale_nm) and 0 < p.action_scale_nm <= max_nm),
             "action_scale_nm",
             f"None or a number in (0, {MAX_WAVEFRONT_WAVES} wavelengths = {max_nm:g}] (nm)",
             p.action_scale_nm)
    require(p.normalization in NORMALIZATIONS, "normalization", f"one of {NORMALIZATIONS}",
             p.normalization)
    require(p.reward_strehl in REWARD_STREHL, "reward_strehl", f"one of {REWARD_STREHL}",
             p.reward_strehl)
    require(p.strehl_definition in STREHL_DEFINITIONS, "strehl_definition",
             f"one of {STREHL_DEFINITIONS}", p.strehl_definition)
    require(p.action_scale_nm is not None or p.rms_nm > 0, "action_scale_nm",
             "set explicitly (> 0) when rms_nm is 0", p.action_scale_nm)
    _validate_dm(p)


_N_ACTUATORS_DEFAULT = next(f.default for f in dataclasses.fields(EnvParams)
                            if f.name == "n_actuators")


def as_mirror_errors(value) -> Optional[_dm.MirrorErrors]:
    """``dm_errors`` as a :class:`~wavefront_rl.optics.dm.MirrorErrors` or ``None``, from
    itself or a dict of its fields (a TOML table: lists become tuples, integers of the float
    fields floats, so that ``gain_rms = 0`` and ``0.0`` are one configuration). One-line
    ``ValueError`` naming ``dm_errors`` or ``dm_errors.<field>``."""
    if value is None or isinstance(value, _dm.MirrorErrors):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"dm_errors must be None, a MirrorErrors or a table of its fields "
                         f"({', '.join(_dm.MirrorErrors.field_names())}), got {value!r}")
    unknown = sorted(set(value) - set(_dm.MirrorErrors.field_names()))
    if unknown:
        raise ValueError(f"dm_errors has no field(s) {unknown}; fields: "
                         f"{', '.join(_dm.MirrorErrors.field_names())}")
    num = lambda v: float(v) if is_int(v) else v
    fields = dict(value)
    for name in ("gain_rms", "rotation_deg", "magnification"):
        if name in fields:
            fields[name] = num(fields[name])
    if isinstance(fields.get("shift_pitch"), (list, tuple)):
        fields["shift_pitch"] = tuple(num(v) for v in fields["shift_pitch"])
    if isinstance(fields.get("stuck"), (list, tuple)):
        fields["stuck"] = tuple(tuple(s[:1]) + tuple(num(v) for v in s[1:])
                                if isinstance(s, (list, tuple)) else s for s in fields["stuck"])
    for name in ("dead", "stuck", "shift_pitch"):
        if name in fields and not isinstance(fields[name], (list, tuple)):
            raise ValueError(f"dm_errors.{name} must be a list, got {fields[name]!r}")
    if not all(isinstance(s, (list, tuple)) for s in fields.get("stuck", ())):
        raise ValueError(f"dm_errors.stuck must be a list of [index, value_nm] pairs, "
                         f"got {value['stuck']!r}")
    try:
        return _dm.MirrorErrors(**fields)
    except (ValueError, TypeError) as e:
        raise ValueError(f"dm_errors.{e}") from None


def _validate_dm(p: EnvParams) -> None:
    """The mirror's fields (``ValueError`` naming the first bad one and its range)."""
    kind = mirror_kind(p.dm)
    require(kind is not None, "dm", f"one of {mirror_kinds()}", p.dm)
    kind.validate(p, MAX_WAVEFRONT_WAVES * p.wavelength_nm)
