"""Bilinear sampling / flow warp against a float64 numpy loop and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.flow import bilinear_sample, warp


def _reference_sample(image, coords, padding):
    """Loop over every output pixel and its four neighbours, float64."""
    b, height, width, channels = image.shape
    _, h_out, w_out, _ = coords.shape
    out = np.zeros((b, h_out, w_out, channels))
    valid = np.zeros((b, h_out, w_out), bool)
    for n in range(b):
        for i in range(h_out):
            for j in range(w_out):
                x, y = coords[n, i, j]
                valid[n, i, j] = 0 <= x <= width - 1 and 0 <= y <= height - 1
                if padding == "border":
                    x = min(max(x, 0.0), width - 1.0)
                    y = min(max(y, 0.0), height - 1.0)
                x0, y0 = int(np.floor(x)), int(np.floor(y))
                for yi in (y0, y0 + 1):
                    for xi in (x0, x0 + 1):
                        w = (1 - abs(x - xi)) * (1 - abs(y - yi))
                        if 0 <= xi < width and 0 <= yi < height:
                            out[n, i, j] += w * image[n, yi, xi]
    return out, valid


def _random_inputs(seed, b=2, h=5, w=6, c=3, flow_scale=3.0):
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(b, h, w, c))
    flow = rng.uniform(-flow_scale, flow_scale, size=(b, h, w, 2))
    return feats, flow


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_warp_matches_numpy_loop(padding):
    feats, flow = _random_inputs(0)
    b, h, w, _ = feats.shape
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    coords = np.stack([xs, ys], -1)[None] + flow
    ref, ref_valid = _reference_sample(feats, coords, padding)
    out, valid = jax.jit(lambda f, fl: warp(f, fl, padding=padding, return_valid=True))(
        jnp.asarray(feats, jnp.float32), jnp.asarray(flow, jnp.float32)
    )
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(valid), ref_valid)
    assert ref_valid.any() and not ref_valid.all()


def test_bilinear_sample_other_output_size_and_exact_pixels():
    feats, _ = _random_inputs(1, b=1, h=7, w=4, c=2)
    rng = np.random.default_rng(2)
    coords = rng.uniform(-2.0, 8.0, size=(1, 3, 9, 2))
    ref, _ = _reference_sample(feats, coords, "zeros")
    out = bilinear_sample(jnp.asarray(feats, jnp.float32), jnp.asarray(coords, jnp.float32))
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)
    # integer positions return the pixel itself
    int_coords = np.array([[[[0.0, 0.0], [3.0, 6.0], [2.0, 5.0]]]])
    out = bilinear_sample(jnp.asarray(feats, jnp.float32), jnp.asarray(int_coords, jnp.float32))
    np.testing.assert_allclose(np.asarray(out)[0, 0], feats[0, [0, 6, 5], [0, 3, 2]], atol=1e-6)


def test_zero_flow_is_identity_and_far_samples_are_finite_zeros():
    feats, _ = _random_inputs(3)
    f32 = jnp.asarray(feats, jnp.float32)
    np.testing.assert_allclose(
        np.asarray(warp(f32, jnp.zeros((*feats.shape[:3], 2)))), feats, atol=1e-6
    )
    far = jnp.full((*feats.shape[:3], 2), 1e30)
    out, valid = warp(f32, far, return_valid=True)
    grad = jax.grad(lambda fl: warp(f32, fl).sum())(far)
    assert np.all(np.asarray(out) == 0) and not np.asarray(valid).any()
    assert np.all(np.isfinite(np.asarray(grad)))


def _finite_difference(fn, x, eps=1e-6):
    grad = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        dx = np.zeros_like(x)
        dx[idx] = eps
        grad[idx] = (fn(x + dx) - fn(x - dx)) / (2 * eps)
    return grad


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_warp_gradients_match_finite_differences(padding):
    with jax.enable_x64(True):
        feats, flow = _random_inputs(4, b=1, h=4, w=5, c=2, flow_scale=1.7)
        # keep positions away from the kinks of bilinear interpolation (integer coordinates)
        frac = flow - np.round(flow)
        flow = np.where(np.abs(frac) < 0.1, flow + 0.25, flow)
        cot = np.random.default_rng(5).normal(size=feats.shape)

        def loss(f, fl):
            return jnp.sum(warp(f, fl, padding=padding) * cot)

        loss_jit = jax.jit(loss)
        g_feats, g_flow = jax.grad(loss, argnums=(0, 1))(jnp.asarray(feats), jnp.asarray(flow))
        assert g_feats.dtype == jnp.float64
        fd_feats = _finite_difference(lambda f: float(loss_jit(f, flow)), feats)
        fd_flow = _finite_difference(lambda fl: float(loss_jit(feats, fl)), flow)
    np.testing.assert_allclose(np.asarray(g_feats), fd_feats, atol=1e-7)
    np.testing.assert_allclose(np.asarray(g_flow), fd_flow, atol=1e-7)
    assert np.abs(fd_flow).max() > 0.1


def test_bfloat16_features():
    feats, flow = _random_inputs(6)
    f32 = warp(jnp.asarray(feats, jnp.float32), jnp.asarray(flow, jnp.float32))
    bf16 = warp(jnp.asarray(feats, jnp.bfloat16), jnp.asarray(flow, jnp.float32))
    assert bf16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(bf16, np.float32), np.asarray(f32), atol=5e-2)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="flow"):
        warp(jnp.zeros((1, 4, 4, 2)), jnp.zeros((1, 4, 3, 2)))
    with pytest.raises(ValueError, match="coords_xy"):
        bilinear_sample(jnp.zeros((1, 4, 4, 2)), jnp.zeros((2, 4, 4, 2)))
    with pytest.raises(ValueError, match="padding"):
        warp(jnp.zeros((1, 4, 4, 2)), jnp.zeros((1, 4, 4, 2)), padding="reflect")
