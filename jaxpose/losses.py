"""Training losses (paper eq. "L_total"): L_pose, L_pose,sym, L_conf, L_ref, L_orth, total.

All functions are pure jax.numpy, differentiable, jit/vmap-safe and batched over leading axes.
Every loss takes optional validity masks and averages over the valid entries only; with no
valid entry the loss is 0 (finite, zero gradient). Distances use a safe norm, so gradients
are finite at zero distance (a perfect prediction).

L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth, the paper's
(alpha, beta, gamma, kappa) = (0.1, 0.05, 0.1, 0.01) kept in `jaxpose.config.LossConfig`.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxpose.config import LossConfig
from jaxpose.geometry import safe_norm, transform_points

__all__ = [
    "add_distance",
    "add_s_distance",
    "adds_distance",
    "conf_loss",
    "orth_loss",
    "pose_loss",
    "pose_loss_auto",
    "pose_loss_disentangled",
    "pose_loss_sym",
    "ref_loss",
    "total_loss",
]

# Prediction points per step of the ADD-S nearest-neighbour scan.
DEFAULT_CHUNK = 512


def _masked_mean(x: Array, mask: ArrayLike | None, axis=None) -> Array:
    """Mean of x over `axis` where mask is True; 0 where nothing is valid."""
    m = jnp.broadcast_to(jnp.asarray(True if mask is None else mask, bool), x.shape)
    total = jnp.sum(jnp.where(m, x, 0.0), axis=axis)
    count = jnp.sum(m, axis=axis).astype(x.dtype)
    return total / jnp.maximum(count, 1.0)


def _point_mask(point_mask: ArrayLike | None, shape: tuple[int, ...]) -> Array | None:
    if point_mask is None:
        return None
    pm = jnp.asarray(point_mask, bool)
    if pm.shape[-1:] != shape[-1:]:
        raise ValueError(f"point_mask: last axis must be M={shape[-1]}, got shape {pm.shape}")
    return jnp.broadcast_to(pm, shape)


def add_distance(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    point_mask: ArrayLike | None = None,
) -> Array:
    """Per-instance ADD `(...)`, metres: mean over points of ||(R x + t) - (R^ x + t^)||_2.

    R `(..., 3, 3)`, t `(..., 3)` m, points `(..., M, 3)` m in the object frame (leading axes
    broadcast, e.g. shared `(M, 3)`), point_mask `(..., M)` bool for padded point sets.
    """
    x_pr = transform_points(R_pr, t_pr, points)
    x_gt = transform_points(R_gt, t_gt, points)
    x_pr, x_gt = jnp.broadcast_arrays(x_pr, x_gt)
    d = safe_norm(x_pr - x_gt, axis=-1)
    return _masked_mean(d, _point_mask(point_mask, d.shape), axis=-1)


def _nearest_index(q: Array, r: Array, r_mask: Array | None, chunk_size: int | None) -> Array:
    """Index `(..., Mq)` int32 of the nearest valid r `(..., Mr, 3)` to each q `(..., Mq, 3)`.

    A scan over chunks of r keeps a running (best squared distance, index); memory per step
    is O(Mq * chunk_size) per instance. Not differentiable (callers stop the gradient).
    """
    Mr = r.shape[-2]
    c = Mr if chunk_size is None else max(1, min(int(chunk_size), Mr))
    n_chunks = -(-Mr // c) if Mr else 0
    pad = n_chunks * c - Mr
    valid = jnp.ones(r.shape[:-1], bool) if r_mask is None else r_mask
    if pad:
        r = jnp.concatenate([r, jnp.zeros(r.shape[:-2] + (pad, 3), r.dtype)], axis=-2)
        valid = jnp.concatenate([valid, jnp.zeros(valid.shape[:-1] + (pad,), bool)], axis=-1)
    r_sq = jnp.where(valid, jnp.sum(r * r, axis=-1), jnp.inf)
    batch = r.shape[:-2]
    # Chunk axis first for the scan: (n_chunks, ..., c, 3) and (n_chunks, ..., c).
    r_c = jnp.moveaxis(r.reshape(batch + (n_chunks, c, 3)), -3, 0)
    r_sq_c = jnp.moveaxis(r_sq.reshape(batch + (n_chunks, c)), -2, 0)
    offsets = jnp.arange(n_chunks, dtype=jnp.int32) * c

    def step(carry, xs):
        best_d2, best_idx = carry
        rc, rc_sq, off = xs
        # |q|^2 is the same for every candidate of a query, so it is left out of the argmin.
        d2 = rc_sq[..., None, :] - 2.0 * (q @ jnp.swapaxes(rc, -1, -2))  # (..., Mq, c)
        local = jnp.argmin(d2, axis=-1)
        local_d2 = jnp.take_along_axis(d2, local[..., None], axis=-1)[..., 0]
        better = local_d2 < best_d2
        return (
            jnp.where(better, local_d2, best_d2),
            jnp.where(better, local.astype(jnp.int32) + off, best_idx),
        ), None

    init = (jnp.full(q.shape[:-1], jnp.inf, q.dtype), jnp.zeros(q.shape[:-1], jnp.int32))
    (_, idx), _ = jax.lax.scan(step, init, (r_c, r_sq_c, offsets))
    return idx


def adds_distance(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> Array:
    """Per-instance ADD-S `(...)`, metres: mean over x1 of min over x2 of
    ||(R x1 + t) - (R^ x2 + t^)||_2 (ground truth -> prediction, as bop_toolkit's `adi`).

    Memory: the nearest prediction point is searched without gradient by a `lax.scan` over
    chunks of `chunk_size` prediction points, O(M * chunk_size) floats per instance at a time
    (M = 10,000, chunk 512: 20 MB per instance) instead of O(M^2) (400 MB); the gradient
    then flows through the distance to the selected point only (the min's subgradient), so
    the backward pass stores O(M). chunk_size=None searches all points at once.
    """
    R_pr, t_pr = jnp.asarray(R_pr), jnp.asarray(t_pr)
    R_gt, t_gt = jnp.asarray(R_gt), jnp.asarray(t_gt)
    # Centre both sets on the GT translation: distances are unchanged and the expanded
    # |q|^2 - 2 q.r + |r|^2 in the search loses less precision in float32.
    t_pr, t_gt = jnp.broadcast_arrays(t_pr, t_gt)
    x_gt = transform_points(R_gt, jnp.zeros_like(t_gt), points)
    x_pr = transform_points(R_pr, t_pr - t_gt, points)
    x_pr, x_gt = jnp.broadcast_arrays(x_pr, x_gt)
    pm = _point_mask(point_mask, x_gt.shape[:-1])
    idx = _nearest_index(
        jax.lax.stop_gradient(x_gt),
        jax.lax.stop_gradient(x_pr),
        None if pm is None else jax.lax.stop_gradient(pm),
        chunk_size,
    )
    nearest = jnp.take_along_axis(x_pr, idx[..., None], axis=-2)
    d = safe_norm(x_gt - nearest, axis=-1)
    return _masked_mean(d, pm, axis=-1)


def pose_loss(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    mask: ArrayLike | None = None,
    point_mask: ArrayLike | None = None,
) -> Array:
    """L_pose (ADD form), scalar metres: `add_distance` averaged over valid instances.

    mask: `(...)` bool, instances to include (e.g. cells holding an object centre).
    """
    return _masked_mean(add_distance(R_pr, t_pr, R_gt, t_gt, points, point_mask), mask)


def pose_loss_sym(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    mask: ArrayLike | None = None,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> Array:
    """L_pose,sym (ADD-S form), scalar metres: `adds_distance` (chunked, memory-bounded min)
    averaged over valid instances."""
    d = adds_distance(R_pr, t_pr, R_gt, t_gt, points, point_mask, chunk_size)
    return _masked_mean(d, mask)


def pose_loss_auto(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    symmetric: ArrayLike,
    mask: ArrayLike | None = None,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> Array:
    """L_pose with ADD for asymmetric and ADD-S for symmetric instances, scalar metres.

    symmetric: `(...)` bool per instance. Under jit both forms are computed and selected; when
    `symmetric` is a concrete (numpy / Python) value that is all False or all True, only the
    needed form is built.
    """
    if not isinstance(symmetric, jax.core.Tracer):
        sym = np.asarray(symmetric, bool)
        if not sym.any():
            return pose_loss(R_pr, t_pr, R_gt, t_gt, points, mask, point_mask)
        if sym.all():
            return pose_loss_sym(R_pr, t_pr, R_gt, t_gt, points, mask, point_mask, chunk_size)
    d = add_s_distance(R_pr, t_pr, R_gt, t_gt, points, symmetric, point_mask, chunk_size)
    return _masked_mean(d, mask)


def add_s_distance(
    R_pr: ArrayLike,
    t_pr: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    symmetric: ArrayLike,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> Array:
    """Per-instance ADD(-S) `(...)`, metres: `add_distance` for asymmetric and `adds_distance`
    for symmetric instances (symmetric `(...)` bool; both forms computed, then selected)."""
    d_add = add_distance(R_pr, t_pr, R_gt, t_gt, points, point_mask)
    d_adds = adds_distance(R_pr, t_pr, R_gt, t_gt, points, point_mask, chunk_size)
    sym = jnp.broadcast_to(jnp.asarray(symmetric, bool), d_add.shape)
    return jnp.where(sym, d_adds, d_add)


def pose_loss_disentangled(
    R_pr: ArrayLike,
    t_center: ArrayLike,
    t_depth: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    symmetric: ArrayLike,
    mask: ArrayLike | None = None,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> dict[str, Array]:
    """L_pose taken apart by pose component (beyond the paper; CosyPose's disentangled loss),
    scalar metres each: each term is the pose distance with one component predicted and the
    others the ground truth's.

    - "rot": ADD(-S) of (R_pr, t_gt), `pose_loss_auto` (symmetric instances ADD-S);
    - "center": |t_center - t_gt|, t_center the translation of the predicted image centre at
      the true depth (ADD with R_gt is exactly this distance);
    - "depth": |t_depth - t_gt|, t_depth that of the true centre at the predicted depth.

    R_pr, R_gt (..., 3, 3); t_* (..., 3); points (..., M, 3); symmetric, mask (...). With all
    three correct the terms are 0 together with ADD; early in training they keep the large,
    noisy rotation error of ADD from hiding the translation's gradient (issue 13).
    """
    t_gt = jnp.asarray(t_gt)
    rot = pose_loss_auto(R_pr, t_gt, R_gt, t_gt, points, symmetric, mask, point_mask, chunk_size)
    center = _masked_mean(safe_norm(jnp.asarray(t_center) - t_gt, axis=-1), mask)
    depth = _masked_mean(safe_norm(jnp.asarray(t_depth) - t_gt, axis=-1), mask)
    return {"rot": rot, "center": center, "depth": depth}


def ref_loss(
    R_ref: ArrayLike,
    t_ref: ArrayLike,
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    points: ArrayLike,
    symmetric: ArrayLike,
    mask: ArrayLike | None = None,
    point_mask: ArrayLike | None = None,
    chunk_size: int | None = DEFAULT_CHUNK,
) -> Array:
    """L_ref: the pose loss on the refined pose (ADD-S for symmetric objects), scalar metres.

    Leading axes may include refinement iterations, e.g. R_ref `(iters, B, 3, 3)` against
    R_gt `(B, 3, 3)`: the mean then runs over iterations and instances.
    """
    return pose_loss_auto(R_ref, t_ref, R_gt, t_gt, points, symmetric, mask, point_mask, chunk_size)


def conf_loss(
    conf_pr: ArrayLike,
    conf_gt: ArrayLike,
    obj_cell_mask: ArrayLike,
    lambda_obj: float = 5.0,
    lambda_noobj: float = 0.5,
    mask: ArrayLike | None = None,
) -> Array:
    """L_conf = ||conf_gt - conf_pr||_2 (paper eq. L_PPN): the L2 norm of each image's whole
    confidence grid error, lambda-weighted, mean over images.

    Per image sqrt(sum over cells of lambda (conf_gt - conf_pr)^2), lambda = lambda_obj where
    the cell holds the centre of an object of that class, else lambda_noobj (the paper uses
    5 / 0.5 early in training, then 1 / 1). A norm over the grid, not a mean over its cells:
    the two object cells of an image weigh as much as at any grid size, not 1 / 500 of it.

    conf_pr, conf_gt: `(..., S, S, C)` in [0, 1]; obj_cell_mask: same shape bool. mask:
    optional validity mask broadcastable to the cells (e.g. `(B, 1, 1, 1)` for padded images);
    invalid cells leave the sum, images without a valid cell leave the mean.
    """
    conf_pr, conf_gt = jnp.asarray(conf_pr), jnp.asarray(conf_gt)
    if conf_pr.shape != conf_gt.shape:
        raise ValueError(f"conf_gt: shape {conf_gt.shape} differs from conf_pr {conf_pr.shape}")
    if conf_pr.ndim < 3:
        raise ValueError(f"conf_pr: shape {conf_pr.shape} is not (..., S, S, C)")
    obj = jnp.broadcast_to(jnp.asarray(obj_cell_mask, bool), conf_pr.shape)
    w = jnp.where(obj, lambda_obj, lambda_noobj).astype(conf_pr.dtype)
    err = jnp.sqrt(w) * (conf_pr - conf_gt)
    lead = conf_pr.shape[:-3]
    if mask is None:
        image_valid = None
    else:
        cells = jnp.broadcast_to(jnp.asarray(mask, bool), conf_pr.shape)
        err = jnp.where(cells, err, 0.0)
        image_valid = jnp.any(cells.reshape(*lead, -1), axis=-1)
    per_image = safe_norm(err.reshape(*lead, -1), axis=-1)
    return _masked_mean(per_image, image_valid)


def orth_loss(attn: ArrayLike, mask: ArrayLike | None = None) -> Array:
    """L_orth = || A~^T A~ - I || with A~ = [a_1 ... a_N] `(HW, N)`, mean over instances.

    attn: `(..., H, W, N)` attention maps (each a spatial softmax). The paper writes ||.||_2;
    we use the Frobenius norm (smooth, cheap, the usual reading for this regulariser; the
    spectral norm would need an SVD). Zero for orthonormal maps, e.g. one-hot maps at distinct
    pixels; safe norm, so the gradient is finite there. mask: `(...)` bool instances.
    """
    a = jnp.asarray(attn)
    if a.ndim < 3:
        raise ValueError(f"attn: expected shape (..., H, W, N), got {a.shape}")
    n = a.shape[-1]
    A = a.reshape(a.shape[:-3] + (-1, n))
    gram = jnp.swapaxes(A, -1, -2) @ A
    diff = gram - jnp.broadcast_to(jnp.eye(n, dtype=gram.dtype), gram.shape)
    per = safe_norm(diff.reshape(diff.shape[:-2] + (n * n,)), axis=-1)
    return _masked_mean(per, mask)


_TERM_WEIGHT = {
    "pose": "alpha",
    "conf": "beta",
    "ref": "gamma",
    "orth": "kappa",
    "update": "update_weight",  # jaxpose.supervision, beyond the paper
    "flow": "flow_weight",
}


_PAPER = LossConfig()


def total_loss(
    terms: Mapping[str, ArrayLike],
    alpha: float = _PAPER.alpha,
    beta: float = _PAPER.beta,
    gamma: float = _PAPER.gamma,
    kappa: float = _PAPER.kappa,
    update_weight: float = _PAPER.update_weight,
    flow_weight: float = _PAPER.flow_weight,
) -> tuple[Array, dict[str, Array]]:
    """L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth
    (+ update_weight L_update + flow_weight L_flow, `jaxpose.supervision`; 0 in the paper).

    The weights default to `LossConfig`'s (the paper's). terms: any subset of {"pose", "conf",
    "ref", "orth", "update", "flow"} (scalars); missing terms count 0 (e.g. PPN-only training).
    Returns (total, dict of the unweighted terms plus "total").
    """
    unknown = set(terms) - set(_TERM_WEIGHT)
    if unknown:
        raise ValueError(
            f"terms: unknown loss terms {sorted(unknown)}; expected {list(_TERM_WEIGHT)}"
        )
    weights = {
        "alpha": alpha,
        "beta": beta,
        "gamma": gamma,
        "kappa": kappa,
        "update_weight": update_weight,
        "flow_weight": flow_weight,
    }
    out = {k: jnp.asarray(v) for k, v in terms.items()}
    total = sum((weights[_TERM_WEIGHT[k]] * v for k, v in out.items()), jnp.zeros((), jnp.float32))
    out["total"] = total
    return total, out
