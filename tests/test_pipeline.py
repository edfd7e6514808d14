"""The assembled estimator: refinement scan, make_estimator under jit / vmap / grad, gradients
through the render into PPN (finite differences), finite outputs on bad input under jit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_HW, all_finite, random_like

from jaxpose import decode, geometry
from jaxpose.config import load_config, override
from jaxpose.data.bop import BopDataset
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, bounded_update, make_estimator, refine, sanitize_pose

H, W = TINY_HW


@pytest.fixture(scope="module")
def setup(tiny_dataset_root):
    cfg = override(
        load_config("configs/tiny"),
        **{"pipeline.conf_threshold": 0.0, "loss.num_points": 200, "pipeline.max_detections": 2},
    )
    ds = BopDataset(tiny_dataset_root, split="train")
    objects = ObjectSet.from_dataset(ds, num_points=cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    variables = _randomised_marn(model.init(jax.random.key(0, impl="rbg")))
    images = np.stack([ds[i].rgb for i in range(2)])
    return cfg, ds, objects, model, variables, images


def _randomised_marn(variables):
    """MARN's heads start at the exact identity update; randomise them so refinement moves."""
    variables["marn"]["params"]["pose_block"] = jax.tree.map(
        lambda x: x + 0.05 * jax.random.normal(jax.random.PRNGKey(1), x.shape, x.dtype),
        variables["marn"]["params"]["pose_block"],
    )
    return variables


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


def test_estimator_fit_steps_fits_to_depth_after_marn(setup):
    """make_estimator(fit_steps=K): estimate(images, depth); fit_pose moves the final poses of
    valid detections and leaves PPN's / MARN's stages as the plain estimator's (accuracy of
    the fit: tests/test_fit.py)."""
    cfg, ds, objects, model, variables, images = setup
    plain = make_estimator(variables, objects, ds[0].K, cfg)(images)
    estimate = make_estimator(variables, objects, ds[0].K, cfg, fit_steps=2)
    with pytest.raises(ValueError, match=r"estimate\(images, depth\)"):
        estimate(images)
    with pytest.raises(ValueError, match="depth must have shape"):
        estimate(images, np.zeros((2, 10, 10), np.float32))
    poses = estimate(images, np.full(images.shape[:3], 0.8, np.float32))
    assert all_finite(poses)
    for a, b in ((poses.R_iters, plain.R_iters), (poses.t_iters, plain.t_iters)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    valid = np.asarray(plain.valid)
    assert valid.any()  # (invalid slots stay put: tests/test_fit.py's fit_detections test)
    moved = np.abs(np.asarray(poses.t) - np.asarray(plain.t)).max(axis=-1)
    assert moved[valid].max() > 1e-4


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fit_steps=-1), "fit_steps must be an int >= 0"),
        (dict(fit_steps=2.0), "fit_steps must be an int >= 0"),
        (dict(fit_steps=2, fit_options={"steps": 3}), "pass fit_steps"),
        (dict(fit_steps=2, fit_options={"weights": {"mask": 1.0}}), "no masks"),
        (dict(fit_steps=2, fit_options=[("zoom", 2.0)]), "fit_options must be a dict"),
    ],
)
def test_estimator_rejects_bad_fit_settings(tiny_objects, kwargs, match):
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    with pytest.raises((ValueError, TypeError), match=match):
        make_estimator(None, tiny_objects, K, load_config("configs/tiny"), **kwargs)


def _refine_loss(model, objects, images, K, obj_idx, R_gt, t_gt, marn_vars, R0, t0):
    ref = refine(model, marn_vars, objects, images, K, R0, t0, obj_idx, iterations=1)
    R = ref.R_iters[:, -1]
    t = ref.t_iters[:, -1]
    pts = objects.meshes.points[obj_idx.reshape(-1)]
    err = geometry.transform_points(R, t, pts) - geometry.transform_points(R_gt, t_gt, pts)
    return jnp.mean(jnp.sqrt(jnp.sum(err**2, -1) + 1e-12))


def test_refinement_gradient_matches_finite_differences(setup):
    """d L_ref / d (initial translation) through render, crop and MARN vs central differences,
    for configs/tiny's MARN and for one with the embedding at 1/16 width on masked crops.

    On the latter the render's share of the gradient is checked to be large enough (7-10 % of
    each component here, measured against `pipeline.stop_gradient_render`) that a missing
    render gradient fails the test. With configs/tiny's 1/4-width embedding on unmasked crops
    the random embedding of the real crop dominates (the render's share is 1-7.5 %), too little
    to tell a missing render gradient from rounding, so only the total is checked there.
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

    narrow_cfg = override(
        cfg, **{"model.marn_width": 1 / 16, "pipeline.zoom": 1.5, "pipeline.box_mask": True}
    )
    narrow = PoseModel(cfg=narrow_cfg, num_classes=model.num_classes)
    narrow_marn = _randomised_marn(narrow.init(jax.random.key(0, impl="rbg")))["marn"]

    def loss_of(m, marn_vars):
        args = (m, objects, images_f, K, obj_idx, R_gt, t_gt, marn_vars, R0)
        return jax.jit(functools.partial(_refine_loss, *args))

    no_render = PoseModel(
        cfg=override(narrow_cfg, **{"pipeline.stop_gradient_render": True}),
        num_classes=model.num_classes,
    )
    narrow_loss = loss_of(narrow, narrow_marn)
    g_narrow = np.asarray(jax.grad(narrow_loss)(t0)).ravel()
    g_stop = np.asarray(jax.grad(loss_of(no_render, narrow_marn))(t0)).ravel()
    # the render's share per axis (here 10 %, 7 %, 8 %): a missing render gradient gives
    # g == g_stop
    assert np.all(np.isfinite(g_narrow))
    assert np.all(np.abs(g_narrow - g_stop) > 0.05 * np.abs(g_narrow))
    # The loss is rough at the scale of a few 1e-5 m: the crops' bilinear samples cross pixel
    # borders and the raster's jumps inside the silhouette (creases of flat-shaded meshes) are
    # not smoothed, so the analytic gradient itself varies between starts 2e-5 m apart: by
    # about 5 % (standard deviation) on masked crops, by up to 20 % on configs/tiny's unmasked
    # ones (the background's texture is in them). Central differences with h <= 1e-5 (0.001
    # px) see the local gradient on masked crops; larger steps average it (embedding 1/4,
    # masked, axis 1: analytic -0.552; h = 3e-6, 1e-5, 3e-5, 1e-4: -0.547, -0.537, -0.513,
    # -0.505; the mean analytic gradient of six starts 2e-5 m away: -0.525). On configs/tiny's
    # crops only h of 2e-6 to 3e-6 does (axis 0: analytic -0.616; h = 1e-6, 2e-6, 3e-6, 1e-5:
    # -0.572, -0.618, -0.596, -0.573; below 2e-6 float32 rounding of the loss shows), within
    # 4 % on every axis, so 8 % there.
    tiny_loss = loss_of(model, variables["marn"])
    g_tiny = np.asarray(jax.grad(tiny_loss)(t0)).ravel()
    for loss, g, steps, rtol in (
        (narrow_loss, g_narrow, (3e-6, 1e-5), 0.05),
        (tiny_loss, g_tiny, (2e-6, 3e-6), 0.08),
    ):
        for h in steps:
            for axis in range(3):
                e = jnp.zeros_like(t0).at[..., axis].set(h)
                fd = (loss(t0 + e) - loss(t0 - e)) / (2 * h)
                np.testing.assert_allclose(g[axis], float(fd), rtol=rtol, atol=2e-3)


def test_unrolled_refinement_equals_the_scan_loop_in_values_and_gradients(setup):
    """`pipeline.unroll_iterations` (the default) changes how XLA runs the iterations, not
    what they give: poses and the gradient into the start pose equal the rolled loop's, and
    the unrolled program has no while loop (at 1 iteration too, where JAX keeps the loop for
    `unroll=True`)."""
    cfg, ds, objects, model, variables, images = setup
    sample = ds[0]
    images_f = jnp.asarray(images[:1], jnp.float32) / 255.0
    K = jnp.asarray(sample.K)[None]
    obj_idx = jnp.asarray([[ds.obj_index(int(sample.instances.obj_id[0]))]], jnp.int32)
    R_gt, t_gt = jnp.asarray(sample.instances.R[:1]), jnp.asarray(sample.instances.t[:1])
    R0 = R_gt[None] @ geometry.axis_angle_to_rotmat(jnp.array([0.1, -0.05, 0.08]))
    t0 = (t_gt + jnp.array([[0.01, -0.008, 0.03]]))[None]
    out = {}
    for unroll in (True, False):
        m = PoseModel(cfg=override(cfg, **{"pipeline.unroll_iterations": unroll}),
                      num_classes=model.num_classes)  # fmt: skip
        for iterations in (1, 2):

            def loss(t, m=m, iterations=iterations):
                ref = refine(m, variables["marn"], objects, images_f, K, R0, t, obj_idx,
                             iterations)  # fmt: skip
                return jnp.sum(ref.t_iters[:, -1] ** 2) + jnp.sum(ref.R_iters[:, -1]), ref

            f = jax.jit(jax.value_and_grad(loss, has_aux=True))
            (value, ref), grad = f(t0)
            out[unroll, iterations] = (value, ref.R_iters, ref.t_iters, grad)
            hlo = f.lower(t0).as_text()
            assert ("stablehlo.while" in hlo) == (not unroll)
    for iterations in (1, 2):
        # float32 rounding in another order (2e-5 in the second iteration's rotation here)
        *values, grad = out[True, iterations]
        *want, grad_want = out[False, iterations]
        for a, b in zip(values, want, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
        # the gradient through the raster is rough: a pose 2e-5 away puts pixels across its
        # jumps (tests/test_train.py), here 1.4 % of the gradient's norm after 2 iterations
        tol = 1e-4 if iterations == 1 else 0.03
        err = np.linalg.norm(np.asarray(grad) - np.asarray(grad_want))
        assert err <= tol * np.linalg.norm(np.asarray(grad_want)), (iterations, grad, grad_want)


def test_stop_gradient_switches_cut_only_their_path(setup):
    """`pipeline.stop_gradient_iterations` cuts the gradient from the second iteration's pose
    back to the start pose and leaves the first iteration's; `pipeline.stop_gradient_crop`
    makes the real crop a constant of the pose and the render keeps a gradient (MARN's
    variant 1, the cheapest to compile: the switches act before MARN)."""
    cfg, ds, objects, model, variables, images = setup
    sample = ds[0]
    images_f = jnp.asarray(images[:1], jnp.float32) / 255.0
    K = jnp.asarray(sample.K)[None]
    obj_idx = jnp.asarray([[ds.obj_index(int(sample.instances.obj_id[0]))]], jnp.int32)
    R0 = jnp.asarray(sample.instances.R[:1])[None]
    t0 = (jnp.asarray(sample.instances.t[:1]) + jnp.array([[0.01, -0.008, 0.03]]))[None]
    cfg = override(cfg, **{"model.variant": 1})
    marn = _randomised_marn(PoseModel(cfg=cfg, num_classes=model.num_classes).init(
        jax.random.key(0, impl="rbg")))["marn"]  # fmt: skip

    def grads(**switches):
        """|d/d t0| of the sums of t after iterations 1 and 2, real and rendered crop 1."""
        m = PoseModel(cfg=override(cfg, **switches), num_classes=model.num_classes)

        def sums(t):
            ref = refine(m, marn, objects, images_f, K, R0, t, obj_idx, 2)
            rec = ref.records
            return jnp.stack([jnp.sum(ref.t_iters[:, 1]), jnp.sum(ref.t_iters[:, 2]),
                              jnp.sum(rec.real[0]), jnp.sum(rec.rendered[0])])  # fmt: skip

        jac = jax.jit(jax.jacrev(sums))(t0)  # (4, 1, 1, 3)
        return np.linalg.norm(np.asarray(jac).reshape(4, -1), axis=1)

    full = grads()
    assert np.all(full > 0)
    iters = grads(**{"pipeline.stop_gradient_iterations": True})
    np.testing.assert_allclose(iters[[0, 2, 3]], full[[0, 2, 3]], rtol=1e-5)
    assert iters[1] == 0.0
    crop = grads(**{"pipeline.stop_gradient_crop": True})
    # the render still follows the pose (K_crop, from the window, is now a constant too, so
    # its gradient is not the full one's)
    assert crop[0] > 0 and crop[2] == 0.0 and crop[3] > 0


def test_zoom_later_gives_the_later_iterations_their_window(setup):
    """`pipeline.zoom_later`: two iterations equal one at `zoom` followed by one at
    `zoom_later` from its pose (the zoom traced through the scan against a static number), and
    the second window's scale is crop_size over zoom_later x the projected box's larger side,
    computed here in float64 numpy."""
    cfg, ds, objects, model, variables, images = setup
    sample = ds[0]
    images_f = jnp.asarray(images[:1], jnp.float32) / 255.0
    K = jnp.asarray(sample.K)[None]
    o = ds.obj_index(int(sample.instances.obj_id[0]))
    obj_idx = jnp.asarray([[o]], jnp.int32)
    R0 = jnp.asarray(sample.instances.R[:1])[None]
    t0 = (jnp.asarray(sample.instances.t[:1]) + jnp.array([[0.01, -0.008, 0.03]]))[None]
    assert cfg.pipeline.crop_mode == "zoom" and cfg.pipeline.zoom == 2.0

    def run(iterations, R, t, **changes):
        m = PoseModel(cfg=override(cfg, **changes), num_classes=model.num_classes)
        return refine(m, variables["marn"], objects, images_f, K, R, t, obj_idx, iterations)

    both = run(2, R0, t0, **{"pipeline.zoom_later": 1.0})
    first = run(1, R0, t0)
    second = run(1, first.R_iters[:, 1][None], first.t_iters[:, 1][None],
                 **{"pipeline.zoom": 1.0})  # fmt: skip
    np.testing.assert_allclose(both.t_iters[:, 1], first.t_iters[:, 1], atol=1e-6)
    np.testing.assert_allclose(both.t_iters[:, 2], second.t_iters[:, 1], atol=1e-5)
    np.testing.assert_allclose(both.R_iters[:, 2], second.R_iters[:, 1], atol=1e-5)
    np.testing.assert_allclose(both.records.real[1], second.records.real[0], atol=1e-5)
    none = run(0, R0, t0, **{"pipeline.zoom_later": 1.0})  # no iteration: the input pose
    np.testing.assert_array_equal(none.t_iters[:, 0], np.asarray(t0).reshape(1, 3))

    # the scale of each window from the pose it started at, in float64
    m = objects.meshes
    lo, hi = np.asarray(m.bbox_min[o], np.float64), np.asarray(m.bbox_max[o], np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])  # fmt: skip
    Kn = np.asarray(sample.K, np.float64)
    for it, zoom in ((0, 2.0), (1, 1.0)):
        R = np.asarray(both.R_iters[0, it], np.float64)
        t = np.asarray(both.t_iters[0, it], np.float64)
        uvw = (corners @ R.T + t) @ Kn.T
        uv = uvw[:, :2] / uvw[:, 2:]
        extent = np.max(uv.max(0) - uv.min(0))
        want = cfg.pipeline.crop_size / (zoom * extent)
        np.testing.assert_allclose(float(both.records.scale[it, 0]), want, rtol=1e-5)


def test_render_at_ground_truth_overlays_the_real_crop(setup):
    """The geometry MARN learns from, on the synthetic set's own annotations: for instances at
    least 95 % visible, the render at the ground-truth pose through `real_crops`' K_crop covers
    the pixels of the dataset's mask cut by the same `real_crops` (IoU >= 0.87 for these
    100-250 px objects, where the edge pixels weigh: 0.88-0.96 at configs/tiny's zoom 2,
    0.88 and up at zoom 1.5), better than with K_crop's principal point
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
    assert min(ious[(0.0, 0.0)]) >= 0.87, ious
    assert all(mean[(0.0, 0.0)] > mean[o] for o in offsets[1:]), mean
    assert max(shifted) < 0.5, shifted


# ----------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def estimate(tiny_objects):
    """make_estimator's function for 96 x 128 images (variables unused: shapes fail first)."""
    cfg = load_config("configs/tiny", ["loss.num_points=50"])
    K = np.array([[114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]], np.float32)
    return make_estimator(None, tiny_objects, {"K": K, "height": H, "width": W}, cfg)


@pytest.mark.parametrize(
    "images, match",
    [
        (np.zeros((H, W, 3), np.uint8), r"shape \(B, H, W, 3\) RGB, got \(96, 128, 3\)"),
        (np.zeros((2, H, W, 1), np.uint8), r"RGB, got \(2, 96, 128, 1\)"),
        (np.zeros((2, H, W, 4), np.uint8), r"RGB, got \(2, 96, 128, 4\)"),
        (np.zeros((2, 3, H, W), np.float32), r"RGB, got \(2, 3, 96, 128\)"),
        (np.zeros((2, H, W, 3), np.int32), "uint8 or float dtype, got int32"),
        (np.zeros((2, H, W, 3), np.uint16), "uint8 or float dtype, got uint16"),
        (np.zeros((2, H, W, 3), bool), "uint8 or float dtype, got bool"),
        (np.zeros((2, H, W, 3), np.complex64), "uint8 or float dtype, got complex64"),
        (np.zeros((2, 2 * H, 2 * W, 3), np.uint8), "expected 96 x 128 images .* got 192 x 256"),
        ([np.zeros((H, W, 3), np.uint8)], r"expected an array .* got list"),
    ],
)
def test_estimator_rejects_bad_image_arrays(estimate, images, match):
    with pytest.raises(ValueError, match=f"images: .*{match}"):
        estimate(images)


@pytest.mark.parametrize(
    "camera, match",
    [
        (np.eye(3)[:2], r"3 x 3 intrinsics matrix, got shape \(2, 3\)"),
        (np.full((3, 3), np.nan), "finite 3 x 3 intrinsics"),
        (np.arange(9.0), r"got shape \(9,\)"),
    ],
)
def test_estimator_rejects_bad_camera(tiny_objects, camera, match):
    cfg = load_config("configs/tiny")
    with pytest.raises(ValueError, match=f"camera: .*{match}"):
        make_estimator(None, tiny_objects, camera, cfg)


@pytest.mark.parametrize(
    "camera, match",
    [
        ({"height": H, "width": W}, "needs a 'K' entry"),
        (np.zeros((3, 3)), "not an intrinsics matrix"),
        ([[114.5, 0, 64.6], [0.5, 114.7, 48.0], [0, 0, 1]], "not an intrinsics matrix"),
        ({"K": np.eye(3), "height": H}, "both 'height' and 'width'"),
        ({"K": [["a"] * 3] * 3}, "not a numeric"),
    ],
)
def test_estimator_rejects_camera_without_intrinsics(tiny_objects, camera, match):
    with pytest.raises(ValueError, match=f"camera: .*{match}"):
        make_estimator(None, tiny_objects, camera, load_config("configs/tiny"))


TINY_CFG = ["loss.num_points=50", "pipeline.max_detections=2", "pipeline.iterations=2"]


@pytest.fixture(scope="module")
def model(tiny_objects):
    cfg = load_config("configs/tiny", TINY_CFG)
    return PoseModel(cfg=cfg, num_classes=tiny_objects.num_classes)


@pytest.fixture(scope="module")
def random_variables(model):
    """Random variables of both nets without compiling `init` (MARN's update head random too,
    so refinement moves)."""
    return random_like(jax.eval_shape(model.init, jax.random.key(0, impl="rbg")), 0)


@pytest.fixture(scope="module")
def scene(tiny_dataset_root):
    s = BopDataset(tiny_dataset_root, split="test", preset="synthetic")[0]
    return jnp.asarray(s.rgb[None], jnp.float32) / 255.0, jnp.asarray(s.K[None])


def test_sanitize_pose_marks_and_replaces_bad_poses():
    eye = np.eye(3, dtype=np.float32)
    R = np.stack([eye, np.full((3, 3), np.nan), eye, eye, eye, np.full((3, 3), np.inf)])
    t = np.array(
        [[0, 0, 0.7], [0, 0, 0.7], [0, 0, -0.5], [0, 0, 0.01], [np.inf, 0, 1], [0, 0, 0.7]],
        np.float32,
    )
    R_out, t_out, ok = jax.jit(sanitize_pose, static_argnums=2)(R, t, 0.05)
    np.testing.assert_array_equal(ok, [True, False, False, False, False, False])
    assert all_finite((R_out, t_out))
    np.testing.assert_array_equal(R_out[1:], np.broadcast_to(eye, (5, 3, 3)))
    np.testing.assert_array_equal(t_out[1:], np.broadcast_to([0, 0, 1.0], (5, 3)))
    np.testing.assert_array_equal(t_out[0], t[0])


def test_bounded_update_clamps_huge_and_non_finite_marn_outputs(model):
    p = model.cfg.pipeline
    n = 6
    R = jnp.broadcast_to(jnp.eye(3), (1, n, 3, 3))
    t = jnp.array([[[0, 0, 0.5]] * 5 + [[0, 0, 0.1]]], jnp.float32)
    K = jnp.broadcast_to(jnp.array([[114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]]), (1, n, 3, 3))
    inf, nan = np.inf, np.nan
    out = {
        "dq": jnp.array([[[1e30, 1e30, 0, 0], [inf, 0, 0, 0], [0, 0, 0, 0], [nan, 1, 0, 0],
                          [1, 0, 0, 0], [1, 0, 0, 0]]]),
        "dc_px": jnp.array([[[1e9, -1e9], [inf, -inf], [nan, nan], [3, 4], [0, 0], [0, 0]]]),
        "dz": jnp.array([[-1e9, 1e9, nan, inf, -inf, -1e9]]),
    }  # fmt: skip
    R_new, t_new = jax.jit(lambda *a: bounded_update(*a, model.cfg))(R, t, out, K)
    assert all_finite((R_new, t_new))
    c0, z0 = geometry.center_from_translation(t, K)
    c1, z1 = geometry.center_from_translation(t_new, K)
    assert float(jnp.abs(c1 - c0).max()) <= p.max_dc_px + 1e-3
    assert float(jnp.abs(z1 - z0).max()) <= p.max_dt_z_m + 1e-6
    assert float(z1.min()) >= p.min_t_z_m - 1e-6  # never behind the camera
    # clamped to +-max_dt_z_m and >= min_t_z_m; non-finite steps are no step
    np.testing.assert_allclose(z1[0], [0.25, 0.75, 0.5, 0.5, 0.5, p.min_t_z_m], atol=1e-6)
    np.testing.assert_allclose(c1[0, 1:3], c0[0, 1:3], atol=1e-4)  # +-inf, NaN shifts: none
    for k in (1, 2, 3):  # non-finite or zero dq: no rotation
        np.testing.assert_allclose(R_new[0, k], np.eye(3), atol=1e-6)


def _ppn_outputs(c, conf=0.1, fill=None, t_z=0.8, quat_scale=1.0):
    s = 13
    out = {
        "quat": jnp.zeros((1, s, s, c, 4)).at[..., 0].set(quat_scale),
        "offset": jnp.full((1, s, s, c, 2), 0.5),
        "t_z_m": jnp.full((1, s, s, c), t_z),
        "conf": jnp.full((1, s, s, c), conf),
    }
    if fill is not None:
        out = {k: jnp.full_like(v, fill) for k, v in out.items()}
    return out


def _detect_and_refine(model, tiny_objects, variables):
    p = model.cfg.pipeline
    corners = tiny_objects.box_corners()

    @jax.jit
    def run(out, images, K):
        """estimate_poses after the PPN: decode, refine, valid = detected & refined."""
        K_416 = geometry.intrinsics_for_resize(K, (H, W), (416, 416))
        det = decode.decode(out, K_416, corners, max_detections=p.max_detections,
                            conf_threshold=p.conf_threshold, nms_iou=p.nms_iou)  # fmt: skip
        ref = refine(model, variables["marn"], tiny_objects, images, K, det.R, det.t,
                     det.class_idx, 1)  # fmt: skip
        return det, ref, det.valid.reshape(-1) & ref.valid

    return run


@pytest.mark.parametrize(
    "outputs",
    [
        dict(conf=0.1),  # nothing above the threshold
        dict(fill=np.nan),  # a net fed a NaN image
        dict(fill=0.0),  # zero quaternions, zero depth, zero confidence
        dict(conf=1.0, t_z=np.inf, quat_scale=1e30),  # saturated: depth head overflowed
    ],
    ids=["below-threshold", "nan", "zeros", "overflow"],
)
def test_no_detection_then_refinement_stays_finite(model, tiny_objects, random_variables, scene,
                                                   outputs):  # fmt: skip
    images, K = scene
    run = _detect_and_refine(model, tiny_objects, random_variables)
    det, ref, valid = run(_ppn_outputs(tiny_objects.num_classes, **outputs), images, K)
    assert not bool(valid.any())
    assert all_finite((ref.R_iters, ref.t_iters, ref.attention, det.score, det.class_idx))
    if outputs.get("conf") == 0.1:
        assert not bool(det.valid.any())
        np.testing.assert_array_equal(det.score, 0.0)


@pytest.fixture(scope="module")
def refine_bad_poses(model, tiny_objects):
    """Jitted refinement of 6 poses of one image: good, behind the camera, NaN rotation, far
    outside the image, infinite depth, the rotation of a zero quaternion at a good place."""
    R0 = jnp.broadcast_to(jnp.eye(3), (1, 6, 3, 3))
    R0 = R0.at[0, 2].set(jnp.nan).at[0, 5].set(geometry.quat_to_rotmat(jnp.zeros(4)))
    t0 = jnp.array([[[0, 0, 0.7], [0, 0, -0.5], [0, 0, 0.7], [50, 0, 0.7], [0, 0, jnp.inf],
                     [0.02, 0, 0.7]]], jnp.float32)  # fmt: skip
    idx = jnp.array([[0, 1, 2, 3, 4, 5]], jnp.int32)
    run = jax.jit(lambda v, im, K: refine(model, v, tiny_objects, im, K, R0, t0, idx, 2))
    return run, np.array([True, False, False, False, False, True])


def test_refine_bad_poses_finite_and_masked(refine_bad_poses, random_variables, scene):
    run, expected = refine_bad_poses
    images, K = scene
    ref = run(random_variables["marn"], images, K)
    np.testing.assert_array_equal(ref.valid, expected)
    assert all_finite((ref.R_iters, ref.t_iters, ref.attention))
    # non-finite and behind-camera inputs start from the finite placeholder pose
    np.testing.assert_array_equal(ref.t_iters[[1, 2, 4], 0], np.broadcast_to([0, 0, 1.0], (3, 3)))
    np.testing.assert_array_equal(ref.R_iters[[1, 2, 4], 0], np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_refine_nan_image_and_huge_marn_update(refine_bad_poses, random_variables, model, scene):
    run, expected = refine_bad_poses
    images, K = scene
    p = model.cfg.pipeline
    bad_images = images.at[:, : H // 2].set(jnp.nan).at[:, H // 2 :, :10].set(jnp.inf)
    ref = run(random_variables["marn"], bad_images, K)
    assert all_finite((ref.R_iters, ref.t_iters, ref.attention))
    assert ref.valid.dtype == jnp.bool_ and not bool(ref.valid[~expected].any())

    huge = dict(random_variables["marn"])
    huge["params"] = {**huge["params"]}
    huge["params"]["pose_block"] = jax.tree.map(lambda x: x * 1e4, huge["params"]["pose_block"])
    ref = run(huge, images, K)
    assert all_finite((ref.R_iters, ref.t_iters, ref.attention))
    dz = np.abs(np.diff(np.asarray(ref.t_iters[:, :, 2]), axis=1))
    assert dz[expected].max() <= p.max_dt_z_m + 1e-5
    assert float(np.asarray(ref.t_iters[:, :, 2]).min()) > 0
    np.testing.assert_allclose(np.linalg.det(np.asarray(ref.R_iters[expected])), 1.0, atol=1e-4)


def test_estimator_with_no_detection_and_nan_image(tiny_objects, random_variables,
                                                   tiny_dataset_root):  # fmt: skip
    """The whole jitted estimator: nothing above the threshold and one NaN image."""
    cfg = load_config("configs/tiny", [*TINY_CFG, "pipeline.conf_threshold=1.01"])
    ds = BopDataset(tiny_dataset_root, split="test", preset="synthetic")
    est = make_estimator(random_variables, tiny_objects, ds[0].K, cfg)
    images = np.stack([ds[0].rgb, ds[1].rgb]).astype(np.float32) / 255.0
    images[1] = np.nan
    poses = est(images)
    assert not bool(poses.valid.any())
    np.testing.assert_array_equal(poses.score, 0.0)
    assert all_finite(poses)


def test_norm_options_reach_the_nets():
    """`model.ppn_norm` / `model.marn_norm` are what PoseModel builds its nets with."""
    default = PoseModel(cfg=load_config("configs/tiny"), num_classes=2)
    assert (default.ppn.norm, default.marn.norm) == ("batch", "batch")
    cfg = load_config("configs/tiny", ["model.ppn_norm=group", "model.marn_norm=group"])
    model = PoseModel(cfg=cfg, num_classes=2)
    assert (model.ppn.norm, model.marn.norm) == ("group", "group")
