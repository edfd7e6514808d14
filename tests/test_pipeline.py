"""The assembled estimator: refinement scan, make_estimator under jit / vmap / grad, gradients
through the render into PPN (finite differences), finite outputs on bad input under jit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose import geometry
from jaxpose.config import load_config, override
from jaxpose.data.bop import BopDataset
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, make_estimator, refine


@pytest.fixture(scope="module")
def setup(tiny_dataset_root):
    cfg = override(
        load_config("configs/tiny"),
        **{"pipeline.conf_threshold": 0.0, "loss.num_points": 200, "pipeline.max_detections": 2},
    )
    ds = BopDataset(tiny_dataset_root, split="train")
    objects = ObjectSet.from_dataset(ds, num_points=cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    variables = model.init(jax.random.key(0, impl="rbg"))
    # MARN's heads start at the exact identity update; randomise them so refinement moves
    variables["marn"]["params"]["pose_block"] = jax.tree.map(
        lambda x: x + 0.05 * jax.random.normal(jax.random.PRNGKey(1), x.shape, x.dtype),
        variables["marn"]["params"]["pose_block"],
    )
    images = np.stack([ds[i].rgb for i in range(2)])
    return cfg, ds, objects, model, variables, images


def _tree_close(a, b, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), atol=atol)


def test_estimator_jit_eager_vmap_agree(setup):
    cfg, ds, objects, model, variables, images = setup
    # fixed crops: through zoomed crops (scale from the projected box) a random MARN amplifies
    # eager-vs-XLA rounding past atol 2e-3 after two iterations (measured 4e-3 on one pose)
    cfg = override(cfg, **{"pipeline.crop_mode": "fixed"})
    estimate = make_estimator(variables, objects, ds[0].K, cfg)
    poses = estimate(images)
    b, d = images.shape[0], cfg.pipeline.max_detections
    assert poses.R.shape == (b, d, 3, 3) and poses.t.shape == (b, d, 3)
    assert poses.R_iters.shape == (b, d, cfg.pipeline.iterations + 1, 3, 3)
    assert poses.valid.dtype == jnp.bool_
    for leaf in jax.tree.leaves(poses):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    # refinement moved the poses away from the PPN ones
    assert float(jnp.abs(poses.t_iters[..., -1, :] - poses.t_iters[..., 0, :]).max()) > 0

    with jax.disable_jit():
        eager = estimate(images)
    _tree_close(poses, eager, atol=2e-3)

    # under the caller's own jit and vmap (over a leading axis of single-image batches)
    jitted = jax.jit(estimate)(images)
    _tree_close(poses, jitted, atol=1e-4)
    vmapped = jax.vmap(estimate)(images[:, None])
    _tree_close(poses, jax.tree.map(lambda x: x[:, 0], vmapped), atol=2e-3)


def test_estimator_rejects_bad_images(setup):
    cfg, ds, objects, model, variables, images = setup
    estimate = make_estimator(variables, objects, {"K": ds[0].K, "height": 96, "width": 128}, cfg)
    with pytest.raises(ValueError, match="images"):
        estimate(images[..., 0])  # grayscale
    with pytest.raises(ValueError, match="images"):
        estimate(images[:, :50])
    with pytest.raises(ValueError, match="camera"):
        make_estimator(variables, objects, np.eye(4), cfg)


def test_estimator_finite_on_nan_image(setup):
    cfg, ds, objects, model, variables, images = setup
    estimate = make_estimator(variables, objects, ds[0].K, cfg)
    bad = images.astype(np.float32) / 255.0
    bad[0, :10] = np.nan
    bad[1] = np.inf
    poses = estimate(bad)
    for leaf in jax.tree.leaves(poses):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def _refine_loss(model, objects, images, K, obj_idx, R_gt, t_gt, marn_vars, R0, t0):
    ref = refine(model, marn_vars, objects, images, K, R0, t0, obj_idx, iterations=1)
    R = ref.R_iters[:, -1]
    t = ref.t_iters[:, -1]
    pts = objects.meshes.points[obj_idx.reshape(-1)]
    err = geometry.transform_points(R, t, pts) - geometry.transform_points(R_gt, t_gt, pts)
    return jnp.mean(jnp.sqrt(jnp.sum(err**2, -1) + 1e-12))


def test_refinement_gradient_matches_finite_differences(setup):
    """d L_ref / d (initial translation) through render, crop and MARN vs central differences.

    The render's share of the gradient is checked to be large enough (7-10 % of each component
    here, measured against `pipeline.stop_gradient_render`) that a missing render gradient fails
    the test.
    """
    cfg, ds, objects, model, variables, images = setup
    sample = ds[0]
    images_f = jnp.asarray(images[:1], jnp.float32) / 255.0
    K = jnp.asarray(sample.K)[None]
    obj_idx = jnp.asarray([[ds.obj_index(int(sample.instances.obj_id[0]))]], jnp.int32)
    R_gt = jnp.asarray(sample.instances.R[:1])
    t_gt = jnp.asarray(sample.instances.t[:1])
    R0 = R_gt[None] @ geometry.axis_angle_to_rotmat(jnp.array([0.1, -0.05, 0.08]))
    t0 = (t_gt + jnp.array([[0.01, -0.008, 0.03]]))[None]

    def loss_of(m):
        args = (m, objects, images_f, K, obj_idx, R_gt, t_gt, variables["marn"], R0)
        return jax.jit(functools.partial(_refine_loss, *args))

    loss = loss_of(model)
    g = np.asarray(jax.grad(loss)(t0)).ravel()
    no_render = PoseModel(
        cfg=override(cfg, **{"pipeline.stop_gradient_render": True}), num_classes=model.num_classes
    )
    g_stop = np.asarray(jax.grad(loss_of(no_render))(t0)).ravel()
    # the render's share per axis (here 10 %, 7 %, 8 % of each component): a missing render
    # gradient gives g == g_stop
    assert np.all(np.isfinite(g)) and np.all(np.abs(g - g_stop) > 0.05 * np.abs(g))
    # Steps of 1e-5 m move the object ~0.001 px here; larger ones can cross the jumps of the
    # raster inside the silhouette (creases of flat-shaded meshes), which antialiasing does not
    # smooth: with configs/tiny's pose block at 1/4 width, h = 1e-4 gave 2.61, 2.19, 0.82
    # against the analytic 2.38, 2.40, 0.74 (1e-5: 2.36, 2.37, 0.75; 3e-5: 2.37, 2.33, 0.75)
    for h in (1e-5, 3e-5):
        for axis in range(3):
            e = jnp.zeros_like(t0).at[..., axis].set(h)
            fd = (loss(t0 + e) - loss(t0 - e)) / (2 * h)
            np.testing.assert_allclose(g[axis], float(fd), rtol=0.05, atol=2e-3)


def test_render_at_ground_truth_overlays_the_real_crop(setup):
    """The geometry MARN learns from, on the synthetic set's own annotations: for instances at
    least 95 % visible, the render at the ground-truth pose through `real_crops`' K_crop covers
    the pixels of the dataset's mask cut by the same `real_crops` (IoU >= 0.88 for these
    100-250 px objects, where the edge pixels weigh), better than with K_crop's principal point
    off by half a pixel either way (no half-pixel convention slip between cutting and
    rendering), and half a diameter of shift along x breaks the overlay."""
    from jaxpose.pipeline import real_crops
    from renderers import render

    cfg, ds, objects, _, _, _ = setup
    size = cfg.pipeline.crop_size
    meshes = objects.meshes
    offsets = ((0.0, 0.0), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5))
    ious, shifted = {o: [] for o in offsets}, []

    def iou(a, b):
        return (a & b).sum() / max((a | b).sum(), 1)

    for i in range(len(ds)):
        s = ds[i]
        inst = s.instances
        for n in np.flatnonzero(inst.visib_fract >= 0.95):
            idx = jnp.asarray([ds.obj_index(int(inst.obj_id[n]))], jnp.int32)
            mask_img = np.repeat(inst.mask_visib[n][None, ..., None], 3, -1).astype(np.float32)
            R, t = jnp.asarray(inst.R[n][None]), jnp.asarray(inst.t[n][None])
            crop, K_crop, ok = real_crops(
                jnp.asarray(mask_img), jnp.asarray(s.K[None]), R[None], t[None],
                meshes.bbox_min[idx][None], meshes.bbox_max[idx][None], cfg,
            )  # fmt: skip
            assert bool(ok[0])
            cut = np.asarray(crop[0, ..., 0]) > 0.5

            # one render call: the principal-point offsets, then the pose half a diameter off
            Ks = jnp.concatenate(
                [K_crop.at[:, 0, 2].add(dx).at[:, 1, 2].add(dy) for dx, dy in offsets] + [K_crop]
            )
            t_off = t + jnp.array([[0.5 * float(meshes.diameter[idx[0]]), 0.0, 0.0]])
            ts = jnp.concatenate([jnp.repeat(t, len(offsets), 0), t_off])
            k = len(offsets) + 1
            masks = render(
                meshes, jnp.repeat(idx, k), jnp.repeat(R, k, 0), ts, Ks, height=size, width=size
            ).mask
            masks = np.asarray(masks) > 0.5
            for o, m in zip(offsets, masks[:-1], strict=True):
                ious[o].append(iou(cut, m))
            shifted.append(iou(cut, masks[-1]))
        if len(shifted) >= 4:
            break
    mean = {o: float(np.mean(v)) for o, v in ious.items()}
    print(f"IoU at the ground truth {np.round(ious[(0.0, 0.0)], 3)}, mean by K_crop offset "
          f"{mean}, half a diameter off {np.round(shifted, 3)}")  # fmt: skip
    assert len(shifted) >= 4, "too few well-visible instances in the tiny dataset"
    assert min(ious[(0.0, 0.0)]) >= 0.88, ious
    assert all(mean[(0.0, 0.0)] > mean[o] for o in offsets[1:]), mean
    assert max(shifted) < 0.5, shifted
