"""Pre-training MARN's FlowNetS on render pairs (beyond the paper).

    python -m jaxpose.pretrain_flow --config configs/tiny --out runs/flownet_tiny \
        [--steps 4000] [--perturbations 4] [--learning-rate 1e-3] [--val-scenes 2] \
        [section.field=value ...]

then `python -m jaxpose.train --config configs/tiny train.init_from=runs/flownet_tiny`.

The paper starts FlowNetS from FlyingChairs weights. A user without downloads, or with new
objects, has none, and a FlowNetS from random weights does not learn flow inside MARN's
training (its end-point error stays at that of zero flow, bench/NOTES.md): MARN's pose block
then sees the render only through noise. Here FlowNetS learns, alone and cheaply, the flow it
is asked for in MARN: from the render at a perturbed ground-truth pose (the training
perturbation, `train.perturb_*`) to the real crop cut for that pose (`pipeline.crop_*`), on
the config's augmented training images, supervised by the exact flow of the two poses
(`supervision.true_flow`) with FlowNet's multi-scale end-point-error loss
(`supervision.multiscale_flow_loss`). Each image's instances are perturbed `--perturbations`
times per step, so the data step is shared.

Scored every `--score-every` steps on the last `--val-scenes` scenes of the training split
(left out of training): the end-point error of the full-resolution flow in crop widths, and
its ratio to zero flow's (1.0: nothing learnt).

Output: `--out` is a `jaxpose.convert`-style folder (variables/ + convert_info.json with the
target marn/flownet, which `train.init_from` grafts into MARN) plus `pretrain_flow.json` (the
curve and the settings; rewritten after each validation score, so a run cut off keeps its curve).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxpose import compile_options, convert, supervision
from jaxpose.config import Config, ConfigError, load_config, to_dict
from jaxpose.objective import device_batch, rendered_true_flow, training_perturbation
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, real_crops, sanitize_pose
from renderers import render


def flow_pairs(
    cfg: Config, objects: ObjectSet, batch: dict[str, jax.Array], key: jax.Array, copies: int
) -> dict[str, jax.Array]:
    """FlowNetS's training pairs from one batch, N = B * O * `copies` instances.

    batch: image (B, H, W, 3), K (B, 3, 3), obj_idx (B, O), R (B, O, 3, 3), t (B, O, 3),
    obj_valid (B, O). Each instance is perturbed `copies` times (`training_perturbation`).
    Returns render, real (N, S, S, 3) crops (render at the perturbed pose, real crop cut for
    it), depth (N, S, S) metres of the render (0 off the object), flow (N, S, S, 2) pixels and
    valid (N, S, S) from `supervision.true_flow`, mask (N,) (a real instance whose crop is in
    view).
    """
    s = cfg.pipeline.crop_size
    rep = lambda x: jnp.repeat(x, copies, axis=1)  # noqa: E731  (B, O, ...) -> (B, O * c, ...)
    obj_idx, R_gt, t_gt = rep(batch["obj_idx"]), rep(batch["R"]), rep(batch["t"])
    meshes = objects.meshes
    R0, t0 = training_perturbation(key, R_gt, t_gt, meshes.diameter[obj_idx], cfg)
    R0, t0, ok = sanitize_pose(R0, t0, cfg.pipeline.min_t_z_m)
    real, K_crop, in_view = real_crops(
        batch["image"], batch["K"], R0, t0, meshes.bbox_min[obj_idx], meshes.bbox_max[obj_idx], cfg
    )
    n = obj_idx.size
    flat = lambda x: x.reshape(n, *x.shape[2:])  # noqa: E731
    idx, R0, t0, R_gt, t_gt = flat(obj_idx), flat(R0), flat(t0), flat(R_gt), flat(t_gt)
    now = render(meshes, idx, R0, t0, K_crop, height=s, width=s, stop_gradient=True)
    flow, valid = rendered_true_flow(objects, idx, now.depth, K_crop, R0, t0, R_gt, t_gt)
    mask = flat(rep(batch["obj_valid"])) & flat(ok) & in_view
    return {"render": now.rgb, "depth": now.depth, "real": real, "flow": flow, "valid": valid,
            "mask": mask}  # fmt: skip


def flow_scores(pred: jax.Array, pairs: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """End-point error (crop widths) of `pred` (N, S, S, 2) and of zero flow over the valid
    pixels of the valid instances, summed (divide by "pixels" for the means)."""
    width = pred.shape[2]
    m = pairs["valid"] & pairs["mask"][:, None, None]
    epe = jnp.linalg.norm(pred - pairs["flow"], axis=-1) / width
    zero = jnp.linalg.norm(pairs["flow"], axis=-1) / width
    return {
        "epe_sum": jnp.sum(jnp.where(m, epe, 0.0)),
        "zero_sum": jnp.sum(jnp.where(m, zero, 0.0)),
        "pixels": jnp.sum(m),
    }


def make_step(flownet: Any, optimizer: optax.GradientTransformation, cfg: Config, copies: int):
    """The jitted step: (variables, opt_state, objects, batch, key) -> (variables, opt_state,
    metrics) on the multi-scale loss of `flow_pairs`."""

    @compile_options.jit
    def step(variables, opt_state, objects, batch, key):
        pairs = flow_pairs(cfg, objects, batch, key, copies)
        stats = {k: v for k, v in variables.items() if k != "params"}

        def loss_fn(params):
            flow, state = flownet.apply(
                {"params": params, **stats},
                pairs["render"],
                pairs["real"],
                train=True,
                mask=pairs["mask"],
                mutable=["intermediates", *stats],
            )
            inter = state.pop("intermediates")
            pyramid = {int(k[len("flow") :]): v[0] for k, v in inter.items()}
            loss, _ = supervision.multiscale_flow_loss(
                pyramid, pairs["flow"], pairs["valid"], pairs["mask"], flownet.div_flow
            )
            return loss, (flow, state)

        (loss, (flow, state)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            variables["params"]
        )
        updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        params = optax.apply_updates(variables["params"], updates)
        metrics = {"loss": loss, **flow_scores(jax.lax.stop_gradient(flow), pairs)}
        return {"params": params, **state}, opt_state, metrics

    return step


def make_scorer(flownet: Any, cfg: Config, copies: int):
    """jitted (variables, objects, batch, key) -> `flow_scores` in inference mode."""

    @compile_options.jit
    def run(variables, objects, batch, key):
        pairs = flow_pairs(cfg, objects, batch, key, copies)
        pred = flownet.apply(variables, pairs["render"], pairs["real"], train=False)
        return flow_scores(pred, pairs)

    return run


def _ratio(sums: dict[str, float]) -> tuple[float, float]:
    pixels = max(float(sums["pixels"]), 1.0)
    epe, zero = float(sums["epe_sum"]) / pixels, float(sums["zero_sum"]) / pixels
    return epe, epe / max(zero, 1e-12)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="configs/<name> (its MARN's FlowNetS)")
    parser.add_argument("--out", required=True, help="output folder (must not exist)")
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--minutes", type=float, default=0.0, help="stop after (0: no limit)")
    parser.add_argument("--perturbations", type=int, default=4, help="per instance and step")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--val-scenes", type=int, default=2, help="0: no validation")
    parser.add_argument("--score-every", type=int, default=500)
    parser.add_argument("--score-images", type=int, default=32)
    parser.add_argument("overrides", nargs="*", help="section.field=value")
    args = parser.parse_intermixed_args(argv)  # overrides may sit between options
    if args.val_scenes < 0:
        raise SystemExit(f"--val-scenes: expected >= 0, got {args.val_scenes}")
    for name in ("steps", "perturbations", "score_every", "score_images"):
        if getattr(args, name) < 1:
            raise SystemExit(
                f"--{name.replace('_', '-')}: expected >= 1, got {getattr(args, name)}"
            )
    if args.learning_rate <= 0:
        raise SystemExit(f"--learning-rate: expected > 0, got {args.learning_rate}")
    out = Path(args.out)
    if out.exists():
        raise SystemExit(f"--out {out} exists; choose a new folder")
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        raise SystemExit(f"{args.config}: {e}") from None
    if cfg.model.variant < 2:
        raise SystemExit(f"{args.config}: model.variant {cfg.model.variant} has no FlowNetS")
    run(cfg, args, out)


def run(cfg: Config, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Pre-train `cfg`'s FlowNetS as `args` say (main's options), write `out`, return the log."""
    from jaxpose.data.bop import hold_out_scenes
    from jaxpose.data.datasets import build_datasets, make_augment
    from jaxpose.data.loader import Loader

    train_ds, _ = build_datasets(cfg)
    val_ds = None
    if args.val_scenes:
        try:
            train_ds, val_ds = hold_out_scenes(train_ds, args.val_scenes)
        except ValueError as e:
            raise SystemExit(f"--val-scenes: {e}") from None
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    flownet = model.marn.flownet()
    loader = Loader(train_ds, cfg.train.batch_size, objects.num_classes, cfg.data.max_objects,
                    seed=cfg.train.seed, augment=make_augment(cfg),
                    num_workers=cfg.data.num_workers)  # fmt: skip
    s = cfg.pipeline.crop_size
    crop = jnp.zeros((1, s, s, 3), jnp.float32)
    variables = dict(flownet.init(jax.random.PRNGKey(cfg.train.seed), crop, crop))
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, args.learning_rate, min(100, args.steps // 10), args.steps
    )
    optimizer = optax.chain(
        optax.clip_by_global_norm(cfg.train.grad_clip_norm), optax.adam(schedule)
    )
    opt_state = optimizer.init(variables["params"])
    step = make_step(flownet, optimizer, cfg, args.perturbations)
    scorer = make_scorer(flownet, cfg, args.perturbations)
    val_batches = []
    if val_ds is not None:
        vl = Loader(val_ds, 4, objects.num_classes, cfg.data.max_objects, seed=0,
                    shuffle=False, num_workers=0, drop_last=False)  # fmt: skip
        n_val = -(-min(args.score_images, len(val_ds)) // 4)
        val_batches = [device_batch(b) for _, b in zip(range(n_val), vl, strict=False)]

    def score(at: int) -> dict[str, float]:
        sums = {"epe_sum": 0.0, "zero_sum": 0.0, "pixels": 0.0}
        for k, b in enumerate(val_batches):
            r = jax.device_get(scorer(variables, objects, b, jax.random.PRNGKey(10_000 + k)))
            sums = {name: sums[name] + float(r[name]) for name in sums}
        epe, ratio = _ratio(sums)
        print(f"  val @ {at:6d}: EPE {epe:.4f} crop widths, / zero flow {ratio:.3f}", flush=True)
        return {"step": at, "epe": epe, "ratio": ratio}

    log = {"config": args.config, "cfg": to_dict(cfg), "args": vars(args),
           "train_images": len(train_ds), "backend": jax.default_backend(),
           "train": [], "val": []}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)

    def write_log() -> None:  # after every score, so a run cut off keeps its curve
        (out / "pretrain_flow.json").write_text(json.dumps(log, indent=2, default=str))

    if val_batches:
        log["val"].append(score(0))
        write_log()
    print(" steps    loss   EPE cw  / zero      s", flush=True)
    t0 = time.time()
    window: list[dict[str, float]] = []
    it = iter(loader)
    i = 0
    for i in range(1, args.steps + 1):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed + 1), i)
        variables, opt_state, m = step(variables, opt_state, objects, device_batch(batch), key)
        window.append(jax.device_get(m))
        last = i == args.steps or (args.minutes and time.time() - t0 > 60 * args.minutes)
        if i % 50 == 0 or last:
            sums = {k: float(sum(w[k] for w in window)) for k in ("epe_sum", "zero_sum", "pixels")}
            epe, ratio = _ratio(sums)
            loss = float(np.mean([w["loss"] for w in window]))
            row = {"step": i, "loss": loss, "epe": epe, "ratio": ratio, "s": time.time() - t0}
            log["train"].append(row)
            print(f"{i:6d} {loss:7.4f} {epe:8.4f} {ratio:6.3f} {row['s']:6.0f}", flush=True)
            window = []
        if val_batches and (i % args.score_every == 0 or last):
            log["val"].append(score(i))
            write_log()
        if last:
            break
    log["steps"] = i
    info = {"target": ["marn", "flownet"], "source": "jaxpose.pretrain_flow",
            "config": args.config, "steps": i, "val": log["val"][-1:] }  # fmt: skip
    convert.save_variables(out, jax.device_get(variables), info)
    write_log()
    print(f"wrote {out} (train.init_from={out})", flush=True)
    return log


if __name__ == "__main__":
    sys.exit(main())
