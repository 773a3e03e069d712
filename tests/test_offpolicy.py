"""The off-policy agents (TD3, SAC, NAF): replay buffer, critic regression, learning, resume,
configuration errors and the run directory they share with PPO."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wavefront_rl.agents import offpolicy, replay
from wavefront_rl.cli import main
from wavefront_rl.runs.config import ConfigError, read_config_file, resolve
from wavefront_rl.runs.rundir import read_metrics

#: A run of the quick problem (3 modes) that trains in seconds: 8 environments, 5 iterations
#: per update (40 steps), small networks.
TINY_OFF = ["--config", "quick", "--no-progress", "--set", "num_envs=8", "--set", "steps_per_update=5",
            "--set", "critic_hidden_sizes=[32, 32]", "--set", "actor_hidden_sizes=[32, 32]",
            "--set", "buffer_size=2000", "--set", "learning_starts=16", "--set", "minibatch_size=32",
            "--set", "gradient_steps=2"]


# --------------------------------------------------------------------------------------------
# Replay buffer
# --------------------------------------------------------------------------------------------


def test_replay_buffer_keeps_and_samples_what_was_put_in():
    buf = replay.init(5, {"x": jnp.zeros((2,)), "r": jnp.zeros(())})
    assert int(buf.size) == 0
    buf = replay.add(buf, {"x": jnp.arange(6.0).reshape(3, 2), "r": jnp.array([0.0, 1.0, 2.0])})
    assert int(buf.size) == 3 and int(buf.position) == 3
    np.testing.assert_array_equal(buf.data["r"][:3], [0, 1, 2])
    # wrapping round: the two oldest are overwritten, in order
    buf = replay.add(buf, {"x": 10 + jnp.arange(8.0).reshape(4, 2), "r": jnp.array([3.0, 4, 5, 6])})
    assert int(buf.size) == 5 and int(buf.position) == 2
    np.testing.assert_array_equal(buf.data["r"], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data["x"][0], [14, 15])
    # samples are whole transitions among the valid ones, every one of them reachable
    s = replay.sample(buf, jax.random.PRNGKey(0), 2000)
    r = np.asarray(s["r"])
    assert set(r.tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}
    stored = {float(rr): tuple(np.asarray(x)) for rr, x in zip(buf.data["r"], buf.data["x"])}
    for rr, x in zip(r[:50], np.asarray(s["x"])[:50]):
        assert stored[float(rr)] == tuple(x)
    # before the buffer is full only the written entries are drawn
    small = replay.add(replay.init(100, {"r": jnp.zeros(())}), {"r": jnp.array([7.0, 8.0])})
    assert set(np.asarray(replay.sample(small, jax.random.PRNGKey(1), 500)["r"]).tolist()) == {7.0, 8.0}
    with pytest.raises(ValueError, match="does not fit"):
        replay.add(replay.init(2, {"r": jnp.zeros(())}), {"r": jnp.zeros((3,))})


# --------------------------------------------------------------------------------------------
# Critics regress a known reward
# --------------------------------------------------------------------------------------------


def _fit(loss_fn, params, data_fn, steps=1000, lr=3e-3):
    """Adam on fresh batches, as one compiled scan."""
    tx = optax.adam(lr)

    def step(carry, key):
        params, opt = carry
        loss, g = jax.value_and_grad(loss_fn)(params, *data_fn(key))
        u, opt = tx.update(g, opt, params)
        return (optax.apply_updates(params, u), opt), loss

    fit = jax.jit(lambda p, keys: jax.lax.scan(step, (p, tx.init(p)), keys)[0][0])
    return fit(params, jax.random.split(jax.random.PRNGKey(3), steps))


@pytest.mark.parametrize("algorithm", [pytest.param("td3", marks=pytest.mark.slow), "naf",
                                       "naf-shared"])
def test_critic_regresses_a_known_reward(algorithm):
    """Reward ``-|a - W o|^2`` of random observations: the critic explains > 95 % of its variance
    on fresh samples; NAF's actor (the centre of its quadratic) recovers ``W o``, with its own
    encoder per network and with the ``"shared"`` one (the actor's first layer feeds V)."""
    n_obs, n_act = 6, 3
    w = jax.random.normal(jax.random.PRNGKey(1), (n_obs, n_act)) * 0.15
    algorithm, _, shared = algorithm.partition("-")
    cfg = offpolicy.OffPolicyConfig(algorithm=algorithm, encoder=shared or "mlp",
                                    critic_hidden_sizes=(32, 32),
                                    actor_hidden_sizes=(32, 32), n_critics=1, obs_transform="identity",
                                    normalize_observations=False, residual_actor=False, num_envs=8,
                                    total_timesteps=8000)

    def data(key):
        k1, k2 = jax.random.split(key)
        o = jax.random.normal(k1, (256, n_obs))
        a = jax.random.uniform(k2, (256, n_act), minval=-1, maxval=1)
        return o, a, -jnp.sum((a - o @ w) ** 2, axis=-1)

    params = offpolicy.init_params(jax.random.PRNGKey(0), n_obs, n_act, cfg)
    sub = {"critic": params["critic"], "actor": params["actor"]}

    def loss(p, o, a, r):
        return offpolicy.critic_loss(p["critic"], o, a, r, cfg, p["actor"])[0]

    sub = _fit(loss, sub, data)
    o, a, r = data(jax.random.PRNGKey(99))
    q = offpolicy.q_values(sub["critic"], o, a, cfg, sub["actor"]).mean(axis=0)
    r2 = 1 - np.var(np.asarray(q - r)) / np.var(np.asarray(r))
    assert r2 > 0.95, r2
    if algorithm == "naf":
        mu = offpolicy.deterministic_action(dict(params, actor=sub["actor"]), o, cfg)
        best = np.asarray(o @ w)
        inside = np.all(np.abs(best) < 0.9, axis=-1)  # where tanh can reach the optimum
        err = np.sqrt(np.mean((np.asarray(mu) - best)[inside] ** 2))
        assert inside.mean() > 0.5 and err < 0.05, err


def _coupled_precision(n):
    """A coupled curvature like a mirror's actuators': the Gram matrix of 1-d Gaussians of
    width 0.5 pitch (nearest-neighbour coupling 0.61), scaled to unit trace per coordinate."""
    x = np.arange(n)
    g = np.exp(-((x[:, None] - x[None, :]) ** 2) / 2.0)
    return g / np.mean(np.diag(g))


@pytest.mark.parametrize("precision", ["full", "low_rank"])
def test_naf_precision_fits_a_coupled_curvature(precision):
    """Reward ``-(a - W o)^T A (a - W o)`` with a coupled ``A``: NAF's full (and low-rank plus
    diagonal) precision recovers ``A`` (Frobenius error < 15 % full, < 35 % low-rank), and
    explains the reward better than the diagonal one, whose model cannot."""
    n_obs, n_act = 6, 5
    target = _coupled_precision(n_act)
    w = jax.random.normal(jax.random.PRNGKey(1), (n_obs, n_act)) * 0.1

    def data(key):
        k1, k2 = jax.random.split(key)
        o = jax.random.normal(k1, (256, n_obs))
        a = jax.random.uniform(k2, (256, n_act), minval=-0.6, maxval=0.6)
        d = a - o @ w
        return o, a, -jnp.einsum("bi,ij,bj->b", d, jnp.asarray(target, jnp.float32), d)

    def fitted(kind):
        cfg = offpolicy.OffPolicyConfig(algorithm="naf", critic_hidden_sizes=(32, 32),
                                        actor_hidden_sizes=(32, 32), n_critics=1,
                                        obs_transform="identity", normalize_observations=False,
                                        residual_actor=False, num_envs=8, total_timesteps=8000,
                                        naf_precision=kind,
                                        naf_precision_rank=2 if kind == "low_rank" else None)
        params = offpolicy.init_params(jax.random.PRNGKey(0), n_obs, n_act, cfg)
        sub = {"critic": params["critic"], "actor": params["actor"]}
        loss = lambda p, o, a, r: offpolicy.critic_loss(p["critic"], o, a, r, cfg, p["actor"])[0]
        sub = _fit(loss, sub, data, steps=1500)
        o, a, r = data(jax.random.PRNGKey(99))
        q = offpolicy.q_values(sub["critic"], o, a, cfg, sub["actor"]).mean(axis=0)
        unexplained = float(np.var(np.asarray(q - r)) / np.var(np.asarray(r)))
        return np.asarray(offpolicy.naf_precision_matrix(sub["critic"], cfg)), unexplained

    p, unexplained = fitted(precision)
    _, unexplained_diag = fitted("diagonal")
    err = np.linalg.norm(p - target) / np.linalg.norm(target)
    assert err < (0.15 if precision == "full" else 0.35), err
    assert np.all(np.linalg.eigvalsh(p) > 0)
    assert unexplained < 0.5 * unexplained_diag, (unexplained, unexplained_diag)


def test_naf_precision_starts_at_the_identity_and_matches_its_matrix():
    """Every kind starts at ``P ~ I`` (low-rank: ``I`` plus 1e-4-sized ``U U^T``), and the
    advantage is ``-d^T P d`` with the matrix :func:`naf_precision_matrix` reports."""
    d = jax.random.normal(jax.random.PRNGKey(5), (7, 4))
    for kind in ("diagonal", "low_rank", "full"):
        cfg = offpolicy.OffPolicyConfig(algorithm="naf", naf_precision=kind)
        critic = offpolicy.init_precision(jax.random.PRNGKey(2), 4, cfg)
        p0 = np.asarray(offpolicy.naf_precision_matrix(critic, cfg))
        np.testing.assert_allclose(p0, np.eye(4), atol=1e-2)
        # a precision away from the identity: random parameters of the same shapes
        keys = iter(jax.random.split(jax.random.PRNGKey(8), 3))
        critic = {k: 0.5 * jax.random.normal(next(keys), v.shape) for k, v in critic.items()}
        p = np.asarray(offpolicy.naf_precision_matrix(critic, cfg))
        adv = np.asarray(offpolicy.naf_advantage(critic, d, cfg))
        np.testing.assert_allclose(adv, -np.einsum("bi,ij,bj->b", d, p, d), rtol=1e-5, atol=1e-6)
        assert np.all(np.linalg.eigvalsh(p) > 0), kind


def test_log_strehl_transform_inverts_the_reward():
    cfg = offpolicy.OffPolicyConfig(reward_transform="log_strehl")
    sr = jnp.array([1.0, 0.9, 0.5, 0.01])
    r = -jnp.power(1 - sr, 0.4)
    np.testing.assert_allclose(offpolicy.transform_reward(r, cfg), np.log(np.asarray(sr)), rtol=1e-4,
                               atol=1e-6)
    # an SR read back as 0 is floored, never -inf
    assert np.isfinite(offpolicy.transform_reward(jnp.array([-1.0]), cfg)).all()


def test_running_normalizer_matches_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, (300, 4)).astype(np.float32)
    stats = offpolicy.init_normalizer(4)
    for chunk in np.split(x, 6):
        stats = offpolicy.update_normalizer(stats, jnp.asarray(chunk))
    np.testing.assert_allclose(stats["mean"], x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["m2"] / stats["count"], x.var(0), rtol=1e-4)


# --------------------------------------------------------------------------------------------
# Learning, resume, errors
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_naf_improves_the_quick_problem(tmp_path):
    """NAF on the 3-mode quick problem: the benchmark SR climbs from about 0.2 after the first
    update to above 0.8 within 6000 steps (measured: 0.23 -> 0.96 in 4000, 0.98 at 30 k)."""
    out = tmp_path / "naf"
    assert main(["train", "--config", "quick", "--agent", "naf", "--total-steps", "6000",
                 "--no-progress", "--set", "steps_per_update=10", "--set", "critic_hidden_sizes=[64, 64]",
                 "--set", "actor_hidden_sizes=[64, 64]", "--output", str(out)]) == 0
    rows = read_metrics(out)
    first, last = float(rows[0]["bench_strehl_mean"]), float(rows[-1]["bench_strehl_mean"])
    assert last > 0.8 and last > first + 0.3, (first, last)


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["sac", "naf"])  # td3 shares all but its actor loss with sac
def test_offpolicy_resume_is_bitwise_identical(tmp_path, agent):
    """Two updates straight against one, then --resume: the same metrics.csv (wall time apart)
    and the same parameters, optimiser states and replay buffer."""
    a, b = tmp_path / "a", tmp_path / "b"
    base = ["train", *TINY_OFF, "--agent", agent, "--total-steps", "80"]
    assert main([*base, "--output", str(a)]) == 0
    assert main([*base, "--output", str(b), "--stop-at-steps", "40"]) == 0
    assert len(read_metrics(b)) == 1
    assert main(["train", "--resume", str(b), "--no-progress"]) == 0
    ra, rb = read_metrics(a), read_metrics(b)
    assert len(ra) == len(rb) == 2
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k != "wall_s"} == {k: v for k, v in y.items() if k != "wall_s"}
    assert (a / "checkpoint.msgpack").read_bytes() == (b / "checkpoint.msgpack").read_bytes()
    summary = json.loads((a / "summary.json").read_text())
    assert summary["agent"] == agent and summary["complete"]
    # the policy loads without the checkpoint, as a committed result keeps it
    (a / "checkpoint.msgpack").unlink()
    from wavefront_rl import load_policy

    policy = load_policy(a)
    cmd = policy(np.zeros((16, 16)), np.zeros((16, 16)), np.zeros(3))
    assert cmd.shape == (3,) and np.all(np.abs(cmd) <= 1)


def test_naf_with_shared_encoder_and_full_precision_trains_and_loads(tmp_path):
    """The options for large mirrors through the CLI: a tiny NAF run with ``encoder=shared``
    and ``naf_precision=full`` writes both updates, its checkpoint holds a full Cholesky
    factor that moved from the identity, and its policy loads and acts."""
    from wavefront_rl import load_policy
    from wavefront_rl.runs.checkpoint import load_policy_params
    from wavefront_rl.runs.rundir import load_run_config

    out = tmp_path / "run"
    assert main(["train", *TINY_OFF, "--agent", "naf", "--total-steps", "80", "--set",
                 "encoder=shared", "--set", "naf_precision=full", "--output", str(out)]) == 0
    rows = read_metrics(out)
    assert len(rows) == 2 and all(np.isfinite(float(r["critic_loss"])) for r in rows)
    critic = load_policy_params(out, load_run_config(out), everything=True)["critic"]
    chol = np.asarray(critic["precision_cholesky"])
    assert chol.shape[-2:] == (3, 3) and np.abs(np.tril(chol[0], -1)).max() > 0
    # the value networks read the actor's first hidden layer (32 units), not the observation
    assert np.asarray(critic["value"]["Dense_0"]["kernel"]).shape[-2] == 32
    policy = load_policy(out)
    cmd = policy(np.zeros((16, 16)), np.zeros((16, 16)), np.zeros(3))
    assert cmd.shape == (3,) and np.all(np.abs(cmd) <= 1)


def test_exploration_ladder_gives_each_environment_its_own_noise():
    """exploration_std_min: stds geometric from exploration_std down to it, and the noise the
    environments actually get has those stds."""
    cfg = offpolicy.OffPolicyConfig(algorithm="naf", num_envs=5, exploration_std=0.1,
                                    exploration_std_min=0.001, critic_hidden_sizes=(16,),
                                    actor_hidden_sizes=(16,))
    ladder = np.asarray(offpolicy.exploration_ladder(0.1, cfg))
    np.testing.assert_allclose(ladder, [0.1, 0.1 ** 1.5, 0.01, 0.01 ** 1.25, 0.001], rtol=1e-5)
    np.testing.assert_allclose(offpolicy.exploration_ladder(0.1, cfg.replace(exploration_std_min=None)),
                               np.full(5, 0.1))
    n_act, obs_size = 21, 2 * 16 * 16 + 21
    params = offpolicy.init_params(jax.random.PRNGKey(0), obs_size, n_act, cfg)
    x = jnp.zeros((5, obs_size))
    prev = jnp.zeros((5, n_act))
    mu = offpolicy.actor_outputs(params["actor"], x, prev, cfg)
    draw = jax.vmap(lambda k: offpolicy.explore(params, x, prev, k, cfg, jnp.asarray(ladder))[0])
    actions = draw(jax.random.split(jax.random.PRNGKey(1), 400))   # (400, 5, 21)
    measured = np.asarray(jnp.std(actions - mu, axis=(0, 2)))
    np.testing.assert_allclose(measured, ladder, rtol=0.05)
    # exploration_std_final: linear in the progress, like the learning rates, then held
    sched = cfg.replace(exploration_std_final=0.01, exploration_std_min=None)
    got = [float(offpolicy.scheduled_exploration_std(d, 1000, sched, 0.1)) for d in (0, 500, 1000, 2000)]
    np.testing.assert_allclose(got, [0.1, 0.055, 0.01, 0.01], rtol=1e-6)
    assert float(offpolicy.scheduled_exploration_std(500, 1000, cfg, 0.1)) == pytest.approx(0.1)


def test_bad_offpolicy_hyperparameters_get_clear_errors():
    with pytest.raises(ValueError, match="policy_delay must be a divisor of gradient_steps = 3"):
        offpolicy.OffPolicyConfig(gradient_steps=3, policy_delay=2)
    with pytest.raises(ValueError, match="algorithm must be one of"):
        offpolicy.OffPolicyConfig(algorithm="ddpg")
    with pytest.raises(ValueError, match="exploration_std must be a number in \\[0, 1\\]"):
        offpolicy.OffPolicyConfig(exploration_std=2.0)
    with pytest.raises(ValueError, match=r"exploration_std_min must be None or a number in \(0, exploration_std = 0.1\]"):
        offpolicy.OffPolicyConfig(exploration_std_min=0.2)
    with pytest.raises(ValueError, match=r"exploration_std_final must be None or a number in \[0, exploration_std = 0.1\]"):
        offpolicy.OffPolicyConfig(exploration_std_final=0.5)
    with pytest.raises(ValueError, match="exploration_std_min must be at most exploration_std_final = 0.01"):
        offpolicy.OffPolicyConfig(exploration_std_final=0.01, exploration_std_min=0.05)
    with pytest.raises(ValueError, match="exploration_std_min must be None for sac"):
        offpolicy.OffPolicyConfig(algorithm="sac", exploration_std_min=0.01)
    with pytest.raises(ValueError, match="encoder must be 'mlp' or 'cnn' unless algorithm = 'naf'"):
        offpolicy.OffPolicyConfig(algorithm="sac", encoder="shared")
    with pytest.raises(ValueError, match="naf_precision must be None unless algorithm = 'naf'"):
        offpolicy.OffPolicyConfig(algorithm="td3", naf_precision="full")
    with pytest.raises(ValueError, match="naf_precision must be None or one of"):
        offpolicy.OffPolicyConfig(algorithm="naf", naf_precision="dense")
    with pytest.raises(ValueError, match="naf_precision_rank must be None unless naf_precision = 'low_rank'"):
        offpolicy.OffPolicyConfig(algorithm="naf", naf_precision="full", naf_precision_rank=4)
    with pytest.raises(ValueError, match=r"naf_precision_rank must be an integer in \[1, 4096\]"):
        offpolicy.OffPolicyConfig(algorithm="naf", naf_precision="low_rank", naf_precision_rank=0)
    with pytest.raises(ValueError, match="buffer_size must be an integer >= num_envs = 100"):
        offpolicy.OffPolicyConfig(buffer_size=50)
    with pytest.raises(ValueError, match="learning_starts must be an integer in \\[0, buffer_size"):
        offpolicy.OffPolicyConfig(learning_starts=10**6)
    raw = read_config_file("quick")
    with pytest.raises(ConfigError, match=r"\[ppo\] parameters do not apply to agent 'td3'"):
        resolve(raw, ["ppo.learning_rate=0.1"], agent="td3")
    with pytest.raises(ConfigError, match="'gradient_steps' is a \\[offpolicy\\] parameter"):
        resolve(raw, ["env.gradient_steps=2"], agent="naf")
    with pytest.raises(ConfigError, match="agent must be one of"):
        resolve(raw, agent="dqn")
    with pytest.raises(ConfigError, match="critic_hidden_sizes must be a non-empty list"):
        resolve(raw, ["critic_hidden_sizes=64"], agent="sac")


def test_offpolicy_cli_errors_are_one_line(capsys, tmp_path):
    assert main(["train", *TINY_OFF, "--agent", "td3", "--set", "policy_delay=3",
                 "--output", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wavefront-rl: error:") and "policy_delay" in err and "Traceback" not in err


def test_ppo_config_files_keep_their_fingerprint():
    """Adding agents must not change what a PPO run writes (its checkpoints stay valid)."""
    cfg = resolve(read_config_file("reference"))
    text = cfg.to_toml()
    assert "agent" not in text and "[offpolicy]" not in text and "[ppo]" in text
    off = resolve(read_config_file("reference"), agent="naf")
    assert 'agent = "naf"' in off.to_toml() and "[ppo]" not in off.to_toml()
    assert resolve(read_config_file(str(_write(off.to_toml())))) == off


def _write(text):
    import tempfile

    f = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
    f.write(text)
    f.close()
    return f.name


@pytest.mark.slow
def test_naf_trains_through_the_gymnasium_interface():
    """The testbed path: frames one at a time from the registered Gymnasium environment. The
    same seed gives the same parameters; the policy it returns acts on the environment."""
    import gymnasium as gym

    import wavefront_rl  # noqa: F401 (registers the environment)

    cfg = offpolicy.OffPolicyConfig(algorithm="naf", num_envs=20, gradient_steps=2,
                                    critic_hidden_sizes=(32, 32), actor_hidden_sizes=(32, 32),
                                    buffer_size=500, learning_starts=20, minibatch_size=32,
                                    steps_per_update=1, total_timesteps=100,
                                    exploration_std_final=0.05, exploration_std_min=0.01)
    infos = []

    def run():
        env = gym.make("wavefront_rl/PhaseDiversity-v0", n_modes=3, n_actuators=3)
        return offpolicy.train_gymnasium(env, cfg, seed=4,
                                         callback=lambda s, i: infos.append((s, i))), env

    p1, env = run()
    assert [s for s, _ in infos] == [20, 40, 60, 80, 100]
    assert all(np.isfinite(i["critic_loss"]) and -1 <= i["reward_mean"] <= 0 for _, i in infos)
    p2, _ = run()
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)):
        np.testing.assert_array_equal(a, b)
    fresh = offpolicy.init_params(jax.random.split(jax.random.PRNGKey(4))[0], 515, 3, cfg)
    assert not np.array_equal(p1["actor"]["Dense_0"]["kernel"], fresh["actor"]["Dense_0"]["kernel"])
    obs, _ = env.reset(seed=0)
    action = np.asarray(offpolicy.deterministic_action(p1, jnp.asarray(obs)[None], cfg))[0]
    assert action.shape == (3,) and np.all(np.abs(action) <= 1)
    env.step(action)
