"""Studies beyond the paper, on top of the general layer: :mod:`~wavefront_rl.studies.model_mismatch`
(a bench that is not the model: who wins where). Nothing in the library imports this package."""
