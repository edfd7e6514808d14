"""FlowNetS (Dosovitskiy et al. 2015) in the ClementPinard/FlowNetPytorch layout.

Layers (pad (k - 1) // 2, LeakyReLU 0.1; `batch_norm=False` -> convs with bias, `True` -> conv
without bias + BatchNorm eps 1e-5):
  conv1 6->64 k7 s2, conv2 ->128 k5 s2, conv3 ->256 k5 s2, conv3_1 ->256 k3,
  conv4 ->512 k3 s2, conv4_1 ->512, conv5 ->512 s2, conv5_1 ->512, conv6 ->1024 s2, conv6_1 ->1024;
  deconvK: ConvTranspose2d(k4 s2 p1, no bias) + LeakyReLU 0.1 (never batch norm);
  predict_flowK: conv k3 p1 -> 2, no bias; upsampled_flowK_to_J: ConvTranspose2d(2, 2, 4, 2, 1).
Decoder: concatK = [out_convK, crop(deconvK(.)), crop(upsampled flow)] with `crop_like` keeping
the top-left part (matters for sizes that are not multiples of 64). The eval output flow2 (1/4
resolution) is up-sampled bilinearly (half-pixel, = torch `align_corners=False`) to the input
size and multiplied by `div_flow` (20), giving pixels of the input resolution.

Parameter names follow the torch keys (`conv3_1.0.weight` -> `conv3_1/kernel`, `conv3_1.1.*` ->
`conv3_1_bn/*`), so `jaxpose.convert` maps checkpoints 1:1. Width 1 has 38,675,536 parameters
(without batch norm), as the released checkpoint.

Input convention: both crops RGB in [0, 1]. Internally each is flipped to BGR (the Caffe-trained
weights expect BGR) and the per-channel mean (B, G, R) = (0.411, 0.432, 0.450) is subtracted,
i.e. R - 0.450, G - 0.432, B - 0.411 (natural images have R > G > B on average; FlowNetPytorch's
two scripts list this mean in both orders). The network input is concat([render, image]): the
output flow maps render pixels to image pixels, flow[b, i, j] = (dx, dy) such that render pixel
(x=j, y=i) is seen at (j + dx, i + dy) in the image.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxpose.models.common import Dtype, batch_norm, check_images, conv, resize_bilinear, scaled

FLOW_MEAN_BGR = (0.411, 0.432, 0.450)
BN_EPS = 1e-5
BN_MOMENTUM = 0.9  # torch momentum 0.1

# (name, out channels at width 1, kernel, stride)
ENCODER_LAYERS = (
    ("conv1", 64, 7, 2),
    ("conv2", 128, 5, 2),
    ("conv3", 256, 5, 2),
    ("conv3_1", 256, 3, 1),
    ("conv4", 512, 3, 2),
    ("conv4_1", 512, 3, 1),
    ("conv5", 512, 3, 2),
    ("conv5_1", 512, 3, 1),
    ("conv6", 1024, 3, 2),
    ("conv6_1", 1024, 3, 1),
)
# (deconv name, out channels at width 1, encoder skip it is cropped to)
DECODER_LAYERS = (
    ("deconv5", 512, "conv5_1", 5),
    ("deconv4", 256, "conv4_1", 4),
    ("deconv3", 128, "conv3_1", 3),
    ("deconv2", 64, "conv2", 2),
)


def flownet_preprocess(x: jax.Array) -> jax.Array:
    """RGB [0, 1] (..., 3) -> BGR minus FLOW_MEAN_BGR, as the FlowNetS weights expect."""
    mean = jnp.asarray(FLOW_MEAN_BGR, jnp.float32).reshape((1,) * (x.ndim - 1) + (3,))
    return x.astype(jnp.float32)[..., ::-1] - mean


def _leaky(x: jax.Array) -> jax.Array:
    return nn.leaky_relu(x, negative_slope=0.1)


def _crop_like(x: jax.Array, target: jax.Array) -> jax.Array:
    return x[:, : target.shape[1], : target.shape[2], :]


def _deconv(features: int, dtype: Dtype, name: str) -> nn.ConvTranspose:
    # torch ConvTranspose2d(k4, s2, p1): lax.conv_transpose with padding k - 1 - p = 2 per side;
    # transpose_kernel=True makes the Flax kernel (kh, kw, out, in) = torch w.transpose(2,3,1,0).
    return nn.ConvTranspose(
        features,
        (4, 4),
        strides=(2, 2),
        padding=((2, 2), (2, 2)),
        use_bias=False,
        transpose_kernel=True,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=nn.initializers.kaiming_normal(),
        name=name,
    )


class FlowNetS(nn.Module):
    """Optical flow from the rendered crop to the real crop.

    x_render, x_image: (B, H, W, 3) float RGB in [0, 1], same shape; mask (B,) bool: the
    samples that count in the batch statistics (`batch_norm=True`, training mode).
    Returns flow_r_to_im (B, H, W, 2) float32, (dx, dy) in pixels of the input resolution.
    `width` scales all channel counts except the 2 flow channels. With the "intermediates"
    collection mutable, it also sows each level's raw prediction `flowK` (B, H / 2^K, W / 2^K, 2)
    for K = 6 .. 2, in pixels of the input resolution / `div_flow` (FlowNet's multi-scale
    training signal, `supervision.multiscale_flow_loss`).
    """

    width: float = 1.0
    div_flow: float = 20.0
    batch_norm: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        x_render: jax.Array,
        x_image: jax.Array,
        train: bool = False,
        mask: jax.Array | None = None,
    ) -> jax.Array:
        check_images(x_render, "FlowNetS input x_render")
        check_images(x_image, "FlowNetS input x_image")
        if x_render.shape != x_image.shape:
            raise ValueError(
                f"FlowNetS x_render {x_render.shape} and x_image {x_image.shape} must match"
            )
        h, w = x_render.shape[1], x_render.shape[2]
        x = jnp.concatenate(
            [flownet_preprocess(x_render), flownet_preprocess(x_image)], axis=-1
        ).astype(self.dtype)

        outs = {}
        for name, ch, k, s in ENCODER_LAYERS:
            x = conv(
                scaled(ch, self.width),
                k,
                s,
                use_bias=not self.batch_norm,
                dtype=self.dtype,
                name=name,
            )(x)
            if self.batch_norm:
                x = batch_norm(
                    train,
                    epsilon=BN_EPS,
                    momentum=BN_MOMENTUM,
                    dtype=self.dtype,
                    name=f"{name}_bn",
                )(x, mask)
            x = _leaky(x)
            outs[name] = x

        def predict(y, level):
            return conv(
                2,
                3,
                use_bias=False,
                dtype=self.dtype,
                name=f"predict_flow{level}",
                kernel_init=nn.initializers.kaiming_normal(),
            )(y)

        concat = outs["conv6_1"]
        flow = predict(concat, 6)
        self.sow("intermediates", "flow6", flow)
        for name, ch, skip_name, level in DECODER_LAYERS:
            skip = outs[skip_name]
            flow_up = _crop_like(
                _deconv(2, self.dtype, f"upsampled_flow{level + 1}_to_{level}")(flow), skip
            )
            deconv = _crop_like(
                _leaky(_deconv(scaled(ch, self.width), self.dtype, name)(concat)), skip
            )
            concat = jnp.concatenate([skip, deconv, flow_up], axis=-1)
            flow = predict(concat, level)
            self.sow("intermediates", f"flow{level}", flow)

        flow = resize_bilinear(flow.astype(jnp.float32), (h, w))
        return flow * jnp.float32(self.div_flow)
