"""A fast, branch-free ``sin`` and ``cos`` of a pupil phase, for the CPU.

Why this exists: on the CPU, XLA's float32 ``sin``/``cos`` are accurate to an ulp for any
argument (they carry a full range reduction), and computing both for every pupil sample was the
single most expensive part of an environment step: about 14 us per step for the 2 x 36 x 36
samples, more than the two matrix Fourier transforms together. A pupil phase is a few radians,
never millions, so a short polynomial after a two-constant (Cody-Waite) reduction is enough, and
it fuses into the surrounding element-wise work: 10-15x faster here
(``benchmarks/simulator_throughput.py`` measures the whole step).

Accuracy (``tests/test_optics.py::test_sincos_accuracy``): the absolute error is below 6e-7
for ``|x| <= 1000`` rad (measured 2.9e-7 for sin, 3.5e-7 for cos; 4.4e-7 at ``|x| <= 1e5``),
well under the 1e-4 image tolerance against HCIPy and far below the photon noise. Beyond about
``4e5`` rad the reduction loses exactness (``n * _C1`` needs ``|n| < 2^16``); the environment
never gets there, because it rejects wavefronts above 100 waves RMS
(:data:`wavefront_rl.env.params.MAX_WAVEFRONT_WAVES`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

_TWO_PI = 2.0 * np.pi
# 2 pi split into a part with 8 significant bits (so n * _C1 is exact for |n| < 2^16) and the rest.
_C1 = np.float32(6.28125)
_C2 = np.float32(_TWO_PI - 6.28125)
_INV_TWO_PI = np.float32(1.0 / _TWO_PI)
# Taylor coefficients of sin(h) / h and cos(h) in h^2, exact to float32 on |h| <= pi / 2.
_SIN = [np.float32((-1) ** k / float(np.prod(np.arange(1, 2 * k + 2)))) for k in range(7)]
_COS = [np.float32((-1) ** k / float(np.prod(np.arange(1, 2 * k + 1)))) for k in range(7)]


def _horner(coeffs, x):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = acc * x + c
    return acc


def sincos(x):
    """``(sin x, cos x)`` of a float32 array (radians), element-wise.

    ``x`` is reduced to ``r`` in ``[-pi, pi]``; ``sin`` and ``cos`` of ``h = r / 2`` come from
    their Taylor series (degree 13 and 12, truncation error < 7e-9 on ``|h| <= pi/2``) and the
    double-angle formulas give ``sin r = 2 sin h cos h`` and ``cos r = (cos h - sin h)(cos h + sin h)``
    (more accurate in float32 than ``1 - 2 sin^2 h``). Valid for ``|x| <= 1e5`` rad (see the
    module docstring); NaN and infinities give NaN.
    """
    x = jnp.asarray(x, jnp.float32)
    n = jnp.round(x * _INV_TWO_PI)
    r = (x - n * _C1) - n * _C2
    h = 0.5 * r
    h2 = h * h
    s = h * _horner(_SIN, h2)
    c = _horner(_COS, h2)
    return 2.0 * s * c, (c - s) * (c + s)
