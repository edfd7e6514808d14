"""Training-time augmentation of `Sample`s (numpy + OpenCV; randomness from a passed Generator).

The paper's LINEMOD recipe: random in-plane rotation and translation, hue / saturation /
exposure jitter, backgrounds replaced by random images (PASCAL VOC there; procedural textures
or any folder of images here); for LINEMOD-Occlusion also pasted objects.

Geometry: rotating the image about the principal point by theta is rotating the camera about
its optical axis, so the poses become R' = Rz R, t' = Rz t with K unchanged; the image moves by
the homography K Rz K^-1, which is affine (exact also for fx != fy). Shifting the image by
(dx, dy) pixels moves the principal point: c' = c + (dx, dy), poses unchanged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from jaxpose.data.bop import Instances, Sample

__all__ = [
    "Augmenter",
    "BackgroundSource",
    "bbox_from_masks",
    "inplane_transform",
    "jitter_hsv",
    "paste_occluders",
    "procedural_background",
    "random_shape_occluder",
    "replace_background",
]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


# ----------------------------------------------------------------------------- backgrounds


def _noise(rng: np.random.Generator, h: int, w: int, octaves: int = 4) -> np.ndarray:
    """Fractal value noise (h, w) float32 in [0, 1]: random grids summed at a quarter of the
    resolution, then upsampled once (the noise is smooth, so nothing is lost)."""
    sh, sw = max(2, h // 4), max(2, w // 4)
    acc = np.zeros((sh, sw), np.float32)
    base = int(rng.integers(2, 6))
    weight = 1.0
    for o in range(octaves):
        n = base * 2**o
        small = rng.random((n, max(2, n * w // max(h, 1))), dtype=np.float32)
        acc += weight * cv2.resize(small, (sw, sh), interpolation=cv2.INTER_CUBIC)
        weight *= 0.5
    acc = cv2.resize(acc, (w, h), interpolation=cv2.INTER_LINEAR)
    acc -= acc.min()
    return acc / max(float(acc.max()), 1e-6)


def procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random textured background uint8 (h, w, 3): coloured noise, stripes or checks, plus
    random shapes (rectangles, ellipses, lines) so edges and clutter appear as in real scenes."""
    kind = int(rng.integers(3))
    c0, c1 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
    if kind == 0:
        s = _noise(rng, h, w)
    else:
        y = np.arange(h, dtype=np.float32)[:, None]
        x = np.arange(w, dtype=np.float32)[None, :]
        a = rng.uniform(0, np.pi)
        period = np.float32(rng.uniform(8, 80))
        ca, sa = np.float32(np.cos(a)), np.float32(np.sin(a))
        u = (ca * x + sa * y) / period
        if kind == 1:
            s = 0.5 + 0.5 * np.sin(np.float32(2 * np.pi) * u)
        else:
            v = (ca * y - sa * x) / period
            s = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
        s = 0.7 * s + 0.3 * _noise(rng, h, w, 3)
    # Colour ramp c0 -> c1 as a lookup table on the 8-bit pattern (numpy broadcasting over
    # (H, W, 3) float arrays costs ten times more).
    ramp = c0[None] + np.linspace(0, 1, 256, dtype=np.float32)[:, None] * (c1 - c0)[None]
    lut = np.round(ramp * 255).astype(np.uint8)[None]  # (1, 256, 3)
    s8 = np.round(s * 255).astype(np.uint8)
    img = cv2.LUT(cv2.merge([s8, s8, s8]), lut)
    for _ in range(int(rng.integers(3, 15))):
        color = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        sx, sy = int(rng.integers(4, max(5, w // 4))), int(rng.integers(4, max(5, h // 4)))
        shape = int(rng.integers(3))
        if shape == 0:
            cv2.rectangle(img, (x, y), (x + sx, y + sy), color, -1)
        elif shape == 1:
            cv2.ellipse(img, (x, y), (sx // 2, sy // 2), float(rng.uniform(0, 180)), 0, 360,
                        color, -1)  # fmt: skip
        else:
            cv2.line(img, (x, y), (x + sx, y + sy), color, int(rng.integers(1, 6)))
    return img


class BackgroundSource:
    """Backgrounds of a given size: random crops of the images in `folder` (searched
    recursively, read on demand), or procedural textures when folder is None."""

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = None if folder is None else Path(folder)
        self.files: list[Path] = []
        if self.folder is not None:
            if not self.folder.is_dir():
                raise FileNotFoundError(f"background folder {self.folder} does not exist")
            self.files = sorted(
                p for p in self.folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not self.files:
                raise FileNotFoundError(
                    f"background folder {self.folder} holds no images ({', '.join(IMAGE_SUFFIXES)})"
                )

    def __call__(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """uint8 (h, w, 3) RGB."""
        if not self.files:
            return procedural_background(rng, h, w)
        path = self.files[int(rng.integers(len(self.files)))]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"background image {path}: cannot decode")
        ih, iw = bgr.shape[:2]
        # A random crop with the output's aspect ratio covering 50-100% of the shorter side.
        scale = rng.uniform(0.5, 1.0) * min(ih / h, iw / w)
        ch, cw = max(1, int(h * scale)), max(1, int(w * scale))
        y0, x0 = int(rng.integers(0, ih - ch + 1)), int(rng.integers(0, iw - cw + 1))
        crop = cv2.resize(bgr[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_AREA)
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop[..., ::-1])


# ----------------------------------------------------------------------------- primitives


def jitter_hsv(
    rgb: np.ndarray, hue_shift: float, saturation_scale: float, exposure_scale: float
) -> np.ndarray:
    """uint8 (H, W, 3) RGB with hue shifted by hue_shift (fraction of the colour circle) and
    saturation / value multiplied by the scales (clipped). Works in OpenCV's 8-bit HSV with
    lookup tables (hue in 2-degree steps): several times faster than float HSV."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # H in [0, 180)
    k = np.arange(256, dtype=np.float64)
    lut = np.stack(
        [
            np.mod(np.round(k + 180.0 * hue_shift), 180),
            np.clip(np.round(k * saturation_scale), 0, 255),
            np.clip(np.round(k * exposure_scale), 0, 255),
        ],
        axis=-1,
    )
    hsv = cv2.LUT(hsv, lut.astype(np.uint8)[None])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def replace_background(
    rgb: np.ndarray, foreground: np.ndarray, background: np.ndarray
) -> np.ndarray:
    """rgb where foreground (H, W) bool, background elsewhere; uint8 (H, W, 3)."""
    return np.where(foreground[..., None], rgb, background)


def bbox_from_masks(masks: np.ndarray) -> np.ndarray:
    """(n, 4) int32 x, y, w, h of each mask (n, H, W) bool; -1s for an empty mask (BOP)."""
    out = np.full((masks.shape[0], 4), -1, np.int32)
    for k, m in enumerate(masks):
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        if len(xs):
            out[k] = (xs[0], ys[0], xs[-1] - xs[0] + 1, ys[-1] - ys[0] + 1)
    return out


def _with_masks(inst: Instances, masks: np.ndarray, **changes: Any) -> Instances:
    """Instances with new visible masks; visib_fract scaled by the change in visible pixels and
    bbox_visib recomputed (the full silhouette, not stored in a Sample, is unchanged)."""
    old = inst.mask_visib.reshape(len(inst), -1).sum(1)
    new = masks.reshape(len(inst), -1).sum(1)
    ratio = np.where(old > 0, new / np.maximum(old, 1), 0.0)
    return replace(
        inst,
        mask_visib=masks,
        visib_fract=(inst.visib_fract * ratio).astype(np.float32),
        bbox_visib=bbox_from_masks(masks),
        **changes,
    )


def inplane_transform(sample: Sample, angle_deg: float, shift_xy: tuple[float, float]) -> Sample:
    """Rotates the image by angle_deg about the principal point, then shifts it by shift_xy px.

    Poses: R' = Rz R, t' = Rz t (Rz about the camera z axis by angle_deg); K: c' = c + shift.
    Positive angles turn the scene from +x towards +y in the image (clockwise on screen, since
    y points down). The image is resampled bilinearly, masks by nearest neighbour; pixels from
    outside the source image are black and belong to no mask.
    """
    a = np.radians(angle_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    K = sample.K.astype(np.float64)
    A = K @ Rz @ np.linalg.inv(K)
    A = A[:2] / A[2, 2]
    A[:, 2] += shift_xy
    h, w = sample.rgb.shape[:2]
    rgb = cv2.warpAffine(sample.rgb, A, (w, h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
    K_new = K.copy()
    K_new[0, 2] += shift_xy[0]
    K_new[1, 2] += shift_xy[1]
    inst = sample.instances
    changes = dict(
        R=np.einsum("ij,njk->nik", Rz, inst.R.astype(np.float64)).astype(np.float32),
        t=(inst.t.astype(np.float64) @ Rz.T).astype(np.float32),
    )
    if inst.mask_visib is not None:
        masks = np.stack(
            [cv2.warpAffine(m.view(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST) > 0
             for m in inst.mask_visib]
        ).reshape(inst.mask_visib.shape)  # fmt: skip
        inst = _with_masks(inst, masks, **changes)
    else:
        inst = replace(inst, **changes)
    return replace(sample, rgb=rgb, K=K_new.astype(np.float32), instances=inst)


def random_shape_occluder(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A random textured polygon: (rgb uint8 (size, size, 3), alpha bool (size, size))."""
    n = int(rng.integers(4, 10))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(0.25, 0.5, n) * size
    pts = np.stack([size / 2 + rad * np.cos(ang), size / 2 + rad * np.sin(ang)], 1)
    alpha = np.zeros((size, size), np.uint8)
    cv2.fillPoly(alpha, [np.round(pts).astype(np.int32)], 1)
    return procedural_background(rng, size, size), alpha > 0


def paste_occluders(
    sample: Sample, patches: list[tuple[np.ndarray, np.ndarray, tuple[int, int]]]
) -> Sample:
    """Pastes (rgb (h, w, 3) uint8, alpha (h, w) bool, top-left (x, y)) patches over the image
    (clipped at its border) and removes the covered pixels from every visible mask."""
    rgb = sample.rgb.copy()
    H, W = rgb.shape[:2]
    cover = np.zeros((H, W), bool)
    for patch, alpha, (x, y) in patches:
        h, w = alpha.shape
        x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
        if x1 <= x0 or y1 <= y0:
            continue
        a = alpha[y0 - y : y1 - y, x0 - x : x1 - x]
        region = rgb[y0:y1, x0:x1]
        region[a] = patch[y0 - y : y1 - y, x0 - x : x1 - x][a]
        cover[y0:y1, x0:x1] |= a
    inst = sample.instances
    if inst.mask_visib is not None:
        inst = _with_masks(inst, inst.mask_visib & ~cover[None])
    return replace(sample, rgb=rgb, instances=inst)


# ----------------------------------------------------------------------------- the recipe


def _rand_scale(rng: np.random.Generator, s: float) -> float:
    """darknet's rand_scale: uniform in [1, s], inverted with probability 1/2."""
    v = rng.uniform(1.0, s)
    return float(v if rng.random() < 0.5 else 1.0 / v)


@dataclass
class Augmenter:
    """The augmentation recipe; `augmenter(rng, sample, dataset=None) -> Sample` (new arrays).

    Order: in-plane rotation + shift (with probability geometric_prob), background replacement
    outside the visible masks (background_prob; needs masks), pasted occluders when
    occlusion_paste (occluder_prob per image, 1 to max_occluders of them: crops of objects from
    `dataset` (another random image's visible object) or random textured polygons), then hue /
    saturation / exposure jitter (darknet convention: hue shift uniform in +-hue of the colour
    circle, saturation and exposure scales from rand_scale(s)).
    """

    rotation_deg: float = 30.0
    shift_frac: float = 0.1
    geometric_prob: float = 0.8
    hue: float = 0.05
    saturation: float = 1.5
    exposure: float = 1.5
    background_prob: float = 0.5
    background_dir: str | None = None
    occlusion_paste: bool = False
    occluder_prob: float = 0.7
    max_occluders: int = 2
    occluder_scale: tuple[float, float] = (0.3, 0.8)  # of the occluded object's bbox size
    object_occluder_prob: float = 0.5  # share of occluders that are object crops (with dataset)
    crop_cache_size: int = 4096  # images whose object crops are kept in memory
    _backgrounds: BackgroundSource = field(init=False, repr=False)
    _crop_cache: dict = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self):
        self._backgrounds = BackgroundSource(self.background_dir)

    def __call__(self, rng: np.random.Generator, sample: Sample, dataset: Any = None) -> Sample:
        h, w = sample.rgb.shape[:2]
        if rng.random() < self.geometric_prob:
            angle = rng.uniform(-self.rotation_deg, self.rotation_deg)
            shift = rng.uniform(-self.shift_frac, self.shift_frac, 2) * (w, h)
            sample = inplane_transform(sample, angle, (float(shift[0]), float(shift[1])))
        masks = sample.instances.mask_visib
        if masks is not None and rng.random() < self.background_prob:
            bg = self._backgrounds(rng, h, w)
            sample = replace(sample, rgb=replace_background(sample.rgb, masks.any(0), bg))
        if self.occlusion_paste and masks is not None and rng.random() < self.occluder_prob:
            patches = [
                self._occluder(rng, sample, dataset)
                for _ in range(int(rng.integers(1, self.max_occluders + 1)))
            ]
            sample = paste_occluders(sample, [p for p in patches if p is not None])
        rgb = jitter_hsv(
            sample.rgb,
            rng.uniform(-self.hue, self.hue),
            _rand_scale(rng, self.saturation),
            _rand_scale(rng, self.exposure),
        )
        return replace(sample, rgb=rgb)

    def _object_crops(self, dataset: Any, index: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Object crops of dataset[index], cached (loading an image costs more than the rest of
        the augmentation); the cache does not change results, only how fast they come."""
        key = (id(dataset), index)
        crops = self._crop_cache.get(key)
        if crops is None:
            crops = _object_crops(dataset[index])
            if len(self._crop_cache) < self.crop_cache_size:
                self._crop_cache[key] = crops
        return crops

    def _occluder(self, rng, sample: Sample, dataset: Any):
        """One patch centred on a random visible pixel of a random visible instance of
        `sample`, or None if no instance is visible."""
        inst = sample.instances
        visible = np.flatnonzero(inst.bbox_visib[:, 2] > 0)
        if not len(visible):
            return None
        target = int(visible[rng.integers(len(visible))])
        _, _, bw, bh = (int(v) for v in inst.bbox_visib[target])
        ys, xs = np.nonzero(inst.mask_visib[target])
        p = int(rng.integers(len(xs)))
        size = max(4, int(rng.uniform(*self.occluder_scale) * max(bw, bh)))
        patch = None
        if dataset is not None and len(dataset) and rng.random() < self.object_occluder_prob:
            crops = self._object_crops(dataset, int(rng.integers(len(dataset))))
            if crops:
                patch = _scaled(*crops[int(rng.integers(len(crops)))], size)
        if patch is None:
            patch = random_shape_occluder(rng, size)
        rgb, alpha = patch
        top_left = (int(xs[p]) - alpha.shape[1] // 2, int(ys[p]) - alpha.shape[0] // 2)
        return rgb, alpha, top_left


def _object_crops(other: Sample) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, alpha) bounding-box crops of the well-visible instances (visib_fract > 0.3) of an
    image, its visible pixels as alpha."""
    inst = other.instances
    if inst.mask_visib is None:
        return []
    out = []
    for k in np.flatnonzero((inst.visib_fract > 0.3) & (inst.bbox_visib[:, 2] > 2)):
        x, y, bw, bh = (int(v) for v in inst.bbox_visib[k])
        out.append(
            (
                other.rgb[y : y + bh, x : x + bw].copy(),
                inst.mask_visib[k, y : y + bh, x : x + bw].copy(),
            )
        )
    return out


def _scaled(rgb: np.ndarray, alpha: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A crop resized so that its longer side is `size` pixels."""
    h, w = alpha.shape
    s = size / max(h, w)
    out_wh = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    rgb = cv2.resize(rgb, out_wh, interpolation=cv2.INTER_LINEAR)
    alpha = cv2.resize(alpha.view(np.uint8), out_wh, interpolation=cv2.INTER_NEAREST) > 0
    return rgb, alpha
