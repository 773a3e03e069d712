"""The default :class:`~wavefront_rl.bench.protocol.Bench`: the package's exact simulator as a testbed.

:class:`SimulatedBench` holds a static entrance aberration (drawn from a seed as the
environment draws its screens, or set), applies DM commands in nm and returns the noisy images
the environment would (the same normalisation, clipping and noise model), with what a real
bench adds on demand: a frame rate (each :meth:`~SimulatedBench.grab` waits for the next
frame), a DM latency (a command takes effect ``latency_s`` after it is applied) and faults
(:meth:`~SimulatedBench.inject_fault`: dropped frames, saturated frames, a stuck mode).

The physics is one function, :func:`exact_physics`: ``physics(params)`` returns
``images(key, aberration_nm, command_nm) -> (2, M, M)``. A perturbed bench (a later issue)
passes another factory as ``SimulatedBench(..., physics=...)``; nothing else changes.

Noise. Frame number ``i`` (counting every frame taken, dropped ones included) uses the key
``fold_in(split(PRNGKey(seed))[1], i)``; the screen is drawn from ``split(PRNGKey(seed))[0]``.
Two benches with the same seed, given the same commands, return the same images whenever they
are asked (timing plays no part), which is how the tests compare a bench behind a server with
one in the test's own process.
"""

from __future__ import annotations

import collections
import time
from typing import Callable

import jax
import numpy as np

from .._checks import is_int, is_real, require
from ..env import core
from ..env.params import EnvParams
from .protocol import SCHEMA_VERSION, Frame, FrameDropped, check_command

#: Faults :meth:`SimulatedBench.inject_fault` knows.
FAULTS = ("drop", "saturate", "stuck")


def exact_physics(params: EnvParams) -> Callable:
    """The environment's own images as a jit-compiled ``images(key, aberration_nm, command_nm)``.

    Parameters
    ----------
    params : EnvParams
        The simulated instrument, noise and aberration law.

    Returns
    -------
    callable
        ``images(key, aberration_nm (n_modes,) nm, command_nm (n_actuators,) nm) -> (2, M, M)``
        float32: the in-focus and the diversity image exactly as
        :func:`wavefront_rl.env.core.observe` makes them (noisy, normalised, clipped). The DM
        command is passed as an action of a 1-nm action scale, so ``command_nm`` reaches the
        pupil as given, with no rescaling.
    """
    p_nm = params.replace(action_scale_nm=1.0)
    m = params.detector_pixels

    def images(key, aberration_nm, command_nm):
        obs, _ = core.observe(key, aberration_nm, command_nm, p_nm)
        return obs[: 2 * m * m].reshape(2, m, m)

    return jax.jit(images)


class SimulatedBench:
    """The exact simulator behind the :class:`~wavefront_rl.bench.protocol.Bench` protocol.

    Parameters
    ----------
    params : EnvParams, optional
        Instrument, noise and aberration law (default ``EnvParams()``, the paper's case). The
        DM's stroke limit is ``params.resolved_action_scale_nm``: the range the environment's
        actions in [-1, 1] cover.
    seed : int
        Seed of the aberration screen and of the noise (module docstring).
    aberration_nm : array_like, (n_modes,), optional
        The static entrance aberration, nm RMS, Noll 2 .. (default: drawn from ``seed``).
    frame_rate_hz : float, optional
        Frames per second; :meth:`grab` waits for the next frame. ``None``: no waiting.
    latency_s : float
        Seconds after :meth:`apply` before the DM takes the new shape (0: at once).
    physics : callable
        ``physics(params) -> images(key, aberration_nm, command_nm)``, default
        :func:`exact_physics`.
    """

    name = "simulated"

    def __init__(self, params: EnvParams | None = None, seed: int = 0, aberration_nm=None,
                 frame_rate_hz: float | None = None, latency_s: float = 0.0,
                 physics: Callable = exact_physics):
        self.params = EnvParams() if params is None else params
        require(is_int(seed) and seed >= 0, "seed", "an integer >= 0", seed)
        require(frame_rate_hz is None or (is_real(frame_rate_hz) and frame_rate_hz > 0),
                "frame_rate_hz", "None or a number > 0 (Hz)", frame_rate_hz)
        require(is_real(latency_s) and latency_s >= 0, "latency_s", "a number >= 0 (s)", latency_s)
        self.frame_rate_hz = None if frame_rate_hz is None else float(frame_rate_hz)
        self.latency_s = float(latency_s)
        self.stroke_limit_nm = float(self.params.resolved_action_scale_nm)
        k_screen, self._noise_key = jax.random.split(jax.random.PRNGKey(seed))
        self.aberration_nm = (np.asarray(core.sample_screen(k_screen, self.params), np.float32)
                              if aberration_nm is None else self._checked_aberration(aberration_nm))
        self._images = physics(self.params)
        # compiled now, not on the first grab (a client's first request would time out)
        self._images(jax.random.fold_in(self._noise_key, 0), self.aberration_nm,
                     np.zeros(self.params.n_actuators, np.float32)).block_until_ready()
        self._dm = np.zeros(self.params.n_actuators, np.float32)
        self._pending = collections.deque()  # (time the DM takes it, command)
        #: Frames taken so far; the next frame's noise key is ``fold_in(noise key, frame_index)``.
        self.frame_index = 0
        self._next_frame_at = 0.0
        self._faults = {"drop": 0, "saturate": 0}
        self._stuck: dict[int, float] = {}

    # -- the protocol ---------------------------------------------------------------------------

    def apply(self, command_nm) -> None:
        """Set the DM (nm RMS, Noll 2 ..; see :meth:`Bench.apply`); a stuck mode keeps its value."""
        c = check_command(command_nm, self.params.n_actuators, self.stroke_limit_nm).copy()
        for mode, value in self._stuck.items():
            c[mode] = value
        self._pending.append((time.monotonic() + self.latency_s, c))
        self._settle(time.monotonic())

    def grab(self) -> Frame:
        """The next frame (waits for it at ``frame_rate_hz``); may raise :class:`FrameDropped`."""
        self._wait_for_frame()
        self._settle(time.monotonic())
        index = self.frame_index
        self.frame_index += 1
        if self._faults["drop"]:
            self._faults["drop"] -= 1
            raise FrameDropped(f"frame {index} dropped (simulated fault)")
        key = jax.random.fold_in(self._noise_key, index)
        in_focus, diversity = np.asarray(self._images(key, self.aberration_nm, self._dm))
        if self._faults["saturate"]:
            self._faults["saturate"] -= 1
            in_focus = self._saturated(in_focus)
        exposure = 0.0 if self.frame_rate_hz is None else 1.0 / self.frame_rate_hz
        return Frame(in_focus, diversity, time.time(), exposure, index)

    def introduce_aberration(self, coeffs_nm) -> None:
        """Replace the static entrance aberration (``(n_modes,)`` nm RMS, Noll 2 ..)."""
        self.aberration_nm = self._checked_aberration(coeffs_nm)

    def describe(self) -> dict:
        """The :data:`~wavefront_rl.bench.protocol.DESCRIPTION_KEYS` of this bench."""
        p = self.params
        return {
            "schema_version": SCHEMA_VERSION, "name": self.name,
            "detector_pixels": p.detector_pixels,
            "pixels_per_lambda_over_d": float(p.pixels_per_lambda_over_d),
            "wavelength_nm": float(p.wavelength_nm),
            "diversity_pv_waves": float(p.diversity_pv_waves),
            "normalization": p.normalization, "dm_kind": "zernike",
            "n_actuators": p.n_actuators, "stroke_limit_nm": self.stroke_limit_nm,
            "frame_rate_hz": self.frame_rate_hz,
            "saturation_level": float(core.IMAGE_HIGH * p.instrument.channel_scale[0]),
            "supports_aberration": True, "n_aberration_modes": p.n_modes,
        }

    # -- faults on demand -----------------------------------------------------------------------

    def inject_fault(self, kind: str, frames: int = 1, mode: int | None = None,
                     value_nm: float = 0.0) -> None:
        """Make the bench misbehave.

        Parameters
        ----------
        kind : {"drop", "saturate", "stuck"}
            ``"drop"``: the next ``frames`` grabs raise :class:`FrameDropped`; ``"saturate"``:
            the next ``frames`` in-focus images have their brightest pixels at the saturation
            level; ``"stuck"``: DM mode number ``mode`` (0-based index into the command) stays
            at ``value_nm`` nm whatever is applied, until :meth:`clear_faults`.
        frames : int
            How many frames a drop or saturation lasts (>= 1).
        mode : int, optional
            For ``"stuck"``: the index in ``[0, n_actuators)``.
        value_nm : float
            For ``"stuck"``: where the mode stays, nm RMS.
        """
        require(kind in FAULTS, "kind", f"one of {FAULTS}", kind)
        if kind == "stuck":
            n = self.params.n_actuators
            require(is_int(mode) and 0 <= mode < n, "mode", f"an integer in [0, {n})", mode)
            require(is_real(value_nm) and abs(value_nm) <= self.stroke_limit_nm, "value_nm",
                    f"a number in [-{self.stroke_limit_nm:g}, {self.stroke_limit_nm:g}] (nm)", value_nm)
            self._stuck[int(mode)] = float(value_nm)
            self.apply(self._dm)  # the mode sticks now
            return
        require(is_int(frames) and frames >= 1, "frames", "an integer >= 1", frames)
        self._faults[kind] += int(frames)

    def clear_faults(self) -> None:
        """No more injected faults (a stuck mode follows the next command again)."""
        self._faults = {"drop": 0, "saturate": 0}
        self._stuck.clear()

    @property
    def dm_nm(self) -> np.ndarray:
        """The DM's present shape (nm RMS, Noll 2 ..): the last command it took, stuck modes included."""
        self._settle(time.monotonic())
        return self._dm.copy()

    # -- helpers --------------------------------------------------------------------------------

    def _checked_aberration(self, coeffs_nm) -> np.ndarray:
        c = core.validate_aberration(coeffs_nm, self.params)
        if c.ndim != 1:
            raise ValueError(f"coeffs_nm must have shape ({self.params.n_modes},), got {c.shape}")
        return c

    def _settle(self, now: float) -> None:
        """The DM takes every command whose latency has passed."""
        while self._pending and self._pending[0][0] <= now:
            self._dm = self._pending.popleft()[1]

    def _wait_for_frame(self) -> None:
        if self.frame_rate_hz is None:
            return
        now = time.monotonic()
        if self._next_frame_at > now:
            time.sleep(self._next_frame_at - now)
            now = self._next_frame_at
        self._next_frame_at = now + 1.0 / self.frame_rate_hz

    def _saturated(self, in_focus: np.ndarray) -> np.ndarray:
        level = np.float32(core.IMAGE_HIGH * self.params.instrument.channel_scale[0])
        gain = 10 * level / max(float(in_focus.max()), 1e-6)
        return np.minimum(in_focus * gain, level).astype(np.float32)
