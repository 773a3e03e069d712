"""The sweeps' analyses (wavefront_rl.experiments.analyses): small sizes, analytic checks."""

import json

import numpy as np
import pytest

from wavefront_rl.env.params import EnvParams
from wavefront_rl.reproduction import analyses, catalogue
from wavefront_rl.runs import sweep as sweep_engine
from wavefront_rl.runs.config import ConfigError


def _read_strict(path):
    """Parse a JSON file refusing NaN / Infinity (what allow_nan=False promises)."""
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_pv_wrappings_counts_and_growth():
    n = 2000
    out = analyses.pv_wrappings((0.0, 40.0, 120.0, 200.0), n_screens=n, batch_size=1000)
    per = out["per_rms"]
    assert [r["rms_nm"] for r in per] == [0.0, 40.0, 120.0, 200.0]
    for r in per:
        assert sum(r["histogram"]) == n
        assert len(r["histogram"]) == r["wrappings_of_max_pv"] + 1
        assert r["histogram"][-1] > 0  # the maximum's own wrapping holds at least that screen
        assert r["min_episode_length_paper_rule"] == r["wrappings_of_max_pv"] + 1
        assert r["wrappings_of_max_pv"] == int(np.floor(r["pv_waves"]["max"]))
    # no aberration: every screen has zero peak-to-valley, no wrapping
    assert per[0]["histogram"] == [n] and per[0]["pv_waves"]["max"] == 0.0
    wraps = [r["wrappings_of_max_pv"] for r in per]
    assert wraps == sorted(wraps) and wraps[-1] > wraps[1]
    means = [r["pv_waves"]["mean"] for r in per]
    assert means == sorted(means)
    # the peak-to-valley grows about in proportion to the RMS (the tip/tilt cap bends it)
    assert 3.0 < means[3] / means[1] < 5.5
    assert out["n_pupil"] == analyses.PV_N_PUPIL and out["n_screens"] == n


def test_pixel_snr_unaberrated_is_the_global_snr():
    params = EnvParams(rms_nm=0.0, action_scale_nm=50.0)
    out = analyses.pixel_snr(snrs=(10.0, 100.0), n_screens=4, params=params)
    at = {r["snr"]: r for r in out["per_snr"]}
    # the unaberrated in-focus peak is 1 in peak units: its pixel SNR is the SNR, by definition
    for s in (10.0, 100.0):
        for k in ("median", "p25", "p75"):
            assert at[s]["max_pixel_snr_in_focus"][k] == pytest.approx(s, rel=1e-5)
        assert at[s]["max_pixel_snr_diversity"]["median"] < 0.5 * s  # defocused: spread out
    n = at[100.0]["peak_photons"]
    assert n / np.sqrt(n + params.read_noise_e ** 2) == pytest.approx(100.0, rel=1e-12)
    assert set(out["examples"]) == {"10", "100"}
    for ex in out["examples"].values():
        assert np.shape(ex["in_focus"]) == (16, 16) and np.shape(ex["diversity"]) == (16, 16)
    assert out["example_strehl"] == pytest.approx(1.0, abs=1e-5)
    # noise: the SNR-10 example differs from the noise-free image more than the SNR-100 one
    clean = np.asarray(out["example_noise_free"]["in_focus"])
    err = {s: np.abs(np.asarray(out["examples"][s]["in_focus"]) - clean).mean() for s in ("10", "100")}
    assert err["10"] > 3 * err["100"] > 0
    phase = np.asarray(out["example_phase_rad"], dtype=float)  # null (outside the pupil) -> nan
    assert phase.shape == (params.n_pupil, params.n_pupil)
    assert np.isnan(phase[0, 0]) and np.nanmax(np.abs(phase)) == 0.0


def test_uncontrolled_limit():
    full = analyses.uncontrolled_limit(params=EnvParams(n_modes=27, n_actuators=27))
    assert full["strehl"]["mean"] == pytest.approx(1.0, abs=1e-5)
    assert full["uncontrolled_rms_nm"]["mean"] == 0.0
    out = analyses.uncontrolled_limit()  # the uncontrolled_modes run's configuration, 27 / 21
    assert (out["n_modes"], out["n_actuators"], out["n_screens"]) == (27, 21, 100)
    assert out["strehl_definition"] == "on_axis"
    assert 0.5 < out["strehl"]["median"] < 0.95
    assert out["strehl"]["p25"] < out["strehl"]["median"] < out["strehl"]["p75"]
    assert out["strehl_exact"]["median"] == pytest.approx(out["strehl"]["median"], abs=1e-4)
    assert 125.0 < out["total_rms_nm"]["median"] < 145.0  # paper: about 135 nm in all
    assert out["run_final_benchmark_strehl"] is None


def test_run_analyses_missing_runs(tmp_path):
    sweep = sweep_engine.Sweep("missing", "-", "runs never trained", (),
                         analyses=("rms_generalisation", "snr_generalisation"))
    paths = analyses.run_analyses(sweep, tmp_path, quick=True)
    assert set(paths) == {"rms_generalisation", "snr_generalisation"}
    rms = _read_strict(tmp_path / "sweeps" / "missing" / "rms_generalisation.json")
    assert rms["status"] == "missing runs" and rms["runs"] == {}
    assert rms["missing_runs"] == ["wide_action_scale", "rms_lambda6", "rms_lambda3"]
    assert rms["quick"] is True and rms["n_screens"] == analyses.QUICK_SIZES["rms_screens"]
    snr = _read_strict(paths["snr_generalisation"])
    assert snr["missing_runs"] == ["reference", "snr_10", "snr_drawn"]
    assert snr["crossover"]["snr"] is None
    # an analysis that fails is written as an error, the others still run, then it is raised
    bad = sweep_engine.Sweep("bad", "-", "-", (), analyses=("no_such_analysis", "rms_generalisation"))
    with pytest.raises(ConfigError):
        analyses.run_analyses(bad, tmp_path, quick=True)
    assert _read_strict(tmp_path / "sweeps" / "bad" / "no_such_analysis.json")["status"] == "error"
    assert _read_strict(tmp_path / "sweeps" / "bad" / "rms_generalisation.json")["status"] == "missing runs"


def test_crossover_interpolation():
    snrs = (3.0, 10.0, 30.0, 100.0)
    # reference behind at 3 and 10, ahead from 30: crosses where the difference is 0
    assert analyses._crossover(snrs, [0.1, 0.3, 0.6, 0.9], [0.2, 0.4, 0.5, 0.6]) == pytest.approx(
        float(np.exp(np.log(10) + 0.5 * np.log(3))))
    assert analyses._crossover(snrs, [0.9] * 4, [0.1] * 4) is None  # ahead everywhere
    assert analyses._crossover(snrs, [0.1] * 4, [0.9] * 4) is None  # never ahead


@pytest.mark.slow  # whole trainings or multi-start fits: 20-50 s of CPU; make test-all and CI run it
def test_snr_generalisation_end_to_end(tmp_path):
    from wavefront_rl.runs.programs import train_program
    from wavefront_rl.runs.policy import evaluate_policy, load_policies

    cfg = catalogue.SWEEPS["snr"].runs[2].resolve(quick=catalogue.QUICK)  # reference, quick: 2 tiny updates
    train_program([(cfg, tmp_path / "reference")], progress=False)
    out = analyses.snr_generalisation(tmp_path, snrs=(10, 100), n_episodes=8)
    assert out["status"] == "missing runs" and out["missing_runs"] == ["snr_10", "snr_drawn"]
    assert out["n_episodes"] == 8 and out["snr_test"] == [10.0, 100.0]
    ref = out["runs"]["reference"]
    assert ref["seeds"] == [0] and ref["complete"] and ref["trained_snr"] == 100.0
    assert [r["snr"] for r in ref["results"]] == [10.0, 100.0]
    for r in ref["results"]:
        assert set(r["strehl"]) == {"mean", "median", "p25", "p75"}
        assert 0.0 <= r["strehl"]["p25"] <= r["strehl"]["p75"] <= 1.0
        assert set(r["strehl_per_seed_mean"]) == {"0"}
    assert out["crossover"]["snr"] is None and out["crossover"]["difference_mean"] is None
    # the traced-number episode scores as evaluate_policy does (same screens and noise)
    policy = load_policies(tmp_path / "reference")[0]
    direct = evaluate_policy(policy, policy.env_params.replace(snr=10.0), n_screens=8, seed=0)
    assert ref["results"][0]["strehl_per_seed_mean"]["0"] == pytest.approx(
        direct["strehl"]["mean"], abs=1e-5)
    analyses.write_analysis(out, tmp_path / "out.json")
    assert _read_strict(tmp_path / "out.json")["runs"]["reference"]["seeds"] == [0]
    # the same agent run past its trained length: its first 4 steps are the 4-step episode's
    # (same screens and noise; a longer horizon changes nothing before it), then 2 more
    longer = analyses.longer_episodes(tmp_path, n_steps=6, n_screens=8)
    assert longer["status"] == "missing runs" and "episode_length_1" in longer["missing_runs"]
    rec = longer["runs"]["reference"]
    assert rec["trained_length"] == 4 and [s["step"] for s in rec["strehl_per_step"]] == list(range(1, 7))
    four = evaluate_policy(policy, n_screens=8, seed=0)["strehl_per_step_mean"]
    np.testing.assert_allclose([s["strehl_per_seed_mean"]["0"] for s in rec["strehl_per_step"][:4]],
                               four, atol=1e-5)
    sr4 = rec["strehl_per_step"][3]
    assert sr4["strehl"]["mean"] == pytest.approx(four[-1], abs=1e-5) and sr4["screen_std"] > 0
    # the wrapped end states are counted on the same residuals as evaluate_policy's
    wrap4 = evaluate_policy(policy, n_screens=8, seed=0)["wrapping"]
    assert sr4["wrapped_screens"] == pytest.approx(wrap4["wrapped_screens"])
    assert sr4["half_wave_screens"] == pytest.approx(wrap4["half_wave_screens"])
    for step in rec["strehl_per_step"]:
        assert 0.0 <= step["wrapped_screens"] <= 1.0 and 0.0 <= step["half_wave_screens"] <= 1.0
        assert (step["strehl_wrapped_mean"] is None) == (step["wrapped_screens"] == 0.0)
    with pytest.raises(ConfigError, match="n_steps must be an integer >= 1"):
        analyses.longer_episodes(tmp_path, n_steps=0)
    with pytest.raises(ConfigError, match="longer_episodes is not defined for sweep 'pv_table'"):
        analyses.compute_analysis("longer_episodes", tmp_path, quick=True, sweep_name="pv_table")
    analyses.write_analysis(longer, tmp_path / "longer.json")
    assert _read_strict(tmp_path / "longer.json")["runs"]["reference"]["trained_length"] == 4
