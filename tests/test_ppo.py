"""The JAX PPO trainer: its pure pieces against numpy / torch, rollout semantics, learning,
bitwise resume and bad-input errors (tiny 3-mode problems, so the whole file stays fast)."""

import math

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.agents import common, ppo
from wavefront_rl.env import core
from wavefront_rl.env.benchmark import benchmark_evaluator, benchmark_keys, benchmark_screens
from wavefront_rl.env.params import EnvParams
from wavefront_rl.runs.policy import Policy

ENV = EnvParams(n_modes=3, n_actuators=3)  # SNR 100, episode length 4
UPDATES = 30
CFG = ppo.PPOConfig(num_envs=8, num_steps=50, minibatch_size=100, total_timesteps=400 * UPDATES)
EVAL = benchmark_evaluator(ppo.policy_mean, ENV)  # what a training run scores itself with


@pytest.fixture(scope="module")
def trained():
    """Two seeds trained for the full CFG (30 updates of 400 steps), with their history."""
    state0 = ppo.init([0, 1], ENV, CFG, evaluate=EVAL)
    state, history = ppo.train(state0)
    return state0, state, history


# --------------------------------------------------------------------------------------------
# Pure pieces
# --------------------------------------------------------------------------------------------


def sb3_gae(rewards, values, episode_starts, last_values, dones, gamma, lam):
    """SB3's RolloutBuffer.compute_returns_and_advantage, transcribed to numpy."""
    adv = np.zeros_like(rewards)
    last = 0.0
    for step in reversed(range(len(rewards))):
        if step == len(rewards) - 1:
            nnt, nv = 1.0 - dones, last_values
        else:
            nnt, nv = 1.0 - episode_starts[step + 1], values[step + 1]
        delta = rewards[step] + gamma * nv * nnt - values[step]
        last = delta + gamma * lam * nnt * last
        adv[step] = last
    return adv, adv + values


@pytest.mark.parametrize("gamma,lam", [(0.9, 0.95), (0.99, 1.0), (0.0, 0.95)])
def test_gae_matches_sb3(gamma, lam):
    rng = np.random.default_rng(0)
    T, N = 7, 3
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    dones = (rng.random((T, N)) < 0.3).astype(np.float32)
    last_value = rng.normal(size=N).astype(np.float32)
    starts = np.concatenate([np.ones((1, N), np.float32), dones[:-1]])  # SB3's episode_starts
    ref_adv, ref_ret = sb3_gae(rewards, values, starts, last_value, dones[-1], gamma, lam)
    adv, ret = ppo.gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(dones),
                       jnp.asarray(last_value), gamma, lam)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=1e-6)
    if gamma == 0.0:
        np.testing.assert_allclose(np.asarray(adv), rewards - values, atol=1e-6)


def test_normalized_advantages_use_unbiased_std():
    out = np.asarray(ppo.normalize_advantages(jnp.array([1.0, 2.0, 3.0, 4.0])))
    # mean 2.5, std (ddof=1) sqrt(5/3) = 1.2909944
    np.testing.assert_allclose(out, [-1.1618950, -0.3872983, 0.3872983, 1.1618950], rtol=1e-6)


def test_ppo_loss_hand_values():
    log_prob = jnp.array([0.0, 0.5, -0.5, 0.1])
    old = jnp.zeros(4)
    adv = jnp.array([1.0, 1.0, -1.0, -2.0])
    values = jnp.array([0.0, 1.0, 2.0, 3.0])
    returns = jnp.ones(4)
    entropy = jnp.ones(4)
    loss, aux = ppo.ppo_loss_terms(log_prob, old, adv, values, returns, entropy,
                                   clip_range=0.2, vf_coef=0.5, ent_coef=0.01)
    # ratios 1, e^.5, e^-.5, e^.1; min(adv r, adv clip(r)) = 1, 1.2, -0.8, -2 e^.1
    pg = -(1.0 + 1.2 - 0.8 - 2.0 * math.exp(0.1)) / 4.0
    assert float(aux["policy_loss"]) == pytest.approx(pg, rel=1e-6)
    assert float(aux["policy_loss"]) == pytest.approx(0.2025855, rel=1e-6)
    assert float(aux["value_loss"]) == pytest.approx(1.5, rel=1e-6)  # (1 + 0 + 1 + 4) / 4
    assert float(aux["entropy"]) == pytest.approx(1.0)
    assert float(loss) == pytest.approx(0.2025855 + 0.75 - 0.01, rel=1e-6)
    kl = np.mean([0.0, math.exp(0.5) - 1.5, math.exp(-0.5) - 0.5, math.exp(0.1) - 1.1])
    assert float(aux["approx_kl"]) == pytest.approx(kl, rel=1e-5)
    assert float(aux["clip_fraction"]) == pytest.approx(0.5)  # |r - 1| > 0.2 for e^.5, e^-.5


def test_gaussian_log_prob_and_entropy():
    from scipy.stats import norm

    mean = np.array([[0.1, -0.3], [1.0, 0.0]], np.float32)
    log_std = np.array([0.2, -0.5], np.float32)
    a = np.array([[0.5, 2.0], [-1.0, 0.3]], np.float32)
    ref = norm.logpdf(a, mean, np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(np.asarray(ppo.gaussian_log_prob(a, mean, log_std)), ref,
                               rtol=1e-5)
    ref_h = norm.entropy(0.0, np.exp(log_std)).sum()
    assert float(ppo.gaussian_entropy(jnp.asarray(log_std))) == pytest.approx(ref_h, rel=1e-6)


@pytest.mark.slow  # imports torch and SB3 (about 10 s on 2 cores); make test-all and CI run it
def test_policy_and_loss_gradient_match_sb3():
    """Our network, log-prob, entropy and loss gradient equal SB3's ActorCriticPolicy's."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3.common.policies import ActorCriticPolicy

    obs_size, act_size, cfg = 5, 2, ppo.PPOConfig(num_envs=4, num_steps=2, minibatch_size=8,
                                                  total_timesteps=8)
    params = ppo.init_params(jax.random.PRNGKey(3), obs_size, act_size, cfg)
    params["log_std"] = jnp.array([0.3, -0.2])
    policy = ActorCriticPolicy(
        gym.spaces.Box(-1, 1, (obs_size,)), gym.spaces.Box(-1, 1, (act_size,)), lambda _: 1e-3,
        net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh)
    layers = {"actor": [policy.mlp_extractor.policy_net[0], policy.mlp_extractor.policy_net[2],
                        policy.action_net],
              "critic": [policy.mlp_extractor.value_net[0], policy.mlp_extractor.value_net[2],
                         policy.value_net]}
    with torch.no_grad():
        for net, mods in layers.items():
            for i, m in enumerate(mods):
                m.weight.copy_(torch.tensor(np.asarray(params[net][f"Dense_{i}"]["kernel"]).T))
                m.bias.copy_(torch.tensor(np.asarray(params[net][f"Dense_{i}"]["bias"])))
        policy.log_std.copy_(torch.tensor(np.asarray(params["log_std"])))

    rng = np.random.default_rng(1)
    obs = rng.normal(size=(8, obs_size)).astype(np.float32)
    act = rng.normal(size=(8, act_size)).astype(np.float32) * 1.5
    old_lp = rng.normal(size=8).astype(np.float32) * 0.1 - 2.0
    adv = rng.normal(size=8).astype(np.float32)
    ret = rng.normal(size=8).astype(np.float32)

    v_t, lp_t, ent_t = policy.evaluate_actions(torch.tensor(obs), torch.tensor(act))
    np.testing.assert_allclose(np.asarray(ppo.value(params, obs)), v_t.detach().numpy()[:, 0],
                               rtol=1e-5, atol=1e-6)
    mean = ppo.policy_mean(params, obs)
    np.testing.assert_allclose(np.asarray(ppo.gaussian_log_prob(act, mean, params["log_std"])),
                               lp_t.detach().numpy(), rtol=1e-5)
    np.testing.assert_allclose(float(ppo.gaussian_entropy(params["log_std"])),
                               ent_t.detach().numpy()[0], rtol=1e-6)

    # SB3 PPO.train's loss for one minibatch (ent_coef 0.01 to exercise the entropy term).
    a_t = torch.tensor(adv)
    a_t = (a_t - a_t.mean()) / (a_t.std() + 1e-8)
    ratio = torch.exp(lp_t - torch.tensor(old_lp))
    pg = -torch.min(a_t * ratio, a_t * torch.clamp(ratio, 0.8, 1.2)).mean()
    loss_t = pg + 0.01 * -torch.mean(ent_t) + 0.5 * torch.nn.functional.mse_loss(
        torch.tensor(ret), v_t.flatten())
    policy.zero_grad()
    loss_t.backward()

    cfg = cfg.replace(ent_coef=0.01)
    # the old log-prob's tip/tilt part (only for the KL diagnostics; no gradient): with two
    # actuators, all of it
    batch = tuple(map(jnp.asarray, (obs, act, old_lp, old_lp, adv, ret)))
    (loss, _), grads = jax.value_and_grad(ppo._loss, has_aux=True)(params, batch, cfg.clip_range, cfg)
    assert float(loss) == pytest.approx(float(loss_t.detach()), rel=1e-5)
    for net, mods in layers.items():
        for i, m in enumerate(mods):
            np.testing.assert_allclose(np.asarray(grads[net][f"Dense_{i}"]["kernel"]).T,
                                       m.weight.grad.numpy(), rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(grads["log_std"]), policy.log_std.grad.numpy(),
                               rtol=2e-4, atol=1e-6)


def test_optimizer_matches_torch_clip_and_adam():
    """Global-norm clip 0.5 (torch semantics) then Adam(eps=1e-5), learning rate changed per step."""
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    p0 = {"a": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=5).astype(np.float32)}
    cfg = ppo.PPOConfig()
    tx = ppo.make_optimizer(cfg)
    params = jax.tree.map(jnp.asarray, p0)
    opt_state = tx.init(params)
    tp = [torch.tensor(p0["a"], requires_grad=True), torch.tensor(p0["b"], requires_grad=True)]
    topt = torch.optim.Adam(tp, lr=1e-3, eps=1e-5)
    clipped = 0
    for step in range(6):
        scale = [0.05, 3.0][step % 2]  # below and above max_grad_norm
        g = {"a": (rng.normal(size=(3, 4)) * scale).astype(np.float32),
             "b": (rng.normal(size=5) * scale).astype(np.float32)}
        lr = 1e-3 * (1 - step / 10)
        opt_state.hyperparams["learning_rate"] = jnp.float32(lr)
        updates, opt_state = tx.update(jax.tree.map(jnp.asarray, g), opt_state, params)
        params = jax.tree.map(lambda p, u: p + u, params, updates)
        for t, k in zip(tp, ("a", "b")):
            t.grad = torch.tensor(g[k])
        clipped += float(torch.nn.utils.clip_grad_norm_(tp, 0.5)) > 0.5
        for group in topt.param_groups:
            group["lr"] = lr
        topt.step()
    assert clipped == 3
    np.testing.assert_allclose(np.asarray(params["a"]), tp[0].detach().numpy(), rtol=1e-6,
                               atol=1e-7)
    np.testing.assert_allclose(np.asarray(params["b"]), tp[1].detach().numpy(), rtol=1e-6,
                               atol=1e-7)


def test_learning_rate_schedule():
    cfg = ppo.PPOConfig(total_timesteps=80_000)  # 10 updates of 8000
    assert float(ppo.learning_rate_at(0, cfg)) == pytest.approx(1e-3 * (1 - 8000 / 80_000))
    assert float(ppo.learning_rate_at(4, cfg)) == pytest.approx(1e-3 * 0.5)
    assert float(ppo.learning_rate_at(9, cfg)) == 0.0
    const = cfg.replace(lr_schedule="constant", learning_rate=3e-4)
    assert [float(ppo.learning_rate_at(i, const)) for i in (0, 9)] == pytest.approx([3e-4] * 2)
    # A last, partial update (SB3 would go negative) is clamped at 0.
    partial = ppo.PPOConfig(total_timesteps=20_000)
    assert partial.num_updates == 3 and float(ppo.learning_rate_at(2, partial)) == 0.0


def test_network_init_matches_sb3_conventions():
    cfg = ppo.PPOConfig()
    p = ppo.init_params(jax.random.PRNGKey(0), 533, 21, cfg)
    k = {n: [np.asarray(p[n][f"Dense_{i}"]["kernel"]) for i in range(3)] for n in ("actor", "critic")}
    assert [x.shape for x in k["actor"]] == [(533, 64), (64, 64), (64, 21)]
    assert [x.shape for x in k["critic"]] == [(533, 64), (64, 64), (64, 1)]
    for net, gains in (("actor", (2**0.5, 2**0.5, 0.01)), ("critic", (2**0.5, 2**0.5, 1.0))):
        for w, g in zip(k[net], gains):  # orthogonal columns of norm `gain`
            np.testing.assert_allclose(w.T @ w, g * g * np.eye(w.shape[1]), atol=1e-5 * max(g * g, 1))
        for i in range(3):
            assert not np.any(np.asarray(p[net][f"Dense_{i}"]["bias"]))
    np.testing.assert_array_equal(np.asarray(p["log_std"]), np.zeros(21))


# --------------------------------------------------------------------------------------------
# Rollout semantics
# --------------------------------------------------------------------------------------------


ROLLOUT_CFG = CFG.replace(log_std_init=1.0, gamma=0.5)  # std e: many samples outside [-1, 1]
START = 2  # start mid-episode


@pytest.fixture(scope="module")
def rollout_run():
    """One rollout from step 2 of the episodes, with the critic set to the constant 0.7."""
    s = jax.tree.map(lambda x: x[0], ppo.init([5], ENV, ROLLOUT_CFG))
    params = jax.tree.map(lambda x: x, s.params)
    params["critic"] = jax.tree.map(jnp.zeros_like, params["critic"])
    params["critic"]["Dense_2"]["bias"] = jnp.array([0.7])
    # the shared step index and the environments' clocks agree (the rollout's invariant)
    env0 = s.env_state.replace(time=jnp.full_like(s.env_state.time, START))
    out = jax.jit(ppo.rollout, static_argnums=(5, 6))(params, env0, s.obs, s.key,
                                                      jnp.int32(START), ENV, ROLLOUT_CFG)
    return params, env0, out


def test_rollout_clips_for_env_and_stores_unclipped(rollout_run):
    params, _, (traj, _, obs, _, _) = rollout_run
    a = np.asarray(traj.action)
    assert a.shape == (ROLLOUT_CFG.num_steps, ROLLOUT_CFG.num_envs, ENV.n_actuators)
    assert np.mean(np.abs(a) > 1) > 0.3  # stored unclipped
    # the next observation ends with the command the env received: clip(a), or 0 after a reset
    prev_cmd = np.asarray(traj.obs)[1:, :, -ENV.n_actuators:]
    done = np.asarray(traj.done)
    expected = np.where(done[:-1, :, None], 0.0, np.clip(a[:-1], -1, 1))
    np.testing.assert_allclose(prev_cmd, expected, atol=1e-7)
    np.testing.assert_allclose(np.asarray(obs)[:, -ENV.n_actuators:],
                               np.where(done[-1, :, None], 0.0, np.clip(a[-1], -1, 1)), atol=1e-7)
    # log-prob and value of the stored (unclipped) action under the rollout's policy
    lp = ppo.gaussian_log_prob(traj.action, ppo.policy_mean(params, traj.obs), params["log_std"])
    np.testing.assert_allclose(np.asarray(traj.log_prob), np.asarray(lp), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(traj.value), 0.7, rtol=1e-6)


def test_rollout_truncates_synchronously_and_resets(rollout_run):
    _, env0, (traj, env_state, _, t, last_done) = rollout_run
    n, L = ROLLOUT_CFG.num_steps, ENV.episode_length
    done = np.asarray(traj.done)
    steps = START + np.arange(n)
    assert np.array_equal(done, np.broadcast_to(((steps + 1) % L == 0)[:, None], done.shape))
    assert done[1].all() and not done[0].any()
    assert int(t) == (START + n) % L
    np.testing.assert_array_equal(np.asarray(env_state.time), (START + n) % L)
    np.testing.assert_array_equal(np.asarray(last_done), done[-1])
    # after the resets the environments hold new screens
    assert not np.allclose(np.asarray(env_state.aberration_nm), np.asarray(env0.aberration_nm))


def test_truncation_bootstraps_with_terminal_value(rollout_run):
    """SB3: reward += gamma * V(terminal obs) on truncation (here gamma 0.5, V = 0.7)."""
    _, _, (traj, _, _, _, _) = rollout_run
    boot = np.asarray(traj.reward) - np.asarray(traj.raw_reward)
    np.testing.assert_allclose(boot, np.where(np.asarray(traj.done), 0.5 * 0.7, 0.0), atol=1e-6)
    assert np.all(np.asarray(traj.raw_reward) <= 0) and np.all(np.asarray(traj.raw_reward) >= -1)


# --------------------------------------------------------------------------------------------
# Training, evaluation, resume
# --------------------------------------------------------------------------------------------


def test_training_improves_benchmark_strehl(trained):
    state0, state, history = trained
    assert len(history) == UPDATES and np.all(np.asarray(state.update) == UPDATES)
    before = common.evaluate_members(state0)["bench_strehl_mean"]
    after = np.mean([h["bench_strehl_mean"] for h in history[-5:]], axis=0)
    # measured: 0.23 before, 0.86 and 0.90 over the last 5 of 30 updates (seeds 0, 1)
    assert np.all(after > np.asarray(before) + 0.2), (before, after)
    assert history[0]["learning_rate"][0] == pytest.approx(1e-3 * (1 - 400 / (400 * UPDATES)))
    assert history[-1]["learning_rate"][0] == 0.0
    assert [int(h["timesteps"][0]) for h in history[:3]] == [400, 800, 1200]
    h = history[-1]
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
              "train_reward_mean", "bench_strehl_measured_mean", "bench_strehl_p25"):
        assert np.all(np.isfinite(h[k])), k
    assert h["bench_strehl_p25"][0] <= h["bench_strehl_median"][0] <= h["bench_strehl_p75"][0]
    assert h["bench_strehl_per_step"].shape == (2, ENV.episode_length + 1)
    assert not np.array_equal(state.params["log_std"][0], state.params["log_std"][1])


def test_evaluation_is_fixed_and_uses_the_mean_action(trained):
    _, state, _ = trained
    m1, m2 = jax.device_get(common.evaluate_members(state)), jax.device_get(common.evaluate_members(state))
    for k in m1:
        np.testing.assert_array_equal(m1[k], m2[k])
    # an independent loop over the documented keys, with the deterministic action
    params = common.seed_params(state, 1)
    screens = np.asarray(benchmark_screens(ENV))
    noise_key = benchmark_keys()[1]

    @jax.jit
    def episode(params):
        keys = [jax.random.split(jax.random.fold_in(noise_key, i), 100) for i in range(5)]
        obs, st, info = jax.vmap(lambda k, c: core.reset_to(k, c, ENV))(keys[0], screens)
        per_step = [info["strehl"].mean()]
        for i in range(1, ENV.episode_length + 1):
            a = jnp.clip(ppo.policy_mean(params, obs), -1, 1)
            obs, st, _, _, _, info = jax.vmap(lambda k, s, a: core.step(k, s, a, ENV))(keys[i], st, a)
            per_step.append(info["strehl"].mean())
        return jnp.stack(per_step), info["strehl_measured"]

    per_step, measured = episode(params)
    np.testing.assert_allclose(m1["bench_strehl_per_step"][1], np.asarray(per_step), rtol=1e-5)
    assert m1["bench_strehl_measured_median"][1] == pytest.approx(
        float(np.median(np.asarray(measured))), rel=1e-5)


def test_testbed_policy_matches_deterministic_action(trained):
    """The testbed controller (numpy, one frame at a time) is the training's evaluation action."""
    _, state, _ = trained
    params = common.seed_params(state, 0)
    obs = np.asarray(state.obs[0])[:8]
    m = ENV.detector_pixels
    images = obs[:, : 2 * m * m].reshape(-1, 2, m, m)
    policy = Policy(params, ENV)
    ours = np.stack([policy(im[0], im[1], o[-ENV.n_actuators:]) for im, o in zip(images, obs)])
    np.testing.assert_allclose(ours, np.asarray(ppo.deterministic_action(params, obs)), atol=1e-5)


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_evaluation_is_what_the_caller_passes():
    """Without an evaluate function an update reports no benchmark metrics (and the trainer
    does not import the benchmark); ppo.evaluate then says what is missing."""
    state = ppo.init([0], ENV, CFG)
    _, history = ppo.train(state, num_updates=1)
    assert "bench_strehl_mean" not in history[0] and "policy_loss" in history[0]
    with pytest.raises(ValueError, match="no evaluate function"):
        common.evaluate_members(state)
    assert "benchmark" not in ppo.__dict__ and not hasattr(ppo, "benchmark_metrics")


def test_resume_is_bitwise(trained):
    state0, _, _ = trained
    straight, _ = ppo.train(state0, num_updates=3)
    first, _ = ppo.train(state0, num_updates=2)
    blob = flax.serialization.to_bytes(first)
    restored = flax.serialization.from_bytes(ppo.init([0, 1], ENV, CFG, evaluate=EVAL), blob)
    resumed, hist = ppo.train(restored, num_updates=1)
    assert len(hist) == 1 and int(hist[0]["timesteps"][0]) == 1200
    a, b = jax.tree.leaves(straight), jax.tree.leaves(resumed)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # and the run really moved: resuming from the wrong point differs
    assert not np.array_equal(np.asarray(first.params["log_std"]), np.asarray(resumed.params["log_std"]))


@pytest.mark.slow  # a third compiled program (one seed): about 12 s of CPU; make test-all and CI run it
def test_seed_batch_independence(trained):
    """Seed 1 trained alongside seed 0 equals seed 1 trained alone (up to float rounding)."""
    state0, _, _ = trained
    both, _ = ppo.train(state0, num_updates=2)
    # alone and without the benchmark evaluation, which does not touch training: the compiled
    # update of test_evaluation_is_what_the_caller_passes (one compilation fewer)
    alone, _ = ppo.train(ppo.init([1], ENV, CFG), num_updates=2)
    for x, y in zip(jax.tree.leaves(both.params), jax.tree.leaves(alone.params)):
        np.testing.assert_allclose(np.asarray(x)[1], np.asarray(y)[0], rtol=1e-4, atol=1e-6)


@pytest.mark.slow  # two more compiled programs (target_kl is static): about 40 s of CPU on 2 cores
def test_target_kl_early_stopping():
    """SB3's target_kl: a huge target changes nothing (same parameters up to float rounding, as
    it is a different compiled program; every minibatch applied); a tiny one applies only the first minibatch of each update (its KL is 0 before
    the step, the next one's is not), so the parameters move far less."""
    cfg = CFG  # (one seed, no evaluate: the compiled update of test_seed_batch_independence)
    off, h_off = ppo.train(ppo.init([0], ENV, cfg), num_updates=2)
    huge, h_huge = ppo.train(ppo.init([0], ENV, cfg.replace(target_kl=1e9)), num_updates=2)
    tiny, h_tiny = ppo.train(ppo.init([0], ENV, cfg.replace(target_kl=1e-9)), num_updates=2)
    for x, y in zip(jax.tree.leaves(off.params), jax.tree.leaves(huge.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=5e-6)
    full = cfg.n_epochs * cfg.num_minibatches
    assert [float(h["minibatch_steps"][0]) for h in h_off] == [full, full]
    assert [float(h["minibatch_steps"][0]) for h in h_huge] == [full, full]
    assert [float(h["minibatch_steps"][0]) for h in h_tiny] == [1.0, 1.0]
    init = ppo.init([0], ENV, cfg).params
    moved = lambda p: float(np.abs(np.asarray(p["log_std"]) - np.asarray(init["log_std"])).max())
    assert 0 < moved(tiny.params) < 0.2 * moved(off.params)
    assert float(h_tiny[0]["approx_kl"][0]) > 1.5e-9


# --------------------------------------------------------------------------------------------
# Bad inputs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("changes,name", [
    (dict(num_envs=0), "num_envs"),
    (dict(num_steps=2.5), "num_steps"),
    (dict(minibatch_size=300), "minibatch_size"),  # 8000 % 300 != 0
    (dict(minibatch_size=1, num_envs=1, num_steps=1, total_timesteps=1), "minibatch_size"),
    (dict(n_epochs=0), "n_epochs"),
    (dict(learning_rate=-1e-3), "learning_rate"),
    (dict(learning_rate=float("nan")), "learning_rate"),
    (dict(lr_schedule="cosine"), "lr_schedule"),
    (dict(gamma=1.5), "gamma"),
    (dict(gae_lambda=-0.1), "gae_lambda"),
    (dict(clip_range=0.0), "clip_range"),
    (dict(vf_coef=-1.0), "vf_coef"),
    (dict(ent_coef=-0.01), "ent_coef"),
    (dict(max_grad_norm=0.0), "max_grad_norm"),
    (dict(adam_eps=0.0), "adam_eps"),
    (dict(total_timesteps=4000), "total_timesteps"),  # less than one buffer
    (dict(hidden_sizes=()), "hidden_sizes"),
    (dict(hidden_sizes=(64, 0)), "hidden_sizes"),
    (dict(normalize_advantage=1), "normalize_advantage"),
    (dict(target_kl=0.0), "target_kl"),
    (dict(target_kl=float("inf")), "target_kl"),
])
def test_config_errors_name_the_parameter(changes, name):
    with pytest.raises(ValueError, match=name):
        ppo.PPOConfig(**changes)


def test_config_accepts_list_hidden_sizes_and_is_hashable():
    cfg = ppo.PPOConfig(hidden_sizes=[32, 32])
    assert cfg.hidden_sizes == (32, 32) and hash(cfg) == hash(ppo.PPOConfig(hidden_sizes=(32, 32)))
    assert (cfg.batch_size, cfg.num_minibatches, cfg.num_updates) == (8000, 16, 1250)


@pytest.mark.parametrize("seeds,match", [([], "seeds"), ([0, 0], "distinct"), ([1.5], "seeds"),
                                         ([-1], "seeds"), (3, "seeds")])
def test_init_rejects_bad_seeds(seeds, match):
    with pytest.raises(ValueError, match=match):
        ppo.init(seeds, ENV, CFG)


def test_init_rejects_wrong_types():
    with pytest.raises(TypeError, match="env_params"):
        ppo.init([0], {"n_modes": 3}, CFG)
    with pytest.raises(TypeError, match="cfg"):
        ppo.init([0], ENV, {"num_envs": 8})
    with pytest.raises(ValueError, match="num_updates"):
        ppo.train(ppo.init([0], ENV, CFG), num_updates=-1)
