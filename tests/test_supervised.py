"""The supervised-regression baseline: it learns, it runs in closed loop, it round-trips."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavefront_rl.env.benchmark import benchmark_metrics
from wavefront_rl.env.params import EnvParams
from wavefront_rl.estimators.supervised import (
    SupervisedConfig, SupervisedEstimator, train_supervised)

#: The 3-mode problem (tip, tilt, defocus) at 60 nm RMS: it learns in seconds.
P3 = EnvParams(n_modes=3, n_actuators=3, rms_nm=60.0)


@pytest.fixture(scope="module")
def mlp():
    # 100 batches of 256, about 4 s of CPU: measured SR 0.997 after the episode
    return train_supervised(P3, SupervisedConfig(n_samples=25_600, batch_size=256))


def _images(n=5, seed=0):
    return np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (n, 2, 16, 16)), np.float32)


def test_mlp_corrects_in_closed_loop(mlp):
    m = jax.jit(lambda: benchmark_metrics(mlp.policy(), P3))()
    before, after = float(m["bench_strehl_per_step"][0]), float(m["bench_strehl_mean"])
    # measured: 0.554 uncorrected, 0.997 after 4 steps (loss 0.294 -> 0.0026)
    assert before < 0.6
    assert after > 0.95
    assert mlp.n_samples == 25_600 and mlp.history[-1] < mlp.history[0] / 20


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
    assert back.n_samples == mlp.n_samples
    np.testing.assert_array_equal(back.history, mlp.history)
    np.testing.assert_array_equal(back.estimate_residual_nm(_images()),
                                  mlp.estimate_residual_nm(_images()))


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
