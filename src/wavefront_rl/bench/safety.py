"""The client's safety layer: what may reach the DM, what a frame must be, and the flat DM on exit.

:class:`SafeBench` wraps a :class:`~wavefront_rl.bench.client.BenchClient` and guarantees:

* **No NaN or inf command** reaches the bench: such a command is refused with a one-line
  ``ValueError`` and the DM keeps its last command.
* **Stroke limit**: every coefficient is clipped to ``[-stroke_nm, stroke_nm]``, at most the
  bench's own ``stroke_limit_nm``.
* **Slew-rate limit** (``slew_nm``): no coefficient moves by more than ``slew_nm`` from the last
  applied command in one step. The flat DM (all zeros) is always allowed: it is the safe state.
  When the server's watchdog has flattened the DM, the server applies nothing and says so;
  the command is limited again from the flat DM and sent again.
* **Frames**: a dropped frame or a saturated one (a pixel at the bench's ``saturation_level``)
  is taken again, ``frame_retries`` times, then :class:`SaturatedFrame` or
  :class:`~wavefront_rl.bench.protocol.FrameDropped`; a frame with NaN or inf pixels is a
  :class:`~wavefront_rl.bench.protocol.BenchFault`.
* **Timeouts**: every request has the client's timeout, retries and reconnection
  (:mod:`wavefront_rl.bench.client`); the last one raises
  :class:`~wavefront_rl.bench.client.BenchTimeout`.
* **The flat DM on exit**: :meth:`SafeBench.close` sends the zero command and releases the
  bench; it runs at interpreter exit (``atexit``), when a ``with SafeBench(...)`` block ends,
  on Ctrl-C (KeyboardInterrupt unwinds through it) and, inside :meth:`SafeBench.on_signals`,
  on SIGTERM. A ``kill -9`` runs nothing: then the server's watchdog flattens the DM.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import signal
import threading

import numpy as np

from .._checks import is_int, is_real, require
from .client import BenchClient, BenchError
from .protocol import BenchFault, Frame, FrameDropped


class SaturatedFrame(RuntimeError):
    """Frames kept coming back saturated after every retry."""


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Limits the safety layer enforces on commands and frames.

    Parameters
    ----------
    stroke_nm : float, optional
        Largest ``|coefficient|`` sent, nm RMS (default, and at most: the bench's stroke limit).
    slew_nm : float, optional
        Largest change of any coefficient from one command to the next, nm RMS (default: none).
    frame_retries : int
        How many times a dropped or saturated frame is taken again (>= 0).
    """

    stroke_nm: float | None = None
    slew_nm: float | None = None
    frame_retries: int = 2

    def __post_init__(self):
        for name in ("stroke_nm", "slew_nm"):
            v = getattr(self, name)
            require(v is None or (is_real(v) and v > 0), name, "None or a number > 0 (nm)", v)
        require(is_int(self.frame_retries) and self.frame_retries >= 0, "frame_retries",
                "an integer >= 0", self.frame_retries)


def limit_command(command_nm, last_nm: np.ndarray, stroke_nm: float,
                  slew_nm: float | None) -> tuple[np.ndarray, bool]:
    """A command within the stroke and slew limits: ``(command, whether it was changed)``.

    Parameters
    ----------
    command_nm : array_like, (n_actuators,)
        The command asked for, nm RMS. ``ValueError`` if it has another shape or holds NaN/inf.
    last_nm : ndarray, (n_actuators,)
        The last command applied, nm RMS.
    stroke_nm : float
        Stroke limit, nm RMS.
    slew_nm : float or None
        Slew limit per command, nm RMS; the all-zero (flat) command is never slew-limited.
    """
    c = np.asarray(command_nm, np.float32)
    if c.shape != last_nm.shape:
        raise ValueError(f"command_nm must have shape {last_nm.shape} (n_actuators, nm RMS), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("command_nm must be finite (no NaN or inf): refused, the DM keeps its last command")
    out = np.clip(c, -stroke_nm, stroke_nm)
    if slew_nm is not None and np.any(out):
        out = last_nm + np.clip(out - last_nm, -slew_nm, slew_nm)
    out = out.astype(np.float32)
    return out, bool(np.any(out != c))


def is_saturated(frame: Frame, level: float) -> bool:
    """Whether any pixel of either image reaches the detector's saturation level."""
    return bool(frame.in_focus.max() >= level or frame.diversity.max() >= level)


class SafeBench:
    """A bench client with the guarantees of the module docstring.

    Parameters
    ----------
    client : BenchClient
    limits : SafetyLimits
    """

    def __init__(self, client: BenchClient, limits: SafetyLimits = SafetyLimits()):
        self.client = client
        self.description = client.describe()
        bench_stroke = float(self.description["stroke_limit_nm"])
        self.stroke_nm = bench_stroke if limits.stroke_nm is None else min(limits.stroke_nm, bench_stroke)
        self.slew_nm = limits.slew_nm
        self.frame_retries = limits.frame_retries
        self.saturation_level = float(self.description["saturation_level"])
        #: The last command applied, nm (where the slew limit starts from).
        self.last_nm = np.asarray(client.state()["command_nm"], np.float32)
        self.counts = {"limited": 0, "dropped": 0, "saturated": 0, "watchdog": 0}
        self._closed = False
        atexit.register(self.close)

    def step(self, command_nm) -> tuple[Frame, np.ndarray, bool]:
        """Apply a command (limited) and take a good frame: ``(frame, applied_nm, limited)``."""
        sent = []

        def send():  # limited from the DM as it is now (flat after a watchdog)
            c, limited = limit_command(command_nm, self.last_nm, self.stroke_nm, self.slew_nm)
            sent[:] = [c, limited]
            return self.client.step(c)

        frame = None
        try:
            frame, _ = self._controlled(send)
        except BenchError as e:
            if e.code != "dropped":  # "dropped": applied, but its frame was lost
                raise
        c, limited = sent
        self.last_nm = c
        self.counts["limited"] += limited
        return self._good_frame(frame), c, limited

    def introduce_aberration(self, coeffs_nm) -> None:
        """Set the bench's static aberration (nm RMS, Noll 2 ..; where the bench can)."""
        self._controlled(lambda: self.client.introduce_aberration(np.asarray(coeffs_nm, np.float32)))

    def _controlled(self, request):
        """``request()``; after a ``watchdog`` error (the DM was flattened and nothing applied)
        the slew limit starts again from the flat DM and the request is sent once more."""
        try:
            return request()
        except BenchError as e:
            if e.code != "watchdog":
                raise
        self.counts["watchdog"] += 1
        self.last_nm = np.zeros_like(self.last_nm)
        return request()

    def grab(self) -> Frame:
        """A good frame with the DM as it is (dropped and saturated ones taken again)."""
        return self._good_frame(self._grab_once())

    def _grab_once(self) -> Frame | None:
        """The next frame, or ``None`` if the bench dropped it."""
        try:
            return self.client.grab()
        except BenchError as e:
            if e.code != "dropped":
                raise
            return None

    def _good_frame(self, frame: Frame | None) -> Frame:
        """``frame`` (``None``: dropped) or, while frames are dropped or saturated, the next
        ones, ``frame_retries`` more at most; a frame with NaN or inf pixels is a fault."""
        for attempt in range(self.frame_retries + 1):
            if frame is None:
                self.counts["dropped"] += 1
            elif is_saturated(frame, self.saturation_level):
                self.counts["saturated"] += 1
            elif not (np.all(np.isfinite(frame.in_focus)) and np.all(np.isfinite(frame.diversity))):
                raise BenchFault(f"frame {frame.frame_index} has NaN or inf pixels")
            else:
                return frame
            if attempt < self.frame_retries:
                frame = self._grab_once()
        tries = self.frame_retries + 1
        if frame is None:
            raise FrameDropped(f"{tries} frames in a row were dropped")
        raise SaturatedFrame(f"{tries} frames in a row reached the saturation level "
                             f"{self.saturation_level:g}: lower the source flux or the exposure")

    def flat(self) -> None:
        """Send the flat (zero) command, whatever the limits."""
        self._controlled(lambda: self.client.apply(np.zeros_like(self.last_nm)))
        self.last_nm = np.zeros_like(self.last_nm)

    def close(self) -> None:
        """Flatten the DM, release the bench and close the connection (idempotent; a failure to
        reach the server is ignored: its watchdog flattens the DM then; after a request that
        timed out, the flat command is tried once, not ``tries`` times)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        with contextlib.suppress(Exception):
            if getattr(self.client, "timed_out", False):
                self.client.tries = 1  # the server did not answer just now: one try, not several
            self.flat()
            self.client.release()
        self.client.close()

    @contextlib.contextmanager
    def on_signals(self):
        """Within this block SIGTERM raises ``SystemExit(143)`` (and Ctrl-C ``KeyboardInterrupt``),
        so that the code unwinds and :meth:`close` flattens the DM. Main thread only; elsewhere
        it does nothing."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return

        def on_term(signum, frame):
            raise SystemExit(128 + signum)

        previous = signal.signal(signal.SIGTERM, on_term)
        try:
            yield self
        except BaseException:
            self.close()
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
