"""Synthetic videos: the built-in objects on smooth trajectories, written as one BOP scene.

    python -m jaxpose.data.video --out data/video_240 --frames 40 --objects 2 --seed 0 \
        [--height 240 --width 320] [--rot-deg-per-frame 3] [--shift-px-per-frame 3]

A static camera (LINEMOD's, scaled to the size) looks at `num_objects` distinct built-in
objects; each one turns at a constant rate about a fixed random axis and its projected centre
and depth follow sinusoids (a Lissajous curve in the image, one period of each coordinate per
`num_frames`, random phases), all in closed form (`trajectories`):

    R_f = exp(f w a) R_0,   c_f = c_mid + A sin(2 pi f / F + phi),   z_f = z_mid + A_z sin(...)
    t_f = z_f K^-1 (c_f, 1)

with a the unit axis, w up to `rot_deg_per_frame`, the amplitudes A set so that the centre
moves at most `shift_px_per_frame` per frame (and stays inside 15-85 % of the image). Frames
are rendered and composited exactly as the synthetic dataset's images (`synthetic.render_scene`,
`synthetic.compose_image`: occlusion by depth, blur, sensor noise) over one background and under
one light for the whole video. Output (a BOP dataset the `BopDataset` reader opens, split
"test", scene 0, image id = frame index): models/ + models_info.json, camera.json,
test/000000/{rgb, depth, mask, mask_visib, scene_camera.json, scene_gt.json,
scene_gt_info.json}, and `jaxpose_video.json` (the parameters). Deterministic in the seed;
`ensure_video` writes atomically (a temporary sibling renamed when complete) and returns an
existing video with the same parameters untouched.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxpose.data import bop, objects, synthetic
from jaxpose.data.augment import BackgroundSource

__all__ = ["VideoConfig", "ensure_video", "generate_video", "main", "trajectories"]

MARKER = "jaxpose_video.json"
FORMAT_VERSION = 2
SPLIT, SCENE_ID = "test", 0


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """What `generate_video` writes; all of it is recorded in the marker file."""

    num_frames: int = 40
    num_objects: int = 2
    seed: int = 0
    height: int = 240
    width: int = 320
    depth_range_m: tuple[float, float] = (0.5, 1.0)  # range of the trajectories' mid depths
    rot_deg_per_frame: float = 3.0  # largest angular speed (each object: 50-100 % of it)
    shift_px_per_frame: float = 3.0  # top speed of the projected centre, pixels per frame
    depth_amplitude_m: float = 0.05  # amplitude of the depth sinusoid
    backgrounds: str | None = None
    rgb_format: str = "png"

    def __post_init__(self):
        for name in ("num_frames", "num_objects", "height", "width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        n_builtin = len(objects.builtin_objects())
        if self.num_objects > n_builtin:
            raise ValueError(
                f"num_objects: at most {n_builtin} built-in objects, got {self.num_objects}"
            )
        lo, hi = self.depth_range_m
        if not 0 < lo <= hi:
            raise ValueError(f"depth_range_m: expected 0 < min <= max, got {self.depth_range_m}")
        for name in ("rot_deg_per_frame", "shift_px_per_frame", "depth_amplitude_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v}")
        if self.depth_amplitude_m >= lo:
            raise ValueError(
                f"depth_amplitude_m: must stay below the smallest depth {lo} m, "
                f"got {self.depth_amplitude_m}"
            )
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format: expected 'jpg' or 'png', got {self.rgb_format!r}")

    @property
    def K(self) -> np.ndarray:
        """Intrinsics (3, 3) float32 (the synthetic dataset's camera at this size)."""
        return synthetic.SyntheticConfig(height=self.height, width=self.width).K

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["depth_range_m"] = list(self.depth_range_m)
        return {"format_version": FORMAT_VERSION, **d}


def _axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rodrigues: unit axis (3,), angles (F,) -> (F, 3, 3) float64."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angle_rad)[:, None, None], np.cos(angle_rad)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def trajectories(
    rng: np.random.Generator, cfg: VideoConfig, diam: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object indices and poses of every frame (module docstring), float64.

    diam (n_obj,) metres; K (3, 3) of the frames. Returns obj_idx (n,) int index into diam,
    R (F, n, 3, 3), t (F, n, 3) metres, n = cfg.num_objects, F = cfg.num_frames.
    """
    n, F = cfg.num_objects, cfg.num_frames
    H, W = cfg.height, cfg.width
    idx = rng.choice(len(diam), n, replace=False)
    frames = np.arange(F, dtype=np.float64)
    phase_rate = 2 * np.pi / max(F, 2)
    K_inv = np.linalg.inv(np.asarray(K, np.float64))
    Rs, ts = [], []
    for k in range(n):
        # mid centres on a row of n cells (objects stay apart on average), jittered
        mid = np.array([(k + 0.5) / n * W, 0.5 * H]) + rng.uniform(-0.1, 0.1, 2) * (W / n, H)
        # per axis 1 / sqrt(2) of the peak speed: the centre's speed never exceeds it
        amp = np.full(2, cfg.shift_px_per_frame / (math.sqrt(2) * phase_rate))
        room = np.minimum(mid - 0.15 * np.array([W, H]), 0.85 * np.array([W, H]) - mid)
        amp = np.minimum(amp, np.maximum(room, 0.0))
        phase = rng.uniform(0, 2 * np.pi, 3)
        c = mid + amp * np.sin(phase_rate * frames[:, None] + phase[:2])
        z_mid = rng.uniform(*cfg.depth_range_m)
        z = z_mid + cfg.depth_amplitude_m * np.sin(phase_rate * frames + phase[2])
        t = z[:, None] * (np.concatenate([c, np.ones((F, 1))], 1) @ K_inv.T)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rate = np.deg2rad(cfg.rot_deg_per_frame) * rng.uniform(0.5, 1.0)
        R = _axis_angle(axis, rate * frames) @ synthetic._random_rotation(rng)
        Rs.append(R)
        ts.append(t)
    return idx, np.stack(Rs, axis=1), np.stack(ts, axis=1)


def generate_video(out_dir: str | os.PathLike, cfg: VideoConfig, progress: bool = True) -> Path:
    """Writes the video of `cfg` into out_dir (created; must not exist). Prefer `ensure_video`.

    Returns the scene folder (out_dir/test/000000)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=False)
    models = objects.write_models(out / "models")
    meshes, diam = synthetic.load_meshes(str(models))
    K = cfg.K
    rng = np.random.default_rng([cfg.seed, 2])  # 2: apart from the synthetic splits' streams
    idx, R, t = trajectories(rng, cfg, diam, K)
    background = BackgroundSource(cfg.backgrounds)(rng, cfg.height, cfg.width)
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 2.0)])
    ambient, diffuse = rng.uniform(0.3, 0.6), rng.uniform(0.4, 0.7)
    bar = synthetic._progress(cfg.num_frames, progress, f"video {out.name}")
    with bop.SceneWriter(out / SPLIT, SCENE_ID, rgb_format=cfg.rgb_format) as writer:
        for f in range(cfg.num_frames):
            poses = [bop.canonical_pose(R[f, k], t[f, k]) for k in range(len(idx))]
            R_f = np.stack([p[0] for p in poses])  # render exactly the poses the files hold
            t_f = np.stack([p[1] for p in poses])
            rgb, depth, mask, visib = synthetic.render_scene(
                meshes,
                idx,
                R_f,
                t_f,
                K,
                cfg.height,
                cfg.width,
                light,
                ambient,
                diffuse,
                len(idx),
            )
            frame_rng = np.random.default_rng([cfg.seed, 2, f])
            image = synthetic.compose_image(frame_rng, rgb, mask, background)
            writer.add(f, image, K, list(idx + 1), R_f, t_f, mask, visib, depth)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    camera = {
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "depth_scale": 0.1,
        "height": cfg.height,
        "width": cfg.width,
    }
    (out / "camera.json").write_text(json.dumps(camera, indent=1))
    (out / MARKER).write_text(json.dumps(cfg.to_json(), indent=1))
    return scene_dir(out)


def scene_dir(root: str | os.PathLike) -> Path:
    """The one scene folder of a video dataset."""
    return Path(root) / SPLIT / f"{SCENE_ID:06d}"


def ensure_video(
    path: str | os.PathLike, cfg: VideoConfig | None = None, progress: bool = True
) -> Path:
    """The video at `path` (a dataset root), generated first if missing; returns its scene
    folder. An existing video with other parameters, or a foreign folder, raises."""
    cfg = VideoConfig() if cfg is None else cfg
    path = Path(path)
    if path.exists():
        marker = path / MARKER
        if not marker.is_file():
            raise FileExistsError(
                f"{path} exists but is not a complete jaxpose video (no {MARKER}); remove it or "
                "choose another path"
            )
        have, want = json.loads(marker.read_text()), cfg.to_json()
        diff = [k for k in want if have.get(k) != want[k]]
        if diff:
            details = ", ".join(f"{k}: {have.get(k)!r} there, {want[k]!r} asked" for k in diff)
            raise ValueError(
                f"{path} holds another video ({details}); remove it or choose another path"
            )
        return scene_dir(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        generate_video(tmp, cfg, progress)
        os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return scene_dir(path)


# the CLI flag of each VideoConfig field, so that errors name what the user typed
FLAG_OF_FIELD = {
    "num_frames": "--frames",
    "num_objects": "--objects",
    "height": "--height",
    "width": "--width",
    "depth_range_m": "--depth-range",
    "rot_deg_per_frame": "--rot-deg-per-frame",
    "shift_px_per_frame": "--shift-px-per-frame",
    "depth_amplitude_m": "--depth-amplitude",
}


def main(argv: Sequence[str] | None = None) -> None:
    d = VideoConfig()
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.data.video",
        description="Render a synthetic video (built-in objects on smooth trajectories) as a "
        "BOP scene with ground-truth poses, depth and masks.",
    )
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--frames", type=int, default=d.num_frames)
    p.add_argument("--objects", type=int, default=d.num_objects)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        default=d.depth_range_m,
        metavar=("MIN", "MAX"),
        help="range of the mid depths, metres",
    )
    p.add_argument("--rot-deg-per-frame", type=float, default=d.rot_deg_per_frame)
    p.add_argument("--shift-px-per-frame", type=float, default=d.shift_px_per_frame)
    p.add_argument("--depth-amplitude", type=float, default=d.depth_amplitude_m, help="metres")
    p.add_argument("--backgrounds", default=None, help="folder of background images")
    p.add_argument("--rgb-format", choices=("jpg", "png"), default=d.rgb_format)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        cfg = VideoConfig(
            num_frames=a.frames,
            num_objects=a.objects,
            seed=a.seed,
            height=a.height,
            width=a.width,
            depth_range_m=tuple(a.depth_range),
            rot_deg_per_frame=a.rot_deg_per_frame,
            shift_px_per_frame=a.shift_px_per_frame,
            depth_amplitude_m=a.depth_amplitude,
            backgrounds=a.backgrounds,
            rgb_format=a.rgb_format,
        )
        scene = ensure_video(a.out, cfg, progress=not a.no_progress)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        field, _, rest = str(e).partition(":")
        flag = FLAG_OF_FIELD.get(field)
        p.error(f"{flag}:{rest}" if flag else str(e))
    print(f"video ready: {scene}")


if __name__ == "__main__":
    main()
