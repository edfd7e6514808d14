"""MARN: shapes of the four variants, attention block vs numpy, identity init, gradients, bf16.

Tiny widths and 64 x 64 crops. The variables are initialised once (module fixture) with the
"rbg" PRNG: the real initialisers, but XLA compiles threefry-based init of ~100 parameter
arrays several times slower on CPU.
"""

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.losses import orth_loss
from jaxpose.models.marn import MARN, SpatialMultiAttention

WIDTH = 1.0 / 16
B, H, W = 2, 64, 64


def _key(seed=0):
    return jax.random.key(seed, impl="rbg")


def _crops(seed=0, batch=B):
    rng = np.random.default_rng(seed)
    render = rng.uniform(size=(batch, H, W, 3)).astype(np.float32)
    image = np.clip(render + rng.normal(0, 0.1, size=render.shape), 0, 1).astype(np.float32)
    return jnp.asarray(render), jnp.asarray(image)


@pytest.fixture(scope="module")
def model_and_vars():
    model = MARN(width=WIDTH)
    render, image = _crops()
    variables = jax.jit(model.init)(_key(), render, image)
    return model, variables, jax.jit(model.apply)


def _randomize_heads(variables, seed=1):
    """Non-zero output layers: with the zero-initialised heads nothing upstream gets gradient."""
    params = flax.core.unfreeze(variables["params"])
    rng = np.random.default_rng(seed)
    for name in ("rot_out", "trans_out"):
        kernel = params["pose_block"][name]["kernel"]
        params["pose_block"][name]["kernel"] = jnp.asarray(
            rng.normal(0, 0.3, size=kernel.shape).astype(np.float32)
        )
    return {**variables, "params": params}


@pytest.mark.parametrize(
    "variant, top, pose_in, n_maps",
    [
        (1, {"embedding", "pose_block"}, 64, None),
        (2, {"embedding", "flownet", "pose_block"}, 66, None),
        (3, {"embedding", "flownet", "attention", "pose_block"}, 34, 1),
        (4, {"embedding", "flownet", "attention", "pose_block"}, 272, 8),
    ],
)
def test_variant_shapes(variant, top, pose_in, n_maps):
    model = MARN(variant=variant, width=WIDTH)
    x = jax.ShapeDtypeStruct((B, 128, 64, 3), jnp.float32)  # non-square, divisible by 64
    variables = jax.eval_shape(model.init, _key(), x, x)
    assert set(variables["params"]) == top
    assert variables["params"]["pose_block"]["conv0"]["kernel"].shape[2] == pose_in
    # three stride-2 convs: 128 x 64 -> 16 x 8, 8 channels, into the FC
    assert variables["params"]["pose_block"]["fc"]["kernel"].shape[0] == 16 * 8 * 8
    out = jax.eval_shape(model.apply, variables, x, x)
    assert out["dq"].shape == (B, 4) and out["dc_px"].shape == (B, 2)
    assert out["dz"].shape == (B,)
    for k in ("dq", "dc_px", "dz"):
        assert out[k].dtype == jnp.float32
    if variant == 1:
        assert out["flow"] is None
    else:
        assert out["flow"].shape == (B, 128, 64, 2)
    if n_maps is None:
        assert out["attention"] is None
    else:
        assert out["attention"].shape == (B, 128, 64, n_maps)


def test_pose_width_sizes_the_pose_block_alone():
    x = jax.ShapeDtypeStruct((B, 64, 64, 3), jnp.float32)
    narrow = jax.eval_shape(MARN(width=WIDTH).init, _key(), x, x)["params"]
    wide = jax.eval_shape(MARN(width=WIDTH, pose_width=0.25).init, _key(), x, x)["params"]
    assert [wide["pose_block"][f"conv{k}"]["kernel"].shape[3] for k in range(3)] == [32, 8, 8]
    assert wide["pose_block"]["fc"]["kernel"].shape == (8 * 8 * 8, 64)
    assert wide["pose_block"]["rot_fc"]["kernel"].shape == (64, 32)
    assert narrow["pose_block"]["conv0"]["kernel"].shape == (3, 3, 272, 8)
    same = jax.tree_util.tree_map(
        lambda a: a.shape, {k: narrow[k] for k in narrow if k != "pose_block"}
    )
    assert same == jax.tree_util.tree_map(
        lambda a: a.shape, {k: wide[k] for k in wide if k != "pose_block"}
    )


def test_flow_width_sizes_flownet_alone():
    x = jax.ShapeDtypeStruct((B, 64, 64, 3), jnp.float32)
    narrow = jax.eval_shape(MARN(width=WIDTH).init, _key(), x, x)["params"]
    wide = jax.eval_shape(MARN(width=WIDTH, flow_width=0.25).init, _key(), x, x)["params"]
    assert narrow["flownet"]["conv1"]["kernel"].shape == (7, 7, 6, 4)
    assert wide["flownet"]["conv1"]["kernel"].shape == (7, 7, 6, 16)
    assert wide["flownet"]["conv6_1"]["kernel"].shape == (3, 3, 256, 256)
    shapes = lambda p: jax.tree_util.tree_map(
        lambda a: a.shape, {k: p[k] for k in p if k != "flownet"}
    )  # noqa: E731
    assert shapes(narrow) == shapes(wide)


def test_bad_inputs_raise():
    x = jnp.zeros((1, 48, 64, 3))
    with pytest.raises(ValueError, match="divisible by 64"):
        jax.eval_shape(MARN(width=WIDTH).init, _key(), x, x)
    y = jnp.zeros((1, 64, 64, 3))
    with pytest.raises(ValueError, match="must equal render"):
        jax.eval_shape(MARN(width=WIDTH).init, _key(), y, jnp.zeros((2, 64, 64, 3)))
    with pytest.raises(ValueError, match="variant"):
        jax.eval_shape(MARN(width=WIDTH, variant=5).init, _key(), y, y)


def test_attention_block_matches_numpy():
    rng = np.random.default_rng(2)
    F_w = rng.normal(size=(2, 6, 5, 4)).astype(np.float32)
    F_plus = rng.normal(size=(2, 6, 5, 3)).astype(np.float32)
    block = SpatialMultiAttention(num_attention_maps=3, hidden=4)
    variables = block.init(_key(), F_w, F_plus)
    F_bar, attention = block.apply(variables, F_w, F_plus)
    p = jax.tree.map(np.asarray, variables["params"])
    s = np.maximum(F_w @ p["conv1"]["kernel"][0, 0] + p["conv1"]["bias"], 0)
    s = (s @ p["conv2"]["kernel"][0, 0] + p["conv2"]["bias"]).astype(np.float64)
    e = np.exp(s - s.max(axis=(1, 2), keepdims=True))
    a = e / e.sum(axis=(1, 2), keepdims=True)
    ref = 30.0 * a[..., :, None] * F_plus[..., None, :]  # (H W) a_i * F_im_plus, map-major
    np.testing.assert_allclose(np.asarray(attention), a, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(F_bar), ref.reshape(2, 6, 5, 9), rtol=1e-4, atol=1e-5)


def test_identity_update_at_init_and_attention_sums_to_one(model_and_vars):
    model, variables, apply = model_and_vars
    render, image = _crops(3)
    out = apply(variables, render, image)
    np.testing.assert_array_equal(np.asarray(out["dq"]), np.tile([1.0, 0, 0, 0], (B, 1)))
    np.testing.assert_array_equal(np.asarray(out["dc_px"]), 0.0)
    np.testing.assert_array_equal(np.asarray(out["dz"]), 0.0)
    attn = np.asarray(out["attention"], np.float64)
    assert attn.shape == (B, H, W, 8) and np.all(attn > 0)
    np.testing.assert_allclose(attn.sum(axis=(1, 2)), 1.0, atol=1e-5)
    assert np.all(np.isfinite(np.asarray(out["flow"])))
    # the maps are not uniform: they depend on the input
    assert attn.max() > 1.5 / (H * W)


def test_orth_loss_zero_for_one_hot_maps():
    one_hot = np.zeros((B, 8, 8, 4), np.float32)
    for i in range(4):
        one_hot[0, i, 2 * i, i] = 1.0
        one_hot[1, 7 - i, i, i] = 1.0
    assert float(orth_loss(jnp.asarray(one_hot))) == pytest.approx(0.0, abs=1e-6)
    same = one_hot.copy()
    same[0, ..., 1] = same[0, ..., 0]  # two maps on the same pixel
    assert float(orth_loss(jnp.asarray(same))) > 0.5


def test_gradients_reach_every_submodule(model_and_vars):
    model, variables, _ = model_and_vars
    variables = _randomize_heads(variables)
    render, image = _crops(5)
    rng = np.random.default_rng(6)
    w_q, w_c = (jnp.asarray(rng.normal(size=s).astype(np.float32)) for s in ((B, 4), (B, 2)))

    def loss(params):
        out, _ = model.apply(
            {**variables, "params": params}, render, image, train=True, mutable=["batch_stats"]
        )
        pose = jnp.sum(out["dq"] * w_q) + jnp.sum(out["dc_px"] * w_c) + jnp.sum(out["dz"])
        return pose + orth_loss(out["attention"])  # the maps are returned for L_orth

    grads = jax.jit(jax.grad(loss))(variables["params"])
    flat = flax.traverse_util.flatten_dict(grads, sep="/")
    dead = [k for k, v in flat.items() if not np.any(np.asarray(v) != 0)]
    assert not dead, f"zero gradient for {dead}"
    assert all(np.all(np.isfinite(np.asarray(v))) for v in flat.values())
    for top in ("embedding", "flownet", "attention", "pose_block"):
        assert any(k.startswith(top + "/") for k in flat)


def test_bfloat16_compute_close_to_float32(model_and_vars):
    model, variables, apply = model_and_vars
    variables = _randomize_heads(variables, seed=7)
    render, image = _crops(8, batch=8)
    out32 = apply(variables, render, image)
    model16 = model.clone(dtype=jnp.bfloat16)
    out16 = jax.jit(model16.apply)(variables, render, image)
    for k in ("dq", "dc_px", "dz", "attention", "flow"):
        a, b = np.asarray(out32[k]), np.asarray(out16[k], np.float32)
        assert out16[k].dtype == jnp.float32, k
        scale = np.abs(a).max()
        assert scale > 0, k
        rel_rms = np.sqrt(np.mean((a - b) ** 2) / np.mean(a**2))
        # measured (8 crops, random heads): relative RMS error 0.4 % (flow) to 5.3 % (dc_px),
        # max error 0.5 % (flow) to 11.5 % (attention) of the largest value
        assert np.abs(a - b).max() <= 0.15 * scale, (k, np.abs(a - b).max(), scale)
        assert rel_rms <= 0.08, (k, rel_rms)
    # the pose residuals differ from identity, so the comparison above is not trivial
    assert np.abs(np.asarray(out32["dq"]) - np.array([1.0, 0, 0, 0])).max() > 1e-3
