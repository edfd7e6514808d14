"""Dense MARN supervision: the ideal update, the true render -> real flow, their losses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from jaxpose import geometry, supervision
from jaxpose.config import Config, override
from jaxpose.pipeline import MAX_DZ_LOG, bounded_update
from renderers import mesh_from_trimesh, render, stack_meshes

K_NP = np.array([[300.0, 0.0, 31.5], [0.0, 310.0, 32.0], [0.0, 0.0, 1.0]], np.float32)


def _poses(n, seed, max_deg=30.0, max_shift=0.03):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix().astype(np.float32)
    t = np.stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n),
                  rng.uniform(0.5, 0.7, n)], -1).astype(np.float32)  # fmt: skip
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    dR = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg, (n, 1)))).as_matrix()
    R_gt = (dR @ R).astype(np.float32)
    t_gt = (t + rng.uniform(-max_shift, max_shift, (n, 3))).astype(np.float32)
    return R, t, R_gt, t_gt


def test_ideal_update_through_bounded_update_reaches_the_ground_truth():
    n = 16
    R, t, R_gt, t_gt = _poses(n, 0)
    K = np.broadcast_to(K_NP, (n, 3, 3))
    scale = np.random.default_rng(1).uniform(0.3, 3.0, n).astype(np.float32)
    for mode in ("fixed", "zoom"):
        cfg = override(Config(), **{"pipeline.crop_mode": mode, "pipeline.max_dc_px": 1e4,
                                    "pipeline.max_dt_z_m": 1.0})  # fmt: skip
        # a crop of that scale; its top-left corner (principal point) does not change a shift
        K_crop = K * np.stack([scale, scale, np.ones(n, np.float32)], -1)[..., None]
        K_crop[:, :2, 2] -= np.array([37.0, -12.5], np.float32)
        out = supervision.ideal_update(R, t, R_gt, t_gt, K_crop, zoom=mode == "zoom")
        # float64 reference of the image-space centre shift, then in crop pixels
        c = (K_NP @ t.T).T
        c_gt = (K_NP @ t_gt.T).T
        dc_ref = (c_gt[:, :2] / c_gt[:, 2:] - c[:, :2] / c[:, 2:]) * scale[:, None]
        np.testing.assert_allclose(np.asarray(out["dc_px"]), dc_ref, rtol=1e-4, atol=1e-3)
        dz_ref = np.log(t_gt[:, 2] / t[:, 2]) if mode == "zoom" else t_gt[:, 2] - t[:, 2]
        np.testing.assert_allclose(np.asarray(out["dz"]), dz_ref, atol=1e-6)
        R_new, t_new = bounded_update(R, t, out, K, cfg, scale)
        assert float(geometry.rotation_error_deg(R_new, R_gt).max()) < 0.05
        np.testing.assert_allclose(np.asarray(t_new), t_gt, atol=2e-5)


def test_update_loss_is_zero_at_the_ideal_and_ignores_symmetric_rotation():
    n = 6
    R, t, R_gt, t_gt = _poses(n, 2)
    K = np.broadcast_to(K_NP, (n, 3, 3))
    target = supervision.ideal_update(R, t, R_gt, t_gt, K, zoom=True)
    kw = dict(dc_unit_px=8.0, dz_unit=0.1, max_dc_px=1e4, max_dz=MAX_DZ_LOG)
    sym = np.zeros(n, bool)
    mask = np.ones(n, bool)
    assert float(supervision.update_loss(target, target, sym, mask, **kw)) < 1e-10
    wrong = dict(target, dq=target["dq"] + 0.5)
    assert float(supervision.update_loss(wrong, target, sym, mask, **kw)) > 1.0
    assert float(supervision.update_loss(wrong, target, ~sym, mask, **kw)) < 1e-10
    # the Huber loss of the unit-scaled error, against numpy
    pred = dict(target, dc_px=target["dc_px"] + np.array([[4.0, -20.0]]), dz=target["dz"] + 0.05)
    e = np.array([0.5, -2.5])  # dc errors / 8 px
    huber = lambda x: np.where(np.abs(x) < 1, 0.5 * x * x, np.abs(x) - 0.5)  # noqa: E731
    want = huber(e).sum() + huber(0.5)
    got = float(supervision.update_loss(pred, target, sym, mask, **kw))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    # targets beyond the clamp ask for the clamp
    far = dict(target, dc_px=target["dc_px"] * 0 + 100.0)
    at_clamp = dict(target, dc_px=target["dc_px"] * 0 + 10.0)
    kw_clamped = dict(kw, max_dc_px=10.0)
    assert float(supervision.update_loss(at_clamp, far, ~sym, mask, **kw_clamped)) < 1e-10


def test_update_loss_rotation_and_depth_weights():
    n = 4
    R, t, R_gt, t_gt = _poses(n, 5)
    K = np.broadcast_to(K_NP, (n, 3, 3))
    target = supervision.ideal_update(R, t, R_gt, t_gt, K, zoom=True)
    kw = dict(dc_unit_px=8.0, dz_unit=0.1, max_dc_px=1e4, max_dz=MAX_DZ_LOG)
    sym, mask = np.zeros(n, bool), np.ones(n, bool)
    dq_err = np.array([[0.02, -0.3, 0.0, 0.05]])
    pred = dict(target, dq=target["dq"] + dq_err, dz=target["dz"] + 0.2)
    huber = lambda x: np.where(np.abs(x) < 1, 0.5 * x * x, np.abs(x) - 0.5)  # noqa: E731
    rot = huber(np.array([0.2, -3.0, 0.0, 0.5])).sum()  # dq errors / DQ_UNIT 0.1
    depth = huber(2.0)
    for w in (1.0, 0.25, 0.0):
        got = float(supervision.update_loss(pred, target, sym, mask, rot_weight=w, **kw))
        np.testing.assert_allclose(got, w * rot + depth, rtol=1e-4)
    for w in (10.0, 0.0):
        got = float(supervision.update_loss(pred, target, sym, mask, depth_weight=w, **kw))
        np.testing.assert_allclose(got, rot + w * depth, rtol=1e-4)


def _flow_reference(depth, K, R, t, R_gt, t_gt, depth_gt, rel_tol=0.02, abs_tol=0.005):
    """float64 loops: back-project, move, re-project, z-test at the nearest pixel."""
    n, h, w = depth.shape
    flow = np.zeros((n, h, w, 2))
    valid = np.zeros((n, h, w), bool)
    for b in range(n):
        Kb = K[b].astype(np.float64)
        Kinv = np.linalg.inv(Kb)
        for i in range(h):
            for j in range(w):
                z = depth[b, i, j]
                if z <= 0:
                    continue
                x_cam = z * (Kinv @ np.array([j, i, 1.0]))
                x_obj = R[b].T.astype(np.float64) @ (x_cam - t[b])
                x_gt = R_gt[b].astype(np.float64) @ x_obj + t_gt[b]
                if x_gt[2] <= 1e-6:
                    continue
                uvw = Kb @ x_gt
                u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
                col, row = int(np.round(u)), int(np.round(v))
                if not (0 <= col < w and 0 <= row < h):
                    continue
                z_seen = depth_gt[b, row, col]
                if z_seen > 0 and abs(x_gt[2] - z_seen) <= abs_tol + rel_tol * x_gt[2]:
                    flow[b, i, j] = (u - j, v - i)
                    valid[b, i, j] = True
    return flow, valid


def test_true_flow_matches_a_numpy_reprojection_of_real_renders():
    tm = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    tm.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(tm.vertices), 1))
    meshes = stack_meshes([mesh_from_trimesh(tm)], num_points=16)
    n, s = 3, 32
    R, t, R_gt, t_gt = _poses(n, 3, max_deg=25.0, max_shift=0.01)
    K = np.broadcast_to(K_NP * np.array([[0.5], [0.5], [1.0]], np.float32), (n, 3, 3)).copy()
    K[:, 0, 2], K[:, 1, 2] = 15.5, 15.5
    idx = jnp.zeros(n, jnp.int32)
    depth = np.asarray(render(meshes, idx, R, t, K, height=s, width=s).depth)
    depth_gt = np.asarray(render(meshes, idx, R_gt, t_gt, K, height=s, width=s).depth)
    flow, valid = jax.jit(supervision.true_flow)(depth, K, R, t, R_gt, t_gt, depth_gt)
    flow_ref, valid_ref = _flow_reference(depth, K, R, t, R_gt, t_gt, depth_gt)
    agree = np.asarray(valid) == valid_ref
    assert agree.mean() > 0.995  # rounding ties at the z-test edge may differ
    both = np.asarray(valid) & valid_ref
    assert both.sum() > 0.3 * (depth > 0).sum()  # most rendered pixels stay visible
    np.testing.assert_allclose(np.asarray(flow)[both], flow_ref[both], atol=2e-3)
    assert np.all(np.isfinite(np.asarray(flow)))
    # the identity pose: zero flow wherever there is depth
    f0, v0 = supervision.true_flow(depth, K, R, t, R, t, depth)
    assert np.asarray(v0)[depth > 0].mean() > 0.99
    assert float(jnp.abs(f0).max()) < 1e-3


def test_flow_loss_and_attention_peak_match_numpy():
    rng = np.random.default_rng(5)
    flow = rng.normal(size=(2, 8, 8, 2)).astype(np.float32)
    gt = rng.normal(size=(2, 8, 8, 2)).astype(np.float32)
    valid = rng.uniform(size=(2, 8, 8)) > 0.4
    mask = np.array([True, False])
    want = (np.linalg.norm(flow - gt, axis=-1) / 8)[valid & mask[:, None, None]].mean()
    got = float(supervision.flow_loss(flow, gt, valid, mask))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    uniform = np.full((1, 2, 4, 4, 3), 1 / 16, np.float32)
    np.testing.assert_allclose(float(supervision.attention_peak(uniform, np.ones((1, 2), bool))), 1)
    onehot = np.zeros((1, 1, 4, 4, 1), np.float32)
    onehot[0, 0, 2, 1, 0] = 1
    np.testing.assert_allclose(float(supervision.attention_peak(onehot, np.ones((1, 1), bool))), 16)


def test_config_defaults_are_the_papers_loss():
    lc = Config().loss
    assert (lc.update_weight, lc.flow_weight, lc.orth_warmup_steps) == (0.0, 0.0, 0)
    assert dataclasses.asdict(lc)["kappa"] == 0.01
