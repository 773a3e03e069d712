"""The paper's section 5 as named sweeps, and the constants its experiments are defined by.

Each experiment of Gutierrez et al. (2024), section 5, is a :class:`~wavefront_rl.runs.sweep.Sweep`
of the general engine (:mod:`wavefront_rl.runs.sweep`), trained into ``results/RUN_NAME/`` by
``wavefront-rl sweep NAME`` and analysed afterwards (:mod:`wavefront_rl.reproduction.analyses`,
into ``results/sweeps/NAME/``). ``--quick`` is a minutes-long profile of the same sweep (tiny PPO
buffers, one seed, a few updates, small analyses) for smoke tests.

The sweeps (paper section in brackets):

* ``reference`` (5.1): the control case, 5 seeds; ``no_lr_decay``: a constant learning rate.
* ``episode_length`` (5.2): lengths 1 to 5; ``small_aberrations``: lambda/10 with length 1; each
  agent then run for 6 steps (analysis ``longer_episodes``, beyond the paper).
* ``pv_table`` (table of 5.2): RMS 35-195 nm (each step one more 2 pi "wrapping" of the
  maximum peak-to-valley) times episode lengths 1 to 10, one seed per cell.
* ``n_modes`` (5.3): 10, 21, 36 modes at length 4; 36 modes at lengths 4 to 10; each agent
  then run for 12 steps (analysis ``longer_episodes``, beyond the paper).
* ``rms_generalisation`` (5.4): agents trained at lambda/4 (DM scale covering lambda/3),
  lambda/6 and lambda/3 (DM scale covering lambda/2), tested at five RMS values.
* ``snr`` (5.5): training at SNR 10 to 1000 and noise-free; an agent with the SNR drawn per
  episode (log-uniform 10-1000); agents tested over a range of SNRs; each agent then run for
  8 steps at its own SNR (analysis ``longer_episodes``, beyond the paper).
* ``uncontrolled_modes`` (5.6): 27 aberrated modes, 21 controlled.

Early stop of the episode-length table (``pv_table``): a cell is OK when its final mean
benchmark SR exceeds :data:`TABLE_OK_SR` (0.95, the paper's table caption); the rule
(:class:`~wavefront_rl.runs.early_stop.EarlyStopRule`) stops a cell once that is clear.
The rule reads the benchmark SR (``bench_strehl_mean`` of ``metrics.csv``, mean over seeds)
averaged over the last ``window`` updates, ``SR_avg``, at ``s`` steps per seed:

* **OK** when ``s >= min_steps`` and ``SR_avg >= ok_strehl`` (0.97).
* **X** when ``s >= min_steps`` and ``SR_avg < threshold - max(safety * G(s), min_margin)``,
  ``G(s)`` the largest gain from ``s`` to the end (final SR minus ``SR_avg``) in our complete
  runs.

Both come from the complete 10 M-step runs with the decaying learning rate in ``results/``,
read seed by seed (the table's cells have one seed): ``reference`` (5 seeds), ``n_modes_10``,
``wide_action_scale``, ``rms_lambda6``, ``rms_lambda3`` and ``uncontrolled_modes`` (2 each),
15 curves. From 2 M steps, every time ``SR_avg`` was >= 0.97 the final SR ended at most
0.0001 below it (and every such run ended above 0.95); the largest gains ``G(s)`` are in
:data:`LATER_GAIN` (all from ``rms_lambda3`` seed 0 but the last, ``uncontrolled_modes``).
With ``safety = 2`` a cell is declared X at 3 M steps below an SR of 0.68 and at 5 M below
0.83; from 8 M the margin ``min_margin = 0.03`` sets the line (0.92), because a run's SR still
swings by 0.02-0.03 between updates when its learning rate stays high (the constant-rate
``no_lr_decay`` run, at 0.933 at 9 M, ends at 0.953 on seed 0). ``tests/test_early_stop.py``
checks the table against those runs and that the rule decides none of them wrongly, nor the
constant-rate run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from ..env.params import EnvParams
from ..runs.config import ConfigError
from ..runs.early_stop import EarlyStopRule, run_verdict
from ..runs.sweep import QuickProfile, Sweep, SweepRun, in_stages

#: Length of a full training in the paper (steps per seed).
PAPER_STEPS = 10_000_000
#: The ``--quick`` profile of the paper's sweeps: tiny PPO buffers and two updates per run, one seed.
QUICK_PPO = ("ppo.num_envs=8", "ppo.num_steps=4", "ppo.minibatch_size=16", "ppo.n_epochs=1")
QUICK_STEPS = 64
QUICK_SEEDS = (0,)
QUICK = QuickProfile(QUICK_PPO, QUICK_STEPS, QUICK_SEEDS)
#: A table cell is "OK" when its final mean benchmark SR exceeds this (paper's table caption).
TABLE_OK_SR = 0.95


#: DM action scale (nm per unit) that covers screens of a given RMS: the largest per-mode bound
#: of the aberration law at that RMS (what the paper widens for section 5.4).
def covering_action_scale_nm(rms_nm: float) -> float:
    """The action scale whose range covers every mode of screens drawn at ``rms_nm`` (nm)."""
    return EnvParams(rms_nm=rms_nm).resolved_action_scale_nm


LAMBDA_NM = 500.0


#: RMS values of the episode-length table: each step raises the largest peak-to-valley of the
#: phase by one wave (2 pi). Over 10^6 screens the largest peak-to-valley grows as 1.0115 waves
#: per 40 nm (``analyses.pv_wrappings``; 3.16 waves at 125 nm), so 35 + 40 k nm puts it at
#: 0.89, 1.90, 2.91, 3.92, 4.93 waves: safely inside one "wrapping" each (a grid on multiples
#: of 40 nm would sit on the wrapping boundaries, decided by 1-2 screens in a million).
PV_TABLE_RMS_NM = (35.0, 75.0, 115.0, 155.0, 195.0)


PV_TABLE_LENGTHS = tuple(range(1, 11))


#: The paper's rule for each row of :data:`PV_TABLE_RMS_NM`: the wrappings of the largest
#: peak-to-valley over 10^6 screens, plus one (``results/sweeps/pv_table/pv_wrappings.json``:
#: 0.89, 1.90, 2.91, 3.92 and 4.93 waves; ``tests/test_early_stop.py`` pins it to that file).
PV_TABLE_RULE_LENGTHS = (1, 2, 3, 4, 5)


#: Test RMS values of section 5.4: lambda/8 to lambda/3.
RMS_TEST_NM = (LAMBDA_NM / 8, LAMBDA_NM / 6, LAMBDA_NM / 5, LAMBDA_NM / 4, LAMBDA_NM / 3)


#: Test SNRs of section 5.5.
SNR_TEST = (3.0, 5.0, 10.0, 20.0, 30.0, 50.0, 100.0, 300.0, 1000.0)


#: ``(steps per seed, G)``: the largest gain from a point in ``[steps, steps + 1 M)`` to the
#: end of training (final SR minus the 3-update average), over the 15 seed curves named in the
#: module docstring, from 2 M steps. Measured with ``tests/test_early_stop.py::measured_later_gain``.
LATER_GAIN = ((2_000_000, 0.255), (3_000_000, 0.135), (4_000_000, 0.101), (5_000_000, 0.058),
              (6_000_000, 0.034), (7_000_000, 0.032), (8_000_000, 0.018), (9_000_000, 0.004))


#: The early-stop rule of the episode-length table.
PV_TABLE_EARLY_STOP = EarlyStopRule(threshold=TABLE_OK_SR, later_gain=LATER_GAIN)


def sr_verdict(strehl: float) -> str:
    """A table cell's verdict from its final mean SR: ``"OK"`` above :data:`TABLE_OK_SR`, else ``"X"``."""
    return "OK" if strehl > TABLE_OK_SR else "X"


def cell_verdict(run_dir) -> Optional[str]:
    """``"OK"`` / ``"X"`` of a table cell against :data:`TABLE_OK_SR`
    (:func:`~wavefront_rl.runs.early_stop.run_verdict`), ``None`` while undecided."""
    return run_verdict(run_dir, TABLE_OK_SR)


def _length_runs(prefix: str, lengths, extra=(), seeds=(0, 1), same_as=None):
    runs = []
    for n in lengths:
        if same_as is not None and n in same_as:
            runs.append(same_as[n])
            continue
        runs.append(SweepRun(f"{prefix}{n}", tuple(extra) + (f"episode_length={n}",), seeds,
                             label=f"{n} step{'s' if n > 1 else ''}/episode"))
    return runs


REFERENCE = SweepRun("reference", (), (0, 1, 2, 3, 4), label="reference (lr decay)")


N_MODES_36 = SweepRun("n_modes_36", ("n_modes=36", "n_actuators=36"), label="36 modes, 4 steps")


def pv_cell_name(rms_nm: float, length: int) -> str:
    """Run name of a ``pv_table`` cell: ``pv_rms{rms:g}_length{length}``."""
    return f"pv_rms{rms_nm:g}_length{length}"


def _pv_cells():
    runs = []
    for rms in PV_TABLE_RMS_NM:
        for n in PV_TABLE_LENGTHS:
            runs.append(SweepRun(pv_cell_name(rms, n),
                                 (f"rms_nm={rms}", f"episode_length={n}"), (0,),
                                 label=f"{rms:g} nm, {n} steps"))
    return tuple(runs)


def table_boundary(verdicts: dict, lengths=PV_TABLE_LENGTHS) -> tuple[Optional[int], str]:
    """The shortest OK episode length of one row of the table, from the verdicts known.

    ``verdicts``: ``{length: "OK" | "X"}`` of the decided cells. A longer episode is taken to
    do no worse than a shorter one (the paper's untested "likely" cells make the same
    assumption), so the row's answer is known once some length is OK and the next shorter one
    is X (or is the first length). Returns ``(length, status)``: ``"found"`` with that length;
    ``"none"`` (``None``) when the longest length is X; ``"not monotone"`` (the shortest OK)
    when a longer length failed where a shorter one worked; ``"open"`` (``None``) otherwise.
    """
    ok = sorted(n for n, v in verdicts.items() if v == "OK")
    x = sorted(n for n, v in verdicts.items() if v == "X")
    if ok and x and max(x) > min(ok):
        return min(ok), "not monotone"
    if ok and (min(ok) == lengths[0] or (min(ok) - 1) in x):
        return min(ok), "found"
    if x and max(x) == lengths[-1]:
        return None, "none"
    return None, "open"


def boundary_lengths(verdicts: dict, rule_length: int, lengths=PV_TABLE_LENGTHS) -> set:
    """Episode lengths of one table row to train now to find its boundary
    (:func:`table_boundary`): the paper's rule's length and the one below it first; then,
    one length at a time, below the shortest OK or above the longest X; none once the row's
    answer is known. Cells still training stay in the set."""
    ok = [n for n, v in verdicts.items() if v == "OK"]
    x = [n for n, v in verdicts.items() if v == "X"]
    if table_boundary(verdicts, lengths)[1] != "open":
        return set()
    if not ok and not x:
        wanted = {rule_length - 1, rule_length}
    elif ok:
        wanted = {min(ok) - 1}
    else:
        wanted = {max(x) + 1}
    return {n for n in wanted if n in lengths}


def pv_cells_to_train(output) -> set:
    """Names of the ``pv_table`` cells its boundary search needs now, from the verdicts in
    ``output`` (:func:`cell_verdict`)."""
    names = set()
    for rms, rule in zip(PV_TABLE_RMS_NM, PV_TABLE_RULE_LENGTHS):
        verdicts = {n: v for n in PV_TABLE_LENGTHS
                    if (v := cell_verdict(Path(output) / pv_cell_name(rms, n))) is not None}
        names |= {pv_cell_name(rms, n) for n in boundary_lengths(verdicts, rule)}
    return names


def _paper_sweep(name: str, section: str, description: str, runs, **fields) -> Sweep:
    """A sweep of the paper's ``section``, with the paper's quick profile."""
    return Sweep(name, f"paper {section}", description, tuple(runs), quick=QUICK, **fields)


SWEEPS: dict[str, Sweep] = {s.name: s for s in (
    _paper_sweep("reference", "5.1", "Control case (21 modes, lambda/4, SNR 100, 4 steps), 5 seeds, "
          "and the same with a constant learning rate (paper: unstable after about 2 M steps).",
          (REFERENCE, SweepRun("no_lr_decay", ("lr_schedule=constant",), label="constant lr"))),
    _paper_sweep("episode_length", "5.2", "Episode lengths 1 to 5, everything else nominal; and "
          "lambda/10 (50 nm) aberrations with one step per episode.",
          tuple(_length_runs("episode_length_", range(1, 6), same_as={4: REFERENCE}))
          + (SweepRun("small_aberrations", ("rms_nm=50.0", "episode_length=1"),
                      label="50 nm, 1 step/episode"),),
          analyses=("longer_episodes",)),
    _paper_sweep("pv_table", "5.2 (table)", "RMS values raising the maximum peak-to-valley of the "
          "phase by about 2 pi each, times episode lengths 1 to 10, one seed per cell; a cell is "
          "OK when its final mean SR exceeds 0.95. Compared with the paper's rule (minimum "
          "length = wrappings of the maximum peak-to-valley + 1). Each row trains the rule's "
          "length and the one below first, then one length at a time until its shortest OK "
          "length is found (--all-runs: every cell); a cell stops once its verdict is clear "
          "(--no-early-stop: every cell to its end).",
          _pv_cells(), analyses=("pv_wrappings",), early_stop=PV_TABLE_EARLY_STOP,
          select=pv_cells_to_train),
    _paper_sweep("n_modes", "5.3", "10, 21 and 36 modes at 4 steps per episode; 36 modes at 4 to 10 "
          "steps. The 36-mode runs at 4 and 10 steps (the claims) train first, then lengths "
          "5-9 (--all-runs: together).",
          (SweepRun("n_modes_10", ("n_modes=10", "n_actuators=10"), label="10 modes"),
           REFERENCE, N_MODES_36)
          + tuple(SweepRun(f"n_modes_36_length_{n}",
                           ("n_modes=36", "n_actuators=36", f"episode_length={n}"),
                           label=f"36 modes, {n} steps") for n in range(5, 11)),
          analyses=("longer_episodes",),
          select=in_stages(("n_modes_10", "reference", "n_modes_36", "n_modes_36_length_10"))),
    _paper_sweep("rms_generalisation", "5.4", "Agents trained at lambda/4 (DM scale covering lambda/3), "
          "lambda/6 and lambda/3 (DM scale covering lambda/2), each tested on 1000 screens at "
          "each of five RMS values from lambda/8 to lambda/3.",
          (SweepRun("wide_action_scale",
                    (f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 3)!r}",),
                    label="trained at lambda/4"),
           SweepRun("rms_lambda6", (f"rms_nm={LAMBDA_NM / 6!r}",
                                    f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 2)!r}"),
                    label="trained at lambda/6"),
           SweepRun("rms_lambda3", (f"rms_nm={LAMBDA_NM / 3!r}",
                                    f"action_scale_nm={covering_action_scale_nm(LAMBDA_NM / 2)!r}"),
                    label="trained at lambda/3")),
          analyses=("rms_generalisation",)),
    _paper_sweep("snr", "5.5", "Training at SNR 10, 30, 100, 300, 1000 and noise-free (Strehl read "
          "before the noise); an agent with the SNR drawn per episode, log-uniform over "
          "10-1000; the agents trained at SNR 100, 10 and drawn tested over a range of SNRs, "
          "and the typical maximum pixel SNR before correction. SNR 10 (two claims) trains "
          "first, then the rest (--all-runs: together).",
          (SweepRun("snr_10", ("snr=10.0",), label="SNR 10"),
           SweepRun("snr_30", ("snr=30.0",), label="SNR 30"),
           REFERENCE,
           SweepRun("snr_300", ("snr=300.0",), label="SNR 300"),
           SweepRun("snr_1000", ("snr=1000.0",), label="SNR 1000"),
           SweepRun("snr_none", ("snr=none",), label="noise-free"),
           SweepRun("snr_drawn", ("snr=10.0", "snr_max=1000.0"), label="SNR drawn in 10-1000")),
          analyses=("pixel_snr", "snr_generalisation", "longer_episodes"),
          select=in_stages(("reference", "snr_10"))),
    _paper_sweep("uncontrolled_modes", "5.6", "27 aberrated modes, 21 controlled, the first 21 at 125 "
          "nm (about 135 nm in all), against the limit of the benchmark screens with their first "
          "21 modes removed (paper: median 0.72).",
          (SweepRun("uncontrolled_modes", ("n_modes=27", "n_actuators=21"),
                    label="27 modes, 21 controlled"),),
          analyses=("uncontrolled_limit", "longer_episodes")),
)}


def get_sweep(name: str) -> Sweep:
    if name not in SWEEPS:
        raise ConfigError(f"unknown sweep {name!r}; sweeps: {', '.join(SWEEPS)}")
    return SWEEPS[name]
