"""What limits the last percent of Strehl of a trained run (docs/training.md).

Usage: python scripts/limits_study.py RUN_DIR [--screens 1000] [--output limits.json]

For every seed of the run, on the benchmark and on N fresh screens:

* the mean noise-free Strehl after the reset and after each step of the episode (does the
  agent still improve at the last step, or has it converged within the episode?);
* the same policy evaluated without photon/read noise in its images (``snr = none``): what
  the observation noise of SNR 100 costs at the end of the episode;
* the residual after the episode, tip/tilt and higher-order modes apart, in nm RMS, and the
  Strehl a Mahajan law ``exp(-(2 pi sigma / lambda)^2)`` gives for it;
* the residual of every mode (Noll 2 onwards) after the reset and after each step, RMS over
  the benchmark screens in nm, and how much of it the last step removes: a policy limited by a
  few hard screens and one limited by its precision everywhere look different here;
* the noise floor of the reward: at a perfect correction, the spread of the Strehl measured
  on the noisy image (SNR of the run), i.e. how well one reward can tell SR 0.99 from 1;
* the policy's exploration std (action units and nm; PPO's learned one with tip/tilt and the
  rest apart), from the last row of metrics.csv.

Works for every agent (``--agent ppo|td3|sac|naf`` runs).
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_constants, benchmark_metrics, run_episode
from wavefront_rl.runs.policy import evaluate_policy, load_policies
from wavefront_rl.runs.rundir import read_metrics


def per_mode_residual_nm(policy):
    """``(episode_length + 1, n_modes)``: RMS over the benchmark screens of each mode's
    residual (nm) after the reset (row 0) and after each step, with the benchmark's noise."""
    p = policy.env_params
    screens, noise_key = benchmark_constants(p)
    act = lambda o: policy.act_fn(policy.params, o)
    _, infos = jax.jit(lambda s, k: run_episode(act, p, s, k))(jnp.asarray(screens),
                                                               jnp.asarray(noise_key))
    commands = jnp.clip(infos["action"], -1.0, 1.0)
    residuals = jnp.concatenate([jnp.asarray(screens)[None],
                                 screens[None] + jax.vmap(lambda a: core.dm_shape_nm(a, p))(commands)])
    return np.sqrt(np.mean(np.asarray(residuals) ** 2, axis=1))


def reward_noise_floor(params, n=20000):
    """Measured Strehl at a perfect correction (residual 0) over ``n`` noise draws."""
    zero = jnp.zeros((n, params.n_modes), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(7), n)
    _, _, info = jax.vmap(lambda k, c: core.reset_to(k, c, params))(keys, zero)
    sr = np.asarray(info["strehl_measured"])
    r = np.asarray(core.reward_from_strehl(info["strehl_measured"]))
    return {"strehl_measured_mean": float(sr.mean()), "strehl_measured_std": float(sr.std()),
            "reward_mean": float(r.mean()), "reward_of_sr_0.99": float(-(0.01 ** 0.4))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--screens", type=int, default=1000)
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()
    policies = load_policies(args.run_dir)
    p = policies[0].env_params
    out = {"run": str(args.run_dir), "reward_noise_floor": reward_noise_floor(p), "seeds": []}
    last_rows = {r["seed"]: r for r in read_metrics(args.run_dir)}
    for policy in policies:
        bench = evaluate_policy(policy)
        fresh = evaluate_policy(policy, n_screens=args.screens, seed=1)
        noise_free = evaluate_policy(policy, p.replace(snr=None))
        # the training's own benchmark diagnostics (same screens and noise as bench above)
        bench_diag = jax.jit(benchmark_metrics, static_argnums=(0, 1))(
            lambda o: policy.act_fn(policy.params, o), p)
        diag = {k: float(bench_diag[f"bench_{k}"]) for k in
                ("residual_rms_nm", "residual_rms_nm_no_tiptilt", "image_offset_px")}
        row = last_rows[str(policy.seed)]
        scale = p.resolved_action_scale_nm
        res = diag["residual_rms_nm"]
        out["seeds"].append({
            "seed": policy.seed,
            "benchmark_strehl_per_step": [bench["strehl_initial_mean"], *bench["strehl_per_step_mean"]],
            "fresh_strehl_per_step": [fresh["strehl_initial_mean"], *fresh["strehl_per_step_mean"]],
            "benchmark_strehl": bench["strehl"]["mean"],
            "benchmark_strehl_noise_free_images": noise_free["strehl"]["mean"],
            "residual_rms_nm": res,
            "residual_rms_nm_no_tiptilt": diag["residual_rms_nm_no_tiptilt"],
            "residual_rms_nm_tiptilt": float(np.sqrt(max(res ** 2 - diag["residual_rms_nm_no_tiptilt"] ** 2, 0))),
            "mahajan_strehl_of_mean_residual": float(np.exp(-(2 * np.pi * res / p.wavelength_nm) ** 2)),
            "image_offset_px": diag["image_offset_px"],
        })
        # PPO learns its exploration std (tip/tilt and the rest apart); TD3 / NAF add a fixed
        # one (the mean over the environments); SAC's is in the same column
        std_tt = float(row.get("std_tiptilt") or row.get("exploration_std") or "nan")
        std_hi = float(row.get("std_higher") or row.get("exploration_std") or "nan")
        out["seeds"][-1].update(std_tiptilt=std_tt, std_higher=std_hi, std_tiptilt_nm=std_tt * scale,
                                std_higher_nm=std_hi * scale)
        modes = per_mode_residual_nm(policy)
        out["seeds"][-1].update(
            residual_rms_nm_per_mode_per_step=np.round(modes, 3).tolist(),
            last_step_residual_ratio_per_mode=np.round(modes[-1] / modes[-2], 3).tolist())
        s = out["seeds"][-1]
        print(f"seed {policy.seed}: SR per step (benchmark) "
              + " ".join(f"{x:.4f}" for x in s["benchmark_strehl_per_step"])
              + f"; noise-free images {s['benchmark_strehl_noise_free_images']:.4f}; residual "
              f"{res:.2f} nm (tip/tilt {s['residual_rms_nm_tiptilt']:.2f}, rest "
              f"{s['residual_rms_nm_no_tiptilt']:.2f}); std {s['std_tiptilt_nm']:.2f} / "
              f"{s['std_higher_nm']:.2f} nm")
        print("  residual per mode after the episode (nm, Noll 2 on): "
              + " ".join(f"{x:.1f}" for x in modes[-1])
              + f"; the last step keeps {np.median(modes[-1] / modes[-2]):.2f} of it (median over modes)")
    f = out["reward_noise_floor"]
    print(f"perfect correction at SNR {p.snr}: measured SR {f['strehl_measured_mean']:.4f} "
          f"+- {f['strehl_measured_std']:.4f}")
    if args.output:
        args.output.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
