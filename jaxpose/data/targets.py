"""Training targets: PPN grid targets (numpy, in the loader) and MARN pose perturbations (jax).

PPN grid convention (shared with `jaxpose/decode.py` and `objective.ppn_pose_at_cells`): the
416 x 416 input is split into S x S cells of size 416 / S; cell (row i, col j) covers
x in [j, j + 1) * 416 / S and y in [i, i + 1) * 416 / S, and the centre it predicts is

    c = ((j + offset_x) * 416 / S, (i + offset_y) * 416 / S),   offset in [0, 1].

The responsible cell of an instance holds its projected object centre c (the projection of the
model origin, eq. 1 inverted): j = floor(c_x / cell), i = floor(c_y / cell). Centres outside the
image are clipped to the border cell (offset clipped to [0, 1]), as `ppn_pose_at_cells` does, so
an object cut by the image border still has a responsible cell. Instances behind the camera
(t_z <= 0) get no target. When two instances of one class share a cell, the nearer one (smaller
t_z, the one in front) is the target.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxpose import geometry
from jaxpose.decode import PPN_INPUT

__all__ = [
    "perturb_pose",
    "ppn_targets",
    "relative_pose_targets",
    "resize_intrinsics",
]


@functools.cache
def _cpu_fns():
    """Geometry helpers jitted for the host CPU: targets are built in loader threads and must
    not touch (or wait for) the accelerator."""
    try:
        cpu = jax.devices("cpu")[0]
    except RuntimeError:  # JAX_PLATFORMS without cpu: run where JAX runs
        cpu = jax.devices()[0]
    quat = jax.jit(geometry.rotmat_to_quat)
    center = jax.jit(geometry.center_from_translation)
    resize = jax.jit(geometry.intrinsics_for_resize)

    def run(fn, *args):
        with jax.default_device(cpu):
            return jax.tree.map(np.asarray, fn(*args))

    return (
        functools.partial(run, quat),
        functools.partial(run, center),
        functools.partial(run, resize),
    )


def resize_intrinsics(
    K: np.ndarray, in_hw: tuple[int, int], out_hw: tuple[int, int] = (PPN_INPUT, PPN_INPUT)
) -> np.ndarray:
    """numpy K (..., 3, 3) float32 of an image resized from in_hw to out_hw (default: the
    416 x 416 PPN input), by `geometry.intrinsics_for_resize` on the host CPU."""
    _, _, resize = _cpu_fns()
    K = np.asarray(K, np.float32)
    return resize(K, np.asarray(in_hw, np.float32), np.asarray(out_hw, np.float32))


def ppn_targets(
    obj_idx: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K_416: np.ndarray,
    num_classes: int,
    grid: int = 13,
    image_hw: tuple[int, int] = (PPN_INPUT, PPN_INPUT),
    valid: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """PPN targets of one image (see the module docstring for the grid convention).

    Args:
      obj_idx: (n,) int class index in [0, num_classes); R (n, 3, 3); t (n, 3) metres.
      K_416: (3, 3) intrinsics of the resized PPN input of size image_hw (pixels).
      valid: (n,) bool, instances to use (padded slots False); default all.

    Returns (S = grid, C = num_classes): conf (S, S, C) float32 1 at responsible cells else 0;
    offset (S, S, C, 2) float32 (x, y) in [0, 1]; t_z_m (S, S, C) float32; quat (S, S, C, 4)
    float32 (w, x, y, z), w >= 0; cell_mask (S, S, C) bool. Non-responsible cells hold zeros
    (quat: identity).
    """
    obj_idx = np.asarray(obj_idx)
    n = obj_idx.shape[0]
    R = np.asarray(R, np.float32).reshape(n, 3, 3)
    t = np.asarray(t, np.float32).reshape(n, 3)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool).reshape(n)
    S, C = grid, num_classes
    out = {
        "conf": np.zeros((S, S, C), np.float32),
        "offset": np.zeros((S, S, C, 2), np.float32),
        "t_z_m": np.zeros((S, S, C), np.float32),
        "quat": np.zeros((S, S, C, 4), np.float32),
        "cell_mask": np.zeros((S, S, C), bool),
    }
    out["quat"][..., 0] = 1.0
    if n == 0:
        return out
    if np.any(valid & ((obj_idx < 0) | (obj_idx >= C))):
        raise ValueError(f"obj_idx: class indices {obj_idx[valid]} outside [0, {C})")
    quat_fn, center_fn, _ = _cpu_fns()
    q = quat_fn(R)
    c_px, t_z = center_fn(t, np.asarray(K_416, np.float32))
    cell = np.asarray(image_hw, np.float64)[::-1] / S  # (x, y) cell size in pixels
    g = c_px.astype(np.float64) / cell
    ji = np.clip(np.floor(g), 0, S - 1).astype(np.int64)
    off = np.clip(g - ji, 0.0, 1.0).astype(np.float32)
    ok = valid & (t_z > 0) & np.all(np.isfinite(g), axis=-1)
    # Farthest first, so the nearest instance of a class in a cell is written last and wins.
    for k in sorted(np.flatnonzero(ok), key=lambda k: -t_z[k]):
        j, i, c = ji[k, 0], ji[k, 1], obj_idx[k]
        out["conf"][i, j, c] = 1.0
        out["offset"][i, j, c] = off[k]
        out["t_z_m"][i, j, c] = t_z[k]
        out["quat"][i, j, c] = q[k]
        out["cell_mask"][i, j, c] = True
    return out


# ----------------------------------------------------------------------------- MARN (jax)


def _unit(key: Array, shape: tuple[int, ...]) -> Array:
    """Uniformly distributed unit vectors (shape + (3,)); never zero-length."""
    v = jax.random.normal(key, shape + (3,))
    n = geometry.safe_norm(v, axis=-1, keepdims=True)
    return jnp.where(n > 1e-6, v / jnp.maximum(n, 1e-6), jnp.array([0.0, 0.0, 1.0]))


def perturb_pose(
    key: Array,
    R: ArrayLike,
    t: ArrayLike,
    diameter_m: ArrayLike,
    rot_range_deg: tuple[float, float] = (5.0, 45.0),
    trans_range_frac: tuple[float, float] = (0.0, 1.0),
    mode_probs: tuple[float, float, float] = (0.25, 0.25, 0.5),
    min_t_z_m: float = 0.05,
) -> tuple[Array, Array]:
    """Random pose perturbations for MARN training (paper: 5-45 deg and/or 0-1 diameter).

    Rotation: a uniformly random axis, an angle uniform in rot_range_deg, applied on the left
    (R_pert = dR R, the MARN update's convention). Translation: a uniformly random 3D direction,
    a length uniform in trans_range_frac x diameter_m. "And/or": each pose independently gets
    rotation only, translation only, or both, with probabilities mode_probs (normalised);
    (0, 0, 1) always perturbs both. The perturbed depth is kept >= min_t_z_m (in front of the
    camera) by clamping t_z.

    Args:
      key: PRNG key. R (..., 3, 3), t (..., 3) m, diameter_m (...) m (broadcast to R's batch).
    Returns:
      (R_pert (..., 3, 3), t_pert (..., 3)) float32. Pure; works under jit and vmap.
    """
    R = jnp.asarray(R, jnp.float32)
    t = jnp.asarray(t, jnp.float32)
    batch = R.shape[:-2]
    if t.shape != batch + (3,):
        raise ValueError(f"t: expected shape {batch + (3,)}, got {t.shape}")
    diameter_m = jnp.broadcast_to(jnp.asarray(diameter_m, jnp.float32), batch)
    k_axis, k_angle, k_dir, k_len, k_mode = jax.random.split(key, 5)
    lo, hi = (float(np.radians(a)) for a in rot_range_deg)
    angle = jax.random.uniform(k_angle, batch, minval=lo, maxval=hi)
    length = (
        jax.random.uniform(k_len, batch, minval=trans_range_frac[0], maxval=trans_range_frac[1])
        * diameter_m
    )
    p = np.asarray(mode_probs, np.float64)
    if p.shape != (3,) or np.any(p < 0) or p.sum() <= 0:
        raise ValueError(f"mode_probs: expected 3 non-negative weights, got {mode_probs}")
    mode = jax.random.categorical(k_mode, jnp.log(jnp.asarray(p / p.sum()) + 1e-30), shape=batch)
    do_rot = (mode == 0) | (mode == 2)
    do_trans = (mode == 1) | (mode == 2)
    rotvec = _unit(k_axis, batch) * jnp.where(do_rot, angle, 0.0)[..., None]
    dR = geometry.axis_angle_to_rotmat(rotvec)
    R_pert = dR @ R
    t_pert = t + _unit(k_dir, batch) * jnp.where(do_trans, length, 0.0)[..., None]
    t_pert = t_pert.at[..., 2].set(jnp.maximum(t_pert[..., 2], min_t_z_m))
    return R_pert, t_pert


def relative_pose_targets(
    R_src: ArrayLike, t_src: ArrayLike, R_tgt: ArrayLike, t_tgt: ArrayLike, K: ArrayLike
) -> tuple[Array, Array, Array]:
    """The MARN outputs that move pose src to pose tgt under `geometry.marn_update`.

    dq (..., 4) (w >= 0) of dR = R_tgt R_src^T; dc_px (..., 2) = c_tgt - c_src, the shift of the
    projected centre in the image of K; dt_z_m (...) = t_z,tgt - t_z,src. So
    marn_update(R_src, t_src, dq, dc_px, dt_z_m, K) == (R_tgt, t_tgt) for t_z > 0.
    """
    R_src, R_tgt = jnp.asarray(R_src, jnp.float32), jnp.asarray(R_tgt, jnp.float32)
    dq = geometry.rotmat_to_quat(R_tgt @ jnp.swapaxes(R_src, -1, -2))
    c_src, z_src = geometry.center_from_translation(t_src, K)
    c_tgt, z_tgt = geometry.center_from_translation(t_tgt, K)
    return dq, c_tgt - c_src, z_tgt - z_src
