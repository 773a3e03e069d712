"""The Ray executor of the sweep runner, on a local two-CPU Ray started by the test."""

import csv
import json
import os

import pytest

from wavefront_rl.runs.config import read_config_file, resolve
from wavefront_rl.runs.executors import run_programs
from wavefront_rl.runs.programs import ProgramsFailed

# the test extra installs Ray (CI runs this module); the guard is for machines without it
ray = pytest.importorskip("ray")

# two programs of two tiny updates each: most of the time is Ray's start and XLA's compilation
pytestmark = pytest.mark.slow

#: Two updates of 32 steps, one seed (the sweeps' --quick profile).
QUICK = ["ppo.num_envs=8", "ppo.num_steps=4", "ppo.minibatch_size=16", "ppo.n_epochs=1"]


def tiny_config(*overrides):
    return resolve(read_config_file("quick"), [*QUICK, *overrides], seeds=[0], total_steps=64)


@pytest.fixture(scope="module")
def local_ray():
    # On a loaded machine Ray's agents can take longer to start than the raylet waits for their
    # port files by default (the raylet then aborts and ray.init fails): give them 3 minutes.
    # ray.init also gives the new node a fixed 30 s to register, which such a machine can miss:
    # try three times.
    with pytest.MonkeyPatch.context() as mp:
        for name, value in (("RAY_raylet_start_wait_time_s", "180"),
                            ("RAY_agent_register_timeout_ms", "180000")):
            mp.setenv(name, os.environ.get(name, value))
        for attempt in range(3):
            try:
                ray.init(num_cpus=2, include_dashboard=False)
                break
            except Exception:
                ray.shutdown()
                if attempt == 2:
                    raise
    yield ray
    ray.shutdown()


def assert_complete(run_dir, updates=2):
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"] is True
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) == 1 + updates  # header + one row per update (one seed)


def test_two_programs_train_as_ray_tasks(local_ray, tmp_path):
    a, b = tmp_path / "quick", tmp_path / "snr30"
    programs = [[(tiny_config(), a)], [(tiny_config("snr=30.0"), b)]]
    results = run_programs(programs, executor="ray")
    assert local_ray.is_initialized()  # the caller's Ray is left running
    assert [len(r) for r in results] == [1, 1]
    assert all(r[0]["complete"] for r in results)
    for run_dir in (a, b):
        assert_complete(run_dir)


def test_failed_program_is_reported_after_the_others(local_ray, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    good, bad = tmp_path / "good_run", blocker / "broken_run"
    programs = [[(tiny_config(), bad)], [(tiny_config(), good)]]
    with pytest.raises(ProgramsFailed) as info:  # a failure of the runs, not of the config
        run_programs(programs, executor="ray")
    message = str(info.value)
    assert "1 of 2 program(s) failed" in message
    assert "broken_run" in message and "cannot write the run directory" in message
    assert "good_run" not in message
    assert_complete(good)  # the other program still ran to the end
