"""bench/update_regression.py's single-factor perturbations against float64 numpy geometry."""

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from bench.update_regression import scale_image_plane, single_factor_perturbation
from jaxpose.config import load_config

N = 64
RNG = np.random.default_rng(5)
CFG = load_config("configs/tiny")  # perturb_rot_deg 5-45, perturb_trans_frac_max 1


def _poses():
    R = Rotation.random(N, random_state=2).as_matrix()
    t = np.column_stack([RNG.uniform(-0.2, 0.2, (N, 2)), RNG.uniform(0.5, 1.2, N)])
    diam = RNG.uniform(0.05, 0.25, N)
    return R, t, diam


def _perturb(factor):
    R, t, diam = _poses()
    R0, t0 = single_factor_perturbation(
        jax.random.PRNGKey(1), np.float32(R), np.float32(t), np.float32(diam), CFG, factor
    )
    return R, t, diam, np.float64(R0), np.float64(t0)


def test_rotation_only_keeps_translation_and_draws_the_angle_range():
    R, t, _, R0, t0 = _perturb("rot")
    np.testing.assert_allclose(t0, t, atol=1e-6)
    angle = np.degrees(Rotation.from_matrix(R0 @ np.swapaxes(R, 1, 2)).magnitude())
    lo, hi = CFG.train.perturb_rot_deg_min, CFG.train.perturb_rot_deg_max
    assert np.all((angle > lo - 0.05) & (angle < hi + 0.05)), angle
    assert angle.max() - angle.min() > 0.5 * (hi - lo)  # drawn over the range, not one value


def test_depth_only_moves_along_the_ray_and_plane_only_across_it():
    for factor in ("depth", "plane"):
        R, t, diam, R0, t0 = _perturb(factor)
        np.testing.assert_allclose(R0, R, atol=1e-6)
        d = t0 - t
        length = np.linalg.norm(d, axis=-1)
        assert np.all(length <= CFG.train.perturb_trans_frac_max * diam + 1e-6)
        assert np.median(length / diam) > 0.2  # lengths uniform in 0 .. 1 diameter
        ray = t / np.linalg.norm(t, axis=-1, keepdims=True)
        along = np.sum(d * ray, axis=-1)
        if factor == "depth":  # the projected centre stays: t0 is parallel to t
            np.testing.assert_allclose(np.abs(along), length, rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(t0[:, :2] / t0[:, 2:], t[:, :2] / t[:, 2:], atol=1e-5)
            assert 0.2 < np.mean(along > 0) < 0.8  # both signs
        else:
            np.testing.assert_allclose(along, 0.0, atol=1e-6)


def test_scale_image_plane_keeps_the_depth_part_and_scales_the_rest():
    _, t, _ = _poses()
    t0 = t + RNG.normal(scale=0.05, size=t.shape)
    got = np.float64(scale_image_plane(np.float32(t), np.float32(t0), 0.3))
    ray = t / np.linalg.norm(t, axis=-1, keepdims=True)
    along = np.sum((t0 - t) * ray, axis=-1, keepdims=True) * ray
    want = t + along + 0.3 * (t0 - t - along)
    np.testing.assert_allclose(got, want, atol=2e-6)
