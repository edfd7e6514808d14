"""Joint training of PPN and MARN: `python -m jaxpose.train --config configs/<name> --workdir DIR`.

The loop, top to bottom (Flax-examples style, no trainer framework):
  load config -> data (generated on first use for the synthetic set) -> objects -> state ->
  for each step: batch -> jitted `train_step` (sharded over all local devices) -> log ->
  checkpoint -> evaluate.

One step (paper, Sec. training): PPN on the 416 x 416 image gives the pose at each object's
responsible cell (L_pose, ADD or ADD-S form) and the confidence grid (L_conf, lambda weights
5 / 0.5 until `loss.lambda_switch_epoch`, then 1 / 1). MARN starts from a mix of perturbed
ground-truth poses (5-45 deg, 0-1 diameter; share `train.marn_gt_fraction`, no gradient) and
PPN's own poses (gradient flows through the render and the crops into PPN; with
`train.marn_ppn_in_range_only` only those within that perturbation range), refines them
`train.train_iterations` times (L_ref on every iteration's pose, averaged), with L_orth on the
attention maps. L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth, Adam with
warm-up and cosine decay, gradient clipping, FlowNetS frozen for `train.freeze_flow_epochs`
when its weights were imported. Beyond the paper (0 in its L_total): L_update and L_flow,
direct supervision of MARN by the ideal update and the true flow (`jaxpose.supervision`).
The log also reports L_ref_input, the same loss on MARN's input poses (not trained on): while
L_ref stays above it, the refinement makes poses worse.

Randomness is `fold_in(PRNGKey(seed), step)` and the loader's position is checkpointed, so a
resumed run repeats exactly the batches and keys of an uninterrupted one.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxpose import decode, geometry, losses, supervision
from jaxpose.config import Config, ConfigError, load_config, to_dict
from jaxpose.data.targets import perturb_pose
from jaxpose.pipeline import (
    MAX_DZ_LOG,
    PPN_INPUT,
    ObjectSet,
    PoseModel,
    prepare_ppn_input,
    refine,
    sanitize_pose,
)
from renderers import render


@struct.dataclass
class TrainState:
    """Everything a step changes: variables (params + batch stats), optimiser state, step."""

    variables: Any
    opt_state: Any
    step: jax.Array


def params_of(variables: Any) -> dict[str, Any]:
    return {k: v["params"] for k, v in variables.items()}


def with_params(variables: Any, params: dict[str, Any]) -> Any:
    return {k: {**v, "params": params[k]} for k, v in variables.items()}


def make_optimizer(cfg: Config, steps_per_epoch: int) -> optax.GradientTransformation:
    t = cfg.train
    total = max(total_steps(cfg, steps_per_epoch), 1)
    warmup = max(min(t.warmup_steps, total - 1), 1)
    if t.schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(
            t.learning_rate / warmup,
            t.learning_rate,
            warmup,
            max(total, warmup + 1),
            t.learning_rate * 0.01,
        )
    else:
        schedule = optax.join_schedules(
            [
                optax.linear_schedule(t.learning_rate / warmup, t.learning_rate, warmup),
                optax.constant_schedule(t.learning_rate),
            ],
            [warmup],
        )
    return optax.chain(optax.clip_by_global_norm(t.grad_clip_norm), optax.adam(schedule))


def total_steps(cfg: Config, steps_per_epoch: int) -> int:
    return cfg.train.steps if cfg.train.steps > 0 else cfg.train.epochs * steps_per_epoch


def create_train_state(
    model: PoseModel, optimizer: optax.GradientTransformation, key: jax.Array
) -> TrainState:
    variables = model.init(key)
    return TrainState(
        variables=variables,
        opt_state=optimizer.init(params_of(variables)),
        step=jnp.zeros((), jnp.int32),
    )


def ppn_pose_at_cells(
    out: dict[str, jax.Array], K_416: jax.Array, t_gt: jax.Array, obj_idx: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """PPN's pose at the cell responsible for each ground-truth instance.

    out: PPN outputs (B, S, S, C, ...); K_416 (B, 3, 3); t_gt (B, O, 3); obj_idx (B, O).
    The responsible cell holds the projected object centre (`decode.center_to_cell`, the
    convention of the targets). Returns R (B, O, 3, 3), t (B, O, 3) in the camera of K_416
    (the input camera).
    """
    s = out["conf"].shape[1]
    c_px, _ = geometry.center_from_translation(t_gt, K_416[:, None])
    cell_ij, _ = decode.center_to_cell(c_px, s, PPN_INPUT)
    i, j = cell_ij[..., 0], cell_ij[..., 1]
    b = jnp.arange(t_gt.shape[0])[:, None]
    quat = out["quat"][b, i, j, obj_idx].astype(jnp.float32)
    offset = out["offset"][b, i, j, obj_idx].astype(jnp.float32)
    t_z = out["t_z_m"][b, i, j, obj_idx].astype(jnp.float32)
    center = (cell_ij[..., ::-1].astype(jnp.float32) + offset) * (PPN_INPUT / s)
    R = geometry.quat_to_rotmat(quat)
    t = geometry.translation_from_center(center, t_z, K_416[:, None])
    return R, t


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
    R_ppn: jax.Array,
    t_ppn: jax.Array,
    R_gt: jax.Array,
    t_gt: jax.Array,
    diameter_m: jax.Array,
    cfg: Config,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The poses MARN refines in training, per instance (...): perturbed ground truth (no
    gradient) with probability `train.marn_gt_fraction`, else PPN's pose (gradient into PPN),
    which `train.marn_ppn_in_range_only` admits only within the perturbation range.
    R (..., 3, 3), t (..., 3), diameter (...) -> R0, t0, use_gt bool (...)."""
    k_perturb, k_mix = jax.random.split(key)
    R_pert, t_pert = training_perturbation(k_perturb, R_gt, t_gt, diameter_m, cfg)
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
) -> tuple[jax.Array, tuple[dict[str, jax.Array], Any]]:
    """L_total of one batch and its terms; also the variables with updated batch statistics.

    batch: image (B, H, W, 3) [0, 1], K (B, 3, 3), obj_idx (B, O), R (B, O, 3, 3), t (B, O, 3),
    obj_valid (B, O), conf (B, S, S, C), cell_mask (B, S, S, C). lambdas: (lambda_obj,
    lambda_noobj) as a traced (2,) array so the schedule does not recompile; orth_scale
    multiplies kappa (the `loss.orth_warmup_steps` ramp).
    """
    cfg = model.cfg
    lc = cfg.loss
    images, K = batch["image"], batch["K"]
    obj_idx, valid = batch["obj_idx"], batch["obj_valid"]
    R_gt, t_gt = batch["R"], batch["t"]
    points = objects.meshes.points[obj_idx]  # (B, O, M, 3)
    symmetric = objects.symmetric[obj_idx]
    diameter = objects.meshes.diameter[obj_idx]

    image_416, K_416 = prepare_ppn_input(images, K)
    out, ppn_vars = _apply_train(model.ppn, variables["ppn"], image_416, train)
    R_ppn, t_ppn = ppn_pose_at_cells(out, K_416, t_gt, obj_idx)
    L_pose = losses.pose_loss_auto(
        R_ppn, t_ppn, R_gt, t_gt, points, symmetric, mask=valid, chunk_size=lc.sym_chunk
    )
    L_conf = losses.conf_loss(
        out["conf"].astype(jnp.float32),
        batch["conf"],
        batch["cell_mask"],
        lambda_obj=lambdas[0],
        lambda_noobj=lambdas[1],
    )

    R0, t0, use_gt = marn_training_inputs(key, R_ppn, t_ppn, R_gt, t_gt, diameter, cfg)
    R0, t0, ok0 = sanitize_pose(R0, t0, cfg.pipeline.min_t_z_m)

    iters = cfg.train.train_iterations
    terms = {"pose": L_pose, "conf": L_conf}
    marn_vars = variables["marn"]
    if iters > 0:
        n = obj_idx.size
        mask = (valid & ok0).reshape(n)
        # padded object slots stay out of MARN's batch statistics
        ref = refine(
            model, marn_vars, objects, images, K, R0, t0, obj_idx, iters, train, instance_mask=mask
        )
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
        )
    }
    if lc.flow_weight > 0 and model.cfg.model.variant >= 2:
        s = p.crop_size
        flat = lambda x: x.reshape(T * n, *x.shape[2:])  # noqa: E731
        gt_render = render(
            objects.meshes,
            jnp.tile(obj_idx.reshape(n), T),
            jnp.tile(R_gt, (T, 1, 1)),
            jnp.tile(t_gt, (T, 1)),
            flat(records.K_crop),
            height=s,
            width=s,
            stop_gradient=True,
        )
        flow_gt, valid = supervision.true_flow(
            flat(jax.lax.stop_gradient(records.depth)),
            flat(jax.lax.stop_gradient(records.K_crop)),
            flat(jax.lax.stop_gradient(records.R)),
            flat(jax.lax.stop_gradient(records.t)),
            jnp.tile(R_gt, (T, 1, 1)),
            jnp.tile(t_gt, (T, 1)),
            gt_render.depth,
        )
        out["flow"] = supervision.flow_loss(
            flat(records.marn["flow"]), flow_gt, valid, masks.reshape(T * n)
        )
    return out


def _apply_train(module, variables, x, train):
    if train and "batch_stats" in variables:
        out, upd = module.apply(variables, x, train=True, mutable=["batch_stats"])
        return out, {**variables, "batch_stats": upd["batch_stats"]}
    return module.apply(variables, x, train=train), variables


def orth_scale(cfg: Config, step: jax.Array) -> jax.Array | float:
    """The factor of kappa at `step`: a linear ramp over `loss.orth_warmup_steps` (0: none)."""
    warm = cfg.loss.orth_warmup_steps
    return jnp.minimum(1.0, step / warm) if warm > 0 else 1.0


def make_train_step(model: PoseModel, optimizer: optax.GradientTransformation, seed: int):
    """The pure step: (state, objects, batch, lambdas, flow_trainable) -> (state, metrics).

    A non-finite loss or gradient leaves parameters and optimiser state untouched; the metrics
    report it (`finite`), and the host applies `train.nan_policy`.
    """

    def train_step(state: TrainState, objects: ObjectSet, batch, lambdas, flow_trainable):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), state.step)

        def loss_fn(params):
            return compute_losses(
                model,
                with_params(state.variables, params),
                objects,
                batch,
                key,
                lambdas,
                orth_scale=orth_scale(model.cfg, state.step),
            )

        (total, (terms, new_vars)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params_of(state.variables)
        )
        if "flownet" in grads["marn"]:
            grads["marn"]["flownet"] = jax.tree.map(
                lambda g: g * flow_trainable, grads["marn"]["flownet"]
            )
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(total) & jnp.isfinite(grad_norm)
        updates, opt_state = optimizer.update(grads, state.opt_state, params_of(state.variables))
        params = optax.apply_updates(params_of(state.variables), updates)
        new_state = TrainState(
            variables=with_params(new_vars, params), opt_state=opt_state, step=state.step + 1
        )
        # keep the old state on a bad step (but count it, so the next step draws new keys)
        kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), new_state, state)
        kept = kept.replace(step=state.step + 1)
        metrics = {**terms, "grad_norm": grad_norm, "finite": finite}
        return kept, metrics

    return train_step


# ---------------------------------------------------------------------------------------------
# Host side: data, sharding, checkpoints, logging.


def make_mesh() -> Mesh:
    return Mesh(np.array(jax.devices()), ("data",))


def shard_batch(mesh: Mesh, batch: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    """Put a host batch on the devices, split along the batch axis (multi-host aware)."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def replicate(mesh: Mesh, tree: Any) -> Any:
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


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


CHECKSUMS = "sha256.json"


def file_checksums(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` (but the manifest itself), by relative path."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.name.startswith(CHECKSUMS):  # the manifest, its temporary
            with open(p, "rb") as f:
                out[p.relative_to(folder).as_posix()] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


def write_checksums(folder: Path) -> None:
    """The manifest of a finished step folder, written atomically (temporary file, rename)."""
    tmp = folder / f"{CHECKSUMS}.tmp"
    tmp.write_text(json.dumps(file_checksums(folder), indent=0))
    os.replace(tmp, folder / CHECKSUMS)


def verify_checksums(folder: Path) -> bool:
    """Check a step folder against its manifest: False when it has none (a checkpoint of an older
    jaxpose, or a run killed between orbax's commit and the manifest), RuntimeError naming the
    first files that are missing or differ (orbax itself does not notice a flipped byte inside
    a compressed chunk)."""
    manifest = folder / CHECKSUMS
    if not manifest.is_file():
        return False
    try:
        want = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(
            f"cannot restore checkpoint {folder}: corrupt or incomplete files "
            f"({CHECKSUMS} unreadable: {e})"
        ) from e
    have = file_checksums(folder)
    bad = [f"{k} missing" if k not in have else f"{k} differs" for k in sorted(want)
           if have.get(k) != want[k]]  # fmt: skip
    if bad:
        raise RuntimeError(
            f"cannot restore checkpoint {folder}: corrupt or incomplete files (sha256 check "
            f"against {CHECKSUMS}: {len(bad)} of {len(want)} files: {', '.join(bad[:5])}"
            + (", ..." if len(bad) > 5 else "")
            + ")"
        )
    return True


class CheckpointIO:
    """orbax CheckpointManager: keep N, atomic (written to a temporary folder, then renamed),
    then a sha256 manifest of the step folder that `restore` checks."""

    def __init__(self, directory: Path, keep: int):
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        )
        self.manager = ocp.CheckpointManager(directory.resolve(), options=opts)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: TrainState, meta: dict[str, Any]) -> None:
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        self.manager.wait_until_finished()
        if jax.process_index() == 0:  # one writer of the manifest on a multi-host run
            write_checksums(Path(self.manager.directory) / str(step))

    def restore(self, step: int, like: TrainState) -> tuple[TrainState, dict[str, Any]]:
        """The checkpoint of `step` in the structure and shapes of `like` (arrays or
        ShapeDtypeStructs). Errors name the step folder: FileNotFoundError for a step that is
        not there (listing those that are), ValueError for a checkpoint of another config
        (listing every path whose shape or presence differs) or one holding non-finite values,
        RuntimeError for corrupt or incomplete files (sha256 manifest, then orbax's checks)."""
        folder = Path(self.manager.directory) / str(step)
        steps = sorted(self.manager.all_steps())
        if step not in steps:
            raise FileNotFoundError(
                f"no checkpoint step {step} in {self.manager.directory} (steps: {steps or 'none'})"
            )
        if not verify_checksums(folder):
            print(f"note: checkpoint {folder} has no {CHECKSUMS}; restoring it unverified")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            stored = ocp.PyTreeCheckpointHandler().metadata(folder / "state").tree
        except Exception as e:  # orbax raises many types; name the checkpoint and the cause
            raise RuntimeError(
                f"cannot restore checkpoint {folder}: corrupt or incomplete files "
                f"({_short_cause(e)})"
            ) from e
        problems = _tree_mismatch(stored, abstract)
        if problems:  # the optimiser state mirrors the parameters: list kernels, params first
            shown = [p for p in problems if p.startswith("variables/")] or problems
            shown.sort(key=lambda p: ("/kernel:" not in p, "/params/" not in p, p))
            raise ValueError(
                f"checkpoint {folder} does not match the config (another model width, variant, "
                f"dtype or object count?); {len(shown)} mismatching paths:\n  "
                + "\n  ".join(shown[:20])
                + ("\n  ..." if len(shown) > 20 else "")
            )
        try:
            restored = self.manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        except Exception as e:
            raise RuntimeError(
                f"cannot restore checkpoint {folder}: corrupt or incomplete files "
                f"({_short_cause(e)})"
            ) from e
        bad = [
            _path_str(p)
            for p, x in jax.tree_util.tree_flatten_with_path(restored.state)[0]
            if jnp.issubdtype(x.dtype, jnp.floating) and not np.isfinite(np.asarray(x)).all()
        ]
        if bad:
            raise ValueError(f"checkpoint {folder} holds non-finite values at: {', '.join(bad)}")
        return restored.state, restored.meta


def _path_str(path: tuple) -> str:
    """A pytree key path as `variables/ppn/params/...` (dict keys, attributes, indices)."""
    names = (getattr(k, "key", getattr(k, "name", getattr(k, "idx", k))) for k in path)
    return "/".join(str(n) for n in names)


def _tree_mismatch(stored: Any, abstract: Any) -> list[str]:
    """Paths whose presence, shape or dtype differ between checkpoint metadata and a tree."""
    have = {_path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(stored)[0]}
    want = {_path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    out = [f"{k}: config {tuple(v.shape)}, not in the checkpoint" for k, v in want.items()
           if k not in have]  # fmt: skip
    out += [f"{k}: checkpoint {tuple(v.shape)}, not in the config" for k, v in have.items()
            if k not in want]  # fmt: skip
    for k in want.keys() & have.keys():
        a, b = have[k], want[k]
        if tuple(a.shape) != tuple(b.shape) or np.dtype(a.dtype) != np.dtype(b.dtype):
            out.append(
                f"{k}: checkpoint {tuple(a.shape)} {np.dtype(a.dtype)}, "
                f"config {tuple(b.shape)} {np.dtype(b.dtype)}"
            )
    return sorted(out)


def _short_cause(e: Exception) -> str:
    """The first line of an orbax / tensorstore error, without its long spec dump."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text.split(" [tensorstore_spec=")[0][:300]


def check_workdir(workdir: Path) -> None:
    """Fail before training if the workdir cannot be written (permissions, full disk)."""
    if workdir.exists() and not workdir.is_dir():
        raise SystemExit(f"workdir {workdir} is a file, not a folder: choose another --workdir")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / ".write_probe"
        probe.write_bytes(b"\0" * 1024 * 1024)
        probe.unlink()
    except OSError as e:
        raise SystemExit(f"workdir {workdir} is not writable: {e}") from e
    free = shutil.disk_usage(workdir).free
    if free < 200 * 1024 * 1024:
        raise SystemExit(f"workdir {workdir}: only {free / 2**20:.0f} MiB free, need >= 200 MiB")


class Logger:
    """Scalars to `metrics.jsonl` and TensorBoard event files (tensorboardX)."""

    def __init__(self, workdir: Path):
        self.path = workdir / "metrics.jsonl"
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tensorboard"))
        except ImportError:  # optional: the JSONL log is the record
            self.tb = None

    def write(self, step: int, scalars: dict[str, float], prefix: str = "train") -> None:
        row = {"step": step, "split": prefix, **{k: float(v) for k, v in scalars.items()}}
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(f"{prefix}/{k}", float(v), step)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def build_datasets(cfg: Config):
    """Train and held-out datasets of the config; the synthetic set is generated if missing."""
    from jaxpose.data import bop

    d = cfg.data
    root = Path(d.root)
    if d.dataset == "synthetic":
        from jaxpose.data import synthetic

        synthetic.ensure_dataset(
            root,
            num_scenes=d.synthetic_scenes,
            images_per_scene=d.synthetic_images_per_scene,
            num_test_scenes=d.synthetic_test_scenes,
            max_objects=d.synthetic_max_objects,
            seed=d.synthetic_seed,
            height=d.image_height,
            width=d.image_width,
        )
        preset = "synthetic"
    else:
        preset = d.dataset
    if not root.is_dir():
        raise FileNotFoundError(f"data.root {root} is not a folder (dataset {d.dataset!r})")
    # instances less than 10% visible get no target and are not scored (BOP convention)
    train_ds = bop.BopDataset(root, split=d.train_split, preset=preset, min_visib_fract=0.1)
    test_ds = bop.BopDataset(root, split=d.test_split, preset=preset, min_visib_fract=0.1)
    return train_ds, test_ds


class SetupError(Exception):
    """Bad input found while a run is set up (dataset, pretrained weights, checkpoint); the
    message names the file. The CLI prints it as one line."""


@contextlib.contextmanager
def _setup_errors():
    try:
        yield
    except (OSError, ValueError, RuntimeError) as e:
        raise SetupError(str(e)) from e


def train_and_evaluate(cfg: Config, workdir: str | Path, resume: bool = False) -> dict[str, Any]:
    """Train per `cfg`, checkpointing and logging under `workdir`; returns the final metrics."""
    from jaxpose.data.loader import Loader
    from jaxpose.evaluate import evaluate_dataset

    workdir = Path(workdir)
    check_workdir(workdir)
    if cfg.train.distributed:
        jax.distributed.initialize()
    (workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))

    with _setup_errors():
        train_ds, test_ds = build_datasets(cfg)
        objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    mesh = make_mesh()
    n_dev, n_proc = len(jax.devices()), jax.process_count()
    if cfg.train.batch_size % n_dev:
        raise SystemExit(
            f"train.batch_size={cfg.train.batch_size} must be a multiple of the {n_dev} devices"
        )
    loader = Loader(
        train_ds,
        batch_size=cfg.train.batch_size // n_proc,
        num_classes=objects.num_classes,
        max_objects=cfg.data.max_objects,
        seed=cfg.train.seed + jax.process_index(),
        shuffle=True,
        augment=make_augment(cfg),
        num_workers=cfg.data.num_workers,
    )
    steps_per_epoch = max(len(loader), 1)
    n_steps = total_steps(cfg, steps_per_epoch)
    optimizer = make_optimizer(cfg, steps_per_epoch)
    state = create_train_state(model, optimizer, init_key(cfg.train.seed))

    flow_pretrained = False
    if cfg.train.init_from:
        with _setup_errors():
            variables, targets = graft_pretrained(state.variables, cfg.train.init_from)
        state = state.replace(variables=variables)
        flow_pretrained = any(t[:2] == ("marn", "flownet") for t in targets)
    ckpt = CheckpointIO(workdir / "checkpoints", cfg.train.keep_checkpoints)
    start = 0
    if resume and ckpt.latest_step() is not None:
        with _setup_errors():
            state, meta = ckpt.restore(ckpt.latest_step(), state)
        loader.restore(meta["loader"])
        start = int(state.step)
        print(f"resumed from step {start} ({workdir / 'checkpoints'})", flush=True)
    elif ckpt.latest_step() is not None and not resume:
        raise SystemExit(
            f"{workdir} already holds checkpoints: pass --resume or use a new --workdir"
        )

    objects_d = replicate(mesh, objects)
    state = replicate(mesh, state)
    step_fn = jax.jit(make_train_step(model, optimizer, cfg.train.seed), donate_argnums=(0,))
    logger = Logger(workdir)
    progress = _progress(cfg, start, n_steps)
    last_eval: dict[str, Any] = {}
    window_t, window_n = time.perf_counter(), 0
    step = start
    started = time.perf_counter()
    pending = None  # the previous step's metrics, read after the next step is dispatched

    def finish(step: int, metrics: dict[str, jax.Array]) -> None:
        """Host side of a step: NaN policy, logging (reading metrics waits for the step)."""
        nonlocal window_t, window_n
        if not bool(metrics["finite"]):
            msg = f"step {step}: non-finite loss or gradient (L_total={float(metrics['L_total'])})"
            if cfg.train.nan_policy == "stop":
                raise FloatingPointError(
                    msg + "; parameters left unchanged (train.nan_policy=stop)"
                )
            print(
                msg + "; step skipped, parameters unchanged (train.nan_policy=skip)",
                file=sys.stderr,
            )
        if step % cfg.train.log_every == 0 or step == n_steps:
            elapsed = time.perf_counter() - window_t
            scalars = {k: float(v) for k, v in metrics.items()}
            scalars["images_per_s"] = window_n / max(elapsed, 1e-9)
            scalars["epoch"] = (step - 1) // steps_per_epoch
            logger.write(step, scalars)
            shown = {k: f"{v:.4f}" for k, v in scalars.items() if k.startswith("L_")}
            progress.set_postfix(shown | {"img/s": f"{scalars['images_per_s']:.1f}"})
            window_t, window_n = time.perf_counter(), 0

    def checkpoint_and_evaluate(step: int, force: bool) -> None:
        nonlocal last_eval
        if force or step % cfg.train.checkpoint_every == 0:
            meta = {"loader": loader.state(), "config": to_dict(cfg)}
            ckpt.save(step, jax.device_get(state), meta)
        if cfg.train.eval_every > 0 and (force or step % cfg.train.eval_every == 0):
            variables = jax.device_get(state.variables)
            last_eval = evaluate_dataset(
                model, variables, objects, test_ds, max_images=cfg.data.max_eval_images
            )
            logger.write(step, last_eval["summary"], prefix="eval")
            print(last_eval["text"], flush=True)

    it = iter(loader)
    while step < n_steps:
        if cfg.train.time_limit_s > 0 and time.perf_counter() - started > cfg.train.time_limit_s:
            print(f"time limit {cfg.train.time_limit_s:.0f} s reached at step {step}", flush=True)
            break
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        epoch = step // steps_per_epoch
        flow_on = np.float32(epoch >= cfg.train.freeze_flow_epochs or not flow_pretrained)
        state, metrics = step_fn(
            state,
            objects_d,
            shard_batch(mesh, device_batch(batch)),
            lambdas_for_epoch(cfg, epoch),
            flow_on,
        )
        step += 1
        window_n += cfg.train.batch_size
        if pending is not None:
            finish(*pending)
        pending = (step, metrics)
        progress.update(1)
        if step < n_steps:
            checkpoint_and_evaluate(step, force=False)
    if pending is not None:
        finish(*pending)
    if step > start:
        checkpoint_and_evaluate(step, force=True)
    progress.close()
    logger.close()
    return {"step": step, "eval": last_eval}


def graft_pretrained(variables: Any, paths: str) -> tuple[Any, list[tuple[str, ...]]]:
    """Replace sub-networks by imported pretrained weights (`python -m jaxpose.convert` outputs).

    paths: comma-separated folders; each one's convert_info.json names its target, e.g.
    ("marn", "embedding"). Shapes must match the config's nets (the error lists the keys).
    Returns the variables and the targets replaced.
    """
    from jaxpose import convert

    targets = []
    for path in [p.strip() for p in paths.split(",") if p.strip()]:
        converted, info = convert.load_variables(path)
        target = tuple(info["target"])
        variables = convert.graft(variables, converted, target)
        targets.append(target)
        print(f"initialised {'/'.join(target)} from {path}", flush=True)
    return variables, targets


def load_trained(
    workdir: str | Path, step: int | None = None
) -> tuple[Config, Any, ObjectSet, Any, int]:
    """A trained run's (config, variables, objects, test dataset, step) from its workdir.

    Reads `workdir/config.json` and the latest (or given) checkpoint; the objects and the
    held-out dataset are those of the config. Errors name the folder and what is missing.
    """
    from jaxpose.config import from_dict

    workdir = Path(workdir)
    if not workdir.is_dir():
        raise FileNotFoundError(f"checkpoint folder {workdir} does not exist")
    cfg_path = workdir / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path} missing: {workdir} is not a jaxpose training run")
    try:
        cfg = from_dict(json.loads(cfg_path.read_text()))
    except (json.JSONDecodeError, ConfigError) as e:
        raise ValueError(f"{cfg_path}: not a valid jaxpose config: {e}") from e
    if not (workdir / "checkpoints").is_dir():
        raise FileNotFoundError(f"{workdir / 'checkpoints'} missing: {workdir} holds no checkpoint")
    ckpt = CheckpointIO(workdir / "checkpoints", cfg.train.keep_checkpoints)
    step = ckpt.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{workdir / 'checkpoints'} holds no checkpoint")
    train_ds, test_ds = build_datasets(cfg)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    steps_per_epoch = 1
    optimizer = make_optimizer(cfg, steps_per_epoch)
    like = jax.eval_shape(lambda: create_train_state(model, optimizer, init_key(cfg.train.seed)))
    state, _ = ckpt.restore(step, like)
    return cfg, state.variables, objects, test_ds, int(step)


def init_key(seed: int) -> jax.Array:
    """The key of parameter initialisation ("rbg": several times faster to compile on CPU)."""
    return jax.random.key(seed, impl="rbg")


def make_augment(cfg: Config):
    if not cfg.data.augment:
        return None
    from jaxpose.data.augment import Augmenter

    return Augmenter(occlusion_paste=cfg.data.occlusion_paste)


class _NoProgress:
    def update(self, n: int) -> None: ...
    def set_postfix(self, values: dict) -> None: ...
    def close(self) -> None: ...


def _progress(cfg: Config, start: int, total: int):
    try:
        from tqdm import tqdm
    except ImportError:  # e.g. a bare accelerator image: log lines still go to metrics.jsonl
        return _NoProgress()
    return tqdm(
        total=total, initial=start, disable=not cfg.train.progress, desc="train", dynamic_ncols=True
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m jaxpose.train",
        description="Train PPN + MARN jointly. Overrides: section.field=value, e.g. train.steps=5",
    )
    parser.add_argument(
        "--config", default="configs/synthetic", help="config file (configs/<name>)"
    )
    parser.add_argument("--workdir", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    parser.add_argument("overrides", nargs="*", help="section.field=value")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        parser.error(str(e))
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    try:
        result = train_and_evaluate(cfg, workdir, resume=args.resume)
    except SetupError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    print(json.dumps({"step": result["step"], **result["eval"].get("summary", {})}, indent=1))


if __name__ == "__main__":
    main()
