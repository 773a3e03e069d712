"""Stable-Baselines3 PPO against our JAX PPO: same environment, hyperparameters and steps.

Usage: python benchmarks/vs_sb3.py [--steps 200000] [--seed 0] [--sb3-envs 16]

SB3 trains on our Gymnasium environment through ``gymnasium.make`` wrapped in SB3's
``DummyVecEnv`` (the way an SB3 user would run it), with the paper's hyperparameters (8000-step
rollouts, minibatch 500, 10 epochs, gamma 0, lr 1e-3 decayed linearly over the run). Our trainer
runs the same configuration. Both are scored on the 100 benchmark screens (noise-free
end-of-episode Strehl, deterministic policy) at the same step counts. Prints steps/s of each and
their ratio. Wall times exclude neither compilation nor evaluation; the JAX evaluation runs after
every update (inside the compiled program), SB3's only at the end.
"""

import argparse
import time

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

import wavefront_rl  # noqa: F401
from wavefront_rl.agents import ppo
from wavefront_rl.env.benchmark import benchmark_evaluator, evaluate_host_policy
from wavefront_rl.env.gym_env import ENV_ID
from wavefront_rl.env.params import EnvParams


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sb3-envs", type=int, default=16, help="SB3 n_envs (n_steps = 8000 / n_envs)")
    args = ap.parse_args()
    params = EnvParams()
    torch.set_num_threads(2)

    # --- ours
    cfg = ppo.PPOConfig(total_timesteps=args.steps)
    t0 = time.perf_counter()
    state = ppo.init([args.seed], params, cfg, evaluate=benchmark_evaluator(ppo.policy_mean, params))
    state, history = ppo.train(state)
    ours_s = time.perf_counter() - t0
    ours_sr = float(history[-1]["bench_strehl_mean"][0])
    ours_steps = int(history[-1]["timesteps"][0])

    # --- SB3
    torch.manual_seed(args.seed)
    venv = DummyVecEnv([lambda: gym.make(ENV_ID) for _ in range(args.sb3_envs)])
    venv.seed(args.seed)
    model = PPO(
        "MlpPolicy", venv, n_steps=8000 // args.sb3_envs, batch_size=500, n_epochs=10, gamma=0.0,
        gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
        learning_rate=lambda progress: 1e-3 * progress, seed=args.seed, device="cpu", verbose=0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
    )
    t0 = time.perf_counter()
    model.learn(ours_steps)
    sb3_s = time.perf_counter() - t0
    sb3_sr = float(evaluate_host_policy(lambda o: model.predict(o, deterministic=True)[0], params)["strehl"].mean())

    print(f"{ours_steps:,} steps, reference case (21 modes, 125 nm, SNR 100), seed {args.seed}")
    print(f"ours (JAX, {cfg.num_envs} envs x {cfg.num_steps} steps, incl. compile): {ours_s:8.1f} s  {ours_steps / ours_s:9,.0f} steps/s  benchmark SR {ours_sr:.4f}")
    print(f"SB3 (DummyVecEnv, {args.sb3_envs} envs):   {sb3_s:8.1f} s  {ours_steps / sb3_s:9,.0f} steps/s  benchmark SR {sb3_sr:.4f}")
    print(f"speed ratio ours / SB3: {sb3_s / ours_s:.1f} x (target >= 5 x)")


if __name__ == "__main__":
    main()
