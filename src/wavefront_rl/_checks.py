"""Parameter checks shared by :class:`~wavefront_rl.env.params.EnvParams` and
:class:`~wavefront_rl.agents.ppo.PPOConfig`: one-line ``ValueError`` messages naming the parameter
and its allowed range, raised before any computation.

Numpy scalars are accepted where a Python number is (a value read from an array is a natural
thing to pass) and are converted to Python numbers first, so that a configuration hashes, compares
and serialises the same whichever was given.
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
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, (bool, np.bool_)) and math.isfinite(v))


def to_python_scalars(obj) -> None:
    """Replace numpy scalar fields of a (frozen) dataclass instance by Python scalars, in place."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.generic):
            object.__setattr__(obj, f.name, v.item())
