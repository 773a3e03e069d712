"""wavefront-rl: focal-plane wavefront correction with model-free reinforcement learning in JAX.

Importing the package registers the Gymnasium environments ``"wavefront_rl/PhaseDiversity-v0"``
(the simulator) and ``"wavefront_rl/Bench-v0"`` (a bench server, :mod:`wavefront_rl.bench`; its
module, and ZeroMQ, are imported only when such an environment is made).
"""

import gymnasium as _gym

from ._version import __version__
from .env.params import EnvParams

__all__ = ["EnvParams", "load_policy", "__version__"]


def load_policy(run_dir, seed_index: int = 0):
    """Load a trained policy from a run directory (see :mod:`wavefront_rl.runs.policy`)."""
    from .runs.policy import load_policy as _load

    return _load(run_dir, seed_index)

if "wavefront_rl/PhaseDiversity-v0" not in _gym.registry:
    _gym.register(
        id="wavefront_rl/PhaseDiversity-v0",
        entry_point="wavefront_rl.env.gym_env:PhaseDiversityEnv",
        vector_entry_point="wavefront_rl.env.gym_env:PhaseDiversityVectorEnv",
        max_episode_steps=None,
        disable_env_checker=False,
    )

if "wavefront_rl/Bench-v0" not in _gym.registry:
    _gym.register(
        id="wavefront_rl/Bench-v0",
        entry_point="wavefront_rl.bench.gym_env:BenchEnv",
        max_episode_steps=None,
        nondeterministic=True,  # a bench's frames are not reproducible from a seed
        disable_env_checker=False,
    )
