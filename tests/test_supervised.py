"""The supervised-regression baseline: it learns, it runs in closed loop, it round-trips."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env.benchmark import benchmark_metrics
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators.supervised import (
    SupervisedConfig, SupervisedEstimator, _batch_states, train_supervised)

#: The 3-mode problem (tip, tilt, defocus) at 60 nm RMS: it learns in seconds.
P3 = EnvParams(n_modes=3, n_actuators=3, rms_nm=60.0)
#: The old supervised network of docs/baselines.md (first-step training, before training_states).
LEGACY = Path(__file__).resolve().parents[1] / "results" / "estimators" / "baselines" / "supervised_mlp"


def _small(**fields):
    """100 batches of 256 for the agent's 64-64 actor on intensities (the defaults before
    training_states existed), trained on ``fields["training_states"]``."""
    return SupervisedConfig(n_samples=25_600, batch_size=256, hidden_sizes=(64, 64),
                            input_transform="none", **fields)


@pytest.fixture(scope="module")
def mlp():
    # about 4 s of CPU: measured SR 0.997 after the episode
    return train_supervised(P3, _small(training_states="first_step"))


@pytest.fixture(scope="module")
def closed_loop():
    # the same network and samples on the states of its own closed loop: about 6 s of CPU
    return train_supervised(P3, _small(training_states="closed_loop"))


def _bench(est):
    return jax.jit(lambda: benchmark_metrics(est.policy(), P3))()


def _images(n=5, seed=0):
    return np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (n, 2, 16, 16)), np.float32)


def test_mlp_corrects_in_closed_loop(mlp):
    m = _bench(mlp)
    before, after = float(m["bench_strehl_per_step"][0]), float(m["bench_strehl_mean"])
    # measured: 0.554 uncorrected, 0.997 after 4 steps (loss 0.294 -> 0.0026)
    assert before < 0.6
    assert after > 0.95
    assert mlp.n_samples == 25_600 and mlp.history[-1] < mlp.history[0] / 20


def test_closed_loop_states_beat_first_step_training(mlp, closed_loop):
    first, closed = _bench(mlp), _bench(closed_loop)
    # measured on the benchmark: residual 4.16 nm (SR 0.9972) trained on first-step images,
    # 0.82 nm (SR 0.9999) on its own closed-loop states; the first step itself is no better
    assert float(closed["bench_residual_rms_nm"]) < float(first["bench_residual_rms_nm"]) / 2.5
    assert float(closed["bench_strehl_mean"]) > 0.999 > float(first["bench_strehl_mean"])
    assert float(closed["bench_strehl_per_step"][1]) < float(first["bench_strehl_per_step"][1])


def test_defaults_train_on_the_closed_loop_and_correct(mlp):
    # the defaults (mixed states, 256-256, sqrt input) on the same 25,600 samples; measured
    # SR 0.99985, residual 0.89 nm against the first-step fixture's 4.16 nm (about 15 s)
    cfg = SupervisedConfig(n_samples=25_600, batch_size=256)
    assert (cfg.training_states, cfg.hidden_sizes, cfg.input_transform, cfg.loss) == (
        "mixed", (256, 256), "sqrt", "mse")
    est = train_supervised(P3, cfg)
    m, first = _bench(est), _bench(mlp)
    assert float(m["bench_residual_rms_nm"]) < float(first["bench_residual_rms_nm"]) / 2
    assert float(m["bench_strehl_mean"]) > 0.999


def _rms(x):
    return np.sqrt(np.sum(np.square(np.asarray(x)), axis=-1))


def test_training_states_and_their_labels(mlp):
    key = jax.random.PRNGKey(3)
    batch_states = jax.jit(_batch_states, static_argnums=(0, 1))
    # configurations of the fixture's network (its width and input), only the states differ
    states = lambda t, b=256: dataclasses.replace(mlp.config, batch_size=b, training_states=t)
    first, scaled = states("first_step"), states("scaled")
    img0, t0 = batch_states(first, P3, key, mlp.params)
    img1, t1 = batch_states(scaled, P3, key, mlp.params)
    assert img0.shape == img1.shape == (256, 2, 16, 16) and t0.shape == t1.shape == (256, 3)
    # same screens, each partly corrected by a factor u in [0, 1]: same directions, smaller
    ratio = _rms(t1) / _rms(t0)
    assert np.all(ratio <= 1 + 1e-5) and ratio.min() < 0.1 and ratio.max() > 0.9
    cos = np.sum(np.asarray(t0) * np.asarray(t1), -1) / (_rms(t0) * _rms(t1) + 1e-12)
    assert np.all(cos[ratio > 1e-3] > 0.999)
    # the closed loop of a trained network: 4 steps of 64 screens, residuals falling each step
    img, t = batch_states(states("closed_loop"), P3, key, mlp.params)
    per_step = _rms(np.asarray(t).reshape(4, 64, 3)).mean(axis=1)
    assert np.all(np.diff(per_step) < 0) and per_step[-1] < per_step[0] / 5
    # the states are consistent with their labels: the largest residuals make the dimmest cores
    peak = np.asarray(img)[:, 0].max(axis=(-1, -2))
    assert np.corrcoef(peak, _rms(t))[0, 1] < -0.5
    # a batch that is not whole episodes: a random subset of ceil(250 / 4) = 63 episodes
    img, t = batch_states(states("closed_loop", 250), P3, key, mlp.params)
    assert img.shape == (250, 2, 16, 16) and t.shape == (250, 3)
    # "mixed": 125 closed-loop states then 126 scaled ones
    img, t = batch_states(states("mixed", 251), P3, key, mlp.params)
    assert img.shape == (251, 2, 16, 16) and t.shape == (251, 3)


@pytest.mark.slow  # 15-40 s of compilation on 2 cores; make test-all and CI run it
def test_cnn_trains_and_is_deterministic():
    # 20 batches; the larger learning rate makes the loss drop within them (measured 0.29 -> 0.05)
    cfg = SupervisedConfig(architecture="cnn", n_samples=5_000, batch_size=256,
                           learning_rate=3e-3, input_transform="sqrt")
    est = train_supervised(P3, cfg)
    assert est.n_samples == 20 * 256  # rounded up to whole batches
    assert est.history[-1] < est.history[0] / 2
    same = train_supervised(P3, cfg)  # same seed: same keys, same parameters
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, est.params, same.params))


def test_save_load_round_trip(mlp, tmp_path):
    mlp.save(tmp_path / "est")
    back = SupervisedEstimator.load(tmp_path / "est")
    assert back.config == mlp.config and back.env_params == mlp.env_params
    assert back.config.training_states == "first_step"
    assert back.n_samples == mlp.n_samples
    np.testing.assert_array_equal(back.history, mlp.history)
    np.testing.assert_array_equal(back.estimate_residual_nm(_images()),
                                  mlp.estimate_residual_nm(_images()))


def test_old_estimators_load_as_first_step_training(tmp_path):
    # written before training_states existed (results/estimators/baselines): trained on first-step
    # images, and read back as such, not as the new default
    meta = json.loads((LEGACY / "estimator.json").read_text())
    assert "training_states" not in meta["config"]
    old = SupervisedEstimator.load(LEGACY)
    assert old.config.training_states == "first_step" and old.n_samples == 10_000_384
    assert old.estimate_residual_nm(np.zeros((1, 2, 16, 16), np.float32)).shape == (1, 21)
    old.save(tmp_path / "again")  # saved again, the field is written
    again = json.loads((tmp_path / "again" / "estimator.json").read_text())
    assert again["config"]["training_states"] == "first_step"


def test_load_rejects_missing_or_mismatched(mlp, tmp_path):
    with pytest.raises(ValueError, match="params.msgpack and estimator.json"):
        SupervisedEstimator.load(tmp_path / "nothing")
    mlp.save(tmp_path / "est")
    meta_path = tmp_path / "est" / "estimator.json"
    meta = json.loads(meta_path.read_text())
    meta["env_params"]["detector_pixels"] = 8  # parameters for 16x16 images, env of 8x8
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"images \(n, 2, 8, 8\)"):
        SupervisedEstimator.load(tmp_path / "est")
    meta_path.write_text("{not json")
    with pytest.raises(ValueError, match="does not hold a readable"):
        SupervisedEstimator.load(tmp_path / "est")


@pytest.mark.parametrize("field, value", [
    ("architecture", "resnet"), ("hidden_sizes", ()), ("hidden_sizes", (64, 0)),
    ("n_samples", 0), ("n_samples", 2.5), ("batch_size", 0), ("learning_rate", -1e-3),
    ("learning_rate", float("nan")), ("seed", -1), ("input_transform", "log"),
    ("training_states", "dagger"), ("training_states", None), ("loss", "l1"),
])
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=f"^{field} must be"):
        SupervisedConfig(**{field: value})


def test_wrong_image_shape_raises(mlp):
    for shape in [(5, 16, 16), (5, 2, 8, 8), (5, 3, 16, 16)]:
        with pytest.raises(ValueError, match=r"images_peak must have shape \(n, 2, 16, 16\)"):
            mlp.estimate_residual_nm(np.zeros(shape, np.float32))
    # traced (as inside the closed-loop policy) it just computes
    out = jax.jit(mlp.estimate_residual_nm)(jnp.asarray(_images()))
    assert out.shape == (5, 3) and np.all(np.isfinite(out))
