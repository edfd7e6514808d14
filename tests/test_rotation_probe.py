"""bench/rotation_probe.py's parts against float64 numpy: the best constant rotation per object
(the chordal mean), the two rotation losses, and the net's identity start."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench import rotation_probe


def _chordal_cost(C, R):
    return float(np.sum((R - C) ** 2))


def test_constant_rotation_is_the_chordal_mean_of_each_object():
    rng = np.random.default_rng(0)
    centre = Rotation.random(random_state=1).as_matrix()
    noise = Rotation.from_rotvec(rng.normal(scale=0.6, size=(200, 3))).as_matrix()
    R = np.concatenate([centre @ noise, Rotation.random(50, random_state=2).as_matrix()])
    obj = np.array([0] * 200 + [2] * 50)
    C = rotation_probe.constant_rotations(R.astype(np.float32), obj, num_classes=4)
    assert C.shape == (4, 3, 3)
    np.testing.assert_allclose(C[1], np.eye(3))  # no instance: the identity
    np.testing.assert_allclose(C[3], np.eye(3))
    for c, sel in ((0, obj == 0), (2, obj == 2)):
        np.testing.assert_allclose(C[c] @ C[c].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(C[c]) > 0
        best = _chordal_cost(C[c], R[sel])
        # no random rotation and no small turn of the answer does better (brute force)
        for Q in Rotation.random(300, random_state=3 + c).as_matrix():
            assert _chordal_cost(Q, R[sel]) >= best - 1e-9
        for d in Rotation.from_rotvec(rng.normal(scale=0.02, size=(100, 3))).as_matrix():
            assert _chordal_cost(d @ C[c], R[sel]) >= best - 1e-9
    # the first object's rotations scatter about `centre`: their mean lies near it
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(C[0] @ centre.T).as_rotvec()))
    assert angle < 5.0


def test_rotation_losses_against_numpy():
    rng = np.random.default_rng(4)
    R = Rotation.random(5, random_state=5).as_matrix()
    R_gt = Rotation.random(5, random_state=6).as_matrix()
    pts = rng.normal(scale=0.05, size=(5, 30, 3))
    d = np.einsum("nij,nmj->nmi", R - R_gt, pts)
    want_points = np.mean(np.linalg.norm(d, axis=-1))
    want_matrix = np.mean(np.sum((R - R_gt) ** 2, axis=(1, 2)))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    got_points = rotation_probe.rotation_loss(f32(R), f32(R_gt), f32(pts), "points")
    got_matrix = rotation_probe.rotation_loss(f32(R), f32(R_gt), f32(pts), "matrix")
    np.testing.assert_allclose(float(got_points), want_points, rtol=1e-5)
    np.testing.assert_allclose(float(got_matrix), want_matrix, rtol=1e-5)


@pytest.mark.parametrize("head", rotation_probe.HEADS)
def test_rotation_cnn_starts_at_the_identity_and_selects_its_class(head):
    net = rotation_probe.RotationCNN(num_classes=3, width=4, head=head)
    crops = jax.random.uniform(jax.random.key(0), (4, 16, 16, 3))
    idx = jnp.array([0, 1, 2, 1])
    v = net.init(jax.random.key(1), crops, idx)
    np.testing.assert_allclose(np.asarray(net.apply(v, crops, idx)), np.tile(np.eye(3), (4, 1, 1)),
                               atol=1e-6)  # fmt: skip
    # a bias for class 1 alone (a turn about z) reaches the instances of class 1 only
    p = jax.tree_util.tree_map(lambda x: x, v["params"])
    dense = [k for k in p if k.startswith("Dense")][-1]
    b = np.array(p[dense]["bias"]).reshape(3, 6)
    b[1] = [0.0, 1.0, 0.0, -1.0, 0.0, 0.0]  # columns (0, 1, 0), (-1, 0, 0): 90 deg about z
    p[dense] = {**p[dense], "bias": jnp.asarray(b.reshape(-1))}
    R = np.asarray(net.apply({**v, "params": p}, crops, idx))
    if head == "gap":  # the FC reads the spatial mean: its input is the last map's channels
        assert p["Dense_0"]["kernel"].shape[0] == 4 * 4
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    for n, c in enumerate(np.asarray(idx)):
        np.testing.assert_allclose(R[n], turn if c == 1 else np.eye(3), atol=1e-6)


def test_rotation_cnn_rejects_an_unknown_head():
    net = rotation_probe.RotationCNN(num_classes=2, width=4, head="mean")
    with pytest.raises(ValueError, match=r"head must be one of \('fc', 'gap'\), got 'mean'"):
        net.init(jax.random.key(0), jnp.zeros((1, 16, 16, 3)), jnp.zeros(1, int))
