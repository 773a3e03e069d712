"""Frame logs in HDF5: every frame a bench gave, appendable, flushed every frame.

Layout of a log (``h5py``)::

    /in_focus          (N, M, M) float32   in-focus image, unaberrated in-focus peak units
    /diversity         (N, M, M) float32   diversity image, same units
    /command_nm        (N, n_actuators) float32   DM command during the exposure, nm RMS
    /action            (N, n_actuators) float32   action asked for (NaN for a reset frame)
    /reward            (N,) float32        reward of the frame (-(1 - SR)^(2/5))
    /strehl_measured   (N,) float32        Strehl ratio read from the in-focus image
    /timestamp_s       (N,) float64        bench's Unix time at the end of the exposure
    /received_s        (N,) float64        client's Unix time when the frame arrived
    /exposure_s        (N,) float64
    /frame_index       (N,) int64          the camera's frame counter
    /episode, /step    (N,) int64          episode number, step in it (0: the reset frame)
    /truncated         (N,) bool           the episode ended with this frame
    attributes: format, frames (rows complete), action_scale_nm, strehl_definition,
                description (JSON of the bench's description) and each of its keys

Robustness: the datasets are resizable (chunked by frame); a row is written to every dataset,
then ``frames`` is raised and the file flushed, so a process killed at any moment leaves a file
whose first ``frames`` rows are complete; opening it again (to read or to append) uses those
and nothing after them.

:func:`transitions` reads a log back as ``(obs, action, reward, next_obs, ...)`` transitions
in the environment's layout, and :func:`replay_batch` stacks them as an off-policy agent's
replay buffer stores them (``wavefront_rl.agents.replay.add``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from . import layout
from .protocol import Frame

FORMAT = "wavefront-rl frame log 1"


def _columns(m: int, n: int) -> dict[str, tuple[tuple, str]]:
    """Each dataset's per-frame shape and dtype."""
    return {"in_focus": ((m, m), "f4"), "diversity": ((m, m), "f4"), "command_nm": ((n,), "f4"),
            "action": ((n,), "f4"), "reward": ((), "f4"), "strehl_measured": ((), "f4"),
            "timestamp_s": ((), "f8"), "received_s": ((), "f8"), "exposure_s": ((), "f8"),
            "frame_index": ((), "i8"), "episode": ((), "i8"), "step": ((), "i8"),
            "truncated": ((), "?")}


class FrameLog:
    """Append frames to an HDF5 log (module docstring); an existing log is continued.

    Parameters
    ----------
    path : str or Path
        The ``.h5`` file (created, or appended to if it exists).
    description : dict
        The bench's description (stored as attributes; must match an existing log's).
    action_scale_nm : float
        nm per action unit of the environment that writes the log.
    strehl_definition : str
        How ``strehl_measured`` is read (``"on_axis"`` or ``"peak"``).
    """

    def __init__(self, path, description: dict, action_scale_nm: float,
                 strehl_definition: str = "on_axis"):
        self.path = Path(path)
        m, n = description["detector_pixels"], description["n_actuators"]
        self._cols = _columns(m, n)
        exists = self.path.exists()
        try:
            self._file = h5py.File(self.path, "a" if exists else "w")
        except OSError as e:
            raise ValueError(f"log must be an HDF5 file this process can write, got {str(path)!r}: {e}") from None
        if exists:
            self._continue(description)
        else:
            self._create(description, action_scale_nm, strehl_definition)
        self.frames = int(self._file.attrs["frames"])
        self.episode = int(self._file["episode"][self.frames - 1]) if self.frames else -1
        self._datasets = {name: self._file[name] for name in self._cols}  # looked up once

    def _create(self, description: dict, action_scale_nm: float, strehl_definition: str) -> None:
        f = self._file
        for name, (shape, dtype) in self._cols.items():
            f.create_dataset(name, (0,) + shape, dtype, maxshape=(None,) + shape, chunks=(1,) + shape)
        f.attrs.update({"format": FORMAT, "frames": 0, "action_scale_nm": float(action_scale_nm),
                        "strehl_definition": strehl_definition,
                        "description": json.dumps(description)})
        for k, v in description.items():
            f.attrs[k] = "none" if v is None else v
        f.flush()

    def _continue(self, description: dict) -> None:
        f = self._file
        if f.attrs.get("format") != FORMAT:
            self._file.close()
            raise ValueError(f"log {str(self.path)!r} is not a frame log ({FORMAT!r}); give a new file")
        old = json.loads(f.attrs["description"])
        if old != description:
            self._file.close()
            raise ValueError(f"log {str(self.path)!r} holds frames of another bench description; "
                             f"give a new file")
        n = int(f.attrs["frames"])
        for name in self._cols:  # drop a row a kill left half-written
            f[name].resize(n, axis=0)

    def append(self, frame: Frame, command_nm, reward: float, strehl: float, episode: int,
               step: int, truncated: bool, action=None, received_s: float | None = None) -> None:
        """Write one frame's row, then raise ``frames`` and flush the file.

        ``command_nm``: the DM command during the exposure (nm RMS); ``action``: the action asked
        for (action units; ``None`` for a reset frame); ``received_s``: the client's Unix time
        of its arrival (default now).
        """
        nan = np.full(self._cols["action"][0], np.nan, np.float32)
        row = {"in_focus": frame.in_focus, "diversity": frame.diversity, "command_nm": command_nm,
               "action": nan if action is None else action, "reward": reward,
               "strehl_measured": strehl, "timestamp_s": frame.timestamp_s,
               "received_s": time.time() if received_s is None else received_s,
               "exposure_s": frame.exposure_s, "frame_index": frame.frame_index,
               "episode": episode, "step": step, "truncated": truncated}
        i = self.frames
        for name, value in row.items():
            d = self._datasets[name]
            d.resize(i + 1, axis=0)
            d[i] = value
        self._file.attrs["frames"] = i + 1
        self._file.flush()
        self.frames = i + 1
        self.episode = episode

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file.id.valid:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def read_log(path) -> tuple[dict[str, np.ndarray], dict]:
    """``(columns, attributes)`` of a log: every dataset's complete rows, and the attributes
    (``description`` parsed back to a dict)."""
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{str(path)!r} is not a frame log ({FORMAT!r})")
        n = int(f.attrs["frames"])
        columns = {name: f[name][:n] for name in f}
        attrs = dict(f.attrs)
    attrs["description"] = json.loads(attrs["description"])
    return columns, attrs


def _env_actions(cols: dict, params) -> np.ndarray:
    """Every row's DM command in action units as the environment put it into the observation:
    the action asked for, clipped to [-1, 1], where the command applied is exactly that
    action's command (the safety layer changed nothing), else the applied command's action (a
    reset frame: the flat DM's). (:class:`~wavefront_rl.bench.gym_env.BenchEnv` does the
    same, so the observations rebuilt here are the agent's, bit for bit.)"""
    out = np.empty(cols["command_nm"].shape, np.float32)
    for i, (asked, applied) in enumerate(zip(cols["action"], cols["command_nm"])):
        if np.all(np.isfinite(asked)) and np.array_equal(layout.command_nm(asked, params), applied):
            out[i] = np.clip(asked, -1.0, 1.0)
        else:
            out[i] = layout.action_of(applied, params)
    return out


def _ranges(rows, frames: int) -> list[tuple[int, int]]:
    """``rows`` (``[(start, stop), ...]``, default the whole log) checked against the log."""
    rows = [(0, frames)] if rows is None else [(int(a), int(b)) for a, b in rows]
    for a, b in rows:
        if not 0 <= a <= b <= frames:
            raise ValueError(f"rows must be ranges (start, stop) with 0 <= start <= stop <= "
                             f"{frames} (the log's frames), got {(a, b)}")
    return rows


def transitions(path, rows=None, **fields) -> Iterator[dict]:
    """The log's transitions in the environment's layout, one dict per step that follows a frame
    of the same episode: ``obs`` (the frame before, with its command), ``action`` (the action
    that made the command applied: the one asked for, or, where the safety layer changed it,
    the applied command in action units), ``reward``, ``next_obs``, ``terminated`` (always
    False) and ``truncated``. The observations are those the environment gave (:func:`_env_actions`).

    ``rows``: ranges ``[(start, stop), ...]`` of log rows to read (default: all); a transition
    needs both its frames in one range. ``fields``: other :class:`~wavefront_rl.env.params.EnvParams`
    fields for the layout (the log's action scale and Strehl definition are used)."""
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{str(path)!r} is not a frame log ({FORMAT!r})")
        attrs = dict(f.attrs)
        ranges = _ranges(rows, int(attrs["frames"]))
        names = ("in_focus", "diversity", "command_nm", "action", "reward", "episode", "step",
                 "truncated")
        parts = [{name: f[name][a:b] for name in names} for a, b in ranges if b > a]
    params = layout.bench_params(json.loads(attrs["description"]), float(attrs["action_scale_nm"]),
                                 strehl_definition=str(attrs["strehl_definition"]), **fields)
    for cols in parts:
        actions = _env_actions(cols, params)

        def obs(i):
            frame = Frame(cols["in_focus"][i], cols["diversity"][i], 0.0, 0.0, 0)
            return layout.observation(frame, actions[i], params)

        for i in range(1, len(cols["step"])):
            if cols["episode"][i] != cols["episode"][i - 1] or cols["step"][i] != cols["step"][i - 1] + 1:
                continue
            yield {"obs": obs(i - 1), "action": actions[i], "reward": np.float32(cols["reward"][i]),
                   "next_obs": obs(i), "terminated": False, "truncated": bool(cols["truncated"][i])}


def replay_batch(path, rows=None) -> dict[str, np.ndarray]:
    """The log's transitions (``rows``: as :func:`transitions`) stacked as an off-policy replay
    buffer stores them: ``{"obs": (n, obs_size), "action": (n, n_actuators), "reward": (n,)}``
    float32, oldest first, for ``wavefront_rl.agents.replay.add(buffer, batch)`` (or
    ``offpolicy.train_gymnasium(..., replay=batch)``)."""
    ts = list(transitions(path, rows))
    if not ts:
        raise ValueError(f"log {str(path)!r} holds no transition (no two frames of one episode)")
    return {k: np.stack([t[k] for t in ts]).astype(np.float32) for k in ("obs", "action", "reward")}
