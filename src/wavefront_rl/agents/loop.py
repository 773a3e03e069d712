"""The host-side training loop shared by the agents: compiled updates, one in flight ahead.

An agent provides ``update(state) -> (state, metrics)``, one jit-compiled program per update
(every seed at once); :func:`run_updates` calls it repeatedly on the host and hands each
update's metrics, as numpy, to a callback (progress, logs, checkpoints) while the next update
already computes.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax

from .._checks import is_int, require


def run_updates(update: Callable[[Any], tuple[Any, dict]], state, remaining: int,
                num_updates: Optional[int] = None,
                callback: Optional[Callable[[Any, dict], Optional[bool]]] = None):
    """Run ``update`` up to ``remaining`` times (at most ``num_updates`` now).

    Parameters
    ----------
    update : callable
        ``update(state) -> (state, metrics)``, asynchronous (jit-compiled).
    state
        The agent's train state; never donated, so a callback may keep or serialise it.
    remaining : int
        Updates left in the run (the loop never goes beyond them).
    num_updates : int, optional
        Updates to run in this call (default: all remaining).
    callback : callable, optional
        ``callback(state, metrics)`` after each update, ``metrics`` as numpy arrays (leading
        axis seeds); return ``False`` to stop early (the update dispatched ahead is discarded).

    Returns
    -------
    state
        After the last update whose callback ran.
    history : list of dict
        The metrics of each update run, as numpy.
    """
    if num_updates is not None:
        require(is_int(num_updates) and num_updates >= 0, "num_updates", "an integer >= 0",
                num_updates)
        remaining = min(remaining, num_updates)
    history = []
    # One update in flight ahead: update k+1 is dispatched (asynchronously) before the metrics
    # of update k are fetched and the callback runs, so host work overlaps the computation.
    pending = update(state) if remaining else None
    for i in range(remaining):
        new_state, metrics = pending
        pending = update(new_state) if i + 1 < remaining else None
        metrics = jax.device_get(metrics)
        history.append(metrics)
        state = new_state
        if callback is not None and callback(state, metrics) is False:
            break
    return state, history
