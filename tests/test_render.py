"""renderers.render: raster vs trimesh ray casting (also clipped at the near plane), Warp
kernels vs the jax.numpy references (values and gradients), gradients vs central finite
differences (also inside triangles clipped at the near plane, and none at the clip edge),
clipping inert beyond the near plane, pose fitting, jit / vmap, robustness (near plane,
off-crop, degenerate triangles, NaN poses), input checks.

The first test in a fresh environment compiles the Warp module (~10 s, cached in ~/.cache/warp).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import trimesh
from conftest import all_finite

from renderers import Mesh, mesh_from_trimesh, render, stack_meshes
from renderers.antialias import antialias
from renderers.interpolate import interpolate, interpolate_reference
from renderers.raster import backface_cull_sign, project_vertices, rasterize
from renderers.shade import shade


def _smooth_colors(tm: trimesh.Trimesh, freq: float = 60.0) -> trimesh.Trimesh:
    v = tm.vertices
    col = 0.5 + 0.35 * np.sin(freq * v * np.array([1.0, 1.2, 1.4]) + np.array([1.0, 2.0, 3.0]))
    rgba = np.concatenate([col * 255, np.full((len(v), 1), 255)], 1).astype(np.uint8)
    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=rgba)
    return tm


def _ellipsoid(subdiv: int = 3) -> trimesh.Trimesh:
    tm = trimesh.creation.icosphere(subdiv, radius=1.0)
    tm.vertices *= np.array([0.05, 0.03, 0.04])
    return _smooth_colors(tm)


def _torus_knot(n_seg: int = 64, n_ring: int = 6) -> trimesh.Trimesh:
    """Closed, outward-oriented tube of radius 12 mm around a (2, 3) torus knot 0.15 m across."""
    s = np.linspace(0.0, 2.0 * np.pi, n_seg, endpoint=False)
    ring = np.stack([np.cos(2 * s), np.sin(2 * s), np.zeros_like(s)], -1)
    curve = 0.05 * (1.0 + 0.4 * np.cos(3 * s))[:, None] * ring
    curve[:, 2] = 0.02 * np.sin(3 * s)
    tangent = np.roll(curve, -1, 0) - np.roll(curve, 1, 0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = curve - 0.05 * ring
    normal -= np.sum(normal * tangent, 1, keepdims=True) * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    a = np.linspace(0.0, 2.0 * np.pi, n_ring, endpoint=False)[None, :, None]
    offset = np.cos(a) * normal[:, None] + np.sin(a) * np.cross(tangent, normal)[:, None]
    i, j = np.meshgrid(np.arange(n_seg), np.arange(n_ring), indexing="ij")
    i1, j1 = (i + 1) % n_seg, (j + 1) % n_ring
    quad = [(k * n_ring + m).ravel() for k, m in ((i, j), (i1, j), (i1, j1), (i, j1))]
    faces = np.concatenate([np.stack(quad[:3], 1), np.stack([quad[0], quad[2], quad[3]], 1)])
    tm = trimesh.Trimesh((curve[:, None] + 0.012 * offset).reshape(-1, 3), faces, process=False)
    if tm.volume < 0:
        tm.invert()
    return _smooth_colors(tm)


def _extruded_letter(cell: float = 0.02, height: float = 0.015) -> trimesh.Trimesh:
    """A closed letter E, 8 x 10 cm of 2 cm cells, 15 mm thick (few, large triangles)."""
    rows = ["####", "#...", "###.", "#...", "####"]
    cols = len(rows[0]) + 1
    faces = []
    for r, line in enumerate(rows):
        for c in (c for c, ch in enumerate(line) if ch == "#"):
            v = r * cols + c  # cell corners v, v + 1, v + cols + 1, v + cols
            faces += [[v, v + 1, v + cols + 1], [v, v + cols + 1, v + cols]]
    gy, gx = np.mgrid[0 : len(rows) + 1, 0:cols]
    grid = np.stack([gx.ravel(), -gy.ravel()], 1) * cell
    used, faces = np.unique(np.array(faces), return_inverse=True)
    tm = trimesh.creation.extrude_triangulation(
        grid[used] - grid[used].mean(0), faces.reshape(-1, 3), height
    )
    tm.vertices[:, 2] -= height / 2
    return _smooth_colors(tm)


def _intrinsics(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], np.float32)


def _rotvec_np(w) -> np.ndarray:
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _rotvec(w: jax.Array) -> jax.Array:
    """Rodrigues, differentiable (also at w = 0)."""
    th2 = jnp.sum(w * w)
    th = jnp.sqrt(th2 + 1e-30)
    small = th2 < 1e-12
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    kx = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return jnp.eye(3) + a * kx + b * (kx @ kx)


class _AllTree:
    """Stand-in for trimesh's rtree index (rtree is not installed): box test in numpy."""

    def __init__(self, triangles):
        self.lo = triangles.min(axis=1)
        self.hi = triangles.max(axis=1)
        self.bounds = np.concatenate([self.lo.min(0), self.hi.max(0)])

    def intersection(self, box):
        box = np.asarray(box)
        ok = np.all((self.hi >= box[:3]) & (self.lo <= box[3:]), axis=1)
        return np.nonzero(ok)[0]


def _ray_cast(tm, R, t, K, height, width, near_m=0.0):
    """Nearest hit per pixel centre with trimesh's ray-triangle test, ignoring hits with
    z_cam < near_m (a ray caster clipped at the near plane): (hit (H, W), z (H, W))."""
    tri = (tm.vertices @ R.T + t)[tm.faces]
    ys, xs = np.mgrid[0:height, 0:width]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1).astype(np.float64)
    dirs = pix @ np.linalg.inv(K.astype(np.float64)).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.zeros_like(dirs)
    _, ray, loc = trimesh.ray.ray_triangle.ray_triangle_id(
        tri, origins, dirs, tree=_AllTree(tri), multiple_hits=True
    )
    keep = loc[:, 2] >= near_m
    z = np.full(len(dirs), np.inf)
    np.minimum.at(z, ray[keep], loc[keep, 2])
    z = z.reshape(height, width)
    return np.isfinite(z), np.where(np.isfinite(z), z, 0.0)


def _batch(*tms):
    return stack_meshes([mesh_from_trimesh(tm) for tm in tms], num_points=16)


@functools.cache
def _jit_render(**kw):
    return jax.jit(functools.partial(render, **kw))


def test_depth_and_mask_match_ray_casting():
    shapes = [
        trimesh.creation.icosphere(2, radius=0.04),
        trimesh.creation.box((0.05, 0.03, 0.07)),
        trimesh.creation.cylinder(0.02, 0.08, sections=20),
        trimesh.creation.torus(0.03, 0.012, major_sections=24, minor_sections=12),
    ]
    meshes = _batch(*shapes)
    height, width = 48, 64
    K = _intrinsics(150.0, 30.5, 22.0)
    rng = np.random.default_rng(0)
    cases = []
    for o, tm in enumerate(shapes):
        for _ in range(2):
            R = _rotvec_np(rng.normal(size=3))
            t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.3])
            cases.append((o, tm, R, t))
    n = len(cases)
    out = _jit_render(height=height, width=width)(
        meshes,
        jnp.array([c[0] for c in cases], jnp.int32),
        jnp.array(np.stack([c[2] for c in cases]), jnp.float32),
        jnp.array(np.stack([c[3] for c in cases]), jnp.float32),
        jnp.array(np.tile(K, (n, 1, 1))),
    )
    for b, (_, tm, R, t) in enumerate(cases):
        hit, z = _ray_cast(tm, R, t, K, height, width)
        mask = np.asarray(out.tri_id[b]) >= 0
        iou = (mask & hit).sum() / (mask | hit).sum()
        assert iou >= 0.99, (b, iou)
        both = mask & hit
        err = np.abs(np.asarray(out.depth[b])[both] - z[both])
        assert np.median(err) < 1e-5, (b, np.median(err))
        assert np.all(np.asarray(out.depth[b])[~mask] == 0.0)
        # the soft mask keeps the covered area (antialiasing moves coverage, does not add it)
        assert abs(float(out.mask[b].sum()) - hit.sum()) < 0.03 * hit.sum() + 3


def test_near_plane_clipping_matches_ray_casting():
    """Objects crossing the near plane are clipped there, as a ray caster that ignores hits
    nearer than near_m sees them. Skipping those triangles instead (before clipping) gave
    mask IoU 0.69 (torus knot), 0.42 (letter) and 0.00 (plate) here; clipping gives 1.00."""
    plate = _smooth_colors(trimesh.creation.box((0.12, 0.09, 0.002)))
    tms = [_torus_knot(), _extruded_letter(), plate]
    R = np.stack([_rotvec_np(w) for w in ([1.0, 0.3, 0.0], [0.9, -0.4, 0.2], [1.1, 0.0, 0.3])])
    t = np.array([[0.0, 0.01, 0.08], [0.005, 0.0, 0.075], [0.0, 0.0, 0.07]])
    K = np.tile(_intrinsics(40.0, 31.5, 23.5), (3, 1, 1))
    kw = dict(height=48, width=64, near_m=0.05)
    out = _jit_render(**kw)(
        _batch(*tms),
        jnp.arange(3, dtype=jnp.int32),
        jnp.asarray(R, jnp.float32),
        jnp.asarray(t, jnp.float32),
        jnp.asarray(K),
    )
    for b, tm in enumerate(tms):
        z_cam = tm.vertices @ R[b, 2] + t[b, 2]
        assert z_cam.min() < kw["near_m"] < z_cam.max()
        hit, z = _ray_cast(tm, R[b], t[b], K[b], kw["height"], kw["width"], kw["near_m"])
        mask = np.asarray(out.tri_id[b]) >= 0
        iou = (mask & hit).sum() / (mask | hit).sum()
        assert iou >= 0.99, (b, iou)
        both = mask & hit
        err = np.abs(np.asarray(out.depth[b])[both] - z[both])
        assert np.median(err) < 1e-6 and err.max() < 1e-5, (b, err.max())
        assert np.asarray(out.depth[b])[mask].min() >= kw["near_m"] * (1 - 1e-6)
        assert np.all(np.isfinite(np.asarray(out.rgb[b])))


def test_objects_beyond_near_plane_render_as_without_clipping():
    """With every vertex beyond the near plane, render equals its stages run without the
    homogeneous vertices (no clipping, as before it existed), values and pose gradients, bit
    for bit (culling included: the meshes are closed)."""
    meshes = _batch(_ellipsoid(2), _torus_knot(), _extruded_letter())
    obj = jnp.array([0, 1, 2, 1], jnp.int32)
    R, t = _pose_batch(4, seed=2, z=0.5)
    K = jnp.tile(jnp.asarray(_intrinsics(150.0, 20.0, 18.0))[None], (4, 1, 1))
    hw = dict(height=36, width=40)
    assert bool(jnp.all(meshes.closed))

    def unclipped(R, t):
        verts = project_vertices(meshes.vertices[obj], R, t, K)
        cull = backface_cull_sign(meshes.closed[obj], K)
        tri, zbuf = rasterize(verts, meshes.faces, obj, 3, hw["height"], hw["width"], cull)
        args = (verts, meshes.faces, obj)
        light_obj = -R[:, 2, :]  # R^T of the default head light (0, 0, -1)
        amb, dif = jnp.full((4,), 0.4), jnp.full((4,), 0.6)
        rgb, depth = shade(tri, *args, meshes, light_obj, amb, dif, jnp.zeros((1, 1, 1, 3)))
        nbr, opp = meshes.face_neighbors, meshes.face_opposite
        cov = (tri >= 0).astype(jnp.float32)
        rgb, mask = antialias(rgb, cov, tri, zbuf, verts, meshes.faces, nbr, opp, obj)
        return rgb, depth, mask, tri

    def clipped(R, t):
        out = render(meshes, obj, R, t, K, **hw)
        return out.rgb, out.depth, out.mask, out.tri_id

    for a, b in zip(jax.jit(clipped)(R, t), jax.jit(unclipped)(R, t), strict=True):
        np.testing.assert_array_equal(a, b)
    assert 0.05 < float(jnp.mean(clipped(R, t)[3] >= 0)) < 0.8

    def loss(fn, R, t):
        rgb, depth, mask, _ = fn(R, t)
        return (
            jnp.sum(rgb * jnp.arange(3.0)[None, None, None]) + jnp.sum(mask) + 10 * jnp.sum(depth)
        )

    g_c = jax.jit(jax.grad(functools.partial(loss, clipped), argnums=(0, 1)))(R, t)
    g_u = jax.jit(jax.grad(functools.partial(loss, unclipped), argnums=(0, 1)))(R, t)
    for a, b in zip(g_c, g_u, strict=True):
        np.testing.assert_array_equal(a, b)


def _pose_batch(num, seed=0, z=0.35):
    rng = np.random.default_rng(seed)
    R = np.stack([_rotvec_np(rng.normal(size=3)) for _ in range(num)])
    t = np.stack([[rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), z] for _ in range(num)])
    return jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)


def _textured_box():
    box = trimesh.creation.box((0.05, 0.04, 0.06))
    tm = trimesh.Trimesh(
        box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False
    )
    rng = np.random.default_rng(5)
    uv = rng.random((36, 2)) * 0.8 + 0.1
    mesh = mesh_from_trimesh(tm)
    yy, xx = np.mgrid[0:16, 0:24] / 8.0
    texture = np.stack([0.5 + 0.4 * np.sin(xx), 0.5 + 0.4 * np.cos(yy), 0.5 + 0.2 * xx / 3], -1)
    return Mesh(
        vertices=mesh.vertices,
        faces=mesh.faces,
        vertex_colors=mesh.vertex_colors,
        vertex_normals=mesh.vertex_normals,
        uv=uv,
        texture=texture,
    )


def test_warp_matches_jax_reference_values_and_gradients():
    """Crops 0-2 lie beyond the near plane; crops 3-5 cross it (wide-angle K), with clip
    edges, clipped triangles and silhouette edges that cross the plane."""
    meshes = stack_meshes(
        [mesh_from_trimesh(_ellipsoid(2)), _textured_box(), mesh_from_trimesh(_ellipsoid(1))],
        num_points=16,
    )
    obj = jnp.array([0, 1, 2, 0, 1, 2], jnp.int32)
    R, t = _pose_batch(3)
    rng = np.random.default_rng(4)
    R = jnp.concatenate([R, jnp.asarray([_rotvec_np(rng.normal(size=3)) for _ in range(3)])])
    t = jnp.concatenate(
        [t, jnp.array([[0.004, -0.003, 0.042], [0, 0.005, 0.032], [-0.005, 0, 0.038]])]
    )
    K = jnp.asarray(
        np.stack([_intrinsics(110.0, 20.0, 17.0)] * 3 + [_intrinsics(15.0, 20.0, 17.0)] * 3)
    )
    kw = dict(height=36, width=40, background=jnp.array([0.2, 0.3, 0.4]))
    out_w = render(meshes, obj, R, t, K, **kw)
    out_j = render(meshes, obj, R, t, K, backend="jax", **kw)
    np.testing.assert_array_equal(out_w.tri_id, out_j.tri_id)
    for name in ("rgb", "depth", "mask"):
        np.testing.assert_allclose(getattr(out_w, name), getattr(out_j, name), atol=2e-5)
    assert 0.0 < float(out_w.mask[:3].mean()) < 0.9
    # pixels showing a clipped triangle (one with a vertex nearer than the plane)
    verts = project_vertices(meshes.vertices[obj], R, t, K)
    tri = out_w.tri_id.reshape(6, -1, 1)
    fidx = jnp.take_along_axis(meshes.faces[obj], jnp.maximum(tri, 0), axis=1)
    z = jax.vmap(lambda v, f: v[f, 2])(verts, fidx)
    clipped_px = np.asarray(jnp.sum((tri[..., 0] >= 0) & jnp.any(z <= 0.0, -1), 1))
    assert np.all(clipped_px[:3] == 0) and np.all(clipped_px[3:] > 50), clipped_px

    target = render(meshes, obj, R, t + jnp.array([[0.002, -0.001, 0.003]]), K, **kw).rgb

    def loss(R, t, backend):
        out = render(meshes, obj, R, t, K, backend=backend, **kw)
        return jnp.sum((out.rgb - target) ** 2) + jnp.sum(out.mask) + 10.0 * jnp.sum(out.depth)

    g_w = jax.jit(jax.grad(functools.partial(loss, backend="warp"), argnums=(0, 1)))(R, t)
    g_j = jax.jit(jax.grad(functools.partial(loss, backend="jax"), argnums=(0, 1)))(R, t)
    for a, b in zip(g_w, g_j, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3 * float(jnp.abs(b).max()))


def test_interpolate_matches_reference():
    meshes = _batch(_ellipsoid(2))
    obj = jnp.zeros(2, jnp.int32)
    R, t = _pose_batch(2, seed=3)
    K = jnp.tile(jnp.asarray(_intrinsics(100.0, 16.0, 16.0))[None], (2, 1, 1))
    faces = meshes.faces
    attrs = jnp.concatenate([meshes.vertex_colors, meshes.vertices], -1)

    def run(R, t, fn):
        verts = project_vertices(meshes.vertices[obj], R, t, K)
        tri, _ = rasterize(verts, faces, obj, 1, 32, 32)
        out, depth = fn(tri, verts, faces, obj, attrs)
        return out, depth

    (a, da), (b, db) = run(R, t, interpolate), run(R, t, interpolate_reference)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(da, db, atol=1e-6)
    # interpolated object-frame positions land on the camera ray: depth agrees with them
    x_cam = jnp.einsum("bij,bhwj->bhwi", R, a[..., 3:6]) + t[:, None, None, :]
    cov = da > 0
    np.testing.assert_allclose(np.asarray(x_cam[..., 2])[cov], np.asarray(da)[cov], atol=1e-5)

    def loss(t, fn):
        out, depth = run(R, t, fn)
        return jnp.sum(out * jnp.arange(6.0)[None, None, None, :]) + jnp.sum(depth**2)

    g_a = jax.grad(functools.partial(loss, fn=interpolate))(t)
    g_b = jax.grad(functools.partial(loss, fn=interpolate_reference))(t)
    np.testing.assert_allclose(g_a, g_b, rtol=1e-3)


def _fd_setup():
    meshes = _batch(_ellipsoid(3))
    obj = jnp.zeros(1, jnp.int32)
    K = jnp.asarray(_intrinsics(120.0, 32.0, 32.0))[None]
    R0 = jnp.asarray(_rotvec_np([0.4, -0.6, 0.3]), jnp.float32)
    t0 = jnp.array([0.005, -0.003, 0.4])

    def image(p):
        R = _rotvec(p[3:]) @ R0
        return render(meshes, obj, R[None], (t0 + p[:3])[None], K, height=64, width=64).rgb

    return image


def test_pose_gradients_match_finite_differences():
    image = _fd_setup()
    target = image(jnp.zeros(6))
    loss = jax.jit(lambda p: jnp.sum((image(p) - target) ** 2))
    grad = jax.jit(jax.grad(loss))
    # one pose parameter off at a time, by about one pixel of outline motion
    offsets = [0.003, -0.003, 0.01, 0.05, -0.05, 0.06]
    steps = [1e-4, 1e-4, 3e-4, 1e-3, 1e-3, 1e-3]
    for i, (off, h) in enumerate(zip(offsets, steps, strict=True)):
        p = jnp.zeros(6).at[i].set(off)
        e = jnp.zeros(6).at[i].set(h)
        fd = float(loss(p + e) - loss(p - e)) / (2 * h)
        g = float(grad(p)[i])
        assert np.sign(g) == np.sign(fd) == np.sign(off), (i, g, fd)
        assert abs(g - fd) <= 0.1 * abs(fd), (i, g, fd)


def test_silhouette_gradient_of_mask_area():
    """d(soft mask area)/d t_z for a sphere: finite differences and the analytic value."""
    meshes = _batch(trimesh.creation.icosphere(3, radius=0.04))
    obj = jnp.zeros(1, jnp.int32)
    K = jnp.asarray(_intrinsics(160.0, 32.0, 32.0))[None]

    def area(tz):
        t = jnp.stack([jnp.float32(0.0), jnp.float32(0.0), tz])[None]
        return jnp.sum(render(meshes, obj, jnp.eye(3)[None], t, K, height=64, width=64).mask)

    f, g = jax.jit(area), jax.jit(jax.grad(area))
    z, h = jnp.float32(0.46), 1e-4
    fd = float(f(z + h) - f(z - h)) / (2 * h)
    assert float(g(z)) == pytest.approx(fd, rel=0.02)
    # disc of radius f r / sqrt(z^2 - r^2): d area / dz = -2 area z / (z^2 - r^2)
    expect = -2.0 * float(f(z)) * 0.46 / (0.46**2 - 0.04**2)
    assert float(g(z)) == pytest.approx(expect, rel=0.05)


def test_clip_edge_gradients():
    """A plate filling the view, cut by the near plane: the cut is the only outline in view.
    It is not an object edge, so it gets no blending and no silhouette gradient (the mask
    area's gradient is 0 though the area changes with the pose); inside the clipped triangles
    the pose gradients of colour and depth match finite differences."""
    quad = np.array([[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0]])
    plate = _smooth_colors(trimesh.Trimesh(quad, [[0, 1, 2], [0, 2, 3]], process=False), 8.0)
    meshes = _batch(plate)
    obj = jnp.zeros(1, jnp.int32)
    K = jnp.asarray(_intrinsics(20.0, 15.5, 15.5))[None]
    R0 = jnp.asarray(_rotvec_np([1.0, 0.2, 0.0]), jnp.float32)
    t0 = jnp.array([0.0, 0.0, 0.06])

    @jax.jit
    def image(p):
        R = _rotvec(p[3:]) @ R0
        out = render(meshes, obj, R[None], (t0 + p[:3])[None], K, height=32, width=32, near_m=0.05)
        return out.rgb[0] @ jnp.array([1.0, 2.0, 3.0]) + out.depth[0], out.mask[0], out.tri_id[0]

    z_cam = quad @ np.asarray(R0)[2] + float(t0[2])
    assert np.all(np.min(z_cam[[[0, 1, 2], [0, 2, 3]]], 1) < 0.05)  # both triangles clipped
    (value, mask), vjp = jax.vjp(lambda p: image(p)[:2], jnp.zeros(6))
    tri = image(jnp.zeros(6))[2]
    assert 0.3 < float(jnp.mean(tri >= 0)) < 0.9
    np.testing.assert_array_equal(mask, (tri >= 0).astype(jnp.float32))
    assert float(jnp.abs(vjp((jnp.zeros_like(value), jnp.ones_like(mask)))[0]).max()) == 0.0
    h = jnp.zeros(6).at[2].set(1e-3)
    assert float(jnp.sum(image(h)[1]) - jnp.sum(image(-h)[1])) != 0.0

    for i, step in enumerate([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3]):
        e = jnp.zeros(6).at[i].set(step)
        (v_plus, _, t_plus), (v_minus, _, t_minus) = image(e), image(-e)
        keep = ((tri >= 0) & (t_plus == tri) & (t_minus == tri)).astype(jnp.float32)
        fd = float(jnp.sum(keep * (v_plus - v_minus))) / (2 * step)
        g = float(vjp((keep, jnp.zeros_like(mask)))[0][i])
        assert abs(g - fd) <= 0.01 * abs(fd), (i, g, fd)


def test_pose_fitting_converges():
    image = _fd_setup()
    target = image(jnp.zeros(6))
    axis = np.array([0.3, 0.8, -0.5]) / np.linalg.norm([0.3, 0.8, -0.5])
    p0 = jnp.concatenate([jnp.array([0.006, -0.005, 0.0062]), jnp.asarray(axis * np.deg2rad(5))])
    assert float(jnp.linalg.norm(p0[:3])) == pytest.approx(0.01, abs=2e-4)
    scale = jnp.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])
    opt = optax.adam(0.05)

    @jax.jit
    def step(q, state):
        g = jax.grad(lambda q: jnp.mean((image(q * scale) - target) ** 2))(q)
        updates, state = opt.update(g, state)
        return optax.apply_updates(q, updates), state

    q = p0 / scale
    state = opt.init(q)
    for _ in range(100):
        q, state = step(q, state)
    p = q * scale
    assert float(jnp.linalg.norm(p[:3])) < 2e-3
    assert float(jnp.linalg.norm(p[3:])) < np.deg2rad(1.0)


def test_jit_vmap_and_stop_gradient():
    meshes = _batch(_ellipsoid(1), trimesh.creation.box((0.04, 0.04, 0.04)))
    obj = jnp.array([0, 1], jnp.int32)
    R, t = _pose_batch(4, seed=7)
    R, t = R.reshape(2, 2, 3, 3), t.reshape(2, 2, 3)
    K = jnp.tile(jnp.asarray(_intrinsics(90.0, 12.0, 12.0))[None], (2, 1, 1))
    fn = functools.partial(render, meshes, obj, K=K, height=24, width=24)
    batched = jax.jit(jax.vmap(lambda R, t: fn(R=R, t=t)))(R, t)
    for i in range(2):
        single = fn(R=R[i], t=t[i])
        np.testing.assert_array_equal(batched.tri_id[i], single.tri_id)
        np.testing.assert_allclose(batched.rgb[i], single.rgb, atol=1e-6)
    loss = lambda t, sg: jnp.sum(fn(R=R[0], t=t, stop_gradient=sg).rgb)
    g_vmap = jax.jit(jax.vmap(jax.grad(lambda t: loss(t, False))))(t)
    np.testing.assert_allclose(g_vmap[1], jax.grad(lambda t: loss(t, False))(t[1]), rtol=1e-5)
    assert float(jnp.abs(g_vmap).sum()) > 0
    assert float(jnp.abs(jax.grad(lambda t: loss(t, True))(t[0])).sum()) == 0.0


def test_full_image_size_matches_crop():
    """A 480 x 640 render equals a 32 x 40 crop rendered with the shifted intrinsics."""
    meshes = _batch(_ellipsoid(2))
    obj = jnp.zeros(1, jnp.int32)
    R, t = _pose_batch(1, seed=11, z=0.6)
    K = _intrinsics(500.0, 321.0, 238.0)
    full = render(meshes, obj, R, t, jnp.asarray(K)[None], height=480, width=640)
    cov = np.argwhere(np.asarray(full.tri_id[0]) >= 0)
    y0, x0 = cov.min(0) - 2
    K_crop = K.copy()
    K_crop[0, 2] -= x0
    K_crop[1, 2] -= y0
    crop = render(meshes, obj, R, t, jnp.asarray(K_crop)[None], height=32, width=40)
    sl = (0, slice(y0, y0 + 32), slice(x0, x0 + 40))
    np.testing.assert_array_equal(crop.tri_id[0], full.tri_id[sl])
    np.testing.assert_allclose(crop.depth[0], full.depth[sl], atol=1e-6)
    # antialiasing at the crop's own border cannot see pixels outside it: compare the inside
    np.testing.assert_allclose(crop.rgb[0, 1:-1, 1:-1], full.rgb[sl][1:-1, 1:-1], atol=1e-4)


def test_robust_to_near_plane_offscreen_degenerate_and_nan():
    tm = trimesh.creation.icosphere(1, radius=0.05)
    v = np.concatenate([tm.vertices, tm.vertices[:1]])
    faces = np.concatenate([tm.faces, [[0, 0, 1], [0, len(v) - 1, 1], [3, 3, 3]]])
    degenerate = Mesh(
        vertices=v,
        faces=faces,
        vertex_colors=np.full((len(v), 3), 0.5),
        vertex_normals=np.tile([0.0, 0.0, 1.0], (len(v), 1)),
    )
    meshes = stack_meshes([degenerate], num_points=8)
    eye = np.eye(3, dtype=np.float32)
    poses = [
        (eye, [0.0, 0.0, 0.03]),  # crosses the near plane
        (eye, [0.0, 0.0, -0.3]),  # behind the camera
        (eye, [2.0, 0.0, 0.3]),  # outside the crop
        (eye, [0.0, 0.0, 1e-4]),  # camera inside the object
        (np.full((3, 3), np.nan, np.float32), [0.0, 0.0, 0.3]),
        (eye, [0.0, 0.0, np.inf]),
        (eye, [0.0, 0.0, 0.3]),  # plain view with degenerate faces
    ]
    R = jnp.asarray(np.stack([p[0] for p in poses]))
    t = jnp.asarray(np.array([p[1] for p in poses], np.float32))
    K = jnp.tile(jnp.asarray(_intrinsics(80.0, 16.0, 16.0))[None], (len(poses), 1, 1))
    obj = jnp.zeros(len(poses), jnp.int32)
    out = render(meshes, obj, R, t, K, height=32, width=32)
    for name in ("rgb", "depth", "mask"):
        assert np.all(np.isfinite(np.asarray(getattr(out, name)))), name
    hard = np.asarray(out.tri_id >= 0).sum(axis=(1, 2))
    assert hard[1] == hard[2] == hard[4] == hard[5] == 0
    assert hard[6] > 100
    assert np.asarray(out.depth)[0][np.asarray(out.tri_id[0]) >= 0].min() >= 0.01
    g = jax.grad(
        lambda R, t: jnp.sum(render(meshes, obj, R, t, K, height=32, width=32).rgb), (0, 1)
    )
    for a in g(R, t):
        assert np.all(np.isfinite(np.asarray(a)))


def test_texture_lookup_convention():
    """Front-facing textured quad under a head light: rgb = bilinear texel (numpy float64)."""
    quad = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0]])
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # image rows go down
    rng = np.random.default_rng(2)
    tex = rng.random((5, 7, 3))
    mesh = Mesh(
        vertices=quad,
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        vertex_colors=np.zeros((4, 3)),
        vertex_normals=np.tile([0.0, 0.0, -1.0], (4, 1)),
        uv=uv,
        texture=tex,
    )
    meshes = stack_meshes([mesh], num_points=8)
    K = _intrinsics(200.0, 15.0, 15.0)
    out = render(
        meshes,
        jnp.zeros(1, jnp.int32),
        jnp.eye(3)[None],
        jnp.array([[0.0, 0.0, 0.5]]),
        jnp.asarray(K)[None],
        height=30,
        width=30,
        antialias=False,
    )
    ys, xs = np.nonzero(np.asarray(out.tri_id[0]) >= 0)
    # pixel -> point on the quad -> uv (u = (x + 0.05) / 0.1, v = (y + 0.05) / 0.1 flipped)
    px = (xs - 15.0) * 0.5 / 200.0
    py = (ys - 15.0) * 0.5 / 200.0
    u = (px + 0.05) / 0.1
    v = 1.0 - (py + 0.05) / 0.1
    fx, fy = u * 6, (1 - v) * 4
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    x1, y1 = (x0 + 1) % 7, (y0 + 1) % 5
    ref = (tex[y0, x0] * (1 - ax) + tex[y0, x1] * ax) * (1 - ay) + (
        tex[y1, x0] * (1 - ax) + tex[y1, x1] * ax
    ) * ay
    np.testing.assert_allclose(np.asarray(out.rgb[0])[ys, xs], ref, atol=1e-4)


def test_input_errors_name_the_argument():
    meshes = _batch(trimesh.creation.box((0.04, 0.04, 0.04)))
    obj = jnp.zeros(2, jnp.int32)
    R, t = _pose_batch(2)
    K = jnp.tile(jnp.asarray(_intrinsics(90.0, 12.0, 12.0))[None], (2, 1, 1))
    with pytest.raises(ValueError, match="R must"):
        render(meshes, obj, R[0], t, K)
    with pytest.raises(ValueError, match="t must"):
        render(meshes, obj, R, t[:1], K)
    with pytest.raises(ValueError, match="K must"):
        render(meshes, obj, R, t, K[..., :2])
    with pytest.raises(ValueError, match="obj_idx"):
        render(meshes, obj.astype(jnp.float32), R, t, K)
    with pytest.raises(ValueError, match="background"):
        render(meshes, obj, R, t, K, background=jnp.zeros((2, 3)))
    with pytest.raises(TypeError, match="MeshBatch"):
        render([meshes], obj, R, t, K)
    with pytest.raises(ValueError, match="near_m"):
        render(meshes, obj, R, t, K, near_m=0.0)


# ----------------------------------------------------------------------------- bad input


def _render_args(b=2):
    R = jnp.broadcast_to(jnp.eye(3), (b, 3, 3))
    t = jnp.broadcast_to(jnp.array([0.0, 0, 0.6]), (b, 3))
    K = jnp.broadcast_to(jnp.array([[80.0, 0, 31.5], [0, 80, 31.5], [0, 0, 1]]), (b, 3, 3))
    return jnp.zeros((b,), jnp.int32), R, t, K


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(R=jnp.eye(3)), r"R must have shape \(2, 3, 3\), got \(3, 3\)"),
        (dict(t=jnp.zeros((3, 3))), r"t must have shape \(2, 3\), got \(3, 3\)"),
        (dict(K=jnp.eye(3)), r"K must have shape \(2, 3, 3\), got \(3, 3\)"),
        (dict(obj_idx=jnp.zeros(2)), "obj_idx must be an integer array, got float32"),
        (dict(obj_idx=0), r"obj_idx must have shape \('B',\), got \(\)"),
        (dict(height=0), "height and width must be > 1, got 0 x 64"),
        (dict(background=jnp.zeros((4,))), r"background must be scalar, \(3,\) or"),
        (dict(light_dir_cam=(0.0, 1.0)), r"light_dir_cam must be \(3,\) or \(B, 3\)"),
        (dict(backend="opengl"), "backend must be 'warp' or 'jax', got 'opengl'"),
        (dict(meshes=[]), "meshes must be a MeshBatch, got list"),
    ],
)
def test_render_argument_errors(tiny_objects, change, match):
    obj_idx, R, t, K = _render_args()
    kw = dict(meshes=tiny_objects.meshes, obj_idx=obj_idx, R=R, t=t, K=K, height=64, width=64)
    with pytest.raises((ValueError, TypeError), match=f"render: {match}"):
        render(**{**kw, **change})


def test_render_bad_poses_under_jit_are_empty_and_finite(tiny_objects):
    obj_idx, R, t, K = _render_args(7)
    t = t.at[1].set(jnp.nan).at[2].set(jnp.inf).at[3, 2].set(-0.6).at[4].set([1e20, 1e20, 1e-3])
    R = R.at[5].set(jnp.nan)
    obj_idx = obj_idx.at[6].set(tiny_objects.num_classes + 3)  # out of range
    out = jax.jit(lambda *a: render(tiny_objects.meshes, *a, height=64, width=64))(obj_idx, R, t, K)
    assert all_finite(out)
    covered = np.asarray((out.tri_id >= 0).sum(axis=(1, 2)))
    assert covered[0] > 100 and not covered[1:].any(), covered
    assert float(jnp.abs(out.rgb[1:]).max()) == 0.0


def sharded_render_report() -> dict[str, float]:
    """Run in a process with 2 host devices (test below): a batch rendered under a mesh, its
    crops split over the devices, against the same batch rendered on one device."""
    from jax.sharding import Mesh as DeviceMesh
    from jax.sharding import NamedSharding, PartitionSpec

    meshes = stack_meshes(
        [mesh_from_trimesh(_ellipsoid(2)), _textured_box(), mesh_from_trimesh(_ellipsoid(1))],
        num_points=16,
    )
    report = {}
    for num in (6, 3):  # 3 crops do not split over 2 devices: a plain call
        obj = jnp.arange(num, dtype=jnp.int32) % 3
        R, t = _pose_batch(num)
        K = jnp.asarray(np.stack([_intrinsics(110.0, 20.0, 17.0)] * num))
        target = render(meshes, obj, R, t + jnp.array([[0.002, -0.001, 0.003]]), K, 36, 40).rgb

        def loss(R, t, obj=obj, K=K, target=target):
            out = render(meshes, obj, R, t, K, height=36, width=40)
            return jnp.sum((out.rgb - target) ** 2) + jnp.sum(out.mask), out

        fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
        (_, plain), g_plain = fn(R, t)
        mesh = DeviceMesh(np.array(jax.devices()), ("data",))
        split = NamedSharding(mesh, PartitionSpec("data"))
        with jax.set_mesh(mesh):
            args = [jax.device_put(x, split) if num % 2 == 0 else x for x in (R, t)]
            (_, shard), g_shard = fn(*args)
            hlo = fn.lower(*args).compile().as_text()
        report[f"gathers_{num}"] = hlo.count(" all-gather(")
        report[f"devices_{num}"] = len(shard.rgb.sharding.device_set)
        report[f"per_device_{num}"] = int(f"f32[{num // 2},36,40]" in hlo)  # a custom call's B
        for name in ("rgb", "depth", "mask"):
            diff = jnp.abs(getattr(shard, name) - getattr(plain, name)).max()
            report[f"{name}_{num}"] = float(diff)
        report[f"grad_{num}"] = max(
            float(jnp.abs(a - b).max() / jnp.abs(b).max())
            for a, b in zip(g_shard, g_plain, strict=True)
        )
        report[f"tri_{num}"] = int(jnp.sum(shard.tri_id != plain.tri_id))
    # inside the caller's own shard_map the mesh axes are manual: each device's plain render
    obj = jnp.arange(6, dtype=jnp.int32) % 3
    R, t = _pose_batch(6)
    K = jnp.asarray(np.stack([_intrinsics(110.0, 20.0, 17.0)] * 6))
    plain = render(meshes, obj, R, t, K, 36, 40).rgb
    spec = PartitionSpec("data")
    with jax.set_mesh(mesh):
        inner = jax.jit(
            jax.shard_map(
                lambda o, R, t, K: render(meshes, o, R, t, K, 36, 40).rgb,
                in_specs=spec,
                out_specs=spec,
                check_vma=False,
            )
        )(obj, R, t, K)
    report["inner_rgb"] = float(jnp.abs(inner - plain).max())
    return report


def test_sharded_render_splits_crops_over_devices():
    """Under a mesh each device renders its own crops (the custom calls see B / 2 and nothing is
    gathered); images and pose gradients equal the one-device render; so does a render inside
    the caller's own shard_map."""
    from conftest import run_on_two_devices

    rep = run_on_two_devices("test_render", "sharded_render_report")
    assert rep["gathers_6"] == 0 and rep["devices_6"] == 2 and rep["per_device_6"] == 1, rep
    for num in (6, 3):
        assert rep[f"tri_{num}"] == 0, rep
        for name in ("rgb", "depth", "mask"):
            assert rep[f"{name}_{num}"] < 1e-6, rep
        assert rep[f"grad_{num}"] < 1e-5, rep
    assert rep["inner_rgb"] < 1e-6, rep
