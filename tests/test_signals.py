"""Stop means stop: Ctrl-C and SIGTERM during a compiled update, with a real process and signal.

The training program is compiled afresh, so that the first update takes many seconds: before
the trainer ran its updates in a worker thread, a signal there was only acted on once the whole
update had returned. The children share a JAX cache that is new for each test session
(:func:`signal_cache`), so that only the first compiles the few hundred small programs of the
start-up; the training program itself is never served from it: the second-signal tests stop
their children during its compilation (nothing is written), and the first-signal test, whose
child does finish it, trains another program (:data:`FIRST_SIGNAL`, other shapes).
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

QUICK = ["--config", "quick", "--set", "ppo.num_envs=64", "--set", "ppo.num_steps=25",
         "--set", "ppo.minibatch_size=400", "--total-steps", "16000"]
#: The first-signal test's training: another number of environments, so another compiled
#: program than :data:`QUICK`'s (which its finished update writes into the shared cache).
FIRST_SIGNAL = [*QUICK, "--set", "ppo.num_envs=32"]


@pytest.fixture(scope="session")
def signal_cache(tmp_path_factory):
    """The JAX cache of the children: empty at the start of each test session, shared by both
    pytest-xdist workers (their base folders share a parent that is new for each session)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return tmp_path_factory.mktemp("signal_cache")
    path = tmp_path_factory.getbasetemp().parent / "signal_cache"
    path.mkdir(exist_ok=True)
    return path


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class _Process:
    """``wavefront-rl train`` in a subprocess, its stderr read line by line with timestamps."""

    def __init__(self, args, cache):
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu",
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        # SIGINT back to its default in the child: a pytest-xdist worker ignores it, and a
        # process that inherits an ignored SIGINT rightly leaves it ignored
        self.proc = subprocess.Popen([sys.executable, "-m", "wavefront_rl.cli", "train", *args],
                                     stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=env, preexec_fn=_default_sigint)
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append((time.monotonic(), line.rstrip()))

    def wait_for(self, text: str, timeout: float) -> float:
        """The time the first stderr line containing ``text`` arrived (fails after ``timeout``)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, line in list(self.lines):
                if text in line:
                    return t
            if self.proc.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.05)
        pytest.fail(f"no line with {text!r} within {timeout} s; stderr:\n"
                    + "\n".join(line for _, line in self.lines))

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.slow  # a fresh compilation each: about 10 s
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_second_signal_during_a_compiled_update_stops_at_once(tmp_path, sig, signal_cache):
    out = tmp_path / "run"
    p = _Process([*QUICK, "--output", str(out)], signal_cache)
    try:
        p.wait_for("compiling the training program", timeout=120)
        time.sleep(0.5)  # inside the first update's compilation now
        sent = time.monotonic()
        p.proc.send_signal(sig)
        acknowledged = p.wait_for("stopping after the current update", timeout=30)
        assert acknowledged - sent < 2.0, "the first signal was not acknowledged at once"
        p.proc.send_signal(sig)
        again = time.monotonic()
        rc = p.proc.wait(timeout=30)
        stopped = time.monotonic()
        assert stopped - again < 5.0, f"the second signal took {stopped - again:.1f} s to stop"
        assert rc == 130
        p.wait_for("stopping now", timeout=5)
    finally:
        p.kill()
    # the last completed update (none yet: the initial state) is kept, resumable
    meta = json.loads((out / "checkpoint.json").read_text())
    assert meta["update"] == 0 and len(meta["sha256"]) == 64
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["complete"] is False


@pytest.mark.slow  # a fresh compilation and one update: about 10 s
def test_first_signal_stops_after_the_update_in_hand(tmp_path, signal_cache):
    out = tmp_path / "run"
    p = _Process([*FIRST_SIGNAL, "--output", str(out)], signal_cache)
    try:
        p.wait_for("compiling the training program", timeout=120)
        time.sleep(0.5)
        p.proc.send_signal(signal.SIGINT)
        p.wait_for("stopping after the current update", timeout=30)
        rc = p.proc.wait(timeout=300)
    finally:
        p.kill()
    assert rc == 130
    meta = json.loads((out / "checkpoint.json").read_text())
    assert meta["update"] == 1  # the update in hand finished and was kept
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 1  # header + one update of one seed
