"""Bad input at every entry point (DESIGN.md, "Errors and bad input"): what users get wrong, and
the error naming the file, argument or key; under jit, finite outputs and a validity mask.

Sections: meshes; BOP folders (missing files, keys, malformed cam_K, paths kept inside the root);
images and cameras (make_estimator, predict's CLI); configs (overrides, files, the train CLI);
checkpoints (missing, another config, corrupt, non-finite); workdirs; jit-safe pipeline pieces
(NaN / inf, zero quaternions, behind the camera, outside the image, no detection, huge MARN
updates); the renderer; pretrained importers; the synthetic-data CLI; a scan of the sources for
unsafe deserialisation. Broken datasets and run folders are damaged copies of the tiny ones.
"""

from __future__ import annotations

import ast
import errno
import json
import os
import re
import shutil
import warnings
from collections import namedtuple
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import TINY_HW
from test_evaluate import _random_like, make_tiny_run

from jaxpose import convert, decode, geometry, predict
from jaxpose.config import ConfigError, load_config
from jaxpose.data import bop, synthetic
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, bounded_update, make_estimator, refine, sanitize_pose
from renderers import load_mesh, render

REPO = Path(__file__).resolve().parent.parent
H, W = TINY_HW
# orbax's background threads may log "Event loop is closed" after a failed restore
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def _edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    out = fn(data)
    path.write_text(json.dumps(data if out is None else out))


def _cli_error(capsys, main, argv) -> str:
    """Run an argparse CLI that must fail; return its one-line `error:` message."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2, e.value.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert lines, err
    return err[err.index(lines[0]) :]


@pytest.fixture(scope="module")
def objects(tiny_dataset_root):
    return ObjectSet.from_dataset(bop.BopDataset(tiny_dataset_root, split="train"), num_points=50)


@pytest.fixture
def ds_copy(tiny_dataset_root, tmp_path):
    """A copy of the tiny BOP dataset to damage."""
    return Path(shutil.copytree(tiny_dataset_root, tmp_path / "ds"))


def _test_split(root, **kw):
    return bop.BopDataset(root, split="test", preset="synthetic", **kw)


# ----------------------------------------------------------------------------- meshes


def _write_bad_file(path: Path, kind: str) -> Path:
    """A file that is not what its name says: empty, text, garbage bytes behind a PNG magic,
    a PNG image, a point cloud, or a folder."""
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("hello, not a mesh or an image\n")
    elif kind == "garbage":
        path.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    elif kind == "png":
        cv2.imwrite(str(path.with_suffix(".png")), np.zeros((4, 4, 3), np.uint8))
        path.with_suffix(".png").rename(path)
    elif kind == "points":
        trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(path)
    elif kind == "folder":
        path.mkdir()
    return path


@pytest.mark.parametrize(
    "name, kind, match",
    [
        ("missing.ply", None, "mesh file not found: .*missing.ply"),
        ("empty.ply", "empty", "empty.ply: mesh file is empty"),
        ("text.ply", "text", "text.ply: could not read mesh"),
        ("image.ply", "png", "image.ply: could not read mesh"),
        ("points.ply", "points", "points.ply: file contains no triangle faces"),
        ("folder.ply", "folder", "folder.ply: is a folder"),
        ("mesh.xyz123", "text", "mesh.xyz123: could not read mesh"),
    ],
)
def test_mesh_file_errors_name_the_file(tmp_path, name, kind, match):
    path = tmp_path / name
    if kind is not None:
        _write_bad_file(path, kind)
    with pytest.raises((FileNotFoundError, ValueError), match=match):
        load_mesh(path)


def _box_ply(path: Path, size_m: float, scale: float) -> Path:
    trimesh.creation.box((size_m * scale,) * 3).export(path)
    return path


@pytest.mark.parametrize(
    "size_m, file_scale, units, match",
    [
        (0.1, 1000.0, "m", r"173.2 m across \(> 5.0 m\) with units='m'.*pass units='mm'"),
        (0.1, 1.0, "mm", r"0.0001732 m across \(< 0.005 m\) with units='mm'.*pass units='m'"),
    ],
)
def test_mesh_with_wrong_units_warns(tmp_path, size_m, file_scale, units, match):
    path = _box_ply(tmp_path / "box.ply", size_m, file_scale)
    with pytest.warns(UserWarning, match=match):
        load_mesh(path, units=units)
    right = "mm" if units == "m" else "m"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the right units: no warning
        mesh = load_mesh(path, units=right)
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), size_m, rtol=1e-5)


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


# ----------------------------------------------------------------------------- BOP folders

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
    assert ds[ids.index((0, 0))].rgb.shape == (H, W, 3)  # the other images still read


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
    _edit_json(ds_copy / rel, edit)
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

    _edit_json(ds_copy / SCENE / "scene_camera.json", edit)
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
    _edit_json(ds_copy / rel, edit)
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

    _edit_json(ds_copy / SCENE / "scene_camera.json", hostile)
    for split, targets in (("train", None), ("test", "test_targets_bop19.json")):
        ds = bop.BopDataset(ds_copy, split=split, preset="synthetic", targets_file=targets)
        for i in range(len(ds)):
            ds[i]
        opened += [ds.model_path(o) for o in ds.obj_ids]
    root = ds_copy.resolve()
    assert len(opened) > 20
    outside = [p for p in opened if not p.resolve().is_relative_to(root)]
    assert not outside, outside


# ----------------------------------------------------------------------------- images, cameras


@pytest.fixture(scope="module")
def estimate(objects):
    """make_estimator's function for 96 x 128 images (variables unused: shapes fail first)."""
    cfg = load_config("configs/tiny", ["loss.num_points=50"])
    K = np.array([[114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]], np.float32)
    return make_estimator(None, objects, {"K": K, "height": H, "width": W}, cfg)


@pytest.mark.parametrize(
    "images, match",
    [
        (np.zeros((H, W, 3), np.uint8), r"shape \(B, H, W, 3\) RGB, got \(96, 128, 3\)"),
        (np.zeros((2, H, W, 1), np.uint8), r"RGB, got \(2, 96, 128, 1\)"),
        (np.zeros((2, H, W, 4), np.uint8), r"RGB, got \(2, 96, 128, 4\)"),
        (np.zeros((2, 3, H, W), np.float32), r"RGB, got \(2, 3, 96, 128\)"),
        (np.zeros((2, H, W, 3), np.int32), "uint8 or float dtype, got int32"),
        (np.zeros((2, H, W, 3), np.uint16), "uint8 or float dtype, got uint16"),
        (np.zeros((2, H, W, 3), bool), "uint8 or float dtype, got bool"),
        (np.zeros((2, H, W, 3), np.complex64), "uint8 or float dtype, got complex64"),
        (np.zeros((2, 2 * H, 2 * W, 3), np.uint8), "expected 96 x 128 images .* got 192 x 256"),
        ([np.zeros((H, W, 3), np.uint8)], r"expected an array .* got list"),
    ],
)
def test_estimator_rejects_bad_images(estimate, images, match):
    with pytest.raises(ValueError, match=f"images: .*{match}"):
        estimate(images)


@pytest.mark.parametrize(
    "camera, match",
    [
        (np.eye(3)[:2], r"3 x 3 intrinsics matrix, got shape \(2, 3\)"),
        (np.full((3, 3), np.nan), "finite 3 x 3 intrinsics"),
        (np.arange(9.0), r"got shape \(9,\)"),
    ],
)
def test_estimator_rejects_bad_camera(objects, camera, match):
    cfg = load_config("configs/tiny")
    with pytest.raises(ValueError, match=f"camera: .*{match}"):
        make_estimator(None, objects, camera, cfg)


@pytest.mark.parametrize(
    "camera, match",
    [
        ({"height": H, "width": W}, "needs a 'K' entry"),
        (np.zeros((3, 3)), "not an intrinsics matrix"),
        ([[114.5, 0, 64.6], [0.5, 114.7, 48.0], [0, 0, 1]], "not an intrinsics matrix"),
        ({"K": np.eye(3), "height": H}, "both 'height' and 'width'"),
        ({"K": [["a"] * 3] * 3}, "not a numeric"),
    ],
)
def test_estimator_rejects_camera_without_intrinsics(objects, camera, match):
    with pytest.raises(ValueError, match=f"camera: .*{match}"):
        make_estimator(None, objects, camera, load_config("configs/tiny"))


@pytest.fixture
def photo(tiny_dataset_root, tmp_path):
    """A test image outside any BOP scene folder (so no camera is found next to it)."""
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), cv2.imread(str(tiny_dataset_root / SCENE / "rgb" / "000001.jpg")))
    return path


def _camera_file(tmp_path, content) -> Path:
    path = tmp_path / "cam_bad.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


GOOD_K = [[114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]]


@pytest.mark.parametrize(
    "image, camera, match",
    [
        (("missing.png", None), None, "image .*missing.png does not exist"),
        (("empty.png", "empty"), None, "cannot read image .*empty.png"),
        (("garbage.png", "garbage"), None, "cannot read image .*garbage.png"),
        (("text.jpg", "text"), None, "cannot read image .*text.jpg"),
        (("folder.png", "folder"), None, "image .*folder.png does not exist"),
        (None, None, "--camera is needed for .*photo.png"),
        (None, "missing", "camera file .*cam_missing.json does not exist"),
        (None, "{not json", "camera file .*cam_bad.json: not valid JSON"),
        (None, {"K": [1, 2, 3]}, r"cam_bad.json: malformed K, .*got shape \(3,\)"),
        (None, {"K": [["114.5", "a", "b"]] * 3}, "cam_bad.json: malformed K"),
        (None, {"K": [[float("nan")] * 3] * 3}, "cam_bad.json: malformed K: .*non-finite"),
        (None, {"K": [[-114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]]}, "malformed K.*fx, fy > 0"),
        (None, {"cam_K": [114.5, 0, 64.6, 0, 114.7, 48.0]}, "cam_bad.json: malformed K"),
        (None, {"f": 114.5}, "cam_bad.json: malformed K, expected a key 'K', 'cam_K'"),
        (None, {"K": GOOD_K, "height": "96", "width": 128}, "height and width must be positive"),
        (None, {"K": GOOD_K, "height": 480, "width": 640}, r"is \(96, 128\).*says \(480, 640\)"),
        (None, {"K": [[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]},
         r"principal point \(325.3, 242\) lies outside the 128 x 96 image"),
    ],
)  # fmt: skip
def test_predict_cli_bad_image_or_camera(tmp_path, photo, capsys, image, camera, match):
    """Input files are checked before any model loads (the run folder here is empty)."""
    image_path = photo if image is None else tmp_path / image[0]
    if image is not None and image[1] is not None:
        _write_bad_file(image_path, image[1])
    args = ["--checkpoint", str(tmp_path), "--image", str(image_path)]
    args += ["--out", str(tmp_path / "o.png")]
    if camera == "missing":
        args += ["--camera", str(tmp_path / "cam_missing.json")]
    elif camera is not None:
        args += ["--camera", str(_camera_file(tmp_path, camera))]
    elif image is not None:
        args += ["--camera", str(_camera_file(tmp_path, {"K": GOOD_K}))]
    err = _cli_error(capsys, predict.main, args)
    assert len(err.strip().splitlines()) == 1, err
    assert re.search(match, err), err


@pytest.mark.parametrize(
    "write",
    [
        lambda p, im: cv2.imwrite(str(p), cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)),  # grayscale
        lambda p, im: cv2.imwrite(str(p), cv2.cvtColor(im, cv2.COLOR_RGB2BGRA)),  # with alpha
        lambda p, im: cv2.imwrite(str(p), im.astype(np.uint16) * 257),  # 16 bit
    ],
    ids=["gray", "rgba", "16bit"],
)
def test_predict_reads_other_image_formats_as_rgb8(tmp_path, write):
    im = np.random.default_rng(0).integers(0, 255, (H, W, 3), np.uint8)
    write(tmp_path / "x.png", im)
    rgb = predict.read_image(tmp_path / "x.png")
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8


# ----------------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    "override, match",
    [
        ("train.stepz=3", r"unknown config key 'train.stepz' \(did you mean 'train.steps'\?"),
        ("steps=3", r"unknown config key 'steps' \(did you mean 'train.steps'\?"),
        ("trian.steps=3", r"unknown config key 'trian.steps' \(did you mean 'train.steps'"),
        ("train.steps.x=3", "unknown config key 'train.steps.x'"),
        ("train.steps=abc", "train.steps: expected an integer, got 'abc'"),
        ("train.steps=1.5", "train.steps: expected an integer, got '1.5'"),
        ("train.steps=", "train.steps: expected an integer, got ''"),
        ("train.learning_rate=fast", "train.learning_rate: expected a number, got 'fast'"),
        ("train.learning_rate=nan", "train.learning_rate: expected a number, got nan"),
        ("data.augment=maybe", "data.augment: expected a boolean, got 'maybe'"),
        ("model.dtype=float16", r"model.dtype: must be one of \('float32', 'bfloat16'\)"),
        ("model.variant=5", r"model.variant: must be one of \(1, 2, 3, 4\), got 5"),
        ("pipeline.crop_size=100", "pipeline.crop_size must be a multiple of 64, got 100"),
        ("train.batch_size=0", "train.batch_size must be >= 1"),
        ("model.marn_width=0", r"model.\*_width must be > 0"),
        ("model.marn_pose_width=-1", r"model.marn_pose_width: >= 0"),
        ("train.steps", "override 'train.steps' is not of the form section.field=value"),
        ("train=3", "train is a section, set one of its fields"),
    ],
)
def test_config_override_errors_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("configs/tiny", [override])


def test_config_fraction_override_is_accepted():
    assert load_config("configs/tiny", ["model.ppn_width=1/8"]).model.ppn_width == 0.125


@pytest.mark.parametrize(
    "source, match",
    [
        ("def get_config():\n    return override(Config(), **{'train.stepz': 3})\n",
         r"bad_cfg.py: unknown config key 'train.stepz' \(did you mean 'train.steps'"),
        ("def get_config():\n    return override(Config(), **{'train.steps': '3'})\n",
         r"bad_cfg.py: train.steps: expected int, got '3'"),
        ("def get_config(:\n", r"bad_cfg.py: cannot load the config \(SyntaxError"),
        ("import no_such_module_xyz\n", r"bad_cfg.py: cannot load the config \(ModuleNotFound"),
        ("x = 1\n", r"bad_cfg.py: defines no get_config\(\)"),
        ("def get_config():\n    return {'train': {}}\n", r"get_config\(\) must return jaxpose"),
    ],
)  # fmt: skip
def test_config_file_errors_name_the_file(tmp_path, source, match):
    path = tmp_path / "bad_cfg.py"
    path.write_text("from jaxpose.config import Config, override\n" + source)
    with pytest.raises(ConfigError, match=match):
        load_config(str(path))


def test_unknown_config_name():
    with pytest.raises(ConfigError, match=r"config 'configs/tiyn' not found \(looked for"):
        load_config("configs/tiyn")


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--config", "configs/tiny", "train.stepz=3"], "'train.stepz' (did you mean 'train.st"),
        (["--config", "configs/tiyn"], "config 'configs/tiyn' not found"),
        (["--config", "configs/tiny", "data.augment=2"], "data.augment: expected a boolean"),
    ],
)
def test_train_cli_config_errors(capsys, argv, needle):
    from jaxpose import train

    err = _cli_error(capsys, train.main, argv)
    assert needle in err, err


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (["data.dataset=lm", "data.root={tmp}/nowhere"], "nowhere"),
        (["train.init_from={tmp}/no_weights"], "no_weights"),
    ],
)
def test_train_cli_setup_errors_are_one_line(capsys, tmp_path, tiny_dataset_root, overrides,
                                             needle):  # fmt: skip
    """Bad data / pretrained-weight paths found while a run is set up: one line, no traceback."""
    from test_train import tiny_overrides

    from jaxpose import train

    extra = [o.format(tmp=tmp_path) for o in overrides]
    argv = ["--config", "configs/tiny", "--workdir", str(tmp_path / "run"),
            *tiny_overrides(tiny_dataset_root, 1), *extra]  # fmt: skip
    err = _cli_error(capsys, train.main, argv)
    assert needle in err and "Traceback" not in err, err


# ----------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def tiny_run(tiny_dataset_root):
    return make_tiny_run(str(tiny_dataset_root))


@pytest.fixture
def run_copy(tiny_run, tmp_path):
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


def test_checkpoint_folder_missing_or_incomplete(tmp_path, run_copy):
    from jaxpose.checkpoints import load_trained

    with pytest.raises(FileNotFoundError, match="checkpoint folder .*no_run does not exist"):
        load_trained(tmp_path / "no_run")
    with pytest.raises(FileNotFoundError, match="no checkpoint step 7 in .*run/checkpoints.*[2]"):
        load_trained(run_copy, step=7)
    shutil.rmtree(run_copy / "checkpoints")
    with pytest.raises(FileNotFoundError, match=r"run/checkpoints missing: .*run holds no"):
        load_trained(run_copy)
    assert not (run_copy / "checkpoints").exists()  # reading creates nothing
    (run_copy / "config.json").write_text('{"model": {"ppn_widht": 0.5}}')
    with pytest.raises(ValueError, match=r"config.json: not a valid .*'model.ppn_widht'"):
        load_trained(run_copy)
    (run_copy / "config.json").write_text('{"train": {"steps": "ten"}}')
    with pytest.raises(ValueError, match=r"config.json: .*train.steps: expected int, got 'ten'"):
        load_trained(run_copy)
    (run_copy / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json missing: .* not a jaxpose training"):
        load_trained(run_copy)


SHAPES = r"checkpoint \(.+\) float32, config \(.+\) float32"


@pytest.mark.parametrize("cli", ["predict", "evaluate"])
def test_cli_checkpoint_folder_that_does_not_exist(tmp_path, capsys, cli):
    from jaxpose import evaluate

    main = predict.main if cli == "predict" else evaluate.main
    argv = ["--checkpoint", str(tmp_path / "no_run")]
    argv += ["--sample", "0", "--out", str(tmp_path / "o.png")] if cli == "predict" else []
    err = _cli_error(capsys, main, argv)
    assert f"--checkpoint: folder {tmp_path / 'no_run'} does not exist" in err, err


@pytest.mark.parametrize(
    "field, value, path",
    [
        ("marn_width", 0.5, r"variables/marn/params/embedding/\S+/kernel: " + SHAPES),
        ("ppn_width", 0.125, r"variables/ppn/params/backbone/conv0/kernel: " + SHAPES),
        ("variant", 1, r"variables/marn/params/flownet/\S+: checkpoint \(.*\), not in the config"),
        ("d_em", 8, r"variables/marn/params/embedding/embed/kernel: checkpoint \(3, 3, 2, 32\) "
                    r"float32, config \(3, 3, 2, 8\) float32"),
    ],
)  # fmt: skip
def test_checkpoint_of_another_config_lists_the_paths(run_copy, field, value, path):
    from jaxpose.checkpoints import load_trained

    _edit_json(run_copy / "config.json", lambda c: c["model"].update({field: value}))
    with pytest.raises(ValueError, match="does not match the config") as e:
        load_trained(run_copy)
    msg = str(e.value)
    assert str(run_copy / "checkpoints" / "2") in msg
    assert re.search(path, msg), msg


def _state_files(run: Path) -> list[Path]:
    return sorted(p for p in (run / "checkpoints/2/state").rglob("*") if p.is_file())


def _truncate_data(run):
    for p in _state_files(run):
        if p.parent.name == "d":
            p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _garble_data(run):
    for p in _state_files(run):
        if p.parent.name == "d":
            b = np.frombuffer(p.read_bytes(), np.uint8).copy()
            b[len(b) // 4 : len(b) // 2] ^= 0x5A
            p.write_bytes(b.tobytes())


def _flip_one_byte(run):
    p = max((p for p in _state_files(run) if p.parent.name == "d"), key=lambda p: p.stat().st_size)
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x01
    p.write_bytes(bytes(b))


CORRUPTIONS = {
    "one flipped byte": _flip_one_byte,
    "truncated data files": _truncate_data,
    "garbled data files": _garble_data,
    "garbled _METADATA": lambda r: (r / "checkpoints/2/state/_METADATA").write_text("{garbage"),
    "truncated manifest": lambda r: (r / "checkpoints/2/state/manifest.ocdbt").write_bytes(b"x"),
    "zero-length files": lambda r: [p.write_bytes(b"") for p in _state_files(r)],
    "state folder removed": lambda r: shutil.rmtree(r / "checkpoints/2/state"),
    "garbled meta JSON": lambda r: (r / "checkpoints/2/meta/metadata").write_text("{bad"),
    "empty step folder": lambda r: [p.unlink() for p in (r / "checkpoints/2").rglob("*")
                                    if p.is_file()],
}  # fmt: skip


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupt_checkpoint_names_the_folder(run_copy, corruption):
    from jaxpose.checkpoints import load_trained

    CORRUPTIONS[corruption](run_copy)
    folder = run_copy / "checkpoints" / "2"
    with pytest.raises(RuntimeError, match="corrupt or incomplete files") as e:
        load_trained(run_copy)
    assert f"cannot restore checkpoint {folder}:" in str(e.value)
    assert "tensorstore_spec" not in str(e.value)  # the cause, not orbax's spec dump


def test_checkpoint_manifest_names_the_files_and_is_optional(tiny_run, run_copy, capsys):
    from jaxpose.checkpoints import CHECKSUMS, load_trained

    folder = run_copy / "checkpoints" / "2"
    manifest = json.loads((folder / CHECKSUMS).read_text())
    assert {f"state/{p.relative_to(folder / 'state').as_posix()}" for p in _state_files(run_copy)
            } <= set(manifest)  # fmt: skip
    _flip_one_byte(run_copy)
    match = r"sha256 check against .*: 1 of \d+ files: state/\S+/d/\S+ differs"
    with pytest.raises(RuntimeError, match=match):
        load_trained(run_copy)
    shutil.rmtree(folder)  # intact, without a manifest (older jaxpose, or killed before it)
    shutil.copytree(Path(tiny_run) / "checkpoints" / "2", folder)
    (folder / CHECKSUMS).unlink()
    load_trained(run_copy)
    assert (
        f"checkpoint {folder} has no {CHECKSUMS}; restoring it unverified"
        in capsys.readouterr().out
    )


def test_checkpoint_with_non_finite_values(run_copy):
    from jaxpose.checkpoints import (
        CheckpointIO,
        TrainState,
        load_trained,
        make_optimizer,
        params_of,
    )

    cfg, variables, _, _, _ = load_trained(run_copy)
    variables["ppn"]["params"]["backbone"]["conv0"]["kernel"] = np.full_like(
        variables["ppn"]["params"]["backbone"]["conv0"]["kernel"], np.nan
    )
    opt_state = make_optimizer(cfg, 1).init(params_of(variables))
    state = TrainState(variables=variables, opt_state=opt_state, step=np.asarray(3, np.int32))
    CheckpointIO(run_copy / "checkpoints", 3).save(3, state, {"loader": {}})
    match = r"checkpoints/3 holds non-finite values at: variables/ppn/params/backbone/conv0/kernel$"
    with pytest.raises(ValueError, match=match):
        load_trained(run_copy)


def test_evaluate_and_predict_cli_name_the_broken_checkpoint(run_copy, tmp_path, capsys):
    from jaxpose import evaluate

    _edit_json(run_copy / "config.json", lambda c: c["model"].update(variant=2))
    err = _cli_error(capsys, evaluate.main, ["--checkpoint", str(run_copy), "--no-progress"])
    assert f"--checkpoint {run_copy}" in err and "does not match the config" in err, err
    assert "variables/marn/params/attention" in err, err
    _edit_json(run_copy / "config.json", lambda c: c["model"].update(variant=4))
    _garble_data(run_copy)
    argv = ["--checkpoint", str(run_copy), "--sample", "0", "--out", str(tmp_path / "o.png")]
    err = _cli_error(capsys, predict.main, argv)
    assert f"cannot restore checkpoint {run_copy / 'checkpoints' / '2'}" in err, err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--split", "val"], r"split folder .*val does not exist \(folders: \["),
        (["--targets", "../t.json"], "targets_file: '../t.json' leaves the dataset root"),
        (["--targets", "nothere.json"], "missing BOP file .*nothere.json"),
        (["--dataset-root", "nowhere"], "--dataset-root nowhere is not a folder"),
        (["--step", "5"], r"no checkpoint step 5 in .*checkpoints \(steps: \[2\]\)"),
    ],
)
def test_evaluate_cli_bad_dataset_arguments(tiny_run, capsys, argv, match):
    from jaxpose import evaluate

    err = _cli_error(capsys, evaluate.main, ["--checkpoint", str(tiny_run), "--no-progress", *argv])
    assert f"--checkpoint {tiny_run}" in err
    assert re.search(match, err), err


# ----------------------------------------------------------------------------- workdirs


def test_workdir_that_is_a_file_fails_before_training(tmp_path):
    from jaxpose import train

    blocked = tmp_path / "run.txt"
    blocked.write_text("a file")
    data_root = tmp_path / "never_generated"
    with pytest.raises(SystemExit, match=r"workdir .*run.txt is a file, not a folder"):
        train.main(["--config", "configs/tiny", "--workdir", str(blocked),
                    f"data.root={data_root}"])  # fmt: skip
    assert not data_root.exists()  # failed before any data was generated
    with pytest.raises(SystemExit, match=r"workdir .*run.txt/sub is not writable"):
        train.check_workdir(blocked / "sub")


def test_unwritable_workdir(tmp_path, monkeypatch):
    from jaxpose import train

    def refuse(self, data):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "write_bytes", refuse)
    with pytest.raises(SystemExit, match=r"workdir .*ro_run is not writable: .*Permission denied"):
        train.check_workdir(tmp_path / "ro_run")


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores modes")
def test_read_only_workdir(tmp_path):
    from jaxpose import train

    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with pytest.raises(SystemExit, match=r"workdir .*ro/run is not writable"):
        train.check_workdir(ro / "run")


def test_full_disk_workdir(tmp_path, monkeypatch):
    from jaxpose import train

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(train.shutil, "disk_usage", lambda p: usage(2**40, 2**40, 10 * 2**20))
    with pytest.raises(SystemExit, match=r"workdir .*: only 10 MiB free, need >= 200 MiB"):
        train.check_workdir(tmp_path / "run")


# ----------------------------------------------------------------------------- under jit


def _all_finite(tree) -> bool:
    return all(
        bool(np.isfinite(np.asarray(x, np.float64)).all())
        for x in jax.tree.leaves(tree)
        if np.issubdtype(np.asarray(x).dtype, np.number)
    )


TINY_CFG = ["loss.num_points=50", "pipeline.max_detections=2", "pipeline.iterations=2"]


@pytest.fixture(scope="module")
def model(objects):
    cfg = load_config("configs/tiny", TINY_CFG)
    return PoseModel(cfg=cfg, num_classes=objects.num_classes)


@pytest.fixture(scope="module")
def random_variables(model):
    """Random variables of both nets without compiling `init` (MARN's update head random too,
    so refinement moves)."""
    return _random_like(jax.eval_shape(model.init, jax.random.key(0, impl="rbg")), 0)


@pytest.fixture(scope="module")
def scene(tiny_dataset_root):
    s = _test_split(tiny_dataset_root)[0]
    return jnp.asarray(s.rgb[None], jnp.float32) / 255.0, jnp.asarray(s.K[None])


def test_sanitize_pose_marks_and_replaces_bad_poses():
    eye = np.eye(3, dtype=np.float32)
    R = np.stack([eye, np.full((3, 3), np.nan), eye, eye, eye, np.full((3, 3), np.inf)])
    t = np.array(
        [[0, 0, 0.7], [0, 0, 0.7], [0, 0, -0.5], [0, 0, 0.01], [np.inf, 0, 1], [0, 0, 0.7]],
        np.float32,
    )
    R_out, t_out, ok = jax.jit(sanitize_pose, static_argnums=2)(R, t, 0.05)
    np.testing.assert_array_equal(ok, [True, False, False, False, False, False])
    assert _all_finite((R_out, t_out))
    np.testing.assert_array_equal(R_out[1:], np.broadcast_to(eye, (5, 3, 3)))
    np.testing.assert_array_equal(t_out[1:], np.broadcast_to([0, 0, 1.0], (5, 3)))
    np.testing.assert_array_equal(t_out[0], t[0])


def test_bounded_update_clamps_huge_and_non_finite_marn_outputs(model):
    p = model.cfg.pipeline
    n = 6
    R = jnp.broadcast_to(jnp.eye(3), (1, n, 3, 3))
    t = jnp.array([[[0, 0, 0.5]] * 5 + [[0, 0, 0.1]]], jnp.float32)
    K = jnp.broadcast_to(jnp.array([[114.5, 0, 64.6], [0, 114.7, 48.0], [0, 0, 1]]), (1, n, 3, 3))
    inf, nan = np.inf, np.nan
    out = {
        "dq": jnp.array([[[1e30, 1e30, 0, 0], [inf, 0, 0, 0], [0, 0, 0, 0], [nan, 1, 0, 0],
                          [1, 0, 0, 0], [1, 0, 0, 0]]]),
        "dc_px": jnp.array([[[1e9, -1e9], [inf, -inf], [nan, nan], [3, 4], [0, 0], [0, 0]]]),
        "dz": jnp.array([[-1e9, 1e9, nan, inf, -inf, -1e9]]),
    }  # fmt: skip
    R_new, t_new = jax.jit(lambda *a: bounded_update(*a, model.cfg))(R, t, out, K)
    assert _all_finite((R_new, t_new))
    c0, z0 = geometry.center_from_translation(t, K)
    c1, z1 = geometry.center_from_translation(t_new, K)
    assert float(jnp.abs(c1 - c0).max()) <= p.max_dc_px + 1e-3
    assert float(jnp.abs(z1 - z0).max()) <= p.max_dt_z_m + 1e-6
    assert float(z1.min()) >= p.min_t_z_m - 1e-6  # never behind the camera
    # clamped to +-max_dt_z_m and >= min_t_z_m; non-finite steps are no step
    np.testing.assert_allclose(z1[0], [0.25, 0.75, 0.5, 0.5, 0.5, p.min_t_z_m], atol=1e-6)
    np.testing.assert_allclose(c1[0, 1:3], c0[0, 1:3], atol=1e-4)  # +-inf, NaN shifts: none
    for k in (1, 2, 3):  # non-finite or zero dq: no rotation
        np.testing.assert_allclose(R_new[0, k], np.eye(3), atol=1e-6)


def test_zero_quaternion_gives_identity_with_finite_gradient():
    q = jnp.zeros(4)
    np.testing.assert_allclose(geometry.quat_to_rotmat(q), np.eye(3))
    grad = jax.jit(jax.grad(lambda q: jnp.sum(geometry.quat_to_rotmat(q) ** 2)))(q)
    assert _all_finite(grad)


def _ppn_outputs(c, conf=0.1, fill=None, t_z=0.8, quat_scale=1.0):
    s = 13
    out = {
        "quat": jnp.zeros((1, s, s, c, 4)).at[..., 0].set(quat_scale),
        "offset": jnp.full((1, s, s, c, 2), 0.5),
        "t_z_m": jnp.full((1, s, s, c), t_z),
        "conf": jnp.full((1, s, s, c), conf),
    }
    if fill is not None:
        out = {k: jnp.full_like(v, fill) for k, v in out.items()}
    return out


def _detect_and_refine(model, objects, variables):
    p = model.cfg.pipeline
    corners = objects.box_corners()

    @jax.jit
    def run(out, images, K):
        """estimate_poses after the PPN: decode, refine, valid = detected & refined."""
        K_416 = geometry.intrinsics_for_resize(K, (H, W), (416, 416))
        det = decode.decode(out, K_416, corners, max_detections=p.max_detections,
                            conf_threshold=p.conf_threshold, nms_iou=p.nms_iou)  # fmt: skip
        ref = refine(model, variables["marn"], objects, images, K, det.R, det.t,
                     det.class_idx, 1)  # fmt: skip
        return det, ref, det.valid.reshape(-1) & ref.valid

    return run


@pytest.mark.parametrize(
    "outputs",
    [
        dict(conf=0.1),  # nothing above the threshold
        dict(fill=np.nan),  # a net fed a NaN image
        dict(fill=0.0),  # zero quaternions, zero depth, zero confidence
        dict(conf=1.0, t_z=np.inf, quat_scale=1e30),  # saturated: depth head overflowed
    ],
    ids=["below-threshold", "nan", "zeros", "overflow"],
)
def test_no_detection_then_refinement_stays_finite(model, objects, random_variables, scene,
                                                   outputs):  # fmt: skip
    images, K = scene
    run = _detect_and_refine(model, objects, random_variables)
    det, ref, valid = run(_ppn_outputs(objects.num_classes, **outputs), images, K)
    assert not bool(valid.any())
    assert _all_finite((ref.R_iters, ref.t_iters, ref.attention, det.score, det.class_idx))
    if outputs.get("conf") == 0.1:
        assert not bool(det.valid.any())
        np.testing.assert_array_equal(det.score, 0.0)


def test_decode_invalid_slots_hold_finite_filler(objects):
    K_416 = jnp.array([[[400.0, 0, 207.5], [0, 400, 207.5], [0, 0, 1]]])
    out = _ppn_outputs(objects.num_classes, fill=np.nan)
    det = jax.jit(lambda o: decode.decode(o, K_416, objects.box_corners(), max_detections=2))(out)
    assert not bool(det.valid.any())
    assert _all_finite(det)  # as its docstring promises


@pytest.fixture(scope="module")
def refine_bad_poses(model, objects):
    """Jitted refinement of 6 poses of one image: good, behind the camera, NaN rotation, far
    outside the image, infinite depth, the rotation of a zero quaternion at a good place."""
    R0 = jnp.broadcast_to(jnp.eye(3), (1, 6, 3, 3))
    R0 = R0.at[0, 2].set(jnp.nan).at[0, 5].set(geometry.quat_to_rotmat(jnp.zeros(4)))
    t0 = jnp.array([[[0, 0, 0.7], [0, 0, -0.5], [0, 0, 0.7], [50, 0, 0.7], [0, 0, jnp.inf],
                     [0.02, 0, 0.7]]], jnp.float32)  # fmt: skip
    idx = jnp.array([[0, 1, 2, 3, 4, 5]], jnp.int32)
    run = jax.jit(lambda v, im, K: refine(model, v, objects, im, K, R0, t0, idx, 2))
    return run, np.array([True, False, False, False, False, True])


def test_refine_bad_poses_finite_and_masked(refine_bad_poses, random_variables, scene):
    run, expected = refine_bad_poses
    images, K = scene
    ref = run(random_variables["marn"], images, K)
    np.testing.assert_array_equal(ref.valid, expected)
    assert _all_finite((ref.R_iters, ref.t_iters, ref.attention))
    # non-finite and behind-camera inputs start from the finite placeholder pose
    np.testing.assert_array_equal(ref.t_iters[[1, 2, 4], 0], np.broadcast_to([0, 0, 1.0], (3, 3)))
    np.testing.assert_array_equal(ref.R_iters[[1, 2, 4], 0], np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_refine_nan_image_and_huge_marn_update(refine_bad_poses, random_variables, model, scene):
    run, expected = refine_bad_poses
    images, K = scene
    p = model.cfg.pipeline
    bad_images = images.at[:, : H // 2].set(jnp.nan).at[:, H // 2 :, :10].set(jnp.inf)
    ref = run(random_variables["marn"], bad_images, K)
    assert _all_finite((ref.R_iters, ref.t_iters, ref.attention))
    assert ref.valid.dtype == jnp.bool_ and not bool(ref.valid[~expected].any())

    huge = dict(random_variables["marn"])
    huge["params"] = {**huge["params"]}
    huge["params"]["pose_block"] = jax.tree.map(lambda x: x * 1e4, huge["params"]["pose_block"])
    ref = run(huge, images, K)
    assert _all_finite((ref.R_iters, ref.t_iters, ref.attention))
    dz = np.abs(np.diff(np.asarray(ref.t_iters[:, :, 2]), axis=1))
    assert dz[expected].max() <= p.max_dt_z_m + 1e-5
    assert float(np.asarray(ref.t_iters[:, :, 2]).min()) > 0
    np.testing.assert_allclose(np.linalg.det(np.asarray(ref.R_iters[expected])), 1.0, atol=1e-4)


def test_estimator_with_no_detection_and_nan_image(objects, random_variables, tiny_dataset_root):
    """The whole jitted estimator: nothing above the threshold and one NaN image."""
    cfg = load_config("configs/tiny", [*TINY_CFG, "pipeline.conf_threshold=1.01"])
    ds = _test_split(tiny_dataset_root)
    est = make_estimator(random_variables, objects, ds[0].K, cfg)
    images = np.stack([ds[0].rgb, ds[1].rgb]).astype(np.float32) / 255.0
    images[1] = np.nan
    poses = est(images)
    assert not bool(poses.valid.any())
    np.testing.assert_array_equal(poses.score, 0.0)
    assert _all_finite(poses)


# ----------------------------------------------------------------------------- renderer


def _render_args(b=2):
    R = jnp.broadcast_to(jnp.eye(3), (b, 3, 3))
    t = jnp.broadcast_to(jnp.array([0.0, 0, 0.6]), (b, 3))
    K = jnp.broadcast_to(jnp.array([[80.0, 0, 31.5], [0, 80, 31.5], [0, 0, 1]]), (b, 3, 3))
    return jnp.zeros((b,), jnp.int32), R, t, K


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(R=jnp.eye(3)), r"R must have shape \(2, 3, 3\), got \(3, 3\)"),
        (dict(t=jnp.zeros((3, 3))), r"t must have shape \(2, 3\), got \(3, 3\)"),
        (dict(K=jnp.eye(3)), r"K must have shape \(2, 3, 3\), got \(3, 3\)"),
        (dict(obj_idx=jnp.zeros(2)), "obj_idx must be an integer array, got float32"),
        (dict(obj_idx=0), r"obj_idx must have shape \('B',\), got \(\)"),
        (dict(height=0), "height and width must be > 1, got 0 x 64"),
        (dict(background=jnp.zeros((4,))), r"background must be scalar, \(3,\) or"),
        (dict(light_dir_cam=(0.0, 1.0)), r"light_dir_cam must be \(3,\) or \(B, 3\)"),
        (dict(backend="opengl"), "backend must be 'warp' or 'jax', got 'opengl'"),
        (dict(meshes=[]), "meshes must be a MeshBatch, got list"),
    ],
)
def test_render_argument_errors(objects, change, match):
    obj_idx, R, t, K = _render_args()
    kw = dict(meshes=objects.meshes, obj_idx=obj_idx, R=R, t=t, K=K, height=64, width=64)
    with pytest.raises((ValueError, TypeError), match=f"render: {match}"):
        render(**{**kw, **change})


def test_render_bad_poses_under_jit_are_empty_and_finite(objects):
    obj_idx, R, t, K = _render_args(7)
    t = t.at[1].set(jnp.nan).at[2].set(jnp.inf).at[3, 2].set(-0.6).at[4].set([1e20, 1e20, 1e-3])
    R = R.at[5].set(jnp.nan)
    obj_idx = obj_idx.at[6].set(objects.num_classes + 3)  # out of range
    out = jax.jit(lambda *a: render(objects.meshes, *a, height=64, width=64))(obj_idx, R, t, K)
    assert _all_finite(out)
    covered = np.asarray((out.tri_id >= 0).sum(axis=(1, 2)))
    assert covered[0] > 100 and not covered[1:].any(), covered
    assert float(jnp.abs(out.rgb[1:]).max()) == 0.0


# ----------------------------------------------------------------------------- importers


def test_convert_cli_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "short.weights").write_bytes(b"abc")
    rng = np.random.default_rng(0)
    header = np.array([0, 2, 0], "<i4").tobytes() + np.zeros(1, "<i8").tobytes()
    (tmp_path / "odd.weights").write_bytes(header + rng.random(100).astype("<f4").tobytes())
    (tmp_path / "taken" / "variables").mkdir(parents=True)
    for argv, needle in [
        (["resnet18", "nothere.pth", "o1"], "checkpoint file not found: nothere.pth"),
        (["darknet", "nothere.weights", "o2"], "darknet weights file not found: nothere.weights"),
        (["darknet", str(tmp_path / "short.weights"), "o3"], "short.weights: 3 bytes is too short"),
        (["darknet", str(tmp_path / "odd.weights"), "o4", "--width", "0.0625"],
         "odd.weights: 100 floats after the header match no layout"),
    ]:  # fmt: skip
        err = _cli_error(capsys, convert.main, argv)
        assert needle in err.splitlines()[0], err
    assert not any((tmp_path / o).exists() for o in ("o1", "o2", "o3", "o4"))
    with pytest.raises(FileExistsError, match="taken/variables exists"):  # checked first
        convert.main(["darknet", "x.weights", str(tmp_path / "taken")])


class _Sentinel:
    """Unpickling this creates a file: proof of code execution."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("payload", ["code", "not-a-tensor", "garbage"])
def test_torch_import_rejects_unsafe_or_broken_files(tmp_path, payload):
    torch = pytest.importorskip("torch")
    path = tmp_path / f"{payload}.pth"
    sentinel = tmp_path / "pwned"
    if payload == "code":
        torch.save({"conv1.weight": torch.zeros(1), "x": _Sentinel(sentinel)}, path)
        match = "not a readable torch checkpoint"
    elif payload == "not-a-tensor":
        torch.save({"conv1.weight": 3}, path)
        match = "state_dict entry 'conv1.weight' is not a tensor"
    else:
        path.write_bytes(b"PK\x03\x04 garbage")
        match = "not a readable torch checkpoint"
    with pytest.raises(convert.ConversionError, match=f"{payload}.pth: {match}"):
        convert.load_torch_checkpoint(path)
    assert not sentinel.exists()  # weights_only: nothing was executed


def test_convert_output_folder_errors(tmp_path):
    out = tmp_path / "conv"
    convert.save_variables(out, {"params": {"w": jnp.arange(3.0)}}, {"target": ["marn", "x"]})
    with pytest.raises(FileExistsError, match="conv/variables exists"):
        convert.save_variables(out, {"params": {"w": jnp.arange(3.0)}}, {})
    with pytest.raises(FileNotFoundError, match="nothere: not a jaxpose.convert output"):
        convert.load_variables(tmp_path / "nothere")
    broken = Path(shutil.copytree(out, tmp_path / "broken"))
    (broken / "variables" / "_METADATA").write_text("{garbage")
    with pytest.raises(convert.ConversionError, match="broken/variables: cannot read the variab"):
        convert.load_variables(broken)
    (out / "convert_info.json").write_text("{oops")
    with pytest.raises(convert.ConversionError, match="conv/convert_info.json: not valid JSON"):
        convert.load_variables(out)


def test_graft_lists_the_mismatching_keys():
    model = {"marn": {"params": {"embedding": {"conv": {"kernel": jnp.zeros((3, 3, 3, 8))}}}}}
    wrong = {"params": {"conv": {"kernel": jnp.zeros((3, 3, 3, 16))}, "extra": {"b": jnp.zeros(2)}}}
    with pytest.raises(convert.ConversionError, match="embedding does not .* at: extra/b, conv/k"):
        convert.graft(model, wrong, ("marn", "embedding"))


# ----------------------------------------------------------------------------- synthetic CLI


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--height", "0"], "error: --height: expected >= 1, got 0"),
        (["--scenes", "0"], "error: --scenes: expected >= 1, got 0"),
        (["--max-objects", "-1"], "error: --max-objects: expected >= 1, got -1"),
        (["--depth-range", "0", "1"], r"error: --depth-range: expected 0 < min <= max"),
        (["--depth-range", "2", "1"], r"error: --depth-range: expected 0 < min <= max"),
        (["--backgrounds", "nobg"], "error: background folder nobg does not exist"),
        (["--test-scenes", "-2"], "error: --test-scenes: expected >= 0, got -2"),
        (["--images-per-scene", "0"], "error: --images-per-scene: expected >= 1, got 0"),
    ],
)
def test_synthetic_cli_bad_arguments(tmp_path, argv, match):
    out = tmp_path / "synth"
    base = ["--scenes", "1", "--images-per-scene", "1", "--test-scenes", "0", "--height", "24",
            "--width", "32", "--no-progress"]  # fmt: skip
    with pytest.raises(SystemExit, match=match):
        synthetic.main(["--out", str(out), *base, *argv])
    assert not out.exists()


def test_synthetic_cli_refuses_foreign_or_other_dataset(tmp_path, tiny_dataset_root):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    with pytest.raises(SystemExit, match="photos exists but is not a complete jaxpose synthetic"):
        synthetic.main(["--out", str(foreign), "--no-progress"])
    with pytest.raises(SystemExit, match=r"holds another synthetic dataset \(num_scenes: 1 there"):
        synthetic.main(["--out", str(tiny_dataset_root), "--no-progress"])


# ----------------------------------------------------------------------------- security

SOURCE_DIRS = ("jaxpose", "renderers", "bench")
_PICKLERS = {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib", "shelve"}


def _constant(call: ast.Call, name: str):
    """The value of keyword `name` if it is a literal, else the string "<expr>" (None if absent)."""
    for k in call.keywords:
        if k.arg == name:
            return k.value.value if isinstance(k.value, ast.Constant) else "<expr>"
    return None


def unsafe_deserialisation(source: str, name: str = "<src>") -> list[str]:
    """Imports of pickle-like modules (and of `torch.load` by name), `torch.load` without a
    literal `weights_only=True`, `np.load(..., allow_pickle=...)` other than False, and
    `read_pickle` calls, in Python source."""
    found = []
    for node in ast.walk(ast.parse(source, name)):
        where = f"{name}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names
                      if a.name.split(".")[0] in _PICKLERS]  # fmt: skip
        elif isinstance(node, ast.ImportFrom):
            module = (node.module or "").split(".")[0]
            torch_load = module == "torch" and any(a.name == "load" for a in node.names)
            if module in _PICKLERS or torch_load:
                found.append(f"{where} from {node.module} import ...")
        elif isinstance(node, ast.Call):
            func = ast.unparse(node.func)
            head, last = func.split(".")[0], func.split(".")[-1]
            if last == "load" and "torch" in func and _constant(node, "weights_only") is not True:
                found.append(f"{where} {func}(...) without weights_only=True")
            if last == "load" and head in ("np", "numpy"):
                if _constant(node, "allow_pickle") not in (None, False):
                    found.append(f"{where} {func}(..., allow_pickle=...)")
            if last == "read_pickle":
                found.append(f"{where} {func}(...)")
    return found


@pytest.mark.parametrize(
    "snippet, flagged",
    [
        ("import pickle", True),
        ("import dill as d", True),
        ("from pickle import loads", True),
        ("from torch import load", True),
        ("torch.load(f)", True),
        ("torch.load(f, weights_only=False)", True),
        ("torch.load(f, map_location='cpu', weights_only=True)", False),
        ("np.load(f, allow_pickle=True)", True),
        ("np.load(f)", False),
        ("pd.read_pickle(f)", True),
        ("x = 'pickle is only mentioned here'", False),
    ],
)
def test_unsafe_deserialisation_scanner(snippet, flagged):
    assert bool(unsafe_deserialisation(snippet)) == flagged


def test_sources_do_not_unpickle():
    files = sorted(p for d in SOURCE_DIRS for p in (REPO / d).rglob("*.py"))
    assert len(files) > 30
    found = [f for p in files
             for f in unsafe_deserialisation(p.read_text(), str(p.relative_to(REPO)))]  # fmt: skip
    assert not found, "\n".join(found)
    uses = [p for p in files if "torch.load(" in p.read_text()]
    assert REPO / "jaxpose" / "convert.py" in uses  # the scan does see the one torch reader
