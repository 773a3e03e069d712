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

    def __init__(self, args, cache, command="train"):
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu",
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        # SIGINT back to its default in the child: a pytest-xdist worker ignores it, and a
        # process that inherits an ignored SIGINT rightly leaves it ignored
        self.proc = subprocess.Popen([sys.executable, "-m", "wavefront_rl.cli", command, *args],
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


@pytest.mark.slow  # a fresh compilation: about 10 s
@pytest.mark.parametrize("sig", [signal.SIGINT])  # a second SIGTERM: the same path (Stop, below)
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
        assert rc == 128 + sig  # 130 for SIGINT, 143 for SIGTERM, as a shell reports them
        p.wait_for("stopping now", timeout=5)
    finally:
        p.kill()
    # no update completed: no checkpoint to write (a resume starts from the same initial
    # state), the run resumable from update 0
    assert not (out / "checkpoint.msgpack").exists() and (out / "config.toml").is_file()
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


def _wait_for_file(path, p, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        assert p.proc.poll() is None, "the child ended early:\n" + "\n".join(l for _, l in p.lines)
        assert time.monotonic() < end, f"{path} did not appear within {timeout} s"
        time.sleep(0.02)


@pytest.mark.slow  # a cold start-up, signalled a moment in: about 10 s
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_start_up_is_acknowledged_and_obeyed_at_once(tmp_path, sig):
    """Cold (a cache of its own, empty): the child is building its train state, compiling its
    first programs in the main thread, when the signal comes; before, nothing was printed and
    the signal waited for the compilation in hand to return."""
    out = tmp_path / "run"
    p = _Process([*QUICK, "--output", str(out)], tmp_path / "cache")
    try:
        _wait_for_file(out / "config.toml", p, timeout=120)  # the set-up has begun
        time.sleep(0.3)
        sent = time.monotonic()
        p.proc.send_signal(sig)
        acknowledged = p.wait_for("stopping now (no training in progress)", timeout=10)
        rc = p.proc.wait(timeout=10)
        stopped = time.monotonic()
    finally:
        p.kill()
    assert acknowledged - sent < 2.0, f"acknowledged after {acknowledged - sent:.1f} s"
    assert stopped - sent < 3.0, f"stopped after {stopped - sent:.1f} s"
    assert rc == 128 + sig
    assert not any("Traceback" in line for _, line in p.lines)
    # the run directory holds its configuration only (and the lock file, released by the
    # system at the exit): --resume starts it from update 0
    assert sorted(f.name for f in out.iterdir()) in (["config.toml"], ["config.toml", "train.lock"])


@pytest.mark.slow  # a fresh compilation: about 10 s
def test_a_single_sigterm_ends_the_run_within_its_grace_period(tmp_path, signal_cache):
    """What a supervisor sends (timeout, systemd, a scheduler): out within GRACE_S plus the
    saving, exit code 143, the last completed update on disk, even while the first update is
    still compiling (before, the run waited for the whole update)."""
    from wavefront_rl.runs.signals import GRACE_S

    out = tmp_path / "run"
    # 8 x more environments than QUICK: another compiled program, longer to build and run
    p = _Process([*QUICK, "--set", "ppo.num_envs=512", "--set", "ppo.minibatch_size=3200",
                  "--total-steps", "128000", "--output", str(out)], signal_cache)
    try:
        p.wait_for("compiling the training program", timeout=120)
        time.sleep(0.5)
        sent = time.monotonic()
        p.proc.send_signal(signal.SIGTERM)
        acknowledged = p.wait_for(f"within {GRACE_S:g} s", timeout=10)
        rc = p.proc.wait(timeout=GRACE_S + 20)
        stopped = time.monotonic()
    finally:
        p.kill()
    assert acknowledged - sent < 2.0
    assert stopped - sent < GRACE_S + 5.0, f"stopped {stopped - sent:.1f} s after the SIGTERM"
    assert rc == 143
    # the last completed update on disk (update 0, the initial state, needs no checkpoint)
    kept = (json.loads((out / "checkpoint.json").read_text())["update"]
            if (out / "checkpoint.json").exists() else 0)
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + kept  # header + one row per completed update of its seed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True


def test_a_sigterm_in_training_waits_its_grace_period_then_stops_now(monkeypatch):
    """The decisions of :class:`Stop` without a process: a first SIGINT asks to stop after the
    update in hand, a SIGTERM also sets ``now`` once GRACE_S is over, a second signal at once;
    while saving, a signal only asks that no further training start."""
    from wavefront_rl.runs import signals

    monkeypatch.setattr(signals, "GRACE_S", 0.2)
    stop = signals.Stop()
    stop.set_phase("training")
    stop.receive(signal.SIGTERM)
    assert stop.requested.is_set() and not stop.now.is_set()
    assert stop.now.wait(2.0) and stop.exit_code == 143
    stop = signals.Stop()
    stop.set_phase("training")
    stop.receive(signal.SIGINT)
    time.sleep(0.3)
    assert stop.requested.is_set() and not stop.now.is_set() and stop.exit_code == 130
    stop.receive(signal.SIGINT)
    assert stop.now.is_set()
    stop = signals.Stop()
    stop.set_phase("training")
    stop.receive(signal.SIGTERM)
    stop.receive(signal.SIGTERM)
    assert stop.now.is_set() and stop.exit_code == 143
    stop = signals.Stop()
    stop.set_phase("saving")
    stop.receive(signal.SIGINT)  # the saving goes on; no further training starts
    assert stop.requested.is_set() and not stop.now.is_set()


def test_one_ctrl_c_ends_a_sweep_after_the_current_program(tmp_path, monkeypatch):
    """The local executor trains no further program once one was interrupted (before, the
    next programs of the sweep ran), and the sweep says that running it again resumes it."""
    from wavefront_rl.runs import executors
    from wavefront_rl.runs import sweep as sweep_engine

    trained = []

    def train_program(program, progress=True, stop_at_steps=None):
        trained.append(program)
        return [{"interrupted": True} for _ in program]

    monkeypatch.setattr(executors, "train_program", train_program)
    programs = [[(None, tmp_path / name)] for name in ("a", "b", "c")]
    results = executors.run_programs(programs, progress=False)
    assert trained == programs[:1] and results == [[{"interrupted": True}]]

    monkeypatch.setattr(executors, "run_programs",
                        lambda programs, **kw: [[{"interrupted": True} for _ in programs[0]]])
    sweep = sweep_engine.Sweep("tiny", "test", "one run", (
        sweep_engine.SweepRun("a", ("snr=none",), (0,), 8000, "quick"),))
    with pytest.raises(sweep_engine.SweepInterrupted,
                       match=f"run it again to resume: wavefront-rl sweep tiny --output {tmp_path}"):
        sweep_engine.run_sweep(sweep, tmp_path, progress=False)
