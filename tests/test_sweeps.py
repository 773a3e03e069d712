"""Named sweeps: every one loads and plans; a numeric sweep in one program equals its separate
runs; an interrupted sweep resumes without redoing finished runs; the quick profiles run."""

import json

import jax
import numpy as np
import pytest

from wavefront_rl.agents import ppo
from wavefront_rl.cli import main
from wavefront_rl.env.benchmark import benchmark_evaluator
from wavefront_rl.env.params import EnvParams
from wavefront_rl.reproduction import catalogue
from wavefront_rl.runs import rundir, trainer
from wavefront_rl.runs import sweep as sweep_engine
from wavefront_rl.runs.config import ConfigError

ENV = EnvParams(n_modes=3, n_actuators=3, action_scale_nm=60.0)
CFG = ppo.PPOConfig(num_envs=8, num_steps=4, minibatch_size=16, n_epochs=1, total_timesteps=96)
EVAL = benchmark_evaluator(ppo.policy_mean, ENV.canonical())


@pytest.mark.parametrize("name", list(catalogue.SWEEPS))
def test_every_sweep_resolves_and_plans(name, tmp_path):
    sweep = catalogue.get_sweep(name)
    for quick in (False, True):
        planned, programs = sweep_engine.plan(sweep, tmp_path, quick=quick, all_runs=True)
        assert [p.status for p in planned] == ["new"] * len(sweep.runs)
        # every run in exactly one program; members of a program share shapes and code
        names = sorted(p.run.name for prog in programs for p in prog)
        assert names == sorted({r.name for r in sweep.runs})
        for prog in programs:
            assert len({trainer.program_key(p.cfg) for p in prog}) == 1
    assert len({r.name for r in sweep.runs}) == len(sweep.runs)


def test_sweeps_batch_numeric_runs_into_few_programs(tmp_path):
    # SNR values share a program; noise-free and the drawn SNR are other code
    _, programs = sweep_engine.plan(catalogue.get_sweep("snr"), tmp_path, all_runs=True)
    assert sorted(len(p) for p in programs) == [1, 1, 5]
    # the 50 cells of the episode-length table (RMS x length) are one program
    _, programs = sweep_engine.plan(catalogue.get_sweep("pv_table"), tmp_path, all_runs=True)
    assert [len(p) for p in programs] == [50]


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_numeric_sweep_in_one_program_equals_separate_runs():
    """Seed 0 at SNR 100 and seed 1 at SNR 30 in one vmapped program against two single runs:
    the same keys, so the same metrics and parameters to float rounding. (Two members with
    the SNR swept: the program of the interrupted-sweep test, compiled once for both.)"""
    envs = [ENV, ENV.replace(snr=30.0)]
    seeds = [0, 1]
    together, h = ppo.train(ppo.init(seeds, envs, CFG, evaluate=EVAL), num_updates=2)
    assert together.swept == ("env.snr",)
    for i, (seed, env) in enumerate(zip(seeds, envs)):
        alone, h1 = ppo.train(ppo.init([seed], env, CFG, evaluate=EVAL), num_updates=2)
        for k in ("bench_strehl_mean", "train_reward_mean", "policy_loss", "value_loss"):
            np.testing.assert_allclose([m[k][i] for m in h], [m[k][0] for m in h1],
                                       rtol=1e-4, atol=1e-6, err_msg=k)
        for x, y in zip(jax.tree.leaves(together.params), jax.tree.leaves(alone.params)):
            np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y)[0], rtol=1e-4, atol=1e-5)


def test_runs_differing_in_numbers_share_one_compilation():
    """Only the numbers differ, so a run at another SNR, RMS or learning rate reuses the
    compiled update (its static part holds placeholders)."""
    a = ppo.init([0], ENV, CFG, evaluate=EVAL)
    b = ppo.init([0], ENV.replace(snr=10.0, rms_nm=80.0), CFG.replace(learning_rate=3e-4),
                 evaluate=EVAL)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert float(b.numbers["env"]["snr"][0]) == 10.0
    assert float(b.numbers["ppo"]["learning_rate"][0]) == pytest.approx(3e-4)
    # Another length and schedule: the host loop's config differs (so the in-memory jit cache
    # traces again), but the traced schedule leaves the compiled program the same, and the
    # persistent compilation cache serves it.
    c = ppo.init([0], ENV, CFG.replace(total_timesteps=960, lr_schedule="constant"), evaluate=EVAL)
    assert c.cfg.num_updates == 30 and int(c.numbers["ppo"]["total_timesteps"][0]) == 960
    lower = lambda s: jax.jit(ppo._update_all.__wrapped__).lower(s.replace(evaluate=None)).as_text()
    assert lower(a) == lower(c)
    # the traced schedule gives the compiled-in rates bit for bit, linear and constant
    traced = jax.jit(lambda u, n: ppo.learning_rate_at(u, CFG, n))
    for cfg in (CFG, c.cfg.replace(lr_schedule="constant"), CFG.replace(total_timesteps=100)):
        for u in (0, 1, 2, 5):
            assert float(traced(u, cfg.numbers())) == float(ppo.learning_rate_at(u, cfg))


def test_traced_numbers_keep_their_meaning():
    """The schedule's name becomes 1 / 0 and the step count an exact int32 (float32 would
    round 10,000,001 to 10,000,000 and change the update count's last learning rate)."""
    from wavefront_rl.agents import offpolicy

    for cfg in (CFG, offpolicy.OffPolicyConfig()):
        n = cfg.replace(lr_schedule="constant", total_timesteps=10_000_001).numbers()
        assert n["lr_schedule"].dtype == np.float32 and float(n["lr_schedule"]) == 0.0
        assert float(cfg.replace(lr_schedule="linear").numbers()["lr_schedule"]) == 1.0
        assert n["total_timesteps"].dtype == np.int32 and int(n["total_timesteps"]) == 10_000_001
        assert set(n) == set(cfg.numeric_fields + cfg.shared_numeric_fields)
        assert all(n[k].dtype == np.float32 for k in n if k not in cfg.number_converters)


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_swept_episode_length_and_drawn_snr_train():
    """Episode lengths 1 and 3 in one program (a per-member auto-reset), and an SNR drawn per
    episode: the environments' step counters and SNRs are what the members ask for."""
    state = ppo.init([0, 0], [ENV.replace(episode_length=1), ENV.replace(episode_length=3)], CFG,
                     evaluate=EVAL)
    assert state.horizon == 3 and state.swept == ("env.episode_length",)
    state, h = ppo.train(state, num_updates=2)
    # 4 steps per update, 2 updates: length 1 resets every step, length 3 is at step 8 mod 3 = 2
    assert np.all(np.asarray(state.env_state.time[0]) == 0)
    assert np.all(np.asarray(state.env_state.time[1]) == 8 % 3)
    assert all(np.all(np.isfinite(m["bench_strehl_mean"])) for m in h)
    drawn = ppo.init([0], ENV.replace(snr=10.0, snr_max=1000.0), CFG, evaluate=EVAL)
    snr = np.asarray(drawn.env_state.snr[0])
    assert snr.min() >= 10.0 and snr.max() <= 1000.0 and snr.std() > 10.0


def test_a_drawn_snr_run_is_benchmarked_at_its_lower_bound():
    """The benchmark is fixed screens and noise: a run whose SNR is drawn per episode is scored
    at its lowest SNR (``snr``), the same number as a fixed-SNR run there, not at a drawn one."""
    from wavefront_rl.env.benchmark import benchmark_metrics

    w = 2.0 * jax.random.normal(jax.random.PRNGKey(3), (ENV.observation_size, ENV.n_actuators))

    def act(obs):  # a policy that reads the images, so that the noise level shows
        return jax.numpy.tanh(obs @ w)

    keys = ("bench_strehl_mean", "bench_strehl_measured_mean")
    fixed, drawn, high = ({k: float(m[k]) for k in keys} for m in (
        benchmark_metrics(act, ENV.replace(snr=snr, snr_max=snr_max))
        for snr, snr_max in ((10.0, None), (10.0, 1000.0), (1000.0, None))))
    assert drawn == pytest.approx(fixed, abs=1e-6)
    # and the score does depend on the SNR (0.203 at SNR 10 against 0.177 at 1000 here)
    assert abs(high["bench_strehl_mean"] - fixed["bench_strehl_mean"]) > 0.01


def test_members_must_share_structure():
    with pytest.raises(ValueError, match="n_modes"):
        ppo.init([0, 1], [ENV, ENV.replace(n_modes=4)], CFG)
    with pytest.raises(ValueError, match="distinct"):
        ppo.init([0, 0], [ENV, ENV], CFG)


def _tiny_sweep():
    extra = ("n_modes=3", "n_actuators=3")
    return sweep_engine.Sweep("tiny", "test", "two SNRs and a noise-free run", (
        sweep_engine.SweepRun("a", extra + ("snr=100.0",), (0,), 64, "quick"),
        sweep_engine.SweepRun("b", extra + ("snr=30.0",), (0,), 64, "quick"),
        sweep_engine.SweepRun("c", extra + ("snr=none",), (0,), 64, "quick"),
    ), quick=catalogue.QUICK)


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_interrupted_sweep_resumes_without_redoing_finished_runs(tmp_path, monkeypatch):
    sweep = _tiny_sweep()
    planned, programs = sweep_engine.plan(sweep, tmp_path, quick=True)
    assert sorted(len(p) for p in programs) == [1, 2]
    # "c" finishes; "a" and "b" are interrupted after their first update
    noisy = next(p for p in programs if len(p) == 2)
    from wavefront_rl.runs.programs import prepare_program, train_program

    train_program([(p.cfg, p.run_dir) for p in planned if p.run.name == "c"], progress=False)
    prepare_program([(p.cfg, p.run_dir) for p in noisy])
    trainer.train_runs([(p.cfg, p.run_dir) for p in noisy], progress=False, max_updates=1)
    status = {p.run.name: (p.status, p.update) for p in sweep_engine.plan(sweep, tmp_path, quick=True)[0]}
    assert status == {"a": ("resume", 1), "b": ("resume", 1), "c": ("complete", 2)}
    first_rows = rundir.read_metrics(tmp_path / "a")
    c_metrics = (tmp_path / "c" / "metrics.csv").read_bytes()
    c_mtime = (tmp_path / "c" / "metrics.csv").stat().st_mtime_ns

    trained = []
    real = trainer.train_runs
    monkeypatch.setattr(trainer, "train_runs", lambda runs, **kw: trained.append(
        [d.name for _, d in runs]) or real(runs, **kw))
    planned = sweep_engine.run_sweep(sweep, tmp_path, quick=True, progress=False)
    assert trained == [["a", "b"]]  # "c" was not trained again
    assert [p.status for p in planned] == ["complete"] * 3
    assert (tmp_path / "c" / "metrics.csv").stat().st_mtime_ns == c_mtime
    assert (tmp_path / "c" / "metrics.csv").read_bytes() == c_metrics
    rows = rundir.read_metrics(tmp_path / "a")
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert rows[0]["bench_strehl_mean"] == first_rows[0]["bench_strehl_mean"]
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["complete"] and summary["timesteps"] == 64


def test_sweep_refuses_a_folder_holding_another_run(tmp_path):
    sweep = _tiny_sweep()
    other = sweep.runs[1].resolve(quick=sweep.quick)
    rundir.prepare_run_dir(tmp_path / "a", other)
    with pytest.raises(ConfigError, match="different run"):
        sweep_engine.plan(sweep, tmp_path, quick=True)


def test_sweep_cli_list_dry_run_and_errors(tmp_path, capsys):
    assert main(["sweep", "--list"]) == 0
    out = capsys.readouterr().out
    for name in catalogue.SWEEPS:
        assert name in out
    assert main(["sweep", "snr", "--dry-run", "--all-runs", "--output", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "snr_drawn" in out and "3 program(s)" in out
    # without --all-runs, SNR 10 (its claims) trains first and the rest waits
    assert main(["sweep", "snr", "--dry-run", "--output", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 program(s)" in out and out.count("waiting") == 5
    assert [ln.split()[1] for ln in out.splitlines() if ln.startswith("snr_10 ")] == ["new"]
    assert main(["sweep", "nope"]) == 2
    assert "unknown sweep 'nope'" in capsys.readouterr().err
    assert main(["sweep", "snr", "--stop-at-steps", "0"]) == 2
    assert "--stop-at-steps must be" in capsys.readouterr().err


#: Where each sweep's section of the report is (the sweeps of section 5.1 and 5.2 share some).
REPORT_SECTION = {"reference": "5.1", "episode_length": "5.2", "pv_table": "5.2", "n_modes": "5.3",
                  "rms_generalisation": "5.4", "snr": "5.5", "uncontrolled_modes": "5.6"}
#: The sweeps in two groups of about equal cost, one test each (so that the two test workers
#: share them); the sweeps of a group run into one folder, those sharing the reference run
#: together, as a user would run them.
QUICK_GROUPS = (("reference", "n_modes", "snr"),
                ("episode_length", "pv_table", "rms_generalisation", "uncontrolled_modes"))


def test_quick_groups_cover_every_sweep_once():
    assert sorted(sum(QUICK_GROUPS, ())) == sorted(catalogue.SWEEPS) == sorted(REPORT_SECTION)


@pytest.mark.slow  # a few compiled programs per sweep and the analyses: a few minutes per group
@pytest.mark.parametrize("group", QUICK_GROUPS, ids=["with_reference", "others"])
def test_quick_profile_of_every_sweep_runs_end_to_end(group, tmp_path):
    """Each sweep's --quick profile, into one folder as a user would run them (the runs they
    share, such as reference, train once): every run complete, every analysis written; a second
    pass trains nothing; the report built from the folder judges a claim in each sweep's section."""
    for name in group:
        assert main(["sweep", name, "--quick", "--output", str(tmp_path), "--no-progress"]) == 0, name
        for r in catalogue.get_sweep(name).runs:
            summary = json.loads((tmp_path / r.name / "summary.json").read_text())
            assert summary["complete"] and summary["timesteps"] == catalogue.QUICK_STEPS, r.name
        for analysis in catalogue.get_sweep(name).analyses:
            data = json.loads((tmp_path / "sweeps" / name / f"{analysis}.json").read_text())
            assert data["status"] in ("ok", "missing runs"), (name, analysis, data["status"])
    if "reference" in group:  # trained in one program, each with its own schedule
        rates = {r: [float(m["learning_rate"]) for m in rundir.read_metrics(tmp_path / r)]
                 for r in ("reference", "no_lr_decay")}
        assert rates["no_lr_decay"] == pytest.approx([1e-3] * 2, rel=1e-6), rates
        assert rates["reference"][0] < 0.9e-3, rates
    for name in group:
        planned = sweep_engine.run_sweep(catalogue.get_sweep(name), tmp_path, quick=True, progress=False)
        assert {p.status for p in planned} == {"complete"}, name
    assert main(["report", str(tmp_path), "--output", str(tmp_path / "reproduction.md")]) == 0
    md = (tmp_path / "reproduction.md").read_text()
    for name in group:  # a claim judged from the quick runs, not all "not run yet"
        section = md.split(f"## {REPORT_SECTION[name]} ")[1].split("\n## ")[0]
        assert "reproduced" in section, (name, section)


def test_policy_file_alone_loads_the_trained_policies(tiny_run, tmp_path):
    """A committed result keeps policy.msgpack, not the checkpoint: the policies load from it,
    equal to the checkpoint's, and a foreign policy file is refused in one line."""
    import shutil

    from wavefront_rl.runs.policy import load_policies

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    with_ckpt = load_policies(run_dir)
    (run_dir / "checkpoint.msgpack").unlink()
    (run_dir / "checkpoint.json").unlink()
    alone = load_policies(run_dir)
    assert len(alone) == len(with_ckpt) == 2
    for a, b in zip(alone, with_ckpt):
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
            np.testing.assert_array_equal(x, y)
    (run_dir / "policy.msgpack").write_bytes(b"not msgpack")
    with pytest.raises(ConfigError, match="policy.msgpack is corrupt"):
        load_policies(run_dir)


def test_staged_sweep_trains_its_first_stage_first(tmp_path):
    """n_modes trains the 36-mode runs at 4 and 10 steps (the claims) first, lengths 5-9 once
    those are complete."""
    sweep = catalogue.get_sweep("n_modes")
    _, programs = sweep_engine.plan(sweep, tmp_path)
    first = {"n_modes_10", "reference", "n_modes_36", "n_modes_36_length_10"}
    assert {p.run.name for prog in programs for p in prog} == first
    for name in first:  # once the first stage is complete, the rest is selected
        d = tmp_path / name
        rundir.prepare_run_dir(d, next(r for r in sweep.runs if r.name == name).resolve())
        (d / "summary.json").write_text(json.dumps({"complete": True}))
    planned, programs = sweep_engine.plan(sweep, tmp_path)
    assert {p.run.name for prog in programs for p in prog} == {
        f"n_modes_36_length_{n}" for n in range(5, 10)}
    assert not any(p.status == "waiting" for p in planned)
    assert sweep_engine.in_stages(("a",), ("b",))(tmp_path) == {"a"}
