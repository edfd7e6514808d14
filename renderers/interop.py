"""The one place where Warp kernels become JAX operations (``warp.jax_kernel``, XLA FFI).

Each function here takes and returns jax arrays, runs inside ``jax.jit`` / ``jax.vmap`` on CPU
and CUDA without a host round trip, and is not differentiable by itself (``interpolate.py`` and
``antialias.py`` attach hand-written adjoints with ``jax.custom_vjp``). Notes on the FFI layer:
  * outputs of a call are uninitialised memory, so buffers that kernels accumulate into
    (z-buffer, triangle ids, gradients) are passed in through ``in_out_argnames``;
  * under ``vmap`` every input is broadcast along the vmapped axes, which are folded into the
    leading axis (see ``kernels.py`` for how the kernels index meshes then);
  * scalars must be static Python values: the unbatched crop and object counts.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import warp as wp
from jax.sharding import PartitionSpec

from renderers import kernels

# Warp's INFO lines (its init banner, a line per module load) would open every command; its
# warnings still show. Not this one, printed by its C library with no setting to turn it off:
# "Could not find or load the NVIDIA CUDA driver" on a machine without one.
if wp.config.log_level == wp.LOG_INFO:  # Warp's default: a level the user chose stays
    wp.config.log_level = wp.LOG_WARNING

_FAR = 3.0e38  # initial z-buffer value
NO_CLIP = float("-inf")  # near plane that turns clipping off (see kernels.py)
B, O = True, False  # `_per_shard`: an argument per crop (leads with B) or per object


@functools.cache
def _ffi(name: str, num_outputs: int, in_out: tuple[str, ...] = ()):
    return wp.jax_kernel(
        getattr(kernels, name), num_outputs=num_outputs, in_out_argnames=list(in_out) or None
    )


def _by_platform(fn, args: tuple, batched: tuple[bool, ...]):
    """fn(*args, cpu=bool) on each device's crops (`_per_shard`). Warp runs CPU kernels on one
    thread, so there each thread loops over a whole row / mesh (no index unravelling per pixel,
    no atomics needed); on CUDA one thread per pixel / triangle."""

    def call(*a):
        return jax.lax.platform_dependent(
            *a,
            cpu=lambda *b: _as_tuple(fn(*b, cpu=True)),
            default=lambda *b: _as_tuple(fn(*b, cpu=False)),
        )

    return _per_shard(call, args, batched)


def _per_shard(fn, args: tuple, batched: tuple[bool, ...]):
    """fn(*args), run by each device on its slice of the crop axis B under a mesh.

    XLA cannot split a custom call, so under a mesh (`jax.set_mesh`, as `jaxpose.train` sets
    it) it would gather every batched input onto every device and render the whole batch there
    (and on CPU, whose collectives hold a pool thread each, those gathers deadlocked the step).
    Rendering is independent per crop, so each device renders its own: `batched[i]` says that
    args[i] (an array or a tuple of arrays) leads with B, the others (meshes per object) are
    replicated; every output leads with B. No mesh, one device, or B not a multiple of the
    mesh size: a plain call (also inside a `shard_map` over the mesh: its axes are manual).
    """
    mesh = jax.sharding.get_abstract_mesh()
    manual = set(getattr(mesh, "manual_axes", ()))
    axes = () if mesh.empty else tuple(a for a in mesh.axis_names if a not in manual)
    size = int(np.prod([mesh.shape[a] for a in axes]))
    if size == 1:
        return fn(*args)
    num_b = next(a for a, b in zip(args, batched, strict=True) if b).shape[0]
    if num_b % size:
        return fn(*args)
    crops = PartitionSpec(axes)
    in_specs = tuple(crops if b else PartitionSpec() for b in batched)
    return jax.shard_map(
        fn, in_specs=in_specs, out_specs=crops, axis_names=set(axes), check_vma=False
    )(*args)


def _as_tuple(x):
    return tuple(x) if isinstance(x, (list, tuple)) else (x,)


def _pixel_launch(shape_bhw, cpu: bool):
    num_b, height, width = shape_bhw
    chunk = width if cpu else 1
    return chunk, (num_b, height, -(-width // chunk))


def rasterize_ffi(
    verts: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    cull: jax.Array,
    num_objects: int,
    height: int,
    width: int,
    hom: jax.Array | None = None,
    near: float = NO_CLIP,
) -> tuple[jax.Array, jax.Array]:
    """verts (B, V, 3) float32, faces (O, F, 3) int32, obj_idx (B,) int32, cull (B,) float32 ->
    (tri_id (B, H, W) int32 with -1 empty, zbuf (B, H, W) float32 with 3e38 empty). hom
    (B, V, 3) float32 and near (metres) clip at the near plane; without them, no clipping."""
    hom = verts if hom is None else hom

    def run(verts, hom, faces, obj_idx, cull, cpu):
        num_b, num_f = verts.shape[0], faces.shape[1]
        zbuf = jnp.full((num_b, height, width), _FAR, jnp.float32)
        tri = jnp.full((num_b, height, width), -1, jnp.int32)
        call = _ffi("rasterize", 2, ("zbuf", "tri_id"))
        common = (verts, hom, faces, obj_idx, cull, float(near), num_b, num_objects)
        if cpu:
            return call(*common, num_f, kernels.MODE_SERIAL, zbuf, tri, launch_dims=(num_b, 1))
        for mode in (kernels.MODE_DEPTH, kernels.MODE_ID):
            zbuf, tri = call(*common, 1, mode, zbuf, tri, launch_dims=(num_b, num_f))
        return zbuf, tri

    zbuf, tri = _by_platform(run, (verts, hom, faces, obj_idx, cull), (B, B, O, B, B))
    return tri, zbuf


def interpolate_fwd_ffi(tri_id, verts, faces, obj_idx, attrs, hom=None):
    """-> (out (B, H, W, C), depth (B, H, W)); attrs (O, V, C) float32; hom (B, V, 3) is read
    for clipped triangles only (None: there are none)."""
    hom = verts if hom is None else hom

    def run(tri_id, verts, hom, faces, obj_idx, attrs, cpu):
        chunk, launch = _pixel_launch(tri_id.shape, cpu)
        return _ffi("interpolate_fwd", 2)(
            tri_id, verts, hom, faces, obj_idx, attrs, tri_id.shape[0], attrs.shape[0], chunk,
            launch_dims=launch,
            output_dims={"out": (*tri_id.shape, attrs.shape[2]), "depth": tri_id.shape},
        )  # fmt: skip

    args = (tri_id, verts, hom, faces, obj_idx, attrs)
    out, depth = _by_platform(run, args, (B, B, B, O, B, O))
    return out, depth


def interpolate_bwd_ffi(tri_id, verts, faces, obj_idx, attrs, g_out, g_depth, hom=None):
    """-> (g_verts (B, V, 3), g_hom (B, V, 3))."""
    hom = verts if hom is None else hom

    def run(tri_id, verts, hom, faces, obj_idx, attrs, g_out, g_depth, cpu):
        chunk, launch = _pixel_launch(tri_id.shape, cpu)
        g_verts = jnp.zeros(verts.shape, jnp.float32)
        g_hom = jnp.zeros(verts.shape, jnp.float32)
        return _ffi("interpolate_bwd", 2, ("g_verts", "g_hom"))(
            tri_id, verts, hom, faces, obj_idx, attrs, g_out, g_depth, tri_id.shape[0],
            attrs.shape[0], chunk, g_verts, g_hom,
            launch_dims=launch,
        )  # fmt: skip

    args = (tri_id, verts, hom, faces, obj_idx, attrs, g_out, g_depth)
    g_verts, g_hom = _by_platform(run, args, (B, B, B, O, B, O, B, B))
    return g_verts, g_hom


def shade_fwd_ffi(tri_id, verts, faces, obj_idx, mesh_args, light, shading, background, hom=None):
    """-> (rgb (B, H, W, 3), depth (B, H, W)); mesh_args = (colors, normals, uvs, textures,
    tex_hw, has_tex); see kernels.shade_fwd for the layouts; hom as in interpolate_fwd_ffi."""
    bg_per_crop = int(background.shape[0] > 1)
    hom = verts if hom is None else hom

    def run(tri_id, verts, hom, faces, obj_idx, mesh_args, light, shading, background, cpu):
        chunk, launch = _pixel_launch(tri_id.shape, cpu)
        return _ffi("shade_fwd", 2)(
            tri_id, verts, hom, faces, obj_idx, *mesh_args, light, shading, background,
            tri_id.shape[0], mesh_args[0].shape[0], bg_per_crop, chunk,
            launch_dims=launch,
            output_dims={"out": tri_id.shape, "depth": tri_id.shape},
        )  # fmt: skip

    args = (tri_id, verts, hom, faces, obj_idx, mesh_args, light, shading, background)
    rgb, depth = _by_platform(run, args, (B, B, B, O, B, O, B, B, bool(bg_per_crop)))
    return rgb, depth


def shade_bwd_ffi(
    tri_id, verts, faces, obj_idx, mesh_args, light, shading, g_rgb, g_depth, hom=None
):
    """-> (g_verts (B, V, 3), g_hom (B, V, 3), g_light (B, 3))."""
    hom = verts if hom is None else hom

    def run(tri_id, verts, hom, faces, obj_idx, mesh_args, light, shading, g_rgb, g_depth, cpu):
        chunk, launch = _pixel_launch(tri_id.shape, cpu)
        g_verts = jnp.zeros(verts.shape, jnp.float32)
        g_hom = jnp.zeros(verts.shape, jnp.float32)
        g_verts, g_hom, g_light = _ffi("shade_bwd", 3, ("g_verts", "g_hom"))(
            tri_id, verts, hom, faces, obj_idx, *mesh_args, light, shading, g_rgb, g_depth,
            tri_id.shape[0], mesh_args[0].shape[0], chunk, g_verts, g_hom,
            launch_dims=launch,
            output_dims={"g_light": launch},
        )  # fmt: skip
        return g_verts, g_hom, jnp.sum(g_light, axis=(1, 2))

    args = (tri_id, verts, hom, faces, obj_idx, mesh_args, light, shading, g_rgb, g_depth)
    g_verts, g_hom, g_light = _by_platform(run, args, (B, B, B, O, B, O, B, B, B, B))
    return g_verts, g_hom, g_light


def silhouette_pairs_ffi(
    tri_id, zbuf, verts, faces, neighbors, opposite, obj_idx, hom=None, near=NO_CLIP
):
    """-> (pair_t (B, H, W, 2) float32, pair_edge (B, H, W, 2, 3) int32); see kernels.py. hom
    and near as in rasterize_ffi (the same values)."""
    hom = verts if hom is None else hom

    def run(tri_id, zbuf, verts, hom, faces, neighbors, opposite, obj_idx, cpu):
        chunk, launch = _pixel_launch(tri_id.shape, cpu)
        return _ffi("silhouette_pairs", 2)(
            tri_id, zbuf, verts, hom, float(near), faces, neighbors, opposite, obj_idx,
            tri_id.shape[0], faces.shape[0], chunk,
            launch_dims=launch,
            output_dims={"pair_t": (*tri_id.shape, 2), "pair_edge": (*tri_id.shape, 2)},
        )  # fmt: skip

    args = (tri_id, zbuf, verts, hom, faces, neighbors, opposite, obj_idx)
    pair_t, pair_edge = _by_platform(run, args, (B, B, B, B, O, O, O, B))
    return pair_t, pair_edge


def antialias_fwd_ffi(color, cov, pair_t, pair_edge):
    """color (B, H, W, 3), cov (B, H, W) -> both blended."""

    def run(color, cov, pair_t, pair_edge, cpu):
        chunk, launch = _pixel_launch(cov.shape, cpu)
        return _ffi("antialias_fwd", 2)(
            color, cov, pair_t, pair_edge, chunk,
            launch_dims=launch,
            output_dims={"out_color": cov.shape, "out_cov": cov.shape},
        )  # fmt: skip

    out_color, out_cov = _by_platform(run, (color, cov, pair_t, pair_edge), (B,) * 4)
    return out_color, out_cov


def antialias_bwd_ffi(color, cov, pair_t, pair_edge, verts, g_color, g_cov, hom=None):
    """-> (g_verts (B, V, 3), g_hom (B, V, 3), g_color (B, H, W, 3), g_cov (B, H, W))."""
    hom = verts if hom is None else hom

    def run(color, cov, pair_t, pair_edge, verts, hom, g_color, g_cov, cpu):
        chunk, launch = _pixel_launch(cov.shape, cpu)
        g_verts = jnp.zeros(verts.shape, jnp.float32)
        g_hom = jnp.zeros(verts.shape, jnp.float32)
        return _ffi("antialias_bwd", 4, ("g_verts", "g_hom"))(
            color, cov, pair_t, pair_edge, verts, hom, g_color, g_cov, chunk, g_verts, g_hom,
            launch_dims=launch,
            output_dims={"g_color": cov.shape, "g_cov": cov.shape},
        )  # fmt: skip

    args = (color, cov, pair_t, pair_edge, verts, hom, g_color, g_cov)
    g_verts, g_hom, g_color, g_cov = _by_platform(run, args, (B,) * 8)
    return g_verts, g_hom, g_color, g_cov
