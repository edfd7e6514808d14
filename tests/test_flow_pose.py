"""pose_from_flow against a float64 numpy model of the flow a rigid motion makes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose import geometry
from jaxpose.flow_pose import pose_from_flow

S = 32


def _rot(axis, deg):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _scene(seed):
    """A bumpy sphere's depth map at pose (R, t), K, and a target pose (R_gt, t_gt): the true
    flow render -> target from float64 numpy (back-project, move, re-project)."""
    rng = np.random.default_rng(seed)
    K = np.array([[60.0, 0.0, S / 2 - 0.5], [0.0, 58.0, S / 2 + 0.3], [0.0, 0.0, 1.0]])
    R = _rot(rng.normal(size=3), rng.uniform(0, 180))
    t = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.5])
    # depth of a sphere of radius 0.1 around t, with a bump so rotation about the view axis shows
    v, u = np.mgrid[0:S, 0:S].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    b = rays @ t
    disc = b**2 - (t @ t - 0.1**2)
    hit = disc > 0
    dist = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), 0.0)
    X = rays * dist[..., None]
    X = X * (1 + 0.15 * np.sin(12 * X[..., :1]) * np.cos(9 * X[..., 1:2]))  # asymmetric relief
    depth = np.where(hit, X[..., 2], 0.0)
    R_gt = _rot(rng.normal(size=3), rng.uniform(5, 25)) @ R
    t_gt = t + rng.uniform(-0.03, 0.03, 3)
    x_obj = (X - t) @ R  # R^T (X - t), row vectors
    x_gt = x_obj @ R_gt.T + t_gt
    p = x_gt @ K.T
    flow = p[..., :2] / p[..., 2:] - np.stack([u, v], -1)
    return depth, K, R, t, np.where(hit[..., None], flow, 0.0), R_gt, t_gt


def _batch(seeds):
    scenes = [_scene(s) for s in seeds]
    return [np.stack([sc[k] for sc in scenes]) for k in range(7)]


def test_exact_flow_gives_the_motion():
    depth, K, R, t, flow, R_gt, t_gt = _batch([0, 1, 2])
    R_new, t_new, ok = pose_from_flow(
        *(jnp.asarray(x, jnp.float32) for x in (depth, K, R, t, flow))
    )
    assert np.all(np.asarray(ok))
    assert np.max(np.asarray(geometry.rotation_error_deg(R_new, R_gt))) < 0.05
    np.testing.assert_allclose(np.asarray(t_new), t_gt, atol=2e-4)
    # zero flow: the input pose
    R0, t0, _ = pose_from_flow(*(jnp.asarray(x, jnp.float32) for x in (depth, K, R, t, 0 * flow)))
    np.testing.assert_allclose(np.asarray(R0), R, atol=1e-5)
    np.testing.assert_allclose(np.asarray(t0), t, atol=1e-6)


def test_weights_masks_and_fallbacks():
    depth, K, R, t, flow, R_gt, t_gt = _batch([3, 4])
    bad = flow.copy()
    bad[:, :4] = 1e6  # garbage where the weight is 0 ...
    bad[:, 4, 0] = np.nan  # ... and a NaN
    weight = np.ones_like(depth)
    weight[:, :5] = 0.0
    args = [jnp.asarray(x, jnp.float32) for x in (depth, K, R, t, bad)]
    R_new, t_new, ok = pose_from_flow(*args, weight=jnp.asarray(weight))
    assert np.all(np.asarray(ok))
    assert np.max(np.asarray(geometry.rotation_error_deg(R_new, R_gt))) < 0.05
    np.testing.assert_allclose(np.asarray(t_new), t_gt, atol=2e-4)
    # 10 % of the pixels with wild flow: the Huber weights keep the pose close
    rng = np.random.default_rng(0)
    noisy = flow + np.where(
        rng.random(depth.shape)[..., None] < 0.1, rng.normal(0, 8, flow.shape), 0
    )
    R_n, t_n, _ = pose_from_flow(*args[:4], jnp.asarray(noisy, jnp.float32))
    assert np.max(np.asarray(geometry.rotation_error_deg(R_n, R_gt))) < 1.0
    assert np.max(np.abs(np.asarray(t_n) - t_gt)) < 2e-3
    # no depth (nothing rendered): the input pose, marked invalid, finite
    R_e, t_e, ok_e = pose_from_flow(jnp.zeros_like(args[0]), *args[1:])
    assert not np.any(np.asarray(ok_e))
    np.testing.assert_array_equal(np.asarray(R_e), R.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(t_e), t.astype(np.float32))


def test_fixed_depth_keeps_t_z():
    depth, K, R, t, flow, R_gt, t_gt = _batch([5])
    _, t_new, _ = pose_from_flow(
        *(jnp.asarray(x, jnp.float32) for x in (depth, K, R, t, flow)), solve_depth=False
    )
    np.testing.assert_allclose(np.asarray(t_new)[:, 2], t[:, 2], atol=1e-7)


@pytest.mark.parametrize("solve_depth", [True, False])
def test_gradient_matches_finite_differences(solve_depth):
    with jax.enable_x64(True):
        depth, K, R, t, flow, R_gt, t_gt = (jnp.asarray(x) for x in _batch([6]))
        direction = jnp.asarray(np.random.default_rng(1).normal(size=flow.shape))

        def f(s):
            R_new, t_new, _ = pose_from_flow(
                depth, K, R, t, flow + s * direction, iterations=6, solve_depth=solve_depth
            )
            return jnp.sum(R_new * R_gt) + 10.0 * jnp.sum(t_new * t_gt)

        g = jax.grad(f)(0.0)
        eps = 1e-4
        fd = (f(eps) - f(-eps)) / (2 * eps)
        assert np.isfinite(g) and abs(float(g)) > 1e-6
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-4)


def test_refine_with_flow_update_solves_marns_flow(tiny_objects, tiny_dataset_root):
    """pipeline.pose_update="flow": each iteration's new pose is pose_from_flow of what that
    iteration rendered and MARN's flow; bad poses and a NaN image stay finite and masked."""
    from conftest import random_like

    from jaxpose.config import ConfigError, load_config
    from jaxpose.data.bop import BopDataset
    from jaxpose.pipeline import PoseModel, refine

    over = ["loss.num_points=50", "pipeline.pose_update=flow", "pipeline.flow_pose_iterations=4"]
    cfg = load_config("configs/tiny", over)
    model = PoseModel(cfg=cfg, num_classes=tiny_objects.num_classes)
    variables = random_like(jax.eval_shape(model.init, jax.random.key(0, impl="rbg")), 0)
    s = BopDataset(tiny_dataset_root, split="test", preset="synthetic")[0]
    images, K = jnp.asarray(s.rgb[None], jnp.float32) / 255.0, jnp.asarray(s.K[None])
    R0 = jnp.broadcast_to(jnp.eye(3), (1, 3, 3, 3)).at[0, 1].set(jnp.nan)
    t0 = jnp.array([[[0.0, 0.0, 0.7], [0.0, 0.0, 0.7], [0.02, 0.01, 0.8]]], jnp.float32)
    idx = jnp.array([[0, 1, 2]], jnp.int32)
    run = jax.jit(lambda v, im: refine(model, v, tiny_objects, im, K, R0, t0, idx, 2))
    ref = run(variables["marn"], images)
    rec = ref.records
    for k in range(2):
        R_k, t_k, _ = pose_from_flow(
            rec.depth[k], rec.K_crop[k], rec.R[k], rec.t[k], rec.marn["flow"][k], iterations=4
        )
        good = np.asarray(rec.valid[k])
        np.testing.assert_allclose(np.asarray(ref.R_iters[good, k + 1]), np.asarray(R_k)[good],
                                   atol=1e-5)  # fmt: skip
        np.testing.assert_allclose(np.asarray(ref.t_iters[good, k + 1]), np.asarray(t_k)[good],
                                   atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(ref.valid), [True, False, True])
    bad = run(variables["marn"], images.at[:, :20].set(jnp.nan))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (bad.R_iters, bad.t_iters))
    with pytest.raises(ConfigError, match="pose_update"):
        load_config("configs/tiny", ["pipeline.pose_update=flow", "model.variant=1"])
    with pytest.raises(ConfigError, match="pose_update"):
        load_config("configs/tiny", ["pipeline.pose_update=solve"])
