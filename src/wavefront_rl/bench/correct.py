"""The closed loop on a bench with a trained policy (``wavefront-rl correct RUN_DIR --bench ...``).

The policy sees what it saw in training: the bench environment
(:class:`~wavefront_rl.bench.gym_env.BenchEnv`) uses the run's DM action scale and Strehl
definition, and refuses a bench whose detector or DM the policy's networks cannot take.
One episode of ``frames`` steps: the first frame is the flat DM's, then every frame is the
policy's correction of the one before.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..runs.config import ConfigError
from ..runs.policy import Policy
from .gym_env import BenchEnv


def check_policy_fits(policy: Policy, env: BenchEnv) -> None:
    """``ConfigError`` (one line) unless the bench's layout is the policy's training layout."""
    trained, bench = policy.env_params, env.params
    for name in ("detector_pixels", "n_actuators", "normalization"):
        if getattr(trained, name) != getattr(bench, name):
            raise ConfigError(f"the bench's {name} is {getattr(bench, name)!r} but the policy was "
                              f"trained with {getattr(trained, name)!r}")


def correct(policy: Policy, address: str, frames: int, log=None, timeout_s: float = 1.0,
            tries: int = 3, slew_nm: float | None = None,
            on_frame: Callable[[int, dict], None] | None = None) -> dict:
    """Correct the bench's aberration with ``policy`` for ``frames`` steps.

    Parameters
    ----------
    policy : Policy
        A trained policy (:func:`wavefront_rl.load_policy`).
    address : str
        The bench server, e.g. ``"tcp://127.0.0.1:5555"``.
    frames : int
        Corrections to make (>= 1), after the flat DM's frame.
    log : str or Path, optional
        HDF5 frame log to write (every frame, the flat one included).
    timeout_s, tries : float, int
        Reply timeout and attempts per request.
    slew_nm : float, optional
        Slew limit of the safety layer, nm RMS per step.
    on_frame : callable, optional
        ``on_frame(i, info)`` after frame ``i`` (0: the flat DM), ``info`` the environment's.

    Returns
    -------
    dict
        ``frames``, ``strehl_flat`` (measured with the flat DM), ``strehl_final``,
        ``strehl_best``, ``strehl_last10_mean``, ``strehl_measured`` (every frame's),
        ``limited_commands``, ``wall_s`` and ``frames_per_s``.
    """
    if not (isinstance(frames, int) and frames >= 1):
        raise ConfigError(f"frames must be an integer >= 1, got {frames!r}")
    p = policy.env_params
    env = BenchEnv(address, episode_length=frames, action_scale_nm=policy.action_scale_nm,
                   strehl_definition=p.strehl_definition, timeout_s=timeout_s, tries=tries,
                   slew_nm=slew_nm, log=log)
    with env, env.bench.on_signals():
        check_policy_fits(policy, env)
        m2 = p.image_size
        m = p.detector_pixels
        obs, info = env.reset()
        strehls = [info["strehl_measured"]]
        if on_frame is not None:
            on_frame(0, info)
        start = time.perf_counter()
        for i in range(1, frames + 1):
            action = policy(obs[:m2].reshape(m, m), obs[m2:2 * m2].reshape(m, m), obs[2 * m2:])
            obs, _, _, _, info = env.step(action)
            strehls.append(info["strehl_measured"])
            if on_frame is not None:
                on_frame(i, info)
        wall = time.perf_counter() - start
        limited = env.bench.counts["limited"]
    return {"frames": frames, "strehl_flat": strehls[0], "strehl_final": strehls[-1],
            "strehl_best": max(strehls[1:]), "strehl_last10_mean": float(np.mean(strehls[-10:])),
            "strehl_measured": strehls, "limited_commands": int(limited), "wall_s": wall,
            "frames_per_s": frames / wall if wall > 0 else float("inf")}
