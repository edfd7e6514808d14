"""Reader for datasets in the BOP format (bop_toolkit docs/bop_datasets_format.md).

    ds = BopDataset("data/bop/lmo", split="test", preset="lmo",
                    targets_file="test_targets_bop19.json")
    s = ds[0]            # Sample: rgb uint8 (H, W, 3), K, per-instance obj_id, R, t (m), masks
    ds.objects[0]        # ObjectInfo: diameter_m, bbox_min_m, symmetries in metres

Units are converted once, here: BOP stores translations and models in millimetres, we return
metres; rotations are row-wise 9-vectors (`cam_R_m2c`), poses map model to camera.

Lazy: the constructor reads `models_info.json` and each scene's `scene_gt.json` (to know which
images exist and what they show); `scene_camera.json` and `scene_gt_info.json` are read on first
use of a scene, images and masks on `__getitem__`. Thread-safe, so loader workers may share one
instance. Every error names the file, and the scene and image id where one is involved.
"""

from __future__ import annotations

import json
import os
import threading
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = [
    "LINEMOD_K",
    "PRESETS",
    "BopDataset",
    "BopFormatError",
    "Instances",
    "ObjectInfo",
    "Preset",
    "Sample",
    "SceneWriter",
    "canonical_pose",
    "format_gt_entry",
    "load_models_info",
    "parse_cam_K",
    "parse_gt_entry",
    "resolve_inside",
]


class BopFormatError(ValueError):
    """A BOP file is malformed or inconsistent; the message names the file, key and ids."""


# ----------------------------------------------------------------------------- presets


@dataclass(frozen=True)
class Preset:
    """Object ids, names and symmetric ids of a benchmark, and its default splits."""

    name: str
    obj_ids: tuple[int, ...]
    names: dict[int, str]
    symmetric_ids: tuple[int, ...]
    train_split: str
    test_split: str
    targets_file: str | None = "test_targets_bop19.json"


_LM_NAMES = {
    1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup",
    8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron",
    14: "lamp", 15: "phone",
}  # fmt: skip
_YCBV_NAMES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box",
    4: "005_tomato_soup_can", 5: "006_mustard_bottle", 6: "007_tuna_fish_can",
    7: "008_pudding_box", 8: "009_gelatin_box", 9: "010_potted_meat_can", 10: "011_banana",
    11: "019_pitcher_base", 12: "021_bleach_cleanser", 13: "024_bowl", 14: "025_mug",
    15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors", 18: "040_large_marker",
    19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}  # fmt: skip
_SYNTH_NAMES = {1: "lblock", 2: "mug", 3: "drill", 4: "duck", 5: "hammer", 6: "dice",
                7: "bowl", 8: "box"}  # fmt: skip

# LINEMOD: the 13 objects of the paper's evaluation (bowl 3 and cup 7 are left out as usual);
# the symmetric ones are eggbox 10 and glue 11 (bop_toolkit also lists 3 and 7). BOP ships
# `train_pbr` and `test` for lm; the paper's real-image training split is not part of BOP.
# YCB-V: BOP's `train_real` is the 80 training videos, `train_synt` the 80k synthetic images
# the paper adds (PoseCNN's), `test` the keyframes of the 12 BOP test videos.
PRESETS: dict[str, Preset] = {
    "lm": Preset("lm", (1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15), _LM_NAMES, (10, 11),
                 "train_pbr", "test"),
    "lmo": Preset("lmo", (1, 5, 6, 8, 9, 10, 11, 12), _LM_NAMES, (10, 11), "train_pbr", "test"),
    "ycbv": Preset("ycbv", tuple(range(1, 22)), _YCBV_NAMES, (1, 13, 14, 16, 18, 19, 20, 21),
                   "train_real", "test"),
    "synthetic": Preset("synthetic", tuple(range(1, 9)), _SYNTH_NAMES, (7, 8), "train", "test"),
}  # fmt: skip

# LINEMOD's intrinsics (BOP lm camera.json), pixels, for 480 x 640 images.
LINEMOD_K = np.array(
    [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]], np.float64
)


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class ObjectInfo:
    """One model's `models_info.json` record, in metres.

    symmetries_discrete: (k, 4, 4) float32 object-frame transforms (t in m);
    symmetries_continuous: tuple of (axis (3,), offset (3,) m) pairs; symmetric: the preset's
    symmetric-object flag (ADD-S), else whether any symmetry is listed.
    """

    obj_id: int
    name: str
    diameter_m: float
    bbox_min_m: np.ndarray
    bbox_size_m: np.ndarray
    symmetries_discrete: np.ndarray
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...]
    symmetric: bool

    @property
    def bbox_max_m(self) -> np.ndarray:
        return self.bbox_min_m + self.bbox_size_m


@dataclass
class Instances:
    """The n annotated object instances of one image, metres.

    obj_id int32 (n,); R float32 (n, 3, 3) and t float32 (n, 3) m (model to camera);
    mask_visib bool (n, H, W), or None when masks are not loaded; visib_fract float32 (n,);
    bbox_visib int32 (n, 4) as x, y, w, h (-1 where invisible); gt_idx int32 (n,): each
    instance's position in its image's `scene_gt.json` list (names its mask files).
    """

    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray
    mask_visib: np.ndarray | None
    visib_fract: np.ndarray
    bbox_visib: np.ndarray
    gt_idx: np.ndarray

    def __len__(self) -> int:
        return int(self.obj_id.shape[0])

    def select(self, idx: np.ndarray) -> Instances:
        """The instances at positions idx (an index array or a boolean mask)."""
        return Instances(
            **{
                f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[idx]
                for f in fields(self)
            }
        )


@dataclass
class Sample:
    """One image and its instances: rgb uint8 (H, W, 3); K float32 (3, 3) pixels."""

    scene_id: int
    im_id: int
    rgb: np.ndarray
    K: np.ndarray
    instances: Instances


# ----------------------------------------------------------------------------- parsing


def resolve_inside(root: str | os.PathLike, rel: str | os.PathLike, what: str) -> Path:
    """root / rel, refusing absolute paths and `..` that leave root (lexically: symlinked
    folders inside a dataset stay allowed)."""
    rel = os.fspath(rel)
    if os.path.isabs(rel):
        raise BopFormatError(f"{what}: {rel!r} must be a path inside {root}, not absolute")
    norm = os.path.normpath(rel)
    if norm == ".." or norm.startswith(".." + os.sep):
        raise BopFormatError(f"{what}: {rel!r} leaves the dataset root {root}")
    return Path(root) / norm


def _read_json(path: Path, where: str = "") -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"missing BOP file {path}{where}")
    try:
        with open(path) as fh:
            return json.load(fh)
    except json.JSONDecodeError as e:
        raise BopFormatError(f"{path}: not valid JSON ({e}){where}") from None


def _floats(value: Any, n: int, what: str) -> np.ndarray:
    try:  # no dtype here: numbers written as strings ("572.4") are malformed, not converted
        a = np.asarray(value)
    except (TypeError, ValueError):
        a = np.asarray(None)
    if a.dtype.kind not in "iuf":
        raise BopFormatError(f"{what}: expected {n} numbers, got {value!r}")
    a = a.astype(np.float64).reshape(-1)
    if a.shape != (n,):
        raise BopFormatError(f"{what}: expected {n} numbers, got {a.size}: {value!r}")
    if not np.all(np.isfinite(a)):
        raise BopFormatError(f"{what}: non-finite value in {value!r}")
    return a


def _key(d: Any, key: str, what: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise BopFormatError(f"{what}: missing key {key!r}")
    return d[key]


def _int_key(d: Any, key: str, what: str) -> int:
    value = _key(d, key, what)
    if not isinstance(value, int) or isinstance(value, bool):
        raise BopFormatError(f"{what}: {key} must be an integer, got {value!r}")
    return value


def parse_cam_K(value: Any, what: str) -> np.ndarray:
    """`cam_K` (9 floats, row-wise) -> K float32 (3, 3); checks focal lengths > 0."""
    K = _floats(value, 9, what).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], (0, 0, 1)):
        raise BopFormatError(f"{what}: not an intrinsics matrix [fx s cx; 0 fy cy; 0 0 1]: {value}")
    return K.astype(np.float32)


def parse_gt_entry(entry: Any, what: str) -> tuple[int, np.ndarray, np.ndarray]:
    """One `scene_gt.json` record -> (obj_id, R float32 (3, 3), t float32 (3,) metres)."""
    obj_id = _key(entry, "obj_id", what)
    if not isinstance(obj_id, int) or isinstance(obj_id, bool):
        raise BopFormatError(f"{what}: obj_id must be an integer, got {obj_id!r}")
    R9 = _floats(_key(entry, "cam_R_m2c", what), 9, f"{what} cam_R_m2c")
    t_mm = _floats(_key(entry, "cam_t_m2c", what), 3, f"{what} cam_t_m2c")
    R, t = _pose_arrays(R9[None], t_mm[None])
    return obj_id, R[0], t[0]


def _pose_arrays(R9: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 9) row-wise rotations and (N, 3) mm translations (float64) -> float32 R, t in m."""
    return R9.reshape(-1, 3, 3).astype(np.float32), (t_mm / 1000.0).astype(np.float32)


def format_gt_entry(obj_id: int, R: np.ndarray, t_m: np.ndarray) -> dict:
    """The `scene_gt.json` record of a pose (R row-wise, t in mm), inverse of parse_gt_entry."""
    return {
        "cam_R_m2c": [float(x) for x in np.asarray(R, np.float32).ravel()],
        "cam_t_m2c": [float(x) for x in np.asarray(t_m, np.float64).ravel() * 1000.0],
        "obj_id": int(obj_id),
    }


def load_models_info(
    path: str | os.PathLike, names: dict[int, str] | None = None, symmetric_ids=None
) -> dict[int, ObjectInfo]:
    """Parses `models_info.json` (mm) into ObjectInfo records (m), keyed by object id."""
    path = Path(path)
    raw = _read_json(path)
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected an object keyed by object id")
    out = {}
    for key, rec in raw.items():
        what = f"{path} object {key}"
        try:
            obj_id = int(key)
        except ValueError:
            raise BopFormatError(f"{what}: object ids must be integers") from None
        diameter = _floats(_key(rec, "diameter", what), 1, f"{what} diameter")[0]
        lo = np.array(
            [_floats(_key(rec, f"min_{a}", what), 1, f"{what} min_{a}")[0] for a in "xyz"]
        )
        size = np.array(
            [_floats(_key(rec, f"size_{a}", what), 1, f"{what} size_{a}")[0] for a in "xyz"]
        )
        sym_d = []
        for k, T in enumerate(rec.get("symmetries_discrete", [])):
            T = _floats(T, 16, f"{what} symmetries_discrete[{k}]").reshape(4, 4).copy()
            T[:3, 3] /= 1000.0
            sym_d.append(T)
        sym_c = []
        for k, s in enumerate(rec.get("symmetries_continuous", [])):
            w = f"{what} symmetries_continuous[{k}]"
            axis = _floats(_key(s, "axis", w), 3, f"{w} axis")
            offset = _floats(_key(s, "offset", w), 3, f"{w} offset") / 1000.0
            sym_c.append((axis.astype(np.float32), offset.astype(np.float32)))
        if symmetric_ids is None:
            symmetric = bool(sym_d or sym_c)
        else:
            symmetric = obj_id in symmetric_ids
        out[obj_id] = ObjectInfo(
            obj_id=obj_id,
            name=(names or {}).get(obj_id, f"obj_{obj_id:06d}"),
            diameter_m=float(diameter) / 1000.0,
            bbox_min_m=(lo / 1000.0).astype(np.float32),
            bbox_size_m=(size / 1000.0).astype(np.float32),
            symmetries_discrete=np.asarray(sym_d, np.float32).reshape(-1, 4, 4),
            symmetries_continuous=tuple(sym_c),
            symmetric=symmetric,
        )
    return out


_JPEG_SOI, _PNG_SIGNATURE = b"\xff\xd8", b"\x89PNG\r\n\x1a\n"


def _jpeg_problem(data: bytes) -> str | None:
    """Why the JPEG bytes are incomplete, or None if their marker structure reaches EOI.

    Walks the segments from SOI (each names its length) and, after every SOS, the entropy-coded
    data up to the next marker (there 0xFF is only ever followed by 0x00 stuffing or a restart
    marker RST0-7), until EOI (0xFFD9). A file cut anywhere runs out of bytes first. Looking
    for 0xFFD9 at the end alone would reject valid files with bytes after EOI (some cameras
    append data) and accept a cut file whose EXIF thumbnail ends in its own EOI. libjpeg
    itself only warns on stderr ("Premature end of JPEG file") and returns the decoded part
    with the rest grey. Flipped bits inside the entropy-coded data are not detectable: JPEG
    has no checksum.
    """
    n, pos = len(data), 2
    while True:
        if pos + 2 > n:
            return "truncated: the file ends before the end-of-image marker"
        if data[pos] != 0xFF:
            return f"corrupt: no segment marker at byte {pos}"
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker == 0xD9:
            return None
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length field
            pos += 2
            continue
        if pos + 4 > n:
            return "truncated: the file ends inside a segment header"
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if length < 2:
            return f"corrupt: segment 0xFF{marker:02X} at byte {pos} has length {length}"
        pos += 2 + length
        if marker == 0xDA:
            while True:
                pos = data.find(b"\xff", pos)
                if pos < 0 or pos + 1 >= n:
                    return "truncated: the file ends inside the compressed image data"
                nxt = data[pos + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    pos += 2
                elif nxt == 0xFF:
                    pos += 1
                else:
                    break


def _png_problem(data: bytes) -> str | None:
    """Why the PNG bytes are incomplete or damaged, or None: every chunk (length, type, data,
    CRC-32) must be whole with a matching CRC, the last one IEND. The CRCs also catch flipped
    bits anywhere in the file, which the format (unlike JPEG) makes detectable."""
    n, pos = len(data), len(_PNG_SIGNATURE)
    while pos < n:
        if pos + 12 > n:
            return f"truncated: a chunk header at byte {pos} is cut"
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > n:
            return f"truncated: chunk {kind!r} at byte {pos} needs {end - n} more bytes"
        if zlib.crc32(data[pos + 4 : end - 4]) != int.from_bytes(data[end - 4 : end], "big"):
            return f"corrupt: CRC mismatch in chunk {kind!r} at byte {pos}"
        if kind == b"IEND":
            return None
        pos = end
    return "truncated: no IEND chunk"


def image_file_problem(data: bytes) -> str | None:
    """Why the bytes of a JPEG / PNG file cannot be decoded whole (truncated, corrupt), or None;
    None for other formats, which OpenCV judges when it decodes them."""
    if not data:
        return "empty file"
    if data.startswith(_JPEG_SOI):
        return _jpeg_problem(data)
    if data.startswith(_PNG_SIGNATURE):
        return _png_problem(data)
    return None


def _read_image(path: Path, flags: int, where: str, alt: str = "") -> np.ndarray:
    """Decodes an image file, refusing truncated or damaged JPEG / PNG files (`_jpeg_problem`,
    `_png_problem`) instead of returning the part that decodes. Other formats: as OpenCV reads
    them."""
    if not path.is_file():
        raise FileNotFoundError(f"missing image {path}{alt}{where}")
    data = path.read_bytes()
    problem = image_file_problem(data)
    if problem is not None:
        raise BopFormatError(f"{path}: {problem}, cannot decode image{where}")
    im = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if im is None:
        raise BopFormatError(f"{path}: cannot decode image{where}")
    return im


# ----------------------------------------------------------------------------- dataset


@dataclass
class _Scene:
    scene_id: int
    path: Path
    # scene_gt.json as arrays: the rows of image k are [start[k], start[k + 1]).
    im_ids: np.ndarray
    start: np.ndarray
    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray
    camera: dict | None = None
    gt_info: dict | None = None


class BopDataset:
    """A BOP split as a sequence of `Sample`s (see module docstring).

    Args:
      root: dataset folder (holding `models/` and the split folders).
      split: split folder name, e.g. "train_pbr", "train", "train_real", "test"; defaults to
        the preset's training split, else "train".
      obj_ids: objects to keep (instances of others are dropped, images showing none of them are
        skipped); default: the preset's objects, else all of `models_info.json`.
      preset: "lm", "lmo", "ycbv", "synthetic" or a Preset: names, symmetric ids, defaults.
      targets_file: e.g. "test_targets_bop19.json" (inside root): keep only the listed images
        and, in each, the listed objects.
      load_masks: read `mask_visib` PNGs (False: Sample.mask_visib is None).
      min_visib_fract: drop instances less visible than this (scene_gt_info `visib_fract`;
        BOP's test targets use 0.1); images stay listed, possibly with no instance left.
      models_dir: folder of the PLY models and models_info.json, inside root.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | None = None,
        obj_ids: list[int] | tuple[int, ...] | None = None,
        preset: str | Preset | None = None,
        targets_file: str | None = None,
        load_masks: bool = True,
        min_visib_fract: float = 0.0,
        models_dir: str = "models",
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"BOP dataset root {self.root} is not a folder")
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"preset: unknown {preset!r}; known: {sorted(PRESETS)}")
            preset = PRESETS[preset]
        self.preset = preset
        self.split = split or (preset.train_split if preset else "train")
        self.load_masks = load_masks
        self.min_visib_fract = float(min_visib_fract)
        self.models_dir = resolve_inside(self.root, models_dir, "models_dir")
        info = load_models_info(
            self.models_dir / "models_info.json",
            preset.names if preset else None,
            preset.symmetric_ids if preset else None,
        )
        self.models_info = info
        if obj_ids is None:
            obj_ids = preset.obj_ids if preset else sorted(info)
        obj_ids = tuple(int(o) for o in obj_ids)
        for o in obj_ids:
            if o not in info:
                raise ValueError(
                    f"obj_ids: object {o} is not in {self.models_dir / 'models_info.json'} "
                    f"(known: {sorted(info)})"
                )
        if len(set(obj_ids)) != len(obj_ids) or not obj_ids:
            raise ValueError(f"obj_ids: expected distinct object ids, got {obj_ids}")
        self.obj_ids = obj_ids
        self.objects = [info[o] for o in obj_ids]
        self._obj_index = {o: k for k, o in enumerate(obj_ids)}
        self._lock = threading.Lock()

        split_dir = resolve_inside(self.root, self.split, "split")
        if not split_dir.is_dir():
            have = sorted(d.name for d in self.root.iterdir() if d.is_dir())
            raise FileNotFoundError(f"split folder {split_dir} does not exist (folders: {have})")
        scene_dirs = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not scene_dirs:
            raise FileNotFoundError(f"split folder {split_dir} holds no scene folders (000000...)")
        targets = None
        if targets_file is not None:
            targets = self._read_targets(resolve_inside(self.root, targets_file, "targets_file"))
        self._scenes: dict[int, _Scene] = {}
        index = []  # (scene_id, image position in the scene, selected row positions)
        for d in scene_dirs:
            scene = self._read_scene_gt(int(d.name), d)
            self._scenes[scene.scene_id] = scene
            wanted = np.isin(scene.obj_id, obj_ids)
            for k, im_id in enumerate(scene.im_ids):
                rows = np.arange(scene.start[k], scene.start[k + 1])
                rows = rows[wanted[rows]]
                if targets is not None:
                    listed = targets.pop((scene.scene_id, int(im_id)), set())
                    rows = rows[np.isin(scene.obj_id[rows], list(listed))]
                if len(rows):
                    index.append((scene.scene_id, k, rows))
        if targets:
            (s, i), _ = next(iter(targets.items()))
            raise BopFormatError(
                f"{targets_file}: lists scene {s} image {i}, which {split_dir} does not have"
            )
        self._index = index

    # ------------------------------------------------------------------ reading

    def _read_targets(self, path: Path) -> dict[tuple[int, int], set[int]]:
        raw = _read_json(path)
        if not isinstance(raw, list):
            raise BopFormatError(f"{path}: expected a list of targets")
        out: dict[tuple[int, int], set[int]] = {}
        for k, rec in enumerate(raw):
            what = f"{path} entry {k}"
            key = (_int_key(rec, "scene_id", what), _int_key(rec, "im_id", what))
            out.setdefault(key, set()).add(_int_key(rec, "obj_id", what))
        return out

    def _read_scene_gt(self, scene_id: int, path: Path) -> _Scene:
        gt_path = path / "scene_gt.json"
        raw = _read_json(gt_path, f" (scene {scene_id})")
        if not isinstance(raw, dict):
            raise BopFormatError(f"{gt_path}: expected an object keyed by image id")
        for key, entries in raw.items():
            if not key.isdigit():
                raise BopFormatError(f"{gt_path}: image ids must be integers, got {key!r}")
            if not isinstance(entries, list):
                raise BopFormatError(f"{gt_path} image {key}: expected a list of instances")
        items = sorted((int(k), v) for k, v in raw.items())
        im_ids = [i for i, _ in items]
        lists = [v for _, v in items]
        start = np.cumsum([0] + [len(x) for x in lists])
        flat = [e for x in lists for e in x]
        try:  # fast path for well-formed files; the slow path below names the bad record
            objs = np.asarray([e["obj_id"] for e in flat], np.int64)
            R9 = np.asarray([e["cam_R_m2c"] for e in flat]).reshape(len(flat), 9)
            t3 = np.asarray([e["cam_t_m2c"] for e in flat]).reshape(len(flat), 3)
            ok = R9.dtype.kind in "iuf" and t3.dtype.kind in "iuf"  # strings are malformed
            R9, t3 = R9.astype(np.float64), t3.astype(np.float64)
            ok = ok and bool(np.isfinite(R9).all() and np.isfinite(t3).all())
            ok = ok and all(type(e["obj_id"]) is int for e in flat)
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            for k, im_id in enumerate(im_ids):
                for g, e in enumerate(lists[k]):
                    parse_gt_entry(e, f"{gt_path} scene {scene_id} image {im_id} instance {g}")
            raise BopFormatError(f"{gt_path}: malformed records")  # not reached in practice
        unknown = np.flatnonzero(~np.isin(objs, list(self.models_info)))
        if len(unknown):
            r = int(unknown[0])
            k = int(np.searchsorted(start, r, side="right") - 1)
            raise BopFormatError(
                f"{gt_path} scene {scene_id} image {im_ids[k]} instance {r - start[k]}: unknown "
                f"obj_id {objs[r]} (models_info.json has {sorted(self.models_info)})"
            )
        R, t = _pose_arrays(R9, t3)
        return _Scene(
            scene_id, path, np.asarray(im_ids, np.int64), start, objs.astype(np.int32), R, t
        )

    def _scene_json(self, scene: _Scene) -> tuple[dict, dict]:
        with self._lock:
            if scene.camera is None:
                where = f" (scene {scene.scene_id})"
                cam = _read_json(scene.path / "scene_camera.json", where)
                info = _read_json(scene.path / "scene_gt_info.json", where)
                for p, d in (("scene_camera.json", cam), ("scene_gt_info.json", info)):
                    if not isinstance(d, dict):
                        raise BopFormatError(f"{scene.path / p}: expected an object keyed by image")
                # Keyed by int: BOP writes "5", some tools "000005".
                scene.camera = {int(k): v for k, v in cam.items() if k.isdigit()}
                scene.gt_info = {int(k): v for k, v in info.items() if k.isdigit()}
            return scene.camera, scene.gt_info

    # ------------------------------------------------------------------ public

    def __len__(self) -> int:
        return len(self._index)

    def image_ids(self) -> list[tuple[int, int]]:
        """(scene_id, im_id) of every sample, in index order (no file is read)."""
        return [(s, int(self._scenes[s].im_ids[k])) for s, k, _ in self._index]

    def obj_index(self, obj_id: int) -> int:
        """Position of obj_id in `obj_ids` (the class index used for targets)."""
        if obj_id not in self._obj_index:
            raise ValueError(f"obj_id {obj_id} is not one of this dataset's objects {self.obj_ids}")
        return self._obj_index[obj_id]

    def model_path(self, obj_id: int) -> Path:
        """Path of `obj_{id:06d}.ply` (mm); raises if obj_id is unknown or the file is missing."""
        if obj_id not in self.models_info:
            raise ValueError(f"obj_id {obj_id} is not in {self.models_dir / 'models_info.json'}")
        path = self.models_dir / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            raise FileNotFoundError(f"missing model {path} for obj_id {obj_id}")
        return path

    def camera_K(self, i: int) -> np.ndarray:
        """Intrinsics (3, 3) float32 of sample i (reads only scene_camera.json)."""
        scene, k, _ = self._entry(i)
        return self._K(scene, int(scene.im_ids[k]))

    def _entry(self, i: int) -> tuple[_Scene, int, np.ndarray]:
        n = len(self._index)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        s, k, rows = self._index[i]
        return self._scenes[s], k, rows

    def _K(self, scene: _Scene, im_id: int) -> np.ndarray:
        cam, _ = self._scene_json(scene)
        where = f"{scene.path / 'scene_camera.json'} scene {scene.scene_id} image {im_id}"
        rec = cam.get(im_id)
        if rec is None:
            raise BopFormatError(f"{where}: no camera record for this image")
        return parse_cam_K(_key(rec, "cam_K", where), f"{where} cam_K")

    def __getitem__(self, i: int) -> Sample:
        scene, k, rows = self._entry(i)
        im_id = int(scene.im_ids[k])
        where = f" (scene {scene.scene_id} image {im_id})"
        K = self._K(scene, im_id)
        _, gt_info = self._scene_json(scene)
        info_path = scene.path / "scene_gt_info.json"
        infos = gt_info.get(im_id)
        if not isinstance(infos, list):
            raise BopFormatError(f"{info_path}: no list for image {im_id}{where}")
        gt_idx = (rows - scene.start[k]).astype(np.int32)
        visib, bbox = [], []
        for g in gt_idx:
            what = f"{info_path} scene {scene.scene_id} image {im_id} instance {g}"
            if g >= len(infos):
                raise BopFormatError(f"{what}: missing (scene_gt.json has more instances)")
            visib.append(_floats(_key(infos[g], "visib_fract", what), 1, f"{what} visib_fract")[0])
            bbox.append(_floats(_key(infos[g], "bbox_visib", what), 4, f"{what} bbox_visib"))
        keep = np.asarray(visib, np.float64) >= self.min_visib_fract
        rows, gt_idx = rows[keep], gt_idx[keep]
        visib = np.asarray(visib, np.float32).reshape(-1)[keep]
        bbox = np.asarray(bbox, np.float64).reshape(-1, 4)[keep]

        rgb_dir = scene.path / "rgb"
        rgb_path = rgb_dir / f"{im_id:06d}.png"
        if not rgb_path.is_file() and (rgb_dir / f"{im_id:06d}.jpg").is_file():
            rgb_path = rgb_dir / f"{im_id:06d}.jpg"
        bgr = _read_image(rgb_path, cv2.IMREAD_COLOR, where, alt=" (or .jpg)")
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        masks = None
        if self.load_masks:
            h, w = rgb.shape[:2]
            masks = np.zeros((len(gt_idx), h, w), bool)
            for n, g in enumerate(gt_idx):
                p = scene.path / "mask_visib" / f"{im_id:06d}_{g:06d}.png"
                m = _read_image(p, cv2.IMREAD_GRAYSCALE, where)
                if m.shape != (h, w):
                    raise BopFormatError(f"{p}: mask is {m.shape}, image is {(h, w)}{where}")
                masks[n] = m > 127
        instances = Instances(
            obj_id=scene.obj_id[rows].copy(),
            R=scene.R[rows].copy(),
            t=scene.t[rows].copy(),
            mask_visib=masks,
            visib_fract=visib,
            bbox_visib=bbox.round().astype(np.int32),
            gt_idx=gt_idx,
        )
        return Sample(scene.scene_id, im_id, rgb, K, instances)


# ----------------------------------------------------------------------------- writing


def canonical_pose(R: np.ndarray, t_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose exactly as a reader gets it back after `SceneWriter` stored it (float32, m)."""
    _, R, t = parse_gt_entry(format_gt_entry(0, R, t_m), "pose")
    return R, t


def _bbox(mask: np.ndarray) -> list[int]:
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if not len(xs):
        return [-1, -1, -1, -1]
    return [int(xs[0]), int(ys[0]), int(xs[-1] - xs[0] + 1), int(ys[-1] - ys[0] + 1)]


def _write_image(path: Path, image: np.ndarray, params: list[int] | None = None) -> None:
    if not cv2.imwrite(str(path), image, params or []):
        raise OSError(f"could not write {path}")


class SceneWriter:
    """Writes one BOP scene folder: rgb/, depth/, mask/, mask_visib/ and the three JSON files.

    rgb_format "png" (lossless) or "jpg" (as BOP's PBR splits: several times smaller and faster
    to decode); masks and depth are always PNG.

    `add` writes an image's files at once; `close` (or leaving a `with` block) the JSON files.
    Poses go in through `format_gt_entry` (R row-wise, t in mm); scene_gt_info is computed from
    the masks: bbox_obj / bbox_visib (x, y, w, h of the full / visible mask, -1s if empty),
    px_count_all / px_count_valid (with valid depth) / px_count_visib and visib_fract.
    """

    def __init__(
        self,
        split_dir: str | os.PathLike,
        scene_id: int,
        depth_scale: float = 0.1,
        rgb_format: str = "png",
        jpeg_quality: int = 95,
    ):
        if rgb_format not in ("png", "jpg"):
            raise ValueError(f"rgb_format: expected 'png' or 'jpg', got {rgb_format!r}")
        self.path = Path(split_dir) / f"{scene_id:06d}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        self.depth_scale = depth_scale
        self.rgb_format = rgb_format
        self._rgb_params = (
            [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if rgb_format == "jpg" else []
        )
        self.camera: dict[str, dict] = {}
        self.gt: dict[str, list] = {}
        self.gt_info: dict[str, list] = {}

    def add(
        self,
        im_id: int,
        rgb: np.ndarray,
        K: np.ndarray,
        obj_ids: list[int],
        R: np.ndarray,
        t_m: np.ndarray,
        mask: np.ndarray,
        mask_visib: np.ndarray,
        depth_m: np.ndarray | None = None,
    ) -> None:
        """rgb uint8 (H, W, 3); K (3, 3); R (n, 3, 3), t_m (n, 3); mask / mask_visib bool
        (n, H, W) full and visible silhouettes; depth_m (H, W) metres (0 = no depth)."""
        stem = f"{im_id:06d}"
        _write_image(
            self.path / "rgb" / f"{stem}.{self.rgb_format}",
            np.ascontiguousarray(rgb[..., ::-1]),
            self._rgb_params,
        )
        cam = {"cam_K": [float(x) for x in np.asarray(K, np.float64).ravel()]}
        if depth_m is not None:
            d = np.round(np.asarray(depth_m, np.float64) * 1000.0 / self.depth_scale)
            _write_image(
                self.path / "depth" / f"{stem}.png", np.clip(d, 0, 65535).astype(np.uint16)
            )
            cam["depth_scale"] = self.depth_scale
        self.camera[str(im_id)] = cam
        gts, infos = [], []
        for g, obj_id in enumerate(obj_ids):
            m, mv = np.asarray(mask[g], bool), np.asarray(mask_visib[g], bool)
            _write_image(self.path / "mask" / f"{stem}_{g:06d}.png", m.astype(np.uint8) * 255)
            _write_image(
                self.path / "mask_visib" / f"{stem}_{g:06d}.png", mv.astype(np.uint8) * 255
            )
            gts.append(format_gt_entry(obj_id, R[g], t_m[g]))
            n_all, n_vis = int(m.sum()), int(mv.sum())
            n_valid = n_all if depth_m is None else int((m & (np.asarray(depth_m) > 0)).sum())
            infos.append(
                {
                    "bbox_obj": _bbox(m),
                    "bbox_visib": _bbox(mv),
                    "px_count_all": n_all,
                    "px_count_valid": n_valid,
                    "px_count_visib": n_vis,
                    "visib_fract": n_vis / n_all if n_all else 0.0,
                }
            )
        self.gt[str(im_id)] = gts
        self.gt_info[str(im_id)] = infos

    def close(self) -> None:
        for name, data in (
            ("scene_camera.json", self.camera),
            ("scene_gt.json", self.gt),
            ("scene_gt_info.json", self.gt_info),
        ):
            (self.path / name).write_text(json.dumps(data, indent=1))

    def __enter__(self) -> SceneWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()


class Subset:
    """A view of some samples of a dataset (by index), with the dataset's other attributes
    (obj_ids, models_info, model_path, ...) passed through."""

    def __init__(self, dataset: Any, indices: Any):
        self.dataset = dataset
        self.indices = np.asarray(indices, np.int64)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Any:
        return self.dataset[int(self.indices[i])]

    def image_ids(self) -> list[tuple[int, int]]:
        ids = self.dataset.image_ids()
        return [ids[int(i)] for i in self.indices]

    def __getattr__(self, name: str) -> Any:
        if name in ("dataset", "indices"):  # not set yet (e.g. while unpickling)
            raise AttributeError(name)
        return getattr(self.dataset, name)


def hold_out_scenes(dataset: Any, num_scenes: int) -> tuple[Subset, Subset]:
    """(rest, held out): the samples of the last `num_scenes` scene ids apart, e.g. a validation
    split of a training split that settings are chosen on instead of the test split."""
    scene_of = np.array([s for s, _ in dataset.image_ids()])
    scenes = np.unique(scene_of)
    if not 0 < num_scenes < len(scenes):
        raise ValueError(
            f"num_scenes: hold out between 1 and {len(scenes) - 1} of the {len(scenes)} scenes "
            f"of {getattr(dataset, 'split', 'the split')}, got {num_scenes}"
        )
    held = np.isin(scene_of, scenes[-num_scenes:])
    return Subset(dataset, np.flatnonzero(~held)), Subset(dataset, np.flatnonzero(held))
