"""jaxpose.geometry against float64 numpy / scipy references, finite differences, cv2 pixels."""

import itertools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import all_finite, np_gram_schmidt, np_ray_rotation
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from jaxpose import geometry as g

RNG = np.random.default_rng(1234)


def _quats(n, rng=RNG):
    return rng.normal(size=(n, 4))


def _scipy_R(q_wxyz):
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]]).as_matrix()


def _K(fx=520.0, fy=510.0, cx=318.3, cy=241.7, s=0.0):
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _np_project(K, x):
    y = x @ K.T
    return y[..., :2] / y[..., 2:]


def _rand_pose(n, rng=RNG):
    R = Rotation.random(n, random_state=rng.integers(1 << 30)).as_matrix()
    t = np.stack(
        [rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.4, 1.5, n)], -1
    )
    return R, t


# ----------------------------------------------------------------------------- quaternions


def test_quat_to_rotmat_matches_scipy_and_is_sign_and_scale_invariant():
    q = _quats(64)
    ref = _scipy_R(q)
    with jax.enable_x64(True):
        R = np.asarray(g.quat_to_rotmat(jnp.asarray(q)))
        R_neg = np.asarray(g.quat_to_rotmat(jnp.asarray(-3.0 * q)))
    np.testing.assert_allclose(R, ref, atol=1e-12)
    np.testing.assert_allclose(R_neg, ref, atol=1e-12)
    R32 = np.asarray(g.quat_to_rotmat(q.astype(np.float32)))
    assert R32.dtype == np.float32
    np.testing.assert_allclose(R32, ref, atol=2e-6)


def test_quat_to_rotmat_batched_leading_axes():
    q = _quats(6).reshape(2, 3, 4)
    R = np.asarray(g.quat_to_rotmat(q.astype(np.float32)))
    assert R.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(R.reshape(6, 3, 3), _scipy_R(q.reshape(6, 4)), atol=2e-6)


def test_rotmat_to_quat_round_trip_and_w_nonnegative():
    q = _quats(200)
    # Include rotations by (almost) 180 degrees, where w ~ 0 and naive formulas break.
    q[:20, 0] = 0.0
    q[20:40, 0] = 1e-4
    q_unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    with jax.enable_x64(True):
        q_back = np.asarray(g.rotmat_to_quat(jnp.asarray(_scipy_R(q))))
    assert np.all(q_back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=-1), 1.0, atol=1e-12)
    # Equal up to the global sign (the sign is fixed by w >= 0 except when w == 0).
    dots = np.abs(np.sum(q_back * q_unit, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-10)
    np.testing.assert_allclose(_scipy_R(q_back), _scipy_R(q), atol=1e-10)
    # Where w is clearly non-zero, the quaternion itself is canonical.
    canon = q_unit * np.sign(q_unit[:, :1])
    np.testing.assert_allclose(q_back[40:], canon[40:], atol=1e-10)


def test_rotmat_to_quat_float32_identity_and_half_turns():
    R = np.stack(
        [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    )
    q = np.asarray(g.rotmat_to_quat(R.astype(np.float32)))
    ref = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(np.abs(q), ref, atol=1e-4)


def test_rot6d_to_rotmat_matches_gram_schmidt_and_inverts_the_first_two_columns():
    x = RNG.normal(size=(4, 5, 6))
    R = np.asarray(g.rot6d_to_rotmat(x), np.float64)
    np.testing.assert_allclose(R, np_gram_schmidt(x), atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    # the continuous right inverse: a rotation's first two columns give it back, at any scale
    Rs = Rotation.random(7, random_state=3).as_matrix()
    x6 = np.concatenate([3.0 * Rs[..., 0], 0.5 * Rs[..., 1] + 0.2 * Rs[..., 0]], -1)
    np.testing.assert_allclose(g.rot6d_to_rotmat(x6), Rs, atol=2e-6)
    np.testing.assert_allclose(g.rot6d_to_rotmat(np.array([1.0, 0, 0, 0, 1, 0])), np.eye(3))


def test_rot6d_to_rotmat_degenerate_inputs_stay_rotations_with_finite_gradients():
    cases = jnp.asarray(
        [
            [0.0, 0, 0, 0, 0, 0],  # all zero
            [0.0, 0, 0, 0, 2, 0],  # a1 zero
            [0.0, 3, 0, 0, 1, 0],  # a2 parallel to a1 (along e2)
            [1.0, 0, 0, -2, 0, 0],  # a2 parallel to a1 (along e1)
        ]
    )
    R = np.asarray(g.rot6d_to_rotmat(cases), np.float64)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-6
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    grad = jax.jit(
        jax.vmap(jax.grad(lambda v: jnp.sum(g.rot6d_to_rotmat(v) * jnp.arange(9.0).reshape(3, 3))))
    )(cases)
    assert all_finite(grad)
    with pytest.raises(ValueError, match="x"):
        g.rot6d_to_rotmat(np.zeros((2, 4)))


def test_quat_multiply_matches_matrix_product():
    q1, q2 = _quats(32), _quats(32)
    with jax.enable_x64(True):
        q12 = np.asarray(g.quat_multiply(jnp.asarray(q1), jnp.asarray(q2)))
        # Broadcasting one quaternion against a batch.
        q1b = np.asarray(g.quat_multiply(jnp.asarray(q1[0]), jnp.asarray(q2)))
    np.testing.assert_allclose(_scipy_R(q12), _scipy_R(q1) @ _scipy_R(q2), atol=1e-10)
    np.testing.assert_allclose(_scipy_R(q1b), _scipy_R(q1[0])[None] @ _scipy_R(q2), atol=1e-10)
    # Norm is multiplicative (product not renormalised).
    np.testing.assert_allclose(
        np.linalg.norm(q12, axis=-1),
        np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1),
        rtol=1e-12,
    )


def test_compose_rotations_broadcasts():
    R1, _ = _rand_pose(4)
    R2, _ = _rand_pose(1)
    with jax.enable_x64(True):
        out = np.asarray(g.compose_rotations(jnp.asarray(R1), jnp.asarray(R2[0])))
    np.testing.assert_allclose(out, R1 @ R2[0], atol=1e-12)


def test_axis_angle_to_rotmat_matches_scipy_including_tiny_angles():
    v = RNG.normal(size=(32, 3))
    v[:4] *= 1e-6
    v[4] = 0.0
    with jax.enable_x64(True):
        R = np.asarray(g.axis_angle_to_rotmat(jnp.asarray(v)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


# ----------------------------------------------------------------------------- transforms


def test_make_split_invert_transform():
    R, t = _rand_pose(5)
    with jax.enable_x64(True):
        T = np.asarray(g.make_transform(jnp.asarray(R), jnp.asarray(t)))
        R2, t2 = g.split_transform(jnp.asarray(T))
        T_inv = np.asarray(g.invert_transform(jnp.asarray(T)))
    assert T.shape == (5, 4, 4)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (5, 4)))
    np.testing.assert_allclose(np.asarray(R2), R)
    np.testing.assert_allclose(np.asarray(t2), t)
    np.testing.assert_allclose(T_inv, np.linalg.inv(T), atol=1e-12)


def test_transform_points_matches_numpy_and_handles_empty():
    R, t = _rand_pose(3)
    x = RNG.normal(size=(3, 7, 3))
    with jax.enable_x64(True):
        y = np.asarray(g.transform_points(jnp.asarray(R), jnp.asarray(t), jnp.asarray(x)))
        # One pose applied to a batch of point sets (broadcast leading axes).
        y1 = np.asarray(g.transform_points(jnp.asarray(R[0]), jnp.asarray(t[0]), jnp.asarray(x)))
    ref = np.einsum("bij,bnj->bni", R, x) + t[:, None]
    np.testing.assert_allclose(y, ref, atol=1e-12)
    np.testing.assert_allclose(y1, x @ R[0].T + t[0], atol=1e-12)
    empty = g.transform_points(R.astype(np.float32), t.astype(np.float32), np.zeros((3, 0, 3)))
    assert empty.shape == (3, 0, 3)


# ----------------------------------------------------------------------------- camera


def test_project_points_matches_numpy_with_skew():
    K = _K(s=1.5)
    x = np.stack(
        [RNG.uniform(-0.3, 0.3, 50), RNG.uniform(-0.3, 0.3, 50), RNG.uniform(0.3, 2, 50)], -1
    )
    with jax.enable_x64(True):
        uv, valid = g.project_points(jnp.asarray(K), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(uv), _np_project(K, x), atol=1e-9)
    assert np.all(np.asarray(valid))


def test_project_points_behind_camera_and_empty_are_finite():
    K = _K().astype(np.float32)
    x = np.array(
        [[0.1, 0.2, 0.0], [0.1, -0.2, -1.0], [0.0, 0.0, 1e-9], [0.1, 0.2, 1.0]], np.float32
    )
    uv, valid = g.project_points(K, x)
    assert np.all(np.isfinite(np.asarray(uv)))
    np.testing.assert_array_equal(np.asarray(valid), [False, False, False, True])
    jac = jax.jacrev(lambda p: g.project_points(K, p)[0])(jnp.asarray(x))
    assert np.all(np.isfinite(np.asarray(jac)))
    uv0, valid0 = g.project_points(K, np.zeros((0, 3), np.float32))
    assert uv0.shape == (0, 2) and valid0.shape == (0,)


def test_eq1_both_ways_against_numpy():
    K = _K()
    _, t = _rand_pose(40)
    c_ref = _np_project(K, t)
    with jax.enable_x64(True):
        c, t_z = g.center_from_translation(jnp.asarray(t), jnp.asarray(K))
        t_back = np.asarray(g.translation_from_center(c, t_z, jnp.asarray(K)))
        # Independent formula of eq. 1.
        t_eq1 = np.asarray(
            g.translation_from_center(jnp.asarray(c_ref), jnp.asarray(t[:, 2]), jnp.asarray(K))
        )
    np.testing.assert_allclose(np.asarray(c), c_ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(t_z), t[:, 2])
    np.testing.assert_allclose(t_back, t, atol=1e-12)
    tx = (c_ref[:, 0] - K[0, 2]) * t[:, 2] / K[0, 0]
    ty = (c_ref[:, 1] - K[1, 2]) * t[:, 2] / K[1, 1]
    np.testing.assert_allclose(t_eq1, np.stack([tx, ty, t[:, 2]], -1), atol=1e-12)


def test_translation_from_center_inverts_projection_with_skew():
    K = _K(s=2.0)
    _, t = _rand_pose(10)
    with jax.enable_x64(True):
        t_back = g.translation_from_center(jnp.asarray(_np_project(K, t)), t[:, 2], K)
    np.testing.assert_allclose(np.asarray(t_back), t, atol=1e-12)


def test_ray_rotation_turns_the_optical_axis_onto_the_ray_by_the_smallest_rotation():
    K = _K(s=0.5)
    c = np.array([[K[0, 2], K[1, 2]], [600.0, 40.0], [5.0, 470.0], [300.0, 400.0]])
    R = np.asarray(g.ray_rotation(c, K), np.float64)
    ray = np.linalg.solve(K, np.c_[c, np.ones(len(c))].T).T
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    ref = [np_ray_rotation(ci, K) for ci in c]  # float64 Rodrigues
    np.testing.assert_allclose(R, np.stack(ref), atol=1e-6)
    np.testing.assert_allclose(R[:, :, 2], ray, atol=1e-6)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-6)  # the principal point
    assert g.ray_rotation(np.zeros((2, 5, 2)), K[None, None]).shape == (2, 5, 3, 3)


def test_box_corners_and_projection():
    lo = np.array([-0.05, -0.03, -0.02])
    hi = np.array([0.04, 0.06, 0.01])
    with jax.enable_x64(True):
        corners = np.asarray(g.box_corners(jnp.asarray(lo), jnp.asarray(hi)))
        R, t = _rand_pose(2)
        uv, valid = g.project_box(_K(), jnp.asarray(R), jnp.asarray(t), jnp.asarray(corners))
    ref = np.array(
        [
            [(lo, hi)[bx][0], (lo, hi)[by][1], (lo, hi)[bz][2]]
            for bx, by, bz in itertools.product((0, 1), repeat=3)
        ]
    )
    np.testing.assert_allclose(corners, ref)
    x_cam = np.einsum("bij,kj->bki", R, corners) + t[:, None]
    np.testing.assert_allclose(np.asarray(uv), _np_project(_K(), x_cam), atol=1e-9)
    assert np.asarray(valid).shape == (2, 8) and np.all(np.asarray(valid))


def _np_marn_update(R, t, dq, dc, dtz, K):
    c = _np_project(K, t)
    c_new, tz_new = c + dc, t[:, 2] + dtz
    tx = (c_new[:, 0] - K[0, 2]) * tz_new / K[0, 0]
    ty = (c_new[:, 1] - K[1, 2]) * tz_new / K[1, 1]
    return _scipy_R(dq) @ R, np.stack([tx, ty, tz_new], -1)


def test_marn_update_matches_numpy_and_recovers_target():
    K = _K()
    R, t = _rand_pose(16)
    dq, dc, dtz = _quats(16), RNG.normal(scale=5.0, size=(16, 2)), RNG.normal(scale=0.05, size=16)
    with jax.enable_x64(True):
        R_new, t_new = g.marn_update(R, t, dq, dc, dtz, K)
        R_ref, t_ref = _np_marn_update(R, t, dq, dc, dtz, K)
        np.testing.assert_allclose(np.asarray(R_new), R_ref, atol=1e-12)
        np.testing.assert_allclose(np.asarray(t_new), t_ref, atol=1e-12)
        # The exact relative transform to a target pose recovers the target.
        R_gt, t_gt = _rand_pose(16)
        dq_gt = Rotation.from_matrix(R_gt @ np.swapaxes(R, 1, 2)).as_quat()[:, [3, 0, 1, 2]]
        dc_gt = _np_project(K, t_gt) - _np_project(K, t)
        R2, t2 = g.marn_update(R, t, dq_gt, dc_gt, t_gt[:, 2] - t[:, 2], K)
    np.testing.assert_allclose(np.asarray(R2), R_gt, atol=1e-10)
    np.testing.assert_allclose(np.asarray(t2), t_gt, atol=1e-10)


def test_marn_update_vmap_jit_equal_batched():
    K = _K().astype(np.float32)
    R, t = (a.astype(np.float32) for a in _rand_pose(4))
    dq = _quats(4).astype(np.float32)
    dc = RNG.normal(size=(4, 2)).astype(np.float32)
    dtz = RNG.normal(scale=0.01, size=4).astype(np.float32)
    f = jax.jit(jax.vmap(g.marn_update, in_axes=(0, 0, 0, 0, 0, None)))
    Rv, tv = f(R, t, dq, dc, dtz, K)
    Rb, tb = g.marn_update(R, t, dq, dc, dtz, K)
    np.testing.assert_allclose(np.asarray(Rv), np.asarray(Rb), atol=1e-6)
    np.testing.assert_allclose(np.asarray(tv), np.asarray(tb), atol=1e-6)


# ----------------------------------------------------------------------------- errors


def test_rotation_error_deg_matches_scipy_and_is_accurate_for_small_angles():
    Ra, _ = _rand_pose(50)
    Rb, _ = _rand_pose(50)
    ref = np.degrees((Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude())
    with jax.enable_x64(True):
        err = np.asarray(g.rotation_error_deg(jnp.asarray(Ra), jnp.asarray(Rb)))
    np.testing.assert_allclose(err, ref, atol=1e-9)
    # float32: small angles keep their precision (arccos of the trace would give ~0.03 deg).
    small = Rotation.from_rotvec(np.radians([[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])).as_matrix()
    e32 = np.asarray(
        g.rotation_error_deg(Ra[:2].astype(np.float32), (Ra[:2] @ small).astype(np.float32))
    )
    np.testing.assert_allclose(e32, [0.01, 0.0], atol=2e-3)
    half = Rotation.from_rotvec([[0.0, np.pi, 0.0]]).as_matrix()[0]
    np.testing.assert_allclose(
        g.rotation_error_deg(np.eye(3, dtype=np.float32), half), 180.0, atol=1e-3
    )


def test_translation_error_m():
    a, b = RNG.normal(size=(9, 3)), RNG.normal(size=(9, 3))
    with jax.enable_x64(True):
        e = np.asarray(g.translation_error_m(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(e, np.linalg.norm(a - b, axis=-1), rtol=1e-12)


# ----------------------------------------------------------------------------- intrinsics


@pytest.mark.parametrize("in_hw,out_hw", [((480, 640), (416, 416)), ((120, 90), (250, 300))])
def test_intrinsics_for_resize_matches_cv2_pixel_mapping(in_hw, out_hw):
    # Ramp images hold each pixel's own coordinate; cv2's bilinear resize of a linear ramp is
    # exact away from the border, so the resized image says where each output pixel came from.
    (h, w), (h2, w2) = in_hw, out_hw
    ramp_x = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    ramp_y = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))
    rx = cv2.resize(ramp_x, (w2, h2), interpolation=cv2.INTER_LINEAR)
    ry = cv2.resize(ramp_y, (w2, h2), interpolation=cv2.INTER_LINEAR)
    K = np.array([[0.9 * w, 0.0, 0.52 * w], [0.0, 0.95 * h, 0.47 * h], [0.0, 0.0, 1.0]])
    with jax.enable_x64(True):
        K2 = np.asarray(g.intrinsics_for_resize(jnp.asarray(K), in_hw, out_hw))
    x = np.stack([RNG.uniform(-0.1, 0.1, 30), RNG.uniform(-0.1, 0.1, 30), np.full(30, 1.0)], -1)
    uv, uv2 = _np_project(K, x), _np_project(K2, x)
    ok = (uv2[:, 0] > 2) & (uv2[:, 0] < w2 - 3) & (uv2[:, 1] > 2) & (uv2[:, 1] < h2 - 3)
    assert ok.sum() > 20
    # Sample the resized ramps at the projection in the resized image (linear in between pixels).
    row = h2 // 2
    col = w2 // 2
    u_from_cv2 = np.interp(uv2[ok, 0], np.arange(w2), rx[row])
    v_from_cv2 = np.interp(uv2[ok, 1], np.arange(h2), ry[:, col])
    np.testing.assert_allclose(u_from_cv2, uv[ok, 0], atol=1e-3)
    np.testing.assert_allclose(v_from_cv2, uv[ok, 1], atol=1e-3)


def test_intrinsics_for_resize_batched_sizes():
    K = np.stack([_K(), _K(fx=400.0)]).astype(np.float32)
    out = np.asarray(g.intrinsics_for_resize(K, np.array([[480, 640], [240, 320]]), (416, 416)))
    np.testing.assert_allclose(out[1, 0, 0], 400.0 * 416 / 320, rtol=1e-6)
    np.testing.assert_allclose(out[1, 1, 2], (_K()[1, 2] + 0.5) * 416 / 240 - 0.5, rtol=1e-6)


def test_intrinsics_for_crop_matches_array_slicing():
    K = _K()
    img_x = np.tile(np.arange(640.0), (480, 1))
    img_y = np.tile(np.arange(480.0)[:, None], (1, 640))
    tl = np.array([[100.0, 50.0], [7.0, 200.0]])
    with jax.enable_x64(True):
        K_crop = np.asarray(g.intrinsics_for_crop(jnp.asarray(K), jnp.asarray(tl)))
    x = np.array([[0.01, -0.02, 0.8], [0.05, 0.03, 1.1]])
    for b in range(2):
        x0, y0 = tl[b].astype(int)
        crop_x, crop_y = img_x[y0:, x0:], img_y[y0:, x0:]
        uv_crop = _np_project(K_crop[b], x)
        j, i = np.round(uv_crop).astype(int).T
        np.testing.assert_allclose(crop_x[i, j], np.round(_np_project(K, x))[:, 0])
        np.testing.assert_allclose(crop_y[i, j], np.round(_np_project(K, x))[:, 1])
        np.testing.assert_allclose(uv_crop, _np_project(K, x) - tl[b], atol=1e-9)


# ----------------------------------------------------------------------------- gradients


def test_gradients_match_finite_differences():
    # One jitted function of all inputs, so the check costs one compile instead of eleven.
    def everything(q, R, t, K, x, dc, dtz):
        Rq = g.quat_to_rotmat(q)
        outs = [
            Rq,
            g.rotmat_to_quat(Rq),
            g.quat_multiply(q, q[::-1]),
            g.project_points(K, x)[0] * 1e-2,
            g.transform_points(R, t, x),
            g.translation_from_center(t[:, :2] * 100 + 300, t[:, 2], K),
            g.center_from_translation(t, K)[0] * 1e-2,
            g.rotation_error_deg(R, Rq) * 1e-2,
            g.axis_angle_to_rotmat(q[:, 1:]),
            g.rot6d_to_rotmat(jnp.concatenate([q, q[:, :2] ** 2], axis=-1)),
            g.ray_rotation(t[:, :2] * 300 + 300, K),
            *g.marn_update(R, t, q, dc, dtz, K),
            g.intrinsics_for_resize(K, (480, 640), (416, 416)),
            g.intrinsics_for_crop(K, dc),
        ]
        return jnp.concatenate([o.reshape(-1) for o in outs])

    with jax.enable_x64(True):
        q = jnp.asarray(_quats(3))
        R, t = (jnp.asarray(a) for a in _rand_pose(3))
        K = jnp.asarray(_K(s=0.5))
        x = jnp.asarray(RNG.normal(scale=0.1, size=(3, 5, 3)) + np.array([0.0, 0.0, 1.0]))
        dc = jnp.asarray(RNG.normal(size=(3, 2)))
        dtz = jnp.asarray(RNG.normal(scale=0.01, size=3))
        check_grads(
            jax.jit(everything),
            (q, R, t, K, x, dc, dtz),
            order=1,
            modes=("rev",),
            atol=1e-5,
            rtol=1e-5,
        )


def test_degenerate_inputs_have_finite_values_and_gradients():
    zq = jnp.zeros((2, 4))
    R0 = g.quat_to_rotmat(zq)
    np.testing.assert_allclose(np.asarray(R0), np.broadcast_to(np.eye(3), (2, 3, 3)))
    K = jnp.asarray(_K(), jnp.float32)
    flip = jnp.diag(jnp.array([1.0, -1.0, -1.0]))

    @jax.jit  # one compile for all the degenerate cases
    def grads():
        return [
            jax.grad(lambda q: jnp.sum(g.quat_to_rotmat(q) ** 2 * 1.5))(zq),
            jax.grad(lambda q: jnp.sum(g.quat_normalize(q)))(zq),
            jax.grad(lambda R: jnp.sum(g.rotmat_to_quat(R)))(jnp.eye(3)),
            jax.grad(lambda R: jnp.sum(g.rotmat_to_quat(R)))(flip),
            jax.grad(lambda R: g.rotation_error_deg(R, jnp.eye(3)))(jnp.eye(3)),
            jax.grad(lambda t: g.translation_error_m(t, t))(jnp.ones(3)),
            jax.grad(lambda v: jnp.sum(g.axis_angle_to_rotmat(v)))(jnp.zeros(3)),
            jax.grad(
                lambda dq: jnp.sum(
                    g.marn_update(jnp.eye(3), jnp.array([0.0, 0, -1]), dq, jnp.zeros(2), 0.0, K)[1]
                )
            )(jnp.zeros(4)),
            jax.grad(lambda x: jnp.sum(g.project_points(K, x)[0]))(jnp.zeros((3, 3))),
            jax.grad(lambda t: jnp.sum(g.center_from_translation(t, K)[0]))(jnp.zeros(3)),
            g.rotation_error_deg(jnp.eye(3), jnp.eye(3)),
            g.center_from_translation(jnp.zeros(3), K)[0],
        ]

    for i, gr in enumerate(grads()):
        assert np.all(np.isfinite(np.asarray(gr))), i


def test_empty_batches_keep_their_shapes():
    @jax.jit
    def empty(q, R, t, K, c):
        return (
            g.quat_to_rotmat(q),
            g.rotmat_to_quat(R),
            g.marn_update(R, t, q, c, t[:, 2], K),
            g.rotation_error_deg(R, R),
            g.project_box(K, R, t, g.box_corners(t, t + 1.0)),
            g.translation_from_center(c, t[:, 2], K),
        )

    z = np.zeros
    out = empty(z((0, 4)), z((0, 3, 3)), z((0, 3)), z((0, 3, 3)), z((0, 2)))
    shapes = [x.shape for x in jax.tree_util.tree_leaves(out)]
    assert shapes == [(0, 3, 3), (0, 4), (0, 3, 3), (0, 3), (0,), (0, 8, 2), (0, 8), (0, 3)]


def test_bad_shapes_raise_with_argument_name():
    with pytest.raises(ValueError, match="q"):
        g.quat_to_rotmat(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="x_cam"):
        g.project_points(np.eye(3), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="in_hw"):
        g.intrinsics_for_resize(np.eye(3), (480, 640, 3), (416, 416))


# ----------------------------------------------------------------------------- under jit


def test_zero_quaternion_gives_identity_with_finite_gradient():
    q = jnp.zeros(4)
    np.testing.assert_allclose(g.quat_to_rotmat(q), np.eye(3))
    grad = jax.jit(jax.grad(lambda q: jnp.sum(g.quat_to_rotmat(q) ** 2)))(q)
    assert all_finite(grad)
