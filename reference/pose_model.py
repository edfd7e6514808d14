"""A plain PyTorch build of jaxpose's estimator, layer for layer (NCHW, `nn.Conv2d`,
`F.grid_sample`), for the torch baseline (bench/torch_reference.py) and its tests
(tests/test_torch_baseline.py checks every parameter shape against the Flax modules and the
outputs against them on copied weights):
  PPN  = YOLOv2 backbone (darknet layers 0-29, darknet batch norm, space-to-depth passthrough)
         + the three decoder blocks (conv3x3-BN-leaky x 2 + 1x1) -> quat, offset, t_z, conf;
  MARN = ResNet18 embedding (torchvision encoder + 4 up-sampling stages + embedding conv),
         FlowNetS, warp of F_r by the flow (grid_sample), spatial multi-attention (float32
         scores, softmax over H x W), residual pose block (3 stride-2 convs, FC, two heads).
The ResNet18 encoder and FlowNetS are the hand-written references of `reference.pretrained`.
`TorchPoseModel` runs PPN + decode + MARN refinement at fixed shapes; its decode is top-256
candidates + "fast NMS" (one IoU matrix) instead of jaxpose's sequential greedy NMS, and the
renderer is left to the caller (`fixed_render` is the benchmark's stand-in).
`flax_layout` maps the torch weights to jaxpose's Flax variables.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from jaxpose.decode import PPN_INPUT
from jaxpose.models.marn import pose_block_sizes
from reference.pretrained import (
    TorchFlowNetS,
    TorchResNet18,
    darknet_conv_shapes,
    scaled_channels,
    yolov2_layers,
)

DARKNET_BN_EPS = 1e-6
IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)
FLOW_MEAN_BGR = (0.411, 0.432, 0.450)
DEPTH_RAW_CLIP = 4.0
DEPTH_EPS_M = 1e-6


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
    """YOLOv2 layers 0-29 (reference.pretrained.yolov2_layers); `conv{i}`, `bn{i}` by index.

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
        c = scaled_channels(256, width)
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
        enc = [scaled_channels(n, width) for n in (64, 128, 256, 512)]
        skips = (enc[2], enc[1], enc[0], 3)
        cin = enc[3]
        for i, (skip, ch) in enumerate(zip(skips, (256, 128, 64, 32), strict=True), start=1):
            cout = scaled_channels(ch, width)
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
