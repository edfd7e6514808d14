"""Draw predicted poses on an image: projected 3D boxes, rendered outlines, MARN's crops.

    python -m jaxpose.predict --checkpoint runs/tiny --image scene/rgb/000003.png --out pred.png
    python -m jaxpose.predict --checkpoint runs/tiny --image photo.png --camera K.json \
        [--gt gt.json] --out pred.png --strip strip.png --json poses.json
    python -m jaxpose.predict --checkpoint runs/tiny --sample 0 --out pred.png

As the paper's figures: predictions as cyan 3D bounding boxes, ground truth red, plus (green)
the object rendered at the predicted pose (its silhouette tinted, its outline drawn over the
boxes); PPN's pose before refinement yellow; a legend bar under the image says which is which.
An image inside a BOP scene folder (`SCENE/rgb/IMID.png`) takes its camera and ground truth
from `SCENE/scene_camera.json` and `SCENE/scene_gt.json` unless --camera / --gt are given;
`--sample N` takes sample N of the run's held-out split. `--strip` writes, per detection and
refinement iteration, what MARN sees: the render at the current pose | the masked real crop |
both blended | the flow (variants 2-4) | the attention maps (variants 3-4, colour-mapped over
the real crop).

Camera files (JSON): {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]} or {"K": 9 numbers} or
{"cam_K": 9 numbers} (a scene_camera.json record) or {"fx", "fy", "cx", "cy"} (BOP camera.json),
optionally with "width" and "height"; a whole scene_camera.json needs --im-id (default: the
image's file name). Ground-truth files: a list of scene_gt records {"obj_id", "cam_R_m2c",
"cam_t_m2c" (mm)} or a whole scene_gt.json (then --im-id as above).

Colours are RGB; images are drawn as uint8 RGB and written with OpenCV (converted to BGR).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxpose import geometry
from jaxpose.checkpoints import load_trained
from jaxpose.data.bop import image_file_problem
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, StepRecord, check_intrinsics, jitted_estimator

CYAN = (0, 255, 255)  # predicted boxes (after refinement)
RED = (255, 0, 0)  # ground-truth boxes
GREEN = (0, 255, 0)  # outline (and tint) of the render at the predicted pose
YELLOW = (255, 255, 0)  # PPN's boxes, before refinement
LABEL_BACKGROUND = (0, 0, 0)
LEGEND_BACKGROUND = (32, 32, 32)
# Box edges join corners that differ in one coordinate (geometry.box_corners: bit 2 x, 1 y, 0 z).
BOX_EDGES = tuple((a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1)
_MAX_PX = 1e5  # far outside any image, small enough for OpenCV's integer coordinates


# ----------------------------------------------------------------------------- input files


def read_image(path: str | Path) -> np.ndarray:
    """An image file as uint8 RGB (H, W, 3). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    data = path.read_bytes()
    problem = image_file_problem(data)
    if problem is not None:
        raise ValueError(f"cannot read image {path}: {problem}")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {path}: not an image file OpenCV can decode")
    return np.ascontiguousarray(bgr[..., ::-1])


def write_image(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write image {path} (unknown extension or unwritable folder)")
    return path


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{what} {path}: not valid JSON ({e})") from None


def parse_K(value: Any, where: str) -> np.ndarray:
    """A 3 x 3 or 9-number intrinsics matrix -> float32 (3, 3), checked by
    `pipeline.check_intrinsics` (finite, [fx s cx; 0 fy cy; 0 0 1], fx, fy > 0)."""
    try:
        K = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: malformed K, expected 9 numbers, got {value!r}") from None
    if K.size != 9 or K.ndim not in (1, 2) or (K.ndim == 2 and K.shape != (3, 3)):
        raise ValueError(
            f"{where}: malformed K, expected 3 x 3 (or 9 numbers), got shape {K.shape}"
        )
    return check_intrinsics(K.reshape(3, 3), f"{where}: malformed K")


def _pick_image(raw: dict, im_id: int | None, path: Path, what: str) -> Any:
    """A per-image record of a scene-level file keyed by image id."""
    if im_id is None:
        raise ValueError(f"{what} {path} holds several images: pass --im-id")
    for key in (str(im_id), f"{im_id:06d}"):
        if key in raw:
            return raw[key]
    raise ValueError(f"{what} {path}: no entry for image {im_id}")


def load_camera(path: str | Path, im_id: int | None = None) -> tuple[np.ndarray, tuple | None]:
    """K (3, 3) float32 and (height, width) or None from a camera JSON (module docstring)."""
    path = Path(path)
    raw = _read_json(path, "camera file")
    if not isinstance(raw, dict):
        raise ValueError(f"camera file {path}: expected a JSON object, got {type(raw).__name__}")
    if not ({"K", "cam_K", "fx"} & set(raw)) and raw and all(k.isdigit() for k in raw):
        raw = _pick_image(raw, im_id, path, "camera file")
        if not isinstance(raw, dict):
            raise ValueError(f"camera file {path} image {im_id}: expected an object")
    if "K" in raw or "cam_K" in raw:
        K = parse_K(raw.get("K", raw.get("cam_K")), f"camera file {path}")
    elif {"fx", "fy", "cx", "cy"} <= set(raw):
        K = parse_K(
            [[raw["fx"], 0, raw["cx"]], [0, raw["fy"], raw["cy"]], [0, 0, 1]],
            f"camera file {path}",
        )
    else:
        raise ValueError(
            f"camera file {path}: malformed K, expected a key 'K', 'cam_K' or fx/fy/cx/cy "
            f"(keys: {sorted(raw)})"
        )
    size = None
    if "height" in raw and "width" in raw:
        h, w = raw["height"], raw["width"]
        ok = lambda v: isinstance(v, int | float) and not isinstance(v, bool) and v > 0
        if not (ok(h) and ok(w) and float(h).is_integer() and float(w).is_integer()):
            raise ValueError(
                f"camera file {path}: height and width must be positive integers, got {h!r}, {w!r}"
            )
        size = (int(h), int(w))
    return K, size


@dataclass
class GroundTruth:
    """Instances to draw in red: obj_id (n,) int, R (n, 3, 3), t (n, 3) metres."""

    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray


def load_ground_truth(path: str | Path, im_id: int | None = None) -> GroundTruth:
    """Ground truth from a list of scene_gt records or a whole scene_gt.json (mm -> m)."""
    from jaxpose.data.bop import parse_gt_entry

    path = Path(path)
    raw = _read_json(path, "ground-truth file")
    if isinstance(raw, dict):
        raw = _pick_image(raw, im_id, path, "ground-truth file")
    if not isinstance(raw, list):
        raise ValueError(f"ground-truth file {path}: expected a list of scene_gt records")
    ids, Rs, ts = [], [], []
    for g, entry in enumerate(raw):
        obj_id, R, t = parse_gt_entry(entry, f"ground-truth file {path} instance {g}")
        ids.append(obj_id)
        Rs.append(R)
        ts.append(t)
    return GroundTruth(
        np.asarray(ids, np.int64),
        np.asarray(Rs, np.float64).reshape(-1, 3, 3),
        np.asarray(ts, np.float64).reshape(-1, 3),
    )


def bop_scene_files(image_path: Path) -> tuple[Path, Path, int] | None:
    """(scene_camera.json, scene_gt.json, im_id) if the image sits in a BOP scene's rgb/."""
    if image_path.parent.name not in ("rgb", "gray") or not image_path.stem.isdigit():
        return None
    scene = image_path.parent.parent
    return scene / "scene_camera.json", scene / "scene_gt.json", int(image_path.stem)


# ----------------------------------------------------------------------------- drawing


def project_boxes(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Projected 3D box corners: K (3, 3), R (n, 3, 3), t (n, 3) m, bbox (n, 3) m ->
    uv (n, 8, 2) float64 pixels, valid (n, 8) bool (in front of the camera)."""
    corners = geometry.box_corners(
        np.asarray(bbox_min, np.float32), np.asarray(bbox_max, np.float32)
    )
    n = corners.shape[0]
    K_b = np.broadcast_to(np.asarray(K, np.float32), (n, 3, 3))
    uv, valid = geometry.project_box(
        K_b, np.asarray(R, np.float32), np.asarray(t, np.float32), corners
    )
    return np.asarray(uv, np.float64), np.asarray(valid, bool)


def _pt(p: np.ndarray) -> tuple[int, int]:
    p = np.clip(np.round(p), -_MAX_PX, _MAX_PX)
    return int(p[0]), int(p[1])


def draw_box(
    image: np.ndarray,
    uv: np.ndarray,
    valid: np.ndarray | None = None,
    color: tuple[int, int, int] = CYAN,
    thickness: int = 2,
) -> np.ndarray:
    """Draw one projected box in place: uv (8, 2) pixels (corner order of geometry.box_corners),
    valid (8,) corners in front of the camera (edges touching others are skipped). Corners get
    filled dots, so the colour sits exactly on the projected corner pixels (no antialiasing)."""
    valid = np.ones(8, bool) if valid is None else np.asarray(valid, bool)
    h, w = image.shape[:2]
    for a, b in BOX_EDGES:
        if valid[a] and valid[b]:
            ok, p, q = cv2.clipLine((0, 0, w, h), _pt(uv[a]), _pt(uv[b]))
            if ok:
                cv2.line(image, p, q, color, thickness, cv2.LINE_8)
    for k in range(8):
        if valid[k]:
            cv2.circle(image, _pt(uv[k]), thickness, color, -1, cv2.LINE_8)
    return image


def draw_outline(
    image: np.ndarray, mask: np.ndarray, color: tuple[int, int, int] = GREEN, thickness: int = 1
) -> np.ndarray:
    """Draw the outer contour of a binary mask (H, W) in place."""
    contours, _ = cv2.findContours(
        np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    cv2.drawContours(image, contours, -1, color, thickness, cv2.LINE_8)
    return image


def render_masks(
    objects: ObjectSet, obj_idx: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, hw
) -> np.ndarray:
    """Silhouettes (n, H, W) bool of the objects rendered at their poses in the full image."""
    from renderers import render

    n = len(obj_idx)
    if n == 0:
        return np.zeros((0, *hw), bool)
    out = render(
        objects.meshes,
        jnp.asarray(obj_idx, jnp.int32),
        jnp.asarray(R, jnp.float32),
        jnp.asarray(t, jnp.float32),
        jnp.broadcast_to(jnp.asarray(K, jnp.float32), (n, 3, 3)),
        height=int(hw[0]),
        width=int(hw[1]),
        antialias=False,
    )
    return np.asarray(out.tri_id) >= 0


def line_thickness(hw: tuple[int, ...]) -> int:
    """Box line width for an image size: 2 px at 480 x 640, 1 px for small images."""
    return max(1, round(min(hw[0], hw[1]) / 240))


def _label(
    image: np.ndarray,
    text: str,
    xy: tuple[int, int],
    color,
    scale: float = 0.35,
    background: tuple[int, int, int] | None = None,
    avoid: list[tuple[int, int, int, int]] | None = None,
) -> tuple[int, int, int, int]:
    """Text with its baseline at xy (kept inside the image); on a filled `background` box, so
    it reads on any image. avoid: boxes (x0, y0, x1, y1) of labels already drawn; the text moves
    up (then down) a line at a time until it covers none of them, and its box is appended.
    Returns the box the text covers."""
    h, w = image.shape[:2]
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = int(np.clip(xy[0], 1, max(w - tw - 1, 1)))
    y = int(np.clip(xy[1], th + 1, h - base - 1))

    def box(y_):
        return (x - 1, y_ - th - 1, x + tw, y_ + base)

    def free(b):
        return all(b[2] < a[0] or a[2] < b[0] or b[3] < a[1] or a[3] < b[1] for a in avoid)

    if avoid:
        step, lines = th + base + 2, range(1, h // (th + base + 2) + 1)
        shifts = [0, *(-k * step for k in lines), *(k * step for k in lines)]  # up, then down
        y = next((y + d for d in shifts if th + 1 <= y + d <= h - base - 1 and free(box(y + d))), y)
    b = box(y)
    if background is not None:
        cv2.rectangle(image, b[:2], b[2:], background, -1)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)
    if avoid is not None:
        avoid.append(b)
    return b


def _font_scale(hw: tuple[int, ...]) -> float:
    """Label text size: 0.4 (about 9 px high) up to 320 px, then growing with the image."""
    return max(0.4, 0.3 * min(hw[0], hw[1]) / 240)


def legend_entries(
    ground_truth: bool, iterations: int, outline: bool = True
) -> list[tuple[tuple[int, int, int], str]]:
    """(colour, text) of what `draw_poses` drew, for `add_legend`: iterations 0 means the
    cyan boxes are PPN's poses (there is nothing refined)."""
    entries = [(RED, "ground truth")] if ground_truth else []
    if iterations > 0:
        entries.append((YELLOW, "PPN"))
        entries.append((CYAN, f"refined ({iterations} it.)"))
    else:
        entries.append((CYAN, "PPN (no refinement)"))
    if outline:
        entries.append((GREEN, "render at " + ("refined" if iterations > 0 else "PPN") + " pose"))
    return entries


def add_legend(
    image: np.ndarray, entries: Sequence[tuple[tuple[int, int, int], str]]
) -> np.ndarray:
    """`image` (H, W, 3) uint8 with a dark bar under it, so nothing of the image is covered:
    per entry a line of its colour, then its text in white; entries wrap to further rows."""
    w = image.shape[1]
    scale = _font_scale(image.shape)
    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    row_h, pad, swatch, lw = th + base + 6, 6, max(12, 3 * th), max(2, round(th / 3))
    rows: list[list[tuple[int, tuple[int, int, int], str]]] = [[]]
    x = pad
    for color, text in entries:
        width = swatch + 4 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
        if rows[-1] and x + width > w:
            rows.append([])
            x = pad
        rows[-1].append((x, color, text))
        x += width + 2 * pad
    bar = np.empty((len(rows) * row_h + 4, w, 3), np.uint8)
    bar[:] = LEGEND_BACKGROUND
    for r, row in enumerate(rows):
        y = r * row_h + th + 5  # text baseline
        for x0, color, text in row:
            cv2.line(bar, (x0, y - th // 2), (x0 + swatch, y - th // 2), color, lw, cv2.LINE_8)
            _label(bar, text, (x0 + swatch + 4, y), (255, 255, 255), scale)
    return np.concatenate([image, bar], axis=0)


def draw_poses(
    image: np.ndarray,
    K: np.ndarray,
    objects: ObjectSet,
    pred_obj_idx: np.ndarray,
    pred_R: np.ndarray,
    pred_t: np.ndarray,
    gt_obj_idx: np.ndarray | None = None,
    gt_R: np.ndarray | None = None,
    gt_t: np.ndarray | None = None,
    labels: Sequence[str] | None = None,
    outline: bool = True,
    thickness: int | None = None,
    init_R: np.ndarray | None = None,
    init_t: np.ndarray | None = None,
    tint: float = 0.3,
) -> np.ndarray:
    """The overlay: a copy of `image` (H, W, 3) uint8 RGB with, bottom to top: the silhouettes
    of the predictions rendered at their poses tinted green (`tint`: the blend weight),
    ground-truth boxes (red), PPN's boxes (yellow, thinner), predicted boxes (cyan), the
    silhouettes' outlines (green, half the box line width, at least 1 px) and the labels (on
    black).

    The outline goes over the boxes because for a box-shaped object the silhouette's border
    is the projected box's outer edges: drawn under them, the box lines cover it entirely.
    pred_*: n predictions (obj_idx into `objects`, R (n, 3, 3), t (n, 3) m); init_R / init_t:
    the same predictions' poses before refinement (PPN), optional; gt_*: ground truth,
    optional. labels: one text per prediction, drawn above its box. thickness: box line width
    (default `line_thickness` of the image size). The legend is `add_legend`'s."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    out = np.ascontiguousarray(image.copy())
    thickness = line_thickness(out.shape) if thickness is None else thickness
    font = _font_scale(out.shape)
    bmin = np.asarray(objects.meshes.bbox_min)
    bmax = np.asarray(objects.meshes.bbox_max)
    pred_obj_idx = np.asarray(pred_obj_idx, np.int64).reshape(-1)
    masks = np.zeros((0, *out.shape[:2]), bool)
    if outline and len(pred_obj_idx):
        masks = render_masks(objects, pred_obj_idx, pred_R, pred_t, K, out.shape[:2])
        inside = masks.any(0)
        out[inside] = np.round(
            (1.0 - tint) * out[inside] + tint * np.asarray(GREEN, np.float64)
        ).astype(np.uint8)
    if gt_obj_idx is not None and len(gt_obj_idx):
        gi = np.asarray(gt_obj_idx, np.int64).reshape(-1)
        uv, valid = project_boxes(K, gt_R, gt_t, bmin[gi], bmax[gi])
        for k in range(len(gi)):
            draw_box(out, uv[k], valid[k], RED, thickness)
    if init_R is not None and len(pred_obj_idx):
        uv, valid = project_boxes(K, init_R, init_t, bmin[pred_obj_idx], bmax[pred_obj_idx])
        for k in range(len(pred_obj_idx)):
            draw_box(out, uv[k], valid[k], YELLOW, max(1, thickness - 1))
    boxes = []
    if len(pred_obj_idx):
        uv, valid = project_boxes(K, pred_R, pred_t, bmin[pred_obj_idx], bmax[pred_obj_idx])
        boxes = list(zip(uv, valid, strict=True))
        for uv_k, valid_k in boxes:
            draw_box(out, uv_k, valid_k, CYAN, thickness)
    for m in masks:
        draw_outline(out, m, GREEN, max(1, thickness // 2))
    drawn: list[tuple[int, int, int, int]] = []  # labels never cover one another
    for k, (uv_k, valid_k) in enumerate(boxes):
        if labels is not None and valid_k.any():
            top = uv_k[valid_k]
            xy = _pt(top[np.argmin(top[:, 1])] - (0, 4))
            _label(out, labels[k], xy, CYAN, font, background=LABEL_BACKGROUND, avoid=drawn)
    return out


# ----------------------------------------------------------------------------- prediction


def predict_image(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    image: np.ndarray,
    K: np.ndarray,
    iterations: int | None = None,
    with_records: bool = False,
) -> tuple[Any, StepRecord | None]:
    """Run the estimator on one uint8 RGB image (H, W, 3) with K (3, 3); returns the Poses of
    that image as numpy (R (D, 3, 3), t (D, 3), obj_idx, score, valid (D,), R_iters, t_iters)
    and, with_records, the refinement's StepRecords of its D instances (T, D, ...) as numpy
    (else None)."""
    iterations = model.cfg.pipeline.iterations if iterations is None else iterations
    run = jitted_estimator(model, iterations, with_records)
    out = run(variables, objects, jnp.asarray(K, jnp.float32), np.asarray(image)[None])
    poses, records = out if with_records else (out, None)
    poses = jax.tree.map(lambda x: np.asarray(x)[0], jax.device_get(poses))
    if records is not None:  # one image: its instances are the N = D of the records
        records = jax.tree.map(np.asarray, jax.device_get(records))
    return poses, records


def marn_views(records: StepRecord, d: int) -> dict[str, np.ndarray | None]:
    """What MARN saw at each iteration of instance d (`predict_image`'s records of one image):
    render, real (T, s, s, 3) float32 [0, 1]; flow (T, s, s, 2) px or None; attention
    (T, s, s, N) or None (None: the variant has no such output)."""

    def out(x):  # refine_step fills an output the variant lacks with zeros (N, 1, 1, k)
        x = np.asarray(x[:, d], np.float32)
        return None if x.shape[1:3] == (1, 1) else x

    return {
        "render": np.asarray(records.rendered[:, d], np.float32),
        "real": np.asarray(records.real[:, d], np.float32),
        "flow": out(records.marn["flow"]),
        "attention": out(records.marn["attention"]),
    }


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(x) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def flow_to_rgb(flow: np.ndarray) -> np.ndarray:
    """(h, w, 2) pixels -> uint8 RGB: hue = direction, value = magnitude / its max."""
    mag, ang = cv2.cartToPolar(flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32))
    hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang * 90.0 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = _to_u8(mag / max(float(mag.max()), 1e-6))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def attention_to_rgb(a: np.ndarray, under: np.ndarray) -> np.ndarray:
    """(h, w) attention map -> uint8 RGB: jet colour map of a / max(a), half over `under`."""
    heat = cv2.applyColorMap(_to_u8(a / max(float(a.max()), 1e-12)), cv2.COLORMAP_JET)[..., ::-1]
    return cv2.addWeighted(heat, 0.6, under, 0.4, 0.0)


def compose_strip(
    views: dict[str, np.ndarray | None], tile: int = 128, title: str = ""
) -> np.ndarray:
    """One row per iteration: render | real | blend | flow | attention maps (each `tile` px)."""
    n = views["render"].shape[0]

    def up(x):
        return cv2.resize(x, (tile, tile), interpolation=cv2.INTER_NEAREST)

    rows, header = [], ["render", "real crop", "blend"]
    if views["flow"] is not None:
        header.append("flow")
    if views["attention"] is not None:
        header += [f"attention {k + 1}" for k in range(views["attention"].shape[-1])]
    for k in range(n):
        rend, real = _to_u8(views["render"][k]), _to_u8(views["real"][k])
        tiles = [up(rend), up(real), up(cv2.addWeighted(rend, 0.5, real, 0.5, 0.0))]
        if views["flow"] is not None:
            tiles.append(up(flow_to_rgb(views["flow"][k])))
        if views["attention"] is not None:
            att = views["attention"][k]
            tiles += [up(attention_to_rgb(att[..., m], real)) for m in range(att.shape[-1])]
        row = np.concatenate(tiles, axis=1)
        _label(row, f"iter {k + 1}", (2, 12), (255, 255, 0))
        rows.append(row)
    strip = np.concatenate(rows, axis=0)
    bar = np.zeros((18, strip.shape[1], 3), np.uint8)
    for c, name in enumerate(header):
        _label(bar, name, (c * tile + 2, 13), (255, 255, 255))
    if title:
        title_bar = np.zeros((18, strip.shape[1], 3), np.uint8)
        _label(title_bar, title, (2, 13), CYAN)
        bar = np.concatenate([title_bar, bar], axis=0)
    return np.concatenate([bar, strip], axis=0)


# ----------------------------------------------------------------------------- CLI


def _parse(argv: Sequence[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.predict",
        description="Estimate poses in one image and draw them (cyan refined predictions, "
        "yellow PPN's, red ground truth, green render at the refined pose; a legend under it).",
    )
    p.add_argument("--checkpoint", required=True, help="run folder of jaxpose.train")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="image file (PNG / JPEG)")
    src.add_argument("--sample", type=int, help="sample index of the run's held-out split")
    p.add_argument("--camera", default=None, help="camera JSON with K (see module docstring)")
    p.add_argument("--gt", default=None, help="ground truth: scene_gt records or scene_gt.json")
    p.add_argument("--im-id", type=int, default=None, help="image id in scene-level JSON files")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations")
    p.add_argument("--out", required=True, help="overlay image to write (PNG)")
    p.add_argument("--strip", default=None, help="also write MARN's crops per iteration here")
    p.add_argument("--json", default=None, help="also write the poses as JSON here")
    p.add_argument("--no-outline", action="store_true", help="no rendered silhouettes")
    args = p.parse_args(argv)
    if args.iterations is not None and args.iterations < 0:
        p.error("--iterations must be >= 0")
    if not Path(args.checkpoint).is_dir():
        p.error(f"--checkpoint: folder {args.checkpoint} does not exist")
    return p, args


def _inputs(args) -> tuple[np.ndarray | None, np.ndarray | None, GroundTruth | None]:
    """Image, K and ground truth of --image / --camera / --gt, checked before any model loads."""
    if args.image is None:
        return None, None, None
    path = Path(args.image)
    image = read_image(path)
    bop = bop_scene_files(path)
    im_id = args.im_id if args.im_id is not None else (bop[2] if bop else None)
    if args.camera is not None:
        K, size = load_camera(args.camera, im_id)
    elif bop is not None and bop[0].is_file():
        K, size = load_camera(bop[0], im_id)
    else:
        raise ValueError(f"--camera is needed for {path} (no BOP scene_camera.json next to it)")
    if size is not None and size != image.shape[:2]:
        raise ValueError(f"image {path} is {image.shape[:2]}, its camera file says {size} (h, w)")
    h, w = image.shape[:2]
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise ValueError(
            f"the camera's principal point ({cx:g}, {cy:g}) lies outside the {w} x {h} image "
            f"{path}: a camera file for another image size?"
        )
    gt = None
    if args.gt is not None:
        gt = load_ground_truth(args.gt, im_id)
    elif bop is not None and bop[1].is_file():
        gt = load_ground_truth(bop[1], im_id)
    return image, K, gt


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser, args = _parse(argv)
    try:
        image, K, gt = _inputs(args)
        cfg, variables, objects, test_ds, step = load_trained(args.checkpoint, args.step)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        parser.error(str(e))
    if args.sample is not None:
        if not 0 <= args.sample < len(test_ds):
            parser.error(f"--sample {args.sample}: the held-out split has {len(test_ds)} samples")
        s = test_ds[args.sample]
        image, K = s.rgb, s.K
        gt = GroundTruth(s.instances.obj_id, s.instances.R, s.instances.t)
    obj_ids = [int(o) for o in test_ds.obj_ids]
    names = {int(o): test_ds.models_info[o].name for o in obj_ids}
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    poses, records = predict_image(
        model, variables, objects, image, K, args.iterations, with_records=args.strip is not None
    )
    keep = np.flatnonzero(poses.valid)
    labels = [f"{names[obj_ids[poses.obj_idx[d]]]} {poses.score[d]:.2f}" for d in keep]
    gt_args = {}
    if gt is not None:
        known = np.isin(gt.obj_id, obj_ids)
        if not known.all():
            print(f"ground truth: skipping objects {sorted(set(gt.obj_id[~known]))} the model "
                  f"does not know", file=sys.stderr)  # fmt: skip
        gt_args = dict(
            gt_obj_idx=np.array([obj_ids.index(int(o)) for o in gt.obj_id[known]], np.int64),
            gt_R=gt.R[known],
            gt_t=gt.t[known],
        )
    n_iter = poses.R_iters.shape[1] - 1
    init = dict(init_R=poses.R_iters[keep, 0], init_t=poses.t_iters[keep, 0]) if n_iter else {}
    overlay = draw_poses(
        image, K, objects, poses.obj_idx[keep], poses.R[keep], poses.t[keep],
        labels=labels, outline=not args.no_outline, **gt_args, **init,
    )  # fmt: skip
    entries = legend_entries(len(gt_args.get("gt_obj_idx", ())) > 0, n_iter, not args.no_outline)
    written = [write_image(args.out, add_legend(overlay, entries))]
    record = {
        "checkpoint": str(args.checkpoint),
        "step": step,
        "image": args.image if args.image is not None else f"sample {args.sample}",
        "K": np.asarray(K, np.float64).tolist(),
        "detections": [
            {
                "obj_id": obj_ids[int(poses.obj_idx[d])],
                "name": names[obj_ids[int(poses.obj_idx[d])]],
                "score": float(poses.score[d]),
                "R": np.asarray(poses.R[d], np.float64).tolist(),
                "t_m": np.asarray(poses.t[d], np.float64).tolist(),
                "t_m_iters": np.asarray(poses.t_iters[d], np.float64).tolist(),
            }
            for d in keep
        ],
    }
    if args.strip is not None:
        strips = []
        for d, label in zip(keep, labels, strict=True):
            if n_iter == 0:
                break
            strips.append(compose_strip(marn_views(records, d), title=label))
        if not strips:
            parser.error("--strip: no valid detection with refinement iterations to show")
        width = max(s.shape[1] for s in strips)
        strips = [np.pad(s, ((0, 4), (0, width - s.shape[1]), (0, 0))) for s in strips]
        written.append(write_image(args.strip, np.concatenate(strips, axis=0)))
    if args.json is not None:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(record, indent=1))
        written.append(Path(args.json))
    for det in record["detections"]:
        t = ", ".join(f"{v:.3f}" for v in det["t_m"])
        print(f"{det['name']} (obj {det['obj_id']}): score {det['score']:.3f}, t = ({t}) m")
    if not record["detections"]:
        print("no detections", file=sys.stderr)
    print("wrote " + ", ".join(str(p) for p in written))
    return record


def cli() -> None:
    """The `jaxpose-predict` console script: `main` without its return value, which the
    script's wrapper would hand to sys.exit (printed, exit status 1)."""
    main()


if __name__ == "__main__":
    main()
