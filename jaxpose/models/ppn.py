"""PPN: YOLOv2 backbone + three parallel decoder blocks (A rotation, B translation, C confidence).

The paper's decoder details are in a supplement we do not have; our choice, per block:
  conv3x3 256 - BN - leaky 0.1 - conv3x3 256 - BN - leaky 0.1 - conv1x1 (linear, bias)
on the 13 x 13 x 1024 backbone features, blocks not sharing weights (three task-specific
decoders as in the paper's figure). Output convs per grid cell and class:
  A: 4 C  quaternion (w, x, y, z), returned normalised (q / sqrt(|q|^2 + 1e-12), finite for
     any q); bias (1, 0, 0, 0) and a small kernel so the first prediction is near identity.
     With rotation="6d" (beyond the paper): 6 C numbers, Zhou et al.'s continuous 6D
     representation (`geometry.rot6d_to_rotmat`), bias (1, 0, 0, 0, 1, 0); the output is
     still the unit quaternion of that rotation, so everything downstream is unchanged.
  B: 3 C  centre offset (2, sigmoid, in [0, 1], relative to the cell's top-left corner, in
     cells) and depth t_z_m = depth_prior_m * exp(clip(raw, -4, 4)) (always finite, > 0;
     the small kernel makes the initial t_z close to depth_prior_m).
  C: C    confidence (sigmoid).
Decoder batch norm is Flax's (eps 1e-5, momentum 0.9); the backbone's is darknet's. With
norm="group" (beyond the paper) every batch norm is a GroupNorm (`common.group_norm`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxpose.geometry import rot6d_to_rotmat, rotmat_to_quat
from jaxpose.models.common import Dtype, check_images, conv, norm_layer, scaled
from jaxpose.models.darknet import Darknet19Backbone

DEPTH_RAW_CLIP = 4.0
_HEAD_INIT = nn.initializers.variance_scaling(0.01, "fan_in", "normal")


# the rotation head's output (a quaternion, or Zhou et al.'s 6D) and its identity rotation
_IDENTITY = {"quat": (1.0, 0.0, 0.0, 0.0), "6d": (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)}
ROTATIONS = tuple(_IDENTITY)


def _identity_bias(rotation: str) -> nn.initializers.Initializer:
    """Bias of the rotation head: the identity rotation for every class."""
    value = _IDENTITY[rotation]

    def init(key, shape, dtype=jnp.float32):
        del key
        return jnp.tile(jnp.asarray(value, dtype), shape[0] // len(value))

    return init


class DecoderBlock(nn.Module):
    """conv3x3-BN-leaky x 2 + linear 1x1 conv to `out_features` (float32 output)."""

    out_features: int
    width: float = 1.0
    dtype: Dtype = jnp.float32
    bias_init: nn.initializers.Initializer = nn.initializers.zeros
    norm: str = "batch"  # NORMS: bn{i} (Flax BatchNorm) or gn{i} (`common.norm_layer`)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        n = scaled(256, self.width)
        for i in range(2):
            x = conv(n, 3, use_bias=False, dtype=self.dtype, name=f"conv{i}")(x)
            x = norm_layer(
                self.norm, train, n, epsilon=1e-5, momentum=0.9, dtype=self.dtype, name=f"bn{i}"
            )(x)
            x = nn.leaky_relu(x, negative_slope=0.1)
        y = nn.Conv(
            self.out_features,
            (1, 1),
            dtype=self.dtype,
            param_dtype=jnp.float32,
            kernel_init=_HEAD_INIT,
            bias_init=self.bias_init,
            name="out",
        )(x)
        return y.astype(jnp.float32)


class PPN(nn.Module):
    """Pose proposal network.

    image_416: (B, H, W, 3) float RGB in [0, 1] (416 x 416 in the paper; any multiple of 32).
    Returns, with S = H / 32 (13) and C = num_classes, all float32:
      quat (B, S, S, C, 4) unit (w, x, y, z); offset (B, S, S, C, 2) in [0, 1] (x, y) cells;
      t_z_m (B, S, S, C) metres > 0; conf (B, S, S, C) in [0, 1].
    Params: `backbone/...` (Darknet19Backbone, darknet importer), `block_a|b|c/...`.
    head_width: the decoder blocks' width (None: `width`; beyond the paper, which has one).
    """

    num_classes: int
    width: float = 1.0
    head_width: float | None = None
    dtype: Dtype = jnp.float32
    depth_prior_m: float = 1.0
    reorg: str = "space_to_depth"
    rotation: str = "quat"  # the rotation head's output (ROTATIONS)
    norm: str = "batch"  # every normalisation layer's kind (`common.NORMS`; the backbone checks it)

    @nn.compact
    def __call__(self, image_416: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        check_images(image_416, "PPN input image_416", min_hw=32, multiple=32)
        if self.num_classes < 1:
            raise ValueError(f"PPN num_classes must be >= 1, got {self.num_classes}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"PPN rotation must be one of {ROTATIONS}, got {self.rotation!r}")
        c = self.num_classes
        f = Darknet19Backbone(self.width, self.dtype, self.reorg, self.norm, name="backbone")(
            image_416, train
        )
        b, s_h, s_w, _ = f.shape
        head_width = self.width if self.head_width is None else self.head_width
        block = lambda n, name, **kw: DecoderBlock(
            n, head_width, self.dtype, norm=self.norm, name=name, **kw
        )
        n_rot = len(_IDENTITY[self.rotation])
        a = block(n_rot * c, "block_a", bias_init=_identity_bias(self.rotation))(f, train)
        a = a.reshape(b, s_h, s_w, c, n_rot)
        if self.rotation == "6d":
            q = rotmat_to_quat(rot6d_to_rotmat(a))
        else:
            q = a / jnp.sqrt(jnp.sum(jnp.square(a), axis=-1, keepdims=True) + 1e-12)
        tr = block(3 * c, "block_b")(f, train).reshape(b, s_h, s_w, c, 3)
        offset = jax.nn.sigmoid(tr[..., :2])
        t_z_m = self.depth_prior_m * jnp.exp(jnp.clip(tr[..., 2], -DEPTH_RAW_CLIP, DEPTH_RAW_CLIP))
        conf = jax.nn.sigmoid(block(c, "block_c")(f, train))
        return {"quat": q, "offset": offset, "t_z_m": t_z_m, "conf": conf}
