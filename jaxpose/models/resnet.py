"""MARN's visual embedding: ResNet18 encoder (torchvision layout) + 4 up-sampling layers.

Encoder: exactly torchvision's ResNet18 without `avgpool`/`fc` (conv1 7x7/2 pad 3, BN, ReLU,
max-pool 3/2 pad 1, layer1..layer4 of two BasicBlocks, BN eps 1e-5). Submodules are named after
the torchvision keys (`layer2.0.downsample.1` -> `layer2_0/downsample_bn`) so that
`jaxpose.convert` maps an ImageNet state dict 1:1. Input normalisation (ImageNet mean/std, RGB)
happens inside.

Decoder (our choice; the paper only says "4 up-sampling layers", d_em = 32): a U-Net style
decoder of four stages, each bilinear up-sampling + concatenation of the encoder skip at that
resolution + 3x3 conv-BN-ReLU:
  stage 1: 1/32 -> 1/16, skip layer3, 256 ch
  stage 2: 1/16 -> 1/8,  skip layer2, 128 ch
  stage 3: 1/8  -> 1/4,  skip layer1, 64 ch
  stage 4: 1/4  -> 1/1 (x4, to the input size), skip = the normalised input image, 32 ch
followed by a linear 1x1 conv to d_em channels (the embedding, no activation). Bilinear
up-sampling (rather than transpose convs) avoids checkerboard artefacts and resizes to the skip's
exact size, so any input size works. Stage 4 is narrow because it runs at full resolution: the
embedding costs ~11.5 GFLOPs (XLA count) per 256 x 256 crop, 4.7 of them in the encoder.
The same module is applied to the real and the rendered crop by the caller (shared weights).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxpose.models.common import (
    Dtype,
    check_images,
    conv,
    max_pool_torch,
    norm_layer,
    resize_bilinear,
    scaled,
)

IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)
BN_EPS = 1e-5
BN_MOMENTUM = 0.9  # torch momentum 0.1

# (name, channels, stride of the first block)
_STAGES = (("layer1", 64, 1), ("layer2", 128, 2), ("layer3", 256, 2), ("layer4", 512, 2))


def imagenet_normalize(x: jax.Array) -> jax.Array:
    """(x - mean) / std with ImageNet statistics; x (..., 3) RGB in [0, 1]."""
    mean = jnp.asarray(IMAGENET_MEAN_RGB, x.dtype)
    std = jnp.asarray(IMAGENET_STD_RGB, x.dtype)
    return (x - mean.reshape((1,) * (x.ndim - 1) + (3,))) / std.reshape((1,) * (x.ndim - 1) + (3,))


class BasicBlock(nn.Module):
    """torchvision BasicBlock: conv3x3-BN-ReLU-conv3x3-BN + (downsampled) identity, ReLU."""

    features: int
    stride: int
    dtype: Dtype = jnp.float32
    norm: str = "batch"  # `common.NORMS`

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, mask: jax.Array | None = None) -> jax.Array:
        bn = lambda name: norm_layer(
            self.norm, train, self.features, epsilon=BN_EPS, momentum=BN_MOMENTUM,
            dtype=self.dtype, name=name,
        )  # fmt: skip
        y = conv(self.features, 3, self.stride, use_bias=False, dtype=self.dtype, name="conv1")(x)
        y = nn.relu(bn("bn1")(y, mask))
        y = conv(self.features, 3, 1, use_bias=False, dtype=self.dtype, name="conv2")(y)
        y = bn("bn2")(y, mask)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = conv(
                self.features,
                1,
                self.stride,
                use_bias=False,
                dtype=self.dtype,
                name="downsample_conv",
            )(x)
            x = bn("downsample_bn")(x, mask)
        return nn.relu(y + x)


class ResNet18Encoder(nn.Module):
    """ResNet18 features. x (B, H, W, 3) RGB [0, 1] -> dict of NHWC feature maps.

    Keys: `stem` (1/2, 64w ch, after conv1-BN-ReLU), `layer1` (1/4, 64w), `layer2` (1/8, 128w),
    `layer3` (1/16, 256w), `layer4` (1/32, 512w); sizes as torch's floor arithmetic.
    """

    width: float = 1.0
    dtype: Dtype = jnp.float32
    norm: str = "batch"  # `common.NORMS`: "group" names the layers gn* instead of bn*

    @nn.compact
    def __call__(
        self, x: jax.Array, train: bool = False, mask: jax.Array | None = None
    ) -> dict[str, jax.Array]:
        x = imagenet_normalize(x.astype(jnp.float32)).astype(self.dtype)
        c0 = scaled(64, self.width)
        x = conv(c0, 7, 2, use_bias=False, dtype=self.dtype, name="conv1")(x)
        x = norm_layer(
            self.norm, train, c0, epsilon=BN_EPS, momentum=BN_MOMENTUM, dtype=self.dtype,
            name="bn1",
        )(x, mask)  # fmt: skip
        x = nn.relu(x)
        feats = {"stem": x}
        x = max_pool_torch(x, 3, 2, 1)
        for name, ch, stride in _STAGES:
            for i in range(2):
                x = BasicBlock(
                    scaled(ch, self.width),
                    stride if i == 0 else 1,
                    self.dtype,
                    self.norm,
                    name=f"{name}_{i}",
                )(x, train, mask)
            feats[name] = x
        return feats


class ResNet18Embedding(nn.Module):
    """Per-pixel visual embedding of a crop (MARN feature extraction).

    x: (B, H, W, 3) float RGB in [0, 1]; returns (B, H, W, d_em) float32. `width` scales every
    channel count except d_em. Params: `encoder/...` (torchvision-mappable) and `dec*/...`.
    """

    width: float = 1.0
    d_em: int = 32
    dtype: Dtype = jnp.float32
    norm: str = "batch"  # `common.NORMS`, every layer of encoder and decoder

    @nn.compact
    def __call__(
        self, x: jax.Array, train: bool = False, mask: jax.Array | None = None
    ) -> jax.Array:
        check_images(x, "ResNet18Embedding input x")
        h, w = x.shape[1], x.shape[2]
        feats = ResNet18Encoder(self.width, self.dtype, self.norm, name="encoder")(x, train, mask)
        skips = (
            (feats["layer3"], 256),
            (feats["layer2"], 128),
            (feats["layer1"], 64),
            (imagenet_normalize(x.astype(jnp.float32)).astype(self.dtype), 32),
        )
        y = feats["layer4"]
        for i, (skip, ch) in enumerate(skips, start=1):
            y = resize_bilinear(y, (skip.shape[1], skip.shape[2]))
            y = jnp.concatenate([y, skip.astype(y.dtype)], axis=-1)
            n = scaled(ch, self.width)
            y = conv(n, 3, use_bias=False, dtype=self.dtype, name=f"dec{i}")(y)
            y = norm_layer(
                self.norm, train, n, epsilon=BN_EPS, momentum=BN_MOMENTUM, dtype=self.dtype,
                name=f"dec{i}_bn",
            )(y, mask)  # fmt: skip
            y = nn.relu(y)
        y = conv(
            self.d_em,
            3,
            use_bias=True,
            dtype=self.dtype,
            name="embed",
            kernel_init=nn.initializers.lecun_normal(),
        )(y)
        assert y.shape[1:3] == (h, w)
        return y.astype(jnp.float32)
