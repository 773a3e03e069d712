"""The reproduction report (``wavefront-rl report``) on a small committed results folder.

``tests/fixtures/report_results/`` holds two fake runs (``reference``: 2 seeds, 10 M steps, SR
0.79 at 2 M and 0.9885 at the end; ``uncontrolled_modes``: still training, 4 M of 10 M) and
sweep analyses in the layout of :mod:`wavefront_rl.experiments.analyses`
(``uncontrolled_limit.json`` with median 0.73; ``snr_generalisation.json`` with a crossover at
SNR 17.8 but ``"missing runs"`` (snr_drawn); ``rms_generalisation.json`` with one of its three
agents, ``"missing runs"``; ``pv_wrappings.json`` with two rows; no ``pixel_snr.json``).
"""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from wavefront_rl.cli import main
from wavefront_rl.reproduction import plots, readers
from wavefront_rl.reproduction.readers import msteps
from wavefront_rl.reproduction.report import (CLAIMS, MODES_36_SPEED_SR, SECTIONS, Results, _first_reach,
                                           build_report)

FIXTURE = Path(__file__).parent / "fixtures" / "report_results"


def _rows(md: str) -> dict:
    """``{claim text: (ours, verdict)}`` of the claims table."""
    out = {}
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0][:1] == "5":
            out[cells[1]] = (cells[3], cells[4])
    return out


def test_report_of_the_fixture(tmp_path):
    out = build_report(FIXTURE, tmp_path / "docs" / "reproduction.md")
    md = out.read_text()
    for section, title, _, _ in SECTIONS:
        assert f"## {section} {title}" in md
    rows = _rows(md)
    by_id = {c.id: rows[c.text] for c in CLAIMS}
    assert len(by_id) == len(CLAIMS)
    # "exceeds 0.99": 0.9885 is not reproduced, by its measured difference, with fewer seeds than
    # the paper said so
    ours, verdict = by_id["ref_10M"]
    assert ours == "0.9885 (2 seeds, 10 M)"
    assert verdict == "not reproduced (-0.0015 from 0.99; reference: 2 seeds (paper 5))"
    assert by_id["limit"][1] == "reproduced" and by_id["limit"][0].startswith("median 0.730")
    assert "27-mode RMS: mean 135.1 nm (paper: about 135 nm)" in by_id["limit"][0]
    # not reproduced: 0.79 at 2 M against about 0.9
    assert by_id["ref_2M"][0].startswith("0.7900 at 2 M")
    assert by_id["ref_2M"][1].startswith("not reproduced (-0.1100 from 0.9")
    # not run yet: an absent run, a run still training, an analysis waiting for its runs
    assert by_id["no_lr_decay"][1] == "not run yet (no_lr_decay not trained yet)"
    assert by_id["near_limit"][1] == "not run yet (uncontrolled_modes still training, 4 M of 10 M steps)"
    assert by_id["near_limit"][0].startswith("0.6700 now")
    assert by_id["pixel_snr"][1] == "not run yet (snr/pixel_snr.json not written yet)"
    # the crossover rests on reference and snr_10 only: a missing snr_drawn does not hold it up
    assert by_id["crossover"] == ("crossover at SNR 17.8", "reproduced")
    assert by_id["rms_lower"][1].startswith("not run yet (rms_generalisation/rms_generalisation.json: "
                                            "missing runs: rms_lambda6, rms_lambda3")
    # one row against the rule decides the table claim, its other rows still open
    assert by_id["pv_rule"][1].startswith("not reproduced (40 nm: 1 vs 2; 1 seed per cell; still open: ")
    # every linked figure exists, relative to the Markdown file
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links and all(not Path(p).is_absolute() for p in links)
    for p in links:
        assert (out.parent / p).is_file(), p
    assert "figures/reproduction/5_6_uncontrolled_modes.png" in links
    assert "figures/reproduction/5_2_pv_table.png" in links
    # analyses waiting for some runs still plot the others
    assert {"figures/reproduction/5_4_sr_vs_rms.png", "figures/reproduction/5_5_sr_vs_snr.png"} <= set(links)


def test_run_values_and_labels():
    res = Results(FIXTURE)
    ref = res.run("reference")
    assert ref.at(2_000_000) == 0.79 and ref.at(2_004_000) == 0.79 and ref.at(100) is None
    assert ref.complete and ref.describe() == "2 seeds, 10 M"
    unc = res.run("uncontrolled_modes")
    assert not unc.complete and plots._curve_label(unc, "27 modes").endswith("(4 M of 10 M steps)")
    assert res.run("snr_10") is None
    gen = readers.load_json(FIXTURE / "sweeps" / "snr" / "snr_generalisation.json")
    assert readers.crossover_snr(gen) == 17.8  # the analysis' value
    series = readers.snr_generalisation_series(gen)
    c = readers._interpolated_crossover(series["reference"]["points"], series["snr_10"]["points"])
    assert abs(c - 17.8) < 0.1  # the same, interpolated in log SNR
    rows = readers.pv_rows(readers.load_json(FIXTURE / "sweeps" / "pv_table" / "pv_wrappings.json"))
    assert [(r["rms_nm"], r["max_wrappings"], r["paper_min_length"], r["our_min_length"]) for r in rows] == \
        [(40.0, 1, 2, 1), (80.0, 2, 3, None)]
    assert rows[0]["cells"][1] == (0.97, "OK") and rows[0]["cells"][3] == (None, None)


def test_observation_examples_figure(tmp_path):
    # the layout of analyses.pixel_snr: per_snr records, examples keyed by SNR, the noise-free
    # images and the phase (null outside the aperture) beside them
    rng = np.random.default_rng(0)
    pair = lambda: {"in_focus": rng.random((16, 16)).tolist(), "diversity": rng.random((16, 16)).tolist()}
    phase = rng.normal(size=(8, 8)).tolist()
    phase[0][0] = None
    snrs = (10, 30, 100, 300, 1000)
    data = {"status": "ok", "per_snr": [{"snr": float(s), "max_pixel_snr_in_focus": {"median": 0.43 * s},
                                         "max_pixel_snr_diversity": {"median": 0.2 * s}} for s in snrs],
            "examples": {f"{s:g}": pair() for s in snrs}, "example_noise_free": pair(),
            "example_phase_rad": phase}
    assert readers.pixel_snr_stats(data)[0] == (10.0, {"median": 4.3})
    ex = readers.pixel_snr_examples(data)
    assert sorted(ex["snr"]) == list(snrs) and ex["noise_free"] is not None and np.isnan(ex["phase"][0, 0])
    png = plots.observation_examples(data, tmp_path / "obs.png")
    assert png.is_file() and png.stat().st_size > 1000
    assert plots.observation_examples({"status": "error", "error": "boom"}, tmp_path / "none.png") is None


def test_cli_report_errors_in_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "absent"), "--output", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "does not exist" in err and err.startswith("wavefront-rl: error:")
    assert not (tmp_path / "r.md").exists()


def test_a_claim_waits_for_the_runs_it_rests_on(tmp_path):
    """The crossover claim is not run yet while its own runs are missing from the analysis."""
    root = tmp_path / "results"
    shutil.copytree(FIXTURE, root)
    path = root / "sweeps" / "snr" / "snr_generalisation.json"
    data = json.loads(path.read_text())
    path.write_text(json.dumps({**data, "missing_runs": ["snr_10", "snr_drawn"]}))
    rows = _rows(build_report(root, tmp_path / "reproduction.md").read_text())
    claim = next(c for c in CLAIMS if c.id == "crossover")
    assert rows[claim.text][1] == "not run yet (snr/snr_generalisation.json: missing runs: snr_10)"


def _fake_run(root: Path, name: str, values) -> None:
    """A complete 2-seed, 10 M-step run whose benchmark SR is ``values`` (one per update, both
    seeds), in the fixture's layout."""
    run = root / name
    run.mkdir()
    shutil.copy(FIXTURE / "reference" / "config.toml", run / "config.toml")
    step = 10_000_000 // len(values)
    lines = ["update,seed,timesteps,wall_s,bench_strehl_mean"]
    lines += [f"{u + 1},{s},{(u + 1) * step},1.0,{v}" for u, v in enumerate(values) for s in (0, 1)]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    summary = json.loads((FIXTURE / "reference" / "summary.json").read_text())
    summary["updates"] = len(values)  # consistent with its metrics.csv, as a real run's
    summary["final_benchmark_strehl_per_seed"] = {s: {"bench_strehl_mean": values[-1]} for s in "01"}
    summary["final_benchmark_strehl_across_seeds"] = {k: values[-1] for k in ("mean", "median", "p25", "p75")}
    (run / "summary.json").write_text(json.dumps(summary))


def test_shorter_episodes_show_their_instability(tmp_path):
    """Lengths 1-3 below the reference's 0.9885 reproduce the claim; the text gives each one's
    largest fall after 2 M: length 1 falls from 0.6 to 0.4 at 5 M (a 10-update mean, so 0.200)."""
    root = tmp_path / "results"
    shutil.copytree(FIXTURE, root)
    _fake_run(root, "episode_length_1", [0.6] * 20 + [0.4] * 20)
    _fake_run(root, "episode_length_2", [0.8] * 40)
    _fake_run(root, "episode_length_3", [0.9] * 40)
    rows = _rows(build_report(root, tmp_path / "reproduction.md").read_text())
    ours, verdict = rows[next(c for c in CLAIMS if c.id == "length_below_4").text]
    assert verdict.startswith("reproduced")
    assert ours.startswith("1 step: 0.4000, 2 steps: 0.8000, 3 steps: 0.9000; 4 steps: 0.9885")
    assert ours.endswith("largest fall below its maximum after 2 M: 1 step 0.200, 2 steps 0.000, "
                         "3 steps 0.000, 4 steps 0.000")


def test_longer_episodes_figure_and_the_benchmark_error(tmp_path):
    """With the ``longer_episodes`` analysis on disk, the 10 M claim adds the fresh-screen mean
    and the benchmark's standard error (screen std 0.03 / sqrt(100)) without changing its
    verdict, and section 5.2 draws the per-step figure with the SR at steps 3-5 in its caption."""
    root = tmp_path / "results"
    shutil.copytree(FIXTURE, root)

    def steps(values, std):
        return [{"step": i + 1, "strehl": {"mean": v, "median": v, "p25": v, "p75": v},
                 "strehl_per_seed_mean": {"0": v}, "screen_std": std} for i, v in enumerate(values)]

    runs = {"reference": {"label": "reference (lr decay)", "trained_length": 4, "trained_rms_nm": 125.0,
                          "strehl_initial_mean": 0.14,
                          "strehl_per_step": steps([0.44, 0.77, 0.9554, 0.9901, 0.9948], 0.03)},
            "episode_length_1": {"label": "1 step/episode", "trained_length": 1, "trained_rms_nm": 125.0,
                                 "strehl_initial_mean": 0.14,
                                 "strehl_per_step": steps([0.55, 0.16, 0.33, 0.1, 0.18], 0.05)}}
    folder = root / "sweeps" / "episode_length"
    folder.mkdir(parents=True)
    (folder / "longer_episodes.json").write_text(json.dumps(
        {"analysis": "longer_episodes", "status": "missing runs", "n_steps": 5, "n_screens": 1000,
         "seed": 0, "runs": runs}))
    unc = {"uncontrolled_modes": {**runs["reference"], "label": "27 modes, 21 controlled",
                                  "limit_strehl": {"mean": 0.677}}}
    (root / "sweeps" / "uncontrolled_modes" / "longer_episodes.json").write_text(json.dumps(
        {"analysis": "longer_episodes", "status": "ok", "n_steps": 5, "n_screens": 1000, "runs": unc}))
    md = build_report(root, tmp_path / "docs" / "reproduction.md").read_text()
    ours, verdict = _rows(md)[next(c for c in CLAIMS if c.id == "ref_10M").text]
    assert ours == ("0.9885 (2 seeds, 10 M); on the 1000 fresh screens of `longer_episodes`: 0.9901; "
                    "standard error of a 100-screen mean: 0.0030")
    assert verdict.startswith("not reproduced (-0.0015 from 0.99")
    assert "figures/reproduction/5_2_longer_episodes.png" in md
    assert (tmp_path / "docs" / "figures" / "reproduction" / "5_2_longer_episodes.png").stat().st_size > 10_000
    assert "4 steps/episode (reference): 0.9554, 0.9901, 0.9948; 1 step/episode: 0.3300, 0.1000, 0.1800" in md
    # section 5.6 draws its agents run for longer against the limit of the same screens
    assert "figures/reproduction/5_6_longer_episodes.png" in md
    # section 5.3: the 36-mode agents (here copies of the reference run) run for 12 steps; the
    # claims add the SR after steps 4, 10 and 12, and both agents after 10 steps
    for name in ("n_modes_36", "n_modes_36_length_10"):
        shutil.copytree(root / "reference", root / name)
    modes = {"n_modes_36": {**runs["reference"], "label": "36 modes",
                            "strehl_per_step": steps([0.3, 0.5, 0.6, 0.7, 0.75, 0.8, 0.82, 0.84, 0.85,
                                                      0.86, 0.87, 0.875], 0.05)},
             "n_modes_36_length_10": {**runs["reference"], "label": "36 modes, 10 steps", "trained_length": 10,
                                      "strehl_per_step": steps([0.3] * 9 + [0.9, 0.91, 0.92], 0.05)}}
    modes["n_modes_36_length_10"]["strehl_per_step"][9].update(
        wrapped_screens=0.135, strehl_wrapped_mean=0.7312, strehl_unwrapped_mean=0.9895)
    (root / "sweeps" / "n_modes").mkdir()
    (root / "sweeps" / "n_modes" / "longer_episodes.json").write_text(json.dumps(
        {"analysis": "longer_episodes", "status": "missing runs", "n_steps": 12, "n_screens": 1000,
         "runs": modes}))
    md = build_report(root, tmp_path / "docs" / "reproduction.md").read_text()
    rows = _rows(md)
    ours, verdict = rows[next(c for c in CLAIMS if c.id == "modes_36").text]
    assert ours == ("0.9885 (2 seeds, 10 M); run for 12 steps on 1000 fresh screens (`longer_episodes`): "
                    "0.7000 after step 4, 0.8600 after step 10, 0.8750 after step 12")
    assert verdict.startswith("not reproduced (0.9885 > 0.95")
    ours, _ = rows[next(c for c in CLAIMS if c.id == "modes_36_longer").text]
    # how fast: when the mean first reaches 0.8 (the reference fixture: 0.79 at 2 M, then more)
    first = _first_reach(readers.read_run(root, "reference"), MODES_36_SPEED_SR)
    assert first is not None and first > 2e6
    assert ours.startswith(f"final SR by steps/episode (in brackets: steps to a mean SR of 0.8) "
                           f"4: 0.9885 ({msteps(first)}), 10: 0.9885 ({msteps(first)}) (2 seeds, 10 M)")
    assert ours.endswith("; both run for 10 steps on fresh screens (`longer_episodes`): trained with 4 "
                         "0.8600, with 10 0.9000; with 10 steps, 13.5 % of the screens end wrapped "
                         "(images of a nearly corrected wavefront, whole waves hiding the rest; mean SR "
                         "0.731, the others 0.990)")
    assert "figures/reproduction/5_3_longer_episodes.png" in md
    assert (tmp_path / "docs" / "figures" / "reproduction" / "5_3_longer_episodes.png").stat().st_size > 10_000


def test_pv_rule_is_decided_once_the_rules_own_length_fails(tmp_path):
    """A table row whose rule length is X answers longer than the rule whatever its open cells
    give: the claim is not reproduced already, the open rows named; with that row still open
    and its rule length untested, the claim waits."""
    from wavefront_rl.reproduction.report import _pv_rule, NotRunYet

    def row(rms, rule, verdicts):
        return {"rms_nm": rms, "histogram": [1], "wrappings_of_max_pv": rule - 1,
                "min_episode_length_paper_rule": rule,
                "cells": [{"episode_length": n, "run": f"pv_rms{rms:g}_length{n}",
                           "final_strehl_mean": {"OK": 0.97, "X": 0.6}.get(verdicts.get(n)),
                           "verdict": verdicts.get(n)} for n in range(1, 11)]}

    def write(rows):
        folder = tmp_path / "sweeps" / "pv_table"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "pv_wrappings.json").write_text(json.dumps(
            {"analysis": "pv_wrappings", "status": "ok", "per_rms": rows}))
        return Results(tmp_path)

    res = write([row(35.0, 1, {1: "OK"}), row(115.0, 3, {2: "X"}), row(155.0, 4, {3: "X", 4: "X", 5: "X"})])
    text, verdict = _pv_rule(res)
    assert text.startswith("35 nm: 1 (rule 1); 75 nm: ? (rule ?); 115 nm: ? (rule 3); 155 nm: >5 so far (rule 4)")
    assert verdict == "not reproduced (155 nm: >5 vs 4; 1 seed per cell; still open: 75 nm, 115 nm)"
    res = write([row(35.0, 1, {1: "OK"}), row(155.0, 4, {3: "X"})])
    with pytest.raises(NotRunYet, match="table cells missing at 75 nm, 115 nm, 155 nm"):
        _pv_rule(res)


def test_snr_test_caption_compares_the_drawn_agent_with_the_better_fixed_one():
    from wavefront_rl.reproduction.report import _snr_test_caption

    def run(*means):
        return {"label": "x", "results": [{"snr": s, "strehl": {"mean": m}}
                                          for s, m in zip((10.0, 100.0), means)]}

    data = {"runs": {"reference": run(0.60, 0.99), "snr_10": run(0.80, 0.93)}}
    assert _snr_test_caption(data).endswith("is not on disk yet.")
    data["runs"]["snr_drawn"] = run(0.78, 0.985)
    text = _snr_test_caption(data)
    # the better fixed agent is snr_10 at SNR 10 and the reference at SNR 100
    assert "SNR 10: 0.780 (-0.020); SNR 100: 0.985 (-0.005)." in text
    assert _snr_test_caption(None).endswith("(paper Fig. snr_test).")


def test_snr_order_reads_the_benchmark_and_adds_the_fresh_screens(tmp_path):
    """With every training SNR complete, the order claim is judged on the benchmark (a fall of
    0.01 from SNR 300 to 1000 is beyond its 0.005 and fails it); the fresh-screen SR at each
    agent's trained length (``snr/longer_episodes.json``) is added to the text, not judged;
    section 5.5 draws the per-step figure."""
    root = tmp_path / "results"
    shutil.copytree(FIXTURE, root)
    bench = {"snr_10": 0.80, "snr_30": 0.95, "snr_300": 0.99, "snr_1000": 0.98, "snr_none": 0.992}
    for name, v in bench.items():
        _fake_run(root, name, [v] * 40)
    fresh = {"snr_10": 0.81, "snr_30": 0.96, "reference": 0.9901, "snr_300": 0.9921,
             "snr_1000": 0.9925, "snr_none": 0.993}
    runs = {name: {"label": name, "trained_length": 4, "trained_rms_nm": 125.0, "strehl_initial_mean": 0.14,
                   "strehl_per_step": [{"step": i + 1, "strehl": {"mean": v - 0.1 * (3 - i) if i < 3 else v}}
                                       for i in range(8)]}
            for name, v in fresh.items()}
    (root / "sweeps" / "snr" / "longer_episodes.json").write_text(json.dumps(
        {"analysis": "longer_episodes", "status": "missing runs", "n_steps": 8, "n_screens": 1000,
         "runs": runs}))
    md = build_report(root, tmp_path / "docs" / "reproduction.md").read_text()
    ours, verdict = _rows(md)[next(c for c in CLAIMS if c.id == "snr_order").text]
    assert verdict.startswith("not reproduced (SNR 1000 -0.0100 from SNR 300")
    assert ours.endswith("; on the 1000 fresh screens of `longer_episodes`, after the trained number of "
                         "steps: 10: 0.8100, 30: 0.9600, 100: 0.9901, 300: 0.9921, 1000: 0.9925, "
                         "no noise: 0.9930")
    assert "figures/reproduction/5_5_longer_episodes.png" in md
    # without the analysis, the text is the benchmark's alone
    (root / "sweeps" / "snr" / "longer_episodes.json").unlink()
    ours, _ = _rows(build_report(root, tmp_path / "docs" / "reproduction.md").read_text())[
        next(c for c in CLAIMS if c.id == "snr_order").text]
    assert "fresh screens" not in ours
