"""Silhouette antialiasing: soft edges whose gradients move the outline (nvdiffrast's idea).

Method. A hard raster is piecewise constant in the pose, so an image loss gets no gradient from
pixels that an object edge crosses. We blend colours across silhouette edges by how far the edge
lies from the pixel centres, which makes the image a continuous function of the vertex positions:

1. For every pair of 4-neighbour pixels P, Q (Q right of or below P) whose triangles differ and
   do not share a vertex (neighbouring triangles of one surface), the *front* pixel F is the
   covered one, or the nearer one (z-buffer) if both are covered; O is the other. Starting at
   F's triangle we walk along the segment F -> O (at most ``MAX_WALK`` triangles, through the
   mesh's edge adjacency) to the edge where it leaves the triangle; a boundary edge, or an edge
   whose neighbouring triangle folds back in screen space (its third vertex lies on the same
   side of the edge as ours), is a *silhouette* edge. Reaching O's own triangle means there is
   no silhouette between F and O.
2. The silhouette edge (a, b) crosses the segment at t = s(F) / (s(F) - s(O)),
   s(X) = cross(b - a, X - a), t in [0, 1] from F's centre. Along the pair's axis F's pixel is
   covered by the front surface over a length 1/2 + t and O's over t - 1/2: if t < 1/2 the
   front pixel F *receives* alpha = 1/2 - t of O's colour, else O receives alpha = t - 1/2 of
   F's colour.
3. A pixel receiving alphas alpha_d from several of its 4 pairs takes max_d alpha_d in total,
   shared in proportion to alpha_d:  out = C + sum_d w_d (C_d - C),
   w_d = alpha_d max(alpha) / sum(alpha), with C the colours before blending. For a straight
   edge with unit normal n, max(alpha) equals the pixel's exact box-filter coverage,
   1/2 - distance / max(|n_x|, |n_y|) (summing the pairs would count a diagonal edge twice),
   and the result is continuous when the edge crosses a pixel centre: the raster flips exactly
   when the largest incoming alpha reaches 1/2 and the new outgoing ones start at 1/2. So the
   image is continuous in the vertex positions and d out / d t moves colour the right way:
   correct-sign silhouette gradients w.r.t. the edge's screen vertices, hence the pose. The
   colours get their gradients too.
4. A coverage channel (1 where a triangle is visible, 0 elsewhere) blended the same way is the
   soft mask.

Near plane. A triangle clipped at the near plane (``raster.py``) is walked in homogeneous
coordinates (``kernels.clipped_exit``): its visible part is bounded by its three edges and by the
*clip edge*, where it meets the plane. The clip edge is not an object edge, so a walk that leaves
over it ends without a crossing: pixels along a clip edge are not blended and get no silhouette
gradient. The image is discontinuous there (a hard cut, as in a ray caster clipped at the same
plane), and the gradient ignores how the cut moves with the pose; pixels inside a clipped
triangle keep their exact shading and depth gradients (``interpolate.py``). Mesh edges that
cross the plane stay silhouettes where they are: t and its gradient come from the line they
project to, s(X) = <(X, 1), h_a x h_b> with the homogeneous vertices h (``crossing_grad_hom``),
so the gradient reaches the end nearer than the plane too; the fold test for an edge with a
vertex nearer than the plane compares the sides of the plane through the camera centre and
the edge, which is the screen-space test when every vertex lies beyond the plane.

Interior edges between triangles of the same smooth surface are not silhouettes and get no
blending; creases with a colour jump (e.g. box faces) are not antialiased either. The pair test
only sees silhouettes that pass between two pixel centres of different triangle ids, so details
thinner than a pixel are approximate (as in nvdiffrast).

Two implementations with identical outputs: ``antialias`` (Warp: one kernel finds each pair's
silhouette crossing once, one blends, and a hand-written adjoint kernel is attached with
``jax.custom_vjp``) and ``antialias_reference`` (jax.numpy + autodiff, for the tests).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from renderers import interop
from renderers.kernels import MAX_WALK


def _edge_fn(a, b, p):
    """cross(b - a, p - a) with the canonical endpoint order of ``kernels.edge_fn``."""
    first = (a[..., 0] < b[..., 0]) | ((a[..., 0] == b[..., 0]) & (a[..., 1] <= b[..., 1]))
    fwd = (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        p[..., 0] - a[..., 0]
    )
    bwd = (a[..., 0] - b[..., 0]) * (p[..., 1] - b[..., 1]) - (a[..., 1] - b[..., 1]) * (
        p[..., 0] - b[..., 0]
    )
    return jnp.where(first, fwd, -bwd)


def _gather_rows(table, idx):
    """table (B, N, ...) gathered at idx (B, P) -> (B, P, ...)."""
    return jax.vmap(lambda tb, ib: tb[ib])(table, idx)


def _clipped_exits(h, pf, po, near):
    """``kernels.clipped_exit`` for h (B, Np, 3 verts, 3), pf / po (B, Np, 2): (found, t, k)
    with k = 3 for the clip edge."""
    c = jnp.cross(h[..., [1, 2, 0], :], h[..., [2, 0, 1], :])  # edge k: h_{k+1} x h_{k+2}
    det = jnp.sum(h[..., 0, :] * c[..., 0, :], -1)
    sg = jnp.where(det < 0.0, -1.0, 1.0)

    def side(p):
        p3 = jnp.concatenate([p, jnp.ones_like(p[..., :1])], -1)[..., None, :]
        lin = sg[..., None] * jnp.sum(p3 * c, -1)
        clip = sg * det - near * jnp.sum(lin, -1)
        return jnp.concatenate([lin, clip[..., None]], -1)

    lf, lo = side(pf), side(po)
    cand = (lo < 0.0) & (lf >= 0.0) & (det != 0.0)[..., None]
    tk = jnp.where(cand, lf / jnp.where(cand, lf - lo, 1.0), 2.0)
    k = jnp.argmin(tk, axis=-1)
    t = jnp.take_along_axis(tk, k[..., None], -1)[..., 0]
    return jnp.any(cand, axis=-1) & (t <= 1.0) & (k != 3), t, jnp.minimum(k, 2)


def _pair_crossings(
    tri_id, zbuf, verts_scr, faces_b, nbr_b, opp_b, p_yx, q_yx, verts_hom=None, near=0.0
):
    """Silhouette crossings of pairs P -> Q: (hit bool, t float, front_is_p bool), each (B, Np).

    p_yx, q_yx: (Np, 2) int pixel coordinates. faces_b, nbr_b, opp_b: (B, F, 3) per crop.
    verts_hom, near: clipping at the near plane (module docstring); None: no clipping.
    """
    num_b = tri_id.shape[0]
    tp = tri_id[:, p_yx[:, 0], p_yx[:, 1]]
    tq = tri_id[:, q_yx[:, 0], q_yx[:, 1]]
    zp = zbuf[:, p_yx[:, 0], p_yx[:, 1]]
    zq = zbuf[:, q_yx[:, 0], q_yx[:, 1]]
    front_p = (tp >= 0) & ~((tq >= 0) & (zq < zp))
    tf = jnp.where(front_p, tp, tq)
    to = jnp.where(front_p, tq, tp)
    pxy = jnp.stack([p_yx[:, 1], p_yx[:, 0]], -1).astype(jnp.float32)
    qxy = jnp.stack([q_yx[:, 1], q_yx[:, 0]], -1).astype(jnp.float32)
    pf = jnp.where(front_p[..., None], pxy[None], qxy[None])
    po = jnp.where(front_p[..., None], qxy[None], pxy[None])

    fp = _gather_rows(faces_b, jnp.maximum(tp, 0))
    fq = _gather_rows(faces_b, jnp.maximum(tq, 0))
    shared = jnp.any(fp[..., :, None] == fq[..., None, :], axis=(-2, -1))
    active = (tp != tq) & ~((tp >= 0) & (tq >= 0) & shared)
    xy = verts_scr[..., :2]

    def gather_verts(table, idx):
        return _gather_rows(table, idx.reshape(num_b, -1)).reshape(*idx.shape, table.shape[-1])

    def step(_, carry):
        cur, active, hit, t_hit = carry
        fi = _gather_rows(faces_b, cur)  # (B, Np, 3)
        v = gather_verts(xy, fi)
        ks = jnp.arange(3)
        a, b, c = v[..., (ks + 1) % 3, :], v[..., (ks + 2) % 3, :], v
        sc = _edge_fn(a, b, c)
        so = _edge_fn(a, b, po[..., None, :])
        sf = _edge_fn(a, b, pf[..., None, :])
        cand = (so * sc < 0.0) & (sf * sc >= 0.0)
        den = jnp.where(cand, sf - so, 1.0)
        tk = jnp.where(cand, sf / den, 2.0)
        k = jnp.argmin(tk, axis=-1)
        t_best = jnp.take_along_axis(tk, k[..., None], -1)[..., 0]
        found = jnp.any(cand, axis=-1) & (t_best <= 1.0)
        if verts_hom is not None:
            clipped = ~jnp.all(gather_verts(verts_scr, fi)[..., 2] > 0.0, axis=-1)
            h = gather_verts(verts_hom, fi)
            found_h, t_h, k_h = _clipped_exits(h, pf, po, near)
            found = jnp.where(clipped, found_h, found)
            t_best = jnp.where(clipped, t_h, t_best)
            k = jnp.where(clipped, k_h, k)
        n = jnp.take_along_axis(_gather_rows(nbr_b, cur), k[..., None], -1)[..., 0]
        d = jnp.take_along_axis(_gather_rows(opp_b, cur), k[..., None], -1)[..., 0]
        vd = _gather_rows(verts_scr, jnp.maximum(d, 0))
        ak = jnp.take_along_axis(a, k[..., None, None], -2)[..., 0, :]
        bk = jnp.take_along_axis(b, k[..., None, None], -2)[..., 0, :]
        sck = jnp.take_along_axis(sc, k[..., None], -1)[..., 0]
        fold = _edge_fn(ak, bk, vd[..., :2]) * sck > 0.0
        unusable = vd[..., 2] <= 0.0
        if verts_hom is not None:
            hd = _gather_rows(verts_hom, jnp.maximum(d, 0))
            hk = [
                jnp.take_along_axis(h, ((k + j) % 3)[..., None, None], -2)[..., 0, :]
                for j in (1, 2, 0)
            ]
            normal = jnp.cross(hk[0], hk[1])
            fold_h = jnp.sum(hk[2] * normal, -1) * jnp.sum(hd * normal, -1) > 0.0
            fold = jnp.where(unusable | clipped, fold_h, fold)
            unusable = unusable & ~(hd[..., 2] < near)
        silhouette = (n < 0) | unusable | fold
        go_on = active & found & (n != to)
        new_hit = go_on & silhouette
        hit = hit | new_hit
        t_hit = jnp.where(new_hit, t_best, t_hit)
        active = go_on & ~silhouette
        cur = jnp.where(active, n, cur)
        return cur, active, hit, t_hit

    init = (jnp.maximum(tf, 0), active, jnp.zeros_like(active), jnp.zeros(tp.shape, jnp.float32))
    _, _, hit, t_hit = jax.lax.fori_loop(0, MAX_WALK, step, init)
    return hit, t_hit, front_p


def antialias_reference(
    color: jax.Array,
    coverage: jax.Array,
    tri_id: jax.Array,
    zbuf: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    neighbors: jax.Array,
    opposite: jax.Array,
    obj_idx: jax.Array,
    verts_hom: jax.Array | None = None,
    near_m: float = 0.01,
) -> jax.Array:
    """Pure-JAX ``antialias``; same arguments and results."""
    image = jnp.concatenate([color, coverage[..., None]], -1)
    num_b, height, width, _ = image.shape
    faces_b, nbr_b, opp_b = faces[obj_idx], neighbors[obj_idx], opposite[obj_idx]
    zbuf = jax.lax.stop_gradient(zbuf)

    def pairs(ph, pw, step):
        ys, xs = jnp.meshgrid(jnp.arange(ph), jnp.arange(pw), indexing="ij")
        p = jnp.stack([ys.reshape(-1), xs.reshape(-1)], -1)
        res = _pair_crossings(
            tri_id, zbuf, verts_scr, faces_b, nbr_b, opp_b, p, p + step, verts_hom, near_m
        )
        return [a.reshape(num_b, ph, pw) for a in res]

    horiz = pairs(height, width - 1, jnp.array([[0, 1]]))
    vert = pairs(height - 1, width, jnp.array([[1, 0]]))
    # direction d: 0 right / 1 down (pair stored at this pixel), 2 left / 3 up (at the neighbour)
    pad = {
        0: ((0, 0), (0, 0), (0, 1)),
        1: ((0, 0), (0, 1), (0, 0)),
        2: ((0, 0), (0, 0), (1, 0)),
        3: ((0, 0), (1, 0), (0, 0)),
    }
    shift = {0: (0, 1), 1: (1, 0), 2: (0, -1), 3: (-1, 0)}
    padded = jnp.pad(image, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    alphas, colors = [], []
    for d in range(4):
        hit, t, front_p = [jnp.pad(a, pad[d]) for a in (horiz if d in (0, 2) else vert)]
        self_is_front = front_p == (d < 2)
        recv = hit & (self_is_front == (t < 0.5))
        alphas.append(jnp.where(recv, jnp.abs(t - 0.5), 0.0))
        dy, dx = shift[d]
        colors.append(padded[:, 1 + dy : 1 + dy + height, 1 + dx : 1 + dx + width])
    alpha = jnp.stack(alphas, -1)  # (B, H, W, 4)
    m = jnp.max(alpha, -1, keepdims=True)
    s = jnp.sum(alpha, -1, keepdims=True)
    w = alpha * m / jnp.where(s > 0.0, s, 1.0)
    out = image
    for d in range(4):
        out = out + w[..., d : d + 1] * (colors[d] - image)
    return out[..., :-1], out[..., -1]


@jax.custom_vjp
def _blend_warp(color, cov, verts_scr, verts_hom, pair_t, pair_edge):
    return interop.antialias_fwd_ffi(color, cov, pair_t, pair_edge)


def _blend_fwd(color, cov, verts_scr, verts_hom, pair_t, pair_edge):
    out = interop.antialias_fwd_ffi(color, cov, pair_t, pair_edge)
    return out, (color, cov, verts_scr, verts_hom, pair_t, pair_edge)


def _blend_bwd(res, g):
    color, cov, verts_scr, verts_hom, pair_t, pair_edge = res
    g_color, g_cov = g
    g_verts, g_hom, g_color, g_cov = interop.antialias_bwd_ffi(
        color,
        cov,
        pair_t,
        pair_edge,
        verts_scr,
        g_color.astype(jnp.float32),
        g_cov.astype(jnp.float32),
        verts_hom,
    )
    return g_color, g_cov, g_verts, g_hom, None, None


_blend_warp.defvjp(_blend_fwd, _blend_bwd)


def antialias(
    color: jax.Array,
    coverage: jax.Array,
    tri_id: jax.Array,
    zbuf: jax.Array,
    verts_scr: jax.Array,
    faces: jax.Array,
    neighbors: jax.Array,
    opposite: jax.Array,
    obj_idx: jax.Array,
    verts_hom: jax.Array | None = None,
    near_m: float = 0.01,
) -> tuple[jax.Array, jax.Array]:
    """Blend colours and coverage across silhouette edges (see module docstring).

    Args:
      color: (B, H, W, 3) float32 before blending (background filled in), differentiable.
      coverage: (B, H, W) float32, usually ``tri_id >= 0``, differentiable.
      tri_id, zbuf: (B, H, W) from ``raster.rasterize`` (no gradient).
      verts_scr: (B, V, 3) float32 screen vertices, differentiable in (x, y).
      faces, neighbors, opposite: (O, F, 3) int32 (``MeshBatch.faces`` / ``face_neighbors`` /
        ``face_opposite``); obj_idx (B,) int32.
      verts_hom, near_m: what ``raster.rasterize`` clipped with (verts_hom (B, V, 3) float32,
        differentiable); None: it did not clip.
    Returns:
      color (B, H, W, 3), coverage (B, H, W): antialiased (the soft mask from the coverage).
    """
    near = near_m
    if verts_hom is None:
        verts_hom, near = jax.lax.stop_gradient(verts_scr), interop.NO_CLIP
    pair_t, pair_edge = interop.silhouette_pairs_ffi(
        tri_id,
        jax.lax.stop_gradient(zbuf),
        jax.lax.stop_gradient(verts_scr),
        faces,
        neighbors,
        opposite,
        obj_idx,
        jax.lax.stop_gradient(verts_hom),
        near,
    )
    return _blend_warp(
        color.astype(jnp.float32),
        coverage.astype(jnp.float32),
        verts_scr,
        verts_hom,
        pair_t,
        pair_edge,
    )
