"""PPN grid outputs -> a fixed number of detections per image (static shapes, jit-safe).

Grid convention (shared with the PPN targets): the 416 x 416 network image is split into
S x S cells of `cell = 416 / S` pixels; cell (i = row, j = column) with the predicted offset
(o_x, o_y) in [0, 1] puts the projected object centre at

    c = ((j + o_x) * cell, (i + o_y) * cell)      pixels of the 416 image,

i.e. offsets are measured from the cell's top-left corner (g_x, g_y) = (j * cell, i * cell)
in the same continuous coordinates as `K_416` (pixel centres at integers). `center_to_cell`
is the inverse, for building targets.

Decoding: every (cell, class) is a candidate with score = conf; candidates below
`conf_threshold` are dropped; the `max_candidates` best go through per-class greedy NMS on the
IoU of the axis-aligned 2D boxes around the projected 3D bounding boxes (IoU > nms_iou
overlaps; the higher confidence is kept); the first `max_detections` survivors, by score, fill
the output and `valid` marks them. Everything else holds finite values with valid=False.
The pose is differentiable with respect to the network outputs (gathers, no sorting of
gradients).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array
from jax.typing import ArrayLike

from jaxpose.geometry import (
    project_box,
    quat_normalize,
    quat_to_rotmat,
    ray_rotation,
    rotmat_to_quat,
    translation_from_center,
)

__all__ = [
    "PPN_INPUT",
    "Detections",
    "box_iou",
    "center_to_cell",
    "cell_center_px",
    "decode",
    "nms_keep",
    "pose_at_cell",
]

PPN_INPUT = 416  # side of the square PPN input (YOLOv2's), pixels; grid S = 416 / 32 = 13


@struct.dataclass
class Detections:
    """Fixed-size detections, D per image. Slots with valid=False hold finite filler.

    class_idx: (B, D) int32 class index (0..C-1, the PPN class axis).
    cell_ij: (B, D, 2) int32 grid cell (row i, column j) of the detection.
    quat: (B, D, 4) unit quaternion (w, x, y, z); R: (B, D, 3, 3).
    center_px: (B, D, 2) projected object centre in 416-image pixels.
    t_z_m: (B, D) depth, metres; t: (B, D, 3) metres, camera of K_416 (the same 3D camera as
      the original image when K_416 is the resized intrinsics).
    box_xyxy: (B, D, 4) 2D box (x_min, y_min, x_max, y_max) of the projected 3D box, pixels.
    score: (B, D) confidence (0 where invalid); valid: (B, D) bool.
    """

    class_idx: Array
    cell_ij: Array
    quat: Array
    R: Array
    center_px: Array
    t_z_m: Array
    t: Array
    box_xyxy: Array
    score: Array
    valid: Array


def cell_center_px(offset: ArrayLike, image_size: int = PPN_INPUT) -> Array:
    """Centres `(B, S, S, C, 2)` (x, y) pixels from offsets `(B, S, S, C, 2)` (x, y) in [0, 1]."""
    offset = jnp.asarray(offset)
    S = offset.shape[-3]
    if offset.shape[-4] != S or offset.shape[-1] != 2:
        raise ValueError(f"offset: expected shape (..., S, S, C, 2), got {offset.shape}")
    cell = image_size / S
    j = jnp.arange(S, dtype=offset.dtype)[None, :, None]  # column -> x
    i = jnp.arange(S, dtype=offset.dtype)[:, None, None]  # row -> y
    x = (jnp.broadcast_to(j, offset.shape[:-1]) + offset[..., 0]) * cell
    y = (jnp.broadcast_to(i, offset.shape[:-1]) + offset[..., 1]) * cell
    return jnp.stack([x, y], axis=-1)


def center_to_cell(
    c_px: ArrayLike, S: int = 13, image_size: int = PPN_INPUT
) -> tuple[Array, Array]:
    """Inverse of `cell_center_px`: cell (i = row, j = col) `(..., 2)` int32 and offset
    `(..., 2)` (x, y) in [0, 1] of centres c `(..., 2)` pixels; centres outside the image are
    clamped to the border cells (offset then outside [0, 1])."""
    c = jnp.asarray(c_px)
    g = c / (image_size / S)  # grid units, (x, y)
    col = jnp.clip(jnp.floor(g[..., 0]), 0, S - 1)
    row = jnp.clip(jnp.floor(g[..., 1]), 0, S - 1)
    offset = jnp.stack([g[..., 0] - col, g[..., 1] - row], axis=-1)
    return jnp.stack([row, col], axis=-1).astype(jnp.int32), offset


def box_iou(a: ArrayLike, b: ArrayLike) -> Array:
    """IoU of boxes (x_min, y_min, x_max, y_max): a `(..., N, 4)`, b `(..., M, 4)` -> `(..., N, M)`.

    Degenerate (zero-area) boxes have IoU 0 with everything.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    a_ = a[..., :, None, :]
    b_ = b[..., None, :, :]
    w = jnp.maximum(jnp.minimum(a_[..., 2], b_[..., 2]) - jnp.maximum(a_[..., 0], b_[..., 0]), 0)
    h = jnp.maximum(jnp.minimum(a_[..., 3], b_[..., 3]) - jnp.maximum(a_[..., 1], b_[..., 1]), 0)
    inter = w * h

    def area(x):
        return jnp.maximum(x[..., 2] - x[..., 0], 0) * jnp.maximum(x[..., 3] - x[..., 1], 0)

    union = area(a)[..., :, None] + area(b)[..., None, :] - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def nms_keep(boxes: ArrayLike, classes: ArrayLike, valid: ArrayLike, iou_threshold: float) -> Array:
    """Greedy per-class NMS over candidates already sorted by decreasing score.

    boxes `(K, 4)`, classes `(K,)`, valid `(K,)` bool -> keep `(K,)` bool. Candidate k is kept
    if valid and no kept candidate before it of the same class has IoU > iou_threshold.
    A `lax.fori_loop` over K with O(K) work per step.
    """
    boxes = jnp.asarray(boxes)
    classes = jnp.asarray(classes)
    valid = jnp.asarray(valid, bool)
    K = boxes.shape[0]
    overlap = (box_iou(boxes, boxes) > iou_threshold) & (classes[:, None] == classes[None, :])

    def body(k, keep):
        suppressed = jnp.any(keep & overlap[:, k])
        return keep.at[k].set(valid[k] & ~suppressed)

    return jax.lax.fori_loop(0, K, body, jnp.zeros((K,), bool))


def _check(name: str, x: Array, shape: tuple) -> None:
    if x.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, x.shape, strict=True)
    ):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def pose_at_cell(
    quat: Array,
    offset: Array,
    t_z_m: Array,
    cell_ij: Array,
    K_416: Array,
    S: int,
    image_size: int = PPN_INPUT,
    allocentric: bool = False,
) -> tuple[Array, Array, Array]:
    """The pose that PPN's outputs gathered at cells give (the grid convention above).

    quat `(..., 4)` any scale, offset `(..., 2)` (x, y), t_z_m `(...)` metres, cell_ij `(..., 2)`
    int (row i, column j) of an S x S grid, K_416 `(..., 3, 3)`. Returns R `(..., 3, 3)`,
    t `(..., 3)` metres in the camera of K_416, and the centre `(..., 2)` in 416-image pixels.
    allocentric: quat is the rotation seen along the ray through the centre (beyond the paper,
    `model.ppn_allocentric`); R = `geometry.ray_rotation`(centre) R(quat) is then egocentric.
    """
    center = (cell_ij[..., ::-1].astype(offset.dtype) + offset) * (image_size / S)
    R = quat_to_rotmat(quat)
    if allocentric:
        R = ray_rotation(center, K_416) @ R
    t = translation_from_center(center, t_z_m, K_416)
    return R, t, center


def decode(
    outputs: Mapping[str, ArrayLike],
    K_416: ArrayLike,
    corners: ArrayLike,
    max_detections: int,
    conf_threshold: float = 0.1,
    nms_iou: float = 0.3,
    max_candidates: int = 256,
    image_size: int = PPN_INPUT,
    allocentric: bool = False,
) -> Detections:
    """Detections from the PPN outputs.

    Args:
      outputs: dict with quat `(B, S, S, C, 4)`, offset `(B, S, S, C, 2)` in [0, 1],
        t_z_m `(B, S, S, C)` metres, conf `(B, S, S, C)` in [0, 1].
      K_416: `(B, 3, 3)` intrinsics of the 416 x 416 network image.
      corners: `(C, 8, 3)` object-frame 3D bounding-box corners per class, metres.
      max_detections: D, detections per image (static).
      conf_threshold: candidates with conf < threshold are dropped (may be traced).
      nms_iou: 2D boxes of the same class with IoU > nms_iou overlap (may be traced).
      max_candidates: the best-scoring candidates entering NMS (static; all of them if
        S * S * C is smaller). Candidates beyond it are dropped even if NMS would keep them.
      image_size: side of the network image, pixels.
      allocentric: outputs["quat"] is allocentric (`pose_at_cell`); the detections' quat and R
        are egocentric either way.

    Returns:
      `Detections` with leading shape (B, D), sorted by decreasing score among valid slots.
    """
    for key in ("quat", "offset", "t_z_m", "conf"):
        if key not in outputs:
            raise ValueError(f"outputs: missing key {key!r} (have {sorted(outputs)})")
    quat = jnp.asarray(outputs["quat"])
    offset = jnp.asarray(outputs["offset"])
    t_z = jnp.asarray(outputs["t_z_m"])
    conf = jnp.asarray(outputs["conf"])
    if conf.ndim != 4:
        raise ValueError(f"outputs['conf']: expected shape (B, S, S, C), got {conf.shape}")
    B, S, S2, C = conf.shape
    _check("outputs['quat']", quat, (B, S, S2, C, 4))
    _check("outputs['offset']", offset, (B, S, S2, C, 2))
    _check("outputs['t_z_m']", t_z, (B, S, S2, C))
    K_416 = jnp.asarray(K_416)
    _check("K_416", K_416, (B, 3, 3))
    corners = jnp.asarray(corners)
    _check("corners", corners, (C, 8, 3))
    if max_detections < 1:
        raise ValueError(f"max_detections must be >= 1, got {max_detections}")

    N = S * S2 * C
    k = min(N, max(int(max_candidates), 1))
    dtype = conf.dtype

    flat = {
        "quat": quat.reshape(B, N, 4),
        "offset": offset.reshape(B, N, 2),
        "t_z": t_z.reshape(B, N),
        "conf": conf.reshape(B, N),
    }
    idx = jnp.arange(N, dtype=jnp.int32)
    cls_all = idx % C
    col_all = (idx // C) % S2
    row_all = idx // (C * S2)

    def one_image(f, K):
        above = (f["conf"] >= conf_threshold) & jnp.isfinite(f["conf"])
        rank_score = jnp.where(above, f["conf"], -jnp.inf)
        _, top = jax.lax.top_k(rank_score, k)  # (k,) sorted by decreasing score
        q = quat_normalize(f["quat"][top])
        tz = f["t_z"][top]
        cell_ij = jnp.stack([row_all[top], col_all[top]], axis=-1)
        R, t, c = pose_at_cell(
            q,
            f["offset"][top],
            tz,
            cell_ij,
            jnp.broadcast_to(K, (k, 3, 3)),
            S,
            image_size,
            allocentric,
        )
        if allocentric:
            q = rotmat_to_quat(R)
        cls = cls_all[top]
        uv, _ = project_box(jnp.broadcast_to(K, (k, 3, 3)), R, t, corners[cls])
        box = jnp.concatenate([jnp.min(uv, axis=-2), jnp.max(uv, axis=-2)], axis=-1)
        finite = (
            jnp.all(jnp.isfinite(R), axis=(-2, -1))
            & jnp.all(jnp.isfinite(t), axis=-1)
            & jnp.all(jnp.isfinite(box), axis=-1)
        )
        ok = above[top] & (tz > 0) & finite
        keep = nms_keep(box, cls, ok, nms_iou)
        # Kept candidates first, in score order (stable), then the first D.
        order = jnp.argsort(~keep, stable=True)
        if k < max_detections:
            order = jnp.concatenate([order, jnp.zeros(max_detections - k, order.dtype)])
            slot_ok = jnp.arange(max_detections) < k
        else:
            order = order[:max_detections]
            slot_ok = jnp.ones(max_detections, bool)
        valid = keep[order] & slot_ok
        sel = top[order]
        score = jnp.where(valid, f["conf"][sel], 0.0).astype(dtype)

        def filled(x, filler):  # invalid slots hold a finite placeholder, never NaN / inf
            v = valid.reshape(valid.shape + (1,) * (x.ndim - 1))
            return jnp.where(v, x, jnp.broadcast_to(jnp.asarray(filler, x.dtype), x.shape))

        return Detections(
            class_idx=cls[order].astype(jnp.int32),
            cell_ij=jnp.stack([row_all[sel], col_all[sel]], axis=-1).astype(jnp.int32),
            quat=filled(q[order], [1.0, 0.0, 0.0, 0.0]),
            R=filled(R[order], jnp.eye(3)),
            center_px=filled(c[order], [0.0, 0.0]),
            t_z_m=filled(tz[order], 1.0),
            t=filled(t[order], [0.0, 0.0, 1.0]),
            box_xyxy=filled(box[order], [0.0, 0.0, 0.0, 0.0]),
            score=score,
            valid=valid,
        )

    return jax.vmap(one_image)(flat, K_416)
