"""Shared building blocks of the convolutional nets: channel scaling, padded convs, batch norm,
group norm, and `apply_module`, a net's forward pass with its batch-statistics updates.

Every net in `jaxpose.models` is NHWC, keeps its parameters in float32 and computes in `dtype`
(float32 by default, bfloat16 as an option). Convolutions use explicit symmetric padding
`(k - 1) // 2` like the PyTorch / darknet references, not "SAME" (which pads asymmetrically on
even sizes for strided convs and would break weight compatibility).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any
# He-normal (fan_in) init for the ReLU / leaky-ReLU convs (FlowNetPytorch uses kaiming_normal_).
KAIMING_NORMAL = nn.initializers.kaiming_normal()


def apply_module(module: nn.Module, variables: Any, *args, train: bool, **kwargs):
    """module.apply(variables, *args, train=train, **kwargs) -> (outputs, variables); in
    training mode a module with batch norm returns its variables with the batch statistics of
    this call (the `batch_stats` collection replaced), otherwise `variables` unchanged."""
    if train and "batch_stats" in variables:
        out, updates = module.apply(variables, *args, train=True, mutable=["batch_stats"], **kwargs)
        return out, {**variables, "batch_stats": updates["batch_stats"]}
    return module.apply(variables, *args, train=train, **kwargs), variables


def scaled(channels: int, width: float, multiple: int = 1) -> int:
    """Channel count `channels * width`, rounded, at least `multiple`, a multiple of `multiple`."""
    if width <= 0:
        raise ValueError(f"width must be > 0, got {width}")
    n = int(round(channels * width / multiple)) * multiple
    return max(multiple, n)


# Convolutions whose output has at most this many pixels run as one matmul on CPU (below).
MATMUL_CONV_MAX_PIXELS = 196  # 14 x 14: PPN's 13 x 13 grid, FlowNetS's and ResNet18's last stages
_NHWC = ("NHWC", "HWIO", "NHWC")


def cpu_conv(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count: int = 1,
    precision=None,
    preferred_element_type=None,
) -> jax.Array:
    """`lax.conv_general_dilated`, but on CPU a 2-D conv with a small output is one matmul.

    XLA CPU's convolution is slow where the output has few pixels and the weights are large
    (FlowNetS's conv6_1 at 4 x 4 x 1024, PPN's 3 x 3 x 1024 convs on the 13 x 13 grid): 1.7-2.9x
    slower than the same conv written as strided slices of the padded input (im2col), one
    matmul with the (kh kw C, O) kernel, which XLA runs through its dot kernels
    (bench/NOTES.md, issue 18). Elsewhere (larger outputs, dilations, groups, other layouts,
    other platforms) the plain XLA conv. Same sums in another order: float32 rounding apart,
    the same values; differentiable like any jax.numpy code.
    """

    def xla(x, w):
        return jax.lax.conv_general_dilated(
            x,
            w,
            window_strides,
            padding,
            lhs_dilation,
            rhs_dilation,
            dimension_numbers,
            feature_group_count,
            precision=precision,
            preferred_element_type=preferred_element_type,
        )

    if not _matmul_conv_applies(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                                dimension_numbers, feature_group_count):  # fmt: skip
        return xla(lhs, rhs)
    (kh, kw, c, o), (sh, sw) = rhs.shape, tuple(window_strides)

    def as_matmul(x, w):
        x = jnp.pad(x, ((0, 0), *padding, (0, 0)))
        ho, wo = (x.shape[1] - kh) // sh + 1, (x.shape[2] - kw) // sw + 1
        cols = [
            x[:, i : i + sh * (ho - 1) + 1 : sh, j : j + sw * (wo - 1) + 1 : sw, :]
            for i in range(kh)
            for j in range(kw)
        ]
        patches = cols[0] if len(cols) == 1 else jnp.concatenate(cols, axis=-1)
        return jnp.matmul(
            patches, w.reshape(kh * kw * c, o), precision=precision,
            preferred_element_type=preferred_element_type,
        )  # fmt: skip

    return jax.lax.platform_dependent(lhs, rhs, cpu=as_matmul, default=xla)


def _matmul_conv_applies(lhs, rhs, strides, padding, lhs_dil, rhs_dil, dn, groups) -> bool:
    if lhs.ndim != 4 or rhs.ndim != 4 or groups != 1 or isinstance(padding, str):
        return False
    if any(d != 1 for d in (*(lhs_dil or ()), *(rhs_dil or ()))):
        return False
    if dn is None or jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dn) != (
        jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
    ):
        return False
    (kh, kw, _, _), (sh, sw) = rhs.shape, tuple(strides)
    (p0, p1), (q0, q1) = padding
    ho = (lhs.shape[1] + p0 + p1 - kh) // sh + 1
    wo = (lhs.shape[2] + q0 + q1 - kw) // sw + 1
    return ho * wo <= MATMUL_CONV_MAX_PIXELS


def conv(
    features: int,
    kernel: int,
    stride: int = 1,
    *,
    use_bias: bool,
    dtype: Dtype,
    name: str,
    kernel_init: Any = KAIMING_NORMAL,
) -> nn.Conv:
    """A k x k conv with torch-style symmetric padding (k - 1) // 2 and float32 params; small
    outputs run as a matmul on CPU (`cpu_conv`)."""
    pad = (kernel - 1) // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=kernel_init,
        conv_general_dilated=cpu_conv,
        name=name,
    )


# the normalisation layers a net may use: "batch" (the papers' nets) or "group" (GroupNorm,
# beyond the paper: no batch statistics, so training and inference compute the same function)
NORMS = ("batch", "group")


def group_count(channels: int) -> int:
    """GroupNorm's group count for `channels`: the largest divisor of it that is at most 32
    and leaves at least 4 channels a group (1 for 7 or fewer channels: LayerNorm over the
    channels and pixels)."""
    cap = max(1, min(32, channels // 4))
    return max(g for g in range(1, cap + 1) if channels % g == 0)


def group_norm(channels: int, *, epsilon: float, dtype: Dtype, name: str):
    """Flax GroupNorm over `group_count(channels)` groups, scale and bias in float32; no
    `batch_stats`: each sample is normalised by its own statistics, in training as in
    inference (Wu & He 2018)."""
    return nn.GroupNorm(
        num_groups=group_count(channels),
        epsilon=epsilon,
        dtype=dtype,
        param_dtype=jnp.float32,
        name=name,
    )


def norm_layer(
    kind: str, train: bool, channels: int, *, epsilon: float, momentum: float, dtype: Dtype,
    name: str,
):  # fmt: skip
    """The normalisation layer that `kind` (NORMS) names, as f(x, mask=None): `batch_norm`
    named `name`, or `group_norm` named with "bn" replaced by "gn" (so that no importer takes
    one for the other); a group norm normalises each sample alone, so the mask changes nothing."""
    if kind not in NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {kind!r}")
    if kind == "group":
        gn = group_norm(channels, epsilon=epsilon, dtype=dtype, name=name.replace("bn", "gn"))
        return lambda x, mask=None: gn(x)
    return batch_norm(train, epsilon=epsilon, momentum=momentum, dtype=dtype, name=name)


def batch_norm(train: bool, *, epsilon: float, momentum: float, dtype: Dtype, name: str):
    """Flax batch norm over the channel axis; running stats live in the `batch_stats` collection.

    `momentum` is Flax's (keep-fraction): torch's momentum 0.1 is Flax's 0.9. Returns
    `f(x, mask=None)`; mask (B,) bool keeps samples out of the batch statistics (training mode;
    padded instances), all of them counting if none is set.
    """
    module = nn.BatchNorm(
        use_running_average=not train,
        momentum=momentum,
        epsilon=epsilon,
        dtype=dtype,
        param_dtype=jnp.float32,
        name=name,
    )

    def apply(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        if mask is None or not train:
            return module(x)
        m = jnp.asarray(mask, bool)
        m = m | ~jnp.any(m)
        return module(x, mask=jnp.broadcast_to(m.reshape((-1,) + (1,) * (x.ndim - 1)), x.shape))

    return apply


def max_pool_torch(x: jax.Array, window: int, stride: int, pad: int) -> jax.Array:
    """torch `MaxPool2d(window, stride, pad)`: padding counts as -inf, floor output size."""
    return nn.max_pool(
        x, (window, window), strides=(stride, stride), padding=((pad, pad), (pad, pad))
    )


def resize_bilinear(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Bilinear resize of (B, H, W, C) to (B, h, w, C), half-pixel centres.

    For up-sampling this equals torch `F.interpolate(mode="bilinear", align_corners=False)`.
    """
    b, _, _, c = x.shape
    return jax.image.resize(x, (b, hw[0], hw[1], c), method="bilinear").astype(x.dtype)


def check_images(x: Any, name: str, *, min_hw: int = 1, multiple: int = 1) -> None:
    """Raise a ValueError naming `name` unless x is (B, H, W, 3) floating with H, W ok."""
    shape = getattr(x, "shape", None)
    if shape is None or len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"{name} must be (B, H, W, 3) RGB in [0, 1], got shape {shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating array in [0, 1], got dtype {x.dtype}")
    h, w = shape[1], shape[2]
    if h < min_hw or w < min_hw or h % multiple or w % multiple:
        raise ValueError(
            f"{name} height and width must be >= {min_hw} and multiples of {multiple}, "
            f"got {h} x {w}"
        )
