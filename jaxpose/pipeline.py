"""The whole estimator: PPN -> decode -> `lax.scan` of MARN refinements; `make_estimator`.

One refinement iteration (`refine_step`; paper, Sec. MARN), for every detection at its current
pose (R, t): render the object into a crop x crop window centred on its projected centre
(intrinsics `K_crop`), cut the real image at the same, sub-pixel place after masking it with
the projected 3D box padded by epsilon, run MARN on (render, real), and update the pose:
c <- c + dc, t_z <- t_z + dt_z, R <- dR R, t_x, t_y by eq. 1. With `pipeline.crop_mode="zoom"`
the window follows the projected box and is resized to the crop (`crops` module docstring);
MARN's centre shift is then in crop pixels (divided by the crop's scale for the image) and
its depth output a log depth ratio, the units the network sees; `pipeline.zoom_later` gives
iterations 2..T their own zoom (`iteration_zooms`). `refine` scans `refine_step`;
the number of iterations is static; gradients flow through every iteration, the render, the
crop position and the initial pose back into PPN unless `pipeline.stop_gradient_render` /
`stop_gradient_crop` / `stop_gradient_iterations` cut them.

Variables are one pytree `{"ppn": {"params", "batch_stats"}, "marn": {...}}`. Every function
here is pure and jit-safe; under jit nothing raises: invalid poses (non-finite, behind the
camera) come back finite with `valid=False`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxpose import compile_options, crops, decode, flow_pose, geometry
from jaxpose.config import Config
from jaxpose.decode import PPN_INPUT
from jaxpose.fit import Observation, fit_pose
from jaxpose.models.common import apply_module
from jaxpose.models.marn import MARN
from jaxpose.models.ppn import PPN
from jaxpose.objects import ObjectSet
from renderers import render


@struct.dataclass
class Poses:
    """What `estimate(images)` returns; D = pipeline.max_detections, T = iterations.

    R (B, D, 3, 3), t (B, D, 3) metres: final poses in the input camera.
    obj_idx (B, D) int32 index into the ObjectSet; score (B, D) PPN confidence;
    valid (B, D) bool; R_iters (B, D, T + 1, 3, 3), t_iters (B, D, T + 1, 3): the PPN pose
    (index 0) and the pose after each refinement iteration.
    """

    R: jax.Array
    t: jax.Array
    obj_idx: jax.Array
    score: jax.Array
    valid: jax.Array
    R_iters: jax.Array
    t_iters: jax.Array


@dataclasses.dataclass(frozen=True)
class PoseModel:
    """The two Flax modules of the method and the config that shapes them (static, hashable)."""

    cfg: Config
    num_classes: int

    @property
    def compute_dtype(self) -> Any:
        return jnp.bfloat16 if self.cfg.model.dtype == "bfloat16" else jnp.float32

    @property
    def ppn(self) -> PPN:
        m = self.cfg.model
        return PPN(
            num_classes=self.num_classes,
            width=m.ppn_width,
            head_width=m.ppn_head_width or None,
            dtype=self.compute_dtype,
            depth_prior_m=m.depth_prior_m,
            reorg=m.reorg,
            rotation=m.ppn_rotation,
            norm=m.ppn_norm,
        )

    @property
    def marn(self) -> MARN:
        m, p = self.cfg.model, self.cfg.pipeline
        return MARN(
            width=m.marn_width,
            pose_width=m.marn_pose_width or None,
            flow_width=m.marn_flow_width or None,
            flownet_batch_norm=m.flownet_batch_norm,
            norm=m.marn_norm,
            d_em=m.d_em,
            num_attention_maps=m.num_attention_maps,
            variant=m.variant,
            dtype=self.compute_dtype,
            dc_scale_px=p.dc_scale_px,
            dz_scale=p.dz_log_scale if p.crop_mode == "zoom" else p.dt_z_scale_m,
        )

    def init(self, key: jax.Array) -> dict[str, Any]:
        """Random variables of both nets: {"ppn": {...}, "marn": {...}}."""
        k_ppn, k_marn = jax.random.split(key)
        s = self.cfg.pipeline.crop_size
        image = jnp.zeros((1, PPN_INPUT, PPN_INPUT, 3), jnp.float32)
        crop = jnp.zeros((1, s, s, 3), jnp.float32)
        init_ppn = jax.jit(functools.partial(self.ppn.init, train=False))
        init_marn = jax.jit(functools.partial(self.marn.init, train=False))
        return {"ppn": dict(init_ppn(k_ppn, image)), "marn": dict(init_marn(k_marn, crop, crop))}


def prepare_ppn_input(images: jax.Array, K: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Resize (B, H, W, 3) images to 416 x 416 and scale K (B, 3, 3) accordingly.

    `jax.image.resize` samples at pixel centres, the convention of
    `geometry.intrinsics_for_resize`, so the 3D camera is unchanged.
    """
    b, h, w, _ = images.shape
    resized = jax.image.resize(images, (b, PPN_INPUT, PPN_INPUT, 3), method="linear")
    K_416 = geometry.intrinsics_for_resize(K, (h, w), (PPN_INPUT, PPN_INPUT))
    return resized, K_416


def sanitize_pose(
    R: jax.Array, t: jax.Array, min_t_z_m: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Replace non-finite or behind-camera poses by a finite placeholder; return a mask.

    R (..., 3, 3), t (..., 3) -> (R, t, ok (...)): R = identity, t = (0, 0, 1 m) where not ok.
    """
    ok = jnp.all(jnp.isfinite(R), axis=(-2, -1)) & jnp.all(jnp.isfinite(t), axis=-1)
    ok = ok & (t[..., 2] >= min_t_z_m)  # bounded_update clamps depth to exactly min_t_z_m
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    R = jnp.where(ok[..., None, None], R, eye)
    t_default = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], t.dtype), t.shape)
    t = jnp.where(ok[..., None], t, t_default)
    return R, t, ok


# bound of a zoom-mode depth output (a log ratio): one step changes the depth by at most e
MAX_DZ_LOG = 1.0


def bounded_update(
    R: jax.Array,
    t: jax.Array,
    marn_out: dict[str, jax.Array],
    K: jax.Array,
    cfg: Config,
    scale: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """The MARN update rule with a documented clamp of one step.

    marn_out: dq (..., 4), dc_px (..., 2) crop pixels, dz (...) (metres for fixed crops, log
    depth ratio for zoom crops); scale (...) crop pixels per image pixel (None: 1).
    |dc| <= pipeline.max_dc_px crop pixels per axis, |dt_z| <= pipeline.max_dt_z_m and the new
    depth stays >= pipeline.min_t_z_m, so a wild prediction cannot throw a pose behind the
    camera or to infinity. Non-finite network outputs become the identity update.
    """
    p = cfg.pipeline
    identity = jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32)
    dq = marn_out["dq"].astype(jnp.float32)
    dq = jnp.where(jnp.all(jnp.isfinite(dq), axis=-1, keepdims=True), dq, identity)
    dc = jnp.nan_to_num(marn_out["dc_px"].astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)
    dz = jnp.nan_to_num(marn_out["dz"].astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)
    dc = jnp.clip(dc, -p.max_dc_px, p.max_dc_px)
    if scale is not None:
        dc = dc / scale[..., None]
    if p.crop_mode == "zoom":
        dt = t[..., 2] * jnp.expm1(jnp.clip(dz, -MAX_DZ_LOG, MAX_DZ_LOG))
    else:
        dt = dz
    dt = jnp.clip(dt, -p.max_dt_z_m, p.max_dt_z_m)
    dt = jnp.maximum(dt, p.min_t_z_m - t[..., 2])
    return geometry.marn_update(R, t, dq, dc, dt, K)


@struct.dataclass
class StepRecord:
    """What one refinement iteration saw and did, N = B * D instances, S = crop size.

    R (N, 3, 3), t (N, 3): the pose it started from; K_crop (N, 3, 3); scale (N,) crop pixels
    per image pixel; rendered (N, S, S, 3) and real (N, S, S, 3) crops; depth (N, S, S) metres of
    the render (0 off the object); marn: MARN's outputs (dq (N, 4), dc_px (N, 2), dz (N,),
    flow (N, S, S, 2) or zeros (N, 1, 1, 2), attention (N, S, S, n) or zeros (N, 1, 1, 1);
    with `flow_pyramid`, also flowK (N, S / 2^K, S / 2^K, 2) for K = 2 .. 6);
    valid (N,) bool (new pose finite and in front, crop in view).
    """

    R: jax.Array
    t: jax.Array
    K_crop: jax.Array
    scale: jax.Array
    rendered: jax.Array
    real: jax.Array
    depth: jax.Array
    marn: dict[str, jax.Array]
    valid: jax.Array


@struct.dataclass
class Refinement:
    """Output of `refine`: N instances, T iterations.

    R_iters (N, T + 1, 3, 3), t_iters (N, T + 1, 3): index 0 is the input pose.
    attention (T, N, h, w, n) attention maps per iteration (zeros (T, N, 1, 1, 1) for variants
    without attention); valid (N,) bool; marn_variables: MARN variables with updated batch
    statistics (training mode); records: the StepRecord of every iteration, stacked (T, ...).
    """

    R_iters: jax.Array
    t_iters: jax.Array
    attention: jax.Array
    valid: jax.Array
    marn_variables: Any
    records: StepRecord


def real_crops(
    images: jax.Array,
    K: jax.Array,
    R: jax.Array,
    t: jax.Array,
    bbox_min: jax.Array,
    bbox_max: jax.Array,
    cfg: Config,
    zoom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The real crops of D poses per image (box-masked unless `pipeline.box_mask` is False),
    flattened to N = B * D.

    images (B, H, W, 3), K (B, 3, 3), R (B, D, 3, 3), t (B, D, 3), bbox_min / bbox_max
    (B, D, 3) -> crops (N, S, S, 3), K_crop (N, 3, 3), in_view (N,). The D crops of an image
    share that image (a vmap over slots, no copy per instance). zoom: a scalar array, this
    iteration's zoom (`iteration_zooms`; zoom crops only); None: `pipeline.zoom`.
    """
    p = cfg.pipeline
    size = p.crop_size
    b, d = R.shape[:2]

    if zoom is None:
        zoom = p.zoom if p.crop_mode == "zoom" else 0.0

    def per_slot(R_s, t_s, bmin_s, bmax_s):
        return crops.real_crop(
            images,
            K,
            R_s,
            t_s,
            bmin_s,
            bmax_s,
            (size, size),
            p.epsilon_px,
            p.mask_softness_px,
            zoom,
            p.box_mask,
        )

    crop, K_crop, ok = jax.vmap(per_slot, in_axes=1, out_axes=1)(R, t, bbox_min, bbox_max)
    n = b * d
    return crop.reshape(n, size, size, 3), K_crop.reshape(n, 3, 3), ok.reshape(n)


def refine_step(
    model: PoseModel,
    marn_variables: Any,
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
    R: jax.Array,
    t: jax.Array,
    obj_idx: jax.Array,
    train: bool = False,
    instance_mask: jax.Array | None = None,
    flow_pyramid: bool = False,
    zoom: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, Any, StepRecord]:
    """One refinement iteration: crop, render, MARN, bounded update (or, with
    `pipeline.pose_update="flow"`, the pose solved from MARN's flow: `jaxpose.flow_pose`).

    images (B, H, W, 3) float32 [0, 1], K (B, 3, 3); R (B, D, 3, 3), t (B, D, 3) metres;
    obj_idx (B, D) int32; instance_mask (N,) bool, the instances that count in MARN's batch
    statistics in training mode (None: all); flow_pyramid: the record's `marn` also holds
    FlowNetS's raw levels flow2 .. flow6 (the multi-scale L_flow's inputs, variants 2-4); zoom
    as in `real_crops`. Returns (R_new (B, D, 3, 3), t_new (B, D, 3), MARN
    variables (with updated batch statistics in training mode), StepRecord over N = B * D
    instances).
    """
    p = model.cfg.pipeline
    b, d = obj_idx.shape
    n, size = b * d, p.crop_size
    meshes = objects.meshes
    R_c, t_c = jax.lax.stop_gradient((R, t)) if p.stop_gradient_crop else (R, t)
    real, K_crop, in_view = real_crops(
        images, K, R_c, t_c, meshes.bbox_min[obj_idx], meshes.bbox_max[obj_idx], model.cfg, zoom
    )
    # non-finite image pixels (a damaged frame) would turn MARN's outputs and attention maps
    # into NaN: they enter as 0 and the instance is marked invalid
    finite = jnp.isfinite(real)
    in_view = in_view & jnp.all(finite, axis=(1, 2, 3))
    real = jnp.where(finite, real, 0.0)
    K_inst = jnp.broadcast_to(K[:, None], (b, d, 3, 3)).reshape(n, 3, 3)
    scale = K_crop[:, 0, 0] / K_inst[:, 0, 0]
    image = render(
        meshes,
        obj_idx.reshape(n),
        R.reshape(n, 3, 3),
        t.reshape(n, 3),
        K_crop,
        height=size,
        width=size,
        stop_gradient=p.stop_gradient_render,
    )
    if flow_pyramid and model.cfg.model.variant >= 2:
        # FlowNetS's sown levels, for the multi-scale L_flow
        stats = ["batch_stats"] if train and "batch_stats" in marn_variables else []
        out, state = model.marn.apply(
            marn_variables, image.rgb, real, train=train, mask=instance_mask,
            mutable=["intermediates", *stats],
        )  # fmt: skip
        sown = state["intermediates"]["flownet"]
        out = {**out, **{k: v[0] for k, v in sown.items()}}
        if stats:
            marn_variables = {**marn_variables, "batch_stats": state["batch_stats"]}
    else:
        out, marn_variables = apply_module(
            model.marn, marn_variables, image.rgb, real, train=train, mask=instance_mask
        )
    if p.pose_update == "flow":
        R_new, t_new, solved = flow_pose.pose_from_flow(
            image.depth,
            K_crop,
            R.reshape(n, 3, 3),
            t.reshape(n, 3),
            out["flow"],
            iterations=p.flow_pose_iterations,
            solve_depth=p.flow_pose_depth,
        )
    else:
        R_new, t_new = bounded_update(
            R.reshape(n, 3, 3), t.reshape(n, 3), out, K_inst, model.cfg, scale
        )
        solved = True
    R_new, t_new, ok = sanitize_pose(R_new, t_new, p.min_t_z_m)
    ok = ok & solved
    zeros = {"attention": jnp.zeros((n, 1, 1, 1)), "flow": jnp.zeros((n, 1, 1, 2))}
    marn_out = {k: (zeros[k] if v is None else v.astype(jnp.float32)) for k, v in out.items()}
    record = StepRecord(
        R=R.reshape(n, 3, 3),
        t=t.reshape(n, 3),
        K_crop=K_crop,
        scale=scale,
        rendered=image.rgb,
        real=real,
        depth=image.depth,
        marn=marn_out,
        valid=ok & in_view,
    )
    return R_new.reshape(b, d, 3, 3), t_new.reshape(b, d, 3), marn_variables, record


def iteration_zooms(cfg: Config, iterations: int) -> jax.Array | None:
    """The zoom of each refinement iteration, (T,) float32: `pipeline.zoom` for the first and
    `pipeline.zoom_later` for the others; None where every iteration uses the config's one
    (fixed crops, `zoom_later` 0 or equal to `zoom`), which keeps the zoom a static number."""
    p = cfg.pipeline
    if p.crop_mode != "zoom" or p.zoom_later <= 0 or p.zoom_later == p.zoom or iterations < 1:
        return None
    return jnp.array([p.zoom] + [p.zoom_later] * (iterations - 1), jnp.float32)


def refine(
    model: PoseModel,
    marn_variables: Any,
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
    R0: jax.Array,
    t0: jax.Array,
    obj_idx: jax.Array,
    iterations: int,
    train: bool = False,
    instance_mask: jax.Array | None = None,
    flow_pyramid: bool = False,
) -> Refinement:
    """Refine D poses per image with MARN, `iterations` times: a `lax.scan` of `refine_step`.

    images (B, H, W, 3) float32 [0, 1] in the camera K (B, 3, 3); R0 (B, D, 3, 3), t0 (B, D, 3)
    metres; obj_idx (B, D) int32; instance_mask (N,) bool and flow_pyramid as in `refine_step`.
    Returns a Refinement whose per-instance arrays are flattened to N = B * D (row-major over
    (B, D)).
    """
    p = model.cfg.pipeline
    b, d = obj_idx.shape
    n = b * d
    R0, t0, valid = sanitize_pose(R0, t0, p.min_t_z_m)

    def step(carry, zoom):
        R, t, variables = carry  # R (B, D, 3, 3), t (B, D, 3)
        R_new, t_new, variables, record = refine_step(
            model, variables, objects, images, K, R, t, obj_idx, train, instance_mask,
            flow_pyramid, zoom,
        )  # fmt: skip
        # the next iteration starts from this one's pose as a constant; the first keeps the
        # gradient into R0, t0 (PPN's poses)
        pose = (R_new, t_new)
        R_next, t_next = jax.lax.stop_gradient(pose) if p.stop_gradient_iterations else pose
        return (R_next, t_next, variables), (R_new, t_new, record)

    # unrolled: straight-line code without a while loop (unroll > length: JAX keeps the loop
    # for unroll=True at length 1)
    unroll = iterations + 1 if p.unroll_iterations else 1
    (_, _, marn_variables), (R_seq, t_seq, records) = jax.lax.scan(
        step, (R0, t0, marn_variables), iteration_zooms(model.cfg, iterations),
        length=iterations, unroll=unroll,
    )  # fmt: skip
    # (T, B, D, ...) -> (N, T + 1, ...)
    R_iters = jnp.concatenate([R0[None], R_seq], axis=0).reshape(iterations + 1, n, 3, 3)
    t_iters = jnp.concatenate([t0[None], t_seq], axis=0).reshape(iterations + 1, n, 3)
    ok_all = valid.reshape(n) & jnp.all(records.valid, axis=0)
    return Refinement(
        R_iters=jnp.moveaxis(R_iters, 0, 1),
        t_iters=jnp.moveaxis(t_iters, 0, 1),
        attention=records.marn["attention"],
        valid=ok_all,
        marn_variables=marn_variables,
        records=records,
    )


def detect(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
) -> decode.Detections:
    """PPN + decode alone, inference mode: the detections refinement starts from.

    images (B, H, W, 3) float32 [0, 1], K (B, 3, 3) -> Detections (B, D =
    `pipeline.max_detections`), poses in the input camera."""
    p = model.cfg.pipeline
    image_416, K_416 = prepare_ppn_input(images, K)
    out = model.ppn.apply(variables["ppn"], image_416, train=False)
    return decode.decode(
        out,
        K_416,
        objects.box_corners(),
        max_detections=p.max_detections,
        conf_threshold=p.conf_threshold,
        nms_iou=p.nms_iou,
        allocentric=model.cfg.model.ppn_allocentric,
    )


def estimate_poses(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
    iterations: int | None = None,
) -> Poses:
    """PPN + decode + refinement, inference mode.

    images (B, H, W, 3) float32 [0, 1], K (B, 3, 3)."""
    return estimate_with_records(model, variables, objects, images, K, iterations)[0]


def estimate_with_records(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
    iterations: int | None = None,
) -> tuple[Poses, StepRecord]:
    """`estimate_poses` and what each refinement iteration saw and did: the StepRecords
    stacked (T, N = B * D, ...), instance n = b * D + d (render, real crop, K_crop, MARN's
    outputs at the pose it started from)."""
    iterations = model.cfg.pipeline.iterations if iterations is None else iterations
    det = detect(model, variables, objects, images, K)
    ref = refine(
        model, variables["marn"], objects, images, K, det.R, det.t, det.class_idx, iterations
    )
    b, d = det.class_idx.shape
    R_iters = ref.R_iters.reshape(b, d, iterations + 1, 3, 3)
    t_iters = ref.t_iters.reshape(b, d, iterations + 1, 3)
    poses = Poses(
        R=R_iters[:, :, -1],
        t=t_iters[:, :, -1],
        obj_idx=det.class_idx,
        score=det.score,
        valid=det.valid & ref.valid.reshape(b, d),
        R_iters=R_iters,
        t_iters=t_iters,
    )
    return poses, ref.records


def as_float_images(images: jax.Array) -> jax.Array:
    """float32 images in [0, 1]: uint8 scaled by 1 / 255, other dtypes cast."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def check_images(images: Any, height: int | None = None, width: int | None = None) -> None:
    """Raise a ValueError naming `images` unless it is (B, H, W, 3) uint8 or float."""
    if not hasattr(images, "shape"):
        raise ValueError(
            f"images: expected an array (B, H, W, 3), got {type(images).__name__} "
            "(wrap it with np.asarray)"
        )
    shape = tuple(images.shape)
    dtype = images.dtype
    if len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"images: expected shape (B, H, W, 3) RGB, got {shape}")
    if dtype is None or not (jnp.issubdtype(dtype, jnp.floating) or jnp.dtype(dtype) == jnp.uint8):
        raise ValueError(f"images: expected uint8 or float dtype, got {dtype}")
    if height is not None and (shape[1], shape[2]) != (height, width):
        raise ValueError(
            f"images: expected {height} x {width} images (the camera's size), "
            f"got {shape[1]} x {shape[2]}"
        )


def check_intrinsics(K: Any, where: str) -> np.ndarray:
    """K (3, 3) pixels -> numpy float32 (3, 3), the one check of a camera matrix (the API's
    `camera`, predict's camera files). Raises a ValueError starting with `where` unless K is
    numeric, 3 x 3, finite in float32 and a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    with fx, fy > 0 (the zeros and the last row exact: the geometry assumes them)."""
    try:
        K = np.asarray(K, np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: K is not a numeric 3 x 3 matrix ({e})") from None
    if K.shape != (3, 3):
        raise ValueError(f"{where}: expected a finite 3 x 3 intrinsics matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(
            f"{where}: expected a finite 3 x 3 intrinsics matrix, got non-finite entries "
            f"{K.tolist()}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0) or K[1, 0] != 0 or not np.array_equal(K[2], [0, 0, 1]):
        raise ValueError(
            f"{where}: not an intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
            f"fx, fy > 0: got {K.tolist()}"
        )
    return K


def check_camera(camera: Any) -> tuple[np.ndarray, int | None, int | None]:
    """camera: K (3, 3) or {"K", "height", "width"} -> (K float32, height, width).

    Raises a ValueError naming `camera` unless K passes `check_intrinsics`.
    """
    if isinstance(camera, dict):
        if "K" not in camera:
            raise ValueError(f"camera: a dict needs a 'K' entry, got keys {sorted(camera)}")
        K = camera["K"]
        height, width = camera.get("height"), camera.get("width")
        if (height is None) != (width is None):
            raise ValueError("camera: give both 'height' and 'width', or neither")
    else:
        K, height, width = camera, None, None
    return check_intrinsics(K, "camera"), height, width


# fit_detections' default fit_pose weights (the estimator has no masks; see its docstring)
FIT_WEIGHTS = {"depth": 1.0}


def fit_detections(
    objects: ObjectSet,
    images: jax.Array,
    K: jax.Array,
    poses: Poses,
    steps: int,
    options: dict[str, Any] | None = None,
    depth: jax.Array | None = None,
) -> Poses:
    """`jaxpose.fit_pose` of every detection against its own image, after refinement.

    images (B, H, W, 3) float32 [0, 1], K (B, 3, 3), depth (B, H, W) metres (0: unknown) or
    None. `options` are fit_pose's keyword arguments (weights, learning_rate, crop_size, zoom,
    ...); the default weights are {"depth": 1.0}: without a mask, observed depth (background
    included, as an RGB-D camera sees it) is what pins the pose: on tests/test_fit.py's scenes
    with a wall behind the objects (50 steps, 10 scenes of 6 objects) it took the mean
    translation error per scene from 9-12 % to 0.8-1.2 % of the diameter, where the RGB term
    against the image alone made it 2-3x worse (compared inside the render's own silhouette,
    the image lets the silhouette slide or shrink onto any patch of matching colour; a
    two-region colour term did no better on those scenes, whose objects and background share
    their mean colour: bench/NOTES.md).
    R, t become the fitted poses where both the detection and the fit are valid, and stay
    MARN's elsewhere; R_iters, t_iters keep PPN's and MARN's stages.
    """
    options = {"weights": FIT_WEIGHTS, **(options or {})}

    def one(image, depth_b, K_b, obj_idx, R, t, valid):
        obs = Observation(image=image, depth=depth_b)
        fit = fit_pose(objects, obj_idx, R, t, K_b, obs, steps=steps, **options)
        ok = fit.valid & valid
        return jnp.where(ok[:, None, None], fit.R, R), jnp.where(ok[:, None], fit.t, t)

    R, t = jax.vmap(one)(images, depth, K, poses.obj_idx, poses.R, poses.t, poses.valid)
    return poses.replace(R=R, t=t)


@functools.cache
def jitted_estimator(
    model: PoseModel,
    iterations: int,
    with_records: bool = False,
    fit_steps: int = 0,
    fit_options: tuple[tuple[str, Any], ...] = (),
) -> Callable[..., Any]:
    """`(variables, objects, K (3, 3) or (B, 3, 3), images[, depth]) -> Poses`, jitted once per
    model (with_records: `-> (Poses, StepRecord)`, as `estimate_with_records`). fit_steps > 0
    runs `fit_detections` for that many steps after the refinement, with fit_options (fit_pose's
    keyword arguments as sorted (name, value) pairs, hashable) and depth (B, H, W) or None.

    Cached on the (hashable, static) model, iteration count and fit settings, so estimators
    made for new variables or cameras reuse the compiled function.
    """
    estimate = estimate_with_records if with_records else estimate_poses
    options = {k: (dict(v) if k == "weights" else v) for k, v in fit_options}

    @compile_options.jit
    def run(variables, objects, K, images, depth=None):
        images = as_float_images(images)
        K_b = jnp.broadcast_to(K, (images.shape[0], 3, 3))
        out = estimate(model, variables, objects, images, K_b, iterations)
        if not fit_steps:
            return out
        poses, records = out if with_records else (out, None)
        poses = fit_detections(objects, images, K_b, poses, fit_steps, options, depth)
        return (poses, records) if with_records else poses

    return run


def hashable_fit_options(fit_options: dict[str, Any] | None) -> tuple[tuple[str, Any], ...]:
    """fit_pose's keyword arguments as sorted pairs (the weights dict too), for the cache."""
    if fit_options is None:
        return ()
    if not isinstance(fit_options, dict):
        raise TypeError(f"fit_options must be a dict of fit_pose arguments, got {fit_options!r}")
    if "steps" in fit_options:
        raise ValueError("fit_options must not hold 'steps': pass fit_steps")
    out = []
    for k, v in sorted(fit_options.items()):
        if k == "weights":
            v = tuple(sorted(dict(v).items()))
        elif isinstance(v, list | np.ndarray):
            v = tuple(np.asarray(v).tolist())
        out.append((k, v))
    return tuple(out)


def make_estimator(
    variables: Any,
    objects: ObjectSet,
    camera: Any,
    config: Config,
    iterations: int | None = None,
    fit_steps: int = 0,
    fit_options: dict[str, Any] | None = None,
) -> Callable[..., Poses]:
    """Return `estimate(images) -> Poses`, a pure, already jitted function.

    variables: {"ppn": ..., "marn": ...} (a checkpoint's params). objects: the ObjectSet the
    nets were trained on. camera: K (3, 3) in pixels of the input images, or a dict with "K",
    "height" and "width". images: (B, H, W, 3) uint8 or float32 in [0, 1].
    fit_steps: K > 0 adds `jaxpose.fit_pose` (K steps) after MARN (`fit_detections`) and the
    function becomes `estimate(images, depth) -> Poses`, depth (B, H, W) metres from an RGB-D
    camera aligned with the images (0 where unknown); fit_options: fit_pose's keyword
    arguments (learning_rate, zoom, weights: default {"depth": 1.0}, "rgb" may join). With a
    segmenter's masks instead of depth, call `fit_pose` on the returned poses.

    The returned function also works inside the caller's own `jax.jit`, `jax.vmap` (over a
    leading axis of images) and `jax.grad` (with respect to the images).
    """
    K, height, width = check_camera(camera)
    model = PoseModel(cfg=config, num_classes=objects.num_classes)
    iterations = config.pipeline.iterations if iterations is None else iterations
    K = jnp.asarray(K)
    if isinstance(fit_steps, bool) or not isinstance(fit_steps, int | np.integer) or fit_steps < 0:
        raise ValueError(f"fit_steps must be an int >= 0, got {fit_steps!r}")
    options = hashable_fit_options(fit_options)
    weights = dict(dict(options).get("weights", FIT_WEIGHTS))
    if fit_steps and "mask" in weights:
        raise ValueError(
            "fit_options weights: the estimator has no masks; drop 'mask' or call "
            "jaxpose.fit_pose with a segmenter's masks"
        )
    run = jitted_estimator(model, iterations, False, int(fit_steps), options)

    if not fit_steps:

        def estimate(images: jax.Array) -> Poses:
            check_images(images, height, width)
            return run(variables, objects, K, images)

        return estimate

    def estimate_and_fit(images: jax.Array, depth: jax.Array | None = None) -> Poses:
        check_images(images, height, width)
        if depth is None and "depth" in weights:
            raise ValueError(
                "estimate(images, depth): make_estimator(fit_steps > 0) fits the poses to "
                "observed depth; pass depth (B, H, W) metres, or fit_options weights without "
                "'depth'"
            )
        if depth is not None and tuple(np.shape(depth)) != tuple(np.shape(images))[:3]:
            raise ValueError(
                f"depth must have shape {tuple(np.shape(images))[:3]} (B, H, W of the images), "
                f"got {tuple(np.shape(depth))}"
            )
        return run(variables, objects, K, images, depth)

    return estimate_and_fit
