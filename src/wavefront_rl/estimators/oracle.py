"""The oracle: perfect correction of every controllable mode (the bound of the paper's section 5.6).

It knows the true aberration, so it is not an estimator from images: after its first command the
residual is exactly the uncontrolled modes (Noll ``n_actuators + 2`` onwards), and it stays there.
With ``n_actuators == n_modes`` its Strehl is 1. Its command can exceed the DM's range only if a
screen does; the benchmark screens never do (the action scale covers each mode's bound).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..env import core
from ..env.params import EnvParams


def oracle_actions(screens_nm, params: EnvParams):
    """``(n, n_actuators)`` commands that cancel the controllable part of each screen (unclipped)."""
    return core.perfect_action(jnp.asarray(screens_nm, jnp.float32), params)


def oracle_policy_for(screens_nm, params: EnvParams):
    """``act(obs) -> action`` that returns the perfect command of each screen, in order.

    For :func:`~wavefront_rl.env.benchmark.run_episode` on the same ``screens_nm``: the batch
    row ``i`` is screen ``i``, whatever the observation says.
    """
    actions = oracle_actions(screens_nm, params)
    return lambda obs: actions
