"""Parameter checks shared by :class:`~wavefront_rl.env.params.EnvParams` and
:class:`~wavefront_rl.agents.ppo.PPOConfig`: one-line ``ValueError`` messages naming the parameter
and its allowed range, raised before any computation.

Numpy scalars are accepted where a Python number is (a value read from an array is a natural
thing to pass) and are converted to the Python number they hold (an ``np.float32`` keeps its
float32 value), so that a configuration hashes, compares and serialises as plain Python values.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def require(ok: bool, name: str, allowed: str, value) -> None:
    """Raise ``ValueError("{name} must be {allowed}, got {value!r}")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")


def is_int(v) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_real(v) -> bool:
    """A finite real number (Python or numpy int or float), not a bool."""
    if not isinstance(v, (int, float, np.integer, np.floating)) or isinstance(v, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def to_python_scalars(obj) -> None:
    """Replace numpy scalar fields (also inside tuple fields) of a (frozen) dataclass instance by
    Python scalars, in place."""
    item = lambda v: v.item() if isinstance(v, np.generic) else v
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        new = tuple(item(x) for x in v) if isinstance(v, tuple) else item(v)
        if new is not v:
            object.__setattr__(obj, f.name, new)


def is_concrete(*values) -> bool:
    """All values are host numbers (Python or numpy), none a JAX array or tracer."""
    return all(isinstance(v, (int, float, np.number, np.ndarray)) for v in values)
