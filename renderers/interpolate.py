"""Perspective-correct interpolation of vertex attributes at the visible triangle (differentiable).

For pixel centre p inside triangle (v0, v1, v2) with screen positions (x_k, y_k) and depths z_k:
  E_k = cross(v_{k+2} - v_{k+1}, p - v_{k+1})           (edge function of the edge opposite k)
  lambda_k = E_k / (E_0 + E_1 + E_2)                    (screen-space barycentrics)
  q_k = lambda_k / z_k,  s = sum_k q_k,  w_k = q_k / s   (perspective-correct weights)
  attr(p) = sum_k w_k a_k,  depth(p) = 1 / s.
Gradients flow to the screen vertices (x, y, z) (hence to the pose through
``raster.project_vertices``); attributes are treated as constants (``stop_gradient``).

Clipped triangles (a vertex nearer than the near plane, see ``raster.py``) have no screen
position for that vertex; their pixels use the same weights in homogeneous form, with
h_k = (u_k, v_k, z_k) = ((K x_cam)[:2], z_cam) from ``raster.homogeneous_vertices`` and
P = (p_x, p_y, 1):
  q_k = <P, h_{k+1} x h_{k+2}>  (= z_{k+1} z_{k+2} E_k when every z_k > 0),
  w_k = q_k / sum_j q_j,  depth(p) = sum_k w_k z_k,
which is the point of the triangle's plane on the pixel's ray whatever the signs of z_k. The
gradient of those pixels goes to the homogeneous vertices (all three, the clipped one too: the
shading inside a clipped triangle depends on its whole plane).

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


def _hom_weights_reference(h, p):
    """Homogeneous weights and depth (module docstring): h (B, P, 3 verts, 3), p (1, P, 1, 2)."""
    p3 = jnp.concatenate([p, jnp.ones_like(p[..., :1])], -1)
    c = jnp.cross(h[..., [1, 2, 0], :], h[..., [2, 0, 1], :])
    q = jnp.sum(p3 * c, -1)
    s = jnp.sum(q, -1, keepdims=True)
    w = q / jnp.where(s != 0.0, s, 1.0)
    return w, jnp.sum(w * h[..., 2], -1)


def _weights_reference(tri_id, verts_scr, faces, obj_idx, verts_hom):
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
    w, depth = q / s, 1.0 / s[..., 0]
    if verts_hom is not None:
        h = jax.vmap(lambda vs, fi: vs[fi])(verts_hom, fidx)
        w_h, depth_h = _hom_weights_reference(h, p)
        clipped = ~jnp.all(v[..., 2] > 0.0, axis=-1)
        w = jnp.where(clipped[..., None], w_h, w)
        depth = jnp.where(clipped, depth_h, depth)
    return w, depth, fidx, cov


def interpolate_reference(
    tri_id: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    attrs: jax.Array,
    verts_hom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Pure-JAX ``interpolate``; same arguments and results."""
    attrs = jax.lax.stop_gradient(attrs)
    num_b, height, width = tri_id.shape
    w, depth, fidx, cov = _weights_reference(tri_id, verts_scr, faces, obj_idx, verts_hom)
    a = jax.vmap(lambda at, fi: at[fi])(attrs[obj_idx], fidx)  # (B, HW, 3, C)
    out = jnp.einsum("bpk,bpkc->bpc", w, a)
    out = jnp.where(cov[..., None], out, 0.0)
    depth = jnp.where(cov, depth, 0.0)
    return out.reshape(num_b, height, width, -1), depth.reshape(num_b, height, width)


@jax.custom_vjp
def _interpolate_warp(tri_id, verts_scr, verts_hom, faces, obj_idx, attrs):
    return interop.interpolate_fwd_ffi(tri_id, verts_scr, faces, obj_idx, attrs, verts_hom)


def _interpolate_fwd(tri_id, verts_scr, verts_hom, faces, obj_idx, attrs):
    out = interop.interpolate_fwd_ffi(tri_id, verts_scr, faces, obj_idx, attrs, verts_hom)
    return out, (tri_id, verts_scr, verts_hom, faces, obj_idx, attrs)


def _interpolate_bwd(res, g):
    tri_id, verts_scr, verts_hom, faces, obj_idx, attrs = res
    g_out, g_depth = g
    g_verts, g_hom = interop.interpolate_bwd_ffi(
        tri_id, verts_scr, faces, obj_idx, attrs, g_out.astype(jnp.float32), g_depth, verts_hom
    )
    return None, g_verts, g_hom, None, None, None


_interpolate_warp.defvjp(_interpolate_fwd, _interpolate_bwd)


def interpolate(
    tri_id: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    attrs: jax.Array,
    verts_hom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Interpolate per-vertex attributes at every covered pixel.

    Args:
      tri_id: (B, H, W) int32 from ``raster.rasterize`` (-1 empty).
      verts_scr: (B, V, 3) float32 (x_px, y_px, z_cam_m), differentiable.
      faces: (O, F, 3) int32; obj_idx (B,) int32.
      attrs: (O, V, C) float32 per-vertex attributes (no gradient).
      verts_hom: (B, V, 3) float32 from ``raster.homogeneous_vertices``, differentiable;
        needed when ``rasterize`` clipped (None: no triangle was clipped).
    Returns:
      out (B, H, W, C) float32 (0 where empty); depth (B, H, W) float32 metres (0 where empty).
    """
    if verts_hom is None:
        verts_hom = jax.lax.stop_gradient(verts_scr)
    return _interpolate_warp(
        tri_id,
        verts_scr,
        verts_hom,
        faces,
        obj_idx,
        jax.lax.stop_gradient(attrs.astype(jnp.float32)),
    )
