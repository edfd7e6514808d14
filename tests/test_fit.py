"""jaxpose.fit.fit_pose: recovery of known poses from synthetic observations (mask only, mask +
RGB, mask + depth; depth alone through the estimator's `fit_detections`), the best-iterate
rule, invalid poses under jit, bad input. The renderer's pose gradients
against finite differences are tests/test_render.py's.

Scenes: tiny meshes (as tests/test_render.py builds them) rendered at ground-truth poses into a
96 x 128 image (f = 150 px, 0.4 m away: 30-40 px objects); the starting poses are 3-10 deg and
5-15 % of the diameter off, random axis and direction. Errors are measured in float64 numpy.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxpose.fit import Observation, fit_pose
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import Poses, fit_detections
from renderers import mesh_from_trimesh, render, stack_meshes

H, W = 160, 240
K = np.array([[150.0, 0.0, 119.5], [0.0, 150.0, 79.5], [0.0, 0.0, 1.0]], np.float32)


def _colored(tm: trimesh.Trimesh) -> trimesh.Trimesh:
    v = tm.vertices
    col = 0.5 + 0.35 * np.sin(60.0 * v * np.array([1.0, 1.2, 1.4]) + np.array([1.0, 2.0, 3.0]))
    rgba = np.concatenate([col * 255, np.full((len(v), 1), 255)], 1).astype(np.uint8)
    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=rgba)
    return tm


def _letter_l() -> trimesh.Trimesh:
    """An L of two 2 cm thick bars (8 and 4 cm long, 2 cm wide): asymmetric in silhouette."""
    foot = trimesh.creation.box((0.08, 0.02, 0.02))
    foot.apply_translation((0.0, -0.02, 0.0))
    stem = trimesh.creation.box((0.02, 0.04, 0.02))
    stem.apply_translation((-0.03, 0.01, 0.0))
    tm = trimesh.util.concatenate([foot, stem])
    tm.apply_translation(-tm.bounds.mean(0))
    return _colored(tm.subdivide().subdivide())


def _ellipsoid() -> trimesh.Trimesh:
    tm = trimesh.creation.icosphere(3, radius=1.0)
    tm.vertices *= np.array([0.05, 0.03, 0.04])
    return _colored(tm)


def _box() -> trimesh.Trimesh:
    return _colored(trimesh.creation.box((0.08, 0.05, 0.03)).subdivide().subdivide())


@functools.cache
def _objects() -> ObjectSet:
    meshes = [mesh_from_trimesh(tm) for tm in (_letter_l(), _box(), _ellipsoid())]
    return ObjectSet(meshes=stack_meshes(meshes, num_points=64), symmetric=jnp.zeros(3, bool))


def _rotvec_np(w) -> np.ndarray:
    th = np.linalg.norm(w)
    k = np.asarray(w, np.float64) / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _rot_err_deg(R_a, R_b) -> np.ndarray:
    M = np.swapaxes(np.asarray(R_a, np.float64), -1, -2) @ np.asarray(R_b, np.float64)
    cos = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos))


@functools.cache
def _render_fn():
    return jax.jit(functools.partial(render, height=H, width=W))


def _scene(obj: np.ndarray, seed: int):
    """N = 6 objects on a 2 x 3 grid of one image (no overlaps) over a random smooth background:
    the observation (shared image, per-instance masks), the ground truth and starting poses."""
    objects = _objects()
    rng = np.random.default_rng(seed)
    n = len(obj)
    R_gt = np.stack([_rotvec_np(rng.normal(size=3)) for _ in range(n)])
    z = np.full(n, 0.4)
    u = np.array([40.0, 120.0, 200.0] * 2)[:n] + rng.uniform(-5, 5, n)
    v = np.array([40.0] * 3 + [120.0] * 3)[:n] + rng.uniform(-5, 5, n)
    t_gt = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    out = _render_fn()(
        objects.meshes,
        jnp.asarray(obj, jnp.int32),
        jnp.asarray(R_gt, jnp.float32),
        jnp.asarray(t_gt, jnp.float32),
        jnp.tile(jnp.asarray(K)[None], (n, 1, 1)),
    )
    mask = np.asarray(out.tri_id) >= 0
    assert not np.any(mask.sum(0) > 1), "objects overlap"
    yy, xx = np.mgrid[0:H, 0:W] / 40.0
    phase = rng.uniform(0, 6, 3)
    image = 0.5 + 0.3 * np.sin(xx[..., None] * [1.0, 1.7, 0.6] + yy[..., None] + phase)
    depth = np.zeros((H, W))
    for k in range(n):
        image[mask[k]] = np.asarray(out.rgb[k])[mask[k]]
        depth[mask[k]] = np.asarray(out.depth[k])[mask[k]]
    diam = np.asarray(objects.meshes.diameter, np.float64)[obj]
    axis = rng.normal(size=(n, 3))
    angle = np.radians(rng.uniform(3.0, 10.0, n))
    R0 = np.stack(
        [
            _rotvec_np(a * x / np.linalg.norm(x)) @ R
            for a, x, R in zip(angle, axis, R_gt, strict=True)
        ]
    )
    d = rng.normal(size=(n, 3))
    d *= (rng.uniform(0.05, 0.15, n) * diam / np.linalg.norm(d, axis=1))[:, None]
    obs = Observation(
        image=jnp.asarray(image, jnp.float32),
        mask=jnp.asarray(mask),
        depth=jnp.asarray(depth, jnp.float32),
    )
    return obs, (R_gt, t_gt), (R0.astype(np.float32), (t_gt + d).astype(np.float32)), diam


def _errors(R, t, gt, diam):
    return _rot_err_deg(R, gt[0]), np.linalg.norm(np.asarray(t, np.float64) - gt[1], axis=1) / diam


STEPS = 50


@functools.cache
def _fit():
    """One compiled fit (N = 6, 50 steps) serves every test: the term weights are arguments."""

    @jax.jit
    def fit(objects, obj, R0, t0, obs, w_mask, w_rgb, w_depth):
        weights = {"mask": w_mask, "rgb": w_rgb, "depth": w_depth}
        return fit_pose(objects, obj, R0, t0, K, obs, steps=STEPS, weights=weights)

    return fit


def _recover(obj, seed, weights, max_ratio_rot, max_ratio_trans):
    """Fit one scene; check the starts are off and the mean errors shrink by the given ratios;
    return the fit and the per-instance errors (degrees, fraction of the diameter)."""
    obs, gt, (R0, t0), diam = _scene(np.asarray(obj), seed)
    fit = _fit()(_objects(), np.asarray(obj), R0, t0, obs, *weights)
    assert np.all(np.asarray(fit.valid))
    rot0, trans0 = _errors(R0, t0, gt, diam)
    assert 4.0 < np.mean(rot0) < 9.0 and 0.07 < np.mean(trans0) < 0.13
    rot, trans = _errors(fit.R, fit.t, gt, diam)
    assert np.mean(rot) < max_ratio_rot * np.mean(rot0), (rot, rot0)
    assert np.mean(trans) < max_ratio_trans * np.mean(trans0), (trans, trans0)
    return fit, (rot, trans)


# Thresholds: the worst of seeds 0-4 (30 instances per setting, this file's scenes), rounded up
# by about a third. Translation errors are 3D, over the object's diameter (8-10 cm); the starts
# average 6.5 deg and 10 %. "Ratio": mean error after / before, per seed.


def test_mask_only_recovers_pose():
    """Silhouettes of an L and a box. Over seeds 0-4: median rotation error per seed <= 2.2
    deg (mean <= 2.8; a box seen face on, or the L, can keep 8 deg of tilt its outline does
    not show), mean translation error <= 3.2 % (worst 11.5 %, nearly all depth: half a pixel
    of outline on a 40 px object is 1.2 % of the depth, 5 % of the diameter here; the lateral
    error averages 1.1 %); ratios <= 0.51 (rotation) and 0.34 (translation)."""
    fit, (rot, trans) = _recover([0, 1, 0, 1, 0, 1], 0, (1.0, 0.0, 0.0), 0.65, 0.45)
    assert np.median(rot) < 3.0 and np.mean(rot) < 3.7, rot
    assert np.mean(trans) < 0.043 and np.max(trans) < 0.15, trans
    # the returned pose is the best iterate: its loss is the smallest, never above the start
    losses = np.asarray(fit.losses)
    assert losses.shape == (6, STEPS + 1)
    np.testing.assert_array_equal(losses.min(1), losses[np.arange(6), fit.best_step])
    assert np.all(losses.min(1) <= losses[:, 0])


def test_mask_and_rgb_recover_pose():
    """With colour (brightness-normalised, the default), also the smooth ellipsoid, whose
    outline leaves its rotation ambiguous. Over seeds 0-4: median rotation error per seed <=
    1.0 deg (worst instance 4.2 deg), mean translation error per seed <= 3.6 % (worst instance
    15.8 %, the L's depth); ratios <= 0.20 and 0.37."""
    _, (rot, trans) = _recover([2, 1, 2, 0, 2, 1], 1, (1.0, 1.0, 0.0), 0.27, 0.5)
    assert np.median(rot) < 1.4 and np.max(rot) < 5.5, rot
    assert np.mean(trans) < 0.048 and np.max(trans) < 0.2, trans


def test_mask_and_depth_recover_pose():
    """Observed depth pins the translation: over seeds 0-4 <= 0.6 % of the diameter (0.6 mm);
    median rotation error per seed <= 0.94 deg (worst instance 3.8 deg, the ellipsoid); ratios
    <= 0.20 and 0.024."""
    _, (rot, trans) = _recover([2, 1, 2, 0, 2, 1], 3, (1.0, 0.0, 1.0), 0.27, 0.035)
    assert np.median(rot) < 1.3 and np.max(rot) < 5.0, rot
    assert np.max(trans) < 0.008, trans


def test_invalid_poses_stay_finite_under_jit():
    """A NaN and a behind-the-camera start, and an instance whose mask is empty: finite
    outputs, valid False for those three only."""
    obj = np.array([0, 1, 0, 1, 0, 1])
    obs, _, (R0, t0), _ = _scene(obj, seed=2)
    R0 = R0.copy()
    t0 = t0.copy()
    R0[0, 0, 0] = np.nan
    t0[1, 2] = -0.3
    mask = np.asarray(obs.mask).copy()
    mask[2] = False
    obs = Observation(image=obs.image, mask=jnp.asarray(mask), depth=obs.depth)
    fit = _fit()(_objects(), obj, R0, t0, obs, 1.0, 0.0, 0.0)
    assert np.asarray(fit.valid).tolist() == [False, False, False, True, True, True]
    for x in (fit.R, fit.t, fit.losses):
        assert np.all(np.isfinite(np.asarray(x)))


def test_fit_detections_fits_detections_to_depth():
    """The estimator's fit (`make_estimator(fit_steps=K)`): each detection of a (B = 1, D = 7)
    batch fitted to observed depth alone, no mask, a wall 0.6 m behind the objects as an RGB-D
    camera sees it. Over seeds 0-4 of this object set (an L and a box): mean translation error
    per seed 8.6-12 % -> 0.8-1.2 % of the diameter (ratio <= 0.14), mean rotation error
    5.5-7.8 -> 1.1-2.6 deg (ratio <= 0.36); with the ellipsoid, whose rotation depth leaves
    ambiguous, rotation ratios 0.53-0.75. The invalid 7th slot and PPN's / MARN's stages stay
    as they were."""
    obj = np.array([0, 1, 0, 1, 0, 1])
    obs, gt, (R0, t0), diam = _scene(obj, seed=4)
    depth = np.where(np.asarray(obs.depth) > 0, np.asarray(obs.depth), 0.6).astype(np.float32)
    R_pad = np.concatenate([R0, np.eye(3, dtype=np.float32)[None]])[None]  # (1, 7, 3, 3)
    t_pad = np.concatenate([t0, [[0.05, 0.0, 0.4]]]).astype(np.float32)[None]
    poses = Poses(
        R=jnp.asarray(R_pad),
        t=jnp.asarray(t_pad),
        obj_idx=jnp.asarray(np.r_[obj, 0][None], jnp.int32),
        score=jnp.ones((1, 7)),
        valid=jnp.asarray([[True] * 6 + [False]]),
        R_iters=jnp.asarray(R_pad)[:, :, None],
        t_iters=jnp.asarray(t_pad)[:, :, None],
    )
    fitted = jax.jit(functools.partial(fit_detections, steps=STEPS))(
        _objects(), obs.image[None], jnp.asarray(K)[None], poses, depth=jnp.asarray(depth)[None]
    )
    rot0, trans0 = _errors(R0, t0, gt, diam)
    rot, trans = _errors(np.asarray(fitted.R[0, :6]), np.asarray(fitted.t[0, :6]), gt, diam)
    assert np.mean(trans) < 0.016 and np.mean(trans) < 0.19 * np.mean(trans0), (trans, trans0)
    assert np.mean(rot) < 0.48 * np.mean(rot0), (rot, rot0)
    np.testing.assert_array_equal(np.asarray(fitted.R[0, 6]), R_pad[0, 6])
    np.testing.assert_array_equal(np.asarray(fitted.t[0, 6]), t_pad[0, 6])
    for a, b in ((fitted.R_iters, poses.R_iters), (fitted.t_iters, poses.t_iters)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_vmap_over_images_matches_separate_calls():
    """vmap over a batch of images (each with its own instances) gives each image's own fit."""
    obj = np.array([0, 1, 0, 1, 0, 1])
    scenes = [_scene(obj, seed) for seed in (0, 1)]
    fit = functools.partial(fit_pose, steps=3, weights={"mask": 1.0, "rgb": 1.0})
    obs = jax.tree.map(lambda *x: jnp.stack(x), *[s[0] for s in scenes])
    R0 = np.stack([s[2][0] for s in scenes])
    t0 = np.stack([s[2][1] for s in scenes])
    batched = jax.jit(jax.vmap(lambda o, R, t, ob: fit(_objects(), o, R, t, K, ob)))(
        np.stack([obj, obj]), R0, t0, obs
    )
    for b, (ob, _, (R0_b, t0_b), _) in enumerate(scenes):
        single = jax.jit(lambda R, t, ob: fit(_objects(), obj, R, t, K, ob))(R0_b, t0_b, ob)
        np.testing.assert_allclose(batched.losses[b], single.losses, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(batched.t[b], single.t, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(weights={"depth": 1.0}), "observation.depth is None"),
        (dict(weights={"mask": 1.0, "colour": 1.0}), "unknown term 'colour'"),
        (dict(weights={"mask": 0.0}), "weight > 0"),
        (dict(weights={"mask": -1.0}), r"weights\['mask'\]"),
        (dict(steps=0), "steps"),
        (dict(crop_size=4), "crop_size"),
        (dict(learning_rate=float("nan")), "learning_rate"),
        (dict(R0=np.zeros((2, 3, 3))), "R0"),
        (dict(t0=np.zeros((3,))), "t0"),
        (dict(K=np.zeros((2, 2))), "K"),
        (dict(obj_idx=np.zeros(3, np.float32)), "obj_idx"),
        (dict(image=np.zeros((2, H, W, 3))), "observation.image"),
        (dict(image=np.zeros((H, W))), "observation.image"),
        (dict(mask=np.zeros((2, H, W))), "observation.mask"),
        (dict(mask=np.zeros((3, H, W + 1))), "observation.mask"),
    ],
)
def test_bad_input_raises(kwargs, match):
    n = 3
    args = dict(
        obj_idx=np.zeros(n, np.int32),
        R0=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        t0=np.tile(np.array([0.0, 0.0, 0.4], np.float32), (n, 1)),
        K=K,
        image=np.zeros((H, W, 3), np.float32),
        mask=np.zeros((n, H, W), bool),
    )
    fit_kw = {k: kwargs.pop(k) for k in list(kwargs) if k not in args}
    args.update(kwargs)
    obs = Observation(image=args.pop("image"), mask=args.pop("mask"))
    with pytest.raises(ValueError, match=match):
        fit_pose(_objects(), args["obj_idx"], args["R0"], args["t0"], args["K"], obs, **fit_kw)
