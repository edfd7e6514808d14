"""Renderer throughput: crops per second for `renderers.render`, forward and forward + backward.

    python bench/render.py                       # CPU: B = 1, 8, 64; GPU adds B = 256
    python bench/render.py --batches 1 8 --repeats 5 --size 256

Meshes: tori with ~10k and ~1k triangles (smooth vertex colours), about 200 px across in a
256 x 256 crop, random poses. Forward = jit(render).rgb; forward + backward = jit(grad) of a
photometric loss w.r.t. (R, t). Compile time (first call) is reported apart from the steady
state (median over --repeats calls). On CPU the process CPU time per crop is reported too: on
a machine shared with other jobs it is a better estimate of the unloaded wall time (all the
Warp kernels run on one thread). A per-stage breakdown (B = 8, 10k mesh) says where the time
goes. Prints a table and writes JSON to bench/results/render_<backend>.json (cpu, gpu).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import renderers  # noqa: E402
from bench.common import device_name, time_calls  # noqa: E402
from renderers import antialias as aa_mod  # noqa: E402
from renderers import interop  # noqa: E402
from renderers import shade as shade_mod  # noqa: E402
from renderers.raster import backface_cull_sign, project_vertices, rasterize  # noqa: E402


def torus(num_faces: int) -> renderers.Mesh:
    minor = max(int(round(np.sqrt(num_faces / 8))), 3)
    major = max(int(round(num_faces / (2 * minor))), 3)
    tm = trimesh.creation.torus(0.04, 0.015, major_sections=major, minor_sections=minor)
    v = tm.vertices
    col = 0.5 + 0.4 * np.sin(v * np.array([90.0, 110.0, 130.0]) + np.array([0.0, 1.0, 2.0]))
    tm.visual = trimesh.visual.ColorVisuals(
        tm, vertex_colors=np.concatenate([col * 255, np.full((len(v), 1), 255)], 1).astype(np.uint8)
    )
    return renderers.mesh_from_trimesh(tm)


def poses(batch: int, size: int, seed: int = 0):
    """Random rotations; the 0.11 m torus spans ~0.8 of the crop."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(batch, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    t = np.stack([rng.uniform(-0.005, 0.005, batch), rng.uniform(-0.005, 0.005, batch)], 1)
    t = np.concatenate([t, np.full((batch, 1), 0.5)], 1)
    f = 0.8 * size * 0.5 / 0.11
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    K = np.tile(K[None], (batch, 1, 1))
    return tuple(jnp.asarray(a, jnp.float32) for a in (R, t, K))


def measure(fn, args, repeats: int) -> dict:
    compile_s = float(time_calls(fn, args, 1).wall_s[0])  # the first call compiles
    timings = time_calls(fn, args, repeats)
    return {
        "compile_s": compile_s,
        "wall_s": float(np.median(timings.wall_s)),
        "cpu_s": float(np.median(timings.cpu_s)),
    }


def bench_render(mesh, batch: int, size: int, repeats: int) -> dict:
    meshes = renderers.stack_meshes([mesh], num_points=16)
    obj = jnp.zeros(batch, jnp.int32)
    R, t, K = poses(batch, size)
    target = renderers.render(meshes, obj, R, t + 0.002, K, height=size, width=size).rgb

    @jax.jit
    def forward(R, t):
        return renderers.render(meshes, obj, R, t, K, height=size, width=size).rgb

    @jax.jit
    def forward_backward(R, t):
        def loss(R, t):
            rgb = renderers.render(meshes, obj, R, t, K, height=size, width=size).rgb
            return jnp.sum((rgb - target) ** 2)

        return jax.grad(loss, argnums=(0, 1))(R, t)

    out = renderers.render(meshes, obj, R, t, K, height=size, width=size)
    res = {
        "faces": int(len(mesh.faces)),
        "batch": batch,
        "coverage": float(jnp.mean(out.tri_id >= 0)),
        "forward": measure(forward, (R, t), repeats),
        "forward_backward": measure(forward_backward, (R, t), repeats),
    }
    for key in ("forward", "forward_backward"):
        m = res[key]
        m["ms_per_crop"] = 1e3 * m["wall_s"] / batch
        m["crops_per_s"] = batch / m["wall_s"]
        m["cpu_ms_per_crop"] = 1e3 * m["cpu_s"] / batch
    return res


def bench_stages(mesh, batch: int, size: int, repeats: int) -> dict:
    """Each op of the forward pass and the adjoint kernels, jitted alone, ms per crop."""
    meshes = renderers.stack_meshes([mesh], num_points=16)
    obj = jnp.zeros(batch, jnp.int32)
    R, t, K = poses(batch, size)
    faces = meshes.faces
    verts = project_vertices(meshes.vertices[obj], R, t, K)
    tri, zbuf = rasterize(verts, faces, obj, 1, size, size)
    light = jnp.tile(jnp.array([[0.0, 0.0, -1.0]]), (batch, 1))
    amb = jnp.full((batch,), 0.4)
    dif = jnp.full((batch,), 0.6)
    bg = jnp.zeros((1, 1, 1, 3))
    rgb, _ = shade_mod.shade(tri, verts, faces, obj, meshes, light, amb, dif, bg)
    cov = (tri >= 0).astype(jnp.float32)
    nbr, opp = meshes.face_neighbors, meshes.face_opposite
    pair_t, pair_edge = interop.silhouette_pairs_ffi(tri, zbuf, verts, faces, nbr, opp, obj)
    mesh_args = shade_mod._mesh_args(meshes)
    shading = jnp.stack([amb, dif], -1)
    ones3, ones1 = jnp.ones_like(rgb), jnp.ones_like(cov)
    cull = backface_cull_sign(meshes.closed[obj], K)
    stages = {
        "project": (lambda R, t: project_vertices(meshes.vertices[obj], R, t, K), (R, t)),
        "rasterize": (lambda v: rasterize(v, faces, obj, 1, size, size, cull), (verts,)),
        "rasterize (no culling)": (lambda v: rasterize(v, faces, obj, 1, size, size), (verts,)),
        "shade": (
            lambda v: shade_mod.shade(tri, v, faces, obj, meshes, light, amb, dif, bg),
            (verts,),
        ),
        "silhouette_pairs": (
            lambda v: interop.silhouette_pairs_ffi(tri, zbuf, v, faces, nbr, opp, obj),
            (verts,),
        ),
        "blend": (lambda c: interop.antialias_fwd_ffi(c, cov, pair_t, pair_edge), (rgb,)),
        "shade_adjoint": (
            lambda v: interop.shade_bwd_ffi(
                tri, v, faces, obj, mesh_args, light, shading, ones3, ones1
            ),
            (verts,),
        ),
        "blend_adjoint": (
            lambda c: interop.antialias_bwd_ffi(c, cov, pair_t, pair_edge, verts, ones3, ones1),
            (rgb,),
        ),
        "antialias (jax reference)": (
            lambda c: aa_mod.antialias_reference(c, cov, tri, zbuf, verts, faces, nbr, opp, obj),
            (rgb,),
        ),
    }
    res = {}
    for name, (fn, args) in stages.items():
        m = measure(jax.jit(fn), args, repeats)
        res[name] = {
            "ms_per_crop": 1e3 * m["wall_s"] / batch,
            "cpu_ms_per_crop": 1e3 * m["cpu_s"] / batch,
        }
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--faces", type=int, nargs="+", default=[10000, 1000])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--no-stages", action="store_true")
    parser.add_argument("--out", type=str, default=None)
    args = parser.parse_args()
    backend = jax.default_backend()
    batches = args.batches or ([1, 8, 64] if backend == "cpu" else [1, 8, 64, 256])
    meshes = {n: torus(n) for n in args.faces}
    rows = []
    for mesh in meshes.values():
        for b in batches:
            r = bench_render(mesh, b, args.size, args.repeats)
            rows.append(r)
            f, fb = r["forward"], r["forward_backward"]
            print(
                f"faces {r['faces']:6d} B {b:4d} | fwd {f['crops_per_s']:9.1f} crops/s "
                f"{f['ms_per_crop']:8.3f} ms/crop (cpu {f['cpu_ms_per_crop']:7.3f}) "
                f"compile {f['compile_s']:5.1f} s | fwd+bwd {fb['crops_per_s']:9.1f} crops/s "
                f"{fb['ms_per_crop']:8.3f} ms/crop (cpu {fb['cpu_ms_per_crop']:7.3f}) "
                f"compile {fb['compile_s']:5.1f} s | coverage {r['coverage']:.2f}",
                flush=True,
            )
    stages = {}
    if not args.no_stages:
        n_big = max(meshes)
        stages = bench_stages(meshes[n_big], 8, args.size, args.repeats)
        print(f"stages (faces {len(meshes[n_big].faces)}, B 8), ms per crop:")
        for name, m in stages.items():
            print(f"  {name:28s} {m['ms_per_crop']:8.3f}   (cpu {m['cpu_ms_per_crop']:.3f})")
    result = {
        "device": device_name("cores"),
        "backend": backend,
        "jax": jax.__version__,
        "warp": wp.config.version,
        "size": args.size,
        "load_average": os.getloadavg(),
        "results": rows,
        "stages_b8": stages,
    }
    out = Path(args.out or Path(__file__).parent / "results" / f"render_{backend}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
