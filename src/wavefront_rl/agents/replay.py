"""A fixed-size replay buffer as pure JAX functions (a ring of arrays in a pytree).

The buffer lives inside the compiled training program: :func:`add` writes a batch of
transitions at the write position (wrapping round, overwriting the oldest), :func:`sample`
draws uniformly, with replacement, among the transitions written so far. Every field is a
preallocated ``(capacity, ...)`` array, so shapes never change and the buffer vmaps over seeds
like any other state. Memory: ``capacity * (obs_size + n_actions + 1) * 4`` bytes per seed
(100 000 transitions of the reference problem: 222 MB).

    >>> import jax, jax.numpy as jnp
    >>> buf = init(4, {"x": jnp.zeros((2,))})
    >>> buf = add(buf, {"x": jnp.ones((3, 2))})
    >>> int(buf.size), int(buf.position)
    (3, 3)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    """Transitions ``data`` (a pytree of ``(capacity, ...)`` arrays), the next write position
    and the number of valid entries (``min(written, capacity)``)."""

    data: Any
    position: jax.Array
    size: jax.Array


def init(capacity: int, example: Any) -> ReplayBuffer:
    """An empty buffer for ``capacity`` transitions shaped like ``example`` (one transition)."""
    if not (isinstance(capacity, int) and capacity >= 1):
        raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype),
                        example)
    return ReplayBuffer(data, jnp.int32(0), jnp.int32(0))


def add(buffer: ReplayBuffer, batch: Any) -> ReplayBuffer:
    """Write a batch of ``n <= capacity`` transitions (leading axis ``n``), oldest overwritten."""
    leaves = jax.tree.leaves(buffer.data)
    capacity = leaves[0].shape[0]
    n = jax.tree.leaves(batch)[0].shape[0]
    if n > capacity:
        raise ValueError(f"a batch of {n} transitions does not fit a buffer of capacity {capacity}")
    idx = (buffer.position + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buffer.data, batch)
    return ReplayBuffer(data, (buffer.position + n) % capacity,
                        jnp.minimum(buffer.size + n, capacity))


def sample(buffer: ReplayBuffer, key, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly with replacement among the valid ones.

    The buffer must hold at least one transition (the caller adds before it samples)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[idx], buffer.data)
