"""Predict and draw: camera / ground-truth / image files (formats and errors naming the file),
box drawing checked pixel by pixel at corners projected in float64 numpy, rendered outlines,
the MARN strip layout, and the CLI on a tiny run folder."""

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import TINY_HW, cli_error, write_bad_file

from jaxpose import predict
from jaxpose.data.bop import BopDataset

K = np.array([[100.0, 0, 64], [0, 100, 48], [0, 0, 1]])


def _project(K, R, t, bmin, bmax):
    """Independent float64 projection of the 8 box corners (corner order of box_corners)."""
    c = np.array(
        [[(bmax if k & 4 else bmin)[0], (bmax if k & 2 else bmin)[1], (bmax if k & 1 else bmin)[2]]
         for k in range(8)]
    )  # fmt: skip
    x = c @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    y = x @ K.T
    return y[:, :2] / y[:, 2:]


def _px(image, uv):
    x, y = int(round(uv[0])), int(round(uv[1]))
    return tuple(int(v) for v in image[y, x])


def _inside(image, uv):
    h, w = image.shape[:2]
    return 0 <= round(uv[0]) < w and 0 <= round(uv[1]) < h


# ----------------------------------------------------------------------------- files


def test_load_camera_accepts_the_documented_formats(tmp_path):
    flat = K.ravel().tolist()
    cases = {
        "nested.json": {"K": K.tolist(), "height": 96, "width": 128},
        "flat.json": {"K": flat},
        "bop_record.json": {"cam_K": flat, "depth_scale": 1.0},
        "bop_camera.json": {"fx": 100.0, "fy": 100.0, "cx": 64.0, "cy": 48.0},
        "scene_camera.json": {"3": {"cam_K": flat}, "4": {"cam_K": [0.0] * 9}},
    }
    for name, data in cases.items():
        (tmp_path / name).write_text(json.dumps(data))
        got, size = predict.load_camera(tmp_path / name, im_id=3)
        np.testing.assert_array_equal(got, K.astype(np.float32), err_msg=name)
        assert got.dtype == np.float32
        assert size == ((96, 128) if name == "nested.json" else None)
    with pytest.raises(ValueError, match="--im-id"):
        predict.load_camera(tmp_path / "scene_camera.json")


@pytest.mark.parametrize(
    "content, match",
    [
        ({"K": [1, 2, 3]}, "malformed K"),
        ({"K": [[100, 0, 64], [0, -5, 48], [0, 0, 1]]}, "malformed K"),
        ({"K": [[100, 0, 64], [0, 100, 48], [0, 1, 1]]}, "malformed K"),
        ({"K": ["a"] * 9}, "malformed K"),
        ({"K": [float("nan")] * 9}, "malformed K"),
        ({"intrinsics": [1] * 9}, "malformed K"),
        ([1, 2, 3], "expected a JSON object"),
        ("{not json", "not valid JSON"),
    ],
)
def test_malformed_camera_file_names_the_file(tmp_path, content, match):
    path = tmp_path / "cam_bad.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(ValueError, match=match) as err:
        predict.load_camera(path)
    assert str(path) in str(err.value)


def test_read_image_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.png"):
        predict.read_image(tmp_path / "nothing.png")
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match="cannot read image .*broken.png"):
        predict.read_image(bad)
    rgb = np.zeros((5, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB
    predict.write_image(tmp_path / "ok.png", rgb)
    np.testing.assert_array_equal(predict.read_image(tmp_path / "ok.png"), rgb)
    # a JPEG cut to 60 %: OpenCV alone decodes the part it has (the rest grey); ours refuses it
    noisy = np.random.default_rng(0).integers(0, 256, (64, 80, 3), dtype=np.uint8)
    cut = tmp_path / "cut.jpg"
    assert cv2.imwrite(str(cut), noisy)
    assert predict.read_image(cut).shape == (64, 80, 3)
    cut.write_bytes(cut.read_bytes()[: int(0.6 * cut.stat().st_size)])
    assert cv2.imread(str(cut)) is not None
    with pytest.raises(ValueError, match="cannot read image .*cut.jpg: truncated"):
        predict.read_image(cut)


def test_load_ground_truth_list_and_scene_file_mm_to_m(tmp_path):
    rec = {"obj_id": 3, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [10, -20, 800]}
    (tmp_path / "list.json").write_text(json.dumps([rec, rec]))
    (tmp_path / "scene_gt.json").write_text(json.dumps({"7": [rec]}))
    gt = predict.load_ground_truth(tmp_path / "list.json")
    assert gt.obj_id.tolist() == [3, 3]
    np.testing.assert_allclose(gt.t[0], [0.01, -0.02, 0.8], rtol=1e-6)
    gt = predict.load_ground_truth(tmp_path / "scene_gt.json", im_id=7)
    assert gt.R.shape == (1, 3, 3)
    with pytest.raises(ValueError, match="no entry for image 8"):
        predict.load_ground_truth(tmp_path / "scene_gt.json", im_id=8)


# ----------------------------------------------------------------------------- drawing


def test_draw_box_colours_corners_and_edges_only():
    image = np.zeros((96, 128, 3), np.uint8)
    R = np.array([[math.cos(0.4), 0, math.sin(0.4)], [0, 1, 0], [-math.sin(0.4), 0, math.cos(0.4)]])
    t = np.array([0.01, -0.02, 0.6])
    bmin, bmax = np.array([-0.05, -0.04, -0.03]), np.array([0.05, 0.04, 0.03])
    uv, valid = predict.project_boxes(K, R[None], t[None], bmin[None], bmax[None])
    want = _project(K, R, t, bmin, bmax)
    np.testing.assert_allclose(uv[0], want, atol=1e-3)
    assert valid.all()
    predict.draw_box(image, uv[0], valid[0], predict.CYAN, thickness=1)
    for k in range(8):
        assert _px(image, want[k]) == predict.CYAN, k
    for a, b in predict.BOX_EDGES:
        assert _px(image, (want[a] + want[b]) / 2) == predict.CYAN, (a, b)
    # nothing far from the box, and only the box colour was used
    lo, hi = want.min(0) - 3, want.max(0) + 3
    ys, xs = np.nonzero(image.any(-1))
    assert xs.min() >= lo[0] and xs.max() <= hi[0] and ys.min() >= lo[1] and ys.max() <= hi[1]
    assert {tuple(v) for v in image[ys, xs]} == {predict.CYAN}
    assert len(predict.BOX_EDGES) == 12


def test_draw_box_skips_corners_behind_the_camera():
    image = np.zeros((96, 128, 3), np.uint8)
    uv = np.full((8, 2), 50.0)
    uv[:4] = [[10, 10], [100, 10], [10, 80], [100, 80]]
    valid = np.array([True] * 4 + [False] * 4)
    predict.draw_box(image, uv, valid, predict.RED, thickness=1)
    assert _px(image, (10, 10)) == predict.RED
    assert _px(image, (50, 50)) == (0, 0, 0)  # the invalid corners' position stays empty


@pytest.fixture(scope="module")
def objects(tiny_dataset_root):
    from jaxpose.objects import ObjectSet

    ds = BopDataset(tiny_dataset_root, split="test")
    return ds, ObjectSet.from_dataset(ds, num_points=200)


def test_draw_poses_cyan_prediction_red_truth_green_outline(objects):
    ds, objs = objects
    s = ds[0]
    # the dataset's camera, 4x the resolution: boxes large enough to keep apart
    K4 = (np.diag([4.0, 4.0, 1.0]) @ s.K).astype(np.float32)
    image = np.zeros((4 * s.rgb.shape[0], 4 * s.rgb.shape[1], 3), np.uint8)
    o = ds.obj_index(int(s.instances.obj_id[0]))
    R_gt, t_gt = s.instances.R[:1], s.instances.t[:1]
    t_pred = t_gt + np.array([[0.04, 0.01, 0.05]], np.float32)
    t_ppn = t_gt + np.array([[-0.05, -0.03, 0.1]], np.float32)
    out = predict.draw_poses(
        image, K4, objs, np.array([o]), R_gt, t_pred, np.array([o]), R_gt, t_gt,
        init_R=R_gt, init_t=t_ppn,
    )  # fmt: skip
    assert out is not image and not image.any()  # a copy
    info = ds.models_info[int(s.instances.obj_id[0])]
    K64 = K4.astype(np.float64)
    want_pred = _project(K64, R_gt[0], t_pred[0], info.bbox_min_m, info.bbox_max_m)
    want_gt = _project(K64, R_gt[0], t_gt[0], info.bbox_min_m, info.bbox_max_m)
    want_ppn = _project(K64, R_gt[0], t_ppn[0], info.bbox_min_m, info.bbox_max_m)
    n_pred = n_gt = n_ppn = 0
    # bottom to top: GT red, PPN yellow, prediction cyan, then the green outline
    for k in range(8):
        if _inside(out, want_pred[k]):
            assert _px(out, want_pred[k]) in (predict.CYAN, predict.GREEN), k
            n_pred += _px(out, want_pred[k]) == predict.CYAN
        if _inside(out, want_gt[k]):
            assert _px(out, want_gt[k]) in (predict.RED, predict.YELLOW, predict.CYAN), k
            n_gt += _px(out, want_gt[k]) == predict.RED
        if _inside(out, want_ppn[k]):
            n_ppn += _px(out, want_ppn[k]) == predict.YELLOW
    assert n_pred >= 4 and n_gt >= 4 and n_ppn >= 4
    # the outline of the render at the predicted pose: green, inside that projected box
    ys, xs = np.nonzero(np.all(out == predict.GREEN, axis=-1))
    assert len(xs) > 10
    lo, hi = want_pred.min(0) - 1, want_pred.max(0) + 1
    assert xs.min() >= lo[0] and xs.max() <= hi[0] and ys.min() >= lo[1] and ys.max() <= hi[1]
    # and it is the mask's border: every green pixel is on the silhouette, with a neighbour off it
    mask = predict.render_masks(objs, np.array([o]), R_gt, t_pred, K4, out.shape[:2])[0]
    assert mask[ys, xs].all()
    eroded = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not eroded[ys, xs].any()
    # inside the silhouette the (black) image is tinted green, away from any line
    inner = out[cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)]
    tinted = (inner[:, 0] == 0) & (inner[:, 2] == 0) & (np.abs(inner[:, 1] - 0.3 * 255) <= 0.5)
    assert len(inner) > 20 and tinted.mean() > 0.5


def test_outline_of_a_box_shaped_object_shows_over_its_box(objects):
    """A box's silhouette border is its projected box's outer edges: the outline has to be
    drawn over the box (at 2 px box lines, drawn under them it was covered pixel for pixel)."""
    ds, objs = objects
    box = ds.obj_index(8)  # the built-in box (synthetic preset: "box")
    K = np.array([[480.0, 0, 256], [0, 480, 192], [0, 0, 1]], np.float32)
    image = np.full((384, 512, 3), 90, np.uint8)
    a = 0.5
    R = np.array([[[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]])
    R = R @ np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    t = np.array([[0.0, 0.0, 0.4]])
    assert predict.line_thickness(image.shape) == 2
    with_outline = predict.draw_poses(image, K, objs, np.array([box]), R, t)
    without = predict.draw_poses(image, K, objs, np.array([box]), R, t, outline=False)
    mask = predict.render_masks(objs, np.array([box]), R, t, K, image.shape[:2])[0]
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    border = mask & ~cv2.erode(mask.astype(np.uint8), cross).astype(bool)  # a 4-neighbour off
    on_border = np.all(with_outline[border] == predict.GREEN, axis=-1)
    assert border.sum() > 200 and on_border.mean() > 0.95
    assert not np.all(without == predict.GREEN, axis=-1).any()
    # the cyan box is still there around it (the outer half of its 2 px lines)
    assert np.all(with_outline == predict.CYAN, axis=-1).sum() > 0.5 * border.sum()
    # the old order, outline first and the box over it, leaves (almost) nothing of the outline
    old = predict.draw_outline(image.copy(), mask)
    uv, valid = predict.project_boxes(K, R, t, objs.meshes.bbox_min[box][None],
                                      objs.meshes.bbox_max[box][None])  # fmt: skip
    predict.draw_box(old, uv[0], valid[0], predict.CYAN, 2)
    assert np.all(old[border] == predict.GREEN, axis=-1).mean() < 0.05


def test_legend_bar_and_labels_on_black():
    image = np.full((96, 256, 3), 255, np.uint8)
    entries = predict.legend_entries(ground_truth=True, iterations=2)
    assert [text for _, text in entries] == [
        "ground truth", "PPN", "refined (2 it.)", "render at refined pose"
    ]  # fmt: skip
    assert [c for c, _ in entries] == [predict.RED, predict.YELLOW, predict.CYAN, predict.GREEN]
    assert [t for _, t in predict.legend_entries(False, 0, outline=False)] == [
        "PPN (no refinement)"
    ]
    out = predict.add_legend(image, entries)
    assert out.shape[0] > 96 and out.shape[1:] == image.shape[1:]
    np.testing.assert_array_equal(out[:96], image)  # the image is not covered
    bar = out[96:]
    for color, _ in entries:
        assert np.all(bar == color, axis=-1).sum() >= 20, color  # each entry's swatch
    assert (bar.min(-1) > 200).sum() > 30  # white text
    predict._label(image, "mug 0.93", (10, 40), predict.CYAN, 0.4, background=(0, 0, 0))
    ys, xs = np.nonzero(np.any(image != 255, axis=-1))
    patch = image[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1].astype(int)
    assert (patch.sum(-1) == 0).mean() > 0.5  # the text sits on a black box, not on white
    assert (np.abs(patch - predict.CYAN).sum(-1) < 60).sum() > 20


def test_labels_at_one_spot_do_not_cover_each_other():
    image = np.full((80, 120, 3), 255, np.uint8)
    drawn = []
    boxes = [
        predict._label(image, text, (20, 40), predict.CYAN, 0.4, background=(0, 0, 0), avoid=drawn)
        for text in ("box 0.51", "box 0.50", "mug 0.33")
    ]
    assert drawn == boxes and boxes[0][1] < 40 < boxes[0][3]  # the first stays where asked
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1], (a, b)
        x0, y0, x1, y1 = a
        patch = image[max(y0, 0) : y1 + 1, max(x0, 0) : x1 + 1].astype(int)
        assert (np.abs(patch - predict.CYAN).sum(-1) < 60).sum() > 10  # each text is there


def test_compose_strip_layout_and_tiles():
    n, s, maps = 2, 8, 3
    render = np.zeros((n, s, s, 3), np.float32)
    render[..., 2] = 1.0  # blue
    real = np.zeros((n, s, s, 3), np.float32)
    real[..., 0] = 1.0  # red
    attention = np.zeros((n, s, s, maps), np.float32)
    attention[:, 2, 5, :] = 1.0
    views = {"render": render, "real": real, "flow": None, "attention": attention}
    tile = 32
    strip = predict.compose_strip(views, tile=tile)
    header = 18
    assert strip.shape == (header + n * tile, (3 + maps) * tile, 3)
    y = header + tile + tile // 2  # second row, away from its label
    assert tuple(strip[y, tile // 2 + 8]) == (0, 0, 255)  # render tile
    assert tuple(strip[y, tile + tile // 2]) == (255, 0, 0)  # real crop tile
    blend = strip[y, 2 * tile + tile // 2]
    assert abs(int(blend[0]) - 128) <= 1 and abs(int(blend[2]) - 128) <= 1
    # attention peak at crop pixel (2, 5): the hottest (jet: dark red) part of each map's tile
    for m in range(maps):
        x0 = (3 + m) * tile
        cell = strip[header + tile : header + 2 * tile, x0 : x0 + tile].astype(int)
        peak = cell[2 * tile // s + 1, 5 * tile // s + 1]
        assert peak[0] > 100 and peak[2] < peak[0], m
    flow = np.zeros((n, s, s, 2), np.float32)
    flow[..., 0] = 3.0
    with_flow = predict.compose_strip({**views, "flow": flow, "attention": None}, tile=tile)
    assert with_flow.shape == (header + n * tile, 4 * tile, 3)


# ----------------------------------------------------------------------------- CLI


def test_cli_bop_image_overlay_strip_and_json(tiny_run, tiny_dataset_root, tmp_path):
    image_path = tiny_dataset_root / "test" / "000000" / "rgb" / "000001.jpg"
    out, strip, js = tmp_path / "o.png", tmp_path / "s.png", tmp_path / "p.json"
    record = predict.main(
        ["--checkpoint", str(tiny_run), "--image", str(image_path), "--out", str(out),
         "--strip", str(strip), "--json", str(js)]
    )  # fmt: skip
    assert json.loads(js.read_text()) == json.loads(json.dumps(record))
    assert record["detections"], "conf_threshold 0: the random nets detect something"
    ds = BopDataset(tiny_dataset_root, split="test")
    s = ds[1]
    assert (s.scene_id, s.im_id) == (0, 1)
    drawn = predict.read_image(out)
    h = s.rgb.shape[0]
    overlay, legend = drawn[:h], drawn[h:]  # the legend bar goes under the image
    for color in (predict.RED, predict.YELLOW, predict.CYAN, predict.GREEN):
        assert np.all(legend == color, axis=-1).sum() >= 10, color
    K64 = s.K.astype(np.float64)
    # prediction boxes go over the other boxes: cyan exactly at their projected corners, unless
    # an outline (green) or a label (cyan text on black) is drawn there
    n_pred = 0
    for det in record["detections"]:
        info = ds.models_info[det["obj_id"]]
        uv = _project(K64, det["R"], det["t_m"], info.bbox_min_m, info.bbox_max_m)
        for k in range(8):
            if _inside(overlay, uv[k]):
                r, g, b = _px(overlay, uv[k])
                assert (r, g, b) == predict.GREEN or (r == 0 and g == b), (r, g, b)
                n_pred += (r, g, b) == predict.CYAN
    assert n_pred >= 4
    # ground truth from the scene's scene_gt.json: red corners (unless a cyan box covers them)
    n_red = 0
    for g in range(len(s.instances)):
        info = ds.models_info[int(s.instances.obj_id[g])]
        uv = _project(K64, s.instances.R[g], s.instances.t[g], info.bbox_min_m, info.bbox_max_m)
        for k in range(8):
            if _inside(overlay, uv[k]):
                n_red += _px(overlay, uv[k]) == predict.RED
    assert n_red >= 4
    strip_im = predict.read_image(strip)
    cfg_iters, tile = 2, 128
    n_det = len(record["detections"])
    assert strip_im.shape[0] == n_det * (36 + cfg_iters * tile + 4)
    assert strip_im.shape[1] == (4 + 8) * tile  # render, real, blend, flow + 8 attention maps
    assert strip_im[40:].std() > 10  # pictures, not an empty canvas


def test_cli_plain_image_with_camera_and_gt_files(tiny_run, tiny_dataset_root, tmp_path):
    src = tiny_dataset_root / "test" / "000000"
    image = tmp_path / "photo.png"
    cv2.imwrite(str(image), cv2.imread(str(src / "rgb" / "000002.jpg")))
    cam = json.loads((src / "scene_camera.json").read_text())["2"]
    (tmp_path / "K.json").write_text(json.dumps({"K": cam["cam_K"], "height": 96, "width": 128}))
    gt = json.loads((src / "scene_gt.json").read_text())["2"]
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    out = tmp_path / "o.png"
    predict.main(
        ["--checkpoint", str(tiny_run), "--image", str(image), "--camera",
         str(tmp_path / "K.json"), "--gt", str(tmp_path / "gt.json"), "--out", str(out),
         "--no-outline"]
    )  # fmt: skip
    overlay = predict.read_image(out)
    assert overlay.shape[0] > 96  # the legend bar
    assert np.all(overlay == predict.RED, axis=-1).sum() > 10
    assert not np.all(overlay == predict.GREEN, axis=-1).any()  # --no-outline, nor in the legend


def test_cli_errors_name_the_file(tiny_run, tmp_path, capsys):
    def fails(args, needle):
        with pytest.raises(SystemExit):
            predict.main([*args, "--out", str(tmp_path / "o.png")])
        err = capsys.readouterr().err
        assert needle in err, err

    fails(["--checkpoint", str(tmp_path / "missing_run"), "--sample", "0"], "missing_run")
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG garbage")
    fails(["--checkpoint", str(tiny_run), "--image", str(broken)], "broken.png")
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((96, 128, 3), np.uint8))
    fails(["--checkpoint", str(tiny_run), "--image", str(good)], "--camera")
    cam = tmp_path / "weird_cam.json"
    cam.write_text(json.dumps({"K": [[1, 2], [3, 4]]}))
    fails(["--checkpoint", str(tiny_run), "--image", str(good), "--camera", str(cam)], "weird_cam")
    cam.write_text(json.dumps({"K": K.tolist(), "height": 480, "width": 640}))
    fails(["--checkpoint", str(tiny_run), "--image", str(good), "--camera", str(cam)], "480")


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def photo(tiny_dataset_root, tmp_path):
    """A test image outside any BOP scene folder (so no camera is found next to it)."""
    path = tmp_path / "photo.png"
    image = tiny_dataset_root / "test" / "000000" / "rgb" / "000001.jpg"
    cv2.imwrite(str(path), cv2.imread(str(image)))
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
        write_bad_file(image_path, image[1])
    args = ["--checkpoint", str(tmp_path), "--image", str(image_path)]
    args += ["--out", str(tmp_path / "o.png")]
    if camera == "missing":
        args += ["--camera", str(tmp_path / "cam_missing.json")]
    elif camera is not None:
        args += ["--camera", str(_camera_file(tmp_path, camera))]
    elif image is not None:
        args += ["--camera", str(_camera_file(tmp_path, {"K": GOOD_K}))]
    err = cli_error(capsys, predict.main, args)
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
    im = np.random.default_rng(0).integers(0, 255, (*TINY_HW, 3), np.uint8)
    write(tmp_path / "x.png", im)
    rgb = predict.read_image(tmp_path / "x.png")
    assert rgb.shape == (*TINY_HW, 3) and rgb.dtype == np.uint8


def test_every_console_script_returns_none():
    """setuptools' wrapper does sys.exit(entry()): an entry point that returns a value (a dict,
    a list of runs) prints it and exits with status 1 after a successful run."""
    import importlib
    import inspect
    import tomllib
    from pathlib import Path

    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    scripts = tomllib.loads(pyproject.read_text())["project"]["scripts"]
    assert "jaxpose-predict" in scripts
    for name, target in scripts.items():
        module, func = target.split(":")
        fn = getattr(importlib.import_module(module), func)
        assert inspect.signature(fn).return_annotation in (None, "None"), (name, target)
