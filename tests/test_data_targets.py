"""PPN grid targets vs a float64 reference, MARN perturbation statistics, relative targets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose import geometry
from jaxpose.data import bop, targets


def _k416():
    return targets.resize_intrinsics(bop.LINEMOD_K, (480, 640))


def test_resize_intrinsics_matches_pixel_mapping():
    K416 = _k416()
    x = np.array([0.05, -0.03, 0.7])
    uv = (bop.LINEMOD_K @ x)[:2] / x[2]
    uv416 = (K416.astype(np.float64) @ x)[:2] / x[2]
    s = np.array([416 / 640, 416 / 480])
    np.testing.assert_allclose(uv416, (uv + 0.5) * s - 0.5, atol=1e-3)


def test_ppn_targets_match_float64_reference():
    rng = np.random.default_rng(1)
    n, C, S = 6, 5, 13
    R = Rotation.random(n, random_state=2).as_matrix()
    t = np.column_stack([rng.uniform(-0.15, 0.15, (n, 2)), rng.uniform(0.4, 1.2, n)])
    obj_idx = np.array([0, 1, 2, 3, 4, 1])
    t[5] = t[1] + [0.2, 0.0, 0.0]  # same class, another cell
    K416 = _k416()
    out = targets.ppn_targets(obj_idx, R, t, K416, C, grid=S)
    assert out["conf"].shape == (S, S, C) and out["quat"].shape == (S, S, C, 4)
    assert out["offset"].shape == (S, S, C, 2) and out["cell_mask"].dtype == bool
    assert out["conf"].sum() == n and out["cell_mask"].sum() == n
    np.testing.assert_array_equal(out["conf"] > 0, out["cell_mask"])
    cell = 416 / S
    for k in range(n):
        c = (K416.astype(np.float64) @ t[k])[:2] / t[k, 2]
        j, i = int(c[0] // cell), int(c[1] // cell)
        assert out["cell_mask"][i, j, obj_idx[k]], k
        off = out["offset"][i, j, obj_idx[k]]
        assert np.all((off >= 0) & (off < 1))
        # The decode convention: c = ((j + off_x) * 416 / S, (i + off_y) * 416 / S).
        np.testing.assert_allclose([(j + off[0]) * cell, (i + off[1]) * cell], c, atol=1e-3)
        assert out["t_z_m"][i, j, obj_idx[k]] == pytest.approx(t[k, 2], rel=1e-6)
        q = out["quat"][i, j, obj_idx[k]]
        assert q[0] >= 0
        R_q = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        np.testing.assert_allclose(R_q, R[k], atol=1e-5)
    # Cells without an object: zeros and the identity quaternion.
    empty = ~out["cell_mask"]
    assert np.all(out["t_z_m"][empty] == 0) and np.all(out["quat"][empty] == [1, 0, 0, 0])


def test_ppn_targets_collisions_border_and_invalid():
    K416 = _k416()
    R = np.tile(np.eye(3), (5, 1, 1))
    t = np.array(
        [
            [0.0, 0.0, 1.0],  # far
            [0.0, 0.0, 0.9],  # same cell, same class, nearer: wins
            [10.0, 0.0, 1.0],  # centre far right of the image: clipped to the last column
            [0.0, 0.0, -1.0],  # behind the camera: no target
            [0.0, 0.0, 0.8],  # padded slot
        ]
    )
    out = targets.ppn_targets(
        np.array([2, 2, 0, 1, 1]), R, t, K416, 3, valid=np.array([1, 1, 1, 1, 0], bool)
    )
    assert out["cell_mask"].sum() == 2
    i, j = np.argwhere(out["cell_mask"][..., 2])[0]
    assert out["t_z_m"][i, j, 2] == pytest.approx(0.9)
    ii, jj = np.argwhere(out["cell_mask"][..., 0])[0]
    assert jj == 12 and out["offset"][ii, jj, 0, 0] == 1.0
    assert not out["cell_mask"][..., 1].any()
    with pytest.raises(ValueError, match="obj_idx"):
        targets.ppn_targets(np.array([3]), R[:1], t[:1], K416, 3)


def _angle_deg(R_a, R_b):
    M = np.swapaxes(R_a, -1, -2) @ R_b
    return np.degrees(np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_perturb_pose_ranges_and_modes():
    n = 4000
    R = Rotation.random(n, random_state=3).as_matrix().astype(np.float32)
    t = np.tile(np.array([0.05, -0.02, 0.8], np.float32), (n, 1))
    diam = np.full(n, 0.2, np.float32)
    fn = jax.jit(targets.perturb_pose, static_argnames=("rot_range_deg", "trans_range_frac",
                                                       "mode_probs"))  # fmt: skip
    R_p, t_p = fn(jax.random.PRNGKey(0), R, t, diam, rot_range_deg=(5.0, 45.0),
                  trans_range_frac=(0.0, 1.0), mode_probs=(0.25, 0.25, 0.5))  # fmt: skip
    R_p, t_p = np.asarray(R_p, np.float64), np.asarray(t_p, np.float64)
    ang = _angle_deg(R, R_p)
    dist = np.linalg.norm(t_p - t, axis=1)
    rot = ang > 1.0  # float32 arccos noise near 0 is ~0.03 deg
    trans = dist > 1e-6
    assert np.all(ang[rot] >= 5 - 1e-2) and np.all(ang[rot] <= 45 + 1e-2)
    assert np.all(dist <= 0.2 + 1e-6)
    # Modes: rotation only / translation only / both with probabilities 1/4, 1/4, 1/2.
    frac = [np.mean(rot & ~trans), np.mean(~rot & trans), np.mean(rot & trans)]
    np.testing.assert_allclose(frac, [0.25, 0.25, 0.5], atol=0.03)
    assert not np.any(~rot & ~trans)
    # Uniform angle and length: means near the middle of the ranges.
    assert np.mean(ang[rot]) == pytest.approx(25.0, abs=1.0)
    assert np.mean(dist[trans]) == pytest.approx(0.1, abs=0.005)
    # Random axes / directions: no preferred direction.
    d = (t_p - t)[trans] / dist[trans, None]
    assert np.all(np.abs(d.mean(0)) < 0.06)
    # R_pert = dR R (left multiplication): dR's angle is the geodesic angle.
    dR = R_p @ np.swapaxes(R, 1, 2)
    np.testing.assert_allclose(_angle_deg(np.eye(3), dR)[rot], ang[rot], atol=0.05)


def test_perturb_pose_single_mode_batch_shapes_and_determinism():
    key = jax.random.PRNGKey(5)
    R = jnp.tile(jnp.eye(3), (2, 3, 1, 1))
    t = jnp.tile(jnp.array([0.0, 0.0, 0.5]), (2, 3, 1))
    R_p, t_p = targets.perturb_pose(key, R, t, 0.1, mode_probs=(1.0, 0.0, 0.0))
    assert R_p.shape == (2, 3, 3, 3) and t_p.shape == (2, 3, 3)
    np.testing.assert_array_equal(t_p, t)
    R_p2, t_p2 = targets.perturb_pose(key, R, t, 0.1, mode_probs=(0.0, 1.0, 0.0))
    np.testing.assert_allclose(R_p2, R, atol=1e-6)
    # Depth clamp: a translation of up to 5 diameters from 0.1 m stays in front of the camera.
    _, t_p3 = targets.perturb_pose(key, R, t * 0.2, 0.1, trans_range_frac=(4.0, 5.0),
                                   mode_probs=(0.0, 1.0, 0.0))  # fmt: skip
    assert float(t_p3[..., 2].min()) >= 0.05 - 1e-7
    again = targets.perturb_pose(key, R, t, 0.1, mode_probs=(1.0, 0.0, 0.0))
    np.testing.assert_array_equal(again[0], R_p)
    with pytest.raises(ValueError, match="mode_probs"):
        targets.perturb_pose(key, R, t, 0.1, mode_probs=(0.0, 0.0))
    with pytest.raises(ValueError, match="t: expected shape"):
        targets.perturb_pose(key, R, t[..., :2], 0.1)


def test_relative_pose_targets_invert_the_marn_update():
    n = 16
    R_src = Rotation.random(n, random_state=7).as_matrix().astype(np.float32)
    R_tgt = Rotation.random(n, random_state=8).as_matrix().astype(np.float32)
    rng = np.random.default_rng(0)
    t_src = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0.5, 1.0, n)])
    t_tgt = t_src + rng.uniform(-0.05, 0.05, (n, 3))
    K = np.tile(bop.LINEMOD_K, (n, 1, 1)).astype(np.float32)
    dq, dc, dz = targets.relative_pose_targets(R_src, t_src, R_tgt, t_tgt, K)
    assert dq.shape == (n, 4) and dc.shape == (n, 2) and dz.shape == (n,)
    assert np.all(np.asarray(dq)[:, 0] >= 0)
    R_new, t_new = geometry.marn_update(R_src, t_src, dq, dc, dz, K)
    np.testing.assert_allclose(R_new, R_tgt, atol=2e-5)
    np.testing.assert_allclose(t_new, t_tgt, atol=2e-6)
    # dq against scipy: the rotation R_tgt R_src^T.
    ref = Rotation.from_matrix(R_tgt.astype(np.float64) @ np.swapaxes(R_src, 1, 2)).as_quat()
    ref = np.where(ref[:, 3:] < 0, -ref, ref)[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(dq, ref, atol=1e-5)


def test_ppn_targets_decode_back_to_the_centres():
    """decode.cell_center_px (the inference side) recovers the centres from the targets."""
    from jaxpose import decode

    rng = np.random.default_rng(4)
    n = 5
    t = np.column_stack([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.0, n)])
    R = np.tile(np.eye(3), (n, 1, 1))
    K416 = _k416()
    out = targets.ppn_targets(np.arange(n), R, t, K416, n)
    centres = np.asarray(decode.cell_center_px(out["offset"][None]))[0]  # (S, S, C, 2)
    for k in range(n):
        c = (K416.astype(np.float64) @ t[k])[:2] / t[k, 2]
        np.testing.assert_allclose(centres[out["cell_mask"][..., k], k][0], c, atol=1e-3)
