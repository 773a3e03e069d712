"""The deformable mirror: one interface, its kinds made by one factory keyed by kind.

A mirror (:class:`DeformableMirror`) is what the environment, the estimators and the runs
know of the corrector: its command space (the action's length, its default scale in nm per
action unit, how an action in [-1, 1] becomes a command and a wavefront), its shape on the
pupil, the residual of an aberration after a command and its RMS, the model's best action,
its fitting limit, its errors (a bench is the model plus errors: :attr:`errors`,
:meth:`nominal`, the bench's optics :meth:`bench_optics` / :meth:`bench_bank`) and
what the code above it would otherwise learn from its kind: how many screen modes carry
``rms_nm``, whether results are reported as a fraction of the fitting limit, whether its
residual is a vector of Zernike coefficients (what the linear, myopic, supervised and
Cramer-Rao estimators and ``closed_loop_policy`` assume), each refusal's one-line text.

Kinds (:data:`MIRROR_KINDS`, the string ``EnvParams.dm``, read here only):

* ``"zernike"``: :class:`ZernikeMirror`, the paper's ideal corrector of the first
  ``n_actuators`` Zernike modes, acting in coefficient space;
* ``"gaussian"``: :class:`~wavefront_rl.optics.actuator_mirror.ActuatorMirror`, Gaussian
  actuators (:mod:`wavefront_rl.optics.dm`) commanded directly, on their frequency-ordered
  modes or on their Zernike-fit modes.

Every method takes ``params``, the environment's record (duck-typed: its ``instrument``,
``resolved_action_scale_nm`` (possibly traced), ``n_modes``, ``n_actuators``,
``wavelength_nm``, ``strehl_definition``, and for the Zernike mirror on a bench its
``bench_optics`` / ``bench_bank``): the numbers a sweep traces stay out of the cached mirror.
Units: aberrations are Zernike coefficients in nm RMS (Noll 2 ..), actions in [-1, 1],
commands and wavefronts in nm.
"""

from __future__ import annotations

import functools
from typing import ClassVar, Optional

import jax.numpy as jnp
import numpy as np

from .._checks import require
from .instrument import images_peak_units, phase_wrapping
from .mismatch import Mismatch, bank_dm_command, bench_dm_command, make_bench_bank, make_bench_optics


class DeformableMirror:
    """The interface of a deformable mirror (see the module docstring); subclasses implement it.

    Class attributes (capabilities):

    ``kind``: its name in ``EnvParams.dm``. ``fields``: the ``EnvParams`` fields it is made
    of (:func:`mirror_for`'s cache key). ``config_fields``: the ones a run's ``config.toml``
    writes (``()``: written as before other mirrors existed). ``derives_command_length``:
    ``n_actuators`` is the mirror's (:meth:`command_length`), not a free field.
    ``zernike_residual``: the residual after a command is a vector of Zernike coefficients
    on the first ``n_actuators`` modes (else a map over the pupil). ``has_fitting_limit``:
    results are also reported as a fraction of the fitting limit.
    """

    kind: ClassVar[str]
    fields: ClassVar[tuple[str, ...]]
    #: The bench's errors against the model (``None``: the bench is the model), of the kind's
    #: own type: the Zernike mirror's ``mismatch``, the actuator mirror's ``dm_errors``.
    errors = None
    config_fields: ClassVar[tuple[str, ...]] = ()
    derives_command_length: ClassVar[bool] = False
    zernike_residual: ClassVar[bool] = False
    has_fitting_limit: ClassVar[bool] = False

    # -- building and checking (class level: before a record exists) ---------------------------

    @classmethod
    def from_fields(cls, **fields) -> "DeformableMirror":
        """The mirror of the ``EnvParams`` fields :attr:`fields` (keyword arguments)."""
        raise NotImplementedError

    @classmethod
    def command_length(cls, params) -> int:
        """``n_actuators`` of a record being built (checks the fields it needs first)."""
        return params.n_actuators

    @classmethod
    def validate(cls, params, max_wavefront_nm: float) -> None:
        """One-line ``ValueError`` naming the first of the record's mirror fields out of range
        (``max_wavefront_nm``: the largest wavefront accepted, nm)."""

    # -- the bench: the model plus errors --------------------------------------------------------

    @property
    def has_errors(self) -> bool:
        """Whether errors are given (even errors that change nothing: another record)."""
        return self.errors is not None

    @property
    def is_nominal(self) -> bool:
        """Whether the bench is the model (no errors, or errors that change nothing)."""
        return not self.has_errors

    def nominal(self) -> "DeformableMirror":
        """The model's mirror: this one without its errors."""
        return self

    def bench_optics(self, inst):
        """The optics of the bench when one bench's optics differ from the model ``inst``'s
        (a :class:`~wavefront_rl.optics.mismatch.BenchOptics`), else ``None``."""
        return None

    def bench_bank(self, inst):
        """The bank of benches' optics (a :class:`~wavefront_rl.optics.mismatch.BenchBank`)
        when the bench is drawn per episode from a bank, else ``None``."""
        return None

    # -- the command space -----------------------------------------------------------------------

    def screen_modes(self, params) -> int:
        """How many of the screens' first modes carry ``rms_nm``."""
        raise NotImplementedError

    def default_action_scale_nm(self, params) -> Optional[float]:
        """nm per action unit when ``action_scale_nm`` is ``None``; ``None``: the screens'
        largest per-mode bound (the paper's)."""
        return None

    def command_nm(self, action, params):
        """The mirror's command (nm) of an action (already clipped to [-1, 1])."""
        raise NotImplementedError

    def shape_nm(self, action, params):
        """The model's shape (nm) of an action: Zernike coefficients ``(..., n_modes)`` or a
        map ``(..., n_pupil, n_pupil)``."""
        raise NotImplementedError

    def applied_shape_nm(self, action, params, bench=None):
        """The bench's actual shape (nm) of an action (``bench``: a bank's bench index)."""
        raise NotImplementedError

    # -- residuals and images --------------------------------------------------------------------

    def residual_nm(self, aberration_nm, action, params, bench=None):
        """The residual (nm) of aberrations ``(..., n_modes)`` after ``action`` (clipped here)."""
        raise NotImplementedError

    def residual_rms_nm(self, aberration_nm, action, params, bench=None):
        """The residual's RMS ``(...)`` nm after ``action`` (clipped here)."""
        raise NotImplementedError

    def residual_wrapping(self, aberration_nm, action, params, bench=None) -> dict:
        """``{"rms_nm", "wrapped_rms_nm", "wrapped_fraction"}`` of the residual."""
        raise NotImplementedError

    def clean_images(self, aberration_nm, action, params):
        """Noise-free images ``(..., 2, M, M)`` (peak units) on the model's optics of the
        aberrations after ``action`` (already clipped)."""
        raise NotImplementedError

    # -- the best command ------------------------------------------------------------------------

    def perfect_action(self, aberration_nm, params):
        """The model's best action for aberrations ``(..., n_modes)`` (may exceed [-1, 1])."""
        raise NotImplementedError

    def bench_perfect_action(self, aberration_nm, params):
        """The best action on the bench's actual mirror (:attr:`has_fitting_limit` mirrors)."""
        raise self.refusal("bench_perfect_action")

    def fitting_limit_strehl(self, aberration_nm, params):
        """Noise-free Strehl ``(...)`` of :meth:`bench_perfect_action` on the bench."""
        raise self.refusal("fitting_limit_strehl")

    def model_limit_strehl(self, aberration_nm, params):
        """Noise-free Strehl ``(...)`` on the bench of :meth:`perfect_action`."""
        raise self.refusal("model_limit_strehl")

    def fitting_limit(self, aberration_nm, params) -> dict:
        """The fitting limit of one screen ``(n_modes,)`` nm (host, float64)."""
        raise self.refusal("fitting_limit")

    # -- refusals --------------------------------------------------------------------------------

    def refusal(self, what: str) -> ValueError:
        """The one-line error of a method that needs a fitting limit (an actuator mirror)."""
        return ValueError(f"{what} needs dm='gaussian' (an actuator mirror), got dm={self.kind!r}")

    def require_zernike_residual(self, what: str, instead: str, why: str = "") -> None:
        """One-line ``ValueError`` naming ``dm`` unless :attr:`zernike_residual`: for
        ``what``, a method that models the residual as Zernike coefficients (``why``, a
        clause ending in "; "); ``instead`` names what to use on this mirror."""
        require(self.zernike_residual, "dm", f"'zernike' for {what} ({why}with dm={self.kind!r} "
                f"use {instead})", self.kind)


class ZernikeMirror(DeformableMirror):
    """The paper's ideal corrector: the action ``d`` in [-1, 1]^n_actuators times the action
    scale is its shape on Zernike modes Noll 2 .. n_actuators+1 (zeros beyond), exactly. Its
    bench is ``mismatch`` (:attr:`errors`: a :class:`~wavefront_rl.optics.mismatch.Mismatch`,
    or a bank of them): the mirror's gains and cross-talk, applied to the action, and the
    optics' errors (:meth:`bench_optics`, :meth:`bench_bank`)."""

    kind = "zernike"
    fields = ("n_modes", "n_actuators", "mismatch")
    zernike_residual = True

    def __init__(self, n_modes: int, n_actuators: int, mismatch=None):
        self.n_modes, self.n_actuators, self.errors = n_modes, n_actuators, mismatch

    @classmethod
    def from_fields(cls, n_modes, n_actuators, mismatch) -> "ZernikeMirror":
        return cls(n_modes, n_actuators, mismatch)

    def nominal(self) -> "ZernikeMirror":
        return self if self.errors is None else mirror_for(self.kind, (self.n_modes, self.n_actuators, None))

    def bench_optics(self, inst):
        if not isinstance(self.errors, Mismatch):
            return None
        return make_bench_optics(inst, self.errors, self.n_actuators)

    def bench_bank(self, inst):
        if not isinstance(self.errors, tuple):
            return None
        return make_bench_bank(inst, self.errors, self.n_actuators)

    @classmethod
    def validate(cls, p, max_wavefront_nm: float) -> None:
        require(p.dm_errors is None, "dm_errors", "None with dm='zernike' (the Zernike mirror's "
                "errors are mismatch.dm_gain_rms and mismatch.dm_crosstalk_rms)", p.dm_errors)
        require(p.dm_n_controlled is None, "dm_n_controlled", "None with dm='zernike'",
                p.dm_n_controlled)
        require(p.dm_basis == "frequency", "dm_basis", "'frequency' (its default) with "
                "dm='zernike'", p.dm_basis)

    def screen_modes(self, params) -> int:
        return params.n_actuators

    def command_nm(self, action, params):
        """The shape's coefficients ``(..., n_actuators)`` nm of the controlled modes."""
        return jnp.asarray(action, jnp.float32) * jnp.float32(params.resolved_action_scale_nm)

    def shape_nm(self, action, params):
        dm = self.command_nm(action, params)
        pad = params.n_modes - params.n_actuators
        return jnp.pad(dm, [(0, 0)] * (dm.ndim - 1) + [(0, pad)])

    def applied_shape_nm(self, action, params, bench=None):
        """:meth:`shape_nm` through the bench's gain and cross-talk errors when it has them
        (:attr:`errors`; ``bench``: the bench's index when it is a bank)."""
        optics, bank = self.bench_optics(params.instrument), self.bench_bank(params.instrument)
        if optics is not None:
            action = bench_dm_command(optics, action)
        elif bank is not None:
            action = bank_dm_command(bank, _bench_index(bench), action)
        return self.shape_nm(action, params)

    def residual_nm(self, aberration_nm, action, params, bench=None):
        """``c + d`` ``(..., n_modes)`` nm, ``d`` the bench's shape of the clipped action."""
        return aberration_nm + self.applied_shape_nm(jnp.clip(action, -1.0, 1.0), params, bench)

    def residual_rms_nm(self, aberration_nm, action, params, bench=None):
        res = self.residual_nm(aberration_nm, action, params, bench)
        return jnp.sqrt(jnp.sum(res * res, axis=-1))

    def residual_wrapping(self, aberration_nm, action, params, bench=None) -> dict:
        return phase_wrapping(params.instrument, self.residual_nm(aberration_nm, action, params, bench))

    def clean_images(self, aberration_nm, action, params):
        return images_peak_units(params.instrument, aberration_nm + self.shape_nm(action, params))

    def perfect_action(self, aberration_nm, params):
        """Minus the controllable coefficients over the action scale."""
        return -jnp.asarray(aberration_nm)[..., : params.n_actuators] / params.resolved_action_scale_nm


def _bench_index(bench):
    if bench is None:
        raise ValueError("bench: a bank of benches (params.mismatch a tuple) needs the episode's "
                         "bench index (EnvState.bench)")
    return bench


# ------------------------------------------------------------------------------------------------
# The factory keyed by kind
# ------------------------------------------------------------------------------------------------

#: The mirror kinds by their ``EnvParams.dm`` name (:func:`register_mirror_kind` adds one).
MIRROR_KINDS: dict[str, type[DeformableMirror]] = {"zernike": ZernikeMirror}


def register_mirror_kind(cls: type[DeformableMirror]) -> type[DeformableMirror]:
    """Make ``cls`` the mirror of ``EnvParams(dm=cls.kind)`` (usable as a class decorator)."""
    MIRROR_KINDS[cls.kind] = cls
    mirror_for.cache_clear()
    return cls


def mirror_kind(kind) -> Optional[type[DeformableMirror]]:
    """The mirror class of ``EnvParams.dm = kind``, ``None`` for an unknown kind."""
    return MIRROR_KINDS.get(kind) if isinstance(kind, str) else None


def mirror_kinds() -> tuple[str, ...]:
    """The kinds ``EnvParams.dm`` accepts."""
    return tuple(MIRROR_KINDS)


@functools.lru_cache(maxsize=64)
def mirror_for(kind: str, values: tuple) -> DeformableMirror:
    """The cached mirror of ``kind`` made of its :attr:`~DeformableMirror.fields`' ``values``."""
    cls = MIRROR_KINDS[kind]
    return cls.from_fields(**dict(zip(cls.fields, values)))


def mirror_of(params) -> DeformableMirror:
    """The cached mirror of an environment record (``params.dm`` and its mirror's fields)."""
    cls = MIRROR_KINDS[params.dm]
    return mirror_for(params.dm, tuple(getattr(params, f) for f in cls.fields))


def nm_per_rad(params) -> float:
    """nm of wavefront per radian of phase at the record's wavelength."""
    return params.wavelength_nm / (2 * np.pi)


def pupil_rms(maps, params):
    """RMS ``(...)`` over the pupil, about the mean there, of maps ``(..., N, N)``."""
    a = jnp.asarray(params.instrument.aperture)
    n = a.sum()
    mean = jnp.sum(a * maps, axis=(-2, -1), keepdims=True) / n
    d = (maps - mean) * a
    return jnp.sqrt(jnp.sum(d * d, axis=(-2, -1)) / n)


__all__ = ["DeformableMirror", "ZernikeMirror", "MIRROR_KINDS", "register_mirror_kind",
           "mirror_kind", "mirror_kinds", "mirror_for", "mirror_of", "nm_per_rad", "pupil_rms"]
