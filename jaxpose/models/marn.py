"""MARN: the multi-attentional refinement network (paper section "Multi-Attentional Refinement").

Inputs: a rendered crop I_r at the current pose and the real crop I_im, (B, H, W, 3) float32 RGB
in [0, 1], H and W divisible by 64 (paper: 256 x 256). Three blocks:

1. Feature extraction: a shared ``ResNet18Embedding`` (submodule ``embedding``) gives F_r, F_im
   (B, H, W, d_em); ``FlowNetS`` (submodule ``flownet``) gives flow_r->im (B, H, W, 2) pixels;
   F_w = warp(F_r, flow) (eq. 2-3, ``jaxpose.flow.warp``); F_im_plus = [F_im, flow].
   Both crops go through the embedding as one batch of 2B, so in training mode its batch-norm
   statistics are those of real and rendered crops together.
2. Spatial multi-attention (submodule ``attention``): two 1x1 convs on F_w (d_em, ReLU, then N)
   give s_i; a_i = softmax of s_i over H x W (eq. 4; convs and softmax in float32);
   F_bar_i = a_i * F_im_plus (eq. 5), concatenated map-major (channel i * (d_em + 2) + c):
   (d_em + 2) N channels.
3. Residual pose block (submodule ``pose_block``): three 3x3 stride-2 convs, ReLU,
   (d_em + 2) N -> 128 -> 32 -> 8 channels (H/8 x W/8 x 8), flatten, one FC (256, ReLU), then
   two branches of FC (128, ReLU) + output layer: dq (4) and (dc_x, dc_y, dt_z).

Choices the paper leaves open (all fields):
- ``attention_scale_hw``: F_bar_i uses (H W) a_i, i.e. a uniform map is 1 per pixel. A constant
  factor the next conv could absorb in principle, but without it the pose block's inputs are
  ~1 / (H W) = 1.5e-5 at 256 x 256, which no optimiser step size undoes. The returned maps
  ``attention`` are the softmax a_i themselves (each sums to 1 over H x W), as L_orth expects.
- ``flow_feature_scale``: the flow enters F_im_plus (and F_w is sampled with the flow in pixels)
  as flow * 1/20 (FlowNetS's div_flow), so it has the scale of the embedding.
- Identity-update init: the output layers are zero-initialised; dq = (1, 0, 0, 0) + raw_q,
  dc_px = ``dc_scale_px`` * raw_c (crop pixels), dz = ``dz_scale`` * raw_t (the depth output,
  in the unit the pipeline reads it in: metres for fixed crops, log depth ratio for zoom-in
  crops), so the first prediction is exactly the identity update. dq is not normalised
  (``geometry.quat_to_rotmat`` normalises).
- Pose block sizes (``pose_block_sizes``) scale with ``width``, or with ``pose_width`` where it
  is set: at 1/16 width 272 -> 8 -> 2 -> 8 channels and a 16-unit FC, which on precomputed
  crops did not move off the identity in 150 steps where a 1/4-width pose block (32 -> 8 -> 8,
  64-unit FC) began to learn (bench/NOTES.md, 2026-12-17). Floors for tiny widths were tried
  and not kept; the finite-difference disagreement they seemed to cause in tests/test_train.py
  was its step (1e-4 straddles raster jumps once the pose block weighs the crop more; at 1e-5
  the gradient agrees within 0.3 %, with configs/tiny's 1/4-width pose block).
- FlowNetS's own width (``flow_width``, config ``model.marn_flow_width``) and its BatchNorm
  layout (``flownet_batch_norm``, ``model.flownet_batch_norm``; padded instances are kept out of
  its statistics as out of the embedding's).
- The flatten + FC ties the parameter shapes to the crop size: init and apply with the same H x W.

Ablation variants (``variant``, paper's table):
  1: visual features only: concat(F_im, F_r) -> pose block; no flow net (``flow`` is None).
  2: + flow: concat(F_im_plus, F_w) -> pose block; no attention (``attention`` is None).
  3: single attention map (N = 1).
  4: ``num_attention_maps`` maps (production; N = 8 gives 272 channels).

``width`` scales the channel counts of every sub-net (tiny nets for tests); ``dtype`` is the
compute dtype (bfloat16 option), parameters stay float32, outputs are float32. The trainer freezes
FlowNetS by masking the ``flownet`` parameter subtree (and may treat ``embedding`` likewise).
"""

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxpose.flow import warp
from jaxpose.models.common import scaled
from jaxpose.models.flownet import FlowNetS
from jaxpose.models.resnet import ResNet18Embedding

Dtype = Any


def pose_block_sizes(width: float) -> tuple[tuple[int, int, int], int, int]:
    """(conv channels, FC features, head features) of the residual pose block at `width`."""
    return (scaled(128, width), scaled(32, width), 8), scaled(256, width), scaled(128, width)


class SpatialMultiAttention(nn.Module):
    """Eq. 4-5: N spatial-softmax maps from F_w applied to F_im_plus.

    Returns (F_bar (B, H, W, N * D) compute dtype, attention (B, H, W, N) float32).
    """

    num_attention_maps: int
    hidden: int
    scale_hw: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, F_w: jnp.ndarray, F_im_plus: jnp.ndarray):
        b, h, w, d = F_im_plus.shape
        # The score convs stay float32 in every compute dtype: softmax turns a logit error into
        # the same relative error of a_i (bfloat16 logits ~ 10 carry ~0.05), and they are cheap.
        s = nn.Conv(self.hidden, (1, 1), dtype=jnp.float32, name="conv1")(F_w)
        s = nn.relu(s)
        s = nn.Conv(self.num_attention_maps, (1, 1), dtype=jnp.float32, name="conv2")(s)
        s = s.astype(jnp.float32).reshape(b, h * w, self.num_attention_maps)
        attention = jax.nn.softmax(s, axis=1).reshape(b, h, w, self.num_attention_maps)
        weights = attention * (float(h * w) if self.scale_hw else 1.0)
        F_bar = (
            weights.astype(self.dtype)[..., :, None] * F_im_plus.astype(self.dtype)[..., None, :]
        )
        return F_bar.reshape(b, h, w, self.num_attention_maps * d), attention


class ResidualPoseBlock(nn.Module):
    """Three 3x3 stride-2 convs down to 8 channels, FC, two FC heads (identity at init).

    Returns (raw_q (B, 4), raw_t (B, 3)) float32, both exactly 0 at init.
    """

    conv_channels: tuple[int, int, int] = (128, 32, 8)
    fc_features: int = 256
    head_features: int = 128
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray):
        for k, ch in enumerate(self.conv_channels):
            x = nn.Conv(ch, (3, 3), strides=(2, 2), padding=1, dtype=self.dtype, name=f"conv{k}")(x)
            x = nn.relu(x)
        x = x.reshape(x.shape[0], -1)
        x = nn.relu(nn.Dense(self.fc_features, dtype=self.dtype, name="fc")(x))
        outs = []
        for name, size in (("rot", 4), ("trans", 3)):
            y = nn.relu(nn.Dense(self.head_features, dtype=self.dtype, name=f"{name}_fc")(x))
            y = nn.Dense(
                size,
                dtype=jnp.float32,
                kernel_init=nn.initializers.zeros,
                bias_init=nn.initializers.zeros,
                name=f"{name}_out",
            )(y.astype(jnp.float32))
            outs.append(y)
        return outs[0], outs[1]


class MARN(nn.Module):
    """Multi-attentional refinement network; see the module docstring.

    ``__call__(render, image, train=False, mask=None)``: render, image (B, H, W, 3) float32 in
    [0, 1] (H, W divisible by 64); mask (B,) bool: the crops that count in the batch statistics
    (training mode; padded instances are left out) -> dict(
      dq (B, 4) float32 relative rotation quaternion (w, x, y, z), not normalised,
      dc_px (B, 2) float32 centre shift in crop pixels, dz (B,) float32 depth output (metres
      or log depth ratio, as the pipeline reads it),
      attention (B, H, W, N) float32 softmax maps (variants 3, 4) or None,
      flow (B, H, W, 2) float32 flow_r->im in pixels (variants 2-4) or None).
    The embedding's (and a batch-norm FlowNetS's) statistics live in ``batch_stats``.
    """

    variant: int = 4
    num_attention_maps: int = 8
    d_em: int = 32
    width: float = 1.0
    dtype: Dtype = jnp.float32
    dc_scale_px: float = 10.0
    dz_scale: float = 0.05
    attention_scale_hw: bool = True
    flow_feature_scale: float = 1.0 / 20.0
    flownet_batch_norm: bool = False  # FlowNetS-BN layout (checkpoints exist with and without)
    # the embedding's normalisation (`common.NORMS`): "batch" (the paper's ResNet18) or "group"
    norm: str = "batch"
    pose_width: float | None = None  # the pose block's own width (None: `width`)
    flow_width: float | None = None  # FlowNetS's own width (None: `width`)

    @nn.nowrap
    def flownet(self, name: str | None = None) -> FlowNetS:
        """The FlowNetS of this MARN (its `flow_width` or `width`, its batch-norm layout); its
        parameters are MARN's ``flownet`` subtree (`jaxpose.pretrain_flow` trains it alone)."""
        return FlowNetS(
            width=self.width if self.flow_width is None else self.flow_width,
            batch_norm=self.flownet_batch_norm,
            dtype=self.dtype,
            name=name,
        )

    def _check_inputs(self, render: jnp.ndarray, image: jnp.ndarray) -> None:
        if self.variant not in (1, 2, 3, 4):
            raise ValueError(f"MARN.variant must be 1, 2, 3 or 4, got {self.variant}")
        if self.num_attention_maps < 1:
            raise ValueError(f"MARN.num_attention_maps must be >= 1, got {self.num_attention_maps}")
        if render.ndim != 4 or render.shape[-1] != 3:
            raise ValueError(f"render must be (B, H, W, 3), got shape {render.shape}")
        if image.shape != render.shape:
            raise ValueError(f"image shape {image.shape} must equal render shape {render.shape}")
        if render.shape[1] % 64 or render.shape[2] % 64:
            raise ValueError(f"crop H, W must be divisible by 64, got {render.shape[1:3]}")

    @nn.compact
    def __call__(
        self,
        render: jnp.ndarray,
        image: jnp.ndarray,
        train: bool = False,
        mask: jnp.ndarray | None = None,
    ):
        self._check_inputs(render, image)
        b = render.shape[0]
        embedding = ResNet18Embedding(
            width=self.width, d_em=self.d_em, dtype=self.dtype, norm=self.norm, name="embedding"
        )
        both = None if mask is None else jnp.concatenate([mask, mask], axis=0)
        feats = embedding(jnp.concatenate([render, image], axis=0), train=train, mask=both)
        F_r, F_im = feats[:b], feats[b:]

        flow = None
        attention = None
        if self.variant == 1:
            x = jnp.concatenate([F_im, F_r], axis=-1)
        else:
            flow = self.flownet(name="flownet")(render, image, train=train, mask=mask).astype(
                jnp.float32
            )
            F_w = warp(F_r, flow)
            F_im_plus = jnp.concatenate(
                [F_im, (flow * self.flow_feature_scale).astype(F_im.dtype)], axis=-1
            )
            if self.variant == 2:
                x = jnp.concatenate([F_im_plus, F_w.astype(F_im_plus.dtype)], axis=-1)
            else:
                x, attention = SpatialMultiAttention(
                    num_attention_maps=1 if self.variant == 3 else self.num_attention_maps,
                    hidden=self.d_em,
                    scale_hw=self.attention_scale_hw,
                    dtype=self.dtype,
                    name="attention",
                )(F_w, F_im_plus)

        pose_width = self.width if self.pose_width is None else self.pose_width
        conv_channels, fc_features, head_features = pose_block_sizes(pose_width)
        raw_q, raw_t = ResidualPoseBlock(
            conv_channels=conv_channels,
            fc_features=fc_features,
            head_features=head_features,
            dtype=self.dtype,
            name="pose_block",
        )(x.astype(self.dtype))
        identity = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (b, 4))
        return dict(
            dq=identity + raw_q,
            dc_px=self.dc_scale_px * raw_t[:, :2],
            dz=self.dz_scale * raw_t[:, 2],
            attention=attention,
            flow=flow,
        )
