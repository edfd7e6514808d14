"""Shading of the visible surface: interpolation + texture + Lambertian light, differentiable.

Per covered pixel, with perspective-correct weights w_k of the visible triangle (see
``interpolate.py``):
  albedo = texture(sum_k w_k uv_k) if the object has a texture else sum_k w_k colour_k
  n = sum_k w_k normal_k (object frame),  cos = <n, l_obj> / |n|
  rgb = albedo * (ambient + diffuse * max(cos, 0))
where l_obj = R^T l_cam is the unit direction towards the light in the object frame. Texture
lookup is bilinear and wraps, at texel (u (Wt - 1), (1 - v) (Ht - 1)) (trimesh's convention).
Empty pixels get the background colour. Also returns the depth (0 where empty).

Gradients flow to the screen vertices (through the weights, the uv and the depth; for
triangles clipped at the near plane, to the homogeneous vertices instead, see
``interpolate.py``) and to l_obj (hence to the rotation); vertex colours, normals, uv, textures
and the background are constants.

``shade`` fuses all of it into one Warp kernel with a hand-written adjoint (``jax.custom_vjp``),
which avoids XLA's slow strided channel slices and gathers on CPU; ``shade_reference`` builds
the same from ``interpolate_reference`` and jax.numpy, as the reference for the tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from renderers import interop
from renderers.interpolate import interpolate_reference
from renderers.mesh import MeshBatch


def sample_texture(textures, texture_hw, obj_idx, uv):
    """Bilinear, wrapping texture lookup (jax.numpy).

    textures (O, Ht, Wt, 3), texture_hw (O, 2) int32, obj_idx (B,), uv (B, H, W, 2) ->
    (B, H, W, 3). Differentiable in uv.
    """
    hw = texture_hw[obj_idx]
    th = hw[:, 0, None, None]
    tw = hw[:, 1, None, None]
    px = jnp.clip(uv[..., 0], -1e4, 1e4) * (tw - 1).astype(jnp.float32)
    py = (1.0 - jnp.clip(uv[..., 1], -1e4, 1e4)) * (th - 1).astype(jnp.float32)
    x0 = jnp.floor(px)
    y0 = jnp.floor(py)
    fx = (px - x0)[..., None]
    fy = (py - y0)[..., None]
    xi0 = jnp.mod(x0.astype(jnp.int32), tw)
    yi0 = jnp.mod(y0.astype(jnp.int32), th)
    xi1 = jnp.mod(xi0 + 1, tw)
    yi1 = jnp.mod(yi0 + 1, th)
    o = jnp.broadcast_to(obj_idx[:, None, None], xi0.shape)
    top = textures[o, yi0, xi0] * (1.0 - fx) + textures[o, yi0, xi1] * fx
    bottom = textures[o, yi1, xi0] * (1.0 - fx) + textures[o, yi1, xi1] * fx
    return top * (1.0 - fy) + bottom * fy


def shade_reference(
    tri_id: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    meshes: MeshBatch,
    light_obj: jax.Array,
    ambient: jax.Array,
    diffuse: jax.Array,
    background: jax.Array,
    verts_hom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Pure-JAX ``shade``; same arguments and results."""
    attrs = [meshes.vertex_colors, meshes.vertex_normals]
    if meshes.textured:
        attrs.append(meshes.uv)
    attr_img, depth = interpolate_reference(
        tri_id, verts_scr, faces, obj_idx, jnp.concatenate(attrs, -1), verts_hom
    )
    albedo = attr_img[..., 0:3]
    if meshes.textured:
        tex = sample_texture(meshes.textures, meshes.texture_hw, obj_idx, attr_img[..., 6:8])
        albedo = jnp.where(meshes.has_texture[obj_idx][:, None, None, None], tex, albedo)
    n = attr_img[..., 3:6]
    inv_len = jax.lax.rsqrt(jnp.maximum(jnp.sum(n * n, -1), 1e-24))
    cos = jnp.sum(n * light_obj[:, None, None, :], -1) * inv_len
    shade = ambient[:, None, None] + diffuse[:, None, None] * jnp.maximum(cos, 0.0)
    bg = jnp.broadcast_to(jax.lax.stop_gradient(background), albedo.shape)
    return jnp.where((tri_id >= 0)[..., None], albedo * shade[..., None], bg), depth


def _mesh_args(meshes: MeshBatch):
    return (
        meshes.vertex_colors,
        meshes.vertex_normals,
        meshes.uv,
        meshes.textures,
        meshes.texture_hw,
        meshes.has_texture.astype(jnp.int32),
    )


@jax.custom_vjp
def _shade_warp(verts_scr, verts_hom, light_obj, tri_id, faces, obj_idx, mesh_args, shading, bg):
    args = (tri_id, verts_scr, faces, obj_idx, mesh_args, light_obj, shading, bg, verts_hom)
    return interop.shade_fwd_ffi(*args)


def _shade_fwd(verts_scr, verts_hom, light_obj, tri_id, faces, obj_idx, mesh_args, shading, bg):
    args = (tri_id, verts_scr, faces, obj_idx, mesh_args, light_obj, shading, bg, verts_hom)
    return interop.shade_fwd_ffi(*args), args


def _shade_bwd(res, g):
    tri_id, verts_scr, faces, obj_idx, mesh_args, light_obj, shading, _, verts_hom = res
    g_rgb, g_depth = g
    g_verts, g_hom, g_light = interop.shade_bwd_ffi(
        tri_id,
        verts_scr,
        faces,
        obj_idx,
        mesh_args,
        light_obj,
        shading,
        g_rgb.astype(jnp.float32),
        g_depth.astype(jnp.float32),
        verts_hom,
    )
    no_grad = jax.tree.map(lambda _: None, mesh_args)
    return g_verts, g_hom, g_light, None, None, None, no_grad, None, None


_shade_warp.defvjp(_shade_fwd, _shade_bwd)


def shade(
    tri_id: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    meshes: MeshBatch,
    light_obj: jax.Array,
    ambient: jax.Array,
    diffuse: jax.Array,
    background: jax.Array,
    verts_hom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Shade every covered pixel (see module docstring).

    Args:
      tri_id: (B, H, W) int32 from ``raster.rasterize``.
      verts_scr: (B, V, 3) float32 (x_px, y_px, z_cam_m), differentiable.
      faces: (O, F, 3) int32 (padding rows zeroed); obj_idx (B,) int32.
      meshes: MeshBatch (colours, normals, uv, textures; no gradient).
      light_obj: (B, 3) float32 unit direction towards the light, object frame, differentiable.
      ambient, diffuse: (B,) float32 shading weights (no gradient).
      background: (Bb, Hb, Wb, 3) float32 with Bb in {1, B}, Hb in {1, H}, Wb in {1, W}
        (broadcast), no gradient.
      verts_hom: (B, V, 3) float32 from ``raster.homogeneous_vertices``, differentiable;
        needed when ``rasterize`` clipped (None: no triangle was clipped).
    Returns:
      rgb (B, H, W, 3) float32, background where empty; depth (B, H, W) float32 metres, 0
      where empty.
    """
    shading = jax.lax.stop_gradient(jnp.stack([ambient, diffuse], -1).astype(jnp.float32))
    mesh_args = jax.lax.stop_gradient(_mesh_args(meshes))
    background = jax.lax.stop_gradient(background.astype(jnp.float32))
    if verts_hom is None:
        verts_hom = jax.lax.stop_gradient(verts_scr)
    return _shade_warp(
        verts_scr,
        verts_hom,
        light_obj.astype(jnp.float32),
        tri_id,
        faces,
        obj_idx,
        mesh_args,
        shading,
        background,
    )
