"""BOP reader: round trip through SceneWriter, models_info units, presets, and bad input."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import TINY_HW, edit_json
from scipy.spatial.transform import Rotation

from jaxpose.data import bop, objects
from jaxpose.objects import ObjectSet

H, W = 48, 64


def _rect_mask(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def make_dataset(root, split="train"):
    """Two scenes: scene 0 with images 0 (objects 1 and 7) and 3 (object 2); scene 1 with one
    image (object 8). Masks are rectangles; returns what was written, keyed by (scene, im)."""
    objects.write_models(root / "models")
    rng = np.random.default_rng(0)
    written = {}
    layout = {0: {0: [1, 7], 3: [2]}, 1: {5: [8]}}
    for scene_id, images in layout.items():
        with bop.SceneWriter(root / split, scene_id) as w:
            for im_id, obj_ids in images.items():
                n = len(obj_ids)
                R = Rotation.random(n, random_state=int(rng.integers(1000))).as_matrix()
                t = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0.4, 1.0, n)])
                full = np.stack([_rect_mask(5 + 10 * g, 5, 30 + 10 * g, 40) for g in range(n)])
                visib = full.copy()
                if n > 1:
                    visib[0] &= ~full[1]
                rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                depth = np.where(full.any(0), 0.5, 0.0)
                w.add(im_id, rgb, bop.LINEMOD_K, obj_ids, R, t, full, visib, depth)
                written[(scene_id, im_id)] = dict(rgb=rgb, R=R, t=t, obj_ids=obj_ids, full=full,
                                                  visib=visib)  # fmt: skip
    return written


@pytest.fixture
def dataset_dir(tmp_path):
    written = make_dataset(tmp_path)
    return tmp_path, written


def test_round_trip_poses_intrinsics_masks(dataset_dir):
    root, written = dataset_dir
    ds = bop.BopDataset(root, split="train")
    assert len(ds) == 3
    assert ds.image_ids() == [(0, 0), (0, 3), (1, 5)]
    assert ds.obj_ids == tuple(range(1, 9))
    for i, key in enumerate(ds.image_ids()):
        s, w = ds[i], written[key]
        assert (s.scene_id, s.im_id) == key
        np.testing.assert_array_equal(s.rgb, w["rgb"])
        assert s.K.dtype == np.float32
        np.testing.assert_allclose(s.K, bop.LINEMOD_K, rtol=1e-7)
        inst = s.instances
        np.testing.assert_array_equal(inst.obj_id, w["obj_ids"])
        np.testing.assert_allclose(inst.R, w["R"], atol=1e-7)
        np.testing.assert_allclose(inst.t, w["t"], atol=1e-7)  # metres, from mm in the file
        np.testing.assert_array_equal(inst.mask_visib, w["visib"])
        expect_fract = w["visib"].sum((1, 2)) / w["full"].sum((1, 2))
        np.testing.assert_allclose(inst.visib_fract, expect_fract, rtol=1e-6)
        for g in range(len(inst)):
            ys, xs = np.nonzero(w["visib"][g])
            box = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            np.testing.assert_array_equal(inst.bbox_visib[g], box)
    # The file itself holds millimetres and row-wise rotations (BOP format).
    gt = json.loads((root / "train/000000/scene_gt.json").read_text())
    w = written[(0, 0)]
    np.testing.assert_allclose(gt["0"][1]["cam_t_m2c"], w["t"][1] * 1000, rtol=1e-9)
    np.testing.assert_allclose(np.reshape(gt["0"][1]["cam_R_m2c"], (3, 3)), w["R"][1], atol=1e-7)
    info = json.loads((root / "train/000000/scene_gt_info.json").read_text())
    assert info["0"][0]["px_count_all"] == w["full"][0].sum()
    assert info["0"][0]["bbox_obj"] == [5, 5, 25, 35]


def test_canonical_pose_is_what_the_reader_returns(dataset_dir):
    root, written = dataset_dir
    s = bop.BopDataset(root, split="train")[0]
    w = written[(0, 0)]
    R_c, t_c = bop.canonical_pose(w["R"][0], w["t"][0])
    np.testing.assert_array_equal(s.instances.R[0], R_c)
    np.testing.assert_array_equal(s.instances.t[0], t_c)


def test_models_info_in_metres_and_symmetries(dataset_dir):
    root, _ = dataset_dir
    ds = bop.BopDataset(root, split="train")
    raw = json.loads((root / "models/models_info.json").read_text())
    for obj in ds.objects:
        r = raw[str(obj.obj_id)]
        assert obj.diameter_m == pytest.approx(r["diameter"] / 1000)
        np.testing.assert_allclose(obj.bbox_min_m, [r["min_x"] / 1e3, r["min_y"] / 1e3,
                                                    r["min_z"] / 1e3], rtol=1e-6)  # fmt: skip
        np.testing.assert_allclose(obj.bbox_size_m, [r["size_x"] / 1e3, r["size_y"] / 1e3,
                                                     r["size_z"] / 1e3], rtol=1e-6)  # fmt: skip
    by_name = {o.obj_id: o for o in ds.objects}
    assert [o for o in by_name if by_name[o].symmetric] == [7, 8]
    box = by_name[8]
    assert box.symmetries_discrete.shape == (1, 4, 4)
    np.testing.assert_allclose(box.symmetries_discrete[0], np.diag([-1, -1, 1, 1]))
    bowl = by_name[7]
    assert len(bowl.symmetries_continuous) == 1
    np.testing.assert_allclose(bowl.symmetries_continuous[0][0], [0, 0, 1])
    # Discrete symmetry translations are converted to metres.
    raw["8"]["symmetries_discrete"] = [[-1, 0, 0, 10, 0, -1, 0, 20, 0, 0, 1, 30, 0, 0, 0, 1]]
    (root / "models/models_info.json").write_text(json.dumps(raw))
    info = bop.load_models_info(root / "models/models_info.json")
    np.testing.assert_allclose(info[8].symmetries_discrete[0][:3, 3], [0.01, 0.02, 0.03])
    assert ds.model_path(3).name == "obj_000003.ply"


def test_obj_ids_preset_and_targets_select(dataset_dir):
    root, _ = dataset_dir
    ds = bop.BopDataset(root, split="train", obj_ids=[7, 2])
    assert ds.image_ids() == [(0, 0), (0, 3)]
    assert list(ds[0].instances.obj_id) == [7]
    assert list(ds[0].instances.gt_idx) == [1]  # mask file index is the scene_gt position
    assert ds.obj_index(2) == 1
    ds = bop.BopDataset(root, split="train", min_visib_fract=0.5)
    assert list(ds[0].instances.gt_idx) == [1]  # instance 0 of image 0 is 40 % visible
    ds = bop.BopDataset(root, split="train", preset="synthetic")
    assert [o.name for o in ds.objects][:3] == ["lblock", "mug", "drill"]
    targets = [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1},
               {"scene_id": 1, "im_id": 5, "obj_id": 8, "inst_count": 1}]  # fmt: skip
    (root / "targets.json").write_text(json.dumps(targets))
    ds = bop.BopDataset(root, split="train", targets_file="targets.json")
    assert ds.image_ids() == [(0, 0), (1, 5)]
    assert list(ds[0].instances.obj_id) == [1]
    targets.append({"scene_id": 4, "im_id": 0, "obj_id": 1, "inst_count": 1})
    (root / "targets.json").write_text(json.dumps(targets))
    with pytest.raises(bop.BopFormatError, match="scene 4 image 0"):
        bop.BopDataset(root, split="train", targets_file="targets.json")


def test_presets_match_references():
    lm, lmo, ycbv = bop.PRESETS["lm"], bop.PRESETS["lmo"], bop.PRESETS["ycbv"]
    assert len(lm.obj_ids) == 13 and 3 not in lm.obj_ids and 7 not in lm.obj_ids
    assert lm.symmetric_ids == (10, 11) and lm.names[10] == "eggbox" and lm.names[11] == "glue"
    assert lmo.obj_ids == (1, 5, 6, 8, 9, 10, 11, 12)
    assert ycbv.obj_ids == tuple(range(1, 22))
    assert ycbv.symmetric_ids == (1, 13, 14, 16, 18, 19, 20, 21)
    assert ycbv.names[21] == "061_foam_brick"


def test_lazy_listing_and_missing_image(dataset_dir):
    root, _ = dataset_dir
    (root / "train/000000/rgb/000000.png").unlink()
    (root / "train/000001/scene_camera.json").unlink()
    ds = bop.BopDataset(root, split="train")  # lists without images or cameras
    assert len(ds) == 3
    with pytest.raises(FileNotFoundError, match=r"000000\.png.*scene 0 image 0"):
        ds[0]
    with pytest.raises(FileNotFoundError, match=r"scene_camera\.json.*scene 1"):
        ds[2]
    assert ds[1].im_id == 3  # the other image of scene 0 is unaffected


def test_missing_json_files(dataset_dir):
    root, _ = dataset_dir
    (root / "train/000000/scene_gt_info.json").unlink()
    ds = bop.BopDataset(root, split="train")
    with pytest.raises(FileNotFoundError, match=r"scene_gt_info\.json.*scene 0"):
        ds[0]
    (root / "train/000001/scene_gt.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"000001.scene_gt\.json.*scene 1"):
        bop.BopDataset(root, split="train")
    (root / "models/models_info.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"models_info\.json"):
        bop.BopDataset(root, split="train")


def test_missing_mask(dataset_dir):
    root, _ = dataset_dir
    (root / "train/000000/mask_visib/000000_000001.png").unlink()
    ds = bop.BopDataset(root, split="train")
    with pytest.raises(FileNotFoundError, match=r"000000_000001\.png.*scene 0 image 0"):
        ds[0]
    assert bop.BopDataset(root, split="train", load_masks=False)[0].instances.mask_visib is None


@pytest.mark.parametrize(
    "cam_K, pattern",
    [
        ([572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0], "expected 9 numbers, got 8"),
        ("572.4 0 325.3", "expected 9 numbers"),
        ([572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, "x"], "expected 9 numbers"),
        ([-5, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "not an intrinsics matrix"),
        ([572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, float("nan")], "non-finite"),
    ],
)
def test_malformed_cam_K(dataset_dir, cam_K, pattern):
    root, _ = dataset_dir
    path = root / "train/000000/scene_camera.json"
    cam = json.loads(path.read_text())
    cam["3"]["cam_K"] = cam_K
    path.write_text(json.dumps(cam))
    ds = bop.BopDataset(root, split="train")
    ds[0]  # image 0 is fine
    with pytest.raises(bop.BopFormatError, match=f"scene 0 image 3 cam_K: {pattern}"):
        ds[1]


def test_unknown_object_id(dataset_dir):
    root, _ = dataset_dir
    path = root / "train/000001/scene_gt.json"
    gt = json.loads(path.read_text())
    gt["5"][0]["obj_id"] = 99
    path.write_text(json.dumps(gt))
    with pytest.raises(bop.BopFormatError, match="scene 1 image 5 instance 0: unknown obj_id 99"):
        bop.BopDataset(root, split="train")
    gt["5"][0]["obj_id"] = 8
    path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match="obj_ids: object 42 is not in .*models_info.json"):
        bop.BopDataset(root, split="train", obj_ids=[1, 42])
    ds = bop.BopDataset(root, split="train", obj_ids=[1])
    with pytest.raises(ValueError, match="obj_id 42 is not in"):
        ds.model_path(42)
    with pytest.raises(ValueError, match="obj_id 3 is not one of"):
        ds.obj_index(3)


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (lambda e: e.pop("cam_R_m2c"), "image 5 instance 0: missing key 'cam_R_m2c'"),
        (lambda e: e.update(cam_t_m2c=[1, 2]), "image 5 instance 0 cam_t_m2c: expected 3 numbers"),
        (lambda e: e.update(obj_id="8"), "image 5 instance 0: obj_id must be an integer"),
    ],
)
def test_malformed_scene_gt(dataset_dir, mutate, pattern):
    root, _ = dataset_dir
    path = root / "train/000001/scene_gt.json"
    gt = json.loads(path.read_text())
    mutate(gt["5"][0])
    path.write_text(json.dumps(gt))
    with pytest.raises(bop.BopFormatError, match=f"scene 1 {pattern}"):
        bop.BopDataset(root, split="train")


def test_invalid_json_and_missing_info_key(dataset_dir):
    root, _ = dataset_dir
    (root / "train/000001/scene_gt.json").write_text("{not json")
    with pytest.raises(bop.BopFormatError, match=r"000001.scene_gt\.json: not valid JSON"):
        bop.BopDataset(root, split="train")
    shutil.rmtree(root / "train/000001")
    path = root / "train/000000/scene_gt_info.json"
    info = json.loads(path.read_text())
    del info["3"][0]["visib_fract"]
    path.write_text(json.dumps(info))
    ds = bop.BopDataset(root, split="train")
    with pytest.raises(bop.BopFormatError, match="image 3 instance 0: missing key 'visib_fract'"):
        ds[1]


def test_paths_stay_inside_root(dataset_dir):
    root, _ = dataset_dir
    with pytest.raises(bop.BopFormatError, match="leaves the dataset root"):
        bop.BopDataset(root, split="../train")
    with pytest.raises(bop.BopFormatError, match="leaves the dataset root"):
        bop.BopDataset(root, split="train", targets_file="models/../../t.json")
    with pytest.raises(bop.BopFormatError, match="not absolute"):
        bop.BopDataset(root, split=str(root / "train"))
    with pytest.raises(FileNotFoundError, match="split folder"):
        bop.BopDataset(root, split="train_pbr")


def _smooth_noisy_bgr(h=H, w=W, seed=0):
    yy, xx = np.mgrid[:h, :w]
    noise = np.random.default_rng(seed).normal(0, 8, (h, w, 3))
    return np.clip(np.stack([4 * xx, 5 * yy, 2 * (xx + yy)], -1) + noise, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("ext", ["jpg", "png"])
def test_truncated_rgb_is_an_error_naming_the_file(dataset_dir, ext):
    """A file cut to 60 % of its bytes: OpenCV's imread returns the decoded part of a JPEG (the
    rest grey, a warning on stderr only); the reader refuses it, and a whole file still reads."""
    root, _ = dataset_dir
    rgb_dir = root / "train/000000/rgb"
    (rgb_dir / "000000.png").unlink()
    path = rgb_dir / f"000000.{ext}"
    bgr = _smooth_noisy_bgr()
    assert cv2.imwrite(str(path), bgr)
    whole = path.read_bytes()
    ds = bop.BopDataset(root, split="train")
    np.testing.assert_array_equal(ds[0].rgb, cv2.imread(str(path))[..., ::-1])  # as OpenCV
    if ext == "png":
        np.testing.assert_array_equal(ds[0].rgb, bgr[..., ::-1])
    path.write_bytes(whole[: int(0.6 * len(whole))])
    with pytest.raises(bop.BopFormatError, match=rf"000000\.{ext}: truncated.*scene 0 image 0"):
        ds[0]
    path.write_bytes(b"")  # OpenCV's imdecode raises its own error on an empty buffer
    with pytest.raises(bop.BopFormatError, match=rf"000000\.{ext}: empty file, cannot decode"):
        ds[0]
    assert ds[1].im_id == 3  # other images are unaffected


def test_truncated_or_damaged_mask_is_an_error(dataset_dir):
    root, _ = dataset_dir
    path = root / "train/000000/mask_visib/000000_000001.png"
    whole = path.read_bytes()
    path.write_bytes(whole[: int(0.6 * len(whole))])
    ds = bop.BopDataset(root, split="train")
    with pytest.raises(bop.BopFormatError, match=r"000000_000001\.png: truncated"):
        ds[0]
    flipped = bytearray(whole)
    flipped[len(whole) // 2] ^= 0x10  # inside IDAT: only the chunk's CRC notices
    path.write_bytes(bytes(flipped))
    with pytest.raises(bop.BopFormatError, match=r"000000_000001\.png: corrupt: CRC mismatch"):
        ds[0]
    assert bop.BopDataset(root, split="train", load_masks=False)[0].rgb.shape == (H, W, 3)


@pytest.mark.parametrize(
    "params",
    [
        [cv2.IMWRITE_JPEG_QUALITY, 95],
        [cv2.IMWRITE_JPEG_PROGRESSIVE, 1],  # several scans with tables between them
        [cv2.IMWRITE_JPEG_RST_INTERVAL, 2],  # restart markers inside the compressed data
    ],
)
def test_jpeg_check_rejects_every_cut_and_accepts_whole_files(params):
    data = cv2.imencode(".jpg", _smooth_noisy_bgr(), params)[1].tobytes()
    assert bop._jpeg_problem(data) is None
    assert bop._jpeg_problem(data + b"\0\0 bytes after EOI") is None  # as some cameras write
    assert all(bop._jpeg_problem(data[:n]) for n in range(2, len(data)))


def test_jpeg_check_is_not_fooled_by_a_thumbnail_eoi():
    """A cut file that still holds an EXIF thumbnail (a whole JPEG inside APP1, ending in its
    own 0xFFD9) is truncated: the walk skips the APP1 segment by its length."""
    image = pytest.importorskip("PIL.Image")
    import io

    thumb = cv2.imencode(".jpg", _smooth_noisy_bgr(8, 8))[1].tobytes()
    exif = image.Exif()
    exif[0x010E] = "cut"
    buf = io.BytesIO()
    image.fromarray(_smooth_noisy_bgr()).save(buf, "JPEG", exif=exif.tobytes() + thumb)
    data = buf.getvalue()
    sos = data.index(b"\xff\xda")
    assert thumb[-2:] == b"\xff\xd9" and data.find(thumb) < sos  # the thumbnail's EOI, early
    assert bop._jpeg_problem(data) is None
    assert all(bop._jpeg_problem(data[:n]) for n in range(2, len(data)))


def test_png_check_rejects_every_cut():
    for image in (_smooth_noisy_bgr(), (_smooth_noisy_bgr()[..., 0] > 99).astype(np.uint8)):
        data = cv2.imencode(".png", image)[1].tobytes()
        assert bop._png_problem(data) is None
        assert all(bop._png_problem(data[:n]) for n in range(8, len(data)))


# ----------------------------------------------------------------------------- damaged


@pytest.fixture
def ds_copy(tiny_dataset_root, tmp_path):
    """A copy of the tiny BOP dataset to damage."""
    return Path(shutil.copytree(tiny_dataset_root, tmp_path / "ds"))


def _test_split(root, **kw):
    return bop.BopDataset(root, split="test", preset="synthetic", **kw)


@pytest.mark.parametrize(
    "damage, error, match",
    [
        (lambda p: p.unlink(), FileNotFoundError, r"missing model .*obj_000003\.ply for obj_id 3"),
        (lambda p: p.write_bytes(b""), ValueError, r"obj_000003\.ply: mesh file is empty"),
        (lambda p: p.write_text("ply\ngarbage"), ValueError, r"obj_000003\.ply: could not read"),
    ],
)
def test_dataset_with_broken_model_names_it(ds_copy, damage, error, match):
    damage(ds_copy / "models" / "obj_000003.ply")
    ds = _test_split(ds_copy)
    with pytest.raises(error, match=match):
        ObjectSet.from_dataset(ds, num_points=10)


SCENE = Path("test") / "000000"


TARGETS = Path("test_targets_bop19.json")


MODELS_INFO = Path("models") / "models_info.json"


@pytest.mark.parametrize(
    "rel, on_read",
    [
        (SCENE / "scene_camera.json", True),  # read on first use of the scene
        (SCENE / "scene_gt.json", False),
        (SCENE / "scene_gt_info.json", True),
        (MODELS_INFO, False),
        (TARGETS, False),
    ],
)
def test_bop_missing_json_file(ds_copy, rel, on_read):
    (ds_copy / rel).unlink()
    pattern = f"missing BOP file .*{rel.as_posix()}"
    with pytest.raises(FileNotFoundError, match=pattern):
        ds = _test_split(ds_copy, targets_file="test_targets_bop19.json")
        if on_read:
            ds[0]


@pytest.mark.parametrize(
    "rel",
    [SCENE / "scene_camera.json", SCENE / "scene_gt.json", SCENE / "scene_gt_info.json",
     MODELS_INFO, TARGETS],
)  # fmt: skip
def test_bop_truncated_json_file(ds_copy, rel):
    path = ds_copy / rel
    path.write_text(path.read_text()[:40])
    with pytest.raises(bop.BopFormatError, match=f"{rel.as_posix()}: not valid JSON"):
        _test_split(ds_copy, targets_file="test_targets_bop19.json")[0]


def test_bop_missing_or_unreadable_image_and_mask(ds_copy):
    rgb = ds_copy / SCENE / "rgb"
    (rgb / "000001.jpg").unlink()
    (rgb / "000002.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (ds_copy / SCENE / "mask_visib" / "000003_000000.png").unlink()
    ds = _test_split(ds_copy)
    ids = ds.image_ids()
    with pytest.raises(FileNotFoundError, match=r"000001\.png \(or \.jpg\) \(scene 0 image 1\)"):
        ds[ids.index((0, 1))]
    bad = r"000002\.jpg: corrupt.*, cannot decode image \(scene 0 image 2\)"
    with pytest.raises(bop.BopFormatError, match=bad):
        ds[ids.index((0, 2))]
    with pytest.raises(FileNotFoundError, match=r"000003_000000\.png \(scene 0 image 3\)"):
        ds[ids.index((0, 3))]
    assert ds[ids.index((0, 0))].rgb.shape == (*TINY_HW, 3)  # the other images still read


def _del(*keys):
    def fn(d):
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]

    return fn


@pytest.mark.parametrize(
    "rel, edit, match",
    [
        (SCENE / "scene_camera.json", _del("1", "cam_K"), "image 1: missing key 'cam_K'"),
        (SCENE / "scene_camera.json", _del("1"), "image 1: no camera record"),
        (SCENE / "scene_gt.json", _del("1", 0, "cam_t_m2c"), "instance 0: missing key 'cam_t_m2c'"),
        (SCENE / "scene_gt.json", _del("1", 0, "obj_id"), "instance 0: missing key 'obj_id'"),
        (SCENE / "scene_gt_info.json", _del("1", 0, "visib_fract"), "missing key 'visib_fract'"),
        (SCENE / "scene_gt_info.json", _del("1"), "no list for image 1"),
        (MODELS_INFO, _del("3", "diameter"), "object 3: missing key 'diameter'"),
        (MODELS_INFO, _del("3", "size_y"), "object 3: missing key 'size_y'"),
        (TARGETS, _del(0, "im_id"), "entry 0: missing key 'im_id'"),
        (TARGETS, _del(0, "scene_id"), "entry 0: missing key 'scene_id'"),
    ],
)
def test_bop_missing_key_names_file_and_key(ds_copy, rel, edit, match):
    edit_json(ds_copy / rel, edit)
    with pytest.raises(bop.BopFormatError, match=f"{rel.as_posix()}.*{match}"):
        ds = _test_split(ds_copy, targets_file="test_targets_bop19.json")
        ds[ds.image_ids().index((0, 1))]


@pytest.mark.parametrize(
    "cam_K, match",
    [
        ([114.5, 0, 64.6, 0, 114.7, 48.0, 0, 0], "expected 9 numbers, got 8"),
        ([114.5, 0, 64.6, 0, 114.7, 48.0, 0, 0, 1, 0], "expected 9 numbers, got 10"),
        (["114.5"] * 9, "expected 9 numbers"),
        ("114.5 0 64.6 0 114.7 48 0 0 1", "expected 9 numbers"),
        (None, "expected 9 numbers"),
        ([114.5, 0, 64.6, 0, float("nan"), 48.0, 0, 0, 1], "non-finite value"),
        ([114.5, 0, 64.6, 0, 114.7, float("inf"), 0, 0, 1], "non-finite value"),
        ([0, 0, 64.6, 0, 114.7, 48.0, 0, 0, 1], "not an intrinsics matrix"),
    ],
)
def test_bop_malformed_cam_K(ds_copy, cam_K, match):
    def edit(cam):
        cam["1"]["cam_K"] = cam_K

    edit_json(ds_copy / SCENE / "scene_camera.json", edit)
    ds = _test_split(ds_copy)
    ids = ds.image_ids()
    with pytest.raises(bop.BopFormatError, match=f"camera.json scene 0 image 1 cam_K: {match}"):
        ds[ids.index((0, 1))]
    ds[ids.index((0, 0))]  # the other records are fine


@pytest.mark.parametrize(
    "rel, edit, match",
    [
        (TARGETS, lambda t: t[0].update(im_id="0"), "im_id must be an integer, got '0'"),
        (TARGETS, lambda t: t[0].update(obj_id=None), "obj_id must be an integer, got None"),
        (TARGETS, lambda t: {"0": t}, "expected a list of targets"),
        (SCENE / "scene_gt.json", lambda g: g.update({"../1": []}), "image ids must be integers"),
        (SCENE / "scene_gt.json", lambda g: g["1"][0].update(obj_id=99), "unknown obj_id 99"),
        (SCENE / "scene_gt.json", lambda g: g["1"][0].update(cam_R_m2c=[1] * 8), "expected 9 num"),
    ],
)  # fmt: skip
def test_bop_malformed_values(ds_copy, rel, edit, match):
    edit_json(ds_copy / rel, edit)
    with pytest.raises(bop.BopFormatError, match=f"{rel.as_posix()}.*{match}"):
        _test_split(ds_copy, targets_file="test_targets_bop19.json")


def test_bop_missing_folders_and_unknown_names(ds_copy, tmp_path):
    with pytest.raises(FileNotFoundError, match="BOP dataset root .*nowhere is not a folder"):
        bop.BopDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"split folder .*test_pbr does not exist.*'test'"):
        bop.BopDataset(ds_copy, split="test_pbr")
    with pytest.raises(ValueError, match="preset: unknown 'linemod'"):
        bop.BopDataset(ds_copy, split="test", preset="linemod")
    with pytest.raises(ValueError, match="obj_ids: object 42 is not in .*models_info.json"):
        bop.BopDataset(ds_copy, split="test", obj_ids=[1, 42])


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(split="../test"), "split: '../test' leaves the dataset root"),
        (dict(split="test/../../ds/test"), "split: .* leaves the dataset root"),
        (dict(split="/etc"), "split: '/etc' must be a path inside"),
        (dict(targets_file="../test_targets_bop19.json"), "targets_file: .* leaves the dataset"),
        (dict(targets_file="/etc/passwd"), "targets_file: '/etc/passwd' must be a path inside"),
        (dict(models_dir="../models"), "models_dir: '../models' leaves the dataset root"),
    ],
)
def test_dataset_paths_stay_inside_the_root(ds_copy, kw, match):
    with pytest.raises(bop.BopFormatError, match=match):
        bop.BopDataset(ds_copy, **{"split": "test", "preset": "synthetic", **kw})


def test_bop_reads_only_files_inside_the_root(ds_copy, monkeypatch):
    """Every file a dataset opens (JSON, images, masks, models) lies inside its root, also when
    the JSON holds hostile keys: image ids are integers, file names are built from them."""
    opened = []
    for name in ("_read_json", "_read_image"):
        original = getattr(bop, name)

        def spy(path, *args, _original=original, **kw):
            opened.append(Path(path))
            return _original(path, *args, **kw)

        monkeypatch.setattr(bop, name, spy)

    def hostile(cam):  # keys that are not image ids are ignored, never used as paths
        cam["../../../etc/passwd"] = {"cam_K": [1] * 9}

    edit_json(ds_copy / SCENE / "scene_camera.json", hostile)
    for split, targets in (("train", None), ("test", "test_targets_bop19.json")):
        ds = bop.BopDataset(ds_copy, split=split, preset="synthetic", targets_file=targets)
        for i in range(len(ds)):
            ds[i]
        opened += [ds.model_path(o) for o in ds.obj_ids]
    root = ds_copy.resolve()
    assert len(opened) > 20
    outside = [p for p in opened if not p.resolve().is_relative_to(root)]
    assert not outside, outside
