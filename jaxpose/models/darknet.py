"""PPN backbone: YOLOv2 (Darknet-19 + passthrough) up to its 13 x 13 x 1024 feature map.

Layer indices follow pjreddie's `yolov2.cfg` (input 416 x 416, RGB in [0, 1], no normalisation,
as darknet feeds images):
  0-22  Darknet-19 (`darknet19_448.conv.23`): 3x3 / 1x1 convs with batch norm and leaky 0.1,
        2x2/2 max-pools at 1, 3, 7, 11, 17;
  23, 24 conv3x3 1024;  25 route -> layer 16 (26 x 26 x 512);  26 conv1x1 64;
  27 reorg (stride 2) -> 13 x 13 x 256;  28 route [27, 24] (reorg first, 1280 ch);
  29 conv3x3 1024 -> the 13 x 13 x 1024 embedding F.
Layer 30 (YOLO's detection conv) is replaced by the PPN decoders.

Parameters are `conv{i}/kernel` and `bn{i}/{scale,bias}` + `batch_stats/bn{i}/{mean,var}`, i the
darknet layer index, so the `.weights` importer maps conv layers in file order 1:1.

Batch norm as darknet C (`batchnorm_layer.c`, `blas.c`): y = (x - mean) / (sqrt(var) + 1e-6)
* scale + bias (epsilon outside the square root); in training the batch variance is the unbiased
one and the running stats move by 0.99 / 0.01. Max-pool: darknet pads bottom/right, so odd sizes
round up (416 is exact).

Reorg: `reorg="space_to_depth"` (default) is the plain, documented space-to-depth,
out[y, x, (2 dy + dx) C + c] = in[2 y + dy, 2 x + dx, c]. `reorg="darknet"` reproduces darknet
C's `reorg_cpu(..., forward=0)` permutation, which is what layer 29 of C-trained YOLOv2 weights
expects; use it when importing a full `yolov2.weights` beyond layer 28. The passthrough conv 26
keeps a multiple of 4 channels (at least 4) under `width` for the darknet permutation.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxpose.models.common import NORMS, Dtype, check_images, conv, group_norm, scaled

DARKNET_BN_EPS = 1e-6
DARKNET_BN_MOMENTUM = 0.99
REORG_MODES = ("space_to_depth", "darknet")

# (layer index, kind, out channels, kernel); "max" = 2x2/2 max-pool. Layers 0-22 = Darknet-19.
DARKNET19_LAYERS: tuple[tuple[int, str, int, int], ...] = (
    (0, "conv", 32, 3),
    (1, "max", 0, 2),
    (2, "conv", 64, 3),
    (3, "max", 0, 2),
    (4, "conv", 128, 3),
    (5, "conv", 64, 1),
    (6, "conv", 128, 3),
    (7, "max", 0, 2),
    (8, "conv", 256, 3),
    (9, "conv", 128, 1),
    (10, "conv", 256, 3),
    (11, "max", 0, 2),
    (12, "conv", 512, 3),
    (13, "conv", 256, 1),
    (14, "conv", 512, 3),
    (15, "conv", 256, 1),
    (16, "conv", 512, 3),
    (17, "max", 0, 2),
    (18, "conv", 1024, 3),
    (19, "conv", 512, 1),
    (20, "conv", 1024, 3),
    (21, "conv", 512, 1),
    (22, "conv", 1024, 3),
)
# The YOLOv2 head convs kept in the backbone: (index, out channels, kernel).
YOLO_HEAD_CONVS: tuple[tuple[int, int, int], ...] = (
    (23, 1024, 3),
    (24, 1024, 3),
    (26, 64, 1),
    (29, 1024, 3),
)
PASSTHROUGH_FROM = 16


def conv_layer_indices() -> tuple[int, ...]:
    """Darknet indices of the backbone's conv layers, in `.weights` file order."""
    return tuple(i for i, kind, _, _ in DARKNET19_LAYERS if kind == "conv") + tuple(
        i for i, _, _ in YOLO_HEAD_CONVS
    )


def space_to_depth(x: jax.Array) -> jax.Array:
    """(B, H, W, C) -> (B, H/2, W/2, 4C), out[y, x, (2 dy + dx) C + c] = in[2y + dy, 2x + dx, c]."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // 2, w // 2, 4 * c)


def darknet_reorg(x: jax.Array) -> jax.Array:
    """darknet C's stride-2 reorg layer, (B, H, W, C) -> (B, H/2, W/2, 4C), C % 4 == 0.

    darknet reads its (C, H, W) input buffer as (C/4, 2H, 2W), gathers
    O[(2 dy + dx) C/4 + c, j, i] = in'[c, 2j + dy, 2i + dx] into a (C, H, W) buffer and hands
    that buffer on as (4C, H/2, W/2).
    """
    b, h, w, c = x.shape
    if c % 4:
        raise ValueError(f"darknet reorg needs channels divisible by 4, got {c}")
    x = x.transpose(0, 3, 1, 2).reshape(b, c // 4, h, 2, w, 2)
    x = x.transpose(0, 3, 5, 1, 2, 4).reshape(b, 4 * c, h // 2, w // 2)
    return x.transpose(0, 2, 3, 1)


def darknet_max_pool(x: jax.Array) -> jax.Array:
    """darknet's 2x2 stride-2 max-pool (padding bottom/right with -inf, output ceil(H/2))."""
    return nn.max_pool(
        x, (2, 2), strides=(2, 2), padding=((0, x.shape[1] % 2), (0, x.shape[2] % 2))
    )


class DarknetBatchNorm(nn.Module):
    """darknet's batch norm (epsilon outside the sqrt, unbiased batch variance); NHWC."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if train:
            xf = x.astype(jnp.float32).reshape(-1, c)
            n = xf.shape[0]
            mean = jnp.mean(xf, axis=0)
            var = jnp.sum(jnp.square(xf - mean[None, :]), axis=0) / max(n - 1, 1)
            if not self.is_initializing():
                m = DARKNET_BN_MOMENTUM
                ra_mean.value = m * ra_mean.value + (1.0 - m) * mean
                ra_var.value = m * ra_var.value + (1.0 - m) * var
        else:
            mean, var = ra_mean.value, ra_var.value
        mul = scale / (jnp.sqrt(var) + DARKNET_BN_EPS)
        add = bias - mean * mul
        return x * mul.astype(x.dtype).reshape(1, 1, 1, c) + add.astype(x.dtype).reshape(1, 1, 1, c)


class Darknet19Backbone(nn.Module):
    """YOLOv2 backbone. x: (B, H, W, 3) float RGB in [0, 1], H and W multiples of 32.

    Returns (B, H/32, W/32, 1024 * width) features in `dtype` (13 x 13 x 1024 for 416 x 416).
    """

    width: float = 1.0
    dtype: Dtype = jnp.float32
    reorg: str = "space_to_depth"
    # "batch": darknet's batch norm (bn{i}, what `.weights` files hold); "group": GroupNorm
    # (gn{i}, `common.group_norm`; beyond the paper, for nets trained from random weights)
    norm: str = "batch"

    def _conv_bn_leaky(self, x, index, features, kernel, train):
        x = conv(features, kernel, use_bias=False, dtype=self.dtype, name=f"conv{index}")(x)
        if self.norm == "group":
            x = group_norm(features, epsilon=DARKNET_BN_EPS, dtype=self.dtype, name=f"gn{index}")(x)
        else:
            x = DarknetBatchNorm(self.dtype, name=f"bn{index}")(x, train)
        return nn.leaky_relu(x, negative_slope=0.1)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        check_images(x, "Darknet19Backbone input x", min_hw=32, multiple=32)
        if self.reorg not in REORG_MODES:
            raise ValueError(f"reorg must be one of {REORG_MODES}, got {self.reorg!r}")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        x = x.astype(self.dtype)
        passthrough = None
        for index, kind, ch, k in DARKNET19_LAYERS:
            if kind == "max":
                x = darknet_max_pool(x)
            else:
                x = self._conv_bn_leaky(x, index, scaled(ch, self.width), k, train)
            if index == PASSTHROUGH_FROM:
                passthrough = x
        (i23, c23, k23), (i24, c24, k24), (i26, c26, k26), (i29, c29, k29) = YOLO_HEAD_CONVS
        x = self._conv_bn_leaky(x, i23, scaled(c23, self.width), k23, train)
        x = self._conv_bn_leaky(x, i24, scaled(c24, self.width), k24, train)
        p = self._conv_bn_leaky(passthrough, i26, scaled(c26, self.width, multiple=4), k26, train)
        p = darknet_reorg(p) if self.reorg == "darknet" else space_to_depth(p)
        x = jnp.concatenate([p, x], axis=-1)
        return self._conv_bn_leaky(x, i29, scaled(c29, self.width), k29, train)
