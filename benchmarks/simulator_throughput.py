"""Environment steps per second of the batched JAX step against a straightforward numpy step.

Usage: python benchmarks/simulator_throughput.py [--batch 1024] [--seconds 3]

Both implementations do the same work per step: pupil phase of 21 Zernike modes, the in-focus and
diversity fields, two 16 x 16 MFT images, Poisson + read noise at SNR 100, the Strehl ratios and
the reward. Prints steps/s of each and their ratio, the floating-point operations of one step,
the machine's measured float32 matrix-multiply peak, and the fraction of it the JAX step reaches.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from wavefront_rl.env import core
from wavefront_rl.env.params import EnvParams
from wavefront_rl.optics.noise import peak_photons


def step_flops(p: EnvParams) -> dict:
    """Floating-point operations of one environment step, counted analytically (a complex
    multiply-add is 8 flops, sin and cos are not counted)."""
    n, m, k = p.n_pupil, p.detector_pixels, p.n_modes
    return {
        "phase (modes x pupil GEMM)": 2 * k * n * n,
        "fields (aperture, diversity)": 2 * n * n + 6 * n * n,
        "MFT stage 1 (2 images)": 2 * 8 * n * n * m,
        "MFT stage 2 (2 images)": 2 * 8 * m * n * m,
        "intensity, noise, Strehl": 2 * m * m * 10,
    }


def time_calls(fn, seconds):
    fn()  # compile / warm up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def numpy_step(rng, aberr, action, p: EnvParams, inst, photons):
    """The same step in plain numpy (complex64 matrix products, numpy's Poisson sampler)."""
    coeffs = aberr + np.pad(np.clip(action, -1, 1) * p.resolved_action_scale_nm, ((0, 0), (0, p.n_modes - p.n_actuators)))
    phase = (coeffs @ inst.basis_rad_per_nm).reshape(-1, p.n_pupil, p.n_pupil)
    u = inst.aperture * np.exp(1j * phase).astype(np.complex64)
    fields = np.stack([u, u * inst.diversity], axis=1)
    a = inst.mft
    e = a @ fields @ a.T
    img = (e.real**2 + e.imag**2) * inst.intensity_to_peak
    counts = rng.poisson(img * photons) + p.read_noise_e * rng.standard_normal(img.shape)
    noisy = (counts / photons).astype(np.float32)
    sr = img[:, 0].max(axis=(-2, -1))
    sr_meas = noisy[:, 0].max(axis=(-2, -1))
    reward = -(1 - np.clip(sr_meas, 0, 1)) ** 0.4
    obs = np.concatenate([noisy.reshape(len(noisy), -1), np.clip(action, -1, 1)], axis=1)
    return obs, reward, sr


def matmul_peak_gflops(seconds):
    a = jnp.ones((2048, 2048), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    dt = time_calls(lambda: f(a).block_until_ready(), seconds)
    return 2 * 2048**3 / dt / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024, help="environments stepped per call")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement")
    args = ap.parse_args()
    p = EnvParams()
    inst = p.instrument
    b = args.batch

    keys = jax.random.split(jax.random.PRNGKey(0), b)
    _, state = jax.vmap(core.reset, in_axes=(0, None))(keys, p)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (b, p.n_actuators), minval=-1, maxval=1)
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, p)))
    dt_jax = time_calls(lambda: jax.block_until_ready(step(keys, state, actions)), args.seconds)

    rng = np.random.default_rng(0)
    aberr = np.asarray(state.aberration_nm)
    acts = np.asarray(actions)
    photons = peak_photons(p.snr, p.read_noise_e)
    dt_np = time_calls(lambda: numpy_step(rng, aberr, acts, p, inst, photons), args.seconds)

    flops = step_flops(p)
    total = sum(flops.values())
    peak = matmul_peak_gflops(args.seconds)
    sps_jax, sps_np = b / dt_jax, b / dt_np
    print(f"device: {jax.devices()[0].platform}, {jax.device_count()} device(s); batch {b}; "
          f"n_pupil {p.n_pupil}, {p.n_modes} modes, {p.detector_pixels}x{p.detector_pixels} pixels, SNR {p.snr}")
    print(f"JAX   batched step : {sps_jax:12,.0f} steps/s")
    print(f"numpy batched step : {sps_np:12,.0f} steps/s")
    print(f"ratio JAX / numpy  : {sps_jax / sps_np:12.1f} x")
    print("flops per step:")
    for k, v in flops.items():
        print(f"  {k:32s} {v:10,d}")
    print(f"  {'total':32s} {total:10,d}")
    print(f"measured float32 GEMM peak (2048^3): {peak:.1f} GFLOP/s")
    achieved = total * sps_jax / 1e9
    print(f"JAX step achieves {achieved:.1f} GFLOP/s = {100 * achieved / peak:.1f} % of that peak")
    print(f"target 50,000 steps/s: {'met' if sps_jax >= 50_000 else 'NOT met'}")


if __name__ == "__main__":
    main()
