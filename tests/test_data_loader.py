"""Loader: fixed shapes, targets, determinism across workers, epochs and resume."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.data import bop, objects, targets
from jaxpose.data.augment import Augmenter
from jaxpose.data.loader import Loader

H, W = 48, 64
K = np.array([[60.0, 0.0, 32.0], [0.0, 61.0, 24.0], [0.0, 0.0, 1.0]])
NUM_IMAGES = 10


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One scene of 10 images with 1 to 3 instances (object ids 2, 5, 8) and rectangle masks."""
    root = tmp_path_factory.mktemp("loader_ds")
    objects.write_models(root / "models")
    rng = np.random.default_rng(0)
    with bop.SceneWriter(root / "train", 0) as w:
        for im_id in range(NUM_IMAGES):
            n = 1 + im_id % 3
            ids = [2, 5, 8][:n]
            R = Rotation.random(n, random_state=im_id).as_matrix()
            t = np.column_stack([rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(0.5, 1.0, n)])
            full = np.zeros((n, H, W), bool)
            for g in range(n):
                full[g, 5 + 4 * g : 30 + 4 * g, 8 + 12 * g : 30 + 12 * g] = True
            visib = full.copy()
            for g in range(n - 1):
                visib[g] &= ~full[g + 1 :].any(0)
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            w.add(im_id, rgb, K, ids, R, t, full, visib)
    return bop.BopDataset(root, split="train", obj_ids=[2, 5, 8])


def _batches(loader, n):
    return [loader.next_batch() for _ in range(n)]


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batch_shapes_and_contents(dataset):
    loader = Loader(dataset, batch_size=4, num_classes=3, max_objects=2, seed=0, num_workers=0)
    assert len(loader) == 2
    b = loader.next_batch()
    B, O, S, C = 4, 2, 13, 3
    shapes = {
        "image": (B, H, W, 3), "K": (B, 3, 3), "K_416": (B, 3, 3), "obj_idx": (B, O),
        "R": (B, O, 3, 3), "t": (B, O, 3), "obj_valid": (B, O), "visib_fract": (B, O),
        "conf": (B, S, S, C), "offset": (B, S, S, C, 2), "t_z_m": (B, S, S, C),
        "quat": (B, S, S, C, 4), "cell_mask": (B, S, S, C), "scene_id": (B,), "im_id": (B,),
        "sample_index": (B,), "sample_valid": (B,),
    }  # fmt: skip
    assert {k: v.shape for k, v in b.items()} == shapes
    assert b["image"].dtype == np.float32 and 0 <= b["image"].min() and b["image"].max() <= 1
    assert b["obj_idx"].dtype == np.int32 and b["obj_valid"].dtype == bool
    for r in range(B):
        s = dataset[int(b["sample_index"][r])]
        assert (b["scene_id"][r], b["im_id"][r]) == (s.scene_id, s.im_id)
        np.testing.assert_array_equal(b["image"][r], s.rgb / np.float32(255))
        inst = s.instances
        keep = np.argsort(-inst.visib_fract, kind="stable")[:O]
        n = len(keep)
        np.testing.assert_array_equal(b["obj_valid"][r], np.arange(O) < n)
        classes = [dataset.obj_index(o) for o in inst.obj_id[keep]]
        np.testing.assert_array_equal(b["obj_idx"][r, :n], classes)
        assert np.all(b["obj_idx"][r, n:] == 0)
        np.testing.assert_array_equal(b["R"][r, :n], inst.R[keep])
        np.testing.assert_array_equal(b["t"][r, :n], inst.t[keep])
        np.testing.assert_allclose(b["K_416"][r], targets.resize_intrinsics(s.K, (H, W)))
        ref = targets.ppn_targets(b["obj_idx"][r], b["R"][r], b["t"][r], b["K_416"][r], C,
                                  valid=b["obj_valid"][r])  # fmt: skip
        for k, v in ref.items():
            np.testing.assert_array_equal(b[k][r], v, err_msg=k)
        assert b["cell_mask"][r].sum() == n


def test_epochs_are_permutations_and_padding(dataset):
    loader = Loader(dataset, batch_size=4, num_classes=3, max_objects=3, seed=1,
                    drop_last=False, num_workers=0)  # fmt: skip
    assert len(loader) == 3
    orders = []
    for _ in range(2):
        batches = list(loader)
        assert len(batches) == 3
        idx = np.concatenate([b["sample_index"][b["sample_valid"]] for b in batches])
        assert sorted(idx) == list(range(NUM_IMAGES))
        assert batches[-1]["sample_valid"].tolist() == [True, True, False, False]
        orders.append(idx)
    assert not np.array_equal(orders[0], orders[1])
    assert loader.state()["epoch"] == 2 and loader.state()["index"] == 0
    ordered = Loader(dataset, 5, 3, 3, seed=1, shuffle=False, num_workers=0)
    assert list(next(iter(ordered))["sample_index"]) == [0, 1, 2, 3, 4]


def test_deterministic_across_workers_and_resume(dataset):
    aug = Augmenter(occlusion_paste=True)
    kw = dict(batch_size=3, num_classes=3, max_objects=3, seed=7, augment=aug)
    ref = _batches(Loader(dataset, num_workers=0, **kw), 7)  # 3 batches per epoch: 2+ epochs
    threaded = Loader(dataset, num_workers=2, prefetch=3, **kw)
    for a, b in zip(ref, _batches(threaded, 7), strict=True):
        _assert_same(a, b)
    threaded.close()
    # Resume mid-epoch and exactly at an epoch boundary, from a fresh loader.
    for stop in (2, 3, 4):
        first = Loader(dataset, num_workers=2, **kw)
        _batches(first, stop)
        state = first.state()
        first.close()
        resumed = Loader(dataset, num_workers=2, **kw)
        resumed.restore(state)
        for a, b in zip(ref[stop:], _batches(resumed, 7 - stop), strict=True):
            _assert_same(a, b)
        resumed.close()
    # Another seed gives other batches (augmentation and order).
    other = Loader(dataset, num_workers=0, **{**kw, "seed": 8}).next_batch()
    assert not np.array_equal(other["image"], ref[0]["image"])
    # Restoring the same loader discards its prefetched batches.
    loader = Loader(dataset, num_workers=2, **kw)
    _batches(loader, 5)
    loader.restore({"epoch": 0, "index": 1, "seed": 7})
    _assert_same(loader.next_batch(), ref[1])
    loader.close()


def test_iter_yields_rest_of_epoch(dataset):
    loader = Loader(dataset, batch_size=3, num_classes=3, max_objects=1, seed=0, num_workers=1)
    loader.next_batch()
    assert len(list(loader)) == 2
    assert loader.state()["epoch"] == 1
    assert len(list(loader)) == 3
    loader.close()


def test_image_hw_and_errors(dataset):
    loader = Loader(dataset, 2, 3, 2, seed=0, num_workers=0, image_hw=(24, 32))
    b = loader.next_batch()
    assert b["image"].shape == (2, 24, 32, 3)
    np.testing.assert_allclose(b["K"][0], targets.resize_intrinsics(K, (H, W), (24, 32)))
    np.testing.assert_allclose(b["K_416"][0], targets.resize_intrinsics(K, (H, W)), rtol=1e-6)
    with pytest.raises(ValueError, match="num_classes=2 < the dataset's 3 objects"):
        Loader(dataset, 2, 2, 2, seed=0)
    with pytest.raises(ValueError, match="too few for one batch"):
        Loader(dataset, 11, 3, 2, seed=0)
    with pytest.raises(ValueError, match="loader state: seed=3"):
        loader.restore({"epoch": 0, "index": 0, "seed": 3})
    with pytest.raises(ValueError, match="index 9 outside"):
        loader.restore({"epoch": 0, "index": 9})
