"""The agent registry (wavefront_rl.agents): cheap to import, carried by run configurations, and
the Gymnasium half of the protocol as methods of :class:`~wavefront_rl.agents.Agent`."""

import subprocess
import sys

import jax
import numpy as np
import pytest

from wavefront_rl import agents
from wavefront_rl.runs.config import RunConfig, read_config_file, resolve

HEAVY = ("flax", "optax", "wavefront_rl.agents.ppo", "wavefront_rl.agents.offpolicy")


def _loaded_after(code: str) -> list:
    out = subprocess.run([sys.executable, "-c", f"import sys\n{code}\n"
                          f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"],
                         capture_output=True, text=True, check=True)
    return eval(out.stdout.strip().splitlines()[-1])


def test_importing_the_command_line_loads_no_agent_nor_flax_or_optax():
    """``wavefront-rl --help`` must not pay for the agents' imports: the registry and the run
    configuration's field tables load an agent's module only when first needed (and the check
    can fail: resolving a configuration of both agents loads them all)."""
    assert _loaded_after("import wavefront_rl.cli") == []
    assert _loaded_after("import wavefront_rl.cli\nfrom wavefront_rl.runs.config import resolve\n"
                         "resolve({}, agent='ppo'); resolve({}, agent='naf')") == sorted(HEAVY)


def test_a_run_configuration_carries_its_agent_and_writes_its_name():
    naf = resolve(read_config_file("quick"), agent="naf")
    assert naf.agent is agents.get("naf") and naf.to_dict()["agent"] == "naf"
    ppo = resolve(read_config_file("quick"))
    # the paper's agent predates the others: its configurations name none, as before
    assert ppo.agent is agents.DEFAULT_AGENT and ppo.agent.predates_agents
    assert "agent" not in ppo.to_dict()
    assert [a.name for a in agents.AGENTS.values() if a.predates_agents] == ["ppo"]
    # given by name, the agent is looked up
    assert RunConfig((0,), naf.env, "naf", naf.algo) == naf
    with pytest.raises(ValueError, match="^agent must be one of ppo, td3, sac, naf, got 'dqn'$"):
        RunConfig((0,), naf.env, "dqn")


@pytest.mark.parametrize("method, args", [
    ("train_gymnasium_state", (None, None)), ("checkpoint_dict", (None,)),
    ("from_checkpoint_dict", ({}, 515, 3, None)), ("complete_params", ({}, 515, 3, None)),
    ("empty_buffer", (515, 3, None)), ("fill_buffer", (None, {})),
])
def test_an_agent_without_gymnasium_training_refuses_in_one_line(method, args):
    ppo = agents.get("ppo")
    assert not ppo.trains_through_gymnasium
    with pytest.raises(ValueError) as e:
        getattr(ppo, method)(*args)
    assert str(e.value) == ("agent 'ppo' does not train through the Gymnasium interface (frame "
                            "by frame); the agents that do: td3, sac, naf")


def test_the_gymnasium_methods_of_an_agent_train_checkpoint_and_complete():
    """Through :class:`Agent` alone: a training frame by frame, its checkpoint read back into
    the same state, the state's buffer rebuilt from its transitions, and a policy file's
    acting parameters completed into a whole set."""
    import gymnasium as gym

    import wavefront_rl  # noqa: F401 (registers the environment)

    naf = agents.get("naf")
    assert naf.trains_through_gymnasium
    cfg = naf.make_config(num_envs=10, gradient_steps=2, policy_delay=2, minibatch_size=16,
                          critic_hidden_sizes=(16,), actor_hidden_sizes=(16,), buffer_size=100,
                          learning_starts=16, steps_per_update=1, total_timesteps=40)
    env = gym.make("wavefront_rl/PhaseDiversity-v0", n_modes=3, n_actuators=3)
    obs_size, n_act = 515, 3
    seen = []
    state = naf.train_gymnasium_state(env, cfg, 30, seed=1, callback=lambda s, i: seen.append(s))
    assert seen == [10, 20, 30] and state.steps == 30 and int(state.buffer.size) == 30

    back = naf.from_checkpoint_dict(naf.checkpoint_dict(state), obs_size, n_act, cfg)
    assert (back.steps, back.episode, back.buffer) == (state.steps, state.episode, None)
    for a, b in zip(jax.tree.leaves((state.params, state.opt_state, state.key)),
                    jax.tree.leaves((back.params, back.opt_state, back.key))):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="the checkpoint's parameters"):
        naf.from_checkpoint_dict(naf.checkpoint_dict(state), obs_size + 2, n_act, cfg)

    n = int(state.buffer.size)
    refilled = naf.fill_buffer(naf.empty_buffer(obs_size, n_act, cfg),
                               {k: np.asarray(v[:n]) for k, v in state.buffer.data.items()})
    assert int(refilled.size) == n
    for k in state.buffer.data:
        np.testing.assert_array_equal(refilled.data[k], state.buffer.data[k])

    acting = naf.acting_params(state.params)
    full, fresh = naf.complete_params(acting, obs_size, n_act, cfg, seed=1)
    assert set(fresh) == set(state.params) - set(acting) and "critic" in fresh
    np.testing.assert_array_equal(full["actor"]["Dense_0"]["kernel"],
                                  state.params["actor"]["Dense_0"]["kernel"])
