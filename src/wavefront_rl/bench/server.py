"""Serve any :class:`~wavefront_rl.bench.protocol.Bench` over ZeroMQ (a REP socket).

One client controls the bench at a time: the first to send a request of
:data:`~wavefront_rl.bench.messages.CONTROL_TYPES` takes control, and keeps it until it sends
``release`` or falls silent for longer than ``watchdog_s``; any other client then gets a
one-line ``busy`` error for those requests (``describe`` and ``state`` are open to all).

Watchdog. When the controlling client has sent nothing for ``watchdog_s`` seconds (it crashed,
was killed, lost the network), the server flattens the DM (the zero command) and frees the
bench. The next request from that client gets a ``watchdog`` error once, with nothing applied,
so that it knows the DM is flat before it sends another command (the safety layer then
re-limits its slew from the flat DM and sends it again).

Errors. A malformed message, a wrong shape or dtype, a NaN or out-of-stroke command, a schema
mismatch, a second client, a bench failure: each gets an error reply of one line
(:func:`~wavefront_rl.bench.messages.error`) and the server goes on serving.

Shutdown. :func:`serve_until_signal` serves until SIGINT or SIGTERM, then flattens the DM and
closes the socket.
"""

from __future__ import annotations

import signal
import sys
import time
from typing import Callable

import numpy as np
import zmq

from .._checks import is_real, require
from . import messages
from .messages import CONTROL_TYPES, MessageError
from .protocol import Bench, FrameDropped, check_command, validate_description


def _log(line: str) -> None:
    print(f"wavefront-rl bench: {line}", file=sys.stderr, flush=True)


class BenchServer:
    """A bench behind a ZeroMQ REP socket (module docstring).

    Parameters
    ----------
    bench : Bench
        The driver (e.g. :class:`~wavefront_rl.bench.simulated.SimulatedBench`).
    address : str
        ZeroMQ endpoint to bind, e.g. ``"tcp://*:5555"``.
    watchdog_s : float
        Seconds of silence from the controlling client after which the DM is flattened and the
        bench freed (> 0).
    allow_faults : bool
        Whether ``inject_fault`` requests reach the bench (only for a simulated bench, in tests).
    log : callable
        ``log(line)`` for the server's events (start, control, watchdog, stop); default stderr.
    """

    def __init__(self, bench: Bench, address: str = "tcp://*:5555", watchdog_s: float = 2.0,
                 allow_faults: bool = False, log: Callable[[str], None] = _log):
        require(is_real(watchdog_s) and watchdog_s > 0, "watchdog_s", "a number > 0 (s)", watchdog_s)
        self.bench = bench
        self.description = validate_description(bench.describe())
        self.watchdog_s = float(watchdog_s)
        self.allow_faults = allow_faults
        self.log = log
        self.command_nm = np.zeros(self.description["n_actuators"], np.float32)
        self.controller: str | None = None
        self._last_seen = 0.0
        self._tripped: dict[str, float] = {}  # client -> its silence when the watchdog fired
        self.counts = {"requests": 0, "errors": 0, "frames": 0, "watchdog_trips": 0}
        self.last_flatten = None  # why the DM was last flattened: watchdog, release, shutdown
        self._stop = False
        self._context = zmq.Context()
        self._socket = self._context.socket(zmq.REP)
        self._socket.setsockopt(zmq.LINGER, 0)
        try:
            self._socket.bind(address)
        except zmq.ZMQError as e:
            self._socket.close()
            self._context.term()
            raise ValueError(f"address must be a ZeroMQ endpoint this machine can bind "
                             f"(e.g. tcp://*:5555), got {address!r}: {e}") from None
        self.address = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._handlers = {"describe": self._describe, "state": self._state, "apply": self._apply,
                          "grab": self._grab, "step": self._step,
                          "introduce_aberration": self._introduce, "inject_fault": self._fault,
                          "ping": lambda h, a: ({}, {}), "release": self._release}

    # -- the loop -------------------------------------------------------------------------------

    def serve(self) -> None:
        """Answer requests until :meth:`stop` (checked, with the watchdog, every tick)."""
        tick_ms = max(1, int(1000 * min(0.05, self.watchdog_s / 5)))
        self.log(f"serving {self.description['name']} bench on {self.address} "
                 f"(watchdog {self.watchdog_s:g} s)")
        while not self._stop:
            # a request already waiting counts as the client's sign of life, however long this
            # process was kept from reading it; the watchdog looks at the silence between them
            if self._socket.poll(tick_ms):
                frames = self._socket.recv_multipart(copy=True)
                self._socket.send_multipart(self.handle(frames))
            self.check_watchdog()

    def stop(self) -> None:
        """Make :meth:`serve` return after the request in hand (safe from a signal handler)."""
        self._stop = True

    def close(self, reason: str = "shutdown") -> None:
        """Flatten the DM, then close the socket."""
        self.flatten(reason)
        self._socket.close()
        self._context.term()

    # -- requests -------------------------------------------------------------------------------

    def handle(self, frames: list[bytes]) -> list[bytes]:
        """The reply to one request (never raises: errors become one-line error replies)."""
        self.counts["requests"] += 1
        try:
            header, arrays = messages.decode(frames)
            kind = header["type"]
            if kind not in self._handlers:
                raise MessageError("bad_request", f"message type must be one of "
                                                  f"{', '.join(self._handlers)}, got {kind!r}")
            if kind in CONTROL_TYPES:
                self._take_control(header, kind)
            fields, out = self._handlers[kind](header, arrays)
            return messages.encode({"type": "ok", **fields}, out)
        except Exception as e:  # noqa: BLE001 - every failure is a reply, the server goes on
            self.counts["errors"] += 1
            return messages.error(*self._error_code(e))

    @staticmethod
    def _error_code(e: Exception) -> tuple[str, str]:
        if isinstance(e, MessageError):
            return e.code, str(e)
        if isinstance(e, FrameDropped):
            return "dropped", str(e)
        if isinstance(e, (ValueError, NotImplementedError)):
            return "refused", str(e) or type(e).__name__
        return "bench", f"{type(e).__name__}: {e}"

    def _take_control(self, header: dict, kind: str) -> None:
        client = header.get("client")
        if not (isinstance(client, str) and client):
            raise MessageError("bad_request", f"a {kind!r} request needs 'client', a non-empty string id")
        now = time.monotonic()
        if self.controller is not None and self.controller != client:
            raise MessageError("busy", f"bench is controlled by client {self.controller} (last "
                                       f"request {now - self._last_seen:.2f} s ago); it frees on "
                                       f"release or after {self.watchdog_s:g} s of silence")
        if self.controller is None:
            self.log(f"client {client} takes control")
        self.controller, self._last_seen = client, now
        if client in self._tripped and kind != "release":
            silence = self._tripped.pop(client)
            raise MessageError("watchdog", f"the watchdog flattened the DM after {silence:.2f} s "
                                           f"without a request from this client; nothing was "
                                           f"applied: send the command again")

    def check_watchdog(self) -> None:
        """Flatten the DM and free the bench if the controlling client is silent too long."""
        if self.controller is None:
            return
        silence = time.monotonic() - self._last_seen
        if silence > self.watchdog_s:
            self.log(f"watchdog: client {self.controller} silent for {silence:.2f} s: DM flattened")
            self._tripped[self.controller] = silence
            self.counts["watchdog_trips"] += 1
            self.controller = None
            self.flatten("watchdog")

    def flatten(self, reason: str) -> None:
        """Send the zero command to the DM (a bench failure is logged, not raised)."""
        try:
            self.bench.apply(np.zeros_like(self.command_nm))
            self.command_nm = np.zeros_like(self.command_nm)
            self.last_flatten = reason
        except Exception as e:  # noqa: BLE001 - the caller must go on (a shutdown, the watchdog)
            self.log(f"could not flatten the DM ({reason}): {type(e).__name__}: {e}")

    # -- the handlers: (header, arrays) -> (reply fields, reply arrays) ------------------------

    @staticmethod
    def _need(arrays: dict, name: str, kind: str) -> np.ndarray:
        if name not in arrays:
            raise MessageError("bad_request", f"a {kind!r} request needs the array {name!r} "
                                              f"(got {sorted(arrays) or 'none'})")
        return arrays[name]

    def _describe(self, header, arrays):
        return {"description": self.description}, {}

    def _state(self, header, arrays):
        silence = None if self.controller is None else time.monotonic() - self._last_seen
        return ({"controller": self.controller, "silence_s": silence, "watchdog_s": self.watchdog_s,
                 "last_flatten": self.last_flatten, **self.counts},
                {"command_nm": self.command_nm})

    def _apply(self, header, arrays, kind="apply"):
        d = self.description
        c = check_command(self._need(arrays, "command_nm", kind), d["n_actuators"], d["stroke_limit_nm"])
        self.bench.apply(c)
        self.command_nm = c
        return {}, {}

    def _grab(self, header, arrays):
        self.counts["frames"] += 1
        f = self.bench.grab()
        return ({"timestamp_s": f.timestamp_s, "exposure_s": f.exposure_s, "frame_index": f.frame_index},
                {"in_focus": f.in_focus, "diversity": f.diversity, "command_nm": self.command_nm})

    def _step(self, header, arrays):
        self._apply(header, arrays, "step")
        return self._grab(header, arrays)

    def _introduce(self, header, arrays):
        if not self.description["supports_aberration"]:
            raise NotImplementedError("this bench cannot introduce aberrations "
                                      "(its description says supports_aberration false)")
        self.bench.introduce_aberration(self._need(arrays, "coeffs_nm", "introduce_aberration"))
        return {}, {}

    def _fault(self, header, arrays):
        if not (self.allow_faults and hasattr(self.bench, "inject_fault")):
            raise NotImplementedError("this server takes no inject_fault requests (start it with "
                                      "--allow-faults, on a simulated bench)")
        opts = {k: header[k] for k in ("frames", "mode", "value_nm") if k in header}
        self.bench.inject_fault(header.get("kind"), **opts)
        return {}, {}

    def _release(self, header, arrays):
        self.log(f"client {self.controller} releases the bench: DM flattened")
        self.controller = None
        self.flatten("release")
        return {}, {}


def serve_until_signal(server: BenchServer) -> str:
    """Serve until SIGINT or SIGTERM, then flatten the DM and close; returns the signal's name."""
    received = []

    def on_signal(signum, frame):
        received.append(signal.Signals(signum).name)
        server.stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.serve()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        server.close("shutdown")
        name = received[0] if received else "exit"
        server.log(f"stopped ({name}): DM flattened (last command max |c| = "
                   f"{float(np.max(np.abs(server.command_nm))):g} nm)")
    return name
