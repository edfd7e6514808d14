"""jaxpose.losses against float64 numpy references, finite differences, compiled memory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from jaxpose import losses as L
from jaxpose.config import LossConfig

RNG = np.random.default_rng(21)


def _poses(n, rng=RNG):
    R = Rotation.random(n, random_state=rng.integers(1 << 30)).as_matrix()
    t = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.5, 1, n)], -1)
    return R, t


def _np_add(R_pr, t_pr, R_gt, t_gt, pts):
    a = np.einsum("bij,bnj->bni", R_pr, pts) + t_pr[:, None]
    b = np.einsum("bij,bnj->bni", R_gt, pts) + t_gt[:, None]
    return np.linalg.norm(a - b, axis=-1)  # (B, M)


def _np_adds(R_pr, t_pr, R_gt, t_gt, pts, pmask=None):
    a = np.einsum("bij,bnj->bni", R_gt, pts) + t_gt[:, None]  # GT-posed x1
    b = np.einsum("bij,bnj->bni", R_pr, pts) + t_pr[:, None]  # predicted x2
    d = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1)  # (B, M1, M2)
    if pmask is not None:
        d = np.where(pmask[:, None, :], d, np.inf)
    return d.min(-1)  # (B, M)


def _case(B=3, M=40, rng=RNG):
    R_gt, t_gt = _poses(B, rng)
    R_pr, t_pr = _poses(B, rng)
    pts = rng.normal(size=(B, M, 3)) * np.array([0.05, 0.03, 0.02])
    return R_pr, t_pr, R_gt, t_gt, pts


def test_pose_loss_matches_numpy_with_masks_and_shared_points():
    R_pr, t_pr, R_gt, t_gt, pts = _case()
    imask = np.array([True, False, True])
    pmask = RNG.random((3, 40)) > 0.3
    d = _np_add(R_pr, t_pr, R_gt, t_gt, pts)
    with jax.enable_x64(True):
        np.testing.assert_allclose(L.pose_loss(R_pr, t_pr, R_gt, t_gt, pts), d.mean(), rtol=1e-12)
        per = (d * pmask).sum(1) / pmask.sum(1)
        got = L.pose_loss(R_pr, t_pr, R_gt, t_gt, pts, mask=imask, point_mask=pmask)
        np.testing.assert_allclose(got, per[imask].mean(), rtol=1e-12)
        shared = L.add_distance(R_pr, t_pr, R_gt, t_gt, pts[0])  # (M, 3) broadcast
        ref = _np_add(R_pr, t_pr, R_gt, t_gt, np.broadcast_to(pts[0], pts.shape)).mean(1)
        np.testing.assert_allclose(shared, ref, rtol=1e-12)


def test_pose_loss_sym_matches_brute_force_and_chunked_equals_unchunked():
    R_pr, t_pr, R_gt, t_gt, pts = _case(M=45)
    pmask = np.ones((3, 45), bool)
    pmask[1, 30:] = False  # a padded point set
    ref = _np_adds(R_pr, t_pr, R_gt, t_gt, pts, pmask)
    ref_per = np.where(pmask, ref, 0).sum(1) / pmask.sum(1)
    with jax.enable_x64(True):
        adds = jax.jit(L.adds_distance, static_argnames="chunk_size")
        # Unchunked, chunks with padding (45 = 5 * 8 + 5), chunk larger than M.
        vals = {c: adds(R_pr, t_pr, R_gt, t_gt, pts, pmask, chunk_size=c) for c in (None, 8, 1000)}
        loss = L.pose_loss_sym(R_pr, t_pr, R_gt, t_gt, pts, point_mask=pmask, chunk_size=8)
    for v in vals.values():
        np.testing.assert_allclose(np.asarray(v), ref_per, rtol=1e-10)
    np.testing.assert_allclose(loss, ref_per.mean(), rtol=1e-10)
    # float32 as trained: centring keeps the expanded-distance search accurate.
    v32 = L.adds_distance(*(a.astype(np.float32) for a in (R_pr, t_pr, R_gt, t_gt, pts)), pmask)
    np.testing.assert_allclose(np.asarray(v32), ref_per, rtol=1e-4)


def test_sym_loss_gradients_chunked_equal_unchunked_and_finite_differences():
    R_pr, t_pr, R_gt, t_gt, pts = _case(B=2, M=30)
    q = Rotation.from_matrix(R_pr).as_quat()
    with jax.enable_x64(True):
        from jaxpose.geometry import quat_to_rotmat

        def f(q, t, chunk):
            return L.pose_loss_sym(quat_to_rotmat(q), t, R_gt, t_gt, pts, chunk_size=chunk)

        grad = jax.jit(jax.grad(f, argnums=(0, 1)), static_argnums=2)
        for a, b in zip(grad(q, t_pr, 7), grad(q, t_pr, None), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10)
        # Piecewise smooth: away from nearest-neighbour switches FD matches the subgradient.
        f7 = jax.jit(lambda q, t: f(q, t, 7))
        check_grads(f7, (q, t_pr), order=1, modes=("rev",), eps=1e-6)


def test_gradients_of_pose_conf_orth_match_finite_differences():
    R_pr, t_pr, R_gt, t_gt, pts = _case(B=2, M=10)
    conf_pr = RNG.uniform(size=(2, 3, 3, 2))
    conf_gt = (RNG.uniform(size=(2, 3, 3, 2)) > 0.8).astype(float)
    attn = jax.nn.softmax(jnp.asarray(RNG.normal(size=(2, 4 * 4, 3))), axis=1).reshape(2, 4, 4, 3)
    with jax.enable_x64(True):
        attn = jnp.asarray(np.asarray(attn), jnp.float64)

        @jax.jit  # one compile for the three losses
        def f(R, t, c, a):
            return jnp.stack(
                [
                    L.pose_loss(R, t, R_gt, t_gt, pts),
                    L.conf_loss(c, conf_gt, conf_gt > 0.5),
                    L.orth_loss(a),
                ]
            )

        check_grads(f, (R_pr, t_pr, conf_pr, attn), order=1, modes=("rev",))


def test_pose_loss_auto_selects_per_instance_under_jit():
    R_pr, t_pr, R_gt, t_gt, pts = _case(B=4, M=20)
    sym = np.array([True, False, False, True])
    add = _np_add(R_pr, t_pr, R_gt, t_gt, pts).mean(1)
    adds = _np_adds(R_pr, t_pr, R_gt, t_gt, pts).mean(1)
    ref = np.where(sym, adds, add)
    with jax.enable_x64(True):
        f = jax.jit(L.pose_loss_auto)
        np.testing.assert_allclose(f(R_pr, t_pr, R_gt, t_gt, pts, sym), ref.mean(), rtol=1e-10)
        # Concrete all-False / all-True flags build only one form.
        np.testing.assert_allclose(
            L.pose_loss_auto(R_pr, t_pr, R_gt, t_gt, pts, np.zeros(4, bool)), add.mean(), rtol=1e-12
        )
        np.testing.assert_allclose(
            L.pose_loss_auto(R_pr, t_pr, R_gt, t_gt, pts, True), adds.mean(), rtol=1e-10
        )
        # L_ref over refinement iterations (leading axis) against one ground truth.
        R_it = np.stack([R_pr, R_gt])
        t_it = np.stack([t_pr, t_gt + 0.01])
        add2 = _np_add(R_gt, t_gt + 0.01, R_gt, t_gt, pts).mean(1)
        adds2 = _np_adds(R_gt, t_gt + 0.01, R_gt, t_gt, pts).mean(1)
        want = (ref.mean() + np.where(sym, adds2, add2).mean()) / 2
        np.testing.assert_allclose(L.ref_loss(R_it, t_it, R_gt, t_gt, pts, sym), want, rtol=1e-10)


def test_pose_loss_disentangled_matches_numpy_and_adds_up_to_zero_only_at_the_truth():
    R_pr, t_pr, R_gt, t_gt, pts = _case(B=4, M=20)
    t_c, t_z = t_pr + 0.01, t_pr - 0.02  # any two translations stand in for the two parts
    sym = np.array([True, False, False, True])
    mask = np.array([True, True, False, True])
    rot = np.where(
        sym,
        _np_adds(R_pr, t_gt, R_gt, t_gt, pts).mean(1),
        _np_add(R_pr, t_gt, R_gt, t_gt, pts).mean(1),
    )
    with jax.enable_x64(True):
        got = jax.jit(L.pose_loss_disentangled)(R_pr, t_c, t_z, R_gt, t_gt, pts, sym, mask)
        np.testing.assert_allclose(got["rot"], rot[mask].mean(), rtol=1e-10)
        # with the rotation exact, ADD is the translation's distance: the centre / depth terms
        add_c = _np_add(R_gt, t_c, R_gt, t_gt, pts).mean(1)
        np.testing.assert_allclose(got["center"], add_c[mask].mean(), rtol=1e-10)
        add_z = np.linalg.norm(t_z - t_gt, axis=-1)
        np.testing.assert_allclose(got["depth"], add_z[mask].mean(), rtol=1e-10)
        exact = L.pose_loss_disentangled(R_gt, t_gt, t_gt, R_gt, t_gt, pts, sym)
        assert all(float(v) < 1e-6 for v in exact.values())
        g = jax.grad(
            lambda t: L.pose_loss_disentangled(R_gt, t, t_gt, R_gt, t_gt, pts, sym)["center"]
        )(jnp.asarray(t_gt))
        assert np.isfinite(np.asarray(g)).all()  # safe norm at zero distance


def test_conf_loss_weights_and_mask():
    """The paper's ||conf_gt - conf_pr||_2 per image (lambda-weighted), mean over images."""
    conf_pr = RNG.uniform(size=(2, 13, 13, 3)).astype(np.float32)
    conf_gt = np.zeros_like(conf_pr)
    obj = np.zeros(conf_pr.shape, bool)
    obj[0, 4, 5, 1] = obj[1, 7, 7, 2] = True
    conf_gt[obj] = 1.0
    w = np.where(obj, 5.0, 0.5)
    per_image = [np.sqrt(np.sum(w[i] * (conf_pr[i] - conf_gt[i]) ** 2)) for i in range(2)]
    np.testing.assert_allclose(L.conf_loss(conf_pr, conf_gt, obj), np.mean(per_image), rtol=1e-5)
    plain = [np.linalg.norm((conf_pr[i] - conf_gt[i]).ravel()) for i in range(2)]
    np.testing.assert_allclose(
        L.conf_loss(conf_pr, conf_gt, obj, 1.0, 1.0), np.mean(plain), rtol=1e-5
    )
    img_mask = np.array([True, False]).reshape(2, 1, 1, 1)
    np.testing.assert_allclose(
        L.conf_loss(conf_pr, conf_gt, obj, mask=img_mask), per_image[0], rtol=1e-5
    )
    # a mask over cells takes the masked cells out of the norm
    cell_mask = np.ones(conf_pr.shape, bool)
    cell_mask[:, :6] = False
    ref_cells = np.mean([np.sqrt(np.sum((w * (conf_pr - conf_gt) ** 2)[i, 6:])) for i in range(2)])
    np.testing.assert_allclose(
        L.conf_loss(conf_pr, conf_gt, obj, mask=cell_mask), ref_cells, rtol=1e-5
    )
    # a perfect prediction: 0 with a finite (zero) gradient
    g = jax.grad(lambda c: L.conf_loss(c, conf_gt, obj))(conf_gt)
    assert float(L.conf_loss(conf_gt, conf_gt, obj)) == 0.0 and np.all(np.asarray(g) == 0.0)
    assert float(L.conf_loss(conf_pr, conf_gt, obj, mask=np.zeros((2, 1, 1, 1), bool))) == 0.0
    with pytest.raises(ValueError, match="conf_gt"):
        L.conf_loss(conf_pr, conf_gt[:1], obj)


def test_orth_loss_numpy_reference_and_zero_for_one_hot_maps():
    a = RNG.uniform(size=(2, 5, 6, 4))
    A = a.reshape(2, 30, 4)
    ref = np.linalg.norm(np.swapaxes(A, 1, 2) @ A - np.eye(4), axis=(1, 2)).mean()  # Frobenius
    with jax.enable_x64(True):
        np.testing.assert_allclose(L.orth_loss(a), ref, rtol=1e-12)
    one_hot = np.zeros((1, 5, 6, 4), np.float32)
    for i, (r, c) in enumerate([(0, 0), (1, 3), (4, 5), (2, 2)]):
        one_hot[0, r, c, i] = 1.0
    assert float(L.orth_loss(one_hot)) == 0.0
    g = jax.grad(L.orth_loss)(jnp.asarray(one_hot))
    assert np.all(np.isfinite(np.asarray(g)))
    same = np.zeros_like(one_hot)
    same[0, 1, 1, :] = 1.0  # all maps on one pixel: G = ones, ||ones - I||_F = sqrt(12)
    np.testing.assert_allclose(L.orth_loss(same), np.sqrt(12.0), rtol=1e-6)


def test_no_valid_entries_and_zero_distance_give_finite_values_and_gradients():
    R_pr, t_pr, R_gt, t_gt, pts = (a.astype(np.float32) for a in _case(B=2, M=12))
    none = np.zeros(2, bool)

    @jax.jit  # one compile for all the degenerate cases
    def everything(R_pr, t_pr):
        def losses(R, t):
            return [
                L.pose_loss(R, t, R_gt, t_gt, pts, mask=none),
                L.pose_loss_sym(R, t, R_gt, t_gt, pts, mask=none),
                L.pose_loss(R, t, R_gt, t_gt, pts, point_mask=np.zeros((2, 12), bool)),
                L.pose_loss(R_gt, t_gt, R_gt, t_gt, pts) + 0.0 * jnp.sum(t),
                L.pose_loss(R, t_gt, R_gt, t_gt, pts) * 0 + L.pose_loss(R_gt, t, R_gt, t, pts),
                L.pose_loss_sym(R_gt, t, R_gt, t, pts),
                L.pose_loss(R, t, R_gt, t_gt, np.zeros((2, 0, 3), np.float32)),
                L.orth_loss(jnp.zeros((2, 3, 3, 2)), mask=none),
            ]

        vals = losses(R_pr, t_pr)
        grads = [
            jax.grad(lambda R, t, k=k: losses(R, t)[k], argnums=(0, 1))(R_pr, t_pr)
            for k in range(len(vals))
        ]
        return vals, grads

    vals, grads = everything(R_pr, t_pr)
    for v in vals[:3] + vals[6:]:
        assert float(v) == 0.0
    for v in vals[3:6]:
        assert abs(float(v)) < 1e-6
    for g in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(g)))


def test_sym_loss_memory_is_bounded_for_10k_points():
    M = 10_000
    R = jnp.broadcast_to(jnp.eye(3), (2, 3, 3))
    t = jnp.zeros((2, 3))
    pts = jax.ShapeDtypeStruct((2, M, 3), jnp.float32)

    def temp_bytes(chunk):
        f = jax.grad(lambda t, p: L.pose_loss_sym(R, t, R, t * 0, p, chunk_size=chunk))
        return jax.jit(f).lower(t, pts).compile().memory_analysis().temp_size_in_bytes

    full = 2 * M * M * 4  # the (B, M, M) float32 distance matrix
    chunked = temp_bytes(256)
    assert chunked < full / 20, f"chunked temp {chunked / 2**20:.0f} MiB"
    assert temp_bytes(None) > full / 2  # the unchunked search does hold the whole matrix


def test_total_loss_and_weights():
    terms = {"pose": 1.0, "conf": 2.0, "ref": 3.0, "orth": 4.0}
    total, out = L.total_loss(terms)
    np.testing.assert_allclose(total, 0.1 + 0.05 * 2 + 0.1 * 3 + 0.01 * 4, rtol=1e-6)
    assert set(out) == {"pose", "conf", "ref", "orth", "total"}
    w = LossConfig()  # the paper's weights, the defaults of total_loss
    assert (w.alpha, w.beta, w.gamma, w.kappa) == (0.1, 0.05, 0.1, 0.01)
    assert (w.update_weight, w.flow_weight) == (0.0, 0.0)
    weights = dict(alpha=w.alpha, beta=w.beta, gamma=w.gamma, kappa=w.kappa)
    total2, _ = L.total_loss({"pose": 1.0, "conf": 2.0}, **weights)
    np.testing.assert_allclose(total2, 0.2, rtol=1e-6)
    with pytest.raises(ValueError, match="unknown"):
        L.total_loss({"pos": 1.0})
