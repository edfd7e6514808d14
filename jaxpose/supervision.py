"""Dense supervision for MARN from the renderer's exact geometry (beyond the paper).

The paper starts MARN from ImageNet and FlyingChairs weights and trains it with L_ref alone.
From random weights that signal is weak: L_ref is a function of the pose after the update,
and its gradient says little about *which* output to change until the network already reads
the misalignment. Two things are known exactly in training and give direct targets:

- **The ideal update** (`ideal_update`): the MARN outputs (dq, dc_px, dz) that take the current
  pose to the ground truth under `pipeline.bounded_update`, in the units the network outputs
  (crop pixels, metres or log depth ratio). `update_loss` is a Huber loss of the outputs
  against it, each component divided by its head's unit, so all are O(1).
- **The true flow render -> real** (`true_flow`): every rendered pixel with depth is
  back-projected with the current pose (through K_crop), moved to the object frame, and
  re-projected with the ground-truth pose through the same K_crop, since the real crop was cut
  with it. It is valid where that point is visible in the ground-truth render (a z-test
  against its depth at the landing pixel) and lands inside the crop. `flow_loss` is the mean
  end-point error over valid pixels, in units of the crop width.

Symmetric objects have no unique ideal rotation; `update_loss` leaves their rotation out.
All functions are pure jax.numpy, jit/vmap-safe, finite everywhere (masks, never NaN).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxpose import geometry
from jaxpose.data.targets import relative_pose_targets
from jaxpose.flow import backproject_depth, pixel_grid

# dq's unit in update_loss: quaternion components of a 45 deg rotation are ~0.38
DQ_UNIT = 0.1


def ideal_update(
    R: Array,
    t: Array,
    R_gt: Array,
    t_gt: Array,
    K_crop: Array,
    zoom: bool,
) -> dict[str, Array]:
    """MARN outputs that move (R, t) to (R_gt, t_gt), before any clamp.

    R, R_gt (..., 3, 3); t, t_gt (..., 3) metres; K_crop (..., 3, 3) of the crop MARN saw (its
    pixels are the centre head's unit). Returns dq (..., 4) (w >= 0), dc_px (..., 2) crop
    pixels, dz (...) metres (fixed crops) or log(t_z,gt / t_z) (zoom crops, `zoom=True`).
    """
    dq, dc_px, dt_z = relative_pose_targets(R, t, R_gt, t_gt, K_crop)
    z = jnp.maximum(t[..., 2], 1e-6)
    z_gt = jnp.maximum(t_gt[..., 2], 1e-6)
    dz = jnp.log(z_gt / z) if zoom else dt_z
    return {"dq": dq, "dc_px": dc_px, "dz": dz}


def _huber(x: Array) -> Array:
    a = jnp.abs(x)
    return jnp.where(a < 1.0, 0.5 * x * x, a - 0.5)


def update_loss(
    marn_out: dict[str, Array],
    target: dict[str, Array],
    symmetric: Array,
    mask: Array,
    dc_unit_px: float,
    dz_unit: float,
    max_dc_px: float,
    max_dz: float,
    rot_weight: float = 1.0,
    depth_weight: float = 1.0,
) -> Array:
    """L_update: Huber loss of MARN's outputs against the ideal update, scalar.

    marn_out, target: dq (..., 4), dc_px (..., 2), dz (...); symmetric (...) bool (rotation
    left out); mask (...) bool. Each component is divided by its head's unit (DQ_UNIT,
    `dc_unit_px`, `dz_unit`) and the targets are clipped to the update's clamp (`max_dc_px`,
    `max_dz`), so an out-of-reach target asks for the largest step, not an impossible one.
    The rotation term is weighted by `rot_weight`, the depth term by `depth_weight`.
    """
    dc_t = jnp.clip(target["dc_px"], -max_dc_px, max_dc_px)
    dz_t = jnp.clip(target["dz"], -max_dz, max_dz)
    rot = jnp.sum(_huber((marn_out["dq"] - target["dq"]) / DQ_UNIT), axis=-1)
    rot = jnp.where(symmetric, 0.0, rot_weight * rot)
    trans = jnp.sum(_huber((marn_out["dc_px"] - dc_t) / dc_unit_px), axis=-1)
    depth = depth_weight * _huber((marn_out["dz"] - dz_t) / dz_unit)
    per = rot + trans + depth
    m = jnp.asarray(mask, bool)
    return jnp.sum(jnp.where(m, per, 0.0)) / jnp.maximum(jnp.sum(m), 1)


def true_flow(
    depth: Array,
    K_crop: Array,
    R: Array,
    t: Array,
    R_gt: Array,
    t_gt: Array,
    depth_gt: Array,
    rel_tol: float = 0.02,
    abs_tol_m: float = 0.005,
) -> tuple[Array, Array]:
    """The true flow from the render at (R, t) to the real crop (ground truth (R_gt, t_gt)).

    depth (N, H, W) metres of the render at (R, t) through K_crop (N, 3, 3), 0 off the object;
    depth_gt (N, H, W) the render at the ground truth through the same K_crop. Returns
    flow (N, H, W, 2) pixels, (dx, dy) as FlowNetS's (render pixel (x=j, y=i) lands at
    (j + dx, i + dy)), and valid (N, H, W) bool: the pixel has depth, its point is in front of
    the camera at the ground truth, lands inside the crop, and is visible there (its depth
    within `abs_tol_m + rel_tol * z` of depth_gt at the nearest landing pixel).
    """
    n, h, w = depth.shape
    uv = pixel_grid(n, h, w)  # (N, H, W, 2)
    has_depth = depth > 0
    x_cam = backproject_depth(depth, K_crop)  # (N, H, W, 3) camera frame at the current pose
    x_obj = jnp.einsum("nji,nhwj->nhwi", R, x_cam - t[:, None, None, :])  # R^T (x - t)
    x_gt = jnp.einsum("nij,nhwj->nhwi", R_gt, x_obj) + t_gt[:, None, None, :]
    uv_gt, in_front = geometry.project_points(K_crop[:, None], x_gt)
    uv_gt = jnp.clip(uv_gt, -1e4, 1e4)
    flow = uv_gt - uv
    col = jnp.round(uv_gt[..., 0]).astype(jnp.int32)
    row = jnp.round(uv_gt[..., 1]).astype(jnp.int32)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    b = jnp.arange(n)[:, None, None]
    z_seen = depth_gt[b, jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
    z = x_gt[..., 2]
    visible = (z_seen > 0) & (jnp.abs(z - z_seen) <= abs_tol_m + rel_tol * z)
    valid = has_depth & in_front & inside & visible
    return jnp.where(valid[..., None], flow, 0.0), valid


def flow_loss(flow: Array, flow_gt: Array, valid: Array, mask: Array) -> Array:
    """L_flow: mean end-point error over valid pixels of valid instances, in crop widths.

    flow, flow_gt (N, H, W, 2) pixels; valid (N, H, W) bool; mask (N,) bool.
    """
    epe = geometry.safe_norm(flow - flow_gt, axis=-1) / flow.shape[2]
    m = valid & jnp.asarray(mask, bool)[:, None, None]
    return jnp.sum(jnp.where(m, epe, 0.0)) / jnp.maximum(jnp.sum(m), 1)


def attention_peak(attention: Array, mask: Array) -> Array:
    """Mean over valid instances and maps of max(a_i) x H W: 1 for a uniform map, H W for a
    one-hot one. attention (..., N_inst, H, W, n), mask (..., N_inst) bool. A diagnostic of
    L_orth's pull towards one-hot maps."""
    hw = attention.shape[-3] * attention.shape[-2]
    peak = jnp.max(attention.reshape(attention.shape[:-3] + (hw, -1)), axis=-2) * hw
    m = jnp.broadcast_to(jnp.asarray(mask, bool)[..., None], peak.shape)
    return jnp.sum(jnp.where(m, peak, 0.0)) / jnp.maximum(jnp.sum(m), 1)


# FlowNet's weights of its multi-scale loss (Dosovitskiy et al. 2015; FlowNetPytorch), by level
FLOWNET_LEVEL_WEIGHTS = {2: 0.32, 3: 0.08, 4: 0.02, 5: 0.01, 6: 0.005}


def pool_flow(flow_gt: Array, valid: Array, factor: int) -> tuple[Array, Array]:
    """The true flow at 1 / `factor` resolution: the mean over the valid pixels of each
    factor x factor block. flow_gt (N, H, W, 2), valid (N, H, W) bool, H and W divisible by
    `factor` -> flow (N, H / f, W / f, 2) (0 where a block has no valid pixel), valid (N, h, w)."""
    n, h, w = valid.shape
    f = factor
    v = valid.astype(flow_gt.dtype).reshape(n, h // f, f, w // f, f)
    total = jnp.sum(v[..., None] * flow_gt.reshape(n, h // f, f, w // f, f, 2), axis=(2, 4))
    count = jnp.sum(v, axis=(2, 4))
    return total / jnp.maximum(count, 1.0)[..., None], count > 0


def multiscale_flow_loss(
    pyramid: dict[int, Array],
    flow_gt: Array,
    valid: Array,
    mask: Array,
    div_flow: float,
    weights: dict[int, float] | None = None,
) -> tuple[Array, dict[int, Array]]:
    """FlowNet's multi-scale loss on FlowNetS's raw predictions, with a sparse target.

    pyramid: level K -> (N, H / 2^K, W / 2^K, 2) in input pixels / div_flow (the `flowK` that
    FlowNetS sows); flow_gt (N, H, W, 2) pixels and valid (N, H, W) from `true_flow`; mask
    (N,) bool. Each level's target is the true flow pooled over the valid pixels of each
    2^K block (`pool_flow`); its end-point error is in crop widths as `flow_loss`'s. Returns
    the weighted mean over levels (`weights`, default FlowNet's, normalised to sum to 1) and
    the per-level errors.
    """
    weights = FLOWNET_LEVEL_WEIGHTS if weights is None else weights
    width = flow_gt.shape[2]
    per_level, total, wsum = {}, 0.0, 0.0
    for level, pred in pyramid.items():
        target, ok = pool_flow(flow_gt, valid, 2**level)
        epe = geometry.safe_norm(pred * div_flow - target, axis=-1) / width
        m = ok & jnp.asarray(mask, bool)[:, None, None]
        per_level[level] = jnp.sum(jnp.where(m, epe, 0.0)) / jnp.maximum(jnp.sum(m), 1)
        total = total + weights[level] * per_level[level]
        wsum += weights[level]
    return total / wsum, per_level
