"""A client of :mod:`wavefront_rl.bench.server`: requests with a timeout, retries and reconnection.

Transport: a ZeroMQ REQ socket and the "lazy pirate" pattern. A request waits ``timeout_s``
for its reply; on a timeout the socket (which is then stuck in its send/receive cycle) is
closed and a fresh one connected, and the request is sent again, ``tries`` times in all, after
which :class:`BenchTimeout` says so in one line. The next request connects afresh, so a client
whose server was restarted carries on without being rebuilt. Requests are safe to repeat: a DM
command is absolute, and a repeated ``step`` only takes one more frame.

The client keeps one id (``client_id``, a random one by default) across reconnections, which is
how the server knows it is still the controlling client.

:class:`LocalClient` answers the same requests from a bench in this process (no server, no
ZeroMQ): what a served bench is compared with.

This module only moves messages; what may be sent (stroke and slew limits, NaN guards,
saturated frames, the flat DM on exit) is :mod:`wavefront_rl.bench.safety`'s job.
"""

from __future__ import annotations

import uuid

import numpy as np
import zmq

from .._checks import is_int, is_real, require
from . import messages
from .protocol import Frame, FrameDropped, check_command, validate_description


class BenchError(RuntimeError):
    """The server answered with an error; ``code`` is one of :data:`messages.ERROR_CODES`."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class BenchTimeout(TimeoutError):
    """No reply within the timeout, after every try."""


class BenchClient:
    """Requests to a bench server (module docstring).

    Parameters
    ----------
    address : str
        The server's ZeroMQ endpoint, e.g. ``"tcp://127.0.0.1:5555"``.
    timeout_s : float
        Seconds to wait for each reply (> 0).
    tries : int
        Attempts per request before :class:`BenchTimeout` (>= 1).
    client_id : str, optional
        This client's id for the server (default: a random one).
    """

    def __init__(self, address: str, timeout_s: float = 1.0, tries: int = 3,
                 client_id: str | None = None):
        require(isinstance(address, str) and "://" in address, "address",
                "a ZeroMQ endpoint such as tcp://127.0.0.1:5555", address)
        require(is_real(timeout_s) and timeout_s > 0, "timeout_s", "a number > 0 (s)", timeout_s)
        require(is_int(tries) and tries >= 1, "tries", "an integer >= 1", tries)
        self.address = address
        self.timeout_s = float(timeout_s)
        self.tries = int(tries)
        self.client_id = client_id or uuid.uuid4().hex[:12]
        self.reconnections = 0
        #: Whether the last request went unanswered (:class:`BenchTimeout`).
        self.timed_out = False
        # the process-wide context: never terminated by the garbage collector, which could
        # run a context's term() before an unclosed socket's close() and wait forever
        self._context = zmq.Context.instance()
        self._closed = False
        self._socket = None
        self._description = None

    # -- transport ------------------------------------------------------------------------------

    def _connect(self) -> zmq.Socket:
        s = self._context.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(self.address)
        return s

    def _drop_socket(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def request(self, message_type: str, arrays: dict | None = None, **fields) -> tuple[dict, dict]:
        """Send one request and return the reply's ``(header, arrays)``.

        Raises :class:`BenchError` for an error reply and :class:`BenchTimeout` after ``tries``
        timeouts of ``timeout_s`` each (the socket is re-created after each).
        """
        if self.closed:
            raise RuntimeError(f"this client of {self.address} is closed; make a new BenchClient")
        frames = messages.encode({"type": message_type, "client": self.client_id, **fields}, arrays)
        for _ in range(self.tries):
            if self._socket is None:
                self._socket = self._connect()
            try:
                self._socket.send_multipart(frames)
                replied = self._socket.poll(int(1000 * self.timeout_s))
                reply = self._socket.recv_multipart() if replied else None
            except BaseException:  # Ctrl-C or SIGTERM mid-request: the socket awaits a reply
                self._drop_socket()
                raise
            if reply is not None:
                self.timed_out = False
                header, out = messages.decode(reply)
                if header["type"] == "error":
                    raise BenchError(header.get("code", "bench"), header.get("error", "error"))
                return header, out
            self._drop_socket()  # lazy pirate: a REQ socket that timed out cannot be reused
            self.reconnections += 1
        self.timed_out = True
        raise BenchTimeout(f"no reply from {self.address} within {self.timeout_s:g} s "
                           f"({self.tries} tries); is the bench server running?")

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Close the socket (idempotent); the server keeps the bench for its watchdog time."""
        self._drop_socket()
        self._closed = True

    # -- requests -------------------------------------------------------------------------------

    def describe(self) -> dict:
        """The bench's description (checked, cached after the first call)."""
        if self._description is None:
            self._description = validate_description(self.request("describe")[0]["description"])
        return self._description

    def state(self) -> dict:
        """The server's state: ``controller``, ``silence_s``, ``watchdog_s``, ``last_flatten``,
        counts, and ``command_nm`` (the DM command now applied, nm)."""
        header, arrays = self.request("state")
        state = {k: v for k, v in header.items() if k not in ("type", "schema", "arrays")}
        state["command_nm"] = np.array(arrays["command_nm"])
        return state

    def apply(self, command_nm) -> None:
        """Set the DM (nm RMS, Noll 2 ..), unchecked: use the safety layer for limits."""
        self.request("apply", {"command_nm": command_nm})

    def grab(self) -> Frame:
        """The next frame."""
        return _frame(*self.request("grab"))

    def step(self, command_nm) -> tuple[Frame, np.ndarray]:
        """Apply a command and take the next frame in one round trip: ``(frame, command_nm)``."""
        header, arrays = self.request("step", {"command_nm": command_nm})
        return _frame(header, arrays), np.array(arrays["command_nm"])

    def introduce_aberration(self, coeffs_nm) -> None:
        """Set the bench's static aberration (nm RMS, Noll 2 ..), where it has a way to."""
        self.request("introduce_aberration", {"coeffs_nm": coeffs_nm})

    def inject_fault(self, kind: str, **options) -> None:
        """A simulated fault (a server started with ``--allow-faults``); see
        :meth:`~wavefront_rl.bench.simulated.SimulatedBench.inject_fault`."""
        self.request("inject_fault", kind=kind, **options)

    def ping(self) -> None:
        """Tell the server this client is alive (resets its watchdog)."""
        self.request("ping")

    def release(self) -> None:
        """Give up control: the server flattens the DM."""
        self.request("release")


def _frame(header: dict, arrays: dict) -> Frame:
    return Frame(np.array(arrays["in_focus"], np.float32), np.array(arrays["diversity"], np.float32),
                 float(header["timestamp_s"]), float(header["exposure_s"]), int(header["frame_index"]))


class LocalClient:
    """:class:`BenchClient`'s requests answered by a bench in this process: no server, no
    ZeroMQ, no watchdog (``BenchEnv(client=LocalClient(bench))``).

    What a bench behind a server gives, without the server: the command is checked as the
    server checks it (shape, finite, stroke: a ``refused`` :class:`BenchError`), a dropped frame
    is a ``dropped`` :class:`BenchError` with the command applied, and ``release`` flattens the
    DM. The tests compare a training through a server process with one through this.

    Parameters
    ----------
    bench : Bench
        The driver, e.g. :class:`~wavefront_rl.bench.simulated.SimulatedBench`.
    client_id : str, optional
        This client's id (default: a random one).
    """

    address = "in-process"
    timeout_s = float("inf")
    tries = 1
    reconnections = 0
    timed_out = False

    def __init__(self, bench, client_id: str | None = None):
        self.bench = bench
        self.client_id = client_id or uuid.uuid4().hex[:12]
        self._description = validate_description(bench.describe())
        self._command = np.zeros(self._description["n_actuators"], np.float32)
        self._controller = None
        self._frames = 0
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        self._closed = True

    def _control(self) -> None:
        if self._closed:
            raise RuntimeError("this in-process client is closed; make a new LocalClient")
        self._controller = self.client_id

    def describe(self) -> dict:
        return self._description

    def state(self) -> dict:
        return {"controller": self._controller, "silence_s": None, "watchdog_s": None,
                "last_flatten": None, "frames": self._frames, "command_nm": self._command.copy()}

    def apply(self, command_nm) -> None:
        self._control()
        d = self._description
        try:
            c = check_command(command_nm, d["n_actuators"], d["stroke_limit_nm"])
            self.bench.apply(c)
        except (ValueError, NotImplementedError) as e:
            raise BenchError("refused", str(e)) from None
        self._command = c

    def grab(self) -> Frame:
        self._control()
        self._frames += 1
        try:
            f = self.bench.grab()
        except FrameDropped as e:
            raise BenchError("dropped", str(e)) from None
        return Frame(np.array(f.in_focus, np.float32), np.array(f.diversity, np.float32),
                     float(f.timestamp_s), float(f.exposure_s), int(f.frame_index))

    def step(self, command_nm) -> tuple[Frame, np.ndarray]:
        self.apply(command_nm)
        return self.grab(), self._command.copy()

    def introduce_aberration(self, coeffs_nm) -> None:
        self._control()
        if not self._description["supports_aberration"]:
            raise BenchError("refused", "this bench cannot introduce aberrations (its "
                                        "description says supports_aberration false)")
        try:
            self.bench.introduce_aberration(np.asarray(coeffs_nm, np.float32))
        except ValueError as e:
            raise BenchError("refused", str(e)) from None

    def inject_fault(self, kind: str, **options) -> None:
        self._control()
        self.bench.inject_fault(kind, **options)

    def ping(self) -> None:
        self._control()

    def release(self) -> None:
        self.bench.apply(np.zeros_like(self._command))
        self._command = np.zeros_like(self._command)
        self._controller = None
