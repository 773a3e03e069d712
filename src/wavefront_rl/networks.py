"""Neural networks shared by the agents and the estimators (flax modules, XLA:CPU-friendly).

* :class:`MLP`: tanh MLP with Stable-Baselines3's orthogonal initialisation (PPO's actor and
  critic, the supervised estimator's ``"mlp"``).
* :func:`image_patches` and :class:`CNN`: convolutions written as patch extraction times a dense
  kernel, the same layer as ``nn.Conv`` but fast inside a training scan on XLA:CPU (the
  off-policy agents' ``"cnn"`` encoder, the supervised estimator's ``"cnn"``).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def orthogonal_init(gain: float):
    """Orthogonal kernel initialiser (``torch.nn.init.orthogonal_`` semantics), run on the host.

    A standard-normal matrix is drawn with JAX from ``key`` and orthonormalised with numpy's QR
    (signs fixed by ``diag(R)``), then scaled by ``gain``. The QR runs in numpy on purpose: XLA's
    LAPACK custom call inside a vmapped program intermittently deadlocks XLA:CPU in jaxlib
    0.10.2. With a traced key it falls back to ``flax.linen.initializers.orthogonal`` (same
    distribution); :func:`init` initialises networks eagerly, so it never does.
    """

    def init(key, shape, dtype=jnp.float32):
        if isinstance(key, jax.core.Tracer):  # traced (e.g. flax's eval_shape check in apply)
            return nn.initializers.orthogonal(gain)(key, shape, dtype)
        rows, cols = shape
        z = np.asarray(jax.random.normal(key, (max(rows, cols), min(rows, cols)), jnp.float32),
                       np.float64)
        q, r = np.linalg.qr(z)
        q = q * np.sign(np.diag(r))
        if rows < cols:
            q = q.T
        return jnp.asarray(gain * q, dtype)

    return init


class MLP(nn.Module):
    """Tanh MLP with SB3's orthogonal init: gain sqrt(2) hidden, ``out_gain`` output, zero bias."""

    hidden_sizes: tuple[int, ...]
    out_features: int
    out_gain: float

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.Dense(width, kernel_init=orthogonal_init(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros)(x)
            x = jnp.tanh(x)
        return nn.Dense(self.out_features, kernel_init=orthogonal_init(self.out_gain),
                        bias_init=nn.initializers.zeros)(x)


def mlp_of(net_params, out_gain: float = 1.0) -> MLP:
    """The :class:`MLP` whose parameters are ``net_params`` (widths read from the kernels)."""
    kernels = [net_params[f"Dense_{i}"]["kernel"] for i in range(len(net_params))]
    return MLP(tuple(int(k.shape[-1]) for k in kernels[:-1]), int(kernels[-1].shape[-1]),
               out_gain)


def image_patches(x, stride: int = 1):
    """The 3x3 "SAME" patches of channels-last images ``(..., H, W, C)``, ``(..., H', W', 9 C)``.

    A dense layer on them is a 3x3 convolution of stride ``stride`` (``nn.Conv``'s layer as a
    matrix product). Why: inside a training scan XLA:CPU (jaxlib 0.10.2) runs ``nn.Conv``'s
    kernel gradient about 40x slower than outside a loop (0.35 against 0.03 s CPU per batch of
    512, whole network); as a matrix product it is not.
    """
    lead = x.shape[:-3]
    flat = x.reshape((-1,) + x.shape[-3:])
    out = jax.lax.conv_general_dilated_patches(
        flat, (3, 3), (stride, stride), "SAME", dimension_numbers=("NHWC", "OIHW", "NHWC"))
    return out.reshape(lead + out.shape[-3:])


class CNN(nn.Module):
    """The ``"cnn"`` network: ``(n, 2, M, M)`` images to ``(n, out_features)``.

    Two 3x3 stride-2 convolutions (:func:`image_patches` times a dense kernel), then a 64-unit
    dense layer, ReLU throughout, flax's default (LeCun-normal) init.
    """

    out_features: int

    @nn.compact
    def __call__(self, x):
        x = jnp.moveaxis(x, -3, -1)  # channels last
        for channels in (16, 32):
            x = image_patches(x, 2)
            x = nn.relu(nn.Dense(channels)(x))
        x = nn.relu(nn.Dense(64)(x.reshape(x.shape[:-3] + (-1,))))
        return nn.Dense(self.out_features)(x)
