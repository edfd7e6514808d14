"""The pose update that explains a flow: Gauss-Newton on the render's 3D points (beyond the paper).

The paper's MARN regresses the update (dq, dc, dz) from its features. MARN's FlowNetS already
predicts where every rendered pixel moves in the real crop, and the render knows each of those
pixels' 3D point. So the update can also be *solved*: find the rigid motion of the object that
carries every rendered point to where the flow says it lands,

    min over (omega, v)  sum_p w_p rho(|| pi(K_crop X'_p) - (u_p + f_p) ||^2),
    X'_p = exp(omega) dR (X_p - t) + t + dt,

with X_p the camera-frame point behind rendered pixel u_p (its depth, back-projected through
K_crop), f_p the flow render -> real at u_p (pixels), (R, t) the pose the render was made at,
and rho a Huber loss of `robust_px`. The new pose is R' = dR R (a camera-frame rotation about
the object's origin, as `geometry.marn_update`'s) and t' = t + dt. Solved by `iterations`
damped Gauss-Newton steps (Levenberg's damping, relative to the normal matrix's mean diagonal),
the translation step in units of the current depth so both blocks are O(1); each step is
differentiable, so L_ref's gradient reaches the flow (and FlowNetS) through the solve.

Where the flow is exact (a rigid motion of the render), the solve recovers that motion; where it
is the net's, it is the least-squares pose of its correspondences, which is where MARN reads
rotation and depth from the flow instead of learning to regress them. Pure jax.numpy, jit/vmap
safe: instances with fewer than `min_pixels` usable pixels, or a non-finite solve, keep their
input pose and are marked invalid; everything returned is finite.

What it needs (`bench/flow_pose.py`, configs/tiny's 64 px zoom-in crops, validation split,
ratio L_ref / L_ref_input after 1 / 3 iterations; bench/NOTES.md, 2026-12-20 (second)): the
exact flow gives 0.09 / 0.03, so the chain crop -> render -> flow -> solve is consistent; a
flow that underestimates every motion by 30 % still converges (0.69 / 0.37), but smooth
errors of 1 px give 0.79 / 0.58 and of 2 px 1.09 / 0.94, depth being what they spoil (a
divergence of the field reads as a change of scale); a FlowNetS pre-trained for 6,000 steps
(0.40 of zero flow's end-point error, ~4 px) gives 1.45 / 2.65, and 0.83 / 0.86 with t_z kept.
So `pipeline.pose_update` stays "regress" where nets start from random weights.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxpose import geometry
from jaxpose.flow import backproject_depth, pixel_grid


def pose_from_flow(
    depth: Array,
    K_crop: Array,
    R: Array,
    t: Array,
    flow: Array,
    weight: Array | None = None,
    iterations: int = 8,
    damping: float = 1e-3,
    robust_px: float = 2.0,
    min_pixels: int = 16,
    solve_depth: bool = True,
) -> tuple[Array, Array, Array]:
    """The pose (R', t') whose projection of the render's points matches render pixel + flow.

    depth (N, H, W) metres of the render at (R (N, 3, 3), t (N, 3) metres) through K_crop
    (N, 3, 3), 0 off the object; flow (N, H, W, 2) pixels render -> real, (dx, dy) as
    FlowNetS's; weight (N, H, W) >= 0 per-pixel weights (None: 1 on the rendered pixels).
    `solve_depth=False` keeps t_z: along the viewing ray a flow field only scales, so depth is
    the direction a noisy flow constrains least (bench/NOTES.md, 2026-12-20, second).
    Returns R' (N, 3, 3), t' (N, 3) and ok (N,) bool (enough usable pixels and a finite
    solve; where False, the input pose).
    """
    n, h, w = depth.shape
    f32 = jnp.result_type(depth, R, t, flow, jnp.float32)  # float64 where the inputs are
    depth, K_crop = depth.astype(f32), K_crop.astype(f32)
    R, t, flow = R.astype(f32), t.astype(f32), flow.astype(f32)
    free = jnp.asarray([1.0] * 5 + [1.0 if solve_depth else 0.0], f32)
    usable = (depth > 0) & jnp.all(jnp.isfinite(flow), axis=-1)
    wgt = jnp.ones_like(depth) if weight is None else jnp.asarray(weight, f32)
    wgt = jnp.where(usable & jnp.isfinite(wgt), jnp.maximum(wgt, 0.0), 0.0).reshape(n, -1)
    flow = jnp.where(usable[..., None], flow, 0.0)

    uv = pixel_grid(n, h, w, f32)
    Y = (backproject_depth(depth, K_crop) - t[:, None, None, :]).reshape(n, -1, 3)  # X_p - t
    target = (uv + flow).reshape(n, -1, 2)
    z_unit = jnp.maximum(t[:, 2], 1e-3)  # the translation step's unit (metres)
    eye6 = jnp.eye(6, dtype=f32)

    def step(state, _):
        dR, dt = state
        Yr = jnp.einsum("nij,npj->npi", dR, Y)
        Xp = Yr + (t + dt)[:, None, :]
        p = jnp.einsum("nij,npj->npi", K_crop, Xp)
        z = jnp.maximum(p[..., 2:], 1e-6)
        proj = p[..., :2] / z
        r = proj - target  # (N, P, 2)
        # d proj / d X = (K[:2] - proj K[2]) / z, (N, P, 2, 3)
        J_x = (K_crop[:, None, :2, :] - proj[..., None] * K_crop[:, None, 2:3, :]) / z[..., None]
        J_rot = -jnp.einsum("npij,npjk->npik", J_x, geometry.skew(Yr))  # left so(3) increment
        J_tr = J_x * z_unit[:, None, None, None]
        J = jnp.concatenate([J_rot, J_tr], -1)  # (N, P, 2, 6)
        norm = geometry.safe_norm(r, axis=-1)
        wr = wgt * jnp.minimum(1.0, robust_px / jnp.maximum(norm, 1e-9))  # Huber IRLS
        H = jnp.einsum("np,npik,npil->nkl", wr, J, J)
        g = jnp.einsum("np,npik,npi->nk", wr, J, r)
        lam = damping * jnp.trace(H, axis1=-2, axis2=-1) / 6.0 + 1e-9
        delta = -jnp.linalg.solve(H + lam[:, None, None] * eye6[None], g[..., None])[..., 0]
        delta = delta * free[None]
        delta = jnp.where(jnp.all(jnp.isfinite(delta), -1, keepdims=True), delta, 0.0)
        dR = geometry.axis_angle_to_rotmat(delta[:, :3]) @ dR
        dt = dt + delta[:, 3:] * z_unit[:, None]
        return (dR, dt), None

    init = (jnp.broadcast_to(jnp.eye(3, dtype=f32), (n, 3, 3)), jnp.zeros((n, 3), f32))
    (dR, dt), _ = jax.lax.scan(step, init, None, length=iterations)
    R_new, t_new = dR @ R, t + dt
    ok = (jnp.sum(wgt > 0, axis=-1) >= min_pixels) & jnp.all(jnp.isfinite(t_new), -1)
    ok = ok & jnp.all(jnp.isfinite(R_new), axis=(-2, -1))
    R_new = jnp.where(ok[:, None, None], R_new, R)
    t_new = jnp.where(ok[:, None], t_new, t)
    return R_new, t_new, ok
