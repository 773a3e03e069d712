"""The committed reference run (results/reference) still loads and scores what it recorded."""

import json
from pathlib import Path

import pytest

from wavefront_rl.runs.policy import evaluate_policy, load_policies

RUN = Path(__file__).resolve().parents[1] / "results" / "reference"


def test_committed_reference_reproduces_its_final_benchmark_strehl():
    """Every seed's final policy, evaluated now on the benchmark, gives the mean SR that the
    training recorded in summary.json to 1e-4: a change of the simulator, the benchmark screens
    or noise, or the checkpoint format that moves published numbers fails here."""
    summary = json.loads((RUN / "summary.json").read_text())
    assert summary["complete"]
    recorded = summary["final_benchmark_strehl_per_seed"]
    policies = load_policies(RUN)
    assert [str(p.seed) for p in policies] == list(recorded)
    assert policies[0].env_params.strehl_definition == "on_axis"
    for policy in policies:
        r = evaluate_policy(policy)
        assert r["strehl"]["mean"] == pytest.approx(recorded[str(policy.seed)]["bench_strehl_mean"], abs=1e-4)
