"""Model-based and supervised baselines for the agent, on the same benchmark.

Each estimator maps the two images (in-focus peak units) to the residual on the controllable
modes (nm) and runs in closed loop through :func:`closed_loop.closed_loop_policy`; on the
actuator mirror (``dm="gaussian"``) phase diversity estimates the aberration with the mirror's
shape in its model and commands the mirror's best correction of it
(:func:`closed_loop.aberration_closed_loop_policy`), and the other estimators (and the bound)
are refused with a one-line error:

* :class:`~.phase_diversity.PhaseDiversity`: maximum-likelihood phase diversity, multi-start L-BFGS;
* :class:`~.linear.LinearPhaseDiversity`: the small-phase linearisation, one matrix product;
* :class:`~.supervised.SupervisedEstimator`: a network trained on labelled first-step images;
* :mod:`.oracle`: perfect correction of the controllable modes;
* :mod:`.crb`: the Cramer-Rao bound of any unbiased estimator.

``wavefront-rl compare`` puts them beside trained agents (:mod:`wavefront_rl.runs.compare`).
"""

from .closed_loop import aberration_closed_loop_policy, closed_loop_policy, images_from_observation
from .crb import cramer_rao_bound, fisher_information
from .linear import LinearPhaseDiversity
from .myopic import MyopicConfig, MyopicPhaseDiversity, fit_myopic
from .oracle import oracle_actions, oracle_policy_for
from .phase_diversity import PhaseDiversity, PhaseDiversityConfig, fit_phase_diversity
from .supervised import SupervisedConfig, SupervisedEstimator, train_supervised

__all__ = ["aberration_closed_loop_policy", "closed_loop_policy", "images_from_observation", "cramer_rao_bound", "fisher_information",
           "LinearPhaseDiversity", "MyopicConfig", "MyopicPhaseDiversity", "fit_myopic", "oracle_actions", "oracle_policy_for", "PhaseDiversity",
           "PhaseDiversityConfig", "fit_phase_diversity", "SupervisedConfig", "SupervisedEstimator",
           "train_supervised"]
