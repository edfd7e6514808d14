"""bench/common.py: the scoring of refined poses (shared by bench/marn_learnability.py and
bench/flow_pose.py) against a float64 numpy computation of the same errors, and the cutting and
caching of training tuples (shared by bench/update_regression.py and bench/rotation_probe.py),
and the learnability benches' cosine over the wall clock (`--anneal-by-time`) against optax's
cosine over the steps."""

import argparse
import sys

import jax
import numpy as np
import optax
import pytest
from conftest import dataset_overrides
from scipy.spatial.transform import Rotation

from bench.common import (
    add_learnability_args,
    anneal_by_time_config,
    cached_splits,
    cut_passes,
    first_scenes,
    learnability_setup,
    lr_factor,
    pose_error_parts,
    summarize_errors,
    time_cosine,
)
from jaxpose.checkpoints import total_steps
from jaxpose.config import load_config

RNG = np.random.default_rng(3)


def _numpy_parts(R, t, R_g, t_g, pts, sym):
    """ADD(-S), image-plane, depth and rotation errors of one pose, float64, by brute force."""
    x, x_g = pts @ R.T + t, pts @ R_g.T + t_g
    if sym:
        dist = np.linalg.norm(x[:, None] - x_g[None], axis=-1).min(axis=0).mean()
    else:
        dist = np.linalg.norm(x - x_g, axis=-1).mean()
    lateral = np.linalg.norm(t[:2] / t[2] - t_g[:2] / t_g[2]) * t_g[2]
    angle = np.degrees(np.arccos(np.clip((np.trace(R @ R_g.T) - 1) / 2, -1, 1)))
    return dist, lateral, abs(t[2] - t_g[2]), angle


def test_error_parts_and_summary_match_numpy():
    n, p, stages = 5, 40, 3
    pts = RNG.normal(scale=0.05, size=(n, p, 3))
    sym = np.array([False, True, False, True, False])
    R_g = Rotation.random(n, random_state=1).as_matrix()
    t_g = np.column_stack([RNG.uniform(-0.1, 0.1, (n, 2)), RNG.uniform(0.5, 1.0, n)])
    R = np.stack([Rotation.from_rotvec(RNG.normal(scale=0.3, size=(n, 3))).as_matrix() @ R_g
                  for _ in range(stages)])  # fmt: skip
    t = t_g[None] + RNG.normal(scale=0.03, size=(stages, n, 3))
    got = pose_error_parts(*(np.float32(a) for a in (R, t, R_g, t_g, pts)), sym)
    want = np.array([[_numpy_parts(R[s, i], t[s, i], R_g[i], t_g[i], pts[i], sym[i])
                      for i in range(n)] for s in range(stages)])  # fmt: skip
    for k, name in enumerate(("dist", "lateral", "depth", "rot")):
        assert got[name].shape == (stages, n)
        atol = 2e-2 if name == "rot" else 2e-6  # degrees; metres
        np.testing.assert_allclose(np.asarray(got[name]), want[..., k], rtol=1e-4, atol=atol)

    diam = np.full(n, 0.2)
    s = summarize_errors({k: np.asarray(v) for k, v in got.items()}, diam)
    dist = want[..., 0]
    assert s["instances"] == n
    np.testing.assert_allclose(s["L_ref_m"], dist.mean(1), rtol=1e-5)
    np.testing.assert_allclose(s["ratio"], dist.mean(1)[1:] / dist.mean(1)[0], rtol=1e-5)
    np.testing.assert_allclose(s["add_s_acc"], 100 * (dist < 0.02).mean(1))
    np.testing.assert_allclose(s["lateral_pct"], 100 * want[..., 1].mean(1) / 0.2, rtol=1e-4)
    np.testing.assert_allclose(s["depth_pct"], 100 * want[..., 2].mean(1) / 0.2, rtol=1e-4)
    np.testing.assert_allclose(s["rot_deg"], want[..., 3].mean(1), atol=2e-2)


class _Scenes:
    """A dataset of (scene, image) ids whose samples are their own ids."""

    def __init__(self, ids):
        self.ids = ids

    def image_ids(self):
        return self.ids

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, i):
        return self.ids[i]


def test_first_scenes_keeps_the_first_scene_ids():
    ds = _Scenes([(3, 0), (3, 1), (5, 0), (8, 0), (8, 1), (9, 0)])
    two = first_scenes(ds, 2)
    assert [two[i] for i in range(len(two))] == [(3, 0), (3, 1), (5, 0)]
    assert first_scenes(ds, 0) is ds and first_scenes(ds, 4) is ds and first_scenes(ds, 7) is ds
    with pytest.raises(ValueError, match="num_scenes"):
        first_scenes(ds, -1)


def test_cached_splits_makes_once_then_reads_the_same_arrays(tmp_path):
    calls = []

    def make():
        calls.append(1)
        return {"a": np.arange(6).reshape(3, 2), "b": np.ones(3, bool)}, {"a": np.zeros((1, 2))}

    path = tmp_path / "sub" / "cut.npz"
    first = cached_splits(str(path), make)
    second = cached_splits(str(path), make)
    assert len(calls) == 1 and path.exists()
    for got, want in zip(second, first, strict=True):
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
    assert cached_splits(None, make)[0].keys() == first[0].keys() and len(calls) == 2


def test_cut_passes_keeps_the_valid_rows_of_every_batch_and_pass(tiny_dataset_root):
    from conftest import dataset_overrides

    from jaxpose.config import load_config
    from jaxpose.data.bop import BopDataset
    from jaxpose.objects import ObjectSet

    cfg = load_config("configs/tiny", dataset_overrides(tiny_dataset_root))
    ds = BopDataset(tiny_dataset_root, split="train")
    objects = ObjectSet.from_dataset(ds, num_points=20)
    keys = []

    def cut(batch, key):  # one row per slot: its object index, valid where the slot is
        keys.append(np.asarray(key))
        n = batch["obj_idx"].size
        return {"obj": batch["obj_idx"].reshape(n), "valid": batch["obj_valid"].reshape(n)}

    out = cut_passes(ds, cut, objects, cfg, passes=2, augment=False, seed=5)
    per_pass = sum(len(s.instances.obj_id) for s in (ds[i] for i in range(len(ds))))
    assert out.keys() == {"obj"} and len(out["obj"]) == 2 * per_pass
    # each batch its own key, PRNGKey(1000 * seed + k)
    assert len({k.tobytes() for k in keys}) == len(keys) == 2 * -(-len(ds) // 4)
    np.testing.assert_array_equal(keys[0], np.asarray(jax.random.PRNGKey(5000)))
    want = sorted(ds.obj_index(int(o)) for i in range(len(ds)) for o in ds[i].instances.obj_id)
    assert sorted(out["obj"].tolist()) == sorted(2 * want)


def test_time_cosine_is_optax_cosine_of_the_elapsed_fraction():
    """The factor at elapsed time p * budget is optax's cosine decay (to 1 % of the peak, the
    end of `make_optimizer`'s cosine) at step p * N of N; before 0 it is 1, after the budget
    1 %; a budget <= 0 is an error."""
    n, budget = 100, 90.0
    reference = optax.cosine_decay_schedule(1.0, n, alpha=0.01)
    for k in range(n + 1):
        np.testing.assert_allclose(time_cosine(budget * k / n, budget), reference(k), rtol=1e-5)
    assert time_cosine(-5.0, budget) == 1.0
    assert time_cosine(2 * budget, budget) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="budget_s"):
        time_cosine(1.0, 0.0)


def test_lr_factor_is_one_without_the_flag_and_the_cosine_over_the_minutes_with_it():
    off = argparse.Namespace(anneal_by_time=False, minutes=2.0)
    on = argparse.Namespace(anneal_by_time=True, minutes=2.0)
    for elapsed in (0.0, 30.0, 60.0, 120.0, 500.0):
        assert lr_factor(off, elapsed) == 1.0
        assert lr_factor(on, elapsed) == time_cosine(elapsed, 120.0)
    assert lr_factor(on, 60.0) == pytest.approx(0.505)  # half the budget: half-way to 1 %


def test_anneal_by_time_config_swaps_the_cosine_for_a_constant_rate():
    cfg = load_config("configs/tiny")
    assert cfg.train.schedule == "cosine"
    off, on = argparse.Namespace(anneal_by_time=False), argparse.Namespace(anneal_by_time=True)
    assert anneal_by_time_config(cfg, off) is cfg
    swapped = anneal_by_time_config(cfg, on)
    assert swapped.train.schedule == "constant"
    assert swapped.train.warmup_steps == cfg.train.warmup_steps  # the warm-up stays
    assert swapped.train.learning_rate == cfg.train.learning_rate
    with pytest.raises(ValueError, match="train.schedule='constant'"):
        anneal_by_time_config(swapped, on)  # no cosine to replace


def test_anneal_by_time_leaves_the_step_count_to_the_time_budget(tiny_dataset_root):
    """Without --steps, train.steps ends a run; under --anneal-by-time only the time (or an
    explicit --steps) does, so that the schedule and the run end together."""
    parser = argparse.ArgumentParser()
    add_learnability_args(parser, score_every=10)
    base = ["--score", "test", "--score-images", "2", *dataset_overrides(tiny_dataset_root),
            "data.num_workers=0", "train.steps=7"]  # fmt: skip
    for extra, expected in (([], 7), (["--anneal-by-time"], sys.maxsize),
                            (["--anneal-by-time", "--steps", "5"], 5)):  # fmt: skip
        args = parser.parse_intermixed_args([*base, *extra])
        cfg = anneal_by_time_config(load_config(args.config, args.overrides), args)
        setup = learnability_setup(cfg, args)
        assert setup.n_steps == expected, extra
        assert setup.meta["anneal_by_time"] == ("--anneal-by-time" in extra)
    assert total_steps(cfg, setup.steps_per_epoch) == 7
