"""jaxpose.metrics against brute force numpy, scipy cKDTree and hand-computed VOCap values."""

import math
import tracemalloc

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from jaxpose import metrics as m

RNG = np.random.default_rng(7)
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _pose(rng=RNG, angle_deg=None):
    R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.0)])
    return R, t


def _perturb(R, t, deg=5.0, m_=0.01, rng=RNG):
    dR = Rotation.from_rotvec(
        np.radians(deg) * Rotation.random(random_state=1).as_rotvec()
    ).as_matrix()
    return dR @ R, t + rng.normal(scale=m_, size=3)


def _cloud(n, rng=RNG):
    return rng.normal(size=(n, 3)) * np.array([0.05, 0.03, 0.02])


def test_add_matches_brute_force():
    pts = _cloud(300)
    R_g, t_g = _pose()
    R_e, t_e = _perturb(R_g, t_g)
    ref = np.mean([np.linalg.norm((R_e @ x + t_e) - (R_g @ x + t_g)) for x in pts])
    assert m.add(R_e, t_e, R_g, t_g, pts) == pytest.approx(ref, rel=1e-12)
    assert m.add(R_g, t_g, R_g, t_g, pts) == 0.0


def test_adds_matches_brute_force_and_kdtree_in_gt_to_estimate_direction():
    pts = _cloud(400)
    R_g, t_g = _pose()
    R_e, t_e = _perturb(R_g, t_g, deg=20.0, m_=0.02)
    gt = pts @ R_g.T + t_g
    est = pts @ R_e.T + t_e
    brute = np.mean([np.min(np.linalg.norm(est - g, axis=1)) for g in gt])
    kd = np.mean(cKDTree(est).query(gt, k=1)[0])
    val = m.adds(R_e, t_e, R_g, t_g, pts, chunk_size=37, method="brute")
    assert val == pytest.approx(brute, rel=1e-10)
    assert val == pytest.approx(kd, rel=1e-10)
    # The opposite direction is a different number on an asymmetric cloud: direction matters.
    other = np.mean(cKDTree(gt).query(est, k=1)[0])
    assert abs(other - val) > 1e-6
    assert m.adds(R_e, t_e, R_g, t_g, pts, method="brute") == pytest.approx(val, rel=1e-12)
    assert m.adds(R_e, t_e, R_g, t_g, pts, method="kdtree") == pytest.approx(brute, rel=1e-12)
    # A symmetric object rotated by its symmetry has ADD-S ~ 0 but a large ADD.
    sym_pts = np.concatenate([pts, pts * np.array([-1, -1, 1])])
    R_flip = R_g @ np.diag([-1.0, -1.0, 1.0])
    assert m.adds(R_flip, t_g, R_g, t_g, sym_pts) < 1e-12
    assert m.add(R_flip, t_g, R_g, t_g, sym_pts) > 0.01


def test_nearest_neighbor_distances_10k_by_10k_is_exact_and_memory_bounded():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(10_000, 3)) * 0.05 + np.array([0.0, 0.0, 0.8])
    b = a @ Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix().T + 0.01
    tracemalloc.start()
    d = m.nearest_neighbor_distances(a, b, method="brute")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 300 * 2**20, f"peak {peak / 2**20:.0f} MiB"  # 10k x 10k float64 would be 763 MiB
    ref = cKDTree(b).query(a, k=1)[0]
    np.testing.assert_allclose(d, ref, rtol=1e-9, atol=1e-12)


def test_nearest_neighbor_chunk_size_bounds_memory():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3000, 3)), rng.normal(size=(3000, 3))

    def peak(chunk):
        tracemalloc.start()
        out = m.nearest_neighbor_distances(a, b, chunk_size=chunk, method="brute")
        _, p = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return out, p

    d_small, p_small = peak(100)
    d_big, p_big = peak(3000)
    np.testing.assert_array_equal(d_small, d_big)
    assert p_big > 10 * p_small
    assert p_small < 3 * 100 * 3000 * 8 + 2**20
    with pytest.raises(ValueError, match="chunk_size"):
        m.nearest_neighbor_distances(a, b, chunk_size=0)
    with pytest.raises(ValueError, match="method"):
        m.nearest_neighbor_distances(a, b, method="approx")


def _np_proj(K, x):
    y = x @ K.T
    return y[:, :2] / y[:, 2:]


def test_proj2d_matches_brute_force_and_takes_min_over_symmetries():
    pts = _cloud(200)
    R_g, t_g = _pose()
    R_e, t_e = _perturb(R_g, t_g, deg=3.0, m_=0.003)
    ref = np.mean(
        np.linalg.norm(_np_proj(K, pts @ R_e.T + t_e) - _np_proj(K, pts @ R_g.T + t_g), axis=1)
    )
    assert m.proj2d(R_e, t_e, R_g, t_g, K, pts) == pytest.approx(ref, rel=1e-12)
    # Symmetry: a 180 deg turn about z with an offset, in metres.
    S = np.eye(4)
    S[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    S[:3, 3] = [0.0, 0.0, 0.01]
    R_s, t_s = R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g  # the GT seen through the symmetry
    plain = m.proj2d(R_s, t_s, R_g, t_g, K, pts)
    assert plain > 5.0
    assert m.proj2d(R_s, t_s, R_g, t_g, K, pts, symmetries=[S]) == pytest.approx(0.0, abs=1e-9)
    ref_sym = min(
        ref,
        np.mean(
            np.linalg.norm(_np_proj(K, pts @ R_e.T + t_e) - _np_proj(K, pts @ R_s.T + t_s), axis=1)
        ),
    )
    assert m.proj2d(R_e, t_e, R_g, t_g, K, pts, symmetries=[S]) == pytest.approx(ref_sym, rel=1e-12)
    # An estimate behind the camera is a failure.
    assert m.proj2d(R_e, -t_e, R_g, t_g, K, pts) == math.inf


def test_correctness_thresholds_are_strict_and_inf_is_wrong():
    np.testing.assert_array_equal(
        m.add_correct([0.099, 0.1, 0.101, np.inf], 1.0), [True, False, False, False]
    )
    np.testing.assert_array_equal(m.cm_correct([0.0199, 0.02, np.inf]), [True, False, False])
    np.testing.assert_array_equal(m.proj2d_correct([4.99, 5.0, np.inf]), [True, False, False])


def test_vocap_hand_computed_with_misses_and_large_errors():
    # D = [0.02, 0.05, inf (miss), 0.15 -> inf]; n = 4, acc = .25 .5 .75 1;
    # mrec = [0, .02, .05, .1], mpre = [0, .25, .5, .5]:
    # .02 * .25 + .03 * .5 + .05 * .5 = 0.045, times 10 = 0.45.
    assert m.vocap_auc([0.05, np.inf, 0.02, 0.15]) == pytest.approx(0.45, abs=1e-12)
    # Ties: mrec = [0, .01, .01, .03, .1], mpre = [0, 1/3, 2/3, 1, 1]; the toolbox skips the
    # repeated .01 (mrec unchanged) so: .01 / 3 + .02 + .07 = 0.09333..., times 10.
    assert m.vocap_auc([0.01, 0.03, 0.01]) == pytest.approx(0.933333333333, abs=1e-9)
    # Exactly at the threshold counts (D > 0.1 becomes inf, D == 0.1 does not).
    assert m.vocap_auc([0.1]) == pytest.approx(1.0)
    assert m.vocap_auc([0.0, 0.0]) == pytest.approx(1.0)
    assert m.vocap_auc([np.inf, 0.2]) == 0.0
    assert m.vocap_auc([]) == 0.0
    with pytest.raises(ValueError, match="NaN"):
        m.vocap_auc([np.nan])


def test_vocap_approaches_the_integral_of_the_accuracy_curve():
    # Many uniform errors in [0, 0.2]: half are over 10 cm; accuracy(x) = x / 0.2 on [0, 0.1],
    # mean over [0, 0.1] is 0.25.
    d = np.random.default_rng(3).uniform(0, 0.2, 200_000)
    assert m.vocap_auc(d) == pytest.approx(0.25, abs=2e-3)
    # Independent brute-force integral on a fine threshold grid.
    x = np.linspace(0, 0.1, 100_001)[1:]
    d2 = np.concatenate([RNG.uniform(0, 0.15, 500), [np.inf] * 50])
    acc = np.searchsorted(np.sort(d2), x, side="right") / d2.size
    assert m.vocap_auc(d2) == pytest.approx(acc.mean(), abs=5e-3)


def _objects():
    rng = np.random.default_rng(11)
    return [
        m.EvalObject("ape", 1, _cloud(150, rng), diameter_m=0.1),
        m.EvalObject(
            "eggbox",
            10,
            _cloud(150, rng),
            0.15,
            symmetric=True,
            symmetries=[np.diag([-1.0, -1.0, 1.0, 1.0])],
        ),
        m.EvalObject("glue", 11, _cloud(150, rng), 0.17, symmetric=True),
    ]


def test_accumulator_tables_match_manual_computation():
    objs = _objects()
    acc = m.MetricAccumulator(objs)
    rng = np.random.default_rng(5)
    obj_ids, poses, found = [], [], []
    for k in range(12):
        o = objs[k % 2]
        R_g, t_g = _pose(rng)
        R_e, t_e = _perturb(R_g, t_g, deg=rng.uniform(0, 10), m_=rng.uniform(0, 0.02), rng=rng)
        obj_ids.append(o.obj_id)
        poses.append((R_e, t_e, R_g, t_g))
        found.append(k % 5 != 3)
    R_e, t_e, R_g, t_g = (np.stack(a) for a in zip(*poses, strict=True))
    # Two batches, K shared.
    acc.update(obj_ids[:7], R_e[:7], t_e[:7], R_g[:7], t_g[:7], K, found=found[:7])
    acc.update(obj_ids[7:], R_e[7:], t_e[7:], R_g[7:], t_g[7:], K, found=found[7:])
    table = acc.table()
    assert [r.name for r in table.objects] == ["ape", "eggbox"]  # glue has no instances
    brute = m.MetricAccumulator(objs, chunk_size=64, nn_method="brute")
    brute.update(obj_ids, R_e, t_e, R_g, t_g, K, found=found)
    np.testing.assert_allclose(brute.errors(10)["adds"], acc.errors(10)["adds"], rtol=1e-10)
    rows = {r.obj_id: r for r in table.objects}
    pooled_add_s, pooled_thr, pooled_proj = [], [], []
    for o in objs[:2]:
        idx = [i for i, oid in enumerate(obj_ids) if oid == o.obj_id]
        err, proj = [], []
        for i in idx:
            if not found[i]:
                err.append(np.inf)
                proj.append(np.inf)
                continue
            args = (R_e[i], t_e[i], R_g[i], t_g[i])
            err.append(m.adds(*args, o.points_m) if o.symmetric else m.add(*args, o.points_m))
            proj.append(m.proj2d(*args, K, o.points_m, o.symmetries if o.symmetric else None))
        err, proj = np.array(err), np.array(proj)
        r = rows[o.obj_id]
        assert r.count == len(idx)
        assert r.symmetric == o.symmetric
        assert r.add_s_acc == pytest.approx(100 * np.mean(err < 0.1 * o.diameter_m))
        assert r.add_s_2cm_acc == pytest.approx(100 * np.mean(err < 0.02))
        assert r.proj2d_acc == pytest.approx(100 * np.mean(proj < 5.0))
        assert r.add_s_auc == pytest.approx(100 * m.vocap_auc(err))
        np.testing.assert_allclose(acc.errors(o.obj_id)["add_s"], err)
        pooled_add_s.append(err)
        pooled_thr.append(np.full(len(idx), 0.1 * o.diameter_m))
        pooled_proj.append(proj)
    all_err = np.concatenate(pooled_add_s)
    assert table.pooled.add_s_auc == pytest.approx(100 * m.vocap_auc(all_err))  # pooled, not mean
    assert table.pooled.add_s_acc == pytest.approx(
        100 * np.mean(all_err < np.concatenate(pooled_thr))
    )
    assert table.mean.add_s_auc == pytest.approx(np.mean([r.add_s_auc for r in table.objects]))
    assert table.mean.count == 12
    d = table.to_dict()
    assert d["objects"][1]["name"] == "eggbox" and d["mean"]["count"] == 12


def test_render_table_and_comparison_layout():
    acc = m.MetricAccumulator(_objects())
    acc.add_errors(1, 0.005, 0.004, 2.0)
    acc.add_errors(1, math.inf, math.inf, math.inf)
    acc.add_errors(10, 0.05, 0.003, 3.0)
    table = acc.table()
    text = table.render()
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["Object", "N"]
    assert lines[-1].split()[0] == "Mean"
    assert any(line.startswith("eggbox*") for line in lines)
    # ape: ADD 5 mm < 1 cm (10% of 0.1 m) for 1 of 2 -> 50.0; eggbox uses ADD-S 3 mm -> 100.0
    ape = next(line for line in lines if line.startswith("ape")).split()
    egg = next(line for line in lines if line.startswith("eggbox*")).split()
    assert ape[1:4] == ["2", "50.0", "50.0"] and egg[1:4] == ["1", "100.0", "100.0"]
    assert lines[-1].split()[2] == "75.0"
    md = table.to_markdown(["add_s_acc", "adds_auc"])
    assert md.splitlines()[0].startswith("| Object") and "ADD-S AUC" in md.splitlines()[0]
    cmp = m.render_comparison({"PPN": table, "iter 2": table}, metric="proj2d_acc")
    cmp_lines = cmp.splitlines()
    assert cmp_lines[0].split()[-3:] == ["PPN", "iter", "2"] and cmp_lines[-1].split() == [
        "Mean",
        "75.0",
        "75.0",
    ]
    with pytest.raises(ValueError, match="metric"):
        m.render_comparison({"a": table}, metric="nope")


def test_bad_inputs_raise():
    objs = _objects()
    with pytest.raises(ValueError, match="points"):
        m.add(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="estimate"):
        m.add(np.eye(4), np.zeros(3), np.eye(3), np.zeros(3), _cloud(3))
    with pytest.raises(ValueError, match="obj_id"):
        m.MetricAccumulator(objs).add_errors(99, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="duplicate"):
        m.MetricAccumulator([objs[0], objs[0]])
