"""Rigid-body and camera geometry in pure jax.numpy.

Conventions (fixed for the whole project):
- Quaternions `(..., 4)` are (w, x, y, z), Hamilton product, active rotations:
  `quat_to_rotmat(q1 * q2) == quat_to_rotmat(q1) @ quat_to_rotmat(q2)`.
- Poses map object to camera, `x_cam = R x_obj + t` ("T_cam_obj"), metres.
- Pixel (row i, col j) has its centre at image coordinates (x=j, y=i) (OpenCV / BOP).
- Intrinsics `K (..., 3, 3)` in pixels.

Every function is batched over leading axes (leading shapes broadcast explicitly, so
`jax_numpy_rank_promotion="raise"` is respected), differentiable, safe under `jit`/`vmap`, and
returns finite values (with a validity mask where a result can be meaningless) for degenerate
inputs: zero quaternions, points at or behind the camera plane, empty point sets.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "axis_angle_to_rotmat",
    "box_corners",
    "center_from_translation",
    "compose_rotations",
    "intrinsics_for_crop",
    "intrinsics_for_resize",
    "invert_transform",
    "make_transform",
    "marn_update",
    "project_box",
    "project_points",
    "quat_multiply",
    "quat_normalize",
    "quat_to_rotmat",
    "ray_rotation",
    "rot6d_to_rotmat",
    "rotation_error_deg",
    "rotmat_to_quat",
    "safe_norm",
    "split_transform",
    "transform_points",
    "translation_error_m",
    "translation_from_center",
]

# Squared norms below this count as zero (quaternions, axis-angle vectors, distances).
_TINY = 1e-12
# Default depth below which a point is "at or behind the camera" (metres).
DEPTH_EPS_M = 1e-6


def _check_last(name: str, x: Array, dims: tuple[int, ...]) -> None:
    nd = len(dims)
    if x.ndim < nd or tuple(x.shape[x.ndim - nd :]) != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def _float(x: ArrayLike) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _broadcast_batch(*pairs: tuple[Array, int]) -> list[Array]:
    """Broadcasts the leading (batch) axes of arrays; each pair is (array, number of core axes)."""
    shapes = [a.shape[: a.ndim - core] for a, core in pairs]
    batch = jnp.broadcast_shapes(*shapes)
    return [jnp.broadcast_to(a, batch + a.shape[a.ndim - core :]) for a, core in pairs]


def safe_norm(x: ArrayLike, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm along `axis` with a finite (zero) gradient at x = 0.

    `jnp.linalg.norm` has a NaN gradient at zero; the where-trick keeps both branches finite.
    """
    x = _float(x)
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    small = sq < _TINY
    return jnp.where(small, 0.0, jnp.sqrt(jnp.where(small, 1.0, sq)))


# ----------------------------------------------------------------------------- rotations


def quat_normalize(q: ArrayLike) -> Array:
    """Unit quaternion `(..., 4)` (w, x, y, z); |q| ~ 0 gives identity (1, 0, 0, 0), finite grad."""
    q = _float(q)
    _check_last("q", q, (4,))
    sq = jnp.sum(q * q, axis=-1, keepdims=True)
    small = sq < _TINY
    identity = jnp.zeros_like(q).at[..., 0].set(1.0)
    q_safe = jnp.where(small, identity, q)
    return q_safe / jnp.sqrt(jnp.where(small, 1.0, sq))


def quat_to_rotmat(q: ArrayLike) -> Array:
    """Rotation matrix `(..., 3, 3)` of a quaternion `(..., 4)` (w, x, y, z), any scale.

    The quaternion is normalised first; a (near) zero quaternion gives the identity with a
    finite gradient. q and -q give the same matrix.
    """
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotmat_to_quat(R: ArrayLike) -> Array:
    """Unit quaternion `(..., 4)` (w, x, y, z) with w >= 0 of a rotation matrix `(..., 3, 3)`.

    Branch-free Shepperd method: the largest of (w, x, y, z) is computed from the diagonal and
    the rest from off-diagonal sums, which stays accurate near 180 degrees. Square roots are
    clamped so gradients are finite for any input.
    """
    R = _float(R)
    _check_last("R", R, (3, 3))
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2) for a rotation matrix.
    diag = jnp.stack(
        [
            1 + r00 + r11 + r22,
            1 + r00 - r11 - r22,
            1 - r00 + r11 - r22,
            1 - r00 - r11 + r22,
        ],
        axis=-1,
    )
    s = 2.0 * jnp.sqrt(jnp.maximum(diag, 1e-8))  # 4 |component| of each candidate
    s0, s1, s2, s3 = jnp.moveaxis(s, -1, 0)
    d21, d02, d10 = r21 - r12, r02 - r20, r10 - r01
    p01, p02, p12 = r01 + r10, r02 + r20, r12 + r21
    cand = jnp.stack(
        [
            jnp.stack([s0 / 4, d21 / s0, d02 / s0, d10 / s0], axis=-1),
            jnp.stack([d21 / s1, s1 / 4, p01 / s1, p02 / s1], axis=-1),
            jnp.stack([d02 / s2, p01 / s2, s2 / 4, p12 / s2], axis=-1),
            jnp.stack([d10 / s3, p02 / s3, p12 / s3, s3 / 4], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    best = jnp.argmax(diag, axis=-1)
    onehot = jax.nn.one_hot(best, 4, dtype=R.dtype)
    q = jnp.sum(cand * onehot[..., :, None], axis=-2)
    q = jnp.where(q[..., :1] < 0, -q, q)
    return quat_normalize(q)


def rot6d_to_rotmat(x: ArrayLike) -> Array:
    """Rotation matrix `(..., 3, 3)` of the continuous 6D representation `(..., 6)` (Zhou et
    al., "On the Continuity of Rotation Representations in Neural Networks", CVPR 2019).

    x = (a1, a2), two 3-vectors; Gram-Schmidt gives the matrix's first two columns
    b1 = a1 / |a1|, b2 = (a2 - (b1 . a2) b1) / |...|, and b3 = b1 x b2. Unlike a quaternion,
    whose double cover forces a network that maps views to rotations to jump somewhere on
    SO(3), this map has a continuous right inverse (x = the first two columns). Degenerate
    inputs (a1 ~ 0, or a2 parallel to a1) fall back to the canonical axes: finite values and
    gradients for any x, and x = (1, 0, 0, 0, 1, 0) is the identity.
    """
    x = _float(x)
    _check_last("x", x, (6,))
    a1, a2 = x[..., :3], x[..., 3:]
    e1 = jnp.zeros_like(a1).at[..., 0].set(1.0)
    e2 = jnp.zeros_like(a1).at[..., 1].set(1.0)

    def unit(v, fallback):
        sq = jnp.sum(v * v, axis=-1, keepdims=True)
        small = sq < _TINY
        return jnp.where(small, fallback, v) / jnp.sqrt(jnp.where(small, 1.0, sq))

    b1 = unit(a1, e1)
    # a fallback for b2 orthogonal to b1: e2 made orthogonal, or e1 when b1 is along e2
    f = jnp.where(jnp.abs(b1[..., 1:2]) > 0.9, e1, e2)
    f = unit(f - jnp.sum(b1 * f, axis=-1, keepdims=True) * b1, e2)
    b2 = unit(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1, f)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Hamilton product `(..., 4)` (w, x, y, z): R(q1 * q2) = R(q1) @ R(q2). Not normalised."""
    q1, q2 = _float(q1), _float(q2)
    _check_last("q1", q1, (4,))
    _check_last("q2", q2, (4,))
    q1, q2 = _broadcast_batch((q1, 1), (q2, 1))
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def compose_rotations(R1: ArrayLike, R2: ArrayLike) -> Array:
    """R1 @ R2 `(..., 3, 3)` (apply R2 first), leading axes broadcast."""
    R1, R2 = _float(R1), _float(R2)
    _check_last("R1", R1, (3, 3))
    _check_last("R2", R2, (3, 3))
    R1, R2 = _broadcast_batch((R1, 2), (R2, 2))
    return R1 @ R2


def skew(v: ArrayLike) -> Array:
    """The cross-product matrix `(..., 3, 3)` of `v (..., 3)`: skew(a) @ b = a x b."""
    v = _float(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def axis_angle_to_rotmat(rotvec: ArrayLike) -> Array:
    """Rotation matrix `(..., 3, 3)` of a rotation vector `(..., 3)` (axis * angle, radians).

    Rodrigues' formula with a Taylor branch near zero, finite gradient everywhere.
    """
    v = _float(rotvec)
    _check_last("rotvec", v, (3,))
    sq = jnp.sum(v * v, axis=-1)
    small = sq < 1e-8
    sq_safe = jnp.where(small, 1.0, sq)
    theta = jnp.sqrt(sq_safe)
    a = jnp.where(small, 1.0 - sq / 6.0, jnp.sin(theta) / theta)  # sin(t) / t
    b = jnp.where(small, 0.5 - sq / 24.0, (1.0 - jnp.cos(theta)) / sq_safe)  # (1-cos t) / t^2
    Kx = skew(v)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=v.dtype), Kx.shape)
    return eye + a[..., None, None] * Kx + b[..., None, None] * (Kx @ Kx)


# ----------------------------------------------------------------------------- transforms


def make_transform(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous transform `(..., 4, 4)` from R `(..., 3, 3)` and t `(..., 3)`."""
    R, t = _float(R), _float(t)
    _check_last("R", R, (3, 3))
    _check_last("t", t, (3,))
    R, t = _broadcast_batch((R, 2), (t, 1))
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def split_transform(T: ArrayLike) -> tuple[Array, Array]:
    """(R `(..., 3, 3)`, t `(..., 3)`) of a homogeneous transform `(..., 4, 4)`."""
    T = _float(T)
    _check_last("T", T, (4, 4))
    return T[..., :3, :3], T[..., :3, 3]


def invert_transform(T: ArrayLike) -> Array:
    """Inverse `(..., 4, 4)` of a rigid transform (R^T, -R^T t); assumes R is a rotation."""
    R, t = split_transform(T)
    Rt = jnp.swapaxes(R, -1, -2)
    return make_transform(Rt, -(Rt @ t[..., :, None])[..., 0])


def transform_points(R: ArrayLike, t: ArrayLike, x: ArrayLike) -> Array:
    """R x + t for points x `(..., N, 3)` with R `(..., 3, 3)`, t `(..., 3)`; N may be 0."""
    R, t, x = _float(R), _float(t), _float(x)
    _check_last("R", R, (3, 3))
    _check_last("t", t, (3,))
    _check_last("x", x, (3,))
    if x.ndim < 2:
        raise ValueError(f"x: expected shape (..., N, 3), got {tuple(x.shape)}")
    R, t, x = _broadcast_batch((R, 2), (t, 1), (x, 2))
    return x @ jnp.swapaxes(R, -1, -2) + t[..., None, :]


# ----------------------------------------------------------------------------- camera


def ray_rotation(c_px: ArrayLike, K: ArrayLike) -> Array:
    """The smallest rotation `(..., 3, 3)` that turns the optical axis onto the viewing ray
    through the pixel c_px `(..., 2)` of K `(..., 3, 3)`.

    An allocentric rotation R_allo (the object's rotation as seen along its own viewing ray,
    the view a camera turned to look at it would have) is egocentric as
    R_ego = ray_rotation(c, K) @ R_allo: an object's appearance depends on R_allo alone, up to
    the turn of the camera, wherever it is in the image (Kundu et al., 3D-RCNN, CVPR 2018).
    The rotation's axis lies in the image plane (e_z x ray); the principal point gives the
    identity. Rays always point forward (z > 0), so Rodrigues' formula with 1 / (1 + cos)
    stays finite.
    """
    c_px = _float(c_px)
    _check_last("c_px", c_px, (2,))
    ray = translation_from_center(c_px, jnp.ones(c_px.shape[:-1], c_px.dtype), K)  # z = 1
    ray = ray / safe_norm(ray, axis=-1, keepdims=True)
    v = jnp.stack([-ray[..., 1], ray[..., 0], jnp.zeros_like(ray[..., 0])], axis=-1)  # e_z x ray
    vx = skew(v)
    k = (1.0 / (1.0 + ray[..., 2]))[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=ray.dtype), vx.shape)
    return eye + vx + k * (vx @ vx)


def project_points(K: ArrayLike, x_cam: ArrayLike, eps: float = DEPTH_EPS_M) -> tuple[Array, Array]:
    """Pinhole projection of camera-frame points.

    Args:
      K: `(..., 3, 3)` intrinsics, pixels.
      x_cam: `(..., N, 3)` points in the camera frame, metres (N may be 0).
      eps: depth (metres) at or below which a point counts as behind the camera.

    Returns:
      uv: `(..., N, 2)` pixel coordinates (x right, y down, pixel centres at integers). For
        z <= eps the depth is replaced by eps, so uv stays finite (possibly huge, and with no
        meaning: mask it with `valid`).
      valid: `(..., N)` bool, z > eps.
    """
    K, x_cam = _float(K), _float(x_cam)
    _check_last("K", K, (3, 3))
    _check_last("x_cam", x_cam, (3,))
    if x_cam.ndim < 2:
        raise ValueError(f"x_cam: expected shape (..., N, 3), got {tuple(x_cam.shape)}")
    K, x_cam = _broadcast_batch((K, 2), (x_cam, 2))
    z = x_cam[..., 2]
    valid = z > eps
    z_safe = jnp.where(valid, z, eps)
    xn = x_cam[..., 0] / z_safe
    yn = x_cam[..., 1] / z_safe
    fx, s, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]
    fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
    u = fx * xn + s * yn + cx
    v = fy * yn + cy
    return jnp.stack([u, v], axis=-1), valid


def translation_from_center(c_px: ArrayLike, t_z_m: ArrayLike, K: ArrayLike) -> Array:
    """Eq. 1: translation `(..., 3)` m from the projected centre c `(..., 2)` px and t_z `(...)` m.

    t_x = (c_x - p_x) t_z / f_x, t_y = (c_y - p_y) t_z / f_y (the skew K[0, 1], zero in
    practice, is honoured so this is the exact inverse of `project_points`).
    """
    c_px, t_z_m, K = _float(c_px), _float(t_z_m), _float(K)
    _check_last("c_px", c_px, (2,))
    _check_last("K", K, (3, 3))
    c_px, t_z_m, K = _broadcast_batch((c_px, 1), (t_z_m, 0), (K, 2))
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    yn = (c_px[..., 1] - cy) / fy
    xn = (c_px[..., 0] - cx - s * yn) / fx
    return jnp.stack([xn * t_z_m, yn * t_z_m, t_z_m], axis=-1)


def center_from_translation(
    t: ArrayLike, K: ArrayLike, eps: float = DEPTH_EPS_M
) -> tuple[Array, Array]:
    """Inverse of eq. 1: (c_px `(..., 2)` projected origin, pixels; t_z_m `(...)` metres).

    For t_z <= eps the centre is computed with depth eps (finite); t_z_m is returned unchanged.
    """
    t = _float(t)
    _check_last("t", t, (3,))
    uv, _ = project_points(K, t[..., None, :], eps=eps)
    return uv[..., 0, :], t[..., 2]


def box_corners(bbox_min: ArrayLike, bbox_max: ArrayLike) -> Array:
    """The 8 corners `(..., 8, 3)` of an axis-aligned box in the object frame (metres).

    Corner k takes max x if k & 4, max y if k & 2, max z if k & 1 (else the minimum).
    """
    lo, hi = _float(bbox_min), _float(bbox_max)
    _check_last("bbox_min", lo, (3,))
    _check_last("bbox_max", hi, (3,))
    lo, hi = _broadcast_batch((lo, 1), (hi, 1))
    bits = jnp.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=bool)
    shape = lo.shape[:-1] + (8, 3)
    hi8 = jnp.broadcast_to(hi[..., None, :], shape)
    lo8 = jnp.broadcast_to(lo[..., None, :], shape)
    return jnp.where(jnp.broadcast_to(bits, shape), hi8, lo8)


def project_box(
    K: ArrayLike, R: ArrayLike, t: ArrayLike, corners: ArrayLike
) -> tuple[Array, Array]:
    """Projects object-frame box corners `(..., 8, 3)` at pose (R, t).

    Returns (uv `(..., 8, 2)` pixels, valid `(..., 8)` bool), as `project_points`.
    """
    corners = _float(corners)
    _check_last("corners", corners, (8, 3))
    return project_points(K, transform_points(R, t, corners))


def marn_update(
    R: ArrayLike,
    t: ArrayLike,
    dq: ArrayLike,
    dc_px: ArrayLike,
    dt_z_m: ArrayLike,
    K: ArrayLike,
) -> tuple[Array, Array]:
    """MARN pose update: c_new = c + dc, t_z,new = t_z + dt_z, R_new = R(dq) R, t_new by eq. 1.

    Args:
      R: `(..., 3, 3)`, t: `(..., 3)` metres, the current pose (T_cam_obj).
      dq: `(..., 4)` rotation delta (w, x, y, z), normalised here (zero -> no rotation).
      dc_px: `(..., 2)` pixel shift of the projected object centre (in the camera of K).
      dt_z_m: `(...)` depth change, metres.
      K: `(..., 3, 3)` intrinsics of the image in which c is measured.

    Returns:
      (R_new `(..., 3, 3)`, t_new `(..., 3)`). Translations with t_z <= 0 stay finite; the
      caller masks them.
    """
    R, t, K = _float(R), _float(t), _float(K)
    c_px, t_z = center_from_translation(t, K)
    dc_px, dt_z_m = _float(dc_px), _float(dt_z_m)
    _check_last("dc_px", dc_px, (2,))
    c_new = c_px + dc_px
    t_z_new = t_z + dt_z_m
    R_new = compose_rotations(quat_to_rotmat(dq), R)
    t_new = translation_from_center(c_new, t_z_new, K)
    return R_new, t_new


# ----------------------------------------------------------------------------- errors


def rotation_error_deg(R_a: ArrayLike, R_b: ArrayLike) -> Array:
    """Geodesic angle `(...)` in degrees between rotations `(..., 3, 3)`, in [0, 180].

    Uses atan2(|sin|, cos) of the relative rotation instead of arccos((tr - 1) / 2): the same
    angle, but accurate near 0 in float32 (arccos loses ~0.03 deg there) and with a finite
    gradient everywhere (the sine part uses a safe norm).
    """
    R_a, R_b = _float(R_a), _float(R_b)
    _check_last("R_a", R_a, (3, 3))
    _check_last("R_b", R_b, (3, 3))
    R_a, R_b = _broadcast_batch((R_a, 2), (R_b, 2))
    M = jnp.swapaxes(R_a, -1, -2) @ R_b
    cos = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0)
    axis2 = jnp.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * safe_norm(axis2, axis=-1)
    return jnp.degrees(jnp.arctan2(sin, cos))


def translation_error_m(t_a: ArrayLike, t_b: ArrayLike) -> Array:
    """Euclidean distance `(...)` between translations `(..., 3)`, metres; finite gradient at 0."""
    t_a, t_b = _float(t_a), _float(t_b)
    _check_last("t_a", t_a, (3,))
    _check_last("t_b", t_b, (3,))
    t_a, t_b = _broadcast_batch((t_a, 1), (t_b, 1))
    return safe_norm(t_a - t_b, axis=-1)


# ----------------------------------------------------------------------------- intrinsics


def _hw(x: Sequence[int] | ArrayLike, name: str) -> Array:
    a = _float(x)
    if a.shape[-1:] != (2,):
        raise ValueError(f"{name}: expected (height, width), got shape {tuple(a.shape)}")
    return a


def intrinsics_for_resize(
    K: ArrayLike, in_hw: Sequence[int] | ArrayLike, out_hw: Sequence[int] | ArrayLike
) -> Array:
    """Intrinsics `(..., 3, 3)` of an image resized from in_hw to out_hw (each (height, width)).

    cv2.resize maps pixel coordinates as x' = (x + 0.5) s_x - 0.5 with s_x = W_out / W_in (same
    for y), so f' = f s, c' = (c + 0.5) s - 0.5 and the skew scales with s_x. The 3D camera is
    unchanged: a pose in the resized image's camera is the same pose in the original one.
    """
    K = _float(K)
    _check_last("K", K, (3, 3))
    in_hw, out_hw = _broadcast_batch((_hw(in_hw, "in_hw"), 1), (_hw(out_hw, "out_hw"), 1))
    s = (out_hw / in_hw).astype(K.dtype)  # (..., 2) as (s_y, s_x)
    s_y, s_x = s[..., 0], s[..., 1]
    s_x, s_y, K = _broadcast_batch((s_x, 0), (s_y, 0), (K, 2))
    row0 = K[..., 0, :] * s_x[..., None]
    row0 = row0.at[..., 2].add(0.5 * s_x - 0.5)
    row1 = K[..., 1, :] * s_y[..., None]
    row1 = row1.at[..., 2].add(0.5 * s_y - 0.5)
    return jnp.stack([row0, row1, K[..., 2, :]], axis=-2)


def intrinsics_for_crop(K: ArrayLike, top_left_xy: ArrayLike) -> Array:
    """Intrinsics `(..., 3, 3)` of a crop whose pixel (0, 0) is pixel top_left_xy `(..., 2)` (x, y).

    c' = c - top_left; focal lengths and skew are unchanged.
    """
    K, tl = _float(K), _float(top_left_xy)
    _check_last("K", K, (3, 3))
    _check_last("top_left_xy", tl, (2,))
    K, tl = _broadcast_batch((K, 2), (tl, 1))
    tl = tl.astype(K.dtype)
    return K.at[..., 0, 2].add(-tl[..., 0]).at[..., 1, 2].add(-tl[..., 1])
