"""Real bench servers for the tests: ``python -m wavefront_rl.cli bench serve`` on a free port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: The simulated bench of every server test: the quick config (3 modes, 16 x 16 images).
CONFIG = "quick"
SEED = 7
#: The watchdog of the tests' servers, s: short, with room for a loaded 2-core machine.
WATCHDOG_S = 1.0
#: Compiled XLA programs shared by the server processes of one test session.
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(tempfile.gettempdir(),
                                                                     "wavefront-rl-bench-jax-cache")


def subprocess_env() -> dict:
    """The test's environment for a child Python: the same code (PYTHONPATH), CPU, a shared
    compilation cache."""
    src = str(Path(__file__).resolve().parents[1] / "src")
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": src + (os.pathsep + path if path else ""),
            "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": _CACHE,
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A ``wavefront-rl bench serve`` process; its log goes to a file (``log()`` reads it)."""

    def __init__(self, tmp: Path, port: int | None = None, watchdog_s: float = WATCHDOG_S, *extra: str):
        self.port = port or free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.log_path = Path(tmp) / f"server-{self.port}-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "wavefront_rl.cli", "bench", "serve", "--config", CONFIG,
             "--seed", str(SEED), "--address", self.address, "--watchdog-s", str(watchdog_s),
             "--allow-faults", *extra],
            stdout=self._log, stderr=subprocess.STDOUT, env=subprocess_env())

    def wait_up(self, timeout_s: float = 60.0) -> dict:
        """Poll ``describe`` until the server answers; its description."""
        from wavefront_rl.bench.client import BenchClient, BenchTimeout

        c = BenchClient(self.address, timeout_s=0.2, tries=1)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                assert self.proc.poll() is None, f"server exited: {self.log()}"
                try:
                    return c.describe()
                except BenchTimeout:
                    continue
            raise AssertionError(f"server not up after {timeout_s} s: {self.log()}")
        finally:
            c.close()

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def spawn_python(code: str) -> subprocess.Popen:
    """A child Python running ``code`` (text mode, stdin/stdout pipes)."""
    return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=subprocess_env())


def read_line(proc: subprocess.Popen, expected: str, timeout_s: float = 60.0) -> str:
    """The child's first output line starting with ``expected`` (its output so far on failure)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
            break
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if line.startswith(expected):
            return line
    raise AssertionError(f"no line {expected!r} from the child; it said: {''.join(seen)}")
