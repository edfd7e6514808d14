"""Vertex projection (JAX, differentiable) and rasterisation (Warp, discrete).

``project_vertices`` maps object-frame vertices to screen space and ``homogeneous_vertices`` to
(u, v, z_cam) = ((K x_cam)[:2], z_cam); ``rasterize`` turns them into per-pixel triangle ids
and a z-buffer. Rasterisation is a step function of the pose, so it carries no gradient: its
inputs are wrapped in ``stop_gradient`` and all pose gradients come from ``interpolate``,
``shade`` and ``antialias``.

Near plane (camera-space plane z_cam = ``near_m``). Vertices nearer than it (or non-finite) are
invalid in screen space (0, 0, -1). A triangle with invalid vertices that are all finite and
nearer than the plane, and at least one vertex beyond it, is clipped: cut in camera space at
the plane into one triangle (one vertex beyond) or a quad of two (two beyond), and rasterised
under its own id, so tri_id and depth are those of the part beyond the plane, as a ray caster
that ignores hits nearer than near_m sees them. Triangles wholly nearer, or touching a
non-finite vertex, are skipped. Triangles with every vertex beyond the plane take the
unclipped path unchanged.

A closed mesh crossing the plane shows its inside through the cut, so ``render`` culls back
faces only in crops with no vertex nearer than the plane (then the camera is outside the mesh:
a closed surface around it would have points behind it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from renderers import interop


def _camera(vertices_obj, R, t, K):
    """(x_cam, K x_cam), each (B, V, 3)."""
    x_cam = jnp.einsum("bij,bvj->bvi", R, vertices_obj) + t[:, None, :]
    return x_cam, jnp.einsum("bij,bvj->bvi", K, x_cam)


def project_vertices(
    vertices_obj: jax.Array, R: jax.Array, t: jax.Array, K: jax.Array, near_m: float = 0.01
) -> jax.Array:
    """Object-frame vertices to screen space.

    Args:
      vertices_obj: (B, V, 3) float32 metres; R (B, 3, 3), t (B, 3) metres (T_cam_obj);
        K (B, 3, 3) pixels.
      near_m: near plane, metres.
    Returns:
      (B, V, 3) float32 (x_px, y_px, z_cam_m); invalid vertices are (0, 0, -1). Finite values
      and finite gradients everywhere.
    """
    x_cam, uvw = _camera(vertices_obj, R, t, K)
    z = x_cam[..., 2]
    valid = (z >= near_m) & jnp.all(jnp.isfinite(uvw), axis=-1) & (uvw[..., 2] > 0.0)
    w_safe = jnp.where(valid, uvw[..., 2], 1.0)
    x = jnp.where(valid, uvw[..., 0] / w_safe, 0.0)
    y = jnp.where(valid, uvw[..., 1] / w_safe, 0.0)
    # Screen coordinates far outside any crop only waste raster work and lose float precision.
    x = jnp.clip(x, -1e6, 1e6)
    y = jnp.clip(y, -1e6, 1e6)
    return jnp.stack([x, y, jnp.where(valid, z, -1.0)], axis=-1)


def homogeneous_vertices(
    vertices_obj: jax.Array, R: jax.Array, t: jax.Array, K: jax.Array, near_m: float = 0.01
) -> jax.Array:
    """Object-frame vertices to homogeneous screen coordinates, for clipping.

    Args: as ``project_vertices``.
    Returns:
      (B, V, 3) float32 (u, v, z_cam_m) with (u, v) = (K x_cam)[:2], so x_px = u / z_cam for a
      vertex beyond the plane (K's last row is (0, 0, 1), as every perspective interpolation
      here assumes); finite, differentiable. Non-finite vertices are (0, 0, near_m): never
      nearer than the plane, so triangles touching them are skipped, not clipped.
    """
    x_cam, uvw = _camera(vertices_obj, R, t, K)
    hom = jnp.concatenate([uvw[..., :2], x_cam[..., 2:]], axis=-1)
    finite = jnp.all(jnp.isfinite(hom), axis=-1, keepdims=True)
    marker = jnp.array([0.0, 0.0, near_m], jnp.float32)
    return jnp.where(finite, hom, jnp.broadcast_to(marker, hom.shape))


def rasterize(
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    num_objects: int,
    height: int,
    width: int,
    cull: jax.Array | None = None,
    verts_hom: jax.Array | None = None,
    near_m: float = 0.01,
) -> tuple[jax.Array, jax.Array]:
    """Visible triangle and z-buffer per pixel.

    Args:
      verts_scr: (B, V, 3) float32 from ``project_vertices``.
      faces: (O, F, 3) int32; rows (0, 0, 0) are padding.
      obj_idx: (B,) int32 object of each crop.
      cull: (B,) float32 or None: skip triangles whose screen-space signed area (cross product
        of the edges in pixel coordinates) has this sign; ``backface_cull_sign`` gives the
        value that removes the back faces of closed meshes. 0 / None keeps every triangle.
      verts_hom: (B, V, 3) float32 from ``homogeneous_vertices`` with the same near_m:
        triangles crossing the near plane are clipped (module docstring). None: they are
        skipped (no clipping; near_m unused).
    Returns:
      tri_id (B, H, W) int32, index into ``faces[obj_idx[b]]``, -1 where empty;
      zbuf (B, H, W) float32 metres of the nearest surface, 3e38 where empty.
    """
    verts_scr = jax.lax.stop_gradient(verts_scr)
    if cull is None:
        cull = jnp.zeros(verts_scr.shape[0], jnp.float32)
    cull = jax.lax.stop_gradient(cull.astype(jnp.float32))
    near = interop.NO_CLIP
    if verts_hom is not None:
        verts_hom, near = jax.lax.stop_gradient(verts_hom), near_m
    return interop.rasterize_ffi(
        verts_scr, faces, obj_idx, cull, num_objects, height, width, verts_hom, near
    )


def backface_cull_sign(
    closed: jax.Array, K: jax.Array, verts_hom: jax.Array | None = None, near_m: float = 0.01
) -> jax.Array:
    """(B,) cull sign for ``rasterize``: closed (B,) bool (outward-oriented closed mesh, see
    ``MeshBatch.closed``), K (B, 3, 3). A triangle whose outward normal points away from the
    camera projects with positive signed area when fx * fy > 0 (x right, y down). With
    verts_hom (B, V, 3) (``homogeneous_vertices``), crops with a vertex nearer than near_m
    are not culled: the near plane may cut the mesh open (module docstring). Padding
    vertices (the object origin) count too, which can only keep culling off needlessly."""
    if verts_hom is not None:
        closed = closed & ~jnp.any(verts_hom[..., 2] < near_m, axis=-1)
    return jnp.where(closed, jnp.sign(K[:, 0, 0] * K[:, 1, 1]), 0.0).astype(jnp.float32)
