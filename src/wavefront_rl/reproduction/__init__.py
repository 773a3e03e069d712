"""The reproduction of Gutierrez et al. (2024), section 5, on top of the general layer.

:mod:`~wavefront_rl.reproduction.catalogue` (the paper's sweeps and constants),
:mod:`~wavefront_rl.reproduction.analyses` (the evaluations its figures need),
:mod:`~wavefront_rl.reproduction.readers` (every reader of the files in ``results/``),
:mod:`~wavefront_rl.reproduction.plots` (figures in the paper's style) and
:mod:`~wavefront_rl.reproduction.report` (``docs/reproduction.md``: each claim, ours, a verdict).
Nothing in the library imports this package.
"""
