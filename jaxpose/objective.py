"""The loss of one batch: what `jaxpose.train` minimises and benches and tests call.

PPN on the 416 x 416 image gives the pose at each object's responsible cell (L_pose, ADD or
ADD-S form) and the confidence grid (L_conf, lambda weights 5 / 0.5 until
`loss.lambda_switch_epoch`, then 1 / 1, `lambdas_for_epoch`). MARN starts from a mix of
perturbed ground-truth poses and PPN's own poses (`marn_training_inputs`), refines them
`train.train_iterations` times (L_ref on every iteration's pose, averaged), with L_orth on the
attention maps (kappa ramped by `orth_scale`). Beyond the paper: L_update and L_flow
(`marn_supervision`, `jaxpose.supervision`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxpose import decode, geometry, losses, supervision
from jaxpose.config import Config
from jaxpose.data.targets import perturb_pose
from jaxpose.models.common import apply_module
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import (
    MAX_DZ_LOG,
    PPN_INPUT,
    PoseModel,
    prepare_ppn_input,
    refine,
    sanitize_pose,
)
from renderers import render


def ppn_pose_at_cells(
    out: dict[str, jax.Array],
    K_416: jax.Array,
    t_gt: jax.Array,
    obj_idx: jax.Array,
    allocentric: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """PPN's pose at the cell responsible for each ground-truth instance.

    out: PPN outputs (B, S, S, C, ...); K_416 (B, 3, 3); t_gt (B, O, 3); obj_idx (B, O).
    The responsible cell holds the projected object centre (`decode.center_to_cell`, the
    convention of the targets). Returns R (B, O, 3, 3), t (B, O, 3) in the camera of K_416
    (the input camera), and its parts: the centre (B, O, 2) px of the 416 input, t_z (B, O) m.
    allocentric: PPN's quaternions are allocentric (`model.ppn_allocentric`).
    """
    s = out["conf"].shape[1]
    c_px, _ = geometry.center_from_translation(t_gt, K_416[:, None])
    cell_ij, _ = decode.center_to_cell(c_px, s, PPN_INPUT)
    i, j = cell_ij[..., 0], cell_ij[..., 1]
    b = jnp.arange(t_gt.shape[0])[:, None]
    quat = out["quat"][b, i, j, obj_idx].astype(jnp.float32)
    offset = out["offset"][b, i, j, obj_idx].astype(jnp.float32)
    t_z = out["t_z_m"][b, i, j, obj_idx].astype(jnp.float32)
    R, t, center = decode.pose_at_cell(
        quat, offset, t_z, cell_ij, K_416[:, None], s, PPN_INPUT, allocentric
    )
    return R, t, center, t_z


def ppn_pose_loss(
    R: jax.Array,
    t: jax.Array,
    center: jax.Array,
    t_z: jax.Array,
    K_416: jax.Array,
    R_gt: jax.Array,
    t_gt: jax.Array,
    points: jax.Array,
    symmetric: jax.Array,
    valid: jax.Array,
    cfg: Config,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_pose of PPN's poses at the responsible cells (`ppn_pose_at_cells`: R, t, center,
    t_z; K_416 (B, 3, 3); the rest (B, O, ...)) in the form `loss.pose_form` names, and the
    disentangled form's terms (empty for "add")."""
    lc = cfg.loss
    if lc.pose_form == "add":
        L = losses.pose_loss_auto(
            R, t, R_gt, t_gt, points, symmetric, mask=valid, chunk_size=lc.sym_chunk
        )
        return L, {}
    K = K_416[:, None]
    c_gt, z_gt = geometry.center_from_translation(t_gt, K)
    parts = losses.pose_loss_disentangled(
        R,
        geometry.translation_from_center(center, z_gt, K),
        geometry.translation_from_center(c_gt, t_z, K),
        R_gt,
        t_gt,
        points,
        symmetric,
        mask=valid,
        chunk_size=lc.sym_chunk,
    )
    L = lc.pose_rot_weight * parts["rot"] + parts["center"] + parts["depth"]
    return L, {f"L_pose_{k}": jax.lax.stop_gradient(v) for k, v in parts.items()}


def training_perturbation(
    key: jax.Array, R: jax.Array, t: jax.Array, diameter_m: jax.Array, cfg: Config
) -> tuple[jax.Array, jax.Array]:
    """Ground-truth poses perturbed as MARN's training inputs are (`train.perturb_*`)."""
    t_cfg = cfg.train
    return perturb_pose(
        key,
        R,
        t,
        diameter_m,
        rot_range_deg=(t_cfg.perturb_rot_deg_min, t_cfg.perturb_rot_deg_max),
        trans_range_frac=(0.0, t_cfg.perturb_trans_frac_max),
    )


def ppn_pose_in_range(
    R: jax.Array,
    t: jax.Array,
    R_gt: jax.Array,
    t_gt: jax.Array,
    diameter_m: jax.Array,
    cfg: Config,
) -> jax.Array:
    """Whether each pose is within MARN's training perturbation of the ground truth: rotation
    error <= `train.perturb_rot_deg_max` and translation error <= `perturb_trans_frac_max`
    diameters. R (..., 3, 3), t (..., 3), diameter (...) -> bool (...). Symmetric objects are
    judged by plain rotation error too (conservative: a symmetric twin counts as out of range).
    """
    t_cfg = cfg.train
    rot = geometry.rotation_error_deg(jax.lax.stop_gradient(R), R_gt)
    trans = geometry.translation_error_m(jax.lax.stop_gradient(t), t_gt)
    return (rot <= t_cfg.perturb_rot_deg_max) & (trans <= t_cfg.perturb_trans_frac_max * diameter_m)


def marn_training_inputs(
    key: jax.Array,
    R_ppn: jax.Array | None,
    t_ppn: jax.Array | None,
    R_gt: jax.Array,
    t_gt: jax.Array,
    diameter_m: jax.Array,
    cfg: Config,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The poses MARN refines in training, per instance (...): perturbed ground truth (no
    gradient) with probability `train.marn_gt_fraction`, else PPN's pose (gradient into PPN),
    which `train.marn_ppn_in_range_only` admits only within the perturbation range; R_ppn and
    t_ppn None (MARN trained alone): the perturbed ground truth of every instance.
    R (..., 3, 3), t (..., 3), diameter (...) -> R0, t0, use_gt bool (...)."""
    k_perturb, k_mix = jax.random.split(key)
    R_pert, t_pert = training_perturbation(k_perturb, R_gt, t_gt, diameter_m, cfg)
    if R_ppn is None:
        return (
            jax.lax.stop_gradient(R_pert),
            jax.lax.stop_gradient(t_pert),
            jnp.ones(R_gt.shape[:-2], bool),
        )
    use_gt = jax.random.bernoulli(k_mix, cfg.train.marn_gt_fraction, R_gt.shape[:-2])
    if cfg.train.marn_ppn_in_range_only:
        use_gt = use_gt | ~ppn_pose_in_range(R_ppn, t_ppn, R_gt, t_gt, diameter_m, cfg)
    R0 = jnp.where(use_gt[..., None, None], jax.lax.stop_gradient(R_pert), R_ppn)
    t0 = jnp.where(use_gt[..., None], jax.lax.stop_gradient(t_pert), t_ppn)
    return R0, t0, use_gt


def compute_losses(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    batch: dict[str, jax.Array],
    key: jax.Array,
    lambdas: jax.Array,
    train: bool = True,
    orth_scale: jax.Array | float = 1.0,
    ppn: bool = True,
) -> tuple[jax.Array, tuple[dict[str, jax.Array], Any]]:
    """L_total of one batch and its terms; also the variables with updated batch statistics.

    batch: image (B, H, W, 3) [0, 1], K (B, 3, 3), obj_idx (B, O), R (B, O, 3, 3), t (B, O, 3),
    obj_valid (B, O), conf (B, S, S, C), cell_mask (B, S, S, C). lambdas: (lambda_obj,
    lambda_noobj) as a traced (2,) array so the schedule does not recompile; orth_scale
    multiplies kappa (the `loss.orth_warmup_steps` ramp). `ppn=False` (MARN trained alone)
    leaves PPN out: no L_pose or L_conf, PPN's variables returned as given, and MARN refines
    perturbed ground truth only, drawn as with PPN (its MARN terms equal those of `ppn=True`
    with `train.marn_gt_fraction=1`).
    """
    cfg = model.cfg
    lc = cfg.loss
    images, K = batch["image"], batch["K"]
    obj_idx, valid = batch["obj_idx"], batch["obj_valid"]
    R_gt, t_gt = batch["R"], batch["t"]
    points = objects.meshes.points[obj_idx]  # (B, O, M, 3)
    symmetric = objects.symmetric[obj_idx]
    diameter = objects.meshes.diameter[obj_idx]

    terms, pose_parts, ppn_vars = {}, {}, variables["ppn"]
    R_ppn = t_ppn = None
    if ppn:
        image_416, K_416 = prepare_ppn_input(images, K)
        out, ppn_vars = _apply_train(model.ppn, variables["ppn"], image_416, train)
        R_ppn, t_ppn, c_ppn, z_ppn = ppn_pose_at_cells(
            out, K_416, t_gt, obj_idx, cfg.model.ppn_allocentric
        )
        terms["pose"], pose_parts = ppn_pose_loss(
            R_ppn, t_ppn, c_ppn, z_ppn, K_416, R_gt, t_gt, points, symmetric, valid, cfg
        )
        terms["conf"] = losses.conf_loss(
            out["conf"].astype(jnp.float32),
            batch["conf"],
            batch["cell_mask"],
            lambda_obj=lambdas[0],
            lambda_noobj=lambdas[1],
        )
    R0, t0, use_gt = marn_training_inputs(key, R_ppn, t_ppn, R_gt, t_gt, diameter, cfg)
    R0, t0, ok0 = sanitize_pose(R0, t0, cfg.pipeline.min_t_z_m)

    iters = cfg.train.train_iterations
    marn_vars = variables["marn"]
    if iters > 0:
        n = obj_idx.size
        mask = (valid & ok0).reshape(n)
        # padded object slots stay out of MARN's batch statistics
        ref = refine(
            model, marn_vars, objects, images, K, R0, t0, obj_idx, iters, train,
            instance_mask=mask, flow_pyramid=lc.flow_multiscale and lc.flow_weight > 0,
        )  # fmt: skip
        marn_vars = ref.marn_variables
        pts = points.reshape(n, *points.shape[2:])
        sym = symmetric.reshape(n)
        R_g, t_g = R_gt.reshape(n, 3, 3), t_gt.reshape(n, 3)
        # L_ref of every stage's pose: index 0 is MARN's input, 1..T the refined poses
        per_stage = [
            losses.ref_loss(
                ref.R_iters[:, k],
                ref.t_iters[:, k],
                R_g,
                t_g,
                pts,
                sym,
                mask,
                chunk_size=lc.sym_chunk,
            )
            for k in range(iters + 1)
        ]
        # deep supervision of the unrolled scan: the refined poses' L_ref, averaged
        terms["ref"] = jnp.mean(jnp.stack(per_stage[1:]))
        terms["orth"] = orth_scale * losses.orth_loss(
            ref.attention, mask=jnp.broadcast_to(mask, (iters, n))
        )
        terms |= marn_supervision(model, objects, ref.records, R_g, t_g, obj_idx, sym, mask)
        diagnostics = {  # not part of L_total
            # the same loss on MARN's input poses: L_ref below it means the refinement helps
            "L_ref_input": jax.lax.stop_gradient(per_stage[0]),
            # share of the valid MARN inputs that are PPN's poses (the rest: perturbed GT)
            "marn_ppn_share": jnp.sum(~use_gt & valid) / jnp.maximum(jnp.sum(valid), 1),
            # 1: uniform attention maps, H W: one-hot (what L_orth pulls towards)
            "attention_peak": supervision.attention_peak(
                jax.lax.stop_gradient(ref.attention), jnp.broadcast_to(mask, (iters, n))
            ),
        }
    else:
        diagnostics = {}
    diagnostics |= pose_parts  # not part of L_total either
    total, terms = losses.total_loss(
        terms,
        alpha=lc.alpha,
        beta=lc.beta,
        gamma=lc.gamma,
        kappa=lc.kappa,
        update_weight=lc.update_weight,
        flow_weight=lc.flow_weight,
    )
    terms = {f"L_{k}": v for k, v in terms.items()} | diagnostics
    return total, (terms, {"ppn": ppn_vars, "marn": marn_vars})


def marn_supervision(
    model: PoseModel,
    objects: ObjectSet,
    records: Any,
    R_gt: jax.Array,
    t_gt: jax.Array,
    obj_idx: jax.Array,
    symmetric: jax.Array,
    mask: jax.Array,
) -> dict[str, jax.Array]:
    """L_update of every iteration (always; weighted by `loss.update_weight`) and, when
    `loss.flow_weight` > 0 and the variant has a flow net, L_flow (`jaxpose.supervision`).

    records: the refinement's StepRecord stacked over T iterations of N instances; R_gt
    (N, 3, 3), t_gt (N, 3); obj_idx (B, D); symmetric, mask (N,).
    """
    p, lc = model.cfg.pipeline, model.cfg.loss
    T, n = records.scale.shape
    zoom = p.crop_mode == "zoom"
    every = lambda x: jnp.broadcast_to(x[None], (T, *x.shape))  # noqa: E731  (N, ...) -> (T, N, ...)
    target = jax.lax.stop_gradient(
        supervision.ideal_update(
            records.R, records.t, every(R_gt), every(t_gt), records.K_crop, zoom
        )
    )
    masks = every(mask) & records.valid
    out = {
        "update": supervision.update_loss(
            records.marn,
            target,
            every(symmetric),
            masks,
            dc_unit_px=p.dc_scale_px,
            dz_unit=model.marn.dz_scale,
            max_dc_px=p.max_dc_px,
            max_dz=MAX_DZ_LOG if zoom else p.max_dt_z_m,
            rot_weight=lc.update_rot_weight,
        )
    }
    if lc.flow_weight > 0 and model.cfg.model.variant >= 2:
        flat = lambda x: x.reshape(T * n, *x.shape[2:])  # noqa: E731
        fixed = lambda x: jax.lax.stop_gradient(flat(x))  # noqa: E731  (the target's inputs)
        flow_gt, valid = rendered_true_flow(
            objects,
            jnp.tile(obj_idx.reshape(n), T),
            fixed(records.depth),
            fixed(records.K_crop),
            fixed(records.R),
            fixed(records.t),
            jnp.tile(R_gt, (T, 1, 1)),
            jnp.tile(t_gt, (T, 1)),
        )
        if lc.flow_multiscale:
            pyramid = {int(k[len("flow") :]): flat(v) for k, v in records.marn.items()
                       if k.startswith("flow") and k[len("flow") :].isdigit()}  # fmt: skip
            out["flow"], _ = supervision.multiscale_flow_loss(
                pyramid, flow_gt, valid, masks.reshape(T * n), model.marn.flownet().div_flow
            )
        else:
            out["flow"] = supervision.flow_loss(
                flat(records.marn["flow"]), flow_gt, valid, masks.reshape(T * n)
            )
    return out


def rendered_true_flow(
    objects: ObjectSet,
    obj_idx: jax.Array,
    depth: jax.Array,
    K_crop: jax.Array,
    R: jax.Array,
    t: jax.Array,
    R_gt: jax.Array,
    t_gt: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """`supervision.true_flow` from the render at (R, t) to the real crop: the ground truth is
    rendered through the same K_crop for its visibility test. obj_idx (N,); depth (N, S, S)
    of the render at (R, t); K_crop, R (N, 3, 3); t (N, 3); R_gt, t_gt likewise -> flow
    (N, S, S, 2) pixels, valid (N, S, S)."""
    s = depth.shape[1]
    gt = render(objects.meshes, obj_idx, R_gt, t_gt, K_crop, height=s, width=s, stop_gradient=True)
    return supervision.true_flow(depth, K_crop, R, t, R_gt, t_gt, gt.depth)


def _apply_train(module, variables, x, train):
    return apply_module(module, variables, x, train=train)


def orth_scale(cfg: Config, step: jax.Array) -> jax.Array | float:
    """The factor of kappa at `step`: a linear ramp over `loss.orth_warmup_steps` (0: none)."""
    warm = cfg.loss.orth_warmup_steps
    return jnp.minimum(1.0, step / warm) if warm > 0 else 1.0


BATCH_KEYS = ("image", "K", "obj_idx", "R", "t", "obj_valid", "conf", "cell_mask")


def device_batch(batch: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of a loader batch that the step uses, with the dtypes it expects."""
    out = {k: np.asarray(batch[k]) for k in BATCH_KEYS}
    for k in ("image", "K", "R", "t", "conf"):
        out[k] = out[k].astype(np.float32)
    out["obj_idx"] = out["obj_idx"].astype(np.int32)
    out["obj_valid"] = out["obj_valid"].astype(bool)
    out["cell_mask"] = out["cell_mask"].astype(bool)
    return out


def lambdas_for_epoch(cfg: Config, epoch: int) -> np.ndarray:
    if epoch >= cfg.loss.lambda_switch_epoch:
        return np.array([1.0, 1.0], np.float32)
    return np.array([cfg.loss.lambda_obj, cfg.loss.lambda_noobj], np.float32)
