"""Built-in objects and the synthetic generator: files, symmetries, BOP round trip, atomicity."""

import json
import os

import cv2
import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

import renderers
from jaxpose.data import bop, objects, synthetic

TINY = dict(num_scenes=2, images_per_scene=2, num_test_scenes=1, max_objects=3, seed=3,
            height=60, width=80, progress=False)  # fmt: skip


# ----------------------------------------------------------------------------- objects


def _coloured_points(obj):
    return np.concatenate([obj.vertices_mm.astype(np.float64), obj.colors * 0.2], axis=1)


def _self_match_mm(obj, T):
    """Largest distance (mm, colour counted at 0.2 mm per unit of 0-255) from the transformed
    coloured vertex set to the original one: 0 for a symmetry of shape and colour."""
    pts = _coloured_points(obj)
    moved = pts.copy()
    moved[:, :3] = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
    return float(cKDTree(pts).query(moved)[0].max())


def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]  # fmt: skip
    T = np.eye(4)
    T[:3, :3] = R
    return T


def test_builtin_objects_files_and_sizes(tmp_path):
    objs = objects.builtin_objects()
    assert len(objs) >= 8 and [o.obj_id for o in objs] == list(range(1, len(objs) + 1))
    objects.write_models(tmp_path / "a")
    objects.write_models(tmp_path / "b")
    for f in sorted(os.listdir(tmp_path / "a")):  # deterministic to the byte
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    info = json.loads((tmp_path / "a/models_info.json").read_text())
    for o in objs:
        path = tmp_path / "a" / f"obj_{o.obj_id:06d}.ply"
        assert path.stat().st_size < 200_000
        mesh = renderers.load_mesh(path, units="mm")
        np.testing.assert_allclose(mesh.vertices, o.vertices_mm / 1000, atol=1e-7)
        np.testing.assert_allclose(mesh.vertex_colors, o.colors / 255, atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, o.faces)
        d = info[str(o.obj_id)]["diameter"]
        assert 50 <= d <= 300, (o.name, d)
        assert d == pytest.approx(1000 * renderers.mesh_diameter(mesh), rel=1e-4)
        v = o.vertices_mm.astype(np.float64)
        np.testing.assert_allclose([info[str(o.obj_id)][f"min_{a}"] for a in "xyz"], v.min(0),
                                   atol=1e-4)  # fmt: skip
        # Outward faces: positive signed volume, and vertex normals agree with face normals.
        tri = v[o.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert np.einsum("fi,fi->", tri[:, 0], cross) > 0
        agree = np.einsum("fi,fi->f", cross, o.normals[o.faces].sum(1)) > 0
        assert agree.all(), o.name


def test_symmetries_hold_and_asymmetric_objects_have_none():
    objs = {o.name: o for o in objects.builtin_objects()}
    box, bowl = objs["box"], objs["bowl"]
    assert _self_match_mm(box, box.symmetries_discrete[0]) < 1e-3
    axis = np.asarray(bowl.symmetries_continuous[0]["axis"])
    assert np.allclose(axis, [0, 0, 1])
    assert _self_match_mm(bowl, _rot("z", 360 / 64)) < 1e-3  # the lathe has 64 segments
    assert _self_match_mm(bowl, _rot("z", 90)) < 1e-3
    # No other proper symmetry: a flip of the box or bowl moves points or colours.
    for T in (_rot("x", 180), _rot("y", 180), _rot("z", 90)):
        assert _self_match_mm(box, T) > 5
    assert _self_match_mm(bowl, _rot("x", 180)) > 5
    # The asymmetric ones: no 90 / 180 degree turn about any axis, nor a random rotation,
    # maps shape and colour onto themselves.
    rng = np.random.default_rng(0)
    candidates = [_rot(a, d) for a in "xyz" for d in (90, 180, 270)]
    for _ in range(5):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        T = np.eye(4)
        T[:3, :3] = q * np.sign(np.diag(r)) * np.sign(np.linalg.det(q * np.sign(np.diag(r))))
        candidates.append(T)
    for name in ("lblock", "mug", "drill", "duck", "hammer", "dice"):
        worst = min(_self_match_mm(objs[name], T) for T in candidates)
        assert worst > 5, (name, worst)


# ----------------------------------------------------------------------------- generator


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "ds"
    return synthetic.ensure_dataset(root, **TINY)


def test_generated_dataset_loads_and_masks_match_the_renderer(tiny):
    ds = bop.BopDataset(tiny, split="train", preset="synthetic")
    assert len(ds) == 4
    names = json.loads((tiny / "camera.json").read_text())
    assert (names["height"], names["width"]) == (60, 80)
    meshes = {o: renderers.load_mesh(ds.model_path(o)) for o in ds.obj_ids}
    batch = renderers.stack_meshes([meshes[o] for o in ds.obj_ids], num_points=16)
    render = jax.jit(lambda o, R, t, K: renderers.render(batch, o, R, t, K, height=60, width=80,
                                                         antialias=False))  # fmt: skip
    K_expect = bop.LINEMOD_K * [[80 / 640], [60 / 480], [1]]
    K_expect[:2, 2] = (bop.LINEMOD_K[:2, 2] + 0.5) * [80 / 640, 60 / 480] - 0.5
    for i in range(len(ds)):
        s = ds[i]
        inst = s.instances
        assert s.rgb.shape == (60, 80, 3)
        np.testing.assert_allclose(s.K, K_expect, rtol=1e-6)
        assert 1 <= len(inst) <= 3 and len(set(inst.obj_id)) == len(inst)
        eye = np.tile(np.eye(3), (len(inst), 1, 1))
        np.testing.assert_allclose(inst.R @ np.swapaxes(inst.R, 1, 2), eye, atol=1e-5)
        assert np.all((inst.t[:, 2] >= 0.5) & (inst.t[:, 2] <= 1.2))
        c = (s.K.astype(np.float64) @ inst.t.T).T
        c = c[:, :2] / c[:, 2:]
        assert np.all((c >= [7, 5]) & (c <= [73, 55]))  # centres in the central 80 %
        scene = tiny / "train" / f"{s.scene_id:06d}"
        n = len(inst)
        pad = 3 - n  # one compiled render for all images: pad with poses behind the camera
        out = render(
            np.array([ds.obj_index(o) for o in inst.obj_id] + [0] * pad, np.int32),
            np.concatenate([inst.R, np.tile(np.eye(3, dtype=np.float32), (pad, 1, 1))]),
            np.concatenate([inst.t, np.tile(np.float32([0, 0, -1]), (pad, 1))]),
            np.tile(s.K, (3, 1, 1)),
        )
        hard = np.asarray(out.tri_id)[:n] >= 0
        out_depth = np.asarray(out.depth)[:n]
        depth_png = cv2.imread(str(scene / "depth" / f"{s.im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        depth_m = depth_png.astype(np.float64) * 0.1 / 1000
        for g in range(len(inst)):
            mask = cv2.imread(str(scene / "mask" / f"{s.im_id:06d}_{g:06d}.png"), 0) > 0
            np.testing.assert_array_equal(mask, hard[g])  # the renderer's mask at the stored pose
            assert not np.any(inst.mask_visib[g] & ~mask)
            vis = inst.mask_visib[g]
            np.testing.assert_allclose(depth_m[vis], out_depth[g][vis], atol=1e-4)
            if mask.sum():
                assert inst.visib_fract[g] == pytest.approx(vis.sum() / mask.sum())
        # Visible masks partition the union of silhouettes; each pixel goes to the nearest.
        assert np.all(inst.mask_visib.sum(0) <= 1)
        np.testing.assert_array_equal(inst.mask_visib.any(0), hard.any(0))
        z = np.where(hard, out_depth, np.inf)
        for g in range(len(inst)):
            assert np.all(z[g][inst.mask_visib[g]] <= z.min(0)[inst.mask_visib[g]] + 1e-6)
    test = bop.BopDataset(tiny, split="test", targets_file="test_targets_bop19.json")
    assert 1 <= len(test) <= 2
    targets = json.loads((tiny / "test_targets_bop19.json").read_text())
    assert {"im_id", "obj_id", "inst_count", "scene_id"} <= set(targets[0])


def test_deterministic_and_idempotent(tiny, tmp_path):
    again = synthetic.ensure_dataset(tmp_path / "ds", **TINY)
    for rel in ("train/000001/rgb/000001.jpg", "train/000000/scene_gt.json",
                "test/000000/mask_visib/000000_000000.png", "test_targets_bop19.json"):  # fmt: skip
        assert (again / rel).read_bytes() == (tiny / rel).read_bytes(), rel
    mtime = (again / "train/000000/scene_gt.json").stat().st_mtime_ns
    assert synthetic.ensure_dataset(again, **TINY) == again  # no-op
    assert (again / "train/000000/scene_gt.json").stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="seed: 3 there, 4 asked"):
        synthetic.ensure_dataset(again, **{**TINY, "seed": 4})
    (tmp_path / "foreign").mkdir()
    with pytest.raises(FileExistsError, match="not a complete jaxpose synthetic dataset"):
        synthetic.ensure_dataset(tmp_path / "foreign", **TINY)
    # a marker from before `rotations` existed means uniform rotations, the only kind then
    marker = again / synthetic.MARKER
    legacy = {k: v for k, v in json.loads(marker.read_text()).items() if k != "rotations"}
    marker.write_text(json.dumps(legacy))
    assert synthetic.ensure_dataset(again, **TINY) == again
    with pytest.raises(ValueError, match="rotations: 'uniform' there, 'hemisphere' asked"):
        synthetic.ensure_dataset(again, **{**TINY, "rotations": "hemisphere"})
    other = synthetic.ensure_dataset(tmp_path / "other", **{**TINY, "seed": 4, "num_scenes": 1})
    assert (other / "train/000000/rgb/000000.jpg").read_bytes() != (
        tiny / "train/000000/rgb/000000.jpg"
    ).read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "foreign", "other"]


def test_hemisphere_rotations_are_views_from_the_upper_hemisphere():
    """`rotations="hemisphere"`: proper rotations whose camera sits above the object's x-y
    plane at the documented elevations (the sine uniform over the band), all round it, with
    the object's z axis up in the image within the in-plane bound; float64 numpy geometry."""
    rng = np.random.default_rng(7)
    R = np.stack([synthetic.hemisphere_rotation(rng) for _ in range(4000)])
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    cam = -R[:, 2, :]  # the direction from the object to the camera, object frame
    lo, hi = np.sin(np.radians(synthetic.HEMISPHERE_ELEVATION_DEG))
    assert np.all((cam[:, 2] >= lo - 1e-12) & (cam[:, 2] <= hi + 1e-12))
    mid = np.mean(cam[:, 2] < 0.5 * (lo + hi))
    assert 0.46 < mid < 0.54, mid  # uniform in the sine: half the views below the middle
    azimuth = np.arctan2(cam[:, 1], cam[:, 0])
    assert np.histogram(azimuth, bins=8, range=(-np.pi, np.pi))[0].min() > 350  # 500 each
    up = R[:, :, 2]  # the object's z axis in the camera frame (image y points down)
    inplane = np.degrees(np.arctan2(up[:, 0], -up[:, 1]))
    bound = synthetic.HEMISPHERE_INPLANE_DEG
    assert np.all(np.abs(inplane) <= bound + 1e-9)
    assert np.abs(inplane).max() > 0.98 * bound
    # uniform rotations reach every elevation and in-plane angle
    Ru = np.stack([synthetic._random_rotation(rng) for _ in range(2000)])
    assert np.mean(-Ru[:, 2, 2] < 0) > 0.4
    with pytest.raises(ValueError, match="rotations: expected one of"):
        synthetic.SyntheticConfig(rotations="upright")


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    original = synthetic._image
    monkeypatch.setattr(synthetic, "_image", failing)
    with pytest.raises(KeyboardInterrupt):
        synthetic.ensure_dataset(tmp_path / "ds", **TINY)
    assert list(tmp_path.iterdir()) == []


def test_cli_and_background_folder(tmp_path):
    bg = tmp_path / "bg"
    bg.mkdir()
    cv2.imwrite(str(bg / "red.png"), np.full((40, 50, 3), (0, 0, 255), np.uint8))
    synthetic.main(["--out", str(tmp_path / "ds"), "--scenes", "1", "--images-per-scene", "1",
                    "--test-scenes", "0", "--max-objects", "1", "--height", "60", "--width", "80",
                    "--backgrounds", str(bg), "--no-progress"])  # fmt: skip
    s = bop.BopDataset(tmp_path / "ds", split="train")[0]
    background = ~s.instances.mask_visib.any(0)
    red = s.rgb[background].astype(int)
    assert np.median(red[:, 0]) > 200 and np.median(red[:, 1]) < 50  # blur + noise only
    with pytest.raises(SystemExit, match="seed: 0 there, 1 asked"):
        synthetic.main(["--out", str(tmp_path / "ds"), "--scenes", "1", "--images-per-scene",
                        "1", "--test-scenes", "0", "--max-objects", "1", "--height", "60",
                        "--width", "80", "--backgrounds", str(bg), "--seed", "1"])  # fmt: skip


def test_synthetic_preset_and_object_set_match_the_objects():
    objs = objects.builtin_objects()
    preset = bop.PRESETS["synthetic"]
    assert preset.obj_ids == tuple(o.obj_id for o in objs)
    assert [preset.names[o.obj_id] for o in objs] == [o.name for o in objs]
    with_sym = tuple(o.obj_id for o in objs if len(o.symmetries_discrete) or
                     o.symmetries_continuous)  # fmt: skip
    assert preset.symmetric_ids == with_sym
    s = synthetic.builtin_object_set(num_points=32)
    assert s.num_classes == len(objs)
    np.testing.assert_array_equal(s.symmetric, [o.obj_id in with_sym for o in objs])


# ----------------------------------------------------------------------------- CLI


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
