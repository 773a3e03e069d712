"""Training on the actuator mirror (dm="gaussian"): the benchmark's fitting-limit entries, a tiny
PPO and a tiny NAF run end to end (CLI and train_run), their files, and the saved policies."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wavefront_rl
from wavefront_rl.cli import main
from wavefront_rl.env import benchmark, core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.runs.config import read_config_file, resolve
from wavefront_rl.runs.policy import evaluate_policy
from wavefront_rl.runs.rundir import BENCH_COLUMNS, csv_columns, prepare_run_dir
from wavefront_rl.runs.trainer import train_run

P = EnvParams(dm="gaussian", dm_actuators_across=8, detector_pixels=32)
#: The 8 x 8 mirror's mean fitting-limit SR on the 100 benchmark screens (docs/actuator_dm.md,
#: from lsq_linear on the host).
LIMIT_8X8 = 0.8924
ENV = ["--set", "env.dm=gaussian", "--set", "env.dm_actuators_across=8",
       "--set", "env.detector_pixels=32", "--no-progress"]


def test_fitting_limit_strehl_and_diagnostics_match_the_host_fit():
    screens = benchmark.benchmark_screens(P)[:6]
    limit = np.asarray(jax.jit(core.fitting_limit_strehl, static_argnums=1)(screens, P))
    action = core.perfect_action(screens, P)
    diag = benchmark.correction_diagnostics(screens, action[None], P)
    for i in range(6):
        fit = core.fitting_limit(screens[i], P)
        assert limit[i] == pytest.approx(fit["strehl"], abs=1e-3)
        assert float(diag["residual_rms_nm"][i]) == pytest.approx(fit["rms_nm"], rel=1e-3)
    # tip/tilt: the residual's Noll 2-3 projection; a residual of pure tip is all tip/tilt
    tip = jnp.zeros((1, P.n_modes)).at[0, 0].set(50.0)
    d = benchmark.correction_diagnostics(tip, jnp.zeros((1, 1, P.n_actuators)), P)
    assert float(d["residual_rms_nm"][0]) == pytest.approx(50.0, rel=1e-3)
    assert float(d["residual_rms_nm_no_tiptilt"][0]) < 0.5
    assert float(d["image_offset_px"][0]) == pytest.approx(
        4 * P.pixels_per_lambda_over_d * 50.0 / P.wavelength_nm, rel=1e-3)
    assert np.isnan(float(diag["clip_fraction_tiptilt"]))  # actuators: no tip/tilt command
    beyond = benchmark.correction_diagnostics(screens, 2.0 * jnp.ones((1, 6, 60)), P)
    assert float(beyond["clip_fraction_higher"]) == 1.0
    with pytest.raises(ValueError, match="dm='gaussian'"):
        core.fitting_limit_strehl(screens, EnvParams())


def test_zernike_runs_keep_their_columns():
    cfg = resolve(read_config_file("reference"))
    assert not set(benchmark.LIMIT_COLUMNS) & set(csv_columns(cfg))
    g = resolve(read_config_file("reference"), ["env.dm=gaussian", "env.detector_pixels=32"])
    cols = csv_columns(g)
    assert cols[4:4 + len(BENCH_COLUMNS) + 2] == BENCH_COLUMNS + benchmark.LIMIT_COLUMNS


def _check_run(run_dir, agent):
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(r["bench_fitting_limit_strehl_mean"] != "" for r in rows)
    for r in rows:
        sr, limit = float(r["bench_strehl_mean"]), float(r["bench_fitting_limit_strehl_mean"])
        frac = float(r["bench_strehl_fraction_of_limit_mean"])
        assert np.isfinite([sr, limit, frac, float(r["bench_residual_rms_nm"])]).all()
        assert limit == pytest.approx(LIMIT_8X8, abs=1e-3)
        assert 0 < frac < 1 and 0.5 * sr / limit < frac < 2 * sr / limit
        assert r["bench_clip_fraction_tiptilt"] == ""  # actuators: none is tip/tilt
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["agent"] == agent and summary["complete"]
    last = summary["final_benchmark_strehl_per_seed"]["0"]
    assert last["bench_strehl_fraction_of_limit_mean"] == float(
        rows[-1]["bench_strehl_fraction_of_limit_mean"])
    assert summary["final_benchmark_fraction_of_limit_across_seeds"]["mean"] == pytest.approx(
        last["bench_strehl_fraction_of_limit_mean"])
    assert summary["benchmark_fitting_limit_strehl_mean"] == pytest.approx(LIMIT_8X8, abs=1e-3)
    policy = wavefront_rl.load_policy(run_dir)
    assert policy.env_params.dm == "gaussian" and policy.env_params.n_actuators == 60
    obs, _ = core.reset_batch(jax.random.PRNGKey(3), 4, policy.env_params)
    act = policy.act_batch(np.asarray(obs))
    assert act.shape == (4, 60) and np.all(np.isfinite(act))
    return policy, rows


@pytest.mark.slow  # a whole training on the actuator mirror: 112-115 s on the loaded 2-core machine
def test_tiny_ppo_trains_on_the_actuator_mirror(tmp_path):
    out = tmp_path / "ppo"
    assert main(["train", *ENV, "--total-steps", "128", "--output", str(out),
                 "--set", "ppo.num_envs=8", "--set", "ppo.num_steps=8",
                 "--set", "ppo.minibatch_size=32", "--set", "ppo.n_epochs=1",
                 "--set", "ppo.hidden_sizes=[32]"]) == 0
    policy, rows = _check_run(out, "ppo")
    assert len(rows) == 2
    r = evaluate_policy(policy)  # the benchmark: the same screens and numbers as training
    assert len(r["fitting_limit_strehl_per_screen"]) == 100
    assert r["fitting_limit_strehl"]["mean"] == pytest.approx(
        float(rows[-1]["bench_fitting_limit_strehl_mean"]), abs=1e-5)
    assert r["strehl_fraction_of_limit"]["mean"] == pytest.approx(
        float(rows[-1]["bench_strehl_fraction_of_limit_mean"]), abs=1e-5)


@pytest.mark.slow  # a whole training on the actuator mirror: 112-115 s on the loaded 2-core machine
def test_tiny_naf_trains_on_the_actuator_mirror(tmp_path):
    cfg = resolve(read_config_file("reference"), [
        "env.dm=gaussian", "env.dm_actuators_across=8", "env.detector_pixels=32",
        "offpolicy.num_envs=8", "offpolicy.steps_per_update=4", "offpolicy.gradient_steps=2",
        "offpolicy.minibatch_size=32", "offpolicy.learning_starts=32", "offpolicy.buffer_size=1000",
        "offpolicy.critic_hidden_sizes=[32]", "offpolicy.actor_hidden_sizes=[32]",
        "offpolicy.total_timesteps=96"], agent="naf")
    prepare_run_dir(tmp_path / "naf", cfg)
    summary = train_run(cfg, tmp_path / "naf", progress=False)
    assert summary["updates"] == 3
    _check_run(tmp_path / "naf", "naf")


@pytest.mark.slow
def test_dm_scaling_quick_sweep(tmp_path):
    """``wavefront-rl sweep dm_scaling --quick``: every mirror trains and the table is written
    (about 100 s on the loaded 2-core machine)."""
    from wavefront_rl.studies import dm_scaling

    assert main(["sweep", "dm_scaling", "--quick", "--output", str(tmp_path), "--no-progress"]) == 0
    with open(tmp_path / "sweeps" / "dm_scaling" / "scaling.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["run"] for r in rows] == list(dm_scaling.MIRRORS)
    assert [int(r["commands"]) for r in rows] == [21] * 5  # 21 Zernike-fit modes of each mirror
    assert (tmp_path / "sweeps" / "dm_scaling" / "scaling.png").stat().st_size > 10_000
    limits = [float(r["fitting_limit_strehl_mean"]) for r in rows]
    assert limits[0] == 1.0 and limits[1] == pytest.approx(LIMIT_8X8, abs=1e-3)
    assert limits[1] < limits[2] < limits[3] < limits[4] < 1.0  # more actuators fit better
    for r in rows:
        assert int(r["timesteps"]) == 96
        frac = float(r["fraction_of_limit_mean"])
        assert 0 < frac < 1 and frac == pytest.approx(
            float(r["strehl_mean"]) / float(r["fitting_limit_strehl_mean"]), rel=0.3)
