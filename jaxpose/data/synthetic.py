"""The built-in synthetic dataset: random scenes of the built-in objects, written in BOP format.

    python -m jaxpose.data.synthetic --out data/synthetic --scenes 20 --images-per-scene 25 \
        --seed 0 [--test-scenes 2] [--max-objects 3] [--backgrounds DIR] [--height 480 --width 640]

Each image shows 1 to K distinct built-in objects at random rotations (`rotations`: uniform
over SO(3), or "hemisphere": LINEMOD-like views from the object's upper hemisphere, see
`hemisphere_rotation`), depths in `depth_range_m` and centres spread over the image, rendered
one by one with the project's renderer (`renderers.render`, Lambertian shading under a random
light) and composited by depth, so they occlude each other: `mask` is each object's full
silhouette (the renderer's hard mask, `tri_id >= 0`), `mask_visib` the part of it in front of
every other object. The background is a procedural texture, or a random crop of an image from
--backgrounds (e.g. PASCAL VOC). A light blur and sensor noise finish the image. The camera
is LINEMOD's (scaled to the size).

Output: a BOP dataset (models/ + models_info.json; train/ and test/ scenes with rgb (JPEG by
default, like BOP's PBR images; --rgb-format png for lossless), depth, mask, mask_visib and
the three JSON files; camera.json, test_targets_bop19.json) plus `jaxpose_synthetic.json`
(the parameters). Deterministic: image (split, scene, image) uses
np.random.default_rng([seed, split, scene, image]), whatever the number of scenes.
`ensure_dataset` creates the folder atomically (a temporary sibling, renamed when complete)
and does nothing if it already holds the same dataset.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from jaxpose.data import bop, objects
from jaxpose.data.augment import BackgroundSource

__all__ = [
    "SyntheticConfig",
    "builtin_object_set",
    "compose_image",
    "ensure_dataset",
    "generate",
    "hemisphere_rotation",
    "load_meshes",
    "main",
    "random_layout",
    "render_scene",
]

PRESET = bop.PRESETS["synthetic"]
MARKER = "jaxpose_synthetic.json"
FORMAT_VERSION = 1
ROTATIONS = ("uniform", "hemisphere")
# what a marker written before a field existed means by its absence (the behaviour then)
_MARKER_DEFAULTS = {"rotations": "uniform"}
# "hemisphere" views (`hemisphere_rotation`): elevation of the camera above the object's x-y
# plane and its turn about the optical axis, degrees
HEMISPHERE_ELEVATION_DEG = (10.0, 80.0)
HEMISPHERE_INPLANE_DEG = 30.0
_SPLITS = {"train": 0, "test": 1}


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What `generate` writes; all of it is recorded in the dataset's marker file."""

    num_scenes: int = 20
    images_per_scene: int = 25
    num_test_scenes: int = 2
    max_objects: int = 3
    seed: int = 0
    height: int = 480
    width: int = 640
    depth_range_m: tuple[float, float] = (0.5, 1.2)
    backgrounds: str | None = None
    min_visib_target: float = 0.1  # test_targets_bop19.json lists instances at least this visible
    rgb_format: str = "jpg"  # "jpg" (quality 95, as BOP's PBR images) or "png" (lossless)
    rotations: str = "uniform"  # "uniform" over SO(3) or "hemisphere" (`hemisphere_rotation`)

    def __post_init__(self):
        for name in ("num_scenes", "images_per_scene", "max_objects", "height", "width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_test_scenes < 0:
            raise ValueError(f"num_test_scenes: expected >= 0, got {self.num_test_scenes}")
        lo, hi = self.depth_range_m
        if not 0 < lo <= hi:
            raise ValueError(f"depth_range_m: expected 0 < min <= max, got {self.depth_range_m}")
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format: expected 'jpg' or 'png', got {self.rgb_format!r}")
        if self.rotations not in ROTATIONS:
            raise ValueError(f"rotations: expected one of {ROTATIONS}, got {self.rotations!r}")

    @property
    def K(self) -> np.ndarray:
        """Intrinsics (3, 3) float32 of the images (LINEMOD's, resized to height x width)."""
        from jaxpose.data.targets import resize_intrinsics

        if (self.height, self.width) == (480, 640):
            return bop.LINEMOD_K.astype(np.float32)
        return resize_intrinsics(bop.LINEMOD_K, (480, 640), (self.height, self.width))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["depth_range_m"] = list(self.depth_range_m)
        return {"format_version": FORMAT_VERSION, **d}


# ----------------------------------------------------------------------------- rendering


@functools.cache
def _renderer(height: int, width: int):
    import jax

    import renderers

    def fn(meshes, obj_idx, R, t, K, light, ambient, diffuse):
        out = renderers.render(
            meshes, obj_idx, R, t, K, height=height, width=width, light_dir_cam=light,
            ambient=ambient, diffuse=diffuse, antialias=False,
        )  # fmt: skip
        return out.rgb, out.depth, out.tri_id >= 0

    return jax.jit(fn)


@functools.cache
def load_meshes(models_dir: str):
    """The built-in objects' meshes from a generated dataset's models/ folder (PLY files, ids
    1..8 -> index 0..7): a `renderers.MeshBatch` and their diameters (8,) float64 metres."""
    import renderers

    objs = objects.builtin_objects()
    meshes = [renderers.load_mesh(Path(models_dir) / f"obj_{o.obj_id:06d}.ply") for o in objs]
    info = bop.load_models_info(Path(models_dir) / "models_info.json")
    diam = np.array([info[o.obj_id].diameter_m for o in objs])
    return renderers.stack_meshes(meshes, num_points=16), diam


def builtin_object_set(num_points: int = 10000, seed: int = 0):
    """The built-in objects as a `jaxpose.objects.ObjectSet` (ids 1..8 -> index 0..7), loaded
    exactly as from a generated dataset (PLY files written to a temporary folder)."""
    import tempfile

    from jaxpose.objects import ObjectSet

    class _Models:  # the part of the BopDataset interface ObjectSet.from_dataset reads
        def __init__(self, folder: Path):
            self.folder = folder
            self.models_info = bop.load_models_info(folder / "models_info.json", PRESET.names,
                                                    PRESET.symmetric_ids)  # fmt: skip
            self.obj_ids = PRESET.obj_ids

        def model_path(self, obj_id: int) -> Path:
            return self.folder / f"obj_{obj_id:06d}.ply"

    with tempfile.TemporaryDirectory() as tmp:
        models = _Models(objects.write_models(tmp))
        return ObjectSet.from_dataset(models, num_points=num_points, seed=seed)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3): QR of a Gaussian matrix with the sign convention fixed."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def hemisphere_rotation(rng: np.random.Generator) -> np.ndarray:
    """R (3, 3) of a LINEMOD-like view: the camera on the object's upper hemisphere (object z
    up), at an azimuth uniform in [0, 360) deg and an elevation above the object's x-y plane
    whose sine is uniform over `HEMISPHERE_ELEVATION_DEG` (uniform on that band of the
    sphere), looking at the object's origin with the object's z axis up in the image, then
    turned about its optical axis by up to `HEMISPHERE_INPLANE_DEG` either way. (`random_layout`
    then places the object anywhere in the image, which tilts the true line of sight by up to
    the half field of view, as in a real image of an object off the image centre.)"""
    lo, hi = np.sin(np.radians(HEMISPHERE_ELEVATION_DEG))
    el = np.arcsin(rng.uniform(lo, hi))
    az = rng.uniform(0.0, 2.0 * np.pi)
    psi = np.radians(rng.uniform(-HEMISPHERE_INPLANE_DEG, HEMISPHERE_INPLANE_DEG))
    # the camera's axes in the object frame: z along the view, x to the right, y down
    z = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(psi), np.sin(psi)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return turn @ np.stack([x, y, z])


def random_layout(rng: np.random.Generator, cfg: SyntheticConfig, diam: np.ndarray, K: np.ndarray):
    """Object ids and poses of one image: distinct objects, centres kept apart when possible.

    diam (n_obj,) metres, K (3, 3) of the image. Returns obj_idx (n,) int index into diam,
    R (n, 3, 3), t (n, 3) metres, 1 <= n <= min(cfg.max_objects, n_obj)."""
    n_obj = len(diam)
    n = int(rng.integers(1, min(cfg.max_objects, n_obj) + 1))
    idx = rng.choice(n_obj, n, replace=False)
    H, W = cfg.height, cfg.width
    f = 0.5 * (K[0, 0] + K[1, 1])
    R, t, centres, radii = [], [], [], []
    for o in idx:
        z = rng.uniform(*cfg.depth_range_m)
        r_px = 0.5 * f * diam[o] / z
        for _ in range(20):  # spread the objects so that most of each stays visible
            c = rng.uniform([0.1 * W, 0.1 * H], [0.9 * W, 0.9 * H])
            if all(
                np.hypot(*(c - c2)) > 0.6 * (r_px + r2)
                for c2, r2 in zip(centres, radii, strict=True)
            ):
                break  # fmt: skip
        centres.append(c)
        radii.append(r_px)
        R.append(
            hemisphere_rotation(rng) if cfg.rotations == "hemisphere" else _random_rotation(rng)
        )
        t.append(z * np.linalg.solve(K.astype(np.float64), [c[0], c[1], 1.0]))
    return idx, np.asarray(R), np.asarray(t)


def render_scene(
    meshes, obj_idx: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, height: int,
    width: int, light: np.ndarray, ambient: float, diffuse: float, slots: int,
):  # fmt: skip
    """Renders n objects into one image, composited by depth.

    obj_idx (n,) index into meshes; R (n, 3, 3), t (n, 3) m; K (3, 3). The renderer runs on
    `slots` >= n crops (unused slots hold a pose behind the camera) so that one compiled
    function serves every image. Returns rgb float32 (H, W, 3) in [0, 1] (black where empty),
    depth (H, W) m (0 where empty), mask (n, H, W) bool full silhouettes and mask_visib
    (n, H, W) bool (the object is the nearest surface there).
    """
    n = len(obj_idx)
    o = np.zeros(slots, np.int32)
    o[:n] = obj_idx
    Rs = np.tile(np.eye(3, dtype=np.float32), (slots, 1, 1))
    Rs[:n] = R
    ts = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (slots, 1))
    ts[:n] = t
    Ks = np.tile(np.asarray(K, np.float32), (slots, 1, 1))
    rgb, depth, cov = _renderer(height, width)(
        meshes, o, Rs, ts, Ks, np.asarray(light, np.float32), np.float32(ambient),
        np.float32(diffuse),
    )  # fmt: skip
    rgb, depth, cov = np.asarray(rgb[:n]), np.asarray(depth[:n]), np.asarray(cov[:n])
    z = np.where(cov, depth, np.inf)
    front = np.argmin(z, axis=0)
    visib = cov & (front[None] == np.arange(n)[:, None, None])
    image = np.zeros((height, width, 3), np.float32)
    for k in range(n):
        image[visib[k]] = rgb[k][visib[k]]
    depth_img = np.where(cov.any(0), z.min(0), 0.0)
    return image, depth_img.astype(np.float32), cov, visib


def _image(rng, cfg: SyntheticConfig, meshes, diam, K, backgrounds: BackgroundSource):
    idx, R, t = random_layout(rng, cfg, diam, K)
    R, t = zip(*(bop.canonical_pose(R[k], t[k]) for k in range(len(idx))), strict=True)
    R, t = np.stack(R), np.stack(t)  # render exactly the poses the files will hold
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 2.0)])
    ambient = rng.uniform(0.3, 0.6)
    diffuse = rng.uniform(0.4, 0.7)
    rgb, depth, mask, visib = render_scene(
        meshes, idx, R, t, K, cfg.height, cfg.width, light, ambient, diffuse, cfg.max_objects
    )
    bg = backgrounds(rng, cfg.height, cfg.width)
    return compose_image(rng, rgb, mask, bg), idx + 1, R, t, mask, visib, depth


def compose_image(
    rng: np.random.Generator, rgb: np.ndarray, mask: np.ndarray, background: np.ndarray
) -> np.ndarray:
    """The camera image of a rendered scene: `render_scene`'s rgb (H, W, 3) float32 over the
    background (H, W, 3) uint8 where no mask (n, H, W) covers it, a light blur (sigma 0.3-0.8
    px) and sensor noise (sigma 0.01) drawn from rng -> uint8 (H, W, 3) RGB."""
    bg = background.astype(np.float32) / 255.0
    img = np.where(mask.any(0)[..., None], rgb, bg)
    img = cv2.GaussianBlur(img, (0, 0), sigmaX=rng.uniform(0.3, 0.8))
    img += np.float32(0.01) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def generate(
    out_dir: str | os.PathLike, cfg: SyntheticConfig, progress: bool = True, name: str = ""
) -> Path:
    """Writes the dataset of `cfg` into out_dir (created; must not exist). Prefer
    `ensure_dataset`, which is atomic and idempotent. name: shown on the progress bar."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=False)
    models = objects.write_models(out / "models")
    meshes, diam = load_meshes(str(models))
    K = cfg.K
    backgrounds = BackgroundSource(cfg.backgrounds)
    jobs = [("train", s, i) for s in range(cfg.num_scenes) for i in range(cfg.images_per_scene)]
    jobs += [
        ("test", s, i) for s in range(cfg.num_test_scenes) for i in range(cfg.images_per_scene)
    ]
    bar = _progress(len(jobs), progress, name or out.name)
    writers: dict[tuple[str, int], bop.SceneWriter] = {}
    targets = []
    for split, scene, im in jobs:
        rng = np.random.default_rng([cfg.seed, _SPLITS[split], scene, im])
        rgb, obj_ids, R, t, mask, visib, depth = _image(rng, cfg, meshes, diam, K, backgrounds)
        if (split, scene) not in writers:
            writers[(split, scene)] = bop.SceneWriter(out / split, scene, rgb_format=cfg.rgb_format)
        writers[(split, scene)].add(im, rgb, K, list(obj_ids), R, t, mask, visib, depth)
        if split == "test":
            fract = visib.sum((1, 2)) / np.maximum(mask.sum((1, 2)), 1)
            for o in obj_ids[fract >= cfg.min_visib_target]:
                targets.append({"im_id": im, "obj_id": int(o), "inst_count": 1, "scene_id": scene})
        if bar is not None:
            bar.update(1)
        if im == cfg.images_per_scene - 1:
            writers.pop((split, scene)).close()
    if bar is not None:
        bar.close()
    (out / "test_targets_bop19.json").write_text(json.dumps(targets, indent=1))
    camera = {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
        "depth_scale": 0.1, "height": cfg.height, "width": cfg.width,
    }  # fmt: skip
    (out / "camera.json").write_text(json.dumps(camera, indent=1))
    (out / MARKER).write_text(json.dumps(cfg.to_json(), indent=1))
    return out


def _progress(total: int, enabled: bool, name: str):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # the GPU machine may lack tqdm: no bar then
        return None
    return tqdm(total=total, desc=f"synthetic {name}", unit="img", dynamic_ncols=True)


def _check_existing(path: Path, cfg: SyntheticConfig) -> None:
    marker = path / MARKER
    if not marker.is_file():
        raise FileExistsError(
            f"{path} exists but is not a complete jaxpose synthetic dataset (no {MARKER}); "
            "remove it or choose another path"
        )
    have = json.loads(marker.read_text())
    want = cfg.to_json()
    have = {**_MARKER_DEFAULTS, **have}
    diff = [k for k in want if have.get(k) != want[k]]
    if diff:
        details = ", ".join(f"{k}: {have.get(k)!r} there, {want[k]!r} asked" for k in diff)
        raise ValueError(f"{path} holds another synthetic dataset ({details}); remove it or "
                         "choose another path")  # fmt: skip


def ensure_dataset(
    path: str | os.PathLike,
    num_scenes: int = 20,
    images_per_scene: int = 25,
    num_test_scenes: int = 2,
    max_objects: int = 3,
    seed: int = 0,
    height: int = 480,
    width: int = 640,
    backgrounds: str | None = None,
    depth_range_m: tuple[float, float] = (0.5, 1.2),
    rgb_format: str = "jpg",
    progress: bool = True,
    rotations: str = "uniform",
) -> Path:
    """The synthetic dataset at `path`, generated first if missing (see module docstring).

    Idempotent: an existing dataset with the same parameters is returned untouched; one with
    other parameters (or a foreign folder) raises. Atomic: generation writes a temporary sibling
    folder and renames it to `path` when complete, so an interrupted run leaves no half dataset.
    """
    cfg = SyntheticConfig(
        num_scenes=num_scenes, images_per_scene=images_per_scene, num_test_scenes=num_test_scenes,
        max_objects=max_objects, seed=seed, height=height, width=width,
        depth_range_m=tuple(depth_range_m),
        backgrounds=None if backgrounds is None else str(backgrounds), rgb_format=rgb_format,
        rotations=rotations,
    )  # fmt: skip
    path = Path(path)
    if path.exists():
        _check_existing(path, cfg)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        generate(tmp, cfg, progress, name=str(path))
        try:
            os.rename(tmp, path)
        except OSError:
            if not path.exists():
                raise
            _check_existing(path, cfg)  # another process finished the same dataset first
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


# the CLI flag of each SyntheticConfig field, so that the CLI's errors name what the user typed
FLAG_OF_FIELD = {
    "num_scenes": "--scenes",
    "images_per_scene": "--images-per-scene",
    "num_test_scenes": "--test-scenes",
    "max_objects": "--max-objects",
    "height": "--height",
    "width": "--width",
    "depth_range_m": "--depth-range",
    "rgb_format": "--rgb-format",
    "rotations": "--rotations",
}


def _cli_message(e: Exception) -> str:
    """`e`'s message, with a leading SyntheticConfig field name replaced by its flag."""
    msg = str(e)
    field = msg.split(":", 1)[0]
    return FLAG_OF_FIELD[field] + msg[len(field) :] if field in FLAG_OF_FIELD else msg


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.data.synthetic",
        description="Generate the built-in synthetic dataset (BOP format) with jaxpose's renderer.",
    )
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--scenes", type=int, default=20, help="training scenes")
    p.add_argument("--images-per-scene", type=int, default=25)
    p.add_argument("--test-scenes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-objects", type=int, default=3, help="objects per image: 1 to this")
    p.add_argument(
        "--backgrounds", default=None, help="folder of background images (else procedural)"
    )
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--depth-range", type=float, nargs=2, default=(0.5, 1.2), metavar=("MIN", "MAX"),
                   help="object depth range in metres")  # fmt: skip
    p.add_argument("--rgb-format", choices=("jpg", "png"), default="jpg",
                   help="rgb image files (masks and depth are always PNG)")  # fmt: skip
    p.add_argument("--rotations", choices=ROTATIONS, default="uniform",
                   help="object rotations: uniform over SO(3), or views from the object's upper "
                   "hemisphere (LINEMOD-like)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        path = ensure_dataset(
            a.out, a.scenes, a.images_per_scene, a.test_scenes, a.max_objects, a.seed, a.height,
            a.width, a.backgrounds, tuple(a.depth_range), a.rgb_format,
            progress=not a.no_progress, rotations=a.rotations,
        )  # fmt: skip
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise SystemExit(f"error: {_cli_message(e)}") from None
    print(f"synthetic dataset ready: {path}")


if __name__ == "__main__":
    main()
