"""PyTorch baseline of the jaxpose estimator: the same nets, timed eager and with torch.compile.

    python bench/torch_reference.py                       # defaults for this device, all cases
    python bench/torch_reference.py --batches 1 16 64 --modes eager compile --dtypes bfloat16
    python bench/torch_reference.py --compare bench/results/fps_gpu.json    # + jaxpose / torch
    python bench/torch_reference.py --compare-only --compare bench/results/fps_gpu.json

A plain PyTorch build (NCHW, `nn.Conv2d`, `F.grid_sample`) of the architecture of
`jaxpose.models`, layer for layer (tests/test_torch_baseline.py checks every parameter shape
against the Flax modules and the outputs against them on copied weights):
  PPN  = YOLOv2 backbone (darknet layers 0-29, darknet batch norm, space-to-depth passthrough)
         + the three decoder blocks (conv3x3-BN-leaky x 2 + 1x1) -> quat, offset, t_z, conf;
  MARN = ResNet18 embedding (torchvision encoder + 4 up-sampling stages + embedding conv),
         FlowNetS, warp of F_r by the flow (grid_sample), spatial multi-attention (float32
         scores, softmax over H x W), residual pose block (3 stride-2 convs, FC, two heads).
The ResNet18 encoder and FlowNetS are the hand-written references of tests/torch_reference.py.

Cases as bench/fps.py (480 x 640 input): PPN alone (resize to 416 with antialias, PPN, decode)
and the full model with 2 and 4 refinement iterations with 1 and 4 detections per image
(every detection slot is refined: the cost follows D). Per iteration: real crop (grid_sample
window on the projected centre, soft projected-box mask), MARN on (rendered, real), bounded
pose update. Differences from jaxpose, both in the table header and the JSON:
  - renderer: replaced by a fixed rendered crop (one tensor, not recomputed per iteration);
  - decode: top-256 candidates + "fast NMS" (one IoU matrix, suppress by any higher-scoring
    same-class box) instead of jaxpose's sequential greedy NMS.

Modes: `eager`; `compile` (torch.compile, default mode); `compile-ro` (mode
"reduce-overhead": CUDA graphs); `compile-max` (mode "max-autotune"); `compile-freeze`
(default mode with inductor freezing: weights folded as constants). dtypes: float32 and
bfloat16 (torch.autocast; parameters stay float32, as jaxpose's compute dtype). The compiled
units are the detect stage (resize + PPN + decode) and one refinement step (crop + MARN +
update), so T = 2 and T = 4 share compiled code; compile time (first call minus steady state)
is reported apart and is ~0 for a case whose graphs an earlier case compiled.
Steady state: median of `--repeats` calls after `--warmup` (spread: 10th / 90th percentile),
torch.cuda.synchronize() around every call on GPU. FLOPs per frame: convolutions and matmuls
(torch.utils.flop_counter, a multiply-add counts 2), counted once per case in eager float32.
Weights are random (speed does not depend on them).
Writes bench/results/torch_<cpu|gpu>.json (device name, torch version) and prints a table in
bench/fps.py's layout plus a `mode` column; `--compare FPS_JSON` adds jaxpose / torch ratios.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxpose.data.bop import LINEMOD_K  # noqa: E402
from jaxpose.decode import PPN_INPUT  # noqa: E402
from jaxpose.models.marn import pose_block_sizes  # noqa: E402
from tests.torch_reference import (  # noqa: E402
    TorchFlowNetS,
    TorchResNet18,
    darknet_conv_shapes,
    yolov2_layers,
)

HEIGHT, WIDTH = 480, 640
DARKNET_BN_EPS = 1e-6
IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)
FLOW_MEAN_BGR = (0.411, 0.432, 0.450)
DEPTH_RAW_CLIP = 4.0
DEPTH_EPS_M = 1e-6
RENDERER_NOTE = "replaced by a fixed rendered crop (not timed, same crop every iteration)"
DECODE_NOTE = "top-256 candidates + fast NMS (one IoU matrix) instead of sequential greedy NMS"


def _scaled(channels: int, width: float, multiple: int = 1) -> int:
    return max(multiple, multiple * int(round(channels * width / multiple)))


def _leaky(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, 0.1)


# ---------------------------------------------------------------- PPN


class DarknetBatchNorm2d(nn.BatchNorm2d):
    """darknet's inference batch norm, (x - mean) / (sqrt(var) + 1e-6) * w + b, on BatchNorm2d.

    Same parameters and buffers as BatchNorm2d; the epsilon outside the square root is folded
    into the variance handed to the fused batch-norm kernel.
    """

    def __init__(self, num_features: int):
        super().__init__(num_features, eps=0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        var = torch.square(torch.sqrt(self.running_var) + DARKNET_BN_EPS)
        return F.batch_norm(x, self.running_mean, var, self.weight, self.bias, False, 0.0, 0.0)


def space_to_depth(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 4C, H/2, W/2), channel (2 dy + dx) C + c = x[c, 2y + dy, 2x + dx]."""
    b, c, h, w = x.shape
    x = x.reshape(b, c, h // 2, 2, w // 2, 2).permute(0, 3, 5, 1, 2, 4)
    return x.reshape(b, 4 * c, h // 2, w // 2)


class TorchDarknet19Backbone(nn.Module):
    """YOLOv2 layers 0-29 (tests/torch_reference.yolov2_layers); `conv{i}`, `bn{i}` by index.

    x (B, 3, H, W) RGB [0, 1], H, W multiples of 32 -> (B, 1024 width, H/32, W/32).
    """

    def __init__(self, width: float = 1.0):
        super().__init__()
        self.layers = yolov2_layers(width)
        shapes = iter(darknet_conv_shapes(self.layers))
        for i, layer in enumerate(self.layers):
            if layer["kind"] == "conv":
                n, c, k = next(shapes)
                self.add_module(f"conv{i}", nn.Conv2d(c, n, k, 1, (k - 1) // 2, bias=False))
                self.add_module(f"bn{i}", DarknetBatchNorm2d(n))
                self.out_channels = n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outputs = []
        for i, layer in enumerate(self.layers):
            kind = layer["kind"]
            if kind == "conv":
                x = _leaky(getattr(self, f"bn{i}")(getattr(self, f"conv{i}")(x)))
            elif kind == "max":  # darknet pads bottom/right: ceil mode
                x = F.max_pool2d(x, 2, 2, ceil_mode=True)
            elif kind == "route":
                x = torch.cat([outputs[j] for j in layer["layers"]], dim=1)
            elif kind == "reorg":
                x = space_to_depth(x)
            outputs.append(x)
        return x


class TorchDecoderBlock(nn.Module):
    """conv3x3-BN-leaky x 2 (256 width ch) + 1x1 conv with bias; float32 output."""

    def __init__(self, in_channels: int, out_features: int, width: float = 1.0):
        super().__init__()
        c = _scaled(256, width)
        self.conv0 = nn.Conv2d(in_channels, c, 3, 1, 1, bias=False)
        self.bn0 = nn.BatchNorm2d(c)
        self.conv1 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c)
        self.out = nn.Conv2d(c, out_features, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = _leaky(self.bn0(self.conv0(x)))
        x = _leaky(self.bn1(self.conv1(x)))
        return self.out(x).float()


class TorchPPN(nn.Module):
    """PPN. image_416 (B, 3, H, W) [0, 1] -> dict of NHWC-shaped outputs as jaxpose's PPN.

    quat (B, S, S, C, 4) unit; offset (B, S, S, C, 2) in [0, 1]; t_z_m (B, S, S, C) > 0;
    conf (B, S, S, C) in [0, 1]; all float32.
    """

    def __init__(self, num_classes: int, width: float = 1.0, depth_prior_m: float = 1.0):
        super().__init__()
        self.num_classes = num_classes
        self.depth_prior_m = depth_prior_m
        self.backbone = TorchDarknet19Backbone(width)
        c = self.backbone.out_channels
        self.block_a = TorchDecoderBlock(c, 4 * num_classes, width)
        self.block_b = TorchDecoderBlock(c, 3 * num_classes, width)
        self.block_c = TorchDecoderBlock(c, num_classes, width)
        with torch.no_grad():  # first quaternion near identity, as jaxpose's init
            self.block_a.out.weight.mul_(0.01)
            self.block_a.out.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(num_classes))

    def forward(self, image_416: torch.Tensor) -> dict[str, torch.Tensor]:
        f = self.backbone(image_416)
        b, _, s_h, s_w = f.shape
        c = self.num_classes

        def nhwc(y: torch.Tensor, k: int) -> torch.Tensor:
            return y.permute(0, 2, 3, 1).reshape(b, s_h, s_w, c, k)

        q = nhwc(self.block_a(f), 4)
        q = q * torch.rsqrt(torch.sum(torch.square(q), dim=-1, keepdim=True) + 1e-12)
        tr = nhwc(self.block_b(f), 3)
        offset = torch.sigmoid(tr[..., :2])
        t_z_m = self.depth_prior_m * torch.exp(
            torch.clamp(tr[..., 2], -DEPTH_RAW_CLIP, DEPTH_RAW_CLIP)
        )
        conf = torch.sigmoid(nhwc(self.block_c(f), 1)[..., 0])
        return {"quat": q, "offset": offset, "t_z_m": t_z_m, "conf": conf}


# ---------------------------------------------------------------- MARN


class TorchResNet18Embedding(nn.Module):
    """ResNet18 encoder (torchvision layout) + 4 up-sampling stages + embedding conv.

    x (B, 3, H, W) RGB [0, 1] -> (B, d_em, H, W) float32. Stage i: bilinear up-sampling to the
    skip's size (layer3, layer2, layer1, the normalised image), concat, conv3x3-BN-ReLU.
    """

    def __init__(self, width: float = 1.0, d_em: int = 32, embed_kernel: int = 3):
        super().__init__()
        self.encoder = TorchResNet18(width)
        del self.encoder.fc, self.encoder.avgpool
        enc = [_scaled(n, width) for n in (64, 128, 256, 512)]
        skips = (enc[2], enc[1], enc[0], 3)
        cin = enc[3]
        for i, (skip, ch) in enumerate(zip(skips, (256, 128, 64, 32), strict=True), start=1):
            cout = _scaled(ch, width)
            self.add_module(f"dec{i}", nn.Conv2d(cin + skip, cout, 3, 1, 1, bias=False))
            self.add_module(f"dec{i}_bn", nn.BatchNorm2d(cout))
            cin = cout
        self.embed = nn.Conv2d(cin, d_em, embed_kernel, 1, (embed_kernel - 1) // 2)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN_RGB).reshape(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD_RGB).reshape(1, 3, 1, 1), False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x.float() - self.mean) / self.std
        feats = self.encoder.features(x)
        y = feats["layer4"]
        for i, skip in enumerate((feats["layer3"], feats["layer2"], feats["layer1"], x), start=1):
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = torch.cat([y, skip.to(y.dtype)], dim=1)
            y = F.relu(getattr(self, f"dec{i}_bn")(getattr(self, f"dec{i}")(y)))
        return self.embed(y).float()


class TorchFlowNet(TorchFlowNetS):
    """FlowNetS on RGB [0, 1] crops: BGR - mean, concat [render, image], flow2 x4 x div_flow.

    x_render, x_image (B, 3, H, W) -> flow_r_to_im (B, 2, H, W) float32 pixels.
    """

    def __init__(self, width: float = 1.0, div_flow: float = 20.0, batch_norm: bool = False):
        super().__init__(width, batch_norm)
        self.div_flow = div_flow
        self.register_buffer("mean_bgr", torch.tensor(FLOW_MEAN_BGR).reshape(1, 3, 1, 1), False)

    def forward(self, x_render: torch.Tensor, x_image: torch.Tensor) -> torch.Tensor:
        def prep(x):
            return x.float().flip(1) - self.mean_bgr

        flow2 = super().forward(torch.cat([prep(x_render), prep(x_image)], dim=1))
        flow = F.interpolate(
            flow2.float(), size=x_render.shape[-2:], mode="bilinear", align_corners=False
        )
        return flow * self.div_flow


def warp(features: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """F_w(x) = F(x + flow(x)), bilinear, zeros outside (jaxpose.flow.warp); NCHW, flow px."""
    _, _, h, w = features.shape
    xs = torch.arange(w, device=flow.device, dtype=torch.float32).reshape(1, 1, w)
    ys = torch.arange(h, device=flow.device, dtype=torch.float32).reshape(1, h, 1)
    gx = (xs + flow[:, 0]) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (ys + flow[:, 1]) * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(features, grid, "bilinear", "zeros", align_corners=True)


class TorchSpatialMultiAttention(nn.Module):
    """Eq. 4-5: scores (two 1x1 convs, float32), softmax over H x W, F_bar = (H W) a_i F_im+.

    Returns (F_bar (B, N D, H, W) in compute_dtype, map-major; attention (B, N, H, W) float32).
    """

    def __init__(self, d_em: int, hidden: int, num_maps: int, compute_dtype=torch.float32):
        super().__init__()
        self.conv1 = nn.Conv2d(d_em, hidden, 1)
        self.conv2 = nn.Conv2d(hidden, num_maps, 1)
        self.compute_dtype = compute_dtype

    def forward(self, F_w: torch.Tensor, F_im_plus: torch.Tensor):
        b, d, h, w = F_im_plus.shape
        with torch.autocast(F_w.device.type, enabled=False):
            s = self.conv2(F.relu(self.conv1(F_w.float())))
            n = s.shape[1]
            attention = torch.softmax(s.reshape(b, n, h * w), dim=-1).reshape(b, n, h, w)
        weights = (attention * float(h * w)).to(self.compute_dtype)
        F_bar = weights[:, :, None] * F_im_plus.to(self.compute_dtype)[:, None]
        return F_bar.reshape(b, n * d, h, w), attention


class TorchResidualPoseBlock(nn.Module):
    """Three 3x3 stride-2 convs (ReLU), NHWC flatten, FC (ReLU), two heads FC (ReLU) + out."""

    def __init__(self, in_channels: int, crop_hw: tuple[int, int], conv_channels, fc, head):
        super().__init__()
        cin = in_channels
        h, w = crop_hw
        for k, ch in enumerate(conv_channels):
            self.add_module(f"conv{k}", nn.Conv2d(cin, ch, 3, 2, 1))
            cin, h, w = ch, (h + 1) // 2, (w + 1) // 2
        self.num_convs = len(conv_channels)
        self.fc = nn.Linear(cin * h * w, fc)
        self.rot_fc = nn.Linear(fc, head)
        self.rot_out = nn.Linear(head, 4)
        self.trans_fc = nn.Linear(fc, head)
        self.trans_out = nn.Linear(head, 3)
        with torch.no_grad():  # identity update at init, as jaxpose
            for m in (self.rot_out, self.trans_out):
                m.weight.zero_()
                m.bias.zero_()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for k in range(self.num_convs):
            x = F.relu(getattr(self, f"conv{k}")(x))
        x = F.relu(self.fc(x.permute(0, 2, 3, 1).flatten(1)))
        outs = []
        for fc, out in ((self.rot_fc, self.rot_out), (self.trans_fc, self.trans_out)):
            y = F.relu(fc(x))
            with torch.autocast(x.device.type, enabled=False):
                outs.append(out(y.float()))
        return outs[0], outs[1]


class TorchMARN(nn.Module):
    """MARN variant 4. render, image (B, 3, H, W) [0, 1] -> dict as jaxpose's MARN (NHWC maps).

    dq (B, 4), dc_px (B, 2), dz (B,), attention (B, H, W, N), flow (B, H, W, 2); float32.
    """

    def __init__(
        self,
        width: float = 1.0,
        d_em: int = 32,
        num_attention_maps: int = 8,
        crop_hw: tuple[int, int] = (256, 256),
        dc_scale_px: float = 10.0,
        dz_scale: float = 0.05,
        flow_feature_scale: float = 1.0 / 20.0,
        embed_kernel: int = 3,
        compute_dtype=torch.float32,
    ):
        super().__init__()
        self.dc_scale_px, self.dz_scale = dc_scale_px, dz_scale
        self.flow_feature_scale = flow_feature_scale
        self.embedding = TorchResNet18Embedding(width, d_em, embed_kernel)
        self.flownet = TorchFlowNet(width)
        self.attention = TorchSpatialMultiAttention(d_em, d_em, num_attention_maps, compute_dtype)
        self.pose_block = TorchResidualPoseBlock(
            (d_em + 2) * num_attention_maps, crop_hw, *pose_block_sizes(width)
        )

    def forward(self, render: torch.Tensor, image: torch.Tensor) -> dict[str, torch.Tensor]:
        b = render.shape[0]
        feats = self.embedding(torch.cat([render, image], dim=0))
        F_r, F_im = feats[:b], feats[b:]
        flow = self.flownet(render, image)
        F_w = warp(F_r, flow)
        F_im_plus = torch.cat([F_im, flow * self.flow_feature_scale], dim=1)
        x, attention = self.attention(F_w, F_im_plus)
        raw_q, raw_t = self.pose_block(x)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], device=raw_q.device)
        return {
            "dq": identity + raw_q,
            "dc_px": self.dc_scale_px * raw_t[:, :2],
            "dz": self.dz_scale * raw_t[:, 2],
            "attention": attention.permute(0, 2, 3, 1),
            "flow": flow.permute(0, 2, 3, 1),
        }


# ---------------------------------------------------------------- geometry and pipeline


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) (w, x, y, z), any scale -> (..., 3, 3); ~zero -> identity."""
    sq = torch.sum(q * q, dim=-1, keepdim=True)
    small = sq < 1e-12
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0], device=q.device, dtype=q.dtype)
    q = torch.where(small, identity, q) * torch.rsqrt(torch.where(small, 1.0, sq))
    w, x, y, z = q.unbind(-1)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def project(K: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """K (..., 3, 3), camera points x (..., N, 3) -> uv (..., N, 2); depth clamped to eps."""
    p = torch.einsum("...ij,...nj->...ni", K, x)
    return p[..., :2] / torch.clamp(p[..., 2:], min=DEPTH_EPS_M)


def translation_from_center(c: torch.Tensor, t_z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Eq. 1 with skew: c (..., 2) px, t_z (...) m, K (..., 3, 3) -> t (..., 3) m."""
    yn = (c[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    xn = (c[..., 0] - K[..., 0, 2] - K[..., 0, 1] * yn) / K[..., 0, 0]
    return torch.stack([xn * t_z, yn * t_z, t_z], dim=-1)


def box_corners(bbox_min: torch.Tensor, bbox_max: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 8, 3); corner k takes max x if k & 4, max y if k & 2, max z if k & 1."""
    bits = torch.tensor([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=torch.bool)
    return torch.where(bits.to(bbox_min.device), bbox_max[..., None, :], bbox_min[..., None, :])


class TorchPoseModel(nn.Module):
    """PPN + decode + MARN refinement at fixed shapes, the structure of jaxpose.pipeline.

    Object boxes: `num_classes` cubes (4 to 11 cm, fixed), standing in for the ObjectSet.
    """

    def __init__(
        self,
        num_classes: int = 8,
        ppn_width: float = 1.0,
        marn_width: float = 1.0,
        crop_size: int = 256,
        ppn_input: int = PPN_INPUT,
        depth_prior_m: float = 0.8,
        compute_dtype=torch.float32,
        epsilon_px: float = 10.0,
        mask_softness_px: float = 1.0,
        nms_iou: float = 0.3,
        max_candidates: int = 256,
        max_dc_px: float = 64.0,
        max_dt_z_m: float = 0.25,
        min_t_z_m: float = 0.05,
    ):
        super().__init__()
        self.ppn = TorchPPN(num_classes, ppn_width, depth_prior_m)
        self.marn = TorchMARN(
            marn_width, crop_hw=(crop_size, crop_size), compute_dtype=compute_dtype
        )
        self.crop_size, self.ppn_input = crop_size, ppn_input
        self.epsilon_px, self.mask_softness_px = epsilon_px, mask_softness_px
        self.nms_iou, self.max_candidates = nms_iou, max_candidates
        self.max_dc_px, self.max_dt_z_m, self.min_t_z_m = max_dc_px, max_dt_z_m, min_t_z_m
        half = torch.linspace(0.02, 0.055, num_classes)[:, None].expand(num_classes, 3)
        self.register_buffer("corners", box_corners(-half, half).contiguous(), False)

    def detect(self, images: torch.Tensor, K: torch.Tensor, max_detections: int):
        """images (B, 3, H, W) [0, 1], K (B, 3, 3) -> R (B, D, 3, 3), t (B, D, 3), cls (B, D)."""
        b, _, h, w = images.shape
        s = self.ppn_input
        x = F.interpolate(images, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        sx, sy = s / w, s / h
        # geometry.intrinsics_for_resize: f' = f s, c' = (c + 0.5) s - 0.5
        mul = torch.tensor([[sx, sx, sx], [sy, sy, sy], [1.0, 1.0, 1.0]], device=K.device)
        add = torch.tensor(
            [[0, 0, 0.5 * sx - 0.5], [0, 0, 0.5 * sy - 0.5], [0, 0, 0]], device=K.device
        )
        K_s = K * mul + add
        out = self.ppn(x)
        with torch.autocast(images.device.type, enabled=False):  # geometry in float32
            return self._decode(out, K_s, max_detections)

    def _decode(self, out: dict[str, torch.Tensor], K_s: torch.Tensor, max_detections: int):
        s = self.ppn_input
        conf = out["conf"]
        b = conf.shape[0]
        _, S, S2, C = conf.shape
        n = S * S2 * C
        k = min(n, self.max_candidates)
        idx = torch.arange(n, device=conf.device)
        cell = s / S
        col = ((idx // C) % S2).to(conf.dtype)
        row = (idx // (C * S2)).to(conf.dtype)
        _, top = conf.reshape(b, n).topk(k, dim=1)  # sorted, decreasing
        q = torch.gather(out["quat"].reshape(b, n, 4), 1, top[..., None].expand(b, k, 4))
        off = torch.gather(out["offset"].reshape(b, n, 2), 1, top[..., None].expand(b, k, 2))
        t_z = torch.gather(out["t_z_m"].reshape(b, n), 1, top)
        center = torch.stack([(col[top] + off[..., 0]) * cell, (row[top] + off[..., 1]) * cell], -1)
        cls = top % C
        R = quat_to_rotmat(q)
        t = translation_from_center(center, t_z, K_s[:, None])
        corners = torch.einsum("bkij,bknj->bkni", R, self.corners[cls]) + t[:, :, None]
        uv = project(K_s[:, None], corners)
        box = torch.cat([uv.amin(dim=2), uv.amax(dim=2)], dim=-1)  # (B, k, 4)
        lo = torch.maximum(box[:, :, None, :2], box[:, None, :, :2])
        hi = torch.minimum(box[:, :, None, 2:], box[:, None, :, 2:])
        inter = torch.clamp(hi - lo, min=0).prod(-1)
        area = torch.clamp(box[..., 2:] - box[..., :2], min=0).prod(-1)
        union = area[:, :, None] + area[:, None, :] - inter
        iou = torch.where(union > 0, inter / torch.where(union > 0, union, 1.0), 0.0)
        ok = t_z > 0
        earlier = torch.ones(k, k, dtype=torch.bool, device=conf.device).triu(1)  # i < j
        overlap = (iou > self.nms_iou) & (cls[:, :, None] == cls[:, None, :]) & earlier
        keep = ok & ~torch.any(overlap & ok[:, :, None], dim=1)
        order = torch.sort((~keep).to(torch.int32), dim=1, stable=True).indices[:, :max_detections]
        R = torch.gather(R, 1, order[..., None, None].expand(b, max_detections, 3, 3))
        t = torch.gather(t, 1, order[..., None].expand(b, max_detections, 3))
        return R, t, torch.gather(cls, 1, order)

    def refine_step(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        cls: torch.Tensor,
        render: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One iteration for all B x D detections: real crop, MARN(render, real), update.

        images (B, 3, H, W), K (B, 3, 3), R (B, D, 3, 3), t (B, D, 3) m, cls (B, D),
        render (B D, 3, S, S) the fixed rendered crop -> (R, t) updated.
        """
        with torch.autocast(images.device.type, enabled=False):  # crops, geometry in float32
            crop, c = self._real_crop(images, K, R, t, cls)
            if render.is_contiguous(memory_format=torch.channels_last):
                crop = crop.contiguous(memory_format=torch.channels_last)
        out = self.marn(render, crop)
        with torch.autocast(images.device.type, enabled=False):
            return self._update(K, R, t, c, out)

    def _real_crop(self, images, K, R, t, cls):
        """(B D, 3, S, S) box-masked windows on the projected centres c (B, D, 2)."""
        b, _, h, w = images.shape
        d = R.shape[1]
        s = self.crop_size
        K_d = K[:, None]
        c = project(K_d, t[:, :, None])[:, :, 0]  # (B, D, 2)
        top_left = c - (s - 1) / 2.0
        ar = torch.arange(s, device=images.device, dtype=torch.float32)
        xs = top_left[..., 0, None, None] + ar.reshape(1, 1, 1, s)  # (B, D, 1, S)
        ys = top_left[..., 1, None, None] + ar.reshape(1, 1, s, 1)  # (B, D, S, 1)
        gx = (xs * (2.0 / (w - 1)) - 1.0).expand(b, d, s, s)
        gy = (ys * (2.0 / (h - 1)) - 1.0).expand(b, d, s, s)
        grid = torch.stack([gx, gy], dim=-1).reshape(b, d * s, s, 2)
        crop = F.grid_sample(images, grid, "bilinear", "zeros", align_corners=True)
        crop = crop.reshape(b, 3, d, s, s).transpose(1, 2)  # (B, D, 3, S, S)
        # soft projected-box mask evaluated at the crop's sample positions
        corners = torch.einsum("bdij,bdnj->bdni", R, self.corners[cls]) + t[:, :, None]
        uv = project(K_d, corners)
        lo = uv.amin(dim=2) - self.epsilon_px
        hi = uv.amax(dim=2) + self.epsilon_px
        m = self.mask_softness_px

        def edge(v):
            return torch.sigmoid(v / m)

        mask_x = edge(xs - lo[..., 0, None, None]) * edge(hi[..., 0, None, None] - xs)
        mask_y = edge(ys - lo[..., 1, None, None]) * edge(hi[..., 1, None, None] - ys)
        return (crop * (mask_x * mask_y)[:, :, None]).reshape(b * d, 3, s, s), c

    def _update(self, K, R, t, c, out):
        """Bounded MARN update (pipeline.bounded_update) of R (B, D, 3, 3), t (B, D, 3)."""
        b, d = R.shape[:2]
        t_z = t[..., 2]
        dq = out["dq"].float().reshape(b, d, 4)
        dc = torch.clamp(out["dc_px"].float().reshape(b, d, 2), -self.max_dc_px, self.max_dc_px)
        dt = torch.clamp(out["dz"].float().reshape(b, d), -self.max_dt_z_m, self.max_dt_z_m)
        dt = torch.maximum(dt, self.min_t_z_m - t_z)
        R_new = quat_to_rotmat(dq) @ R
        t_new = translation_from_center(c + dc, t_z + dt, K[:, None])
        return R_new, t_new


def fixed_render(n: int, size: int, device) -> torch.Tensor:
    """The stand-in for the renderer: (n, 3, size, size), a shaded disc on black."""
    ar = torch.linspace(-1.0, 1.0, size, device=device)
    r2 = ar[None, :] ** 2 + ar[:, None] ** 2
    disc = torch.clamp(1.0 - r2 / 0.5, min=0.0)
    rgb = torch.stack([0.8 * disc, 0.5 * disc, 0.3 * disc + 0.2 * (r2 < 0.5)])
    return rgb[None].expand(n, 3, size, size).contiguous()


# ---------------------------------------------------------------- Flax correspondence


def _flax_module_path(module: str) -> tuple[str, ...]:
    """Dotted torch module path -> jaxpose's Flax module path (names mirror it but for the
    torchvision / FlowNetPytorch keys of the reused reference modules)."""
    parts = module.split(".") if module else []
    out: list[str] = []
    i = 0
    while i < len(parts):
        p = parts[i]
        nxt = parts[i + 1] if i + 1 < len(parts) else None
        if p.startswith("layer") and nxt is not None and nxt.isdigit():  # layer1.0 -> layer1_0
            out.append(f"{p}_{nxt}")
            i += 2
        elif p == "downsample" and nxt in ("0", "1"):
            out.append("downsample_conv" if nxt == "0" else "downsample_bn")
            i += 2
        elif p.startswith(("conv", "deconv")) and nxt in ("0", "1"):  # FlowNet Sequential
            out.append(p if nxt == "0" else f"{p}_bn")
            i += 2
        else:
            out.append(p)
            i += 1
    return tuple(out)


def flax_layout(module: nn.Module) -> dict[tuple[str, ...], np.ndarray]:
    """A torch module's weights as jaxpose Flax variables: {(collection, *path, leaf): array}.

    Conv OIHW and ConvTranspose (in, out, kh, kw) -> HWIO / (kh, kw, out, in) (Flax's
    transpose_kernel layout) by transpose(2, 3, 1, 0); Linear (out, in) -> (in, out); batch norm
    weight/bias -> params scale/bias, running stats -> batch_stats mean/var.
    """
    out = {}
    for name, m in module.named_modules():
        path = _flax_module_path(name)
        if isinstance(m, nn.BatchNorm2d):
            out[("params", *path, "scale")] = m.weight
            out[("params", *path, "bias")] = m.bias
            out[("batch_stats", *path, "mean")] = m.running_mean
            out[("batch_stats", *path, "var")] = m.running_var
        elif isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            out[("params", *path, "kernel")] = m.weight.permute(2, 3, 1, 0)
            if m.bias is not None:
                out[("params", *path, "bias")] = m.bias
        elif isinstance(m, nn.Linear):
            out[("params", *path, "kernel")] = m.weight.t()
            out[("params", *path, "bias")] = m.bias
    return {k: v.detach().float().cpu().numpy() for k, v in out.items()}


# ---------------------------------------------------------------- benchmark

MODES = {
    "eager": None,
    "compile": {"mode": "default"},
    "compile-ro": {"mode": "reduce-overhead"},
    "compile-max": {"mode": "max-autotune"},
    "compile-freeze": {"mode": "default", "freezing": True},
}
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"cpu ({model}, {torch.get_num_threads()} threads)"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_frame(
    model: TorchPoseModel,
    mode: str,
    iterations: int,
    detections: int,
    max_detections: int,
    dtype: torch.dtype,
    render: torch.Tensor,
    units: dict,
) -> Callable:
    """The timed function images, K -> (R, t); compiled units are cached in `units`.

    The detect stage always decodes `max_detections` (the decode's cost is the NMS over all
    candidates, not D), so its compiled graph depends on the batch only.
    """
    opts = MODES[mode]
    if opts is None:
        detect, step = model.detect, model.refine_step
    else:
        if mode not in units:
            kw = {"mode": opts["mode"], "dynamic": False}
            units[mode] = (
                torch.compile(model.detect, **kw),
                torch.compile(model.refine_step, **kw),
            )
        detect, step = units[mode]
    device_type = render.device.type
    cudagraphs = opts is not None and opts["mode"] == "reduce-overhead"

    def frame(images, K):
        if cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        with torch.no_grad(), torch.autocast(device_type, dtype, enabled=dtype != torch.float32):
            R, t, cls = detect(images, K, max_detections)
            R, t, cls = R[:, :detections], t[:, :detections], cls[:, :detections]
            for _ in range(iterations):
                R, t = step(images, K, R, t, cls, render)
                if cudagraphs:  # outputs of a replay are overwritten by the next one
                    R, t = R.clone(), t.clone()
        return R, t

    return frame


def count_flops(frame: Callable, args) -> float | None:
    try:
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            frame(*args)
        return float(counter.get_total_flops())
    except Exception as e:  # best effort
        print(f"  flop count failed: {e}")
        return None


def time_frame(frame: Callable, args, device, warmup: int, repeats: int) -> dict[str, float]:
    _sync(device)
    t0 = time.perf_counter()
    frame(*args)
    _sync(device)
    first = time.perf_counter() - t0
    for _ in range(warmup):
        frame(*args)
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        frame(*args)
        _sync(device)
        times.append(time.perf_counter() - t)
    times = np.asarray(times)
    median = float(np.median(times))
    return {
        "first_call_s": first,
        "compile_s": max(first - median, 0.0),
        "median_s": median,
        "p10_s": float(np.percentile(times, 10)),
        "p90_s": float(np.percentile(times, 90)),
    }


def _configure_mode(mode: str) -> None:
    opts = MODES[mode] or {}
    try:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = bool(opts.get("freezing", False))
    except ImportError:
        pass


def run(args, device: torch.device, out_rows: list[dict] | None = None) -> list[dict]:
    rows = [] if out_rows is None else out_rows
    torch.manual_seed(0)
    memory_format = torch.channels_last if args.channels_last else torch.contiguous_format
    base = TorchPoseModel(
        num_classes=args.num_classes,
        ppn_width=args.width,
        marn_width=args.width,
        crop_size=args.crop,
        ppn_input=args.ppn_input,
    )
    base = base.eval().to(device)
    models = {}
    for name, dt in DTYPES.items():  # one copy per dtype: compute_dtype is a constant of each
        m = copy.deepcopy(base) if name != "float32" else base
        m.marn.attention.compute_dtype = dt
        models[name] = m.to(memory_format=memory_format)
    flops_cache: dict[tuple, float | None] = {}
    try:
        from torch import _dynamo

        _dynamo.config.cache_size_limit = 256
        if hasattr(_dynamo.config, "recompile_limit"):
            _dynamo.config.recompile_limit = 256
    except ImportError:
        pass
    g = torch.Generator().manual_seed(0)
    units: dict[tuple[str, str], dict] = {}  # compiled units per (mode, model copy)
    d_max = max(args.detections)
    cases = [(0, args.detections[0])] if 0 in args.iterations else []
    cases += [(t, d) for d in args.detections for t in args.iterations if t > 0]
    for dtype_name in args.dtypes:
        model = models[dtype_name]
        for iterations, detections in cases:
            for batch in args.batches:
                images = torch.rand(batch, 3, args.height, args.width_px, generator=g)
                images = images.to(device).contiguous(memory_format=memory_format)
                K = (
                    torch.from_numpy(LINEMOD_K.astype(np.float32))
                    .to(device)
                    .expand(batch, 3, 3)
                    .contiguous()
                )
                render = fixed_render(batch * detections, args.crop, device)
                render = render.contiguous(memory_format=memory_format)
                key = (iterations, detections if iterations else 0, batch)
                for mode in args.modes:  # eager and compiled back to back
                    _configure_mode(mode)
                    unit_cache = units.setdefault((mode, dtype_name), {})
                    dt = DTYPES[dtype_name]
                    frame = make_frame(
                        model, mode, iterations, detections, d_max, dt, render, unit_cache
                    )
                    try:
                        if key not in flops_cache and mode == "eager":
                            flops_cache[key] = count_flops(frame, (images, K))
                        r = time_frame(frame, (images, K), device, args.warmup, args.repeats)
                    except Exception as e:  # e.g. out of memory, compile failure: record it
                        msg = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                        case = f"{mode} {dtype_name} D={detections} T={iterations} B={batch}"
                        print(f"  failed: {case}: {msg}", flush=True)
                        if device.type == "cuda":
                            torch.cuda.empty_cache()
                        continue
                    flops = flops_cache.get(key)
                    row = {
                        "case": "PPN" if iterations == 0 else f"full T={iterations}",
                        "iterations": iterations,
                        "detections": detections if iterations else 0,
                        "batch": batch,
                        "dtype": dtype_name,
                        "mode": mode,
                        **r,
                        "ms_per_frame": 1e3 * r["median_s"] / batch,
                        "fps": batch / r["median_s"],
                        "gflops_per_frame": flops / batch / 1e9 if flops else None,
                    }
                    rows.append(row)
                    print(format_row(row), flush=True)
                    if args.out:
                        save(args, device, rows)
                del images, render
    _configure_mode("eager")
    return rows


HEADER = (
    f"{'case':<12} {'D':>2} {'B':>4} {'dtype':<9} {'mode':<14} {'ms/frame':>9} {'fps':>9}"
    f" {'p10-p90 ms/frame':>18} {'compile s':>9} {'GFLOP/f':>8}"
)


def format_row(r: dict) -> str:
    spread = f"{1e3 * r['p10_s'] / r['batch']:.2f}-{1e3 * r['p90_s'] / r['batch']:.2f}"
    gf = f"{r['gflops_per_frame']:.1f}" if r.get("gflops_per_frame") else "-"
    return (
        f"{r['case']:<12} {r['detections']:>2} {r['batch']:>4} {r['dtype']:<9} {r['mode']:<14}"
        f" {r['ms_per_frame']:>9.2f} {r['fps']:>9.1f} {spread:>18} {r['compile_s']:>9.1f}"
        f" {gf:>8}"
    )


def metadata(args, device: torch.device) -> dict:
    meta = {
        "device": device_name(device),
        "device_type": device.type,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cpu_threads": torch.get_num_threads(),
        "input_hw": [args.height, args.width_px],
        "ppn_input": args.ppn_input,
        "crop": args.crop,
        "num_classes": args.num_classes,
        "width": args.width,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "memory_format": "channels_last" if args.channels_last else "contiguous",
        "modes": {m: MODES[m] for m in args.modes},
        "bfloat16": "torch.autocast (parameters float32)",
        "renderer": RENDERER_NOTE,
        "decode": DECODE_NOTE,
        "flops": "convolutions and matmuls, torch.utils.flop_counter (multiply-add = 2)",
        "compile_s": "first call minus steady-state median; graphs are shared between cases",
    }
    if device.type == "cuda":
        meta["cudnn"] = torch.backends.cudnn.version()
        meta["tf32"] = {
            "cudnn_conv": torch.backends.cudnn.allow_tf32,
            "matmul": torch.backends.cuda.matmul.allow_tf32,
        }
    else:
        meta["load_average_1_5_15"] = list(os.getloadavg())
    return meta


def save(args, device: torch.device, rows: list[dict], comparison: list[dict] | None = None):
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {"meta": metadata(args, device), "rows": rows}
    if comparison is not None:
        data["comparison"] = comparison
    out.write_text(json.dumps(data, indent=1))


def _row_key(r: dict) -> tuple:
    return (int(r["iterations"]), int(r["detections"]), int(r["batch"]), r["dtype"])


def compare(torch_rows: list[dict], jax_rows: list[dict]) -> list[dict]:
    """jaxpose / torch speed ratios (fps over fps, > 1: jaxpose faster) per case."""
    jax_by_key = {_row_key(r): r for r in jax_rows}
    keys = sorted({_row_key(r) for r in torch_rows}, key=lambda k: (k[3], k[0], k[1], k[2]))
    out = []
    for key in keys:
        jr = jax_by_key.get(key)
        if jr is None:
            continue
        entry = {
            "case": jr["case"],
            "iterations": key[0],
            "detections": key[1],
            "batch": key[2],
            "dtype": key[3],
            "jax_ms_per_frame": jr["ms_per_frame"],
        }
        best = None
        for r in torch_rows:
            if _row_key(r) != key:
                continue
            entry[f"torch_{r['mode']}_ms_per_frame"] = r["ms_per_frame"]
            entry[f"ratio_vs_{r['mode']}"] = r["ms_per_frame"] / jr["ms_per_frame"]
            if best is None or r["ms_per_frame"] < best["ms_per_frame"]:
                best = r
        entry["best_torch_mode"] = best["mode"]
        entry["ratio_vs_best_torch"] = best["ms_per_frame"] / jr["ms_per_frame"]
        out.append(entry)
    return out


def print_comparison(comparison: list[dict], modes: list[str]) -> None:
    head = f"{'case':<12} {'D':>2} {'B':>4} {'dtype':<9} {'jax ms/f':>9}"
    for m in modes:
        head += f" {m + ' ms/f':>18} {'x':>6}"
    print(head + f" {'vs best':>8}")
    for e in comparison:
        line = (
            f"{e['case']:<12} {e['detections']:>2} {e['batch']:>4} {e['dtype']:<9}"
            f" {e['jax_ms_per_frame']:>9.2f}"
        )
        for m in modes:
            ms = e.get(f"torch_{m}_ms_per_frame")
            line += f" {ms:>18.2f} {e[f'ratio_vs_{m}']:>6.2f}" if ms else f" {'-':>18} {'-':>6}"
        print(line + f" {e['ratio_vs_best_torch']:>8.2f}")
    print("x = jaxpose fps / torch fps in the same case (> 1: jaxpose faster)")


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default=None, help="cuda | cpu (default: cuda if available)")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=DTYPES)
    parser.add_argument("--modes", nargs="+", default=None, choices=MODES)
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 2, 4])
    parser.add_argument("--detections", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--width", type=float, default=1.0, help="channel multiplier (1 = paper)")
    parser.add_argument("--num-classes", type=int, default=8)
    parser.add_argument("--height", type=int, default=HEIGHT)
    parser.add_argument("--width-px", type=int, default=WIDTH)
    parser.add_argument("--ppn-input", type=int, default=PPN_INPUT)
    parser.add_argument("--crop", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--tf32",
        choices=["default", "on", "off"],
        default="default",
        help="float32 convs / matmuls on GPU (torch default: TF32 in convs only)",
    )
    parser.add_argument("--out", default=None, help="JSON (default bench/results/torch_<dev>.json)")
    parser.add_argument("--merge", action="store_true", help="keep rows of --out not re-measured")
    parser.add_argument("--compare", default=None, help="bench/fps.py JSON of the same device")
    parser.add_argument("--compare-only", action="store_true", help="no timing: compare --out")
    args = parser.parse_args(argv)

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    gpu = device.type == "cuda"
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.batches is None:
        args.batches = [1, 16, 64] if gpu else [1]
    if args.modes is None:
        args.modes = ["eager", "compile"]
    if args.warmup is None:
        args.warmup = 5 if gpu else 1
    if args.repeats is None:
        args.repeats = 30 if gpu else 3
    if args.channels_last is None:
        args.channels_last = True
    if args.out is None:
        args.out = f"bench/results/torch_{'gpu' if gpu else 'cpu'}.json"
    if gpu:
        torch.backends.cudnn.benchmark = True
        if args.tf32 != "default":  # torch's default: TF32 in cuDNN convs, not in matmuls
            torch.backends.cuda.matmul.allow_tf32 = args.tf32 == "on"
            torch.backends.cudnn.allow_tf32 = args.tf32 == "on"

    if args.compare_only:
        rows = json.loads(Path(args.out).read_text())["rows"]
    else:
        print(f"device: {device_name(device)}, torch {torch.__version__}, "
              f"input {args.height}x{args.width_px}, renderer {RENDERER_NOTE}")  # fmt: skip
        print(f"decode: {DECODE_NOTE}")
        print(HEADER)
        rows = []
        if args.merge and Path(args.out).exists():
            rows = json.loads(Path(args.out).read_text())["rows"]
        kept = len(rows)
        run(args, device, rows)
        new = {(_row_key(r), r["mode"]) for r in rows[kept:]}
        rows = [r for r in rows[:kept] if (_row_key(r), r["mode"]) not in new] + rows[kept:]
        save(args, device, rows)
        print(f"wrote {args.out}")
    if args.compare:
        fps = json.loads(Path(args.compare).read_text())
        print(f"\njaxpose ({args.compare}: {fps['meta'].get('device')}) / torch ({args.out})")
        comparison = compare(rows, fps["rows"])
        modes = list(dict.fromkeys(r["mode"] for r in rows))
        print_comparison(comparison, modes)
        save(args, device, rows, comparison)
    return rows


if __name__ == "__main__":
    main()
