"""Precise batch-norm statistics: each layer's batch statistics read out of training-mode calls
whatever its momentum, against numpy and against training-mode outputs."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.batch_stats import precise_batch_stats
from jaxpose.models.darknet import DarknetBatchNorm


class _Net(nn.Module):
    """conv -> darknet BN (momentum 0.99, unbiased variance) -> leaky -> conv -> Flax BN
    (momentum `momentum`, biased variance)."""

    momentum: float = 0.9

    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.Conv(4, (3, 3))(x)
        x = nn.leaky_relu(DarknetBatchNorm(name="bn0")(x, train), 0.1)
        x = nn.Conv(3, (3, 3))(x)
        return nn.BatchNorm(use_running_average=not train, momentum=self.momentum, name="bn1")(x)


def _setup(momentum=0.9):
    net = _Net(momentum=momentum)
    rng = np.random.default_rng(0)
    batches = [jnp.asarray(rng.normal(size=(3, 6, 6, 2)) + k, jnp.float32) for k in range(3)]
    variables = net.init(jax.random.PRNGKey(0), batches[0], train=False)

    @jax.jit
    def apply_train(v, x):
        return net.apply(v, x, train=True, mutable=["batch_stats"])[1]["batch_stats"]

    return net, variables, batches, apply_train


def test_one_batch_makes_inference_equal_training():
    """With the statistics of one batch, inference mode on that batch is training mode (both
    layers, whatever their momentum and variance convention)."""
    net, variables, batches, apply_train = _setup()
    precise = precise_batch_stats(apply_train, variables, batches[:1])
    want, _ = net.apply(variables, batches[0], train=True, mutable=["batch_stats"])
    got = net.apply(precise, batches[0], train=False)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-5)
    # the moving averages of before (init: 0 / 1) are far from it
    before = net.apply(variables, batches[0], train=False)
    assert np.abs(np.asarray(before) - np.asarray(want)).max() > 0.1


def test_first_layer_is_the_mean_of_numpy_batch_statistics():
    net, variables, batches, apply_train = _setup()
    precise = precise_batch_stats(apply_train, variables, batches)["batch_stats"]["bn0"]
    conv = nn.Conv(4, (3, 3))
    params = {"params": variables["params"]["Conv_0"]}
    ys = [np.asarray(conv.apply(params, x), np.float64).reshape(-1, 4) for x in batches]
    np.testing.assert_allclose(precise["mean"], np.mean([y.mean(0) for y in ys], 0), rtol=1e-5)
    # darknet's layer keeps the unbiased batch variance
    np.testing.assert_allclose(
        precise["var"], np.mean([y.var(0, ddof=1) for y in ys], 0), rtol=1e-4
    )


@pytest.mark.parametrize("momentum", [0.5, 0.99])
def test_statistics_do_not_depend_on_the_momentum(momentum):
    _, variables, batches, apply_train = _setup()
    want = precise_batch_stats(apply_train, variables, batches)["batch_stats"]
    _, v_m, _, apply_m = _setup(momentum)
    got = precise_batch_stats(apply_m, v_m, batches)["batch_stats"]
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_rejects_no_batches_and_no_statistics():
    _, variables, _, apply_train = _setup()
    with pytest.raises(ValueError, match="batches is empty"):
        precise_batch_stats(apply_train, variables, [])
    with pytest.raises(ValueError, match="no batch_stats"):
        precise_batch_stats(apply_train, {"params": variables["params"]}, [])
