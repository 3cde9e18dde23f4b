"""A small training run on the built synthetic dataset learns: far better than predicting the mean."""

import numpy as np
import pytest

from hpe_jax.builds.datasets import open_source
from hpe_jax.core.compile_cache import enable_compilation_cache
from hpe_jax.data.pipeline import example_angles
from hpe_jax.evaluation.metrics import mae_metrics
from hpe_jax.training.configs import get_config
from hpe_jax.training.train import run

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out


def test_training_on_synthetic_heads_beats_the_mean_predictor(tmp_path, jax_cache_dir):
    enable_compilation_cache(jax_cache_dir)
    # The standard clean set (3000 / 600), not the 256-example smoke set: on that one, 12 epochs landed
    # anywhere between 17.7 and 24.6 deg yaw depending on the (exact-to-tolerance) convolution path.
    cfg = get_config(
        "smoke",
        data_dir=str(tmp_path / "tfds"),
        image_size=32,
        epochs=3,
        lr=1e-3,
        batch_size=32,
        lr_schedule="cosine",
        train_sets=("synthetic_heads/clean:train",),
        eval_sets=("synthetic_heads/clean:test",),
        checkpoint_every_steps=1000,
        log_every_steps=50,
    )
    res = run(cfg, tmp_path / "w", progress=False)
    train = open_source("synthetic_heads/clean:train", cfg.data_dir)
    test = open_source("synthetic_heads/clean:test", cfg.data_dir)
    mean_pose = np.mean([example_angles(train[i]) for i in range(len(train))], axis=0)
    truth = np.stack([example_angles(test[i]) for i in range(len(test))])
    baseline = mae_metrics(np.broadcast_to(mean_pose, truth.shape), truth)
    got = res.metrics["synthetic_heads/clean:test"]
    print("model", got, "mean predictor", baseline)
    assert got["yaw"] < 0.6 * baseline["yaw"] and got["mean"] < 0.75 * baseline["mean"], (got, baseline)
