"""The model-mismatch study end to end in its quick profile (studies/model_mismatch.py): every
contender scored on the same screens of a bench, the NAF agent fine-tuned through Gymnasium."""

import json

import pytest

from wavefront_rl.agents.offpolicy import OffPolicyConfig
from wavefront_rl.cli import main
from wavefront_rl.studies import mismatch_figures, model_mismatch


@pytest.mark.slow  # phase diversity and two agents on two benches, a 300-frame fine-tuning: ~60 s
def test_quick_study_scores_every_contender_and_fine_tunes(tmp_path):
    assert main(["sweep", "model_mismatch", "--quick", "--output", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    folder = tmp_path / "out" / "sweeps" / "model_mismatch"
    zero = json.loads((folder / "zero_shot.json").read_text())
    contenders = {c["contender"] for c in zero["cases"]}
    # the committed supervised network and randomised agent too
    assert contenders == {"pd", "ppo", "naf", "supervised", "naf_randomized"}
    nominal = {c["contender"]: c["strehl_mean"] for c in zero["cases"] if c["perturbation"] == "nominal"}
    assert nominal["pd"] > 0.99  # the model is the bench: phase diversity at its best
    worst = {c["contender"]: c["strehl_mean"] for c in zero["cases"]
             if c["perturbation"] == "defocus_error" and c["magnitude"] == 0.2}
    assert worst["pd"] < nominal["pd"] - 0.02  # a 20 % diversity error costs it
    fine = json.loads((folder / "finetune.json").read_text())
    assert {c["start"] for c in fine["cases"]} == {"pretrained", "scratch"}
    for c in fine["cases"]:
        assert 0.0 <= c["strehl_mean"] <= 1.0 and c["frames"] == 300
    table = mismatch_figures.zero_shot_table(zero)
    assert "defocus_error" in table and "phase diversity" in table
    paths = mismatch_figures.write_figures(folder, tmp_path / "figures")
    assert [p.name for p in paths] == ["mismatch_zero_shot.png", "mismatch_finetune.png"]


def test_benches_are_named_and_checked():
    from wavefront_rl.env.params import EnvParams

    b = model_mismatch.bench(EnvParams(), "obscuration", 0.3)
    assert b.mismatch.obscuration == 0.3 and b.nominal() == EnvParams()
    assert model_mismatch.bench(EnvParams(), "realistic", None).mismatch == model_mismatch.REALISTIC
    with pytest.raises(KeyError):
        model_mismatch.bench(EnvParams(), "no_such_error", 1.0)
    cfg = model_mismatch.tuning_config(OffPolicyConfig(algorithm="naf"), 1000)
    assert cfg.learning_starts >= cfg.minibatch_size and cfg.exploration_std == 0.03


def test_a_fine_tuned_agent_is_a_run_directory_with_its_bench(tmp_path):
    """save_finetuned_run writes what load_policy reads, the bench's errors in its config."""
    import jax
    import numpy as np

    import wavefront_rl
    from wavefront_rl.agents import offpolicy
    from wavefront_rl.env.params import EnvParams

    env = model_mismatch.bench(EnvParams(), "obscuration", 0.3)
    algo = model_mismatch.tuning_config(OffPolicyConfig(algorithm="naf"), 1000)
    params = offpolicy.init_params(jax.random.PRNGKey(0), env.observation_size, env.n_actuators, algo)
    run = model_mismatch.save_finetuned_run(tmp_path / "run", params, algo, env, 3,
                                            {"bench_frames": 1000})
    policy = wavefront_rl.load_policy(run)
    assert policy.env_params == env.replace(action_scale_nm=env.resolved_action_scale_nm)
    assert policy.env_params.mismatch.obscuration == 0.3
    assert policy.seed == 3 and json.loads((run / "finetune.json").read_text())["bench_frames"] == 1000
    obs = np.zeros((1, env.observation_size), np.float32)
    want = offpolicy.deterministic_action(params, obs, algo)
    np.testing.assert_allclose(policy.act_batch(obs), want, atol=1e-6)


def test_the_randomised_agent_trains_on_a_bank_with_the_true_strehl():
    from pathlib import Path

    cfg = model_mismatch.randomized_config(Path("results"), n_benches=8, total_steps=10_000)
    assert len(cfg.env.mismatch) == 8 and cfg.env.reward_strehl == "noise_free"
    assert cfg.env.nominal() == cfg.env.replace(mismatch=None) and cfg.seeds == (0,)
    assert cfg.algo.total_timesteps == 10_000


def test_longer_loops_score_each_step_on_the_fine_tuned_agents_bench(tmp_path, monkeypatch):
    """longer_loops runs every contender and the fine-tuned agent on the run's own bench for
    more steps than trained, one SR per step."""
    from pathlib import Path

    import jax

    from wavefront_rl.agents import offpolicy
    from wavefront_rl.env.params import EnvParams
    from wavefront_rl.runs.policy import load_policies

    naf = load_policies(Path("results") / model_mismatch.PRETRAINED_RUN)[0]
    monkeypatch.setattr(model_mismatch, "contenders", lambda results, pd_starts: {
        "ppo": (naf.act_fn, [naf.params], naf.env_params)})  # one cheap zero-shot contender
    env = model_mismatch.bench(EnvParams(), "defocus_error", 0.1)
    algo = model_mismatch.tuning_config(OffPolicyConfig(algorithm="naf"), 1000)
    params = offpolicy.init_params(jax.random.PRNGKey(0), env.observation_size, env.n_actuators, algo)
    run = model_mismatch.save_finetuned_run(
        tmp_path / "run", params, algo, env, 0,
        {"perturbation": "defocus_error", "magnitude": 0.1, "bench_frames": 1000})
    out = model_mismatch.longer_loops(Path("results"), tmp_path, [run], episode_length=6,
                                      n_screens=3, progress=False)
    assert [c["contender"] for c in out["cases"]] == ["ppo", "naf_finetuned"]
    for c in out["cases"]:
        assert len(c["strehl_per_step"]) == 6 and c["bench_frames"] == 1000
    # the pre-trained agent corrects; the untrained network does not
    assert out["cases"][0]["strehl_mean"] > out["cases"][1]["strehl_mean"] + 0.3
    assert json.loads((tmp_path / "longer_loops.json").read_text()) == out
