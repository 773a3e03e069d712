"""A deformable mirror on an actuator basis: Gaussian influence functions over the pupil.

Geometry and conventions (pinned against HCIPy 0.7.1 by ``tests/test_dm.py``):

* **Pupil**: the model's grid (:mod:`wavefront_rl.optics.mft`): ``n_pupil`` samples across the
  diameter D, sample ``n`` at ``x_n = (n - (n_pupil - 1) / 2) / n_pupil`` D, x the last array
  axis; the pupil is ``r <= D / 2``. Lengths below are in pupil diameters unless named otherwise.
* **Actuators**: ``N`` (``actuators_across``) on a square grid of pitch ``p = D / N``, actuator
  ``(i, j)`` at ``x = (j - (N - 1) / 2) p``, ``y = (i - (N - 1) / 2) p``, numbered row-major
  (``k = i N + j``, x fastest): the outer actuators of a row sit half a pitch inside the pupil
  edge. This is HCIPy's ``make_actuator_positions(N, D / N)``, the grid of
  ``make_gaussian_influence_functions(pupil_grid, N, D / N)``.
* **Active actuators**: those that see the pupil, whose centre lies within half a pitch of it,
  ``|x_k| <= D / 2 + p / 2`` (:data:`ACTIVE_MARGIN_PITCH`): about ``pi (N + 1)^2 / 4`` of the
  ``N^2`` (60 of 64 at N = 8, 124 of 144 at N = 12, 484 of 576 at N = 24); the others are held
  at zero and are not part of the command. Commands,
  gains and dead or stuck actuators are numbered among the active ones, in grid order.
* **Influence function** of actuator ``k``: ``g(r) - g(r_c)`` within ``r <= r_c``, 0 beyond,
  with ``g(r) = exp(-r^2 / (2 sigma^2))``, ``r`` the distance to its centre,
  ``sigma = p / sqrt(-2 ln c)`` so that ``g(p) = c``, the cross-talk ``coupling`` at the nearest
  actuator, and ``r_c = 3 p`` (HCIPy's truncation; ``g(r_c) = c^9``, 3.8e-8 at c = 0.15).
* **Units**: a command is in nm of *wavefront* (optical path): a command ``a_k`` adds
  ``a_k f_k(x)`` nm to the pupil's wavefront, like a Zernike coefficient of the ideal mirror.
  The mirror's surface moves half of that (a reflection doubles it: HCIPy's
  ``DeformableMirror.opd = 2 * surface``, ``actuators`` in metres of surface). The stroke
  ``stroke_nm`` bounds every actuator's command, ``|a_k| <= stroke_nm``, in the same units
  (twice the mechanical surface stroke).

Mirror modes (:attr:`Mirror.modes`): the mirror's surfaces that are orthonormal over the pupil
with their piston removed (``(1/n) sum over the pupil of m_k m_l = delta_kl``, ``n`` the pupil's
samples), ordered by spatial frequency. Method: with ``F`` the piston-removed influence
functions over the pupil and ``G`` their analytic gradients, solve the generalised eigenproblem
``(G G^T) v = mu (F F^T) v``: among the mirror's surfaces, the ones that diagonalise the mean
squared gradient ``<|grad m|^2>`` at unit RMS, in increasing order. A sinusoid of ``f``
cycles per D has ``<|grad m|^2> / <m^2> = (2 pi f)^2``, so ``sqrt(mu) / (2 pi)``
(:attr:`Mirror.mode_frequency`) is each mode's RMS spatial frequency, in cycles per D, and the
order is by that frequency: tip and tilt first (0.71 cycles per D at N = 8; a perfect tip has
0.64), then the astigmatisms and defocus, up to waffle-like patterns (6.9 cycles per D at
N = 8: beyond the control radius ``N / 2``, their gradient being steepest between actuators).
A phase with an ``f^-2`` spectrum has the Laplacian as its precision operator (on an unbounded
domain), so these modes are akin to its Karhunen-Loeve modes within the mirror's space (the
"KL-like" modes benches control). Degenerate pairs (x and y versions of one pattern, which the
square grid makes exactly degenerate) are split by their parity under ``x -> -x``, then
``y -> -y``, and each mode's sign is fixed by its last large sample (row-major) being
positive, so that the modes are the same on every machine.

Errors a real mirror has (:class:`MirrorErrors`): per-actuator gain errors, dead actuators
(no response, flat), stuck actuators (no response, frozen at a value), and misregistration of
the mirror on the pupil (shift, rotation, magnification). They are applied by rebuilding the
influence functions; the active set and the modes stay those of the nominal mirror (the
controller's calibration), so that a command means the same on both. The environment's
``EnvParams(dm_errors=...)`` puts such a mirror on the bench while the controller keeps the
nominal one.

The fitting limit (:func:`fitting_limit`): the best shape the mirror can make for a wavefront
within its stroke, least squares over the pupil with piston free, its residual RMS and Strehl
ratio (``|<exp(i phi)>|^2``). :func:`box_least_squares` solves the same problem in JAX.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_int, is_real, require, to_python_scalars
from .instrument import circular_aperture, pupil_polar
from .zernike import zernike_basis
from .mft import pupil_coordinates

#: Cross-talk at the nearest actuator of HCIPy's Gaussian influence functions
#: ("representative for Boston Micromachines DMs").
DEFAULT_COUPLING = 0.15
#: Default stroke, nm of wavefront per actuator (0.5 um of surface, less than the 1.5 um and
#: more of MEMS mirrors): the least-squares commands of 99 % of 125 nm RMS screens fit within
#: it on 8 x 8 and 12 x 12 actuators (``docs/actuator_dm.md``).
DEFAULT_STROKE_NM = 1000.0
#: Truncation radius of an influence function, in actuator pitches (HCIPy's ``cutoff``).
CUTOFF_PITCHES = 3.0
#: Fewest pupil samples per actuator pitch, ``n_pupil / actuators_across``. With fewer, the
#: least-squares fit of the mirror fits the pupil's *samples* rather than the wavefront between
#: them (at one sample per pitch in each direction it fits a 21-mode screen exactly at every
#: sample): against 16 samples per pitch, the fitting limit's residual RMS of 21-mode screens
#: is off by 31-39 % at 1.5 samples per pitch, 16-20 % at 2 and 2.5-3 % at 2.5, the size of
#: the changes that the pupil's own pixelisation brings (1.5-10 % at 3 and 4; 8 x 8 and
#: 12 x 12 actuators, ``scripts/actuator_dm_checks.py``). Aliasing of the images is no tighter
#: constraint: the focal plane repeats every ``n_pupil`` lambda/D, so the controlled halo
#: (``N / 2`` lambda/D) folds onto the detector (``detector_pixels >= q N``) only below about one
#: sample per pitch.
MIN_SAMPLES_PER_PITCH = 2.5
#: An actuator is active (it *sees the pupil*) when its centre lies within this many pitches of
#: the pupil, ``|x_k| <= D / 2 + 0.5 p``: the pupil's edge then falls inside the central lobe of
#: its influence function (half maximum at 0.60 pitch for 15 % cross-talk; at least ``c^(1/4)``
#: = 0.62 at the edge). Actuators beyond reach the pupil only with their tails and the least
#: squares fit drives them to huge commands for little gain; actuators just outside are what
#: holds the pupil's edge (``docs/actuator_dm.md``: the fitting error of 21-mode screens on
#: 12 x 12 actuators is 21 nm with them, 33 nm with the centres inside the pupil only).
ACTIVE_MARGIN_PITCH = 0.5
#: Largest misregistration accepted: shift in pitches, rotation in degrees, relative
#: magnification; and the largest gain error RMS.
MAX_SHIFT_PITCH = 2.0
MAX_ROTATION_DEG = 45.0
MAX_MAGNIFICATION = 0.2
MAX_GAIN_RMS = 0.5


def gaussian_sigma(coupling: float) -> float:
    """Standard deviation of the Gaussian influence function, in actuator pitches, whose value
    at one pitch is ``coupling`` (in (0, 1)): ``1 / sqrt(-2 ln coupling)`` (0.513 at 0.15)."""
    return 1.0 / np.sqrt(-2.0 * np.log(coupling))


def actuator_positions(actuators_across: int) -> np.ndarray:
    """Nominal actuator centres ``(N^2, 2)`` as ``(x, y)`` in pupil diameters, row-major (x
    fastest), pitch ``1 / N``: ``x = (j - (N - 1) / 2) / N``, ``y = (i - (N - 1) / 2) / N``."""
    n = actuators_across
    c = (np.arange(n) - (n - 1) / 2) / n
    xx, yy = np.meshgrid(c, c)
    return np.stack([xx.ravel(), yy.ravel()], axis=-1)


def active_actuators(actuators_across: int) -> np.ndarray:
    """``(N^2,)`` bool: the actuators that see the pupil, those whose centre lies within
    :data:`ACTIVE_MARGIN_PITCH` pitch of it, ``|x_k| <= D / 2 + p / 2``."""
    p = actuator_positions(actuators_across)
    reach = 0.5 + ACTIVE_MARGIN_PITCH / actuators_across
    return np.hypot(p[:, 0], p[:, 1]) <= reach + 1e-12


def check_geometry(n_pupil: int, actuators_across: int, coupling: float, stroke_nm: float,
                   names: Optional[dict] = None) -> None:
    """One-line ``ValueError`` naming the first bad mirror parameter and its allowed range.

    ``names`` maps ``"actuators_across"``, ``"coupling"``, ``"stroke_nm"`` and ``"n_pupil"`` to
    the names the caller knows them by (``EnvParams``: ``dm_actuators_across`` ...).
    """
    nm = {"actuators_across": "actuators_across", "coupling": "coupling",
          "stroke_nm": "stroke_nm", "n_pupil": "n_pupil", **(names or {})}
    require(is_int(actuators_across) and actuators_across >= 2, nm["actuators_across"],
            "an integer >= 2 (actuators across the pupil)", actuators_across)
    require(is_real(coupling) and 0 < coupling < 1, nm["coupling"],
            "a number in (0, 1) (influence at the nearest actuator)", coupling)
    require(is_real(stroke_nm) and stroke_nm > 0, nm["stroke_nm"],
            "a finite number > 0 (nm of wavefront per actuator)", stroke_nm)
    need = int(np.ceil(MIN_SAMPLES_PER_PITCH * actuators_across))
    require(is_int(n_pupil) and n_pupil >= need, nm["n_pupil"],
            f"an integer >= {MIN_SAMPLES_PER_PITCH:g} samples per actuator pitch x "
            f"{actuators_across} actuators = {need}", n_pupil)


# ------------------------------------------------------------------------------------------------
# Errors of a real mirror
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MirrorErrors:
    """How a real mirror differs from its model (every default: no difference).

    Parameters
    ----------
    gain_rms : float
        RMS of the per-actuator gain errors ``g_k ~ N(0, gain_rms^2)`` (seeded): actuator ``k``
        moves ``(1 + g_k)`` times its command. In [0, 0.5].
    dead : tuple of int
        Active actuators (indices among the active ones, grid order) that do not respond and
        stay flat: they contribute nothing.
    stuck : tuple of (int, float)
        ``(index, value_nm)``: active actuators that do not respond and stay at ``value_nm``
        (nm of wavefront, within the stroke), whatever the command.
    shift_pitch : (float, float)
        ``(dx, dy)``: the mirror's image on the pupil is shifted by this many actuator pitches
        (x along the last array axis), each in [-2, 2].
    rotation_deg : float
        Rotation of the mirror's image about the pupil centre, degrees, counter-clockwise
        from +x towards +y (HCIPy's ``z_tilt``), in [-45, 45].
    magnification : float
        Relative scale error ``m`` of the mirror's image about the pupil centre (the pitch and
        the influence functions' width become ``(1 + m)`` times nominal), in [-0.2, 0.2].
    seed : int
        Seed of the gain errors, in [0, 2**31).

    Notes
    -----
    The misregistered mirror's surface is the nominal one moved: ``s'(x) = s(T^-1 x)`` with
    ``T x = (1 + m) R(rotation) x + shift``.
    """

    gain_rms: float = 0.0
    dead: tuple[int, ...] = ()
    stuck: tuple[tuple[int, float], ...] = ()
    shift_pitch: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    magnification: float = 0.0
    seed: int = 0

    def __post_init__(self):
        # lists (as read from TOML) become tuples, so that the record hashes
        object.__setattr__(self, "dead", tuple(self.dead))
        object.__setattr__(self, "stuck", tuple(tuple(s) for s in self.stuck))
        object.__setattr__(self, "shift_pitch", tuple(self.shift_pitch))
        to_python_scalars(self)
        item = lambda v: v.item() if isinstance(v, np.generic) else v
        object.__setattr__(self, "dead", tuple(item(v) for v in self.dead))
        object.__setattr__(self, "stuck", tuple(tuple(item(v) for v in s) for s in self.stuck))
        _validate_errors(self)

    def replace(self, **changes) -> "MirrorErrors":
        return dataclasses.replace(self, **changes)

    @property
    def misregistered(self) -> bool:
        """Whether the mirror's image on the pupil is moved (shift, rotation or magnification)."""
        return self.shift_pitch != (0.0, 0.0) or self.rotation_deg != 0 or self.magnification != 0

    @property
    def is_nominal(self) -> bool:
        """Whether these errors leave the mirror nominal: no gain error, no dead or stuck
        actuator, no misregistration (the ``seed`` alone changes nothing)."""
        return self.gain_rms == 0 and not self.dead and not self.stuck and not self.misregistered

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


def _validate_errors(e: MirrorErrors) -> None:
    require(is_real(e.gain_rms) and 0 <= e.gain_rms <= MAX_GAIN_RMS, "gain_rms",
            f"a number in [0, {MAX_GAIN_RMS}]", e.gain_rms)
    require(all(is_int(k) and k >= 0 for k in e.dead), "dead",
            "a tuple of actuator indices >= 0 (among the active actuators)", e.dead)
    require(all(len(s) == 2 and is_int(s[0]) and s[0] >= 0 and is_real(s[1]) for s in e.stuck),
            "stuck", "a tuple of (actuator index >= 0, value nm) pairs", e.stuck)
    stuck_idx = [s[0] for s in e.stuck]
    require(len(set(e.dead)) == len(e.dead) and len(set(stuck_idx)) == len(stuck_idx)
            and not set(e.dead) & set(stuck_idx), "dead",
            "distinct actuators, none of them also stuck", (e.dead, e.stuck))
    require(len(e.shift_pitch) == 2 and all(is_real(v) and abs(v) <= MAX_SHIFT_PITCH
                                            for v in e.shift_pitch),
            "shift_pitch", f"a pair (dx, dy) of pitches, each in [-{MAX_SHIFT_PITCH:g}, "
            f"{MAX_SHIFT_PITCH:g}]", e.shift_pitch)
    require(is_real(e.rotation_deg) and abs(e.rotation_deg) <= MAX_ROTATION_DEG, "rotation_deg",
            f"a number in [-{MAX_ROTATION_DEG:g}, {MAX_ROTATION_DEG:g}] (degrees)", e.rotation_deg)
    require(is_real(e.magnification) and abs(e.magnification) <= MAX_MAGNIFICATION,
            "magnification", f"a relative error in [-{MAX_MAGNIFICATION}, {MAX_MAGNIFICATION}]",
            e.magnification)
    require(is_int(e.seed) and 0 <= e.seed < 2**31, "seed", "an integer in [0, 2**31)", e.seed)


# ------------------------------------------------------------------------------------------------
# Influence functions
# ------------------------------------------------------------------------------------------------


def pupil_grid_xy(n_pupil: int) -> tuple[np.ndarray, np.ndarray]:
    """Pupil sample coordinates ``(x, y)``, each ``(n_pupil^2,)`` in pupil diameters, row-major."""
    c = pupil_coordinates(n_pupil)
    xx, yy = np.meshgrid(c, c)
    return xx.ravel(), yy.ravel()


def gaussian_influence(n_pupil: int, actuators_across: int, coupling: float = DEFAULT_COUPLING,
                       shift_pitch=(0.0, 0.0), rotation_deg: float = 0.0,
                       magnification: float = 0.0, with_gradient: bool = False):
    """Influence functions of every actuator of the grid on the pupil grid.

    Parameters
    ----------
    n_pupil : int
        Pupil samples across the diameter.
    actuators_across : int
        N, actuators across the pupil (pitch ``D / N``).
    coupling : float
        Influence at the nearest actuator, in (0, 1).
    shift_pitch, rotation_deg, magnification
        Misregistration (see :class:`MirrorErrors`); zero: the nominal mirror.
    with_gradient : bool
        Also return the analytic gradient.

    Returns
    -------
    influence : ndarray ``(N^2, n_pupil^2)`` float64
        Wavefront per unit command (unitless: nm per nm), on the whole grid (not masked by the
        pupil), actuators and samples row-major.
    gradient : ndarray ``(2, N^2, n_pupil^2)`` float64, only with ``with_gradient``
        ``d/dx`` and ``d/dy`` of each influence function, per pupil diameter.
    """
    x, y = pupil_grid_xy(n_pupil)
    # the mirror's coordinates of each pupil sample: T^-1 x = R(-theta) (x - s) / (1 + m)
    pitch = 1.0 / actuators_across
    sx, sy = shift_pitch[0] * pitch, shift_pitch[1] * pitch
    t = np.deg2rad(rotation_deg)
    scale = 1.0 + magnification
    u = (np.cos(t) * (x - sx) + np.sin(t) * (y - sy)) / scale
    v = (-np.sin(t) * (x - sx) + np.cos(t) * (y - sy)) / scale
    centres = actuator_positions(actuators_across)
    sigma = gaussian_sigma(coupling) * pitch
    du = u[None, :] - centres[:, 0:1]
    dv = v[None, :] - centres[:, 1:2]
    r2 = du * du + dv * dv
    cut2 = (CUTOFF_PITCHES * pitch) ** 2
    inside = r2 <= cut2
    g = np.exp(-0.5 * r2 / sigma**2)
    influence = np.where(inside, g - np.exp(-0.5 * cut2 / sigma**2), 0.0)
    if not with_gradient:
        return influence
    # d g / d(u, v) = -(du, dv) / sigma^2 g; back to pupil coordinates through T^-1
    gu = np.where(inside, -du / sigma**2 * g, 0.0) / scale
    gv = np.where(inside, -dv / sigma**2 * g, 0.0) / scale
    gx = np.cos(t) * gu - np.sin(t) * gv
    gy = np.sin(t) * gu + np.cos(t) * gv
    return influence, np.stack([gx, gy])


# ------------------------------------------------------------------------------------------------
# The mirror, precomputed
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Mirror:
    """A deformable mirror on the pupil grid, precomputed (build with :func:`make_mirror`).

    Attributes
    ----------
    n_pupil, actuators_across, coupling, stroke_nm, errors
        The configuration it was built from (``errors``: a :class:`MirrorErrors` or ``None``).
    pitch : float
        Actuator pitch, pupil diameters (``1 / actuators_across``).
    sigma : float
        Width of the influence functions, pupil diameters (nominal).
    positions : ndarray ``(N^2, 2)``
        Nominal ``(x, y)`` of every actuator of the grid, pupil diameters.
    active : ndarray ``(N^2,)`` bool
        The active actuators (centre inside the pupil).
    n_active : int
        Their number: the length of an actuator command.
    aperture : ndarray ``(n_pupil, n_pupil)`` float64
        The pupil (1 inside ``r <= D / 2``).
    influence : ndarray ``(n_active, n_pupil^2)`` float64
        The *actual* mirror's wavefront per nm of command of each active actuator, nm per nm,
        on the whole grid (errors applied: misregistration, gains, 0 for dead and stuck ones).
    offset_nm : ndarray ``(n_pupil^2,)`` float64
        The wavefront of the stuck actuators, nm, whatever the command (zeros if none).
    gains : ndarray ``(n_active,)`` float64
        The actual per-actuator gains (1 nominal; 0 for dead and stuck actuators).
    mode_to_command : ndarray ``(n_active, n_active)`` float64
        Column ``k``: the actuator commands (nm) of 1 nm RMS of mirror mode ``k`` (nominal).
    modes : ndarray ``(n_active, n_pupil^2)`` float64
        The nominal mirror modes over the pupil, piston removed, unit RMS over the pupil,
        zero outside it, ordered by spatial frequency (module docstring).
    mode_frequency : ndarray ``(n_active,)`` float64
        Each mode's RMS spatial frequency ``sqrt(<|grad m|^2>) / (2 pi)``, cycles per D.
    """

    n_pupil: int
    actuators_across: int
    coupling: float
    stroke_nm: float
    errors: Optional[MirrorErrors]
    pitch: float
    sigma: float
    positions: np.ndarray
    active: np.ndarray
    n_active: int
    aperture: np.ndarray
    influence: np.ndarray
    offset_nm: np.ndarray
    gains: np.ndarray
    mode_to_command: np.ndarray
    modes: np.ndarray
    mode_frequency: np.ndarray

    @property
    def pupil(self) -> np.ndarray:
        """``(n_pupil^2,)`` bool: the pupil's samples."""
        return self.aperture.ravel() > 0


def _piston_removed(maps: np.ndarray, pupil: np.ndarray) -> np.ndarray:
    """``maps (..., n)`` restricted to the pupil samples, minus their mean there."""
    m = maps[..., pupil]
    return m - m.mean(axis=-1, keepdims=True)


def _mirror_modes(influence, gradient, pupil, aperture_shape):
    """``(mode_to_command, modes, frequency)`` of nominal influence functions (module docstring)."""
    f = _piston_removed(influence, pupil)
    n = f.shape[1]
    grad = gradient[:, :, pupil]
    b = f @ f.T / n  # Gram matrix over the pupil (piston removed)
    a = (grad[0] @ grad[0].T + grad[1] @ grad[1].T) / n  # mean squared gradient
    lam, u = np.linalg.eigh(b)
    if lam.min() <= 1e-12 * lam.max():
        raise ValueError("the influence functions are linearly dependent over the pupil "
                         f"(Gram eigenvalue {lam.min():.3g}); raise n_pupil")
    w = u / np.sqrt(lam)
    mu, q = np.linalg.eigh(w.T @ a @ w)
    v = w @ q  # v^T b v = identity: unit-RMS, orthonormal surfaces
    modes = v.T @ f
    v, modes = _split_degenerate(v, modes, mu, pupil, aperture_shape)
    # sign: the last sample (row-major) above half the mode's largest magnitude is positive,
    # so that the tip-like mode rises towards +x and the tilt-like one towards +y
    for k in range(modes.shape[0]):
        big = np.flatnonzero(np.abs(modes[k]) > 0.5 * np.abs(modes[k]).max())[-1]
        if modes[k, big] < 0:
            modes[k], v[:, k] = -modes[k], -v[:, k]
    full = np.zeros((modes.shape[0], pupil.size))
    full[:, pupil] = modes
    return v, full, np.sqrt(np.maximum(mu, 0.0)) / (2 * np.pi)


def _split_degenerate(v, modes, mu, pupil, shape, rtol=1e-7):
    """Within groups of (numerically) equal ``mu``, rotate the modes to diagonalise their parity
    under ``x -> -x``, then ``y -> -y`` (the pupil and the actuator grid are symmetric under
    both): a basis of each group that no eigensolver's choice changes."""
    where = -np.ones(pupil.size, int)
    where[pupil] = np.arange(pupil.sum())
    grid = np.arange(pupil.size).reshape(shape)
    # modes[:, perm] is each mode reflected, on the pupil's samples
    perms = [where[np.flip(grid, axis).ravel()][pupil] for axis in (1, 0)]
    n = modes.shape[1]
    groups, k = [], 0
    while k < len(mu):
        end = k + 1
        while end < len(mu) and abs(mu[end] - mu[k]) <= rtol * abs(mu[k]):
            end += 1
        groups.append(np.arange(k, end))
        k = end
    for perm in perms:
        split = []
        for g in groups:
            if len(g) == 1:
                split.append(g)
                continue
            m = modes[g]
            parity = m @ m[:, perm].T / n
            p, r = np.linalg.eigh((parity + parity.T) / 2)
            modes[g] = r.T @ m
            v[:, g] = v[:, g] @ r
            start = 0
            for i in range(1, len(g) + 1):
                if i == len(g) or abs(p[i] - p[start]) > 1e-6:
                    split.append(g[start:i])
                    start = i
        groups = split
    return v, modes


@functools.lru_cache(maxsize=32)
def make_mirror(n_pupil: int, actuators_across: int, coupling: float = DEFAULT_COUPLING,
                stroke_nm: float = DEFAULT_STROKE_NM,
                errors: Optional[MirrorErrors] = None) -> Mirror:
    """Build (and cache) a mirror of ``actuators_across`` x ``actuators_across`` Gaussian
    actuators on an ``n_pupil`` pupil grid.

    Parameters
    ----------
    n_pupil : int
        Pupil samples across the diameter, at least ``MIN_SAMPLES_PER_PITCH`` per actuator
        pitch (:data:`MIN_SAMPLES_PER_PITCH`).
    actuators_across : int
        N >= 2, actuators across the pupil.
    coupling : float
        Influence at the nearest actuator, in (0, 1).
    stroke_nm : float
        Largest command of an actuator, nm of wavefront, > 0.
    errors : MirrorErrors or None
        The real mirror's errors (``None``: the nominal mirror).

    Returns
    -------
    Mirror
        ``ValueError`` naming a bad parameter (one line), as :func:`check_geometry`, or a dead
        or stuck actuator index beyond the active ones or a stuck value beyond the stroke.
    """
    check_geometry(n_pupil, actuators_across, coupling, stroke_nm)
    if errors is not None and not isinstance(errors, MirrorErrors):
        raise ValueError(f"errors must be None or a MirrorErrors, got {errors!r}")
    active = active_actuators(actuators_across)
    n_active = int(active.sum())
    aperture = circular_aperture(n_pupil)
    pupil = aperture.ravel() > 0
    nominal, gradient = gaussian_influence(n_pupil, actuators_across, coupling, with_gradient=True)
    nominal, gradient = nominal[active], gradient[:, active]
    v, modes, freq = _mirror_modes(nominal, gradient, pupil, (n_pupil, n_pupil))

    e = errors if errors is not None else MirrorErrors()
    for k in e.dead + tuple(s[0] for s in e.stuck):
        require(k < n_active, "dead" if k in e.dead else "stuck",
                f"indices among the {n_active} active actuators, in [0, {n_active})", k)
    # no live actuator: nothing to train, and a fitting limit that is the uncorrected wavefront
    require(len(set(e.dead) | {s[0] for s in e.stuck}) < n_active, "dead",
            f"indices leaving at least one of the {n_active} active actuators live (dead and "
            "stuck together)", e.dead)
    for k, value in e.stuck:
        require(abs(value) <= stroke_nm, "stuck", f"values within the stroke, |value| <= "
                f"{stroke_nm:g} nm", (k, value))
    influence = nominal if not e.misregistered else gaussian_influence(
        n_pupil, actuators_across, coupling, e.shift_pitch, e.rotation_deg, e.magnification)[active]
    gains = np.ones(n_active)
    if e.gain_rms > 0:
        gains = gains + e.gain_rms * np.random.default_rng([e.seed, 5]).standard_normal(n_active)
    gains[list(e.dead) + [s[0] for s in e.stuck]] = 0.0
    offset = np.zeros(n_pupil * n_pupil)
    for k, value in e.stuck:
        offset = offset + value * influence[k]
    return Mirror(
        n_pupil=n_pupil, actuators_across=actuators_across, coupling=float(coupling),
        stroke_nm=float(stroke_nm), errors=errors, pitch=1.0 / actuators_across,
        sigma=gaussian_sigma(coupling) / actuators_across,
        positions=actuator_positions(actuators_across), active=active, n_active=n_active,
        aperture=aperture, influence=influence * gains[:, None], offset_nm=offset, gains=gains,
        mode_to_command=v, modes=modes, mode_frequency=freq)


#: Modal bases of a mirror: its own modes ordered by spatial frequency (:func:`make_mirror`), or
#: its least-squares fits of the Zernike modes, orthonormalised in Noll order
#: (:func:`make_zernike_fit_mirror`).
MODE_BASES = ("frequency", "zernike")
#: Smallest ``R_kk`` (the RMS of Zernike k's fit left after removing the fits of the earlier
#: ones) of :func:`make_zernike_fit_mirror`'s orthonormalisation: below it the mirror cannot
#: tell the mode from the earlier ones and its unit-RMS command would be huge.
MIN_ZERNIKE_FIT_RMS = 0.05


@functools.lru_cache(maxsize=32)
def make_zernike_fit_mirror(n_pupil: int, actuators_across: int, coupling: float = DEFAULT_COUPLING,
                            stroke_nm: float = DEFAULT_STROKE_NM, n_modes: int = 21) -> Mirror:
    """The nominal mirror of :func:`make_mirror` with a Zernike modal basis: its modes are the
    mirror's least-squares fits of the Zernike modes Noll 2 .. ``n_modes + 1`` (the
    instrument's aberration basis, :func:`~wavefront_rl.optics.zernike.zernike_basis` on the
    pupil grid), orthonormalised over the pupil in Noll order (Gram-Schmidt, as a QR
    factorisation): mode k is the part of Zernike k's fit orthogonal to the fits of the earlier
    ones, unit RMS, with a positive overlap with it.

    Why: an aberration in the span of those Zernike modes (the paper's screens) has its
    least-squares correction in the span of their fits, so the first ``n_modes`` of these modes
    reach the whole mirror's unconstrained fitting limit with ``n_modes`` commands, where the
    frequency-ordered modes need nearly all of them (docs/actuator_dm.md). Benches use such a
    Zernike control basis, built from the mirror's measured influence functions.

    ``mode_to_command``: ``(n_active, n_modes)``; ``modes``: ``(n_modes, n_pupil^2)``;
    ``mode_frequency``: each mode's RMS spatial frequency (cycles per D, from the influence
    functions' analytic gradients). ``ValueError`` when a mode's fit is almost dependent on the
    earlier ones (:data:`MIN_ZERNIKE_FIT_RMS`): fewer ``n_modes``, or more actuators.
    """
    require(is_int(n_modes) and n_modes >= 1, "n_modes", "an integer >= 1", n_modes)
    base = make_mirror(n_pupil, actuators_across, coupling, stroke_nm)
    pupil = base.pupil
    n = pupil.sum()
    f = _piston_removed(base.influence, pupil)  # nominal: no errors
    xx, yy = pupil_polar(n_pupil)
    z = _piston_removed(zernike_basis(n_modes, xx, yy).reshape(n_modes, -1), pupil)
    u = np.linalg.solve(f @ f.T / n, f @ z.T / n)  # (n_active, n_modes): each Zernike's fit
    q, r = np.linalg.qr((u.T @ f).T / np.sqrt(n))  # the fits' surfaces, orthonormalised
    signs = np.sign(np.diag(r))
    q, r = q * signs, r * signs[:, None]
    weakest = int(np.argmin(np.diag(r)))
    require(r[weakest, weakest] >= MIN_ZERNIKE_FIT_RMS, "n_modes",
            f"at most the Zernike modes this {actuators_across} x {actuators_across} mirror "
            f"tells apart (the fit of Noll {weakest + 2} keeps {r[weakest, weakest]:.2g} RMS "
            f"outside the span of the earlier fits, below {MIN_ZERNIKE_FIT_RMS})", n_modes)
    v = u @ np.linalg.inv(r)  # column k: the commands of unit-RMS mode k
    full = np.zeros((n_modes, pupil.size))
    full[:, pupil] = np.sqrt(n) * q.T
    _, gradient = gaussian_influence(n_pupil, actuators_across, coupling, with_gradient=True)
    grad = np.einsum("ak,dap->dkp", v, gradient[:, base.active][:, :, pupil])
    freq = np.sqrt(np.mean(np.sum(grad**2, axis=0), axis=-1)) / (2 * np.pi)
    return dataclasses.replace(base, mode_to_command=v, modes=full, mode_frequency=freq)


def check_n_controlled(n_controlled, mirror: Mirror, name: str = "n_controlled") -> None:
    """``ValueError`` unless ``n_controlled`` is ``None`` (control the actuators) or an integer
    in ``[1, number of the mirror's modes]`` (control that many mirror modes: ``n_active`` of the
    frequency-ordered ones, ``n_modes`` of the Zernike fits)."""
    n_basis = mirror.mode_to_command.shape[1]
    require(n_controlled is None or (is_int(n_controlled) and 1 <= n_controlled <= n_basis),
            name, f"None (actuators) or an integer in [1, {n_basis}] (mirror modes; "
            f"{mirror.n_active} active actuators)", n_controlled)


# ------------------------------------------------------------------------------------------------
# The mirror's wavefront (pure JAX, any leading batch axes)
# ------------------------------------------------------------------------------------------------


def clip_to_stroke(mirror: Mirror, command_nm):
    """Actuator commands ``(..., n_active)`` nm clipped to ``+-stroke_nm``."""
    s = jnp.float32(mirror.stroke_nm)
    return jnp.clip(jnp.asarray(command_nm, jnp.float32), -s, s)


def modes_to_command(mirror: Mirror, modal_nm):
    """Actuator commands ``(..., n_active)`` nm of mirror-mode coefficients ``(..., k)`` (nm RMS
    of the first ``k`` modes); not clipped."""
    modal = jnp.asarray(modal_nm, jnp.float32)
    k = modal.shape[-1]
    return modal @ jnp.asarray(mirror.mode_to_command[:, :k].T, jnp.float32)


def mirror_wavefront_nm(mirror: Mirror, command_nm):
    """The wavefront ``(..., n_pupil, n_pupil)`` nm the mirror adds for actuator commands
    ``(..., n_active)`` nm (not clipped: clip with :func:`clip_to_stroke`), stuck actuators
    included; not masked by the pupil."""
    c = jnp.asarray(command_nm, jnp.float32)
    batch = c.shape[:-1]
    w = c.reshape(-1, mirror.n_active) @ jnp.asarray(mirror.influence, jnp.float32)
    w = w + jnp.asarray(mirror.offset_nm, jnp.float32)
    return w.reshape(batch + (mirror.n_pupil, mirror.n_pupil))


def box_least_squares(hessian, linear, bound, x0, iterations: int = 300, lipschitz=None,
                      needed=True):
    """Minimise ``x^T H x / 2 + b^T x`` over ``|x_i| <= bound`` (JAX, any leading batch axes).

    Accelerated projected gradient (FISTA, step ``1 / ||H||``), started from ``x0`` (for example
    the clipped unconstrained solution, which is exact when no bound is active).

    Parameters
    ----------
    hessian : array ``(n, n)``, symmetric positive definite
    linear : array ``(..., n)``
    bound : float or array broadcasting to ``(..., n)``, > 0
    x0 : array ``(..., n)``
    iterations : int
    lipschitz : float, optional
        ``||H||_2`` if known (computed otherwise).
    needed : bool or bool scalar array
        ``False``: no iteration, ``x0`` (clipped) is returned; for a caller that knows ``x0``
        is already the solution (its unconstrained solution is within the bounds). A traced
        flag stops the loop before its first iteration (under ``vmap`` the loop runs while
        any member needs it), so the common unsaturated case costs nothing.

    Returns
    -------
    array ``(..., n)``
    """
    h = jnp.asarray(hessian, jnp.float32)
    b = jnp.asarray(linear, jnp.float32)
    step = 1.0 / (jnp.linalg.norm(h, 2) if lipschitz is None else lipschitz)
    proj = lambda x: jnp.clip(x, -bound, bound)

    def body(_, carry):
        x, y, t = carry
        x_new = proj(y - step * (y @ h + b))
        t_new = (1.0 + jnp.sqrt(1.0 + 4.0 * t * t)) / 2.0
        y_new = x_new + ((t - 1.0) / t_new) * (x_new - x)
        return x_new, y_new, t_new

    x0 = proj(jnp.asarray(x0, jnp.float32))
    needed = jnp.asarray(needed, bool)
    _, x, _, _ = jax.lax.while_loop(lambda c: (c[0] < iterations) & needed,
                                    lambda c: (c[0] + 1, *body(c[0], c[1:])),
                                    (jnp.int32(0), x0, x0, jnp.float32(1.0)))
    return x


# ------------------------------------------------------------------------------------------------
# The mirror on an instrument (what the environment uses)
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class MirrorOptics:
    """An actuator mirror on an instrument's pupil, precomputed for the environment (build with
    :func:`make_mirror_optics`). Float32 unless stated; ``n`` is the pupil's sample count.

    Attributes
    ----------
    mirror : Mirror
    n_modes : int
        Zernike modes of the instrument's aberrations.
    basis_rad_per_nm : ndarray ``(n_modes + n_active, n_pupil^2)``
        The instrument's Zernike basis then the influence functions, phase in rad per nm:
        ``concat(coefficients, command) @ basis`` is the in-focus pupil phase.
    offset_rad : ndarray ``(n_pupil^2,)`` or None
        Phase of the stuck actuators (``None`` when there are none).
    gram : ndarray ``(n_active, n_active)``
        ``F F^T / n``, ``F`` the piston-removed influence functions over the pupil.
    gram_norm : float
        Its largest eigenvalue.
    zernike_coupling : ndarray ``(n_active, n_modes)``
        ``F Z^T / n``, ``Z`` the piston-removed Zernike maps (nm per nm) over the pupil.
    unconstrained : ndarray ``(n_active, n_modes)``
        ``-gram^-1 zernike_coupling``: the least-squares actuator commands (nm) of a Zernike
        aberration (nm), without the stroke.
    modal_projection : ndarray ``(n_active, n_modes)``
        ``M Z^T / n``, ``M`` the mirror modes: their coefficients (nm RMS) in a Zernike
        aberration.
    offset_coupling : ndarray ``(n_active,)``
        ``F o / n``, ``o`` the stuck actuators' piston-removed wavefront (nm) over the pupil:
        its term in the least squares (zeros when no actuator is stuck).
    offset_unconstrained : ndarray ``(n_active,)``
        ``-gram^-1 offset_coupling`` on the live actuators (0 for dead and stuck ones): the
        least-squares commands (nm) that correct the stuck actuators' wavefront.
    """

    mirror: Mirror
    n_modes: int
    basis_rad_per_nm: np.ndarray
    offset_rad: Optional[np.ndarray]
    gram: np.ndarray
    gram_norm: float
    zernike_coupling: np.ndarray
    unconstrained: np.ndarray
    modal_projection: np.ndarray
    offset_coupling: np.ndarray
    offset_unconstrained: np.ndarray


@functools.lru_cache(maxsize=32)
def make_mirror_optics(inst, mirror: Mirror) -> MirrorOptics:
    """Build (and cache) :class:`MirrorOptics` of ``mirror`` on the instrument ``inst``
    (an :class:`~wavefront_rl.optics.instrument.Instrument` of the same ``n_pupil``)."""
    require(inst.n_pupil == mirror.n_pupil, "n_pupil", f"the mirror's {mirror.n_pupil}",
            inst.n_pupil)
    rad_per_nm = 2 * np.pi / inst.wavelength_nm
    pupil = mirror.pupil
    n = pupil.sum()
    zernike_nm = inst.basis_rad_per_nm.astype(np.float64) / rad_per_nm
    f = _piston_removed(mirror.influence, pupil)
    z = _piston_removed(zernike_nm, pupil)
    gram = f @ f.T / n
    coupling = f @ z.T / n
    live = mirror.gains != 0  # dead and stuck actuators: held at 0 by the fit
    unconstrained = np.zeros_like(coupling)
    unconstrained[live] = -np.linalg.solve(gram[np.ix_(live, live)], coupling[live])
    offset_coupling = f @ _piston_removed(mirror.offset_nm, pupil) / n
    offset_unconstrained = np.zeros(mirror.n_active)
    offset_unconstrained[live] = -np.linalg.solve(gram[np.ix_(live, live)], offset_coupling[live])
    f32 = np.float32
    offset = None if not np.any(mirror.offset_nm) else (mirror.offset_nm * rad_per_nm).astype(f32)
    return MirrorOptics(
        mirror=mirror, n_modes=inst.n_modes,
        basis_rad_per_nm=np.concatenate([inst.basis_rad_per_nm,
                                         (mirror.influence * rad_per_nm).astype(f32)]),
        offset_rad=offset, gram=gram.astype(f32), gram_norm=float(np.linalg.eigvalsh(gram).max()),
        zernike_coupling=coupling.astype(f32), unconstrained=unconstrained.astype(f32),
        modal_projection=(mirror.modes[:, pupil] @ z.T / n).astype(f32),
        offset_coupling=offset_coupling.astype(f32),
        offset_unconstrained=offset_unconstrained.astype(f32))


def mirror_phase(optics: MirrorOptics, coeffs_nm, command_nm):
    """In-focus pupil phase ``(..., n_pupil, n_pupil)`` rad of a Zernike aberration
    ``(..., n_modes)`` nm plus the mirror's actuator commands ``(..., n_active)`` nm (as
    given: clip them with :func:`clip_to_stroke`); one matrix product."""
    c = jnp.concatenate([jnp.asarray(coeffs_nm, jnp.float32),
                         jnp.asarray(command_nm, jnp.float32)], axis=-1)
    batch = c.shape[:-1]
    phase = c.reshape(-1, c.shape[-1]) @ jnp.asarray(optics.basis_rad_per_nm)
    if optics.offset_rad is not None:
        phase = phase + jnp.asarray(optics.offset_rad)
    n = optics.mirror.n_pupil
    return phase.reshape(batch + (n, n))


# ------------------------------------------------------------------------------------------------
# The fitting limit (host, float64)
# ------------------------------------------------------------------------------------------------


def fitting_limit(mirror: Mirror, wavefront_nm, wavelength_nm: float,
                  n_controlled: Optional[int] = None) -> dict:
    """The best shape the mirror can make for a wavefront, and what remains.

    Parameters
    ----------
    mirror : Mirror
    wavefront_nm : array ``(n_pupil, n_pupil)`` or ``(n_pupil^2,)``
        The wavefront to correct, nm (only the pupil's samples are used; piston is ignored).
    wavelength_nm : float
        For the Strehl ratio.
    n_controlled : int or None
        ``None``: all active actuators, each within ``+-stroke_nm`` (bounded least squares,
        ``scipy.optimize.lsq_linear``, exact active set). An integer: only the first
        ``n_controlled`` mirror modes (the orthogonal projection onto them; on a mirror with
        errors, whose modes are the nominal ones, the least squares over what those modes'
        commands make of the actual mirror; the commands are then clipped to the stroke if
        they exceed it, and ``saturated`` counts them).

    Returns
    -------
    dict
        ``command_nm`` ``(n_active,)``: the actuator commands (0 for dead and stuck actuators);
        ``modal_nm`` ``(n_controlled,)`` with ``n_controlled``; ``residual_nm``
        ``(n_pupil, n_pupil)``: wavefront plus mirror, piston removed over the pupil, 0 outside;
        ``rms_nm``: its RMS over the pupil; ``strehl``: ``|<exp(2 pi i r / lambda)>|^2`` over the
        pupil; ``input_rms_nm``: the wavefront's own RMS (piston removed); ``saturated``: the
        number of actuators at the stroke.
    """
    from scipy.optimize import lsq_linear

    pupil = mirror.pupil
    w = np.asarray(wavefront_nm, np.float64).reshape(-1) + mirror.offset_nm
    wp = _piston_removed(w, pupil)
    out = {}
    if n_controlled is None:
        live = mirror.gains != 0
        a = _piston_removed(mirror.influence[live], pupil).T  # (pupil samples, live actuators)
        s = mirror.stroke_nm
        sol = lsq_linear(a, -wp, bounds=(-s, s), method="bvls", tol=1e-12)
        command = np.zeros(mirror.n_active)
        command[live] = sol.x
    elif mirror.errors is not None and not mirror.errors.is_nominal:
        # the nominal modes' commands on the actual mirror: least squares over their responses
        check_n_controlled(n_controlled, mirror)
        v = mirror.mode_to_command[:, :n_controlled]
        response = _piston_removed(v.T @ mirror.influence, pupil)  # (n_controlled, samples)
        modal = np.linalg.lstsq(response.T, -wp, rcond=None)[0]
        command = np.clip(v @ modal, -mirror.stroke_nm, mirror.stroke_nm)
        out["modal_nm"] = modal
    else:
        check_n_controlled(n_controlled, mirror)
        modal = -(mirror.modes[:n_controlled][:, pupil] @ wp) / pupil.sum()
        command = np.clip(mirror.mode_to_command[:, :n_controlled] @ modal,
                          -mirror.stroke_nm, mirror.stroke_nm)
        out["modal_nm"] = modal
    residual = wp + _piston_removed(command @ mirror.influence, pupil)
    residual = residual - residual.mean()
    phase = 2 * np.pi * residual / wavelength_nm
    full = np.zeros(pupil.size)
    full[pupil] = residual
    out.update(
        command_nm=command, residual_nm=full.reshape(mirror.n_pupil, mirror.n_pupil),
        rms_nm=float(np.sqrt(np.mean(residual**2))),
        strehl=float(np.abs(np.mean(np.exp(1j * phase))) ** 2),
        input_rms_nm=float(np.sqrt(np.mean(wp**2))),
        saturated=int(np.sum(np.abs(command) >= mirror.stroke_nm * (1 - 1e-9))))
    return out


__all__ = ["Mirror", "MirrorErrors", "make_mirror", "gaussian_influence", "gaussian_sigma",
           "actuator_positions", "active_actuators", "check_geometry", "check_n_controlled",
           "clip_to_stroke", "modes_to_command", "mirror_wavefront_nm", "box_least_squares",
           "fitting_limit", "MirrorOptics", "make_mirror_optics", "mirror_phase",
           "DEFAULT_COUPLING", "DEFAULT_STROKE_NM", "CUTOFF_PITCHES", "MIN_SAMPLES_PER_PITCH"]
