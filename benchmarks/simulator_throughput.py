"""Environment steps per second of the batched JAX step against a straightforward numpy step
and against the registered Gymnasium vector environment.

Usage: python benchmarks/simulator_throughput.py [--batch 1024] [--seconds 3] [--rounds 5]

Both implementations do the same work per step: pupil phase of 21 Zernike modes, the in-focus and
diversity fields, two 16 x 16 MFT images, Poisson + read noise at SNR 100, the Strehl ratios and
the reward. Prints steps/s of each and their ratio, the floating-point operations of one step,
the machine's measured float32 matrix-multiply peak, and the fraction of it the JAX step reaches.

Then the core step against ``gym.make_vec("wavefront_rl/PhaseDiversity-v0", num_envs=batch,
vectorization_mode="vector_entry_point")`` stepped with a fixed random numpy action array, as any
Gymnasium-based library drives it: each timed call is one whole episode (``episode_length``
steps, the last with the same-step auto-reset), so the mix of plain and reset steps is the one
training sees. The two are measured in turn (core, vector env, core, ...) for ``--rounds``
rounds, so that other load on the machine slows both alike; the medians and their ratio are
printed against the 70 % target.
"""

import argparse
import statistics
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

import wavefront_rl  # noqa: F401  (registers the environment)
from wavefront_rl.env import core
from wavefront_rl.env.gym_env import ENV_ID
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


def time_calls(fn, seconds, warmup=True):
    """Mean wall time of one ``fn()`` over a window of ``seconds`` (after one warm-up call)."""
    if warmup:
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


def core_vs_vector_env(p: EnvParams, b: int, seconds: float, rounds: int) -> tuple[list, list]:
    """Steps/s of ``jax.jit(jax.vmap(core.step))`` and of the registered vector environment.

    Measured alternately, ``rounds`` times each, ``seconds`` per measurement; returns both lists.
    """
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    _, state = jax.vmap(core.reset, in_axes=(0, None))(keys, p)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (b, p.n_actuators), minval=-1, maxval=1)
    step = jax.jit(jax.vmap(lambda k, s, a: core.step(k, s, a, p)))
    core_call = lambda: jax.block_until_ready(step(keys, state, actions))

    venv = gym.make_vec(ENV_ID, num_envs=b, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    venv_actions = np.random.default_rng(1).uniform(-1, 1, (b, p.n_actuators)).astype(np.float32)

    def episode():  # the step returns host numpy arrays, so nothing is left to wait for
        for _ in range(p.episode_length):
            venv.step(venv_actions)

    core_call(), episode()  # compile / warm up both before the first timed window
    sps_core, sps_venv = [], []
    for _ in range(rounds):
        sps_core.append(b / time_calls(core_call, seconds, warmup=False))
        sps_venv.append(b * p.episode_length / time_calls(episode, seconds, warmup=False))
    venv.close()
    return sps_core, sps_venv


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024, help="environments stepped per call")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement")
    ap.add_argument("--rounds", type=int, default=5,
                    help="alternating core / vector-environment measurements (medians reported)")
    args = ap.parse_args()
    p = EnvParams()  # the registered environment's defaults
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

    sps_core, sps_venv = core_vs_vector_env(p, b, args.seconds, args.rounds)
    med_core, med_venv = statistics.median(sps_core), statistics.median(sps_venv)
    ratio = 100 * med_venv / med_core
    print(f"core against the Gymnasium vector env, batch {b}, {args.rounds} interleaved rounds of "
          f"{args.seconds:g} s each, episodes of {p.episode_length} steps (auto-reset included):")
    print(f"core jit(vmap(step))   : {med_core:12,.0f} steps/s median  "
          f"({', '.join(f'{v:,.0f}' for v in sps_core)})")
    print(f"vector env (make_vec)  : {med_venv:12,.0f} steps/s median  "
          f"({', '.join(f'{v:,.0f}' for v in sps_venv)})")
    print(f"vector env / core      : {ratio:12.1f} % of the medians (per round: "
          f"{', '.join(f'{100 * v / c:.0f}' for c, v in zip(sps_core, sps_venv))} %); "
          f"target 70 %: {'met' if ratio >= 70 else 'NOT met'}")


if __name__ == "__main__":
    main()
