"""Batch-norm statistics recomputed for fixed weights ("precise BN").

In training each batch-norm layer keeps an exponential moving average of its batch statistics
(momentum 0.99 in darknet's layers, 0.9 in Flax's), and inference uses that average. While the
weights move fast, as from random weights at Adam 1e-3, the average describes the weights of
about 1 / (1 - momentum) steps ago, so inference sees other features than training did: on
one fixed batch PPN's training-mode pose error reaches 2 mm in 300 steps while its
inference-mode rotation error is still 120 degrees (bench/NOTES.md, 2026-12-19, second). The
remedy (Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021) is to recompute the statistics
of the final weights: the mean, over a number of training batches, of each layer's batch
statistics in training mode. (On held-out images, after 1,500 steps on 1,800 images, it changed
nothing measurable: there PPN's poses are limited by generalisation, not by the averages.)

Each layer's update is linear in its stored value, new = m old + (1 - m) b, with its own m, so
two training-mode calls with the stored values at 0 and at 1 give each layer's b without
knowing m (`batch_statistics`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import jax
import jax.numpy as jnp


def batch_statistics(
    apply_train: Callable[[Any], Any], variables: dict[str, Any]
) -> dict[str, Any]:
    """The batch statistics b of one training-mode call, per layer, as a `batch_stats` tree.

    apply_train(variables) -> the new `batch_stats` tree of one training-mode call on a fixed
    batch (e.g. `module.apply(v, x, train=True, mutable=["batch_stats"])[1]["batch_stats"]`).
    The stored statistics are set to 0 and to 1 in two calls: new_0 = (1 - m) b and
    new_1 = m + (1 - m) b, so 1 - m = 1 - (new_1 - new_0) and b = new_0 / (1 - m).
    """

    def stored_at(c: float) -> dict[str, Any]:
        filled = jax.tree.map(lambda x: jnp.full_like(x, c), variables["batch_stats"])
        return {**variables, "batch_stats": filled}

    new_0, new_1 = apply_train(stored_at(0.0)), apply_train(stored_at(1.0))
    return jax.tree.map(lambda a, b: a / jnp.maximum(1.0 - (b - a), 1e-12), new_0, new_1)


def precise_batch_stats(
    apply_train: Callable[[Any, Any], Any], variables: dict[str, Any], batches: Iterable[Any]
) -> dict[str, Any]:
    """`variables` with `batch_stats` replaced by the mean over `batches` of each layer's batch
    statistics (`batch_statistics`) under these weights.

    apply_train(variables, batch) -> the new `batch_stats` tree of one training-mode call
    (jit it: it runs twice per batch). Raises ValueError for no batches or no batch_stats.
    """
    if "batch_stats" not in variables:
        raise ValueError("precise_batch_stats: variables have no batch_stats collection")
    total, n = None, 0
    for batch in batches:
        b = batch_statistics(lambda v, batch=batch: apply_train(v, batch), variables)
        total = b if total is None else jax.tree.map(jnp.add, total, b)
        n += 1
    if n == 0:
        raise ValueError("precise_batch_stats: batches is empty")
    return {**variables, "batch_stats": jax.tree.map(lambda x: x / n, total)}
