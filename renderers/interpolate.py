"""Perspective-correct interpolation of vertex attributes at the visible triangle (differentiable).

For pixel centre p inside triangle (v0, v1, v2) with screen positions (x_k, y_k) and depths z_k:
  E_k = cross(v_{k+2} - v_{k+1}, p - v_{k+1})           (edge function of the edge opposite k)
  lambda_k = E_k / (E_0 + E_1 + E_2)                    (screen-space barycentrics)
  q_k = lambda_k / z_k,  s = sum_k q_k,  w_k = q_k / s   (perspective-correct weights)
  attr(p) = sum_k w_k a_k,  depth(p) = 1 / s.
Gradients flow to the screen vertices (x, y, z) (hence to the pose through
``raster.project_vertices``); attributes are treated as constants (``stop_gradient``).

Two implementations with identical outputs:
  * ``interpolate`` (default): a Warp kernel with a hand-written adjoint kernel, tied together
    with ``jax.custom_vjp``. Each pixel reads its three vertices directly, which is what makes
    it fast on CPU, where XLA gathers over every pixel dominated the cost.
  * ``interpolate_reference``: plain jax.numpy (gathers + autodiff), the reference the tests
    compare the fast path and its adjoint with.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from renderers import interop


def _weights_reference(tri_id, verts_scr, faces, obj_idx):
    num_b, height, width = tri_id.shape
    covered = tri_id >= 0
    face_rows = faces[obj_idx]  # (B, F, 3)
    t_safe = jnp.where(covered, tri_id, 0).reshape(num_b, height * width)
    fidx = jnp.take_along_axis(face_rows, t_safe[..., None], axis=1)  # (B, HW, 3)
    v = jax.vmap(lambda vs, fi: vs[fi])(verts_scr, fidx)  # (B, HW, 3 verts, 3)
    ys, xs = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    p = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)[None, :, None, :]  # (1, HW, 1, 2)
    a = v[..., [1, 2, 0], :2]
    b = v[..., [2, 0, 1], :2]
    pb = jnp.broadcast_to(p, a.shape)
    e = (b[..., 0] - a[..., 0]) * (pb[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        pb[..., 0] - a[..., 0]
    )
    cov = covered.reshape(num_b, height * width)
    area = jnp.sum(e, axis=-1, keepdims=True)
    area = jnp.where(cov[..., None] & (area != 0.0), area, 1.0)
    lam = e / area
    z = jnp.where(cov[..., None], v[..., 2], 1.0)
    q = lam / z
    s = jnp.sum(q, axis=-1, keepdims=True)
    s = jnp.where(cov[..., None] & (s != 0.0), s, 1.0)
    return q / s, 1.0 / s[..., 0], fidx, cov


def interpolate_reference(
    tri_id: jax.Array, verts_scr: jax.Array, faces: jax.Array, obj_idx: jax.Array, attrs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Pure-JAX ``interpolate``; same arguments and results."""
    attrs = jax.lax.stop_gradient(attrs)
    num_b, height, width = tri_id.shape
    w, depth, fidx, cov = _weights_reference(tri_id, verts_scr, faces, obj_idx)
    a = jax.vmap(lambda at, fi: at[fi])(attrs[obj_idx], fidx)  # (B, HW, 3, C)
    out = jnp.einsum("bpk,bpkc->bpc", w, a)
    out = jnp.where(cov[..., None], out, 0.0)
    depth = jnp.where(cov, depth, 0.0)
    return out.reshape(num_b, height, width, -1), depth.reshape(num_b, height, width)


@jax.custom_vjp
def _interpolate_warp(tri_id, verts_scr, faces, obj_idx, attrs):
    return interop.interpolate_fwd_ffi(tri_id, verts_scr, faces, obj_idx, attrs)


def _interpolate_fwd(tri_id, verts_scr, faces, obj_idx, attrs):
    out = interop.interpolate_fwd_ffi(tri_id, verts_scr, faces, obj_idx, attrs)
    return out, (tri_id, verts_scr, faces, obj_idx, attrs)


def _interpolate_bwd(res, g):
    tri_id, verts_scr, faces, obj_idx, attrs = res
    g_out, g_depth = g
    g_verts = interop.interpolate_bwd_ffi(
        tri_id, verts_scr, faces, obj_idx, attrs, g_out.astype(jnp.float32), g_depth
    )
    return None, g_verts, None, None, None


_interpolate_warp.defvjp(_interpolate_fwd, _interpolate_bwd)


def interpolate(
    tri_id: jax.Array, verts_scr: jax.Array, faces: jax.Array, obj_idx: jax.Array, attrs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Interpolate per-vertex attributes at every covered pixel.

    Args:
      tri_id: (B, H, W) int32 from ``raster.rasterize`` (-1 empty).
      verts_scr: (B, V, 3) float32 (x_px, y_px, z_cam_m), differentiable.
      faces: (O, F, 3) int32; obj_idx (B,) int32.
      attrs: (O, V, C) float32 per-vertex attributes (no gradient).
    Returns:
      out (B, H, W, C) float32 (0 where empty); depth (B, H, W) float32 metres (0 where empty).
    """
    return _interpolate_warp(
        tri_id, verts_scr, faces, obj_idx, jax.lax.stop_gradient(attrs.astype(jnp.float32))
    )
