"""Runs: the general layer that trains, stores, loads, sweeps and compares agents.

It knows no paper: :mod:`~wavefront_rl.runs.config` (run configurations),
:mod:`~wavefront_rl.runs.rundir` (a run directory and its files), :mod:`~wavefront_rl.runs.checkpoint`
(checkpoints and policy files), :mod:`~wavefront_rl.runs.trainer` (training one or several runs
in one compiled program), :mod:`~wavefront_rl.runs.policy` (trained policies: load, act, score),
:mod:`~wavefront_rl.runs.programs` and :mod:`~wavefront_rl.runs.executors` (where programs train:
here or on Ray), :mod:`~wavefront_rl.runs.sweep` and :mod:`~wavefront_rl.runs.early_stop` (the
sweep engine), :mod:`~wavefront_rl.runs.compare` (agents against estimators on the same screens).
The paper's experiments are a layer on top: :mod:`wavefront_rl.reproduction`.
"""
