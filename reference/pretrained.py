"""Independent reference implementations of the pretrained nets, for importer tests and benches.

- `TorchResNet18`: torchvision's ResNet18 layout and state-dict keys, written by hand (torchvision
  is not a dependency), with a `width` multiplier for fast tests.
- `TorchFlowNetS`: ClementPinard/FlowNetPytorch's FlowNetS / FlowNetSBN layout and keys.
- darknet: a float64 numpy forward pass of YOLOv2 layers 0-29 that follows darknet C literally
  (its reorg index arithmetic, max-pool padding, batch norm with eps outside the sqrt), and a
  writer of the binary `.weights` format.
Channel scaling here is written independently of `jaxpose.models.common.scaled` on purpose.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def scaled_channels(channels: int, width: float, multiple: int = 1) -> int:
    """`channels * width` rounded to a multiple of `multiple`, at least `multiple`."""
    return max(multiple, multiple * int(round(channels * width / multiple)))


def randomize_batch_norm_(module: nn.Module, seed: int = 0) -> None:
    """Give every BatchNorm2d non-trivial affine params and running statistics (in place)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.weight.copy_(0.5 + torch.rand(n, generator=g))
                m.bias.copy_(0.2 * torch.randn(n, generator=g))
                m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
                m.running_var.copy_(0.5 + 1.5 * torch.rand(n, generator=g))
                m.num_batches_tracked.fill_(7)


# ---------------------------------------------------------------- torchvision ResNet18


class TorchBasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + identity)


class TorchResNet18(nn.Module):
    """torchvision `resnet18()` layout; input NCHW already ImageNet-normalised."""

    def __init__(self, width: float = 1.0, num_classes: int = 1000):
        super().__init__()
        c = [scaled_channels(n, width) for n in (64, 128, 256, 512)]
        self.conv1 = nn.Conv2d(3, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = c[0]
        for i, (cout, stride) in enumerate(zip(c, (1, 2, 2, 2), strict=True), start=1):
            blocks = [TorchBasicBlock(cin, cout, stride), TorchBasicBlock(cout, cout, 1)]
            setattr(self, f"layer{i}", nn.Sequential(*blocks))
            cin = cout
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(c[3], num_classes)

    def features(self, x) -> dict[str, torch.Tensor]:
        out = {}
        x = self.relu(self.bn1(self.conv1(x)))
        out["stem"] = x
        x = self.maxpool(x)
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
            out[f"layer{i}"] = x
        return out

    def forward(self, x):
        x = self.features(x)["layer4"]
        return self.fc(torch.flatten(self.avgpool(x), 1))


# ---------------------------------------------------------------- FlowNetS (FlowNetPytorch)


def _flow_conv(batch_norm: bool, cin: int, cout: int, k: int = 3, s: int = 1) -> nn.Sequential:
    if batch_norm:
        return nn.Sequential(
            nn.Conv2d(cin, cout, k, s, (k - 1) // 2, bias=False),
            nn.BatchNorm2d(cout),
            nn.LeakyReLU(0.1, inplace=True),
        )
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, s, (k - 1) // 2, bias=True), nn.LeakyReLU(0.1, inplace=True)
    )


def _flow_deconv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False), nn.LeakyReLU(0.1, inplace=True)
    )


def _predict_flow(cin: int) -> nn.Conv2d:
    return nn.Conv2d(cin, 2, 3, 1, 1, bias=False)


def _crop_like(x, target):
    return x[:, :, : target.size(2), : target.size(3)]


class TorchFlowNetS(nn.Module):
    """FlowNetS (batch_norm=False) / FlowNetSBN; input NCHW 6 channels, preprocessed."""

    def __init__(self, width: float = 1.0, batch_norm: bool = False):
        super().__init__()
        c = {n: scaled_channels(n, width) for n in (64, 128, 256, 512, 1024)}
        bn = batch_norm
        self.conv1 = _flow_conv(bn, 6, c[64], 7, 2)
        self.conv2 = _flow_conv(bn, c[64], c[128], 5, 2)
        self.conv3 = _flow_conv(bn, c[128], c[256], 5, 2)
        self.conv3_1 = _flow_conv(bn, c[256], c[256])
        self.conv4 = _flow_conv(bn, c[256], c[512], s=2)
        self.conv4_1 = _flow_conv(bn, c[512], c[512])
        self.conv5 = _flow_conv(bn, c[512], c[512], s=2)
        self.conv5_1 = _flow_conv(bn, c[512], c[512])
        self.conv6 = _flow_conv(bn, c[512], c[1024], s=2)
        self.conv6_1 = _flow_conv(bn, c[1024], c[1024])
        self.deconv5 = _flow_deconv(c[1024], c[512])
        self.deconv4 = _flow_deconv(2 * c[512] + 2, c[256])
        self.deconv3 = _flow_deconv(c[512] + c[256] + 2, c[128])
        self.deconv2 = _flow_deconv(c[256] + c[128] + 2, c[64])
        self.predict_flow6 = _predict_flow(c[1024])
        self.predict_flow5 = _predict_flow(2 * c[512] + 2)
        self.predict_flow4 = _predict_flow(c[512] + c[256] + 2)
        self.predict_flow3 = _predict_flow(c[256] + c[128] + 2)
        self.predict_flow2 = _predict_flow(c[128] + c[64] + 2)
        for level in (6, 5, 4, 3):
            up = nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False)
            setattr(self, f"upsampled_flow{level}_to_{level - 1}", up)

    def forward(self, x):
        out_conv2 = self.conv2(self.conv1(x))
        out_conv3 = self.conv3_1(self.conv3(out_conv2))
        out_conv4 = self.conv4_1(self.conv4(out_conv3))
        out_conv5 = self.conv5_1(self.conv5(out_conv4))
        out_conv6 = self.conv6_1(self.conv6(out_conv5))
        skips = {5: out_conv5, 4: out_conv4, 3: out_conv3, 2: out_conv2}
        concat = out_conv6
        flow = self.predict_flow6(concat)
        flows = [flow]
        for level in (5, 4, 3, 2):
            skip = skips[level]
            up = getattr(self, f"upsampled_flow{level + 1}_to_{level}")
            flow_up = _crop_like(up(flow), skip)
            deconv = _crop_like(getattr(self, f"deconv{level}")(concat), skip)
            concat = torch.cat((skip, deconv, flow_up), 1)
            flow = getattr(self, f"predict_flow{level}")(concat)
            flows.append(flow)
        if self.training:
            return tuple(reversed(flows))
        return flow


def flownet_reference_flow(
    net: TorchFlowNetS, render_rgb: np.ndarray, image_rgb: np.ndarray, div_flow: float = 20.0
) -> np.ndarray:
    """Full pipeline as used by jaxpose: RGB [0,1] NHWC -> BGR - mean, flow2 x4 bilinear x div."""
    mean_bgr = np.asarray([0.411, 0.432, 0.450], np.float32)

    def prep(x):
        bgr = x[..., ::-1] - mean_bgr
        return torch.from_numpy(np.ascontiguousarray(bgr.transpose(0, 3, 1, 2)))

    with torch.no_grad():
        flow2 = net.eval()(torch.cat([prep(render_rgb), prep(image_rgb)], dim=1))
        h, w = render_rgb.shape[1:3]
        flow = div_flow * F.interpolate(flow2, size=(h, w), mode="bilinear", align_corners=False)
    return flow.numpy().transpose(0, 2, 3, 1)


# ---------------------------------------------------------------- darknet YOLOv2 (numpy)


def yolov2_layers(width: float = 1.0) -> list[dict]:
    """yolov2.cfg layers 0-29 as dicts (kind conv/max/route/reorg), channels scaled by width."""
    convs = {
        0: (32, 3), 2: (64, 3), 4: (128, 3), 5: (64, 1), 6: (128, 3), 8: (256, 3), 9: (128, 1),
        10: (256, 3), 12: (512, 3), 13: (256, 1), 14: (512, 3), 15: (256, 1), 16: (512, 3),
        18: (1024, 3), 19: (512, 1), 20: (1024, 3), 21: (512, 1), 22: (1024, 3), 23: (1024, 3),
        24: (1024, 3), 26: (64, 1), 29: (1024, 3),
    }  # fmt: skip
    layers = []
    for i in range(30):
        if i in convs:
            n, k = convs[i]
            layers.append(
                {
                    "kind": "conv",
                    "filters": scaled_channels(n, width, 4 if i == 26 else 1),
                    "size": k,
                }
            )
        elif i in (1, 3, 7, 11, 17):
            layers.append({"kind": "max"})
        elif i == 25:
            layers.append({"kind": "route", "layers": [16]})
        elif i == 27:
            layers.append({"kind": "reorg"})
        elif i == 28:
            layers.append({"kind": "route", "layers": [27, 24]})
    return layers


def darknet_conv_shapes(layers: list[dict], in_channels: int = 3) -> list[tuple[int, int, int]]:
    """(filters, input channels, kernel) of every conv layer, in file order."""
    channels, shapes = [], []
    c = in_channels
    for layer in layers:
        if layer["kind"] == "conv":
            shapes.append((layer["filters"], c, layer["size"]))
            c = layer["filters"]
        elif layer["kind"] == "route":
            c = sum(channels[j] for j in layer["layers"])
        elif layer["kind"] == "reorg":
            c = 4 * c
        channels.append(c)
    return shapes


def random_darknet_convs(layers: list[dict], seed: int = 0) -> list[dict]:
    """Random BN conv params (beta, gamma, mean, var, weight OIHW; float32), in file order."""
    rng = np.random.default_rng(seed)
    convs = []
    for n, c, k in darknet_conv_shapes(layers):
        cv = {
            "beta": 0.1 * rng.standard_normal(n),
            "gamma": 0.5 + rng.random(n),
            "mean": 0.1 * rng.standard_normal(n),
            "var": 0.5 + 1.5 * rng.random(n),
            "weight": np.sqrt(2.0 / (c * k * k)) * rng.standard_normal((n, c, k, k)),
        }
        convs.append({key: v.astype(np.float32) for key, v in cv.items()})
    return convs


def write_darknet_weights(
    path: Path, convs: list[dict], major: int = 0, minor: int = 2, revision: int = 0,
    seen: int = 32013312, extra: list[dict] | None = None,
) -> None:  # fmt: skip
    """darknet's binary format: header, then per BN conv beta, gamma, mean, var, weights OIHW.

    `extra` convs (no batch norm: dict with bias, weight) are appended, like YOLOv2's layer 30.
    """
    with open(path, "wb") as f:
        f.write(struct.pack("<iii", major, minor, revision))
        f.write(struct.pack("<q" if major * 10 + minor >= 2 else "<i", seen))
        for cv in convs:
            for key in ("beta", "gamma", "mean", "var", "weight"):
                f.write(np.asarray(cv[key], "<f4").tobytes())
        for cv in extra or []:
            f.write(np.asarray(cv["bias"], "<f4").tobytes())
            f.write(np.asarray(cv["weight"], "<f4").tobytes())


def _conv_np(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Stride-1 conv, padding k // 2, NCHW x OIHW, float64."""
    k = w.shape[-1]
    p = k // 2
    xp = np.pad(x, ((0, 0), (0, 0), (p, p), (p, p)))
    win = np.lib.stride_tricks.sliding_window_view(xp, (k, k), axis=(2, 3))
    return np.einsum("bchwij,ocij->bohw", win, w, optimize=True)


def _maxpool_darknet(x: np.ndarray, size: int = 2, stride: int = 2) -> np.ndarray:
    # darknet maxpool_layer.c: padding = size - 1, offset -padding / 2 (C division -> 0).
    b, c, h, w = x.shape
    pad = size - 1
    oh, ow = (h + pad - size) // stride + 1, (w + pad - size) // stride + 1
    off = -(pad // 2)
    out = np.full((b, c, oh, ow), -np.inf)
    for i in range(oh):
        for j in range(ow):
            for n in range(size):
                for m in range(size):
                    y, xx = off + i * stride + n, off + j * stride + m
                    if 0 <= y < h and 0 <= xx < w:
                        out[:, :, i, j] = np.maximum(out[:, :, i, j], x[:, :, y, xx])
    return out


def darknet_reorg_c(x: np.ndarray, stride: int = 2) -> np.ndarray:
    """darknet C `reorg_cpu(x, w, h, c, batch, stride, forward=0, out)` on an NCHW batch."""
    b, c, h, w = x.shape
    flat = x.reshape(b, -1)
    out = np.empty_like(flat)
    out_c = c // (stride * stride)
    k, j, i = np.meshgrid(np.arange(c), np.arange(h), np.arange(w), indexing="ij")
    in_index = i + w * (j + h * k)
    c2, offset = k % out_c, k // out_c
    w2 = i * stride + offset % stride
    h2 = j * stride + offset // stride
    out_index = w2 + w * stride * (h2 + h * stride * c2)
    out[:, in_index.ravel()] = flat[:, out_index.ravel()]
    return out.reshape(b, c * stride * stride, h // stride, w // stride)


def numpy_darknet_forward(
    layers: list[dict], convs: list[dict], x_nhwc: np.ndarray, reorg: str = "darknet"
) -> np.ndarray:
    """float64 forward of `layers` with `convs` (file order); x (B, H, W, 3) in [0, 1] -> NHWC.

    reorg="darknet" follows darknet C; "space_to_depth" the plain permutation.
    """
    x = x_nhwc.astype(np.float64).transpose(0, 3, 1, 2)
    outputs = []
    ci = 0
    for layer in layers:
        kind = layer["kind"]
        if kind == "conv":
            cv = {k: v.astype(np.float64) for k, v in convs[ci].items()}
            ci += 1
            y = _conv_np(x, cv["weight"])
            r = lambda a: a.reshape(1, -1, 1, 1)
            y = (y - r(cv["mean"])) / (np.sqrt(r(cv["var"])) + 1e-6) * r(cv["gamma"]) + r(
                cv["beta"]
            )
            x = np.where(y > 0, y, 0.1 * y)
        elif kind == "max":
            x = _maxpool_darknet(x)
        elif kind == "route":
            x = np.concatenate([outputs[j] for j in layer["layers"]], axis=1)
        elif kind == "reorg":
            if reorg == "darknet":
                x = darknet_reorg_c(x)
            else:
                b, c, h, w = x.shape
                x = x.reshape(b, c, h // 2, 2, w // 2, 2).transpose(0, 3, 5, 1, 2, 4)
                x = x.reshape(b, 4 * c, h // 2, w // 2)
        outputs.append(x)
    return x.transpose(0, 2, 3, 1)
