"""Warp kernels of the renderer (all of them; wrapped for JAX in ``interop.py``).

Array layouts (B crops, O objects, V / F padded vertex / face counts, H x W pixels, C channels):
  verts (B, V) vec3: screen-space vertices (x_px, y_px, z_cam_m), finite; z <= 0 marks an
      invalid vertex (nearer than the near plane, or unusable).
  hom (B, V) vec3: the same vertices in homogeneous form (u, v, z_cam_m) = (K x_cam)[:2],
      z_cam, finite. An invalid vertex with hom z < ``near`` is *near*: triangles touching it
      are cut at z_cam = near (clipped), not skipped; any other invalid vertex has hom z >=
      near (``raster.homogeneous_vertices`` writes near there) and its triangles are skipped.
      near = -inf turns clipping off (the behaviour before clipping: skip every triangle with
      an invalid vertex).
  faces, neighbors, opposite (O, F) vec3i: see ``mesh.mesh_topology``; faces (0, 0, 0) are
      padding and skipped as degenerate.
  obj_idx (B,) int32; tri_id (B, H, W) int32 (-1 empty); zbuf (B, H, W) float32 metres.
Pixel (row y, col x) has its centre at (x, y) (no 0.5 offset). A pixel is covered when its
centre is inside or on the edge of the triangle. Edge functions are evaluated with the edge's
endpoints in a canonical order, so two triangles sharing an edge get exactly opposite values
and no pixel on a shared edge is dropped.

Launch shapes: on CPU Warp runs a launch on one thread, and unravelling a multi-dimensional
thread index costs 64-bit divisions, so there each thread loops over a ``chunk`` (a whole image
row, a whole mesh); on CUDA chunk = 1 (one thread per pixel / triangle).

Under ``jax.vmap`` the FFI layer folds the vmapped axes into the leading axis of every array
(each input is broadcast), so crop ``b`` reads mesh rows ``(b // num_crops) * num_objects +
obj_idx[b]``; ``num_crops`` and ``num_objects`` are the unbatched sizes passed as scalars.

Near-plane clipping. A triangle whose vertices are all valid takes the paths it always took
(screen-space edge functions and barycentrics; same results bit for bit). One with near vertices
(a *clipped* triangle) is cut in camera space into one triangle or a quad (two triangles) and
rasterised with its own id; where an edge meets the plane is computed from the edge's endpoints
in vertex-index order, so the two triangles of a shared edge get the same point and no crack.
Per pixel, a clipped triangle's perspective-correct weights and depth, its edges in the
silhouette walk and the adjoints of all of these use ``hom`` (``hom_weights``,
``clipped_exit``), valid for vertices on either side of the plane; the gradient goes to
``hom``. The clip edge (the triangle's cut at the plane) is not an object edge: the silhouette
walk stops there without a crossing, so it is not antialiased and gets no gradient.

The adjoint kernels are written by hand (module option ``enable_backward`` is off); the maths is
in the docstrings of ``interpolate.py`` and ``antialias.py``, whose JAX reference versions the
tests compare them with.
"""

# Warp needs explicit float(0.0) / int(-1) for variables that loops or branches reassign.
# ruff: noqa: UP018

import warp as wp

wp.set_module_options({"enable_backward": False})

# Triangles visited from a pixel towards its neighbour when looking for a silhouette: near the
# rim of a curved surface a pixel can span several foreshortened slivers.
MAX_WALK = 16
DEPTH_TIE_REL = 1e-6  # second raster pass: a triangle wins a pixel if within this of the z-buffer


@wp.func
def canon_edge(a: wp.vec2, b: wp.vec2):
    """Edge (a, b) as (origin, direction) with endpoints in canonical (lexicographic) order, and
    the sign that restores the orientation a -> b."""
    if a[0] < b[0] or (a[0] == b[0] and a[1] <= b[1]):
        return wp.vec4(a[0], a[1], b[0] - a[0], b[1] - a[1]), 1.0
    return wp.vec4(b[0], b[1], a[0] - b[0], a[1] - b[1]), -1.0


@wp.func
def eval_edge(e: wp.vec4, s: float, px: float, py: float) -> float:
    return s * (e[2] * (py - e[1]) - e[3] * (px - e[0]))


@wp.func
def edge_fn(a: wp.vec2, b: wp.vec2, p: wp.vec2) -> float:
    """cross(b - a, p - a), computed so that edge_fn(a, b, p) == -edge_fn(b, a, p) exactly."""
    e, s = canon_edge(a, b)
    return eval_edge(e, s, p[0], p[1])


@wp.func
def cross2(a: wp.vec2, b: wp.vec2, p: wp.vec2) -> float:
    """cross(b - a, p - a), plain (for barycentrics, where exact antisymmetry is not needed)."""
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


@wp.func
def xy(v: wp.vec3) -> wp.vec2:
    return wp.vec2(v[0], v[1])


@wp.func
def mesh_row(b: int, obj_idx: wp.array(dtype=wp.int32), num_crops: int, num_objects: int) -> int:
    o = obj_idx[b]
    if o < 0 or o >= num_objects:
        return -1
    return (b // num_crops) * num_objects + o


MODE_DEPTH = wp.constant(0)  # pass 1 of 2: atomic min into zbuf
MODE_ID = wp.constant(1)  # pass 2 of 2: atomic max of the id among triangles matching zbuf
MODE_SERIAL = wp.constant(2)  # one pass, plain compare-and-write (CPU: threads run serially)


@wp.func
def raster_triangle(
    mode: int,
    b: int,
    f: int,
    v0: wp.vec3,
    v1: wp.vec3,
    v2: wp.vec3,
    x0: int,
    x1: int,
    y0: int,
    y1: int,
    cull: float,
    zbuf: wp.array3d(dtype=float),
    tri_id: wp.array3d(dtype=wp.int32),
):
    c0, s0 = canon_edge(xy(v1), xy(v2))
    c1, s1 = canon_edge(xy(v2), xy(v0))
    c2, s2 = canon_edge(xy(v0), xy(v1))
    area = eval_edge(c2, s2, v2[0], v2[1])
    if not (wp.abs(area) > 1e-12):  # degenerate (or NaN)
        return
    if area * cull > 0.0:  # back face of a closed mesh
        return
    sa = wp.sign(area)
    s0 = s0 * sa
    s1 = s1 * sa
    s2 = s2 * sa
    iz0, iz1, iz2 = 1.0 / v0[2], 1.0 / v1[2], 1.0 / v2[2]
    for y in range(y0, y1 + 1):
        py = float(y)
        for x in range(x0, x1 + 1):
            px = float(x)
            e0 = eval_edge(c0, s0, px, py)
            e1 = eval_edge(c1, s1, px, py)
            e2 = eval_edge(c2, s2, px, py)
            if e0 >= 0.0 and e1 >= 0.0 and e2 >= 0.0:
                z = (e0 + e1 + e2) / (e0 * iz0 + e1 * iz1 + e2 * iz2)
                if mode == MODE_SERIAL:
                    zb = zbuf[b, y, x]
                    if z < zb or (z == zb and f > tri_id[b, y, x]):
                        zbuf[b, y, x] = z
                        tri_id[b, y, x] = f
                elif mode == MODE_DEPTH:
                    wp.atomic_min(zbuf, b, y, x, z)
                elif z <= zbuf[b, y, x] * (1.0 + DEPTH_TIE_REL):
                    wp.atomic_max(tri_id, b, y, x, f)


@wp.func
def raster_screen(
    mode: int,
    b: int,
    f: int,
    v0: wp.vec3,
    v1: wp.vec3,
    v2: wp.vec3,
    cull: float,
    zbuf: wp.array3d(dtype=float),
    tri_id: wp.array3d(dtype=wp.int32),
):
    """Rasterise screen triangle (v0, v1, v2) (all z > 0) as triangle f of crop b."""
    height = zbuf.shape[1]
    width = zbuf.shape[2]
    fwidth = float(width)
    fheight = float(height)
    # pixel centres inside the bounding box, clipped to the crop (cheap rejection first)
    x0 = wp.max(int(wp.ceil(wp.clamp(wp.min(wp.min(v0[0], v1[0]), v2[0]), -1.0, fwidth))), 0)
    x1 = wp.min(
        int(wp.floor(wp.clamp(wp.max(wp.max(v0[0], v1[0]), v2[0]), -1.0, fwidth))), width - 1
    )
    if x0 > x1:
        return
    y0 = wp.max(int(wp.ceil(wp.clamp(wp.min(wp.min(v0[1], v1[1]), v2[1]), -1.0, fheight))), 0)
    y1 = wp.min(
        int(wp.floor(wp.clamp(wp.max(wp.max(v0[1], v1[1]), v2[1]), -1.0, fheight))), height - 1
    )
    if y0 > y1:
        return
    raster_triangle(mode, b, f, v0, v1, v2, x0, x1, y0, y1, cull, zbuf, tri_id)


@wp.func
def is_valid(v: wp.vec3) -> bool:
    return v[2] > 0.0


@wp.func
def all_valid(verts: wp.array2d(dtype=wp.vec3), b: int, fi: wp.vec3i) -> bool:
    return is_valid(verts[b, fi[0]]) and is_valid(verts[b, fi[1]]) and is_valid(verts[b, fi[2]])


@wp.func
def is_near(v: wp.vec3, h: wp.vec3, near: float) -> bool:
    """Invalid because nearer than the near plane (finite): clipped, not skipped."""
    return (not is_valid(v)) and h[2] < near


@wp.func
def clip_point(hom: wp.array2d(dtype=wp.vec3), b: int, ia: int, ib: int, near: float) -> wp.vec3:
    """Screen vertex (x_px, y_px, z_cam) where edge (ia, ib), one end on each side, meets the
    near plane; from the endpoints in index order, so both triangles of an edge agree."""
    lo = wp.min(ia, ib)
    hi = wp.max(ia, ib)
    hl = hom[b, lo]
    hh = hom[b, hi]
    h = hl + ((near - hl[2]) / (hh[2] - hl[2])) * (hh - hl)
    return wp.vec3(wp.clamp(h[0] / h[2], -1.0e6, 1.0e6), wp.clamp(h[1] / h[2], -1.0e6, 1.0e6), h[2])


@wp.func
def raster_clipped(
    mode: int,
    b: int,
    f: int,
    fi: wp.vec3i,
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    near: float,
    cull: float,
    zbuf: wp.array3d(dtype=float),
    tri_id: wp.array3d(dtype=wp.int32),
):
    """Triangle f with invalid vertices: skipped unless every invalid vertex is near and one
    is valid; then cut at z_cam = near into a triangle (one valid vertex) or a quad (two), in
    the triangle's own cyclic order (so the cull sign still applies), rasterised as f."""
    num_valid = int(0)
    for j in range(3):
        v = verts[b, fi[j]]
        if is_valid(v):
            num_valid += 1
        elif not is_near(v, hom[b, fi[j]], near):
            return
    if num_valid == 0:
        return
    # the odd vertex out: the valid one of one, the near one of two
    k = int(0)
    for j in range(3):
        if is_valid(verts[b, fi[j]]) == (num_valid == 1):
            k = j
    ia = fi[k]
    ib = fi[(k + 1) % 3]
    ic = fi[(k + 2) % 3]
    m_ab = clip_point(hom, b, ia, ib, near)
    m_ca = clip_point(hom, b, ic, ia, near)
    if num_valid == 1:
        raster_screen(mode, b, f, verts[b, ia], m_ab, m_ca, cull, zbuf, tri_id)
    else:
        vb = verts[b, ib]
        raster_screen(mode, b, f, vb, verts[b, ic], m_ca, cull, zbuf, tri_id)
        raster_screen(mode, b, f, vb, m_ca, m_ab, cull, zbuf, tri_id)


@wp.kernel
def rasterize(
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    cull: wp.array(dtype=float),
    near: float,
    num_crops: int,
    num_objects: int,
    chunk: int,
    mode: int,
    zbuf: wp.array3d(dtype=float),
    tri_id: wp.array3d(dtype=wp.int32),
):
    """Launch (B, ceil(F / chunk)): each thread rasterises ``chunk`` triangles of one crop.

    cull (B,): triangles whose screen area has this sign are skipped (back faces of closed
    meshes; 0 keeps all). near: the near plane in metres (clipping; -inf: off). CPU: one
    thread per crop (chunk = F), MODE_SERIAL. CUDA: one thread per triangle, a MODE_DEPTH
    launch then a MODE_ID launch on the same buffers.
    """
    b, cf = wp.tid()
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    if row < 0:
        return
    cull_b = cull[b]
    f_end = wp.min(faces.shape[1], (cf + 1) * chunk)
    for f in range(cf * chunk, f_end):
        fi = faces[row, f]
        if all_valid(verts, b, fi):
            raster_screen(
                mode, b, f, verts[b, fi[0]], verts[b, fi[1]], verts[b, fi[2]], cull_b, zbuf, tri_id
            )
        else:
            raster_clipped(mode, b, f, fi, verts, hom, near, cull_b, zbuf, tri_id)


@wp.func
def bary_weights(v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, p: wp.vec2):
    """Perspective-correct weights w_k = (E_k / z_k) / sum_j (E_j / z_j) and the depth
    1 / sum_k (lambda_k / z_k), scaled by z0 z1 z2 so that one division suffices."""
    e0 = cross2(xy(v1), xy(v2), p)
    e1 = cross2(xy(v2), xy(v0), p)
    e2 = cross2(xy(v0), xy(v1), p)
    q0 = e0 * (v1[2] * v2[2])
    q1 = e1 * (v2[2] * v0[2])
    q2 = e2 * (v0[2] * v1[2])
    sq = q0 + q1 + q2
    if sq == 0.0:
        sq = 1.0
    inv = 1.0 / sq
    depth = (v0[2] * v1[2] * v2[2]) * (e0 + e1 + e2) * inv
    return wp.vec3(q0 * inv, q1 * inv, q2 * inv), depth


@wp.func
def edge_grad(a: wp.vec2, b: wp.vec2, p: wp.vec2, g: float, ga: wp.vec2, gb: wp.vec2):
    """Accumulate g * d cross(b - a, p - a) / d(a, b) into (ga, gb)."""
    ga = ga + g * wp.vec2(b[1] - p[1], p[0] - b[0])
    gb = gb + g * wp.vec2(p[1] - a[1], a[0] - p[0])
    return ga, gb


@wp.func
def bary_adjoint(
    v0: wp.vec3,
    v1: wp.vec3,
    v2: wp.vec3,
    p: wp.vec2,
    gw: wp.vec3,
    gd: float,
    g_verts: wp.array2d(dtype=wp.vec3),
    b: int,
    fi: wp.vec3i,
):
    """Add to g_verts the vertex gradient of a pixel whose weights / depth (``bary_weights``)
    receive gradients gw / gd. With lambda_k = E_k / sum E, q_k = lambda_k / z_k, s = sum q:
    w_k = q_k / s and depth = 1 / s."""
    e0 = cross2(xy(v1), xy(v2), p)
    e1 = cross2(xy(v2), xy(v0), p)
    e2 = cross2(xy(v0), xy(v1), p)
    se = e0 + e1 + e2
    if se == 0.0:
        return
    inv_a = 1.0 / se
    l0, l1, l2 = e0 * inv_a, e1 * inv_a, e2 * inv_a
    q0, q1, q2 = l0 / v0[2], l1 / v1[2], l2 / v2[2]
    sq = q0 + q1 + q2
    if sq == 0.0:
        return
    inv_s = 1.0 / sq
    mean_gw = (gw[0] * q0 + gw[1] * q1 + gw[2] * q2) * inv_s
    gq_common = -mean_gw * inv_s - gd * inv_s * inv_s
    gl0 = (gw[0] * inv_s + gq_common) / v0[2]
    gl1 = (gw[1] * inv_s + gq_common) / v1[2]
    gl2 = (gw[2] * inv_s + gq_common) / v2[2]
    gz0, gz1, gz2 = -gl0 * q0, -gl1 * q1, -gl2 * q2  # d q / d z = -lambda / z^2 = -q / z
    mean_gl = gl0 * l0 + gl1 * l1 + gl2 * l2
    ge0 = (gl0 - mean_gl) * inv_a
    ge1 = (gl1 - mean_gl) * inv_a
    ge2 = (gl2 - mean_gl) * inv_a
    g0 = wp.vec2(0.0, 0.0)
    g1 = wp.vec2(0.0, 0.0)
    g2 = wp.vec2(0.0, 0.0)
    g1, g2 = edge_grad(xy(v1), xy(v2), p, ge0, g1, g2)
    g2, g0 = edge_grad(xy(v2), xy(v0), p, ge1, g2, g0)
    g0, g1 = edge_grad(xy(v0), xy(v1), p, ge2, g0, g1)
    wp.atomic_add(g_verts, b, fi[0], wp.vec3(g0[0], g0[1], gz0))
    wp.atomic_add(g_verts, b, fi[1], wp.vec3(g1[0], g1[1], gz1))
    wp.atomic_add(g_verts, b, fi[2], wp.vec3(g2[0], g2[1], gz2))


@wp.func
def hom_weights(h0: wp.vec3, h1: wp.vec3, h2: wp.vec3, p: wp.vec2):
    """``bary_weights`` from homogeneous vertices h_k = (u, v, z) (any sign of z): with
    P = (p, 1), q_k = <P, h_{k+1} x h_{k+2}>, w_k = q_k / sum q, depth = sum_k w_k z_k (the
    point of the triangle's plane on the pixel's ray; equal to ``bary_weights`` when z > 0)."""
    pp = wp.vec3(p[0], p[1], 1.0)
    q = wp.vec3(
        wp.dot(pp, wp.cross(h1, h2)), wp.dot(pp, wp.cross(h2, h0)), wp.dot(pp, wp.cross(h0, h1))
    )
    sq = q[0] + q[1] + q[2]
    if sq == 0.0:
        sq = 1.0
    w = q / sq
    return w, w[0] * h0[2] + w[1] * h1[2] + w[2] * h2[2]


@wp.func
def hom_adjoint(
    h0: wp.vec3,
    h1: wp.vec3,
    h2: wp.vec3,
    p: wp.vec2,
    gw: wp.vec3,
    gd: float,
    g_hom: wp.array2d(dtype=wp.vec3),
    b: int,
    fi: wp.vec3i,
):
    """Add to g_hom the gradient of ``hom_weights`` receiving gw / gd:
    dq_k / dh_{k+1} = h_{k+2} x P, dq_k / dh_{k+2} = P x h_{k+1}."""
    pp = wp.vec3(p[0], p[1], 1.0)
    q = wp.vec3(
        wp.dot(pp, wp.cross(h1, h2)), wp.dot(pp, wp.cross(h2, h0)), wp.dot(pp, wp.cross(h0, h1))
    )
    sq = q[0] + q[1] + q[2]
    if sq == 0.0:
        return
    w = q / sq
    gwz = gw + gd * wp.vec3(h0[2], h1[2], h2[2])  # depth = sum w_k z_k
    gq = (gwz - wp.vec3(wp.dot(gwz, w))) / sq
    g0 = gq[1] * wp.cross(pp, h2) + gq[2] * wp.cross(h1, pp) + wp.vec3(0.0, 0.0, gd * w[0])
    g1 = gq[0] * wp.cross(h2, pp) + gq[2] * wp.cross(pp, h0) + wp.vec3(0.0, 0.0, gd * w[1])
    g2 = gq[0] * wp.cross(pp, h1) + gq[1] * wp.cross(h0, pp) + wp.vec3(0.0, 0.0, gd * w[2])
    wp.atomic_add(g_hom, b, fi[0], g0)
    wp.atomic_add(g_hom, b, fi[1], g1)
    wp.atomic_add(g_hom, b, fi[2], g2)


@wp.func
def pixel_weights(
    v0: wp.vec3,
    v1: wp.vec3,
    v2: wp.vec3,
    hom: wp.array2d(dtype=wp.vec3),
    b: int,
    fi: wp.vec3i,
    p: wp.vec2,
):
    """Weights and depth at pixel p of the visible triangle fi with screen vertices v0, v1,
    v2: ``bary_weights`` when they are valid, ``hom_weights`` when it was clipped."""
    if is_valid(v0) and is_valid(v1) and is_valid(v2):
        return bary_weights(v0, v1, v2, p)
    return hom_weights(hom[b, fi[0]], hom[b, fi[1]], hom[b, fi[2]], p)


@wp.func
def pixel_adjoint(
    v0: wp.vec3,
    v1: wp.vec3,
    v2: wp.vec3,
    hom: wp.array2d(dtype=wp.vec3),
    b: int,
    fi: wp.vec3i,
    p: wp.vec2,
    gw: wp.vec3,
    gd: float,
    g_verts: wp.array2d(dtype=wp.vec3),
    g_hom: wp.array2d(dtype=wp.vec3),
):
    """Adjoint of ``pixel_weights``: into g_verts, or g_hom for a clipped triangle."""
    if is_valid(v0) and is_valid(v1) and is_valid(v2):
        bary_adjoint(v0, v1, v2, p, gw, gd, g_verts, b, fi)
    else:
        hom_adjoint(hom[b, fi[0]], hom[b, fi[1]], hom[b, fi[2]], p, gw, gd, g_hom, b, fi)


@wp.kernel
def interpolate_fwd(
    tri_id: wp.array3d(dtype=wp.int32),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    attrs: wp.array3d(dtype=float),
    num_crops: int,
    num_objects: int,
    chunk: int,
    out: wp.array4d(dtype=float),
    depth: wp.array3d(dtype=float),
):
    """Perspective-correct attribute interpolation; attrs (O, V, C) -> out (B, H, W, C).

    Launch (B, H, ceil(W / chunk)); each thread does ``chunk`` pixels of a row.
    """
    b, y, cx = wp.tid()
    num_c = attrs.shape[2]
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    x_end = wp.min(tri_id.shape[2], (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        t = tri_id[b, y, x]
        if t < 0 or row < 0:
            for c in range(num_c):
                out[b, y, x, c] = 0.0
            depth[b, y, x] = 0.0
            continue
        fi = faces[row, t]
        v0, v1, v2 = verts[b, fi[0]], verts[b, fi[1]], verts[b, fi[2]]
        w, d = pixel_weights(v0, v1, v2, hom, b, fi, wp.vec2(float(x), float(y)))
        for c in range(num_c):
            out[b, y, x, c] = (
                w[0] * attrs[row, fi[0], c]
                + w[1] * attrs[row, fi[1], c]
                + w[2] * attrs[row, fi[2], c]
            )
        depth[b, y, x] = d


@wp.kernel
def interpolate_bwd(
    tri_id: wp.array3d(dtype=wp.int32),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    attrs: wp.array3d(dtype=float),
    g_out: wp.array4d(dtype=float),
    g_depth: wp.array3d(dtype=float),
    num_crops: int,
    num_objects: int,
    chunk: int,
    g_verts: wp.array2d(dtype=wp.vec3),
    g_hom: wp.array2d(dtype=wp.vec3),
):
    """Adjoint of interpolate_fwd w.r.t. verts and hom (attrs get no gradient); g_verts and
    g_hom start at 0."""
    b, y, cx = wp.tid()
    num_c = attrs.shape[2]
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    if row < 0:
        return
    x_end = wp.min(tri_id.shape[2], (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        t = tri_id[b, y, x]
        if t < 0:
            continue
        fi = faces[row, t]
        gw0 = float(0.0)
        gw1 = float(0.0)
        gw2 = float(0.0)
        for c in range(num_c):
            g = g_out[b, y, x, c]
            gw0 += g * attrs[row, fi[0], c]
            gw1 += g * attrs[row, fi[1], c]
            gw2 += g * attrs[row, fi[2], c]
        v0, v1, v2 = verts[b, fi[0]], verts[b, fi[1]], verts[b, fi[2]]
        p = wp.vec2(float(x), float(y))
        gw = wp.vec3(gw0, gw1, gw2)
        pixel_adjoint(v0, v1, v2, hom, b, fi, p, gw, g_depth[b, y, x], g_verts, g_hom)


@wp.func
def texel(textures: wp.array4d(dtype=float), row: int, y: int, x: int) -> wp.vec3:
    return wp.vec3(textures[row, y, x, 0], textures[row, y, x, 1], textures[row, y, x, 2])


@wp.func
def wrap(i: int, n: int) -> int:
    r = i % n
    if r < 0:
        r += n
    return r


@wp.func
def texture_sample(textures: wp.array4d(dtype=float), row: int, hw: wp.vec2i, uv: wp.vec2):
    """Bilinear, wrapping lookup at texel (u (Wt - 1), (1 - v) (Ht - 1)) (trimesh's convention).
    Returns (rgb, d rgb / du, d rgb / dv)."""
    th = hw[0]
    tw = hw[1]
    px = wp.clamp(uv[0], -1.0e4, 1.0e4) * float(tw - 1)
    py = (1.0 - wp.clamp(uv[1], -1.0e4, 1.0e4)) * float(th - 1)
    fx0 = wp.floor(px)
    fy0 = wp.floor(py)
    fx = px - fx0
    fy = py - fy0
    x0 = wrap(int(fx0), tw)
    y0 = wrap(int(fy0), th)
    x1 = wrap(x0 + 1, tw)
    y1 = wrap(y0 + 1, th)
    t00 = texel(textures, row, y0, x0)
    t01 = texel(textures, row, y0, x1)
    t10 = texel(textures, row, y1, x0)
    t11 = texel(textures, row, y1, x1)
    top = t00 * (1.0 - fx) + t01 * fx
    bottom = t10 * (1.0 - fx) + t11 * fx
    rgb = top * (1.0 - fy) + bottom * fy
    d_px = (t01 - t00) * (1.0 - fy) + (t11 - t10) * fy
    d_py = bottom - top
    return rgb, d_px * float(tw - 1), -d_py * float(th - 1)


@wp.func
def shade_pixel(
    w: wp.vec3,
    fi: wp.vec3i,
    row: int,
    colors: wp.array2d(dtype=wp.vec3),
    normals: wp.array2d(dtype=wp.vec3),
    uvs: wp.array2d(dtype=wp.vec2),
    textures: wp.array4d(dtype=float),
    tex_hw: wp.array(dtype=wp.vec2i),
    has_tex: wp.array(dtype=wp.int32),
):
    """Interpolated albedo, texture derivatives, uv and normal of one pixel."""
    albedo = w[0] * colors[row, fi[0]] + w[1] * colors[row, fi[1]] + w[2] * colors[row, fi[2]]
    d_du = wp.vec3(0.0, 0.0, 0.0)
    d_dv = wp.vec3(0.0, 0.0, 0.0)
    if has_tex[row] != 0:
        uv = w[0] * uvs[row, fi[0]] + w[1] * uvs[row, fi[1]] + w[2] * uvs[row, fi[2]]
        albedo, d_du, d_dv = texture_sample(textures, row, tex_hw[row], uv)
    n = w[0] * normals[row, fi[0]] + w[1] * normals[row, fi[1]] + w[2] * normals[row, fi[2]]
    return albedo, d_du, d_dv, n


@wp.kernel
def shade_fwd(
    tri_id: wp.array3d(dtype=wp.int32),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    colors: wp.array2d(dtype=wp.vec3),
    normals: wp.array2d(dtype=wp.vec3),
    uvs: wp.array2d(dtype=wp.vec2),
    textures: wp.array4d(dtype=float),
    tex_hw: wp.array(dtype=wp.vec2i),
    has_tex: wp.array(dtype=wp.int32),
    light: wp.array(dtype=wp.vec3),
    shading: wp.array(dtype=wp.vec2),
    background: wp.array3d(dtype=wp.vec3),
    num_crops: int,
    num_objects: int,
    bg_per_crop: int,
    chunk: int,
    out: wp.array3d(dtype=wp.vec3),
    depth: wp.array3d(dtype=float),
):
    """Interpolate + texture + Lambertian shading in one pass (see ``shade.py``).

    colors, normals (O, V) vec3; uvs (O, V) vec2; textures (O, Ht, Wt, 3); tex_hw (O,) vec2i;
    has_tex (O,) int32; light (B,) vec3 unit direction to the light in the object frame;
    shading (B,) vec2 (ambient, diffuse); background (Bb, Hb, Wb, 3) with Bb in {1, B} (set
    bg_per_crop when B), Hb in {1, H}, Wb in {1, W}. out (B, H, W, 3) rgb, the background where
    empty; depth (B, H, W) metres, 0 where empty. Launch (B, H, ceil(W / chunk)).
    """
    b, y, cx = wp.tid()
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    bg_b = b // num_crops
    if bg_per_crop != 0:
        bg_b = b
    bg_y = wp.min(y, background.shape[1] - 1)
    bg_wmax = background.shape[2] - 1
    l_obj = light[b]
    ambient = shading[b][0]
    diffuse = shading[b][1]
    x_end = wp.min(tri_id.shape[2], (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        t = tri_id[b, y, x]
        if t < 0 or row < 0:
            bg_x = wp.min(x, bg_wmax)
            out[b, y, x] = background[bg_b, bg_y, bg_x]
            depth[b, y, x] = 0.0
            continue
        fi = faces[row, t]
        v0, v1, v2 = verts[b, fi[0]], verts[b, fi[1]], verts[b, fi[2]]
        w, d = pixel_weights(v0, v1, v2, hom, b, fi, wp.vec2(float(x), float(y)))
        albedo, d_du, d_dv, n = shade_pixel(
            w, fi, row, colors, normals, uvs, textures, tex_hw, has_tex
        )
        inv_len = 1.0 / wp.sqrt(wp.max(wp.dot(n, n), 1.0e-24))
        lambert = wp.max(wp.dot(n, l_obj) * inv_len, 0.0)
        rgb = albedo * (ambient + diffuse * lambert)
        out[b, y, x] = rgb
        depth[b, y, x] = d


@wp.kernel
def shade_bwd(
    tri_id: wp.array3d(dtype=wp.int32),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    colors: wp.array2d(dtype=wp.vec3),
    normals: wp.array2d(dtype=wp.vec3),
    uvs: wp.array2d(dtype=wp.vec2),
    textures: wp.array4d(dtype=float),
    tex_hw: wp.array(dtype=wp.vec2i),
    has_tex: wp.array(dtype=wp.int32),
    light: wp.array(dtype=wp.vec3),
    shading: wp.array(dtype=wp.vec2),
    g_out: wp.array3d(dtype=wp.vec3),
    g_depth: wp.array3d(dtype=float),
    num_crops: int,
    num_objects: int,
    chunk: int,
    g_verts: wp.array2d(dtype=wp.vec3),
    g_hom: wp.array2d(dtype=wp.vec3),
    g_light: wp.array3d(dtype=wp.vec3),
):
    """Adjoint of shade_fwd w.r.t. verts, hom (g_verts, g_hom start at 0) and the object-frame light
    (g_light (B, H, ceil(W / chunk)): one partial sum per thread, summed by the caller)."""
    b, y, cx = wp.tid()
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    l_obj = light[b]
    ambient = shading[b][0]
    diffuse = shading[b][1]
    g_l = wp.vec3(0.0, 0.0, 0.0)
    x_end = wp.min(tri_id.shape[2], (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        t = tri_id[b, y, x]
        if t < 0 or row < 0:
            continue
        fi = faces[row, t]
        v0, v1, v2 = verts[b, fi[0]], verts[b, fi[1]], verts[b, fi[2]]
        p = wp.vec2(float(x), float(y))
        w, d = pixel_weights(v0, v1, v2, hom, b, fi, p)
        albedo, d_du, d_dv, n = shade_pixel(
            w, fi, row, colors, normals, uvs, textures, tex_hw, has_tex
        )
        inv_len = 1.0 / wp.sqrt(wp.max(wp.dot(n, n), 1.0e-24))
        cos_nl = wp.dot(n, l_obj) * inv_len
        lambert = wp.max(cos_nl, 0.0)
        g_rgb = g_out[b, y, x]
        g_albedo = g_rgb * (ambient + diffuse * lambert)
        g_n = wp.vec3(0.0, 0.0, 0.0)
        if cos_nl > 0.0:
            g_cos = diffuse * wp.dot(g_rgb, albedo)
            # cos = <n, l> / |n|
            g_n = g_cos * inv_len * (l_obj - cos_nl * inv_len * n)
            g_l = g_l + g_cos * inv_len * n
        g_w = wp.vec3(
            wp.dot(g_n, normals[row, fi[0]]),
            wp.dot(g_n, normals[row, fi[1]]),
            wp.dot(g_n, normals[row, fi[2]]),
        )
        if has_tex[row] != 0:
            g_uv = wp.vec2(wp.dot(g_albedo, d_du), wp.dot(g_albedo, d_dv))
            g_w = g_w + wp.vec3(
                wp.dot(g_uv, uvs[row, fi[0]]),
                wp.dot(g_uv, uvs[row, fi[1]]),
                wp.dot(g_uv, uvs[row, fi[2]]),
            )
        else:
            g_w = g_w + wp.vec3(
                wp.dot(g_albedo, colors[row, fi[0]]),
                wp.dot(g_albedo, colors[row, fi[1]]),
                wp.dot(g_albedo, colors[row, fi[2]]),
            )
        pixel_adjoint(v0, v1, v2, hom, b, fi, p, g_w, g_depth[b, y, x], g_verts, g_hom)
    g_light[b, y, cx] = g_l


@wp.func
def clipped_exit(
    hom: wp.array2d(dtype=wp.vec3), b: int, fi: wp.vec3i, near: float, pf: wp.vec2, po: wp.vec2
):
    """Where the segment pf -> po leaves the visible part of clipped triangle fi: the pixels
    P = (p, 1) with L_k(P) >= 0 for its edges k = 0..2, L_k = s <P, h_{k+1} x h_{k+2}>
    (s = sign det(h0, h1, h2): the barycentrics of the point on the pixel's ray), and for the
    clip edge L_3 = |det| - near (L_0 + L_1 + L_2) (depth |det| / sum_k L_k >= near). Each L is
    affine in P, so it crosses 0 at t = L(pf) / (L(pf) - L(po)). Returns (t, k) of the first
    crossing with pf inside and po outside (k = 3: the clip edge; -1: none)."""
    h0 = hom[b, fi[0]]
    h1 = hom[b, fi[1]]
    h2 = hom[b, fi[2]]
    c0 = wp.cross(h1, h2)
    c1 = wp.cross(h2, h0)
    c2 = wp.cross(h0, h1)
    det = wp.dot(h0, c0)
    best_t = float(2.0)
    best_k = int(-1)
    if det == 0.0:
        return best_t, best_k
    sg = wp.sign(det)
    pf3 = wp.vec3(pf[0], pf[1], 1.0)
    po3 = wp.vec3(po[0], po[1], 1.0)
    lf = sg * wp.vec4(wp.dot(pf3, c0), wp.dot(pf3, c1), wp.dot(pf3, c2), 0.0)
    lo = sg * wp.vec4(wp.dot(po3, c0), wp.dot(po3, c1), wp.dot(po3, c2), 0.0)
    lf[3] = sg * det - near * (lf[0] + lf[1] + lf[2])
    lo[3] = sg * det - near * (lo[0] + lo[1] + lo[2])
    for k in range(4):
        if lo[k] < 0.0 and lf[k] >= 0.0:
            tk = lf[k] / (lf[k] - lo[k])
            if tk < best_t:
                best_t = tk
                best_k = k
    return best_t, best_k


@wp.func
def hom_fold(ha: wp.vec3, hb: wp.vec3, hc: wp.vec3, hd: wp.vec3) -> bool:
    """Whether c and d lie on the same side of the plane through the camera centre and edge
    (a, b) (the triangles fold over in the image): ``edge_fn`` sides for any sign of z."""
    n = wp.cross(ha, hb)
    return wp.dot(hc, n) * wp.dot(hd, n) > 0.0


@wp.func
def find_silhouette(
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    near: float,
    faces: wp.array2d(dtype=wp.vec3i),
    neighbors: wp.array2d(dtype=wp.vec3i),
    opposite: wp.array2d(dtype=wp.vec3i),
    b: int,
    row: int,
    tf: int,
    to: int,
    pf: wp.vec2,
    po: wp.vec2,
):
    """Walk from triangle tf (covering pixel centre pf) along the segment pf -> po through
    neighbouring triangles until the segment leaves the surface over a silhouette edge.

    Returns (hit, t, ia, ib): hit = 1 if a silhouette edge (vertices ia, ib) crosses the
    segment at pf + t (po - pf), 0 <= t <= 1. Leaving a clipped triangle over its clip edge
    ends the walk without a hit.
    """
    cur = tf
    for _step in range(MAX_WALK):
        fi = faces[row, cur]
        best_t = float(2.0)
        best_k = int(-1)
        clipped = not all_valid(verts, b, fi)
        if clipped:
            best_t, best_k = clipped_exit(hom, b, fi, near, pf, po)
        else:
            for k in range(3):
                ia = fi[(k + 1) % 3]
                ib = fi[(k + 2) % 3]
                a = xy(verts[b, ia])
                bb = xy(verts[b, ib])
                sc = edge_fn(a, bb, xy(verts[b, fi[k]]))
                so = edge_fn(a, bb, po)
                sf = edge_fn(a, bb, pf)
                if so * sc < 0.0 and sf * sc >= 0.0:
                    tk = sf / (sf - so)
                    if tk < best_t:
                        best_t = tk
                        best_k = k
        if best_k < 0 or best_k == 3 or best_t > 1.0:
            return 0, 0.0, -1, -1
        ia = fi[(best_k + 1) % 3]
        ib = fi[(best_k + 2) % 3]
        n = neighbors[row, cur][best_k]
        if n == to:
            return 0, 0.0, -1, -1
        silhouette = n < 0
        if not silhouette:
            od = opposite[row, cur][best_k]
            vd = verts[b, od]
            if is_valid(vd) and not clipped:
                a = xy(verts[b, ia])
                bb = xy(verts[b, ib])
                sc = edge_fn(a, bb, xy(verts[b, fi[best_k]]))
                if edge_fn(a, bb, xy(vd)) * sc > 0.0:
                    silhouette = True
            elif is_valid(vd) or is_near(vd, hom[b, od], near):
                silhouette = hom_fold(hom[b, ia], hom[b, ib], hom[b, fi[best_k]], hom[b, od])
            else:
                silhouette = True
        if silhouette:
            return 1, best_t, ia, ib
        cur = n
    return 0, 0.0, -1, -1


@wp.func
def analyse_pair(
    tri_id: wp.array3d(dtype=wp.int32),
    zbuf: wp.array3d(dtype=float),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    near: float,
    faces: wp.array2d(dtype=wp.vec3i),
    neighbors: wp.array2d(dtype=wp.vec3i),
    opposite: wp.array2d(dtype=wp.vec3i),
    row: int,
    b: int,
    y0: int,
    x0: int,
    y1: int,
    x1: int,
):
    """Silhouette between pixels P=(y0, x0) and Q=(y1, x1) (Q right of or below P), whose
    triangles differ and are not edge-adjacent (the caller checks).

    Returns (hit, front_is_p, t, ia, ib): the edge (ia, ib) of the nearer surface crosses the
    segment from the front pixel's centre at fraction t towards the other pixel.
    """
    tp = tri_id[b, y0, x0]
    tq = tri_id[b, y1, x1]
    front_p = True
    if tp < 0:
        front_p = False
    elif tq >= 0 and zbuf[b, y1, x1] < zbuf[b, y0, x0]:
        front_p = False
    pp = wp.vec2(float(x0), float(y0))
    pq = wp.vec2(float(x1), float(y1))
    hit = int(0)
    t = float(0.0)
    ia = int(-1)
    ib = int(-1)
    if front_p:
        hit, t, ia, ib = find_silhouette(
            verts, hom, near, faces, neighbors, opposite, b, row, tp, tq, pp, pq
        )
        return hit, 1, t, ia, ib
    hit, t, ia, ib = find_silhouette(
        verts, hom, near, faces, neighbors, opposite, b, row, tq, tp, pq, pp
    )
    return hit, 0, t, ia, ib


@wp.func
def shares_vertex(a: wp.vec3i, b: wp.vec3i) -> bool:
    for k in range(3):
        if a[k] == b[0] or a[k] == b[1] or a[k] == b[2]:
            return True
    return False


@wp.kernel
def silhouette_pairs(
    tri_id: wp.array3d(dtype=wp.int32),
    zbuf: wp.array3d(dtype=float),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    near: float,
    faces: wp.array2d(dtype=wp.vec3i),
    neighbors: wp.array2d(dtype=wp.vec3i),
    opposite: wp.array2d(dtype=wp.vec3i),
    obj_idx: wp.array(dtype=wp.int32),
    num_crops: int,
    num_objects: int,
    chunk: int,
    pair_t: wp.array4d(dtype=float),
    pair_edge: wp.array4d(dtype=wp.vec3i),
):
    """For the pairs (P, right of P) and (P, below P) of every pixel P (last axis 0 / 1):
    pair_t = crossing fraction t from the front pixel, or -1 without a silhouette;
    pair_edge = (ia, ib, front_is_p). Launch (B, H, ceil(W / chunk))."""
    b, y, cx = wp.tid()
    height = tri_id.shape[1]
    width = tri_id.shape[2]
    row = mesh_row(b, obj_idx, num_crops, num_objects)
    x_end = wp.min(width, (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        for d in range(2):
            oy = y + d
            ox = x + 1 - d
            pair_t[b, y, x, d] = -1.0  # pair_edge stays unwritten (unread) without a hit
            if ox >= width or oy >= height:
                continue
            # Cheap rejections first: entering analyse_pair initialises all of its (many)
            # locals, which dominated the cost of this kernel.
            tp = tri_id[b, y, x]
            tq = tri_id[b, oy, ox]
            if tp == tq or row < 0:
                continue
            if tp >= 0 and tq >= 0 and shares_vertex(faces[row, tp], faces[row, tq]):
                continue
            hit, front_p, t, ia, ib = analyse_pair(
                tri_id, zbuf, verts, hom, near, faces, neighbors, opposite, row, b, y, x, oy, ox
            )
            if hit == 1:
                pair_t[b, y, x, d] = t
                pair_edge[b, y, x, d] = wp.vec3i(ia, ib, front_p)


@wp.func
def pair_of(d: int, y: int, x: int, height: int, width: int):
    """Direction d: 0 right, 1 down (the pair is stored at this pixel, its P), 2 left, 3 up
    (stored at the neighbour; this pixel is Q). Returns (valid, oy, ox, py, px, slot)."""
    if d == 0:
        return x + 1 < width, y, x + 1, y, x, 0
    if d == 1:
        return y + 1 < height, y + 1, x, y, x, 1
    if d == 2:
        return x > 0, y, x - 1, y, x - 1, 0
    return y > 0, y - 1, x, y - 1, x, 1


@wp.func
def receiver_alphas(
    pair_t: wp.array4d(dtype=float),
    pair_edge: wp.array4d(dtype=wp.vec3i),
    b: int,
    y: int,
    x: int,
):
    """alpha_d = |t - 1/2| of the pair in direction d if this pixel is that pair's receiver
    (the front pixel if t < 1/2, else the other one), 0 otherwise; and the mask of those pairs."""
    height = pair_t.shape[1]
    width = pair_t.shape[2]
    alpha = wp.vec4(0.0, 0.0, 0.0, 0.0)
    recv = wp.vec4(0.0, 0.0, 0.0, 0.0)
    for d in range(4):
        ok, oy, ox, py, px, slot = pair_of(d, y, x, height, width)
        if ok:
            t = pair_t[b, py, px, slot]
            if t >= 0.0:
                front_is_p = pair_edge[b, py, px, slot][2] == 1
                self_is_front = front_is_p == (d < 2)
                if self_is_front == (t < 0.5):
                    alpha[d] = wp.abs(t - 0.5)
                    recv[d] = 1.0
    return alpha, recv


@wp.func
def blend_weights(alpha: wp.vec4):
    """w_d = alpha_d * max(alpha) / sum(alpha): the pixel takes max(alpha) of its neighbours'
    colours in total, shared in proportion to alpha. Returns (w, max, sum, number of maxima)."""
    m = wp.max(wp.max(alpha[0], alpha[1]), wp.max(alpha[2], alpha[3]))
    s = alpha[0] + alpha[1] + alpha[2] + alpha[3]
    n_max = float(0.0)
    for d in range(4):
        if alpha[d] == m:
            n_max += 1.0
    w = wp.vec4(0.0, 0.0, 0.0, 0.0)
    if s > 0.0:
        w = alpha * (m / s)
    return w, m, s, n_max


@wp.func
def any_pair(pair_t: wp.array4d(dtype=float), b: int, y: int, x: int) -> bool:
    """Whether any of the 4 pairs of pixel (y, x) has a silhouette crossing."""
    if pair_t[b, y, x, 0] >= 0.0 or pair_t[b, y, x, 1] >= 0.0:
        return True
    if x > 0:
        if pair_t[b, y, x - 1, 0] >= 0.0:
            return True
    if y > 0:
        if pair_t[b, y - 1, x, 1] >= 0.0:
            return True
    return False


@wp.kernel
def antialias_fwd(
    color: wp.array3d(dtype=wp.vec3),
    cov: wp.array3d(dtype=float),
    pair_t: wp.array4d(dtype=float),
    pair_edge: wp.array4d(dtype=wp.vec3i),
    chunk: int,
    out_color: wp.array3d(dtype=wp.vec3),
    out_cov: wp.array3d(dtype=float),
):
    """out = in + sum_d w_d (in_neighbour_d - in) for the colour channels and the coverage
    (gather form; see ``antialias.py``). Launch (B, H, ceil(W / chunk))."""
    b, y, cx = wp.tid()
    height = color.shape[1]
    width = color.shape[2]
    x_end = wp.min(width, (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        out_color[b, y, x] = color[b, y, x]
        out_cov[b, y, x] = cov[b, y, x]
        if not any_pair(pair_t, b, y, x):
            continue
        alpha, recv = receiver_alphas(pair_t, pair_edge, b, y, x)
        w, m, s, n_max = blend_weights(alpha)
        for d in range(4):
            if w[d] > 0.0:
                ok, oy, ox, py, px, slot = pair_of(d, y, x, height, width)
                out_color[b, y, x] = out_color[b, y, x] + w[d] * (color[b, oy, ox] - color[b, y, x])
                out_cov[b, y, x] = out_cov[b, y, x] + w[d] * (cov[b, oy, ox] - cov[b, y, x])


@wp.func
def crossing_grad(a: wp.vec2, bb: wp.vec2, pf: wp.vec2, po: wp.vec2, gt: float):
    """Gradient of t = s(pf) / (s(pf) - s(po)), s(P) = cross(b - a, P - a), w.r.t. (a, b)."""
    sf = (bb[0] - a[0]) * (pf[1] - a[1]) - (bb[1] - a[1]) * (pf[0] - a[0])
    so = (bb[0] - a[0]) * (po[1] - a[1]) - (bb[1] - a[1]) * (po[0] - a[0])
    den = sf - so
    inv = 1.0 / (den * den)
    gsf = -so * inv * gt
    gso = sf * inv * gt
    ga = gsf * wp.vec2(bb[1] - pf[1], pf[0] - bb[0]) + gso * wp.vec2(bb[1] - po[1], po[0] - bb[0])
    gb = gsf * wp.vec2(pf[1] - a[1], a[0] - pf[0]) + gso * wp.vec2(po[1] - a[1], a[0] - po[0])
    return ga, gb


@wp.func
def crossing_grad_hom(ha: wp.vec3, hb: wp.vec3, pf: wp.vec2, po: wp.vec2, gt: float):
    """``crossing_grad`` w.r.t. homogeneous endpoints: s(P) = <(P, 1), ha x hb> is cross(b - a,
    P - a) times z_a z_b, which leaves t unchanged; ds / dha = hb x P, ds / dhb = P x ha."""
    pf3 = wp.vec3(pf[0], pf[1], 1.0)
    po3 = wp.vec3(po[0], po[1], 1.0)
    line = wp.cross(ha, hb)
    sf = wp.dot(pf3, line)
    so = wp.dot(po3, line)
    den = sf - so
    inv = 1.0 / (den * den)
    gsf = -so * inv * gt
    gso = sf * inv * gt
    ga = gsf * wp.cross(hb, pf3) + gso * wp.cross(hb, po3)
    gb = gsf * wp.cross(pf3, ha) + gso * wp.cross(po3, ha)
    return ga, gb


@wp.kernel
def antialias_bwd(
    color: wp.array3d(dtype=wp.vec3),
    cov: wp.array3d(dtype=float),
    pair_t: wp.array4d(dtype=float),
    pair_edge: wp.array4d(dtype=wp.vec3i),
    verts: wp.array2d(dtype=wp.vec3),
    hom: wp.array2d(dtype=wp.vec3),
    g_out_color: wp.array3d(dtype=wp.vec3),
    g_out_cov: wp.array3d(dtype=float),
    chunk: int,
    g_verts: wp.array2d(dtype=wp.vec3),
    g_hom: wp.array2d(dtype=wp.vec3),
    g_color: wp.array3d(dtype=wp.vec3),
    g_cov: wp.array3d(dtype=float),
):
    """Adjoint of antialias_fwd. g_color / g_cov in gather form (this pixel as receiver, and
    as donor to each neighbour that receives from it); each pair's crossing gradient goes to
    g_verts (g_hom for an edge with an end nearer than the near plane; both start at 0) once,
    from its receiver."""
    b, y, cx = wp.tid()
    height = color.shape[1]
    width = color.shape[2]
    x_end = wp.min(width, (cx + 1) * chunk)
    for x in range(cx * chunk, x_end):
        g_color[b, y, x] = g_out_color[b, y, x]
        g_cov[b, y, x] = g_out_cov[b, y, x]
        if not any_pair(pair_t, b, y, x):
            continue
        # as donor: neighbour r takes w_r[back] of this pixel's values
        for d in range(4):
            ok, oy, ox, py, px, slot = pair_of(d, y, x, height, width)
            if not ok:
                continue
            if pair_t[b, py, px, slot] < 0.0:
                continue
            alpha_r, recv_r = receiver_alphas(pair_t, pair_edge, b, oy, ox)
            back = (d + 2) % 4
            if recv_r[back] == 0.0:
                continue
            w_r, m_r, s_r, n_r = blend_weights(alpha_r)
            g_color[b, y, x] = g_color[b, y, x] + w_r[back] * g_out_color[b, oy, ox]
            g_cov[b, y, x] = g_cov[b, y, x] + w_r[back] * g_out_cov[b, oy, ox]
        # as receiver
        alpha, recv = receiver_alphas(pair_t, pair_edge, b, y, x)
        if recv[0] + recv[1] + recv[2] + recv[3] == 0.0:
            continue
        w, m, s, n_max = blend_weights(alpha)
        g_w = wp.vec4(0.0, 0.0, 0.0, 0.0)
        for d in range(4):
            if recv[d] != 0.0:
                ok, oy, ox, py, px, slot = pair_of(d, y, x, height, width)
                gw = wp.dot(g_out_color[b, y, x], color[b, oy, ox] - color[b, y, x])
                g_color[b, y, x] = g_color[b, y, x] - w[d] * g_out_color[b, y, x]
                gw += g_out_cov[b, y, x] * (cov[b, oy, ox] - cov[b, y, x])
                g_cov[b, y, x] = g_cov[b, y, x] - w[d] * g_out_cov[b, y, x]
                g_w[d] = gw
        if s <= 0.0:
            continue
        # w_d = alpha_d m / s:  dL/dalpha_j = g_w_j m / s - <g_w, alpha> m / s^2
        #                                     + [alpha_j is a maximum] <g_w, alpha> / (s n_max)
        ga_dot = wp.dot(g_w, alpha)
        for d in range(4):
            if recv[d] == 0.0:
                continue
            g_alpha = g_w[d] * m / s - ga_dot * m / (s * s)
            if alpha[d] == m:
                g_alpha += ga_dot / (s * n_max)
            ok, oy, ox, py, px, slot = pair_of(d, y, x, height, width)
            t = pair_t[b, py, px, slot]
            g_t = g_alpha
            if t < 0.5:
                g_t = -g_alpha
            edge = pair_edge[b, py, px, slot]
            front_y = py
            front_x = px
            other_y = py + slot
            other_x = px + 1 - slot
            if edge[2] == 0:
                front_y = other_y
                front_x = other_x
                other_y = py
                other_x = px
            pf = wp.vec2(float(front_x), float(front_y))
            po = wp.vec2(float(other_x), float(other_y))
            va = verts[b, edge[0]]
            vb = verts[b, edge[1]]
            if is_valid(va) and is_valid(vb):
                ga, gb = crossing_grad(xy(va), xy(vb), pf, po, g_t)
                wp.atomic_add(g_verts, b, edge[0], wp.vec3(ga[0], ga[1], 0.0))
                wp.atomic_add(g_verts, b, edge[1], wp.vec3(gb[0], gb[1], 0.0))
            else:
                ha, hb = crossing_grad_hom(hom[b, edge[0]], hom[b, edge[1]], pf, po, g_t)
                wp.atomic_add(g_hom, b, edge[0], ha)
                wp.atomic_add(g_hom, b, edge[1], hb)
