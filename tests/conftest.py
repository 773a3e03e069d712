"""Shared fixtures: one tiny CLI training for every test that only needs *a* finished run."""

import pytest

#: A run that trains in seconds: the quick config (3 modes), 10 updates of 400 steps per seed.
TINY = ["--config", "quick", "--total-steps", "4000", "--no-progress",
        "--set", "ppo.num_envs=8", "--set", "ppo.num_steps=50", "--set", "ppo.minibatch_size=100"]
#: The seeds of the shared run; tests that train their own run use as many seeds, so that they
#: reuse its compiled update (jit caches by configuration and number of seeds).
TINY_SEEDS = "0,1"


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """Directory of one finished ``wavefront-rl train`` run of :data:`TINY` (seeds 0, 1, with
    TensorBoard logs), trained once per session. Read it only: a test that writes into a run
    (evaluate's default output, a corrupted checkpoint, a resume) copies it first with
    ``shutil.copytree(tiny_run, tmp_path / "run")``."""
    from wavefront_rl.cli import main

    out = tmp_path_factory.mktemp("tiny_run") / "run"
    assert main(["train", *TINY, "--seeds", TINY_SEEDS, "--output", str(out), "--tensorboard"]) == 0
    return out


def pytest_collection_modifyitems(config, items):
    """Run the tests marked slow first (in their usual order), the rest after.

    With ``pytest -n 2 --maxschedchunk 1`` (the Makefile) the workers take one test at a time in
    this order, so the long tests start early and the many short ones fill in around them: both
    workers finish together instead of one running a long test alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
