"""Ctrl-C and SIGTERM, obeyed from the first second.

:func:`listening` hands SIGINT and SIGTERM to a thread of their own: the C-level handler
writes each signal's number to a socket (:func:`signal.set_wakeup_fd`) even while the main
thread is inside XLA's compilation, where a Python handler would wait for it to return; the
thread reads it, says on stderr at once what the signal will do, and acts on it by phase:

* ``"setup"`` (a command starting, a sweep between its programs): nothing is trained that the
  run directories lack, so with ``exit_in_setup`` (the command line) the process exits at once,
  with code 128 + the signal's number, once a file being written (:meth:`Stop.writing`) is
  complete; otherwise the request waits for the next training, which then stops before its
  first update.
* ``"training"`` (:mod:`wavefront_rl.runs.trainer`): the first SIGINT stops the training after
  the update in hand; the first SIGTERM too if that update completes within :data:`GRACE_S`,
  otherwise at :data:`GRACE_S`, the update in flight abandoned (what a supervisor's SIGTERM
  asks: out within its grace period); a second signal stops it at once. Either way the last
  completed update is saved (checkpoint, policy, summary) before the process exits.
* ``"saving"``: signals are acknowledged and wait for the save to finish (no further training
  starts: a sweep stops after it).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading

#: Seconds a first SIGTERM waits for the update in hand before the training stops without it
#: (the last completed update is then saved: a few seconds more).
GRACE_S = 5.0

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stop:
    """The signals a process received and what they ask; shared by the listening thread, the
    trainer (:mod:`wavefront_rl.runs.trainer`) and the executors."""

    def __init__(self, exit_in_setup: bool = False):
        self.exit_in_setup = exit_in_setup
        self.signums: list[int] = []
        self.requested = threading.Event()  # a first signal: stop after the update in hand
        self.now = threading.Event()        # a second one, or a SIGTERM's grace period over
        self.phase = "setup"
        self.last_update = None             # of the training in progress, for the messages
        self._phase_lock = threading.Lock()
        self._writing = threading.Lock()

    @property
    def signum(self) -> int | None:
        """The first signal received (``None``: none)."""
        return self.signums[0] if self.signums else None

    @property
    def exit_code(self) -> int:
        """The shell's code for a process ended by the first signal: 130 (SIGINT), 143 (SIGTERM)."""
        return 128 + (self.signum or signal.SIGINT)

    @contextlib.contextmanager
    def writing(self):
        """Around a file write that an exit must not cut in half."""
        with self._writing:
            yield

    def set_phase(self, phase: str) -> None:
        """``"setup"``, ``"training"`` or ``"saving"`` (see the module docstring)."""
        with self._phase_lock:
            self.phase = phase

    def receive(self, signum: int) -> None:
        """Act on a signal (in the listening thread)."""
        with self._phase_lock:
            self.signums.append(signum)
            line, exit_now = self._decide(signum, signal.Signals(signum).name)
        _say(line)
        if exit_now:
            self._exit()

    def _decide(self, signum: int, name: str) -> tuple[str, bool]:
        self.requested.set()  # whatever the phase: no further training starts
        if self.phase == "saving":
            return f"{name}: saving the last completed update, a moment", False
        first = len(self.signums) == 1
        if self.phase == "setup":
            if self.exit_in_setup:
                return f"{name}: stopping now (no training in progress)", True
            return f"{name}: stopping before the next training", False
        if not first:
            self.now.set()
            kept = "" if self.last_update is None else f", keeping update {self.last_update}"
            return f"{name} again: stopping now{kept}", False
        if signum == signal.SIGTERM:
            timer = threading.Timer(GRACE_S, self.now.set)
            timer.daemon = True
            timer.start()
            return (f"{name}: stopping after the current update if it ends within {GRACE_S:g} s, "
                    "else without it (again to stop now)"), False
        return f"{name}: stopping after the current update (again to stop now)", False

    def _exit(self) -> None:
        with self._writing:  # a file being written is completed first
            sys.stderr.flush()
            os._exit(self.exit_code)


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


_current: Stop | None = None


def current() -> Stop | None:
    """The process's :class:`Stop` while :func:`listening` is in effect, else ``None``."""
    return _current


def _listen(receiver: socket.socket, stop: Stop) -> None:
    while True:
        try:
            data = receiver.recv(64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            if signum in SIGNALS:
                stop.receive(signum)


def _ignore(signum, frame):  # the listening thread acts on it: see the module docstring
    pass


@contextlib.contextmanager
def listening(exit_in_setup: bool = False):
    """Hand SIGINT and SIGTERM to a listening thread while the block runs (see the module
    docstring); yields the :class:`Stop`. From the main thread only (else it yields ``None``
    and changes nothing); SIGINT is left alone when the parent had it ignored (a background
    job, a pytest-xdist worker). Nested, the outer one stays in effect."""
    global _current
    if _current is not None:
        yield _current
        return
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    stop = Stop(exit_in_setup)
    handled = [s for s in SIGNALS
               if not (s == signal.SIGINT and signal.getsignal(s) is not signal.default_int_handler)]
    receiver, sender = socket.socketpair()
    sender.setblocking(False)
    previous_fd = signal.set_wakeup_fd(sender.fileno(), warn_on_full_buffer=False)
    previous = {s: signal.signal(s, _ignore) for s in handled}
    thread = threading.Thread(target=_listen, args=(receiver, stop), name="wavefront-rl-signals",
                              daemon=True)
    thread.start()
    _current = stop
    try:
        yield stop
    finally:
        _current = None
        for s, handler in previous.items():
            signal.signal(s, handler)
        signal.set_wakeup_fd(previous_fd)
        sender.close()
        receiver.shutdown(socket.SHUT_RDWR)
        thread.join(1.0)
        receiver.close()
