"""``gym.make("wavefront_rl/Bench-v0", address=...)``: a bench server as a Gymnasium environment.

The layout is exactly :class:`~wavefront_rl.env.gym_env.PhaseDiversityEnv`'s
(:mod:`wavefront_rl.bench.layout`): observation = in-focus image, diversity image (each
flattened row-major, clipped to the same bounds), previous DM command in action units; action
``Box(-1, 1, (n_actuators,))``, the absolute DM shape in units of ``action_scale_nm``; reward
``-(1 - SR)^(2/5)`` with SR read from the observed in-focus image. ``reset`` flattens the DM
(and, when asked, introduces a new aberration) and returns the frame of the flat DM; episodes
are truncated after ``episode_length`` steps. The bench is reached through the safety layer
(:class:`~wavefront_rl.bench.safety.SafeBench`): ``close()`` flattens the DM and releases it.

A bench's frames are not reproducible from a seed (photon noise, the hardware), so the
environment is registered ``nondeterministic=True``; ``reset(seed=...)`` seeds the draws of
new aberrations (``random_aberrations=True``). ``reset(options={"aberration_nm": c})``
introduces a given aberration (nm RMS, Noll 2 ..); ``info["aberration_nm"]`` then holds it.
``info`` of every frame: ``strehl_measured``, ``frame_index``, ``timestamp_s``, ``exposure_s``,
``command_nm`` (the command applied, nm) and ``command_limited`` (the safety layer changed it).
"""

from __future__ import annotations

import time

import gymnasium as gym
import jax
import numpy as np

from ..env import core
from ..env.gym_env import render_observation
from . import layout
from .client import BenchClient
from .framelog import FrameLog
from .safety import SafeBench, SafetyLimits

ENV_ID = "wavefront_rl/Bench-v0"


class BenchEnv(gym.Env):
    """A bench server as an environment (see the module docstring).

    Parameters
    ----------
    address : str
        The server's endpoint, e.g. ``"tcp://127.0.0.1:5555"``.
    episode_length : int
        Steps per episode (truncated after them).
    action_scale_nm : float, optional
        nm per action unit (default: the bench's stroke limit). A trained policy's own scale
        (``policy.action_scale_nm``) for a policy trained in simulation.
    strehl_definition : {"on_axis", "peak"}
        How the reward's Strehl ratio is read from the in-focus image.
    timeout_s, tries : float, int
        Reply timeout (s) and attempts per request (:class:`~wavefront_rl.bench.client.BenchClient`).
    stroke_nm, slew_nm : float, optional
        Safety limits, nm RMS (:class:`~wavefront_rl.bench.safety.SafetyLimits`).
    frame_retries : int
        Retakes of a dropped or saturated frame.
    random_aberrations : bool or None
        Introduce a fresh aberration at every reset, drawn as the simulator draws its screens
        (``rms_nm``, ``psd_exponent``; the bench must support it). ``None``: when the bench
        supports it.
    rms_nm, psd_exponent : float
        The aberration law of ``random_aberrations`` (nm RMS, PSD exponent).
    log : str or Path, optional
        Write every frame to this HDF5 frame log (:class:`~wavefront_rl.bench.framelog.FrameLog`).
    client_id : str, optional
        The id this client gives the server.
    render_mode : {None, "rgb_array"}
    client : BenchClient or LocalClient, optional
        The client to use instead of connecting to ``address``: e.g.
        :class:`~wavefront_rl.bench.client.LocalClient` for a bench in this process. It is
        closed with the environment.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, address: str = "tcp://127.0.0.1:5555", episode_length: int = 4,
                 action_scale_nm: float | None = None, strehl_definition: str = "on_axis",
                 timeout_s: float = 1.0, tries: int = 3, stroke_nm: float | None = None,
                 slew_nm: float | None = None, frame_retries: int = 2,
                 random_aberrations: bool | None = False, rms_nm: float = 125.0, psd_exponent: float = 1.0,
                 log=None, client_id: str | None = None, render_mode: str | None = None,
                 client=None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        limits = SafetyLimits(stroke_nm, slew_nm, frame_retries)
        self.client = BenchClient(address, timeout_s, tries, client_id) if client is None else client
        try:
            self.description = self.client.describe()
            self.params = layout.bench_params(self.description, action_scale_nm,
                                              episode_length=episode_length,
                                              strehl_definition=strehl_definition,
                                              rms_nm=rms_nm, psd_exponent=psd_exponent)
            if random_aberrations is None:
                random_aberrations = self.description["supports_aberration"]
            if random_aberrations and not self.description["supports_aberration"]:
                raise ValueError("random_aberrations needs a bench that supports introduce_aberration "
                                 "(its description says supports_aberration false)")
            self.log = None if log is None else FrameLog(log, self.description,
                                                         self.params.resolved_action_scale_nm,
                                                         strehl_definition)
            self.bench = SafeBench(self.client, limits)
        except BaseException:
            self.client.close()
            if getattr(self, "log", None) is not None:
                self.log.close()
            raise
        self.random_aberrations = random_aberrations
        low, high = core.observation_bounds(self.params)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.params.n_actuators,), np.float32)
        layout.command_nm(np.zeros(self.params.n_actuators), self.params)  # compiled now,
        layout.reward(0.0)  # not while the server's watchdog counts the first step
        self._episode = -1 if self.log is None else self.log.episode
        self._t = None
        self._last_obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        aberration = options.pop("aberration_nm", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: ['aberration_nm']")
        if aberration is None and self.random_aberrations:
            key = jax.random.PRNGKey(int(self.np_random.integers(2**31 - 1)))
            aberration = np.asarray(core.sample_screen(key, self.params))
        if aberration is not None:
            aberration = np.asarray(aberration, np.float32)
            self.bench.introduce_aberration(aberration)
        self._episode += 1
        self._t = 0
        obs, info = self._observe(np.zeros(self.params.n_actuators, np.float32), None)
        if aberration is not None:
            info["aberration_nm"] = aberration
        return obs, info

    def step(self, action):
        if self._t is None:
            raise RuntimeError("call reset() before step()")
        a = core.validate_command(action, self.params)
        self._t += 1
        obs, info = self._observe(layout.command_nm(a, self.params), a)
        truncated = self._t >= self.params.episode_length
        return obs, layout.reward(info["strehl_measured"]), False, truncated, info

    def _observe(self, command_nm: np.ndarray, action):
        """Send a command, take its frame, and build the observation, info and log row."""
        frame, applied, limited = self.bench.step(command_nm)
        received = time.time()
        prev = (np.clip(action, -1.0, 1.0) if action is not None and not limited
                else layout.action_of(applied, self.params))
        obs = layout.observation(frame, prev, self.params)
        strehl = layout.measured_strehl(obs, self.params)
        info = {"strehl_measured": strehl, "frame_index": frame.frame_index,
                "timestamp_s": frame.timestamp_s, "exposure_s": frame.exposure_s,
                "command_nm": applied, "command_limited": limited}
        if self.log is not None:
            self.log.append(frame, applied, layout.reward(strehl), strehl, self._episode, self._t,
                            self._t >= self.params.episode_length, action, received)
        self._last_obs = obs
        return obs, info

    def render(self):
        if self.render_mode != "rgb_array" or self._last_obs is None:
            return None
        return render_observation(self._last_obs, self.params)

    def close(self):
        """Flatten the DM, release the bench, close the connection and the frame log."""
        if getattr(self, "bench", None) is not None:
            self.bench.close()
        if getattr(self, "log", None) is not None:
            self.log.close()
        super().close()
