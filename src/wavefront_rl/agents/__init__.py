"""Agents: the PPO trainer (:mod:`wavefront_rl.agents.ppo`)."""
