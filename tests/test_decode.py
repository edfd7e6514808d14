"""jaxpose.decode against a brute-force numpy decoder with greedy per-class NMS."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import all_finite, np_ray_rotation
from scipy.spatial.transform import Rotation

from jaxpose import decode as D

B, S, C, DMAX = 2, 5, 2, 6
K = np.array([[400.0, 0.0, 207.5], [0.0, 410.0, 205.0], [0.0, 0.0, 1.0]], np.float32)
HALF = np.array([[0.09, 0.08, 0.06], [0.05, 0.12, 0.08]], np.float32)  # per-class half sizes

# One compile shared by the tests (same shapes; threshold and IoU are traced).
decode_jit = jax.jit(D.decode, static_argnames=("max_detections", "max_candidates", "allocentric"))


def _corners(half=HALF):
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return (signs[None] * half[:, None]).astype(np.float32)  # (C, 8, 3)


def _outputs(seed, b=B, s=S, c=C):
    rng = np.random.default_rng(seed)
    return {
        "quat": rng.normal(size=(b, s, s, c, 4)).astype(np.float32),
        "offset": rng.uniform(size=(b, s, s, c, 2)).astype(np.float32),
        "t_z_m": rng.uniform(0.6, 1.2, size=(b, s, s, c)).astype(np.float32),
        "conf": rng.uniform(size=(b, s, s, c)).astype(np.float32),
    }


def _np_iou(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _np_decode(out, K, corners, max_det, thr, iou_thr, image_size=416, allocentric=False):
    """Plain loops: every cell/class candidate, greedy NMS per class, first max_det."""
    results = []
    b_, s_, _, c_ = out["conf"].shape
    cell = image_size / s_
    for b in range(b_):
        cands = []
        for i in range(s_):
            for j in range(s_):
                for c in range(c_):
                    score = float(out["conf"][b, i, j, c])
                    if score < thr:
                        continue
                    ox, oy = out["offset"][b, i, j, c].astype(np.float64)
                    cx, cy = (j + ox) * cell, (i + oy) * cell
                    tz = float(out["t_z_m"][b, i, j, c])
                    t = np.array([(cx - K[0, 2]) * tz / K[0, 0], (cy - K[1, 2]) * tz / K[1, 1], tz])
                    q = out["quat"][b, i, j, c].astype(np.float64)
                    R = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
                    if allocentric:
                        R = np_ray_rotation((cx, cy), K) @ R
                    x = corners[c].astype(np.float64) @ R.T + t
                    uv = (x @ K.T)[:, :2] / x[:, 2:]
                    box = np.concatenate([uv.min(0), uv.max(0)])
                    cands.append(dict(score=score, cls=c, cell=(i, j), t=t, R=R, box=box))
        cands.sort(key=lambda d: -d["score"])
        kept = []
        for d in cands:
            if all(k["cls"] != d["cls"] or _np_iou(k["box"], d["box"]) <= iou_thr for k in kept):
                kept.append(d)
        results.append((kept[:max_det], len(cands)))
    return results


def _assert_matches(det, ref):
    for b, (kept, _) in enumerate(ref):
        valid = np.asarray(det.valid[b])
        assert valid.sum() == len(kept)
        assert np.all(valid[: len(kept)]) and not np.any(valid[len(kept) :])
        for d, r in enumerate(kept):
            assert int(det.class_idx[b, d]) == r["cls"]
            assert tuple(np.asarray(det.cell_ij[b, d])) == r["cell"]
            np.testing.assert_allclose(float(det.score[b, d]), r["score"], rtol=1e-6)
            np.testing.assert_allclose(np.asarray(det.t[b, d]), r["t"], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(np.asarray(det.R[b, d]), r["R"], atol=1e-5)
            np.testing.assert_allclose(
                np.asarray(det.box_xyxy[b, d]), r["box"], rtol=1e-4, atol=1e-2
            )


@pytest.mark.parametrize("seed,thr", [(0, 0.3), (1, 0.6), (2, 0.0)])
def test_decode_matches_brute_force_nms(seed, thr):
    out = _outputs(seed)
    Kb = np.broadcast_to(K, (B, 3, 3))
    det = decode_jit(
        out,
        Kb,
        _corners(),
        max_detections=DMAX,
        conf_threshold=thr,
        nms_iou=0.3,
        max_candidates=256,
    )
    ref = _np_decode(out, K.astype(np.float64), _corners(), DMAX, thr, 0.3)
    _assert_matches(det, ref)
    # The case must exercise suppression (otherwise it could not catch an NMS bug).
    full = _np_decode(out, K.astype(np.float64), _corners(), 10_000, thr, 0.3)
    assert any(len(kept) < n for kept, n in full)


def test_allocentric_quaternions_decode_to_egocentric_poses():
    out = _outputs(4)
    Kb = np.broadcast_to(K, (B, 3, 3))
    kw = dict(max_detections=DMAX, conf_threshold=0.3, nms_iou=0.3, max_candidates=256)
    det = decode_jit(out, Kb, _corners(), allocentric=True, **kw)
    ref = _np_decode(out, K.astype(np.float64), _corners(), DMAX, 0.3, 0.3, allocentric=True)
    _assert_matches(det, ref)
    # the detections' quaternion is that of their (egocentric) R
    valid = np.asarray(det.valid)
    q = np.asarray(det.quat, np.float64)[valid]
    R_q = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R_q, np.asarray(det.R)[valid], atol=1e-5)
    # off-centre cells turn the rotation: the same candidates read egocentrically differ
    cells = np.asarray(det.cell_ij)[valid]
    b_idx = np.nonzero(valid)[0]
    args = [np.asarray(out[k])[b_idx, cells[:, 0], cells[:, 1], np.asarray(det.class_idx)[valid]]
            for k in ("quat", "offset", "t_z_m")]  # fmt: skip
    K_v = np.broadcast_to(K, (len(cells), 3, 3))
    R_allo, _, _ = D.pose_at_cell(*args, cells, K_v, S, allocentric=True)
    R_ego, _, _ = D.pose_at_cell(*args, cells, K_v, S)
    np.testing.assert_allclose(R_allo, np.asarray(det.R)[valid], atol=1e-5)
    assert not np.allclose(R_ego, R_allo, atol=1e-2)


def test_more_slots_than_survivors_and_iou_threshold_effect():
    out = _outputs(3)
    Kb = np.broadcast_to(K, (B, 3, 3))
    kw = dict(max_detections=DMAX, max_candidates=256)
    # With IoU threshold 1 nothing overlaps "more than 1": NMS keeps all.
    det = decode_jit(out, Kb, _corners(), conf_threshold=0.9, nms_iou=1.0, **kw)
    ref = _np_decode(out, K.astype(np.float64), _corners(), DMAX, 0.9, 1.0)
    _assert_matches(det, ref)
    assert all(n < DMAX for _, n in ref)  # padded, invalid slots present
    assert np.all(np.asarray(det.score)[~np.asarray(det.valid)] == 0.0)


def test_nothing_above_threshold_gives_invalid_finite_detections():
    out = _outputs(4)
    out["conf"] = out["conf"] * 0.5
    det = decode_jit(
        out,
        np.broadcast_to(K, (B, 3, 3)),
        _corners(),
        max_detections=DMAX,
        conf_threshold=0.9,
        nms_iou=0.3,
        max_candidates=256,
    )
    assert not np.any(np.asarray(det.valid))
    for leaf in jax.tree_util.tree_leaves(det):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert det.t.shape == (B, DMAX, 3) and det.R.shape == (B, DMAX, 3, 3)
    assert det.class_idx.dtype == jnp.int32 and det.valid.dtype == jnp.bool_


def test_static_shapes_with_few_candidates_and_prefilter():
    # S*S*C = 4 candidates < 6 slots: output is still (B, 6); also a top-k prefilter of 2.
    out = _outputs(5, s=2, c=1)
    Kb = np.broadcast_to(K, (B, 3, 3))
    corners = _corners()[:1]
    det = decode_jit(out, Kb, corners, max_detections=DMAX, conf_threshold=0.0, nms_iou=0.3)
    ref = _np_decode(out, K.astype(np.float64), corners, DMAX, 0.0, 0.3)
    assert det.valid.shape == (B, DMAX)
    _assert_matches(det, ref)
    few = decode_jit(out, Kb, corners, max_detections=DMAX, conf_threshold=0.0, max_candidates=2)
    assert np.all(np.asarray(few.valid).sum(1) <= 2)
    np.testing.assert_array_equal(np.asarray(few.score[:, 0]), np.asarray(det.score[:, 0]))


def test_gradients_flow_and_are_finite():
    out = {k: jnp.asarray(v) for k, v in _outputs(6).items()}
    Kb = jnp.broadcast_to(jnp.asarray(K), (B, 3, 3))

    @jax.jit
    def grads(out):
        def f(out):
            det = D.decode(out, Kb, _corners(), max_detections=DMAX, conf_threshold=0.3)
            w = det.valid.astype(jnp.float32)
            return (
                jnp.sum(w[..., None] * det.t) + jnp.sum(w * det.score) + jnp.sum(det.R[..., 0, 1])
            )

        return jax.grad(f)(out)

    g = grads(out)
    for k in ("quat", "offset", "t_z_m", "conf"):
        assert np.all(np.isfinite(np.asarray(g[k]))), k
        assert np.any(np.asarray(g[k]) != 0), k


def test_cell_centre_convention_and_inverse():
    offset = np.zeros((1, 13, 13, 1, 2), np.float32)
    offset[0, 2, 3, 0] = [0.5, 0.25]
    c = np.asarray(D.cell_center_px(offset))
    np.testing.assert_allclose(c[0, 2, 3, 0], [3.5 * 32, 2.25 * 32])  # (x from col j, y from row i)
    np.testing.assert_allclose(c[0, 0, 0, 0], [0.0, 0.0])
    pts = np.random.default_rng(0).uniform(0, 415.9, size=(50, 2)).astype(np.float32)
    ij, off = D.center_to_cell(pts, S=13)
    ij, off = np.asarray(ij), np.asarray(off)
    assert np.all((off >= 0) & (off < 1))
    np.testing.assert_allclose((ij[:, ::-1] + off) * 32.0, pts, rtol=1e-6)


def test_box_iou_matches_numpy():
    rng = np.random.default_rng(8)
    xy = rng.uniform(0, 50, size=(2, 7, 2))
    wh = rng.uniform(0, 40, size=(2, 7, 2))
    boxes = np.concatenate([xy, xy + wh], -1)
    boxes[1, 0, 2] = boxes[1, 0, 0]  # zero-area box
    iou = np.asarray(D.box_iou(boxes[0], boxes[1]))
    ref = np.array([[_np_iou(a, b) for b in boxes[1]] for a in boxes[0]])
    np.testing.assert_allclose(iou, ref, rtol=1e-6, atol=1e-7)
    assert np.all(iou[:, 0] == 0)


def test_bad_inputs_raise():
    out = _outputs(0)
    bad = dict(out)
    del bad["conf"]
    dec = functools.partial(D.decode, max_detections=4)
    with pytest.raises(ValueError, match="conf"):
        dec(bad, np.broadcast_to(K, (B, 3, 3)), _corners())
    with pytest.raises(ValueError, match="corners"):
        dec(out, np.broadcast_to(K, (B, 3, 3)), _corners()[:1])
    with pytest.raises(ValueError, match="K_416"):
        dec(out, K, _corners())


# ----------------------------------------------------------------------------- bad input


def test_decode_invalid_slots_hold_finite_filler(tiny_objects):
    K_416 = jnp.array([[[400.0, 0, 207.5], [0, 400, 207.5], [0, 0, 1]]])
    s, c = 13, tiny_objects.num_classes  # a net fed a NaN image: every output NaN
    tails = {"quat": (4,), "offset": (2,), "t_z_m": (), "conf": ()}
    out = {k: jnp.full((1, s, s, c, *tail), jnp.nan) for k, tail in tails.items()}
    det = jax.jit(lambda o: D.decode(o, K_416, tiny_objects.box_corners(), max_detections=2))(out)
    assert not bool(det.valid.any())
    assert all_finite(det)  # as its docstring promises
