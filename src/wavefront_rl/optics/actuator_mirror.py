"""The Gaussian-actuator mirror as a :class:`~wavefront_rl.optics.mirror.DeformableMirror`.

``EnvParams(dm="gaussian")``: ``dm_actuators_across`` squared actuators with Gaussian influence
functions (the physics: :mod:`wavefront_rl.optics.dm`). Three command spaces, one class: the
active actuators directly (``dm_n_controlled=None``, the action's range [-1, 1] being the
stroke), or the first ``dm_n_controlled`` mirror modes of ``dm_basis``: ``"frequency"`` (the
mirror's own modes by spatial frequency) or ``"zernike"`` (its Zernike fits). The command is
clipped to the stroke. The in-focus phase is the aberration's Zernike phase plus the mirror's
wavefront; residuals are maps over the pupil (nm, piston included, only the pupil's samples
mean anything), their RMS taken over the pupil, piston removed.

Its errors (``dm_errors``, a :class:`~wavefront_rl.optics.dm.MirrorErrors`) are the bench's:
:attr:`ActuatorMirror.actual` is the erroneous mirror carrying the model's modes, while the
action's mapping to commands, the modes, the active set and :meth:`perfect_action` stay the
model's (:attr:`ActuatorMirror.model`, :meth:`nominal`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax.numpy as jnp
import numpy as np

from .._checks import is_int, require
from . import dm as _dm
from .instrument import images_of_phase, strehl_from_images, wrapped_phase_stats
from .mirror import DeformableMirror, mirror_for, nm_per_rad, pupil_rms, register_mirror_kind

#: ``EnvParams`` field names of :func:`~wavefront_rl.optics.dm.check_geometry`'s arguments.
_GEOMETRY_NAMES = {"actuators_across": "dm_actuators_across", "coupling": "dm_coupling",
                   "stroke_nm": "dm_stroke_nm", "n_pupil": "n_pupil"}
#: The fields of the actuator mirror in ``EnvParams`` (unused by the Zernike mirror).
DM_FIELDS = ("dm_actuators_across", "dm_coupling", "dm_stroke_nm", "dm_n_controlled", "dm_basis")


@register_mirror_kind
class ActuatorMirror(DeformableMirror):
    """Gaussian actuators on the pupil (module docstring); build with :func:`mirror_for`
    (``EnvParams.mirror``). ``model``: the nominal :class:`~wavefront_rl.optics.dm.Mirror`
    (the controller's calibration); ``actual``: the bench's (``model`` itself without errors);
    ``n_controlled``: ``dm_n_controlled``; ``errors``: ``dm_errors``."""

    kind = "gaussian"
    fields = ("n_pupil", "n_modes", "dm_actuators_across", "dm_coupling", "dm_stroke_nm",
              "dm_n_controlled", "dm_basis", "dm_errors")
    config_fields = ("dm",) + DM_FIELDS
    derives_command_length = True
    has_fitting_limit = True

    def __init__(self, values: tuple, model: _dm.Mirror, n_controlled: Optional[int],
                 errors: Optional[_dm.MirrorErrors]):
        self._values, self.model, self.n_controlled, self.errors = values, model, n_controlled, errors

    @classmethod
    def from_fields(cls, n_pupil, n_modes, dm_actuators_across, dm_coupling, dm_stroke_nm,
                    dm_n_controlled, dm_basis, dm_errors) -> "ActuatorMirror":
        if dm_basis == "zernike":
            model = _dm.make_zernike_fit_mirror(n_pupil, dm_actuators_across, float(dm_coupling),
                                                float(dm_stroke_nm), n_modes)
        else:
            model = _dm.make_mirror(n_pupil, dm_actuators_across, float(dm_coupling),
                                    float(dm_stroke_nm))
        values = (n_pupil, n_modes, dm_actuators_across, dm_coupling, dm_stroke_nm,
                  dm_n_controlled, dm_basis, dm_errors)
        return cls(values, model, dm_n_controlled, dm_errors)

    @classmethod
    def command_length(cls, p) -> int:
        """Check the mirror's geometry; its active actuators, or ``dm_n_controlled``."""
        require(is_int(p.n_pupil) and 8 <= p.n_pupil <= 2048, "n_pupil",
                "an integer in [8, 2048]", p.n_pupil)
        _dm.check_geometry(p.n_pupil, p.dm_actuators_across, p.dm_coupling, p.dm_stroke_nm,
                           _GEOMETRY_NAMES)
        model = p.mirror.model
        _dm.check_n_controlled(p.dm_n_controlled, model, "dm_n_controlled")
        length = model.n_active if p.dm_n_controlled is None else p.dm_n_controlled
        default = next(f.default for f in dataclasses.fields(p) if f.name == "n_actuators")
        require(p.n_actuators in (length, default), "n_actuators",
                f"the mirror's command length {length} with dm='gaussian' (its active actuators, "
                f"or dm_n_controlled), or left at its default", p.n_actuators)
        return length

    @classmethod
    def validate(cls, p, max_wavefront_nm: float) -> None:
        require(p.dm_basis in _dm.MODE_BASES, "dm_basis", f"one of {_dm.MODE_BASES}", p.dm_basis)
        require(p.dm_basis == "frequency" or p.dm_n_controlled is not None, "dm_n_controlled",
                f"an integer (the modes commanded) with dm_basis={p.dm_basis!r}", p.dm_n_controlled)
        require(p.dm_stroke_nm <= max_wavefront_nm, "dm_stroke_nm",
                f"a number in (0, {max_wavefront_nm / p.wavelength_nm:g} wavelengths = "
                f"{max_wavefront_nm:g}] (nm)", p.dm_stroke_nm)
        # the mirror controls the halo out to N/2 lambda/D: the detector must see that far each side
        need = p.pixels_per_lambda_over_d * p.dm_actuators_across
        require(p.detector_pixels >= need - 1e-9, "detector_pixels",
                f"at least pixels_per_lambda_over_d x dm_actuators_across = {need:g} with "
                f"dm='gaussian' (the control radius N/2 lambda/D on each side of the axis)",
                p.detector_pixels)
        require(p.mismatch is None, "mismatch", "None with dm='gaussian' (the actuator mirror's "
                "bench errors are dm_errors)", p.mismatch)
        if p.dm_errors is not None:
            e, n_active = p.dm_errors, p.mirror.model.n_active
            for name, idx in (("dead", e.dead), ("stuck", tuple(s[0] for s in e.stuck))):
                bad = [k for k in idx if k >= n_active]
                require(not bad, f"dm_errors.{name}", f"indices among the {n_active} active "
                        f"actuators of this mirror, in [0, {n_active})", bad[0] if bad else None)
            require(len(set(e.dead) | {s[0] for s in e.stuck}) < n_active, "dm_errors.dead",
                    f"indices leaving at least one of the {n_active} active actuators live (dead "
                    "and stuck together)", e.dead)
            bad = [s for s in e.stuck if abs(s[1]) > p.dm_stroke_nm]
            require(not bad, "dm_errors.stuck", f"(index, value_nm) pairs with |value_nm| <= "
                    f"dm_stroke_nm = {p.dm_stroke_nm:g}", bad[0] if bad else None)

    # -- the bench: the model plus errors (the optics are the model's) ---------------------------

    @property
    def is_nominal(self) -> bool:
        return self.errors is None or self.errors.is_nominal

    @functools.cached_property
    def actual(self) -> _dm.Mirror:
        """The bench's mirror: :attr:`model` itself when nominal, else the mirror of
        :func:`~wavefront_rl.optics.dm.make_mirror` with the errors (its influence functions,
        gains, stuck actuators' wavefront) carrying the model's modes (either basis)."""
        return self.model if self.is_nominal else _with_errors(self.model, self.errors)

    def nominal(self) -> "ActuatorMirror":
        if self.errors is None:
            return self
        return mirror_for(self.kind, self._values[:-1] + (None,))

    # -- the command space -----------------------------------------------------------------------

    def screen_modes(self, params) -> int:
        """All ``n_modes``: no Zernike mode is the actuator mirror's "correctable part"."""
        return params.n_modes

    def default_action_scale_nm(self, params) -> Optional[float]:
        """On actuators the stroke (the action's range is the stroke); on modes ``None``."""
        return float(self.model.stroke_nm) if self.n_controlled is None else None

    def command_nm(self, action, params):
        """The actuators' commands ``(..., n_active)`` nm of an action ``(..., n_actuators)``
        (clip it to [-1, 1] first): action times the action scale, through the mirror modes'
        commands with ``dm_n_controlled``, clipped to the stroke."""
        x = jnp.asarray(action, jnp.float32) * jnp.float32(params.resolved_action_scale_nm)
        if self.n_controlled is not None:
            x = _dm.modes_to_command(self.model, x)
        return _dm.clip_to_stroke(self.model, x)

    def shape_nm(self, action, params):
        """The model's wavefront map ``(..., n_pupil, n_pupil)`` nm of an action."""
        return _dm.mirror_wavefront_nm(self.model, self.command_nm(action, params))

    def applied_shape_nm(self, action, params, bench=None):
        """The bench's (:attr:`actual`) wavefront map of the model's command, stuck actuators
        included; not masked by the pupil."""
        return _dm.mirror_wavefront_nm(self.actual, self.command_nm(action, params))

    def phase_rad(self, aberration_nm, action, params):
        """In-focus pupil phase ``(..., N, N)`` rad: the aberration's Zernike phase plus the
        bench's mirror's for the model's command of ``action``."""
        optics = _dm.make_mirror_optics(params.instrument, self.actual)
        return _dm.mirror_phase(optics, aberration_nm, self.command_nm(action, params))

    # -- residuals and images --------------------------------------------------------------------

    def residual_nm(self, aberration_nm, action, params, bench=None):
        """The residual map ``(..., n_pupil, n_pupil)`` nm (piston included)."""
        clipped = jnp.clip(action, -1.0, 1.0)
        return self.phase_rad(aberration_nm, clipped, params) * nm_per_rad(params)

    def residual_rms_nm(self, aberration_nm, action, params, bench=None):
        """The RMS of the residual map over the pupil, piston removed."""
        return pupil_rms(self.residual_nm(aberration_nm, action, params), params)

    def residual_wrapping(self, aberration_nm, action, params, bench=None) -> dict:
        s = wrapped_phase_stats(self.phase_rad(aberration_nm, jnp.clip(action, -1.0, 1.0), params),
                                params.instrument.aperture)
        k = nm_per_rad(params)
        return {"rms_nm": s["rms_rad"] * k, "wrapped_rms_nm": s["wrapped_rms_rad"] * k,
                "wrapped_fraction": s["wrapped_fraction"]}

    def clean_images(self, aberration_nm, action, params):
        return images_of_phase(params.instrument, self.phase_rad(aberration_nm, action, params))

    # -- the best command ------------------------------------------------------------------------

    def perfect_action(self, aberration_nm, params):
        """The model's fitting-limit action: on actuators the least squares over the pupil
        within the stroke and [-1, 1] (:func:`~wavefront_rl.optics.dm.box_least_squares`);
        on mirror modes the aberration's coefficients on them (may exceed [-1, 1])."""
        return _least_squares_action(aberration_nm, params, self.model, self.n_controlled, True)

    def bench_perfect_action(self, aberration_nm, params):
        """The least squares over the pupil of the bench's mirror (:attr:`actual`: its
        influence functions and gains, dead actuators flat, the stuck ones' wavefront
        included), within the stroke and [-1, 1] on actuators; on mirror modes over the
        commands of the first ``n_controlled`` model modes (may exceed [-1, 1]). The action
        still goes through the model's mapping. :meth:`perfect_action` when nominal."""
        if self.actual is self.model:
            return self.perfect_action(aberration_nm, params)
        return _least_squares_action(aberration_nm, params, self.actual, self.n_controlled, False)

    def fitting_limit_strehl(self, aberration_nm, params):
        """The noise-free Strehl ``(...)`` of :meth:`bench_perfect_action` (clipped) on the
        bench, read under ``params.strehl_definition``."""
        return self._strehl_of(aberration_nm, self.bench_perfect_action(aberration_nm, params), params)

    def model_limit_strehl(self, aberration_nm, params):
        """The noise-free Strehl ``(...)`` on the bench of :meth:`perfect_action` (clipped)."""
        return self._strehl_of(aberration_nm, self.perfect_action(aberration_nm, params), params)

    def _strehl_of(self, aberration_nm, action, params):
        action = jnp.clip(action, -1.0, 1.0)
        clean = images_of_phase(params.instrument, self.phase_rad(aberration_nm, action, params))
        return strehl_from_images(clean, params.strehl_definition)

    def fitting_limit(self, aberration_nm, params) -> dict:
        """:func:`wavefront_rl.optics.dm.fitting_limit` of the screen's Zernike wavefront
        ``(n_modes,)`` nm (validated by the caller) on :attr:`actual`, on the controlled space,
        plus ``action``: that command in action units (before the clip to [-1, 1])."""
        c = np.asarray(aberration_nm, np.float64)
        wavefront = c @ (params.instrument.basis_rad_per_nm.astype(np.float64) * nm_per_rad(params))
        fit = _dm.fitting_limit(self.actual, wavefront, params.wavelength_nm, self.n_controlled)
        command = fit["command_nm"] if self.n_controlled is None else fit["modal_nm"]
        fit["action"] = command / params.resolved_action_scale_nm
        return fit


@functools.lru_cache(maxsize=32)
def _with_errors(nominal: _dm.Mirror, errors: _dm.MirrorErrors) -> _dm.Mirror:
    """The erroneous mirror with the nominal one's modes (see :attr:`ActuatorMirror.actual`)."""
    actual = _dm.make_mirror(nominal.n_pupil, nominal.actuators_across, nominal.coupling,
                             nominal.stroke_nm, errors)
    return dataclasses.replace(actual, mode_to_command=nominal.mode_to_command,
                               modes=nominal.modes, mode_frequency=nominal.mode_frequency)


@functools.lru_cache(maxsize=32)
def _modal_fit(inst, mirror: _dm.Mirror, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(matrix (k, n_modes), offset (k,))`` float32: the least-squares coefficients (nm) of
    the first ``k`` nominal modes' commands on ``mirror`` (with errors) for a Zernike
    aberration ``c`` nm, ``matrix @ c + offset`` (pseudo-inverse: a dead actuator can leave
    the modes' responses dependent)."""
    optics = _dm.make_mirror_optics(inst, mirror)
    v = mirror.mode_to_command[:, :k]
    h = v.T @ optics.gram.astype(np.float64) @ v
    pinv = np.linalg.pinv(h, rcond=1e-10, hermitian=True)
    matrix = -pinv @ v.T @ optics.zernike_coupling.astype(np.float64)
    offset = -pinv @ v.T @ optics.offset_coupling.astype(np.float64)
    return matrix.astype(np.float32), offset.astype(np.float32)


def _least_squares_action(aberration_nm, params, mirror: _dm.Mirror, n_controlled, nominal: bool):
    """The least-squares action on ``mirror``: the model's (``nominal``) or the bench's."""
    optics = _dm.make_mirror_optics(params.instrument, mirror)
    c = jnp.asarray(aberration_nm, jnp.float32)
    s = jnp.float32(params.resolved_action_scale_nm)
    if n_controlled is not None:
        if nominal:
            return -(c @ jnp.asarray(optics.modal_projection[: n_controlled]).T) / s
        matrix, offset = _modal_fit(params.instrument, mirror, n_controlled)
        return (c @ jnp.asarray(matrix).T + jnp.asarray(offset)) / s
    box = jnp.minimum(1.0, jnp.float32(mirror.stroke_nm) / s)  # the action's range, the stroke
    u = c @ jnp.asarray(optics.unconstrained).T / s
    h = jnp.asarray(optics.gram) * (s * s)
    b = (c @ jnp.asarray(optics.zernike_coupling).T) * s
    if not nominal and np.any(optics.offset_coupling):  # the stuck actuators' wavefront
        u = u + jnp.asarray(optics.offset_unconstrained) / s
        b = b + jnp.asarray(optics.offset_coupling) * s
    # the unconstrained solution is exact when no screen's command reaches the bound
    return _dm.box_least_squares(h, b, box, jnp.clip(u, -box, box),
                                 lipschitz=optics.gram_norm * s * s,
                                 needed=jnp.any(jnp.abs(u) > box))


__all__ = ["ActuatorMirror", "DM_FIELDS"]
