"""Shared fixtures: one tiny CLI training for every test that only needs *a* finished run."""

import os

import pytest

#: A run that trains in seconds: the quick config (3 modes), 10 updates of 400 steps per seed.
TINY = ["--config", "quick", "--total-steps", "4000", "--no-progress",
        "--set", "ppo.num_envs=8", "--set", "ppo.num_steps=50", "--set", "ppo.minibatch_size=100"]
#: The seeds of the shared run; tests that train their own run use as many seeds, so that they
#: reuse its compiled update (jit caches by configuration and number of seeds).
TINY_SEEDS = "0,1"


def trained_once(tmp_path_factory, name, args):
    """The folder of ``wavefront-rl train ARGS --output <folder>``, trained once for the whole
    test session: under pytest-xdist the first worker that asks trains it while holding a file
    lock, and the others wait for it and reuse it, instead of each worker training its own."""
    from filelock import FileLock

    from wavefront_rl.cli import main

    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # one process: nothing to share
        out = tmp_path_factory.mktemp(name) / "run"
        assert main(["train", *args, "--output", str(out)]) == 0
        return out
    # the workers' base folders (popen-gw0, ...) share a parent that is new for each session
    out = tmp_path_factory.getbasetemp().parent / f"shared_{name}" / "run"
    with FileLock(str(out.parent) + ".lock"):
        if not (out / "summary.json").is_file():  # written last, once the run is complete
            out.parent.mkdir(exist_ok=True)
            assert main(["train", *args, "--output", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """Directory of one finished ``wavefront-rl train`` run of :data:`TINY` (seeds 0, 1, with
    TensorBoard logs), trained once per session (:func:`trained_once`). Read it only: a test
    that writes into a run (evaluate's default output, a corrupted checkpoint, a resume) copies
    it first with ``shutil.copytree(tiny_run, tmp_path / "run")``."""
    return trained_once(tmp_path_factory, "tiny_run", [*TINY, "--seeds", TINY_SEEDS, "--tensorboard"])


def pytest_collection_modifyitems(config, items):
    """Run the tests marked slow first (in their usual order), the rest after.

    With ``pytest -n 2 --maxschedchunk 1`` (the Makefile) the workers take one test at a time in
    this order, so the long tests start early and the many short ones fill in around them: both
    workers finish together instead of one running a long test alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def bench_server(tmp_path_factory):
    """One ``wavefront-rl bench serve`` process (the quick config, watchdog 1 s, faults
    allowed) for the bench tests of the session (``tests/bench_support.py``). A test that takes
    control gives it back (``release``) before it ends."""
    from bench_support import Server

    server = Server(tmp_path_factory.mktemp("bench"))
    try:
        server.wait_up()
        yield server
    finally:
        server.stop()
