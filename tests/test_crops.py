"""MARN input crops: box mask, sub-pixel window, crop intrinsics, invalid poses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose import geometry
from jaxpose.crops import box_mask, crop_window, real_crop

K_NP = np.array([[500.0, 0.0, 40.0], [0.0, 480.0, 30.0], [0.0, 0.0, 1.0]], np.float32)


def _image(b=2, h=60, w=80, seed=0):
    return np.random.default_rng(seed).uniform(size=(b, h, w, 3)).astype(np.float32)


def test_box_mask_matches_numpy():
    rng = np.random.default_rng(1)
    uv = rng.uniform(5.0, 50.0, size=(2, 8, 2)).astype(np.float32)
    mask = np.asarray(box_mask(jnp.asarray(uv), 40, 60, epsilon_px=3.0))
    ys, xs = np.mgrid[0:40, 0:60]
    for n in range(2):
        lo, hi = uv[n].min(0) - 3.0, uv[n].max(0) + 3.0
        ref = (xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1])
        np.testing.assert_array_equal(mask[n], ref.astype(np.float32))
    soft = np.asarray(box_mask(jnp.asarray(uv), 40, 60, epsilon_px=3.0, softness_px=1.0))
    assert soft.shape == (2, 40, 60) and np.all((soft >= 0) & (soft <= 1))
    # a soft mask agrees with the hard one away from the edges (> 6 softness widths)
    lo, hi = uv[0].min(0) - 3.0, uv[0].max(0) + 3.0
    inner = (xs > lo[0] + 6) & (xs < hi[0] - 6) & (ys > lo[1] + 6) & (ys < hi[1] - 6)
    outer = (xs < lo[0] - 6) | (xs > hi[0] + 6) | (ys < lo[1] - 6) | (ys > hi[1] + 6)
    assert inner.any() and outer.any()
    assert np.all(soft[0][inner] > 0.99) and np.all(soft[0][outer] < 0.01)


def test_crop_window_integer_and_subpixel_positions():
    img = _image()
    # centre (x=20.5, y=15.5) with a 6 x 4 (h x w) crop: top-left exactly (19, 13)
    crop, top_left = crop_window(jnp.asarray(img), jnp.array([[20.5, 15.5], [2.5, 1.5]]), (6, 4))
    np.testing.assert_allclose(np.asarray(top_left), [[19.0, 13.0], [1.0, -1.0]])
    np.testing.assert_allclose(np.asarray(crop[0]), img[0, 13:19, 19:23], atol=1e-6)
    np.testing.assert_allclose(np.asarray(crop[1, 1:]), img[1, 0:5, 1:5], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(crop[1, 0]), 0.0)  # row -1 lies outside
    # sub-pixel: a quarter pixel to the right is the 3:1 blend of neighbouring columns
    crop_q, _ = crop_window(jnp.asarray(img), jnp.array([[20.75, 15.5], [2.5, 1.5]]), (6, 4))
    ref = 0.75 * img[0, 13:19, 19:23] + 0.25 * img[0, 13:19, 20:24]
    np.testing.assert_allclose(np.asarray(crop_q[0]), ref, atol=1e-6)


def test_crop_window_is_differentiable_in_the_centre():
    img = jnp.asarray(_image(b=1))
    cot = jnp.asarray(np.random.default_rng(2).normal(size=(1, 8, 8, 3)).astype(np.float32))

    def loss(c):
        return jnp.sum(crop_window(img, c, (8, 8))[0] * cot)

    c0 = jnp.array([[30.3, 20.6]])
    loss = jax.jit(loss)
    g = jax.jit(jax.grad(loss))(c0)
    eps = 1e-2
    fd = [
        (loss(c0 + eps * e) - loss(c0 - eps * e)) / (2 * eps)
        for e in (jnp.array([[1.0, 0.0]]), jnp.array([[0.0, 1.0]]))
    ]
    np.testing.assert_allclose(np.asarray(g)[0], np.array(fd), rtol=2e-2, atol=1e-3)
    assert np.abs(np.asarray(g)).max() > 0


def _pose(b):
    rng = np.random.default_rng(3)
    q = rng.normal(size=(b, 4))
    R = np.asarray(geometry.quat_to_rotmat(jnp.asarray(q, jnp.float32)))
    t = np.stack([rng.uniform(-0.02, 0.02, b), rng.uniform(-0.02, 0.02, b), np.full(b, 0.8)], -1)
    return R.astype(np.float32), t.astype(np.float32)


def test_real_crop_aligns_with_k_crop_pixel_for_pixel():
    b = 2
    img = _image(b=b)
    R, t = _pose(b)
    bbox_min = np.full((b, 3), -0.03, np.float32)
    bbox_max = np.full((b, 3), 0.03, np.float32)
    crop, K_crop, valid = jax.jit(real_crop, static_argnums=(6,))(
        jnp.asarray(img), jnp.asarray(K_NP), R, t, bbox_min, bbox_max, (32, 32), 10.0
    )
    assert crop.shape == (b, 32, 32, 3) and K_crop.shape == (b, 3, 3)
    assert np.asarray(valid).all()
    # object origin projects to the crop centre
    c_img, _ = geometry.center_from_translation(jnp.asarray(t), jnp.asarray(K_NP))
    c_crop, _ = geometry.center_from_translation(jnp.asarray(t), K_crop)
    np.testing.assert_allclose(np.asarray(c_crop), np.full((b, 2), 15.5), atol=1e-4)
    # 3D points that K_crop projects exactly onto crop pixel centres (back-projected at random
    # depths): K projects them onto image positions whose bilinear sample is that crop pixel
    rng = np.random.default_rng(4)
    ij = rng.integers(0, 32, size=(b, 20, 2))
    depth = rng.uniform(0.7, 0.9, size=(b, 20, 1))
    pix = np.concatenate([ij[..., 1:2], ij[..., 0:1], np.ones((b, 20, 1))], -1)
    pts_cam = depth * np.einsum("bij,bnj->bni", np.linalg.inv(np.asarray(K_crop, np.float64)), pix)
    uv_crop, _ = geometry.project_points(K_crop, jnp.asarray(pts_cam, jnp.float32))
    np.testing.assert_allclose(np.asarray(uv_crop), ij[..., ::-1], atol=1e-3)
    uv_img, _ = geometry.project_points(jnp.asarray(K_NP), jnp.asarray(pts_cam, jnp.float32))
    for n in range(b):
        for (i, j), (u, v) in zip(ij[n], np.asarray(uv_img[n], np.float64), strict=True):
            # the object's padded box covers the whole 32 x 32 crop here: mask = 1
            np.testing.assert_allclose(
                np.asarray(crop[n, i, j]), _np_bilinear(img[n], u, v), atol=2e-3
            )


def _np_bilinear(im, x, y):
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    return (
        im[y0, x0] * (1 - fx) * (1 - fy)
        + im[y0, x0 + 1] * fx * (1 - fy)
        + im[y0 + 1, x0] * (1 - fx) * fy
        + im[y0 + 1, x0 + 1] * fx * fy
    )


def test_real_crop_masks_outside_the_padded_box():
    b = 1
    img = np.ones((b, 120, 160, 3), np.float32)
    K = np.array([[500.0, 0, 80.0], [0, 500.0, 60.0], [0, 0, 1]], np.float32)
    R = np.eye(3, dtype=np.float32)[None]
    t = np.array([[0.0, 0.0, 1.0]], np.float32)
    # box of half-size 0.02 m at 1 m: +-10 px around (80, 60); padded by 5 px: x in [65, 95]
    crop, K_crop, valid = real_crop(
        img,
        K,
        R,
        t,
        np.full((1, 3), -0.02, np.float32),
        np.full((1, 3), 0.02, np.float32),
        (64, 64),
        5.0,
    )
    assert bool(valid[0])
    top_left = np.array([80.0, 60.0]) - 31.5
    xs = top_left[0] + np.arange(64)
    ys = top_left[1] + np.arange(64)
    # the near face of the box (z_obj = -0.02) projects largest: +-0.02 / 0.98 * 500 px
    half = 0.02 / 0.98 * 500.0 + 5.0
    inside_x = np.abs(xs - 80.0) <= half - 1e-3
    inside_y = np.abs(ys - 60.0) <= half - 1e-3
    ref = inside_y[:, None] & inside_x[None, :]
    out = np.asarray(crop[0, ..., 0])
    np.testing.assert_array_equal(out[ref], 1.0)
    outside = ~(
        (np.abs(ys - 60.0) <= half + 1e-3)[:, None] & (np.abs(xs - 80.0) <= half + 1e-3)[None, :]
    )
    np.testing.assert_array_equal(out[outside], 0.0)
    # masked=False: the whole window, the same sample positions and K_crop (the window lies
    # inside the image here, so all ones)
    unmasked, K_unmasked, valid_unmasked = real_crop(
        img, K, R, t, np.full((1, 3), -0.02, np.float32), np.full((1, 3), 0.02, np.float32),
        (64, 64), 5.0, masked=False,
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(unmasked), 1.0)
    np.testing.assert_array_equal(np.asarray(K_unmasked), np.asarray(K_crop))
    assert bool(valid_unmasked[0])

    # soft mask: gradient with respect to the pose also through the box edges
    def loss(t_):
        return real_crop(
            img,
            K,
            R,
            t_,
            np.full((1, 3), -0.02, np.float32),
            np.full((1, 3), 0.02, np.float32),
            (64, 64),
            5.0,
            1.0,
        )[0].sum()

    g = jax.jit(jax.grad(loss))(jnp.asarray(t))
    assert np.all(np.isfinite(np.asarray(g))) and abs(float(g[0, 2])) > 0


def test_real_crop_invalid_poses_are_finite():
    img = jnp.asarray(_image(b=1))
    R = jnp.eye(3)[None]
    bmin, bmax = jnp.full((1, 3), -0.03), jnp.full((1, 3), 0.03)

    def loss(t_):
        crop, K_crop, valid = real_crop(img, K_NP, R, t_, bmin, bmax, (16, 16), 10.0, 1.0)
        return crop.sum() + K_crop.sum(), (crop, K_crop, valid)

    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    # behind, at, just in front of the camera; far outside the image
    for t_obj in ([0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1e-9], [5.0, 0.0, 1.0]):
        (val, (crop, K_crop, valid)), g = value_and_grad(jnp.asarray([t_obj], jnp.float32))
        assert not bool(valid[0]), t_obj
        for a in (val, crop, K_crop, g):
            assert np.all(np.isfinite(np.asarray(a))), t_obj


def test_bad_inputs_raise():
    img = jnp.zeros((2, 20, 20, 3))
    with pytest.raises(ValueError, match="center_px"):
        crop_window(img, jnp.zeros((3, 2)), (8, 8))
    with pytest.raises(ValueError, match="R must"):
        real_crop(
            img,
            K_NP,
            jnp.zeros((1, 3, 3)),
            jnp.zeros((2, 3)),
            jnp.zeros((2, 3)),
            jnp.ones((2, 3)),
            (8, 8),
        )
    with pytest.raises(ValueError, match="uv_corners"):
        box_mask(jnp.zeros((8,)), 4, 4)


def test_zoom_crop_window_scale_and_alignment():
    """Zoom-in crops: the window is `zoom` x the projected box's larger side resampled to the
    crop, K_crop carries the scale (numpy reference), and crop pixels sample the image where
    K_crop and K project the same 3D points."""
    b, s, zoom = 2, 32, 1.5
    img = _image(b=b, h=120, w=160)
    K = np.array([[200.0, 0.0, 80.0], [0.0, 190.0, 60.0], [0.0, 0.0, 1.0]], np.float32)
    R, t = _pose(b)
    bbox_min = np.full((b, 3), -0.03, np.float32)
    bbox_max = np.full((b, 3), 0.03, np.float32)
    crop, K_crop, valid = real_crop(
        jnp.asarray(img), jnp.asarray(K), R, t, bbox_min, bbox_max, (s, s), 10.0, 0.0, zoom
    )
    assert np.asarray(valid).all()
    corners = np.asarray(geometry.box_corners(bbox_min, bbox_max), np.float64)
    for n in range(b):
        x = corners[n] @ np.asarray(R[n], np.float64).T + np.asarray(t[n], np.float64)
        uv = (x @ K.T.astype(np.float64))[:, :2] / x[:, 2:]
        side = zoom * (uv.max(0) - uv.min(0)).max()
        scale = s / side
        c = K.astype(np.float64) @ np.asarray(t[n], np.float64)
        c = c[:2] / c[2]
        top_left = c - (s - 1) / 2 / scale
        shift = np.zeros((3, 3))
        shift[:2, 2] = top_left
        K_ref = np.diag([scale, scale, 1.0]) @ (K - shift)
        np.testing.assert_allclose(np.asarray(K_crop[n]), K_ref, rtol=1e-4, atol=1e-3)
        # crop pixel (i, j) is the image at top_left + (j, i) / scale (bilinear; the padded box
        # covers these inner pixels, so the mask is 1)
        for i, j in ((s // 2, s // 2), (s // 2 - 5, s // 2 + 3), (s // 2 + 4, s // 2 - 6)):
            u, v = top_left + np.array([j, i]) / scale
            np.testing.assert_allclose(
                np.asarray(crop[n, i, j]), _np_bilinear(img[n], u, v), atol=2e-3
            )
    # zoom 0 is the native window: scale 1, the fixed crop of before
    _, K_fixed, _ = real_crop(jnp.asarray(img), jnp.asarray(K), R, t, bbox_min, bbox_max, (s, s))
    np.testing.assert_allclose(np.asarray(K_fixed[:, 0, 0]), K[0, 0])
