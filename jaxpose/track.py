"""Tracking in video: refine the previous frame's poses, re-detect when the score drops.

    track = jaxpose.make_tracker(variables, objects, K, cfg, iterations=1)
    state = jaxpose.init_state(cfg.pipeline.max_detections)          # first step detects
    state = jaxpose.init_state(D, obj_idx, R, t)                     # or start from known poses
    for frame in frames:                                             # (H, W, 3) uint8 or float
        state, out = track(state, frame)                             # out.R, out.t, out.score

    python -m jaxpose.track --checkpoint RUN --frames SCENE_OR_DIR --out OUTDIR \
        [--camera K.json] [--init-gt] [--iterations 1] [--fit-steps 10] [--threshold 0.5]

One step (`track_step`, jitted once per setting by `make_tracker`): the D slots of the state
(pose, object, valid) start from the previous frame's poses, or, when the previous step asked
for it (`TrackState.needs_detect`), from PPN's detections of this frame merged into the slots
(`merge_detections`: a weak track takes the best detection of its object, a free slot one of an
object no track holds; good tracks stay). `jax.lax.cond` picks the branch, so PPN costs nothing
on a frame that does not re-detect (under `jax.vmap` the cond becomes a select and both run).
Then MARN refines every slot `iterations` times (`pipeline.refine`, the estimator's code),
optionally `fit_pose` follows (`pipeline.fit_detections`: fitted to observed depth by default),
and each slot gets its tracking score.

The tracking score (`tracking_score`) is a mask agreement: the fraction of the object's
silhouette rendered at the new pose that the frame confirms, in [0, 1]. Rendered into a
`score_crop` x `score_crop` window on the object (1.2 x its projected box), each silhouette
pixel is an inlier when, with depth, |rendered depth - observed depth| < `depth_tol` x the
object's diameter (a pixel without observed depth, 0, is an outlier: a silhouette over a
background the sensor does not see is not confirmed), and without depth, when its
brightness-normalised colour (fit_pose's: x / (mean_c x + 0.05), so the unknown lighting
cancels) is within `color_tol` (mean absolute difference per channel) of the frame's. A track
that slid off its object, or onto a wrong one, covers background: its score falls. Occlusion
lowers it too (an occluder's pixels are outliers), and a silhouette of no pixel scores 0.
The next step re-detects when some valid slot scores below `threshold`, when a track was lost
in this step (its pose left the image or turned non-finite), when no slot is valid, or every
`redetect_every` frames (0: never on a schedule). A weak track that no detection
replaces is kept (still refined, its score says how far to trust it); a slot becomes free
(valid False) when its pose leaves the image or turns non-finite.

Under jit nothing raises: free slots hold a finite placeholder pose (identity, 1 m ahead) with
score 0 and valid False, and stay finite whatever the frame holds.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxpose import compile_options, crops
from jaxpose.config import Config
from jaxpose.decode import Detections
from jaxpose.fit import Observation, crop_observation, normalize_brightness
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import (
    FIT_WEIGHTS,
    PoseModel,
    Poses,
    as_float_images,
    check_camera,
    detect,
    fit_detections,
    hashable_fit_options,
    refine,
    sanitize_pose,
)
from renderers import render

__all__ = [
    "TrackState",
    "Tracked",
    "init_state",
    "main",
    "make_tracker",
    "merge_detections",
    "track_step",
    "tracking_score",
]

# defaults of the tracking score (module docstring)
THRESHOLD = 0.5
SCORE_CROP = 32
SCORE_ZOOM = 1.2
DEPTH_TOL = 0.1  # of the diameter
COLOR_TOL = 0.15


@struct.dataclass
class TrackState:
    """The tracker's carry, D slots.

    R (D, 3, 3), t (D, 3) metres: each slot's pose in the last frame (placeholder where not
    valid); obj_idx (D,) int32 index into the ObjectSet; valid (D,) bool; score (D,) float32
    the tracking score at that pose (0 where not valid); frame () int32 frames seen;
    needs_detect () bool: the next step starts from PPN's detections.
    """

    R: jax.Array
    t: jax.Array
    obj_idx: jax.Array
    valid: jax.Array
    score: jax.Array
    frame: jax.Array
    needs_detect: jax.Array


@struct.dataclass
class Tracked:
    """One step's poses, D slots: R (D, 3, 3), t (D, 3) metres, obj_idx (D,) int32, valid (D,)
    bool, score (D,) the tracking score; R_marn (D, 3, 3), t_marn (D, 3): the poses after MARN,
    before fit_pose (the same without it); redetected () bool: this step started from PPN."""

    R: jax.Array
    t: jax.Array
    obj_idx: jax.Array
    valid: jax.Array
    score: jax.Array
    R_marn: jax.Array
    t_marn: jax.Array
    redetected: jax.Array


def init_state(
    num_slots: int,
    obj_idx: Any = None,
    R: Any = None,
    t: Any = None,
) -> TrackState:
    """A tracker state of `num_slots` slots (the config's `pipeline.max_detections`).

    Without poses every slot is free and the first step detects. With obj_idx (n,), R (n, 3, 3)
    and t (n, 3) metres (n <= num_slots; e.g. a first frame's ground truth or estimate) slots
    0..n-1 start there with score 1 and the first step refines them without detecting.
    """
    if isinstance(num_slots, bool) or not isinstance(num_slots, int | np.integer) or num_slots < 1:
        raise ValueError(f"init_state: num_slots must be an int >= 1, got {num_slots!r}")
    d = int(num_slots)
    R_all = np.tile(np.eye(3, dtype=np.float32), (d, 1, 1))
    t_all = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (d, 1))
    idx_all = np.zeros(d, np.int32)
    valid = np.zeros(d, bool)
    if obj_idx is not None or R is not None or t is not None:
        if obj_idx is None or R is None or t is None:
            raise ValueError("init_state: give obj_idx, R and t together, or none of them")
        obj_idx = np.asarray(obj_idx).reshape(-1)
        n = len(obj_idx)
        if n > d:
            raise ValueError(f"init_state: {n} poses for {d} slots (pipeline.max_detections)")
        if not np.issubdtype(obj_idx.dtype, np.integer) and n:
            raise ValueError(f"init_state: obj_idx must be integers, got {obj_idx.dtype}")
        R, t = np.asarray(R, np.float32), np.asarray(t, np.float32)
        if R.shape != (n, 3, 3) or t.shape != (n, 3):
            raise ValueError(
                f"init_state: R must be ({n}, 3, 3) and t ({n}, 3) for {n} objects, got "
                f"{R.shape} and {t.shape}"
            )
        R_all[:n], t_all[:n], idx_all[:n], valid[:n] = R, t, obj_idx, True
    R_s, t_s, ok = sanitize_pose(jnp.asarray(R_all), jnp.asarray(t_all), 0.0)
    ok = jnp.asarray(valid) & ok
    return TrackState(
        R=R_s,
        t=t_s,
        obj_idx=jnp.asarray(idx_all),
        valid=ok,
        score=ok.astype(jnp.float32),
        frame=jnp.zeros((), jnp.int32),
        needs_detect=~jnp.any(ok),
    )


def _first_true(x: jax.Array) -> jax.Array:
    """(D, D') bool -> the same with only the first True of each row kept."""
    return x & (jnp.cumsum(x, axis=1) == 1)


def merge_detections(
    state: TrackState, det: Detections, threshold: float
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The slots after a re-detection: (R (D, 3, 3), t (D, 3), obj_idx (D,), valid (D,)).

    det: PPN's Detections of this frame (1, D') sorted by score. A valid slot scoring at least
    `threshold` keeps its track; a weaker valid slot takes the best detection of its own object
    if there is one; each free slot, in order, takes the next best detection of an object that
    no slot holds (one per object). Static shapes: D x D' match matrices, no sorting.
    """
    det_ok, det_cls = det.valid[0], det.class_idx[0]
    same_cls = state.obj_idx[:, None] == det_cls[None, :]  # (D, D')
    weak = state.valid & (state.score < threshold)
    pick = _first_true(weak[:, None] & det_ok[None, :] & same_cls)
    held = jnp.any(state.valid[:, None] & same_cls, axis=0)
    cand = det_ok & ~held
    # one detection per object: drop a candidate whose object a better candidate has
    dup = det_cls[:, None] == det_cls[None, :]
    earlier = jnp.tril(jnp.ones(dup.shape, bool), -1)
    cand = cand & ~jnp.any(dup & earlier & cand[None, :], axis=1)
    free = ~state.valid
    rank_free = jnp.cumsum(free) - 1
    rank_cand = jnp.cumsum(cand) - 1
    fill = free[:, None] & cand[None, :] & (rank_free[:, None] == rank_cand[None, :])
    match = pick | fill  # at most one True per row
    use = jnp.any(match, axis=1)
    m = match.astype(jnp.float32)
    R = jnp.where(use[:, None, None], jnp.einsum("dj,jab->dab", m, det.R[0]), state.R)
    t = jnp.where(use[:, None], m @ det.t[0], state.t)
    obj = jnp.where(use, jnp.sum(match * det_cls[None, :], axis=1), state.obj_idx)
    return R, t, obj.astype(jnp.int32), state.valid | use


def tracking_score(
    objects: ObjectSet,
    image: jax.Array,
    K: jax.Array,
    R: jax.Array,
    t: jax.Array,
    obj_idx: jax.Array,
    depth: jax.Array | None = None,
    crop_size: int = SCORE_CROP,
    zoom: float = SCORE_ZOOM,
    depth_tol: float = DEPTH_TOL,
    color_tol: float = COLOR_TOL,
) -> jax.Array:
    """The mask agreement of D poses with a frame (module docstring) -> (D,) float32 in [0, 1].

    image (H, W, 3) float32 [0, 1]; K (3, 3); R (D, 3, 3), t (D, 3) metres; obj_idx (D,);
    depth (H, W) metres (0: unknown) or None (then colours are compared).
    """
    d = obj_idx.shape[0]
    h, w = image.shape[:2]
    meshes = objects.meshes
    K_d = jnp.broadcast_to(K, (d, 3, 3))
    win = crops.object_window(
        K_d,
        R,
        t,
        meshes.bbox_min[obj_idx],
        meshes.bbox_max[obj_idx],
        (crop_size, crop_size),
        (h, w),
        zoom,
    )
    rendered = render(
        meshes, obj_idx, R, t, win.K_crop, height=crop_size, width=crop_size, antialias=False
    )
    obs = crop_observation(Observation(image=image, depth=depth), win.coords)
    silhouette = rendered.tri_id >= 0
    if depth is not None:
        diameter = meshes.diameter[obj_idx][:, None, None]
        inlier = obs["depth_ok"] & (jnp.abs(rendered.depth - obs["depth"]) < depth_tol * diameter)
    else:
        diff = jnp.abs(normalize_brightness(rendered.rgb) - normalize_brightness(obs["rgb"]))
        inlier = jnp.mean(diff, axis=-1) < color_tol
    n = jnp.sum(silhouette, axis=(1, 2))
    score = jnp.sum(silhouette & inlier, axis=(1, 2)) / jnp.maximum(n, 1)
    return jnp.where((n > 0) & win.in_front, score, 0.0).astype(jnp.float32)


def track_step(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    K: jax.Array,
    state: TrackState,
    frame: jax.Array,
    depth: jax.Array | None = None,
    iterations: int = 1,
    fit_steps: int = 0,
    fit_options: dict[str, Any] | None = None,
    threshold: float = THRESHOLD,
    redetect_every: int = 0,
    score_options: dict[str, Any] | None = None,
) -> tuple[TrackState, Tracked]:
    """One tracking step (module docstring), pure: (state, frame) -> (state, Tracked).

    K (3, 3); frame (H, W, 3) float32 [0, 1]; depth (H, W) metres (0: unknown) or None;
    iterations: MARN iterations (static, >= 0); fit_steps: fit_pose steps after MARN (0: none)
    with fit_options (fit_pose's keyword arguments; weights default {"depth": 1}); threshold,
    redetect_every and score_options (`tracking_score`'s crop_size, zoom, depth_tol, color_tol)
    as in the module docstring.
    """
    p = model.cfg.pipeline
    images, K_b = frame[None], K[None]

    def from_detections(s):
        det = detect(model, variables, objects, images, K_b)
        return merge_detections(s, det, threshold)

    def from_state(s):
        return s.R, s.t, s.obj_idx, s.valid

    R0, t0, obj, started = jax.lax.cond(state.needs_detect, from_detections, from_state, state)
    ref = refine(
        model, variables["marn"], objects, images, K_b, R0[None], t0[None], obj[None], iterations
    )
    R_marn, t_marn = ref.R_iters[:, -1], ref.t_iters[:, -1]
    valid = started & ref.valid
    R, t = R_marn, t_marn
    if fit_steps:
        poses = Poses(
            R=R[None],
            t=t[None],
            obj_idx=obj[None],
            score=state.score[None],
            valid=valid[None],
            R_iters=ref.R_iters[None],
            t_iters=ref.t_iters[None],
        )
        depth_b = None if depth is None else depth[None]
        fitted = fit_detections(objects, images, K_b, poses, fit_steps, fit_options, depth_b)
        R, t = fitted.R[0], fitted.t[0]
    R, t, ok = sanitize_pose(R, t, p.min_t_z_m)
    valid = valid & ok
    score = tracking_score(objects, frame, K, R, t, obj, depth, **(score_options or {}))
    score = jnp.where(valid, score, 0.0)
    placeholder_R, placeholder_t, _ = sanitize_pose(
        jnp.full_like(R, jnp.nan), jnp.full_like(t, jnp.nan), p.min_t_z_m
    )
    R = jnp.where(valid[:, None, None], R, placeholder_R)
    t = jnp.where(valid[:, None], t, placeholder_t)
    frame_no = state.frame + 1
    needs = jnp.any(valid & (score < threshold)) | jnp.any(started & ~valid) | ~jnp.any(valid)
    if redetect_every:
        needs = needs | (frame_no % redetect_every == 0)
    new_state = TrackState(
        R=R, t=t, obj_idx=obj, valid=valid, score=score, frame=frame_no, needs_detect=needs
    )
    out = Tracked(
        R=R,
        t=t,
        obj_idx=obj,
        valid=valid,
        score=score,
        R_marn=jnp.where(valid[:, None, None], R_marn, placeholder_R),
        t_marn=jnp.where(valid[:, None], t_marn, placeholder_t),
        redetected=state.needs_detect,
    )
    return new_state, out


@functools.cache
def jitted_tracker(
    model: PoseModel,
    iterations: int,
    fit_steps: int,
    fit_options: tuple[tuple[str, Any], ...],
    threshold: float,
    redetect_every: int,
    score_options: tuple[tuple[str, Any], ...],
) -> Callable[..., tuple[TrackState, Tracked]]:
    """`(variables, objects, K, state, frame[, depth]) -> (state, Tracked)`, jitted once per
    model and setting (hashable arguments, as `pipeline.jitted_estimator`)."""
    options = {k: (dict(v) if k == "weights" else v) for k, v in fit_options}

    @compile_options.jit
    def run(variables, objects, K, state, frame, depth=None):
        frame = as_float_images(frame)
        return track_step(
            model,
            variables,
            objects,
            K,
            state,
            frame,
            depth,
            iterations,
            fit_steps,
            options,
            threshold,
            redetect_every,
            dict(score_options),
        )

    return run


def make_tracker(
    variables: Any,
    objects: ObjectSet,
    camera: Any,
    config: Config,
    iterations: int = 1,
    fit_steps: int = 0,
    fit_options: dict[str, Any] | None = None,
    threshold: float = THRESHOLD,
    redetect_every: int = 0,
    score_options: dict[str, Any] | None = None,
) -> Callable[..., tuple[TrackState, Tracked]]:
    """Return `track(state, frame[, depth]) -> (state, Tracked)`, a pure, jitted step.

    variables, objects, camera, config: as `jaxpose.make_estimator` (camera K (3, 3) or
    {"K", "height", "width"}). frame: (H, W, 3) uint8 or float32 [0, 1]; depth: (H, W) metres
    aligned with the frame (0: unknown), needed when fit_pose fits depth (fit_steps > 0 with the
    default weights {"depth": 1.0}); with depth the tracking score compares depth, else
    colours. iterations: MARN iterations per frame (>= 0); fit_steps, fit_options: fit_pose
    after MARN (`make_estimator`'s); threshold, redetect_every, score_options: when to
    re-detect (module docstring). Start from `init_state(config.pipeline.max_detections)`.
    """
    K, height, width = check_camera(camera)
    for name, v in (
        ("iterations", iterations),
        ("fit_steps", fit_steps),
        ("redetect_every", redetect_every),
    ):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise ValueError(f"make_tracker: {name} must be an int >= 0, got {v!r}")
    if not (isinstance(threshold, int | float) and 0 <= threshold <= 1):
        raise ValueError(f"make_tracker: threshold must be a number in [0, 1], got {threshold!r}")
    score_options = dict(score_options or {})
    unknown = set(score_options) - {"crop_size", "zoom", "depth_tol", "color_tol"}
    if unknown:
        raise ValueError(f"make_tracker: unknown score_options {sorted(unknown)}")
    options = hashable_fit_options(fit_options)
    weights = dict(dict(options).get("weights", FIT_WEIGHTS))
    if fit_steps and "mask" in weights:
        raise ValueError("make_tracker: fit_options weights: the tracker has no masks; drop 'mask'")
    model = PoseModel(cfg=config, num_classes=objects.num_classes)
    run = jitted_tracker(
        model,
        int(iterations),
        int(fit_steps),
        options,
        float(threshold),
        int(redetect_every),
        tuple(sorted(score_options.items())),
    )
    K = jnp.asarray(K)
    d = config.pipeline.max_detections

    def track(state: TrackState, frame: Any, depth: Any = None) -> tuple[TrackState, Tracked]:
        shape = tuple(np.shape(frame))
        if len(shape) != 3 or shape[-1] != 3:
            raise ValueError(f"frame: expected shape (H, W, 3) RGB, got {shape}")
        if height is not None and shape[:2] != (height, width):
            raise ValueError(f"frame: expected {height} x {width} (the camera's), got {shape[:2]}")
        if tuple(np.shape(state.R)) != (d, 3, 3):
            raise ValueError(
                f"state: expected {d} slots (pipeline.max_detections), got "
                f"R {tuple(np.shape(state.R))}"
            )
        if depth is None and fit_steps and "depth" in weights:
            raise ValueError(
                "track(state, frame, depth): fit_steps > 0 fits the poses to observed depth; "
                "pass depth (H, W) metres, or fit_options weights without 'depth'"
            )
        if depth is not None and tuple(np.shape(depth)) != shape[:2]:
            raise ValueError(
                f"depth must have shape {shape[:2]} (H, W of the frame), got "
                f"{tuple(np.shape(depth))}"
            )
        # uint8 and float frames share one compiled step
        frame = as_float_images(jnp.asarray(frame))
        depth = None if depth is None else jnp.asarray(depth, jnp.float32)
        return run(variables, objects, K, state, frame, depth)

    return track


# ----------------------------------------------------------------------------- CLI

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _frames_of(args) -> dict[str, Any]:
    """The frames to track: files, K, and per frame depth files / ground truth where a BOP
    scene provides them. Errors name the argument or the file."""
    from jaxpose.predict import load_camera, load_ground_truth

    root = Path(args.frames)
    if not root.is_dir():
        raise FileNotFoundError(f"--frames: folder {root} does not exist")
    bop_scene = (root / "scene_camera.json").is_file() and (
        (root / "rgb").is_dir() or (root / "gray").is_dir()
    )
    folder = root / ("rgb" if (root / "rgb").is_dir() else "gray") if bop_scene else root
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if bop_scene:
        bad = [p.name for p in files if not p.stem.isdigit()]
        if bad:
            raise ValueError(f"--frames: {folder} holds files not named by an image id: {bad[:3]}")
        files = sorted(files, key=lambda p: int(p.stem))
    if args.max_frames is not None:
        files = files[: args.max_frames]
    if not files:
        raise FileNotFoundError(f"--frames: {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    ids = [int(p.stem) if bop_scene else k for k, p in enumerate(files)]
    if args.camera is not None:
        K, _ = load_camera(args.camera, ids[0] if bop_scene else None)
    elif bop_scene:
        K, _ = load_camera(root / "scene_camera.json", ids[0])
        for i in ids[1:]:
            if not np.allclose(load_camera(root / "scene_camera.json", i)[0], K):
                raise ValueError(
                    f"{root / 'scene_camera.json'}: image {i} has another K than "
                    f"image {ids[0]}; the tracker needs one camera"
                )
    else:
        raise ValueError(f"--camera is needed for {root} (not a BOP scene: no scene_camera.json)")
    depth_files, depth_scale, gt = None, None, None
    if bop_scene and (root / "depth").is_dir() and not args.no_depth:
        depth_files = [root / "depth" / f"{i:06d}.png" for i in ids]
        missing = [str(p) for p in depth_files if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"depth image {missing[0]} missing (or pass --no-depth)")
        cams = json.loads((root / "scene_camera.json").read_text())
        depth_scale = [float(cams[str(i)].get("depth_scale", 1.0)) for i in ids]
    if bop_scene and (root / "scene_gt.json").is_file():
        gt = [load_ground_truth(root / "scene_gt.json", i) for i in ids]
    if args.init_gt and gt is None:
        raise ValueError(f"--init-gt: {root} has no scene_gt.json with the first frame's poses")
    return {
        "files": files,
        "ids": ids,
        "K": K,
        "depth": depth_files,
        "depth_scale": depth_scale,
        "gt": gt,
    }


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """A BOP depth PNG (uint16, depth_scale mm per unit) -> (H, W) float32 metres."""
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if d is None or d.ndim != 2:
        raise ValueError(f"cannot read depth image {path}: not a single-channel PNG")
    return (d.astype(np.float32) * np.float32(depth_scale / 1000.0)).astype(np.float32)


class VideoSink:
    """Frames (uint8 RGB, one size) to an mp4 (fourcc mp4v), or MJPG .avi where OpenCV's build
    cannot write mp4 (said on stderr); `path` is the file written."""

    def __init__(self, path: Path, fps: float, size_wh: tuple[int, int]):
        import cv2

        path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size_wh)
        self.path = path
        if not self.writer.isOpened():
            self.path = path.with_suffix(".avi")
            print(
                f"OpenCV cannot write mp4 here: writing MJPG {self.path} instead", file=sys.stderr
            )
            self.writer = cv2.VideoWriter(
                str(self.path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size_wh
            )
        if not self.writer.isOpened():
            raise OSError(f"could not open a video writer for {self.path}")

    def write(self, rgb: np.ndarray) -> None:
        self.writer.write(np.ascontiguousarray(rgb[..., ::-1]))

    def close(self) -> None:
        self.writer.release()


def _parse(argv: Sequence[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.track",
        description="Track objects through a sequence of frames (a BOP scene or a folder of "
        "images): refine the previous poses with MARN (and fit_pose), re-detect with PPN when "
        "the tracking score drops. Writes poses.json and an overlay video.",
    )
    p.add_argument("--checkpoint", required=True, help="run folder of jaxpose.train")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    p.add_argument("--frames", required=True, help="BOP scene folder or folder of images")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--camera", default=None, help="camera JSON with K (jaxpose.predict's)")
    p.add_argument(
        "--init-gt",
        action="store_true",
        help="start from the first frame's ground truth (BOP scene_gt.json) instead "
        "of detecting; the ground truth is used for nothing else",
    )
    p.add_argument("--iterations", type=int, default=1, help="MARN iterations per frame")
    p.add_argument("--fit-steps", type=int, default=0, help="fit_pose steps per frame (depth)")
    p.add_argument("--no-depth", action="store_true", help="ignore the scene's depth images")
    p.add_argument("--threshold", type=float, default=THRESHOLD, help="re-detect below this")
    p.add_argument("--redetect-every", type=int, default=0, help="also re-detect every N frames")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the overlay video")
    p.add_argument("--strip", type=int, default=4, help="frames in strip.png (0: none)")
    p.add_argument("--title", default="", help="a title above strip.png")
    args = p.parse_args(argv)
    for name in ("iterations", "fit_steps", "redetect_every", "strip"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")
    if args.max_frames is not None and args.max_frames < 1:
        p.error("--max-frames must be >= 1")
    if not 0 <= args.threshold <= 1:
        p.error("--threshold must be in [0, 1]")
    if not args.fps > 0:
        p.error("--fps must be > 0")
    if not Path(args.checkpoint).is_dir():
        p.error(f"--checkpoint: folder {args.checkpoint} does not exist")
    return p, args


def _draw(image, K, objects, out, gt, index_of, names, obj_ids, label) -> np.ndarray:
    """The overlay of one frame (no legend): tracked poses cyan with the render's outline
    green and "name score" labels, ground truth red, `label` at the top left."""
    from jaxpose.predict import _label, draw_poses

    keep = np.flatnonzero(out.valid)
    gt_args = {}
    if gt is not None:
        known = np.isin(gt.obj_id, obj_ids)
        gt_args = dict(
            gt_obj_idx=np.array([index_of[int(o)] for o in gt.obj_id[known]], int),
            gt_R=gt.R[known],
            gt_t=gt.t[known],
        )
    labels = [f"{names[obj_ids[out.obj_idx[d]]]} {out.score[d]:.2f}" for d in keep]
    img = draw_poses(
        image, K, objects, out.obj_idx[keep], out.R[keep], out.t[keep], labels=labels, **gt_args
    )
    _label(img, label, (4, 14), (255, 255, 255), 0.4, background=(0, 0, 0))
    return img


def legend(ground_truth: bool) -> list[tuple[tuple[int, int, int], str]]:
    """`predict.add_legend` entries of the tracking overlay."""
    from jaxpose.predict import CYAN, GREEN, RED

    entries = [(RED, "ground truth")] if ground_truth else []
    return entries + [(CYAN, "tracked (label: tracking score)"), (GREEN, "render at tracked pose")]


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    from jaxpose import metrics
    from jaxpose.checkpoints import load_trained
    from jaxpose.predict import _label, add_legend, read_image, write_image

    parser, args = _parse(argv)
    try:
        src = _frames_of(args)
        cfg, variables, objects, test_ds, step = load_trained(args.checkpoint, args.step)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        parser.error(str(e))
    obj_ids = [int(o) for o in test_ds.obj_ids]
    index_of = {o: k for k, o in enumerate(obj_ids)}
    names = {o: test_ds.models_info[o].name for o in obj_ids}
    d = cfg.pipeline.max_detections
    if args.fit_steps and src["depth"] is None:
        parser.error("--fit-steps fits depth: the frames have no depth/ folder (or --no-depth)")
    track = make_tracker(
        variables,
        objects,
        src["K"],
        cfg,
        args.iterations,
        args.fit_steps,
        threshold=args.threshold,
        redetect_every=args.redetect_every,
    )
    if args.init_gt:
        g = src["gt"][0]
        known = np.isin(g.obj_id, obj_ids)
        if not known.any():
            parser.error(
                "--init-gt: the first frame's ground truth holds no object the model knows"
            )
        if known.sum() > d:
            parser.error(
                f"--init-gt: {known.sum()} objects, the model tracks at most {d} "
                "(pipeline.max_detections)"
            )
        idx = np.array([index_of[int(o)] for o in g.obj_id[known]], np.int32)
        state = init_state(d, idx, g.R[known], g.t[known])
    else:
        state = init_state(d)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    points = np.asarray(objects.meshes.points, np.float64)
    diam = np.asarray(objects.meshes.diameter, np.float64)
    sym = np.asarray(objects.symmetric, bool)
    records, sink, strip_frames, times = [], None, [], []
    n = len(src["files"])
    strip_at = set(np.linspace(0, n - 1, args.strip).round().astype(int)) if args.strip else set()
    for k, path in enumerate(src["files"]):
        try:
            image = read_image(path)
            depth = (
                read_depth(src["depth"][k], src["depth_scale"][k])
                if src["depth"] is not None
                else None
            )
            if depth is not None and depth.shape != image.shape[:2]:
                raise ValueError(
                    f"depth image {src['depth'][k]} is {depth.shape}, its frame "
                    f"{path} {image.shape[:2]}"
                )
            t0 = time.perf_counter()
            state, out = track(state, image, depth)
            out = jax.tree.map(np.asarray, jax.device_get(out))
            times.append(time.perf_counter() - t0)
        except ValueError as e:
            parser.error(f"frame {path}: {e}")
        gt = src["gt"][k] if src["gt"] is not None else None
        dets = []
        for s in np.flatnonzero(out.valid):
            o = int(out.obj_idx[s])
            det = {
                "slot": int(s),
                "obj_id": obj_ids[o],
                "name": names[obj_ids[o]],
                "score": float(out.score[s]),
                "R": out.R[s].astype(np.float64).tolist(),
                "t_m": out.t[s].astype(np.float64).tolist(),
            }
            if gt is not None and obj_ids[o] in gt.obj_id:
                g = int(np.flatnonzero(gt.obj_id == obj_ids[o])[0])
                fn = metrics.adds if sym[o] else metrics.add
                err = fn(out.R[s], out.t[s], gt.R[g], gt.t[g], points[o])
                det["add_s_m" if sym[o] else "add_m"] = err
                det["add_s_correct"] = bool(err < 0.1 * diam[o])
            dets.append(det)
        records.append(
            {
                "frame": k,
                "file": str(path),
                "im_id": src["ids"][k],
                "redetected": bool(out.redetected),
                "seconds": times[-1],
                "poses": dets,
            }
        )
        label = f"frame {src['ids'][k]}" + ("  re-detect" if out.redetected else "")
        overlay = _draw(image, src["K"], objects, out, gt, index_of, names, obj_ids, label)
        framed = add_legend(overlay, legend(gt is not None))
        if sink is None:
            sink = VideoSink(out_dir / "overlay.mp4", args.fps, framed.shape[1::-1])
        sink.write(framed)
        if k in strip_at:
            strip_frames.append(overlay)
    sink.close()
    written = [out_dir / "poses.json", sink.path]
    summary = {
        "checkpoint": str(args.checkpoint),
        "step": step,
        "frames": str(args.frames),
        "K": np.asarray(src["K"], np.float64).tolist(),
        "iterations": args.iterations,
        "fit_steps": args.fit_steps,
        "depth": src["depth"] is not None,
        "threshold": args.threshold,
        "init_gt": args.init_gt,
        "redetections": sum(r["redetected"] for r in records),
        "median_s_per_frame_after_first": float(np.median(times[1:])) if n > 1 else None,
        "per_frame": records,
    }
    (out_dir / "poses.json").write_text(json.dumps(summary, indent=1))
    if strip_frames:
        strip = add_legend(np.concatenate(strip_frames, axis=1), legend(src["gt"] is not None))
        if args.title:
            bar = np.zeros((20, strip.shape[1], 3), np.uint8)
            _label(bar, args.title, (4, 14), (255, 255, 255), 0.45)
            strip = np.concatenate([bar, strip], axis=0)
        written.append(write_image(out_dir / "strip.png", strip))
    correct = [p["add_s_correct"] for r in records for p in r["poses"] if "add_s_correct" in p]
    print(
        f"{n} frames, {summary['redetections']} re-detections, "
        f"{1e3 * (summary['median_s_per_frame_after_first'] or times[0]):.1f} ms per frame"
    )
    if src["gt"] is not None:
        total = sum(len(g.obj_id) for g in src["gt"])
        print(f"ADD(-S) < 10 % of the diameter: {sum(correct)} of {total} ground-truth poses")
    print("wrote " + ", ".join(str(p) for p in written))
    return summary


def cli() -> None:
    """The `jaxpose-track` console script (`main` without its return value)."""
    main()


if __name__ == "__main__":
    main()
