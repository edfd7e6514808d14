"""Shape, dtype, mode and range tests of the nets on tiny widths (numbers: test_convert.py)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import np_gram_schmidt

from jaxpose.models.common import MATMUL_CONV_MAX_PIXELS, cpu_conv, group_count, group_norm
from jaxpose.models.darknet import Darknet19Backbone, DarknetBatchNorm
from jaxpose.models.flownet import FlowNetS
from jaxpose.models.ppn import PPN
from jaxpose.models.resnet import ResNet18Embedding


def _init(net, *args):
    # unsafe_rbg: XLA's RngBitGenerator compiles ~6x faster on CPU than threefry.
    return jax.jit(net.init)(jax.random.key(0, impl="unsafe_rbg"), *args)


def _images(b, h, w, seed=0):
    return jax.random.uniform(jax.random.key(seed), (b, h, w, 3), jnp.float32)


def _train_apply(net, variables, *args):
    fn = functools.partial(net.apply, train=True, mutable=["batch_stats"])
    return jax.jit(fn)(variables, *args)


def _check_bfloat16(make, variables, *args, apply=None):
    """make(dtype) -> module; bfloat16 compute: float32 params and outputs, close to float32."""
    abstract = jax.eval_shape(make(jnp.bfloat16).init, jax.random.key(0), *args)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(abstract))
    ref = (apply or jax.jit(make(jnp.float32).apply))(variables, *args)
    low = jax.jit(make(jnp.bfloat16).apply)(variables, *args)
    for a, b in zip(jax.tree.leaves(low), jax.tree.leaves(ref), strict=True):
        assert a.dtype == jnp.float32 and a.shape == b.shape
        err = np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max()
        assert 0 < err < 0.1
    return ref


def test_resnet_embedding_shapes_and_modes():
    x = _images(2, 72, 88)
    make = lambda dt: ResNet18Embedding(width=1 / 16, d_em=8, dtype=dt)
    net = make(jnp.float32)
    variables = _init(net, x)
    y = _check_bfloat16(make, variables, x)
    assert y.shape == (2, 72, 88, 8) and y.dtype == jnp.float32
    assert np.isfinite(np.asarray(y)).all()
    y_train, updates = _train_apply(net, variables, x)
    assert y_train.shape == y.shape
    assert jax.tree.structure(updates["batch_stats"]) == jax.tree.structure(
        variables["batch_stats"]
    )
    old = variables["batch_stats"]["encoder"]["bn1"]["mean"]
    assert not np.allclose(updates["batch_stats"]["encoder"]["bn1"]["mean"], old)
    # BN in train mode uses batch statistics: the output differs from eval mode
    assert not np.allclose(y_train, y)


def test_resnet_embedding_group_norm_is_the_same_in_training_and_inference():
    x = _images(2, 64, 64)
    net = ResNet18Embedding(width=1 / 16, d_em=8, norm="group")
    variables = _init(net, x)
    assert set(variables) == {"params"}  # no batch statistics
    enc = variables["params"]["encoder"]
    assert {"gn1", "conv1"} <= set(enc) and "bn1" not in enc
    assert {"gn1", "gn2", "downsample_gn"} <= set(enc["layer2_0"])
    assert "dec1_gn" in variables["params"]
    y = jax.jit(net.apply)(variables, x)
    mask = jnp.asarray([True, False])  # a padded sample changes nothing: no batch statistics
    y_train = jax.jit(functools.partial(net.apply, train=True))(variables, x, mask=mask)
    np.testing.assert_array_equal(y_train, y)
    np.testing.assert_allclose(jax.jit(net.apply)(variables, x[1:]), y[1:], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="norm"):
        ResNet18Embedding(width=1 / 16, d_em=8, norm="instance").init(jax.random.key(0), x)


@pytest.mark.parametrize("batch_norm", [False, True])
def test_flownet_shapes(batch_norm):
    x_r, x_im = _images(2, 72, 88, 1), _images(2, 72, 88, 2)
    make = lambda dt: FlowNetS(width=1 / 16, batch_norm=batch_norm, dtype=dt)
    net = make(jnp.float32)
    variables = _init(net, x_r, x_im)
    if batch_norm:
        flow = jax.jit(net.apply)(variables, x_r, x_im)
    else:
        flow = _check_bfloat16(make, variables, x_r, x_im)
    assert flow.shape == (2, 72, 88, 2) and flow.dtype == jnp.float32
    assert np.isfinite(np.asarray(flow)).all() and np.abs(np.asarray(flow)).max() > 0
    assert ("batch_stats" in variables) == batch_norm
    if batch_norm:
        flow_train, _ = _train_apply(net, variables, x_r, x_im)
        assert flow_train.shape == flow.shape


def test_flownet_batch_norm_mask_keeps_padded_samples_out_of_statistics():
    net = FlowNetS(width=1 / 16, batch_norm=True)
    x_r, x_im = _images(3, 64, 64, 1), _images(3, 64, 64, 2)
    variables = _init(net, x_r, x_im)
    # sample 2 is padding: with the mask, the statistics equal those of samples 0 and 1 alone
    fn = functools.partial(net.apply, train=True, mutable=["batch_stats"])
    _, masked = jax.jit(fn)(variables, x_r, x_im, mask=jnp.array([True, True, False]))
    _, alone = jax.jit(fn)(variables, x_r[:2], x_im[:2])
    _, full = jax.jit(fn)(variables, x_r, x_im)
    for layer in ("conv1_bn", "conv6_1_bn"):
        got = masked["batch_stats"][layer]["mean"]
        # atol 1e-5: on CPU conv6_1 (4 x 4 output) is a matmul, whose rounding varies with the
        # batch size (1.2e-6 seen); the padded sample moves the mean by far more
        np.testing.assert_allclose(got, alone["batch_stats"][layer]["mean"], rtol=1e-4, atol=1e-5)
        assert not np.allclose(got, full["batch_stats"][layer]["mean"], rtol=1e-4, atol=1e-5)


def test_darknet_backbone_and_ppn_shapes():
    x = _images(2, 96, 64)
    make = lambda dt: PPN(num_classes=3, width=1 / 32, dtype=dt, depth_prior_m=0.8)
    net = make(jnp.float32)
    variables = _init(net, x)
    apply = jax.jit(net.apply)
    out = _check_bfloat16(make, variables, x, apply=apply)
    assert {k: v.shape for k, v in out.items()} == {
        "quat": (2, 3, 2, 3, 4),
        "offset": (2, 3, 2, 3, 2),
        "t_z_m": (2, 3, 2, 3),
        "conf": (2, 3, 2, 3),
    }
    assert all(v.dtype == jnp.float32 for v in out.values())
    np.testing.assert_allclose(np.linalg.norm(out["quat"], axis=-1), 1.0, rtol=1e-5)
    # initialisation: near-identity rotation, depth near the prior
    assert np.all(np.asarray(out["quat"])[..., 0] > 0.9)
    np.testing.assert_allclose(out["t_z_m"], 0.8, rtol=0.1)
    for k in ("offset", "conf"):
        assert np.all((np.asarray(out[k]) >= 0) & (np.asarray(out[k]) <= 1))
    out_train, updates = _train_apply(net, variables, x)
    assert set(updates["batch_stats"]) == {"backbone", "block_a", "block_b", "block_c"}

    # the backbone alone, both reorg permutations, share the parameter tree
    bb_vars = {k: v["backbone"] for k, v in variables.items()}
    feats = {
        r: jax.jit(Darknet19Backbone(1 / 32, reorg=r).apply)(bb_vars, x)
        for r in ("space_to_depth", "darknet")
    }
    assert feats["darknet"].shape == (2, 3, 2, 32)
    assert not np.allclose(feats["darknet"], feats["space_to_depth"])

    # finite and positive for extreme raw head outputs (zero quaternion, huge depth logit)
    params = jax.tree.map(lambda a: a, variables["params"])
    params["block_a"]["out"] = jax.tree.map(jnp.zeros_like, params["block_a"]["out"])
    params["block_b"]["out"]["bias"] = jnp.full_like(params["block_b"]["out"]["bias"], 1e30)
    out = apply({**variables, "params": params}, x)
    for k, v in out.items():
        assert np.isfinite(np.asarray(v)).all(), k
    assert np.all(np.asarray(out["t_z_m"]) > 0)


def test_ppn_head_width_sizes_the_decoder_blocks_alone():
    x = jax.ShapeDtypeStruct((2, 64, 64, 3), jnp.float32)
    key = jax.random.key(0)
    narrow = jax.eval_shape(PPN(num_classes=3, width=1 / 32).init, key, x)["params"]
    wide = jax.eval_shape(PPN(num_classes=3, width=1 / 32, head_width=0.25).init, key, x)
    wide = wide["params"]
    for block, out in (("block_a", 3 * 4), ("block_b", 3 * 3), ("block_c", 3)):
        assert narrow[block]["conv0"]["kernel"].shape == (3, 3, 32, 8)  # 256 / 32
        assert wide[block]["conv0"]["kernel"].shape == (3, 3, 32, 64)  # 256 / 4
        assert wide[block]["conv1"]["kernel"].shape == (3, 3, 64, 64)
        assert wide[block]["out"]["kernel"].shape == (1, 1, 64, out)
    shapes = lambda p: jax.tree_util.tree_map(lambda a: a.shape, p)  # noqa: E731
    assert shapes(wide["backbone"]) == shapes(narrow["backbone"])
    # the config field reaches the net; 0 keeps the backbone's width
    from jaxpose.config import load_config
    from jaxpose.pipeline import PoseModel

    cfg = load_config("configs/tiny", ["model.ppn_head_width=0.25"])
    assert PoseModel(cfg=cfg, num_classes=3).ppn.head_width == 0.25
    assert PoseModel(cfg=load_config("configs/tiny"), num_classes=3).ppn.head_width is None


def test_ppn_6d_rotation_head_gives_the_quaternion_of_its_gram_schmidt_rotation():
    from scipy.spatial.transform import Rotation

    x = _images(2, 64, 64)
    net = PPN(num_classes=3, width=1 / 32, rotation="6d")
    variables = _init(net, x)
    assert variables["params"]["block_a"]["out"]["kernel"].shape[-1] == 6 * 3
    apply = jax.jit(net.apply)
    out = apply(variables, x)
    assert out["quat"].shape == (2, 2, 2, 3, 4)
    assert np.all(np.asarray(out["quat"])[..., 0] > 0.9)  # near identity at initialisation
    # a zero kernel leaves the bias: each class's 6D vector, turned into a rotation in float64
    raw = np.random.default_rng(0).normal(size=(3, 6))
    params = jax.tree.map(lambda a: a, variables["params"])
    head = params["block_a"]["out"]
    params["block_a"]["out"] = {
        "kernel": jnp.zeros_like(head["kernel"]),
        "bias": jnp.asarray(raw.reshape(-1), jnp.float32),
    }
    q = np.asarray(apply({**variables, "params": params}, x)["quat"], np.float64)
    R_ref = np_gram_schmidt(raw)
    R = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix().reshape(2, 2, 2, 3, 3, 3)
    np.testing.assert_allclose(R, np.broadcast_to(R_ref, R.shape), atol=1e-5)
    # all-zero head: the identity, finite
    params["block_a"]["out"] = jax.tree.map(jnp.zeros_like, head)
    q0 = np.asarray(apply({**variables, "params": params}, x)["quat"])
    np.testing.assert_allclose(q0, np.broadcast_to([1.0, 0, 0, 0], q0.shape), atol=1e-6)
    with pytest.raises(ValueError, match="rotation"):
        PPN(num_classes=3, width=1 / 32, rotation="euler").init(jax.random.key(0), x)


def test_group_count_divides_and_keeps_four_channels_a_group():
    for c in range(1, 300):
        g = group_count(c)
        assert c % g == 0 and 1 <= g <= 32, c
        assert c // g >= 4 or g == 1, c
        # the largest such divisor
        assert not any(c % h == 0 and c // h >= 4 for h in range(g + 1, 33)), c
    assert [group_count(c) for c in (2, 4, 8, 16, 64, 1024)] == [1, 1, 2, 4, 16, 32]


def test_group_norm_matches_numpy():
    x = np.random.default_rng(1).normal(2.0, 3.0, (2, 5, 4, 16)).astype(np.float32)
    gn = group_norm(16, epsilon=1e-5, dtype=jnp.float32, name="gn")
    variables = gn.init(jax.random.key(0), x)
    assert set(variables) == {"params"}  # no batch statistics
    y = np.asarray(gn.apply(variables, x))
    g = x.astype(np.float64).reshape(2, 5, 4, 4, 4)  # 4 groups of 4 channels
    mean = g.mean(axis=(1, 2, 4), keepdims=True)
    var = g.var(axis=(1, 2, 4), keepdims=True)
    np.testing.assert_allclose(y, ((g - mean) / np.sqrt(var + 1e-5)).reshape(x.shape), atol=1e-5)


def test_ppn_group_norm_computes_the_same_function_in_training_and_inference():
    x = _images(2, 64, 64)
    net = PPN(num_classes=3, width=1 / 32, norm="group")
    variables = _init(net, x)
    assert set(variables) == {"params"}
    names = set(variables["params"]["backbone"])
    assert "gn0" in names and not any(n.startswith("bn") for n in names)
    assert "gn0" in variables["params"]["block_a"]
    out = jax.jit(net.apply)(variables, x)
    out_train = jax.jit(functools.partial(net.apply, train=True))(variables, x)
    for k in out:
        np.testing.assert_array_equal(out[k], out_train[k])
    # each image is normalised by its own statistics: one image alone gives the same output
    one = jax.jit(net.apply)(variables, x[:1])
    for k in out:
        np.testing.assert_allclose(one[k], out[k][:1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(out["quat"], axis=-1), 1.0, rtol=1e-5)
    with pytest.raises(ValueError, match="norm"):
        PPN(num_classes=3, width=1 / 32, norm="layer").init(jax.random.key(0), x)
    with pytest.raises(ValueError, match="norm"):
        Darknet19Backbone(1 / 32, norm="layer").init(jax.random.key(0), x)


def test_darknet_batch_norm_train_matches_darknet():
    x = np.random.default_rng(0).normal(1.0, 2.0, (2, 3, 5, 4)).astype(np.float32)
    bn = DarknetBatchNorm()
    variables = bn.init(jax.random.key(0), x, train=False)
    y, upd = bn.apply(variables, x, train=True, mutable=["batch_stats"])
    flat = x.reshape(-1, 4).astype(np.float64)
    mean, var = flat.mean(0), flat.var(0, ddof=1)  # darknet's variance_cpu divides by n - 1
    np.testing.assert_allclose(y, (x - mean) / (np.sqrt(var) + 1e-6), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(upd["batch_stats"]["mean"], 0.01 * mean, rtol=1e-5)
    np.testing.assert_allclose(upd["batch_stats"]["var"], 0.99 + 0.01 * var, rtol=1e-5)


def test_bad_inputs_raise():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="x_image"):
        FlowNetS(width=1 / 16).init(key, _images(1, 64, 64), _images(1, 64, 32))
    with pytest.raises(ValueError, match="ResNet18Embedding input"):
        ResNet18Embedding(width=1 / 16).init(key, jnp.zeros((1, 64, 64)))
    with pytest.raises(ValueError, match="image_416.*multiples of 32"):
        PPN(2, width=1 / 32).init(key, jnp.zeros((1, 100, 100, 3)))
    with pytest.raises(ValueError, match="dtype"):
        PPN(2, width=1 / 32).init(key, jnp.zeros((1, 64, 64, 3), jnp.uint8))
    with pytest.raises(ValueError, match="reorg"):
        Darknet19Backbone(1 / 32, reorg="yolo").init(key, jnp.zeros((1, 64, 64, 3)))


@pytest.mark.parametrize(
    "side, cin, cout, k, stride, matmul",
    [
        (4, 16, 24, 3, 1, True),  # FlowNetS conv6_1's shape, scaled down
        (13, 8, 8, 3, 1, True),  # PPN's grid
        (9, 6, 10, 3, 2, True),
        (13, 8, 4, 1, 1, True),
        (7, 5, 6, 5, 1, True),
        (15, 4, 4, 3, 1, False),  # 225 output pixels: the XLA conv
    ],
)
def test_cpu_conv_equals_xla_conv(side, cin, cout, k, stride, matmul):
    """cpu_conv (a matmul for small outputs on CPU) against lax.conv_general_dilated in
    float64: values and gradients; the compiled CPU program has no convolution when it is a
    matmul."""
    rng = np.random.default_rng(side * 100 + k)
    x = rng.normal(size=(2, side, side, cin))
    w = rng.normal(size=(k, k, cin, cout)) / np.sqrt(k * k * cin)
    pad = ((k // 2, k // 2), (k // 2, k // 2))
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    ref = lambda x, w: jax.lax.conv_general_dilated(x, w, (stride,) * 2, pad, dimension_numbers=dn)
    ours = lambda x, w: cpu_conv(x, w, (stride,) * 2, pad, dimension_numbers=dn)
    with jax.enable_x64(True):
        x64, w64 = jnp.asarray(x), jnp.asarray(w)
        np.testing.assert_allclose(jax.jit(ours)(x64, w64), ref(x64, w64), rtol=1e-12, atol=1e-12)
        loss = lambda f: lambda x, w: jnp.sum(jnp.sin(f(x, w)))
        g_ours = jax.jit(jax.grad(loss(ours), argnums=(0, 1)))(x64, w64)
        g_ref = jax.grad(loss(ref), argnums=(0, 1))(x64, w64)
        for a, b in zip(g_ours, g_ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    hlo = jax.jit(ours).lower(x.astype(np.float32), w.astype(np.float32)).compile().as_text()
    ho = (side + 2 * (k // 2) - k) // stride + 1
    assert (ho * ho <= MATMUL_CONV_MAX_PIXELS) == matmul
    assert ("convolution(" not in hlo) == matmul
