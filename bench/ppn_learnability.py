"""Does PPN learn to detect? Trained on the training split, scored on images it never saw.

PPN alone (`train.train_iterations=0`: no MARN, no render) trains on fresh batches of the
training split (augmented as the config says) on `train.py`'s objective for PPN
(`jaxpose.objective.compute_losses`: alpha L_pose + beta L_conf with the lambda schedule),
with BatchNorm in training mode and the optimiser and schedule of `checkpoints.make_optimizer`.
Every `--score-every` steps it scores held-out images (`--score val`: the last `--val-scenes`
scenes of the training split, which training then leaves out; `--score test`: the test split)
in inference mode, with numbers that take detection apart:

- top-1 %: instances whose responsible cell has the highest confidence of its class in the
  image (PPN knows *where* the object is, whatever the threshold);
- recall %: instances with a detection of their class at `pipeline.conf_threshold` whose
  centre lies within one cell (416 / S px) of the true projected centre (`jaxpose.decode`, the
  estimator's detections);
- conf obj / bg: mean confidence at the responsible cells / mean of the highest confidence
  elsewhere in the image (a flat map has the two equal);
- the pose at the responsible cell (the oracle cell, as L_pose sees it): centre error (px in
  the 416 input), depth error (% of t_z), rotation error (deg), each the median over the
  instances, and ADD(-S) % (10 % of the diameter): whether the regression heads learn,
  apart from the confidence;
- det ADD(-S) %: instances matched by a detection (as recall) whose pose passes ADD(-S).

    python bench/ppn_learnability.py --config configs/tiny --minutes 30 --score test
        [--out bench/results/ppn_learnability_cpu.json] [section.field=value ...]

`--precise-bn N` scores a second time with the batch-norm statistics recomputed for the
current weights over N fixed training batches (`jaxpose.batch_stats`; JSON key "precise_bn"):
the running averages lag weights that move fast. `--score-train N` scores N training images
as well (JSON key "train"): what training fits against what carries to unseen images.
`--train-scenes N` trains on the first N of the training scenes that the held-out ones leave.
`--fixed-batches N` trains on the same N batches at every step (a memorisation check) and
scores them, as trained, under "train"; the rows give the training loss on them.

`--anneal-by-time` runs the cosine of `train.schedule` over the `--minutes` budget of wall
clock instead of over `train.steps` (the rows' "lr_factor"), so that a time cap, as in the GPU
sweeps where several runs share a card, ends each run's schedule whatever its step rate.

Prints a row per training window and one per score, and writes JSON (rewritten after each
score, so a run that is cut off keeps what it measured).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    add_learnability_args,
    anneal_by_time_config,
    learnability_setup,
    lr_factor,
)
from jaxpose import compile_options, decode, geometry, losses  # noqa: E402
from jaxpose.batch_stats import precise_batch_stats  # noqa: E402
from jaxpose.checkpoints import init_key, make_optimizer  # noqa: E402
from jaxpose.config import load_config  # noqa: E402
from jaxpose.objective import (  # noqa: E402
    compute_losses,
    device_batch,
    lambdas_for_epoch,
    ppn_pose_at_cells,
)
from jaxpose.pipeline import PPN_INPUT, PoseModel, detect, prepare_ppn_input  # noqa: E402


def score_fn(model: PoseModel):
    """jitted (variables, objects, batch) -> per-instance numbers (B, O) of one batch."""

    @compile_options.jit
    def run(variables, objects, batch):
        obj_idx, R_gt, t_gt, valid = batch["obj_idx"], batch["R"], batch["t"], batch["obj_valid"]
        image_416, K_416 = prepare_ppn_input(batch["image"], batch["K"])
        out = model.ppn.apply(variables["ppn"], image_416, train=False)
        s = out["conf"].shape[1]
        b = jnp.arange(obj_idx.shape[0])[:, None]
        # the responsible cell (the targets' convention) and its confidence against the rest
        c_gt, _ = geometry.center_from_translation(t_gt, K_416[:, None])  # (B, O, 2)
        cell_ij, _ = decode.center_to_cell(c_gt, s, PPN_INPUT)
        conf_c = jnp.moveaxis(out["conf"], -1, 1)[b, obj_idx]  # (B, O, S, S)
        i, j = cell_ij[..., 0], cell_ij[..., 1]
        conf_obj = jnp.take_along_axis(
            conf_c.reshape(*obj_idx.shape, s * s), (i * s + j)[..., None], -1
        )[..., 0]
        flat = conf_c.reshape(*obj_idx.shape, s * s)
        others = jnp.where(jnp.arange(s * s)[None, None] == (i * s + j)[..., None], -1.0, flat)
        conf_bg = others.max(-1)
        top1 = conf_obj > conf_bg
        # the pose at the oracle cell
        R_c, t_c, _, _ = ppn_pose_at_cells(
            out, K_416, t_gt, obj_idx, model.cfg.model.ppn_allocentric
        )
        c_pr, _ = geometry.center_from_translation(t_c, K_416[:, None])
        centre_px = jnp.linalg.norm(c_pr - c_gt, axis=-1)
        depth_pct = 100.0 * jnp.abs(t_c[..., 2] - t_gt[..., 2]) / jnp.maximum(t_gt[..., 2], 1e-6)
        rot_deg = geometry.rotation_error_deg(R_c, R_gt)
        pts = objects.meshes.points[obj_idx]
        sym = objects.symmetric[obj_idx]
        diam = objects.meshes.diameter[obj_idx]

        def add_s(R, t):  # (B, O) ADD(-S) correct, poses R (B, O, 3, 3), t (B, O, 3)
            return losses.add_s_distance(R, t, R_gt, t_gt, pts, sym) < 0.1 * diam

        cell_ok = add_s(R_c, t_c)
        # the estimator's detections: the nearest of the instance's class within one cell
        det = detect(model, variables, objects, batch["image"], batch["K"])
        c_det, _ = geometry.center_from_translation(det.t, batch["K"][:, None])  # (B, D, 2)
        c_gt_in, _ = geometry.center_from_translation(t_gt, batch["K"][:, None])
        scale = PPN_INPUT / jnp.asarray(batch["image"].shape[1:3], jnp.float32)[::-1]
        dist = jnp.linalg.norm(
            (c_det[:, None] - c_gt_in[:, :, None]) * scale[None, None, None], axis=-1
        )
        same = (det.class_idx[:, None] == obj_idx[:, :, None]) & det.valid[:, None]
        dist = jnp.where(same, dist, jnp.inf)  # (B, O, D)
        k = jnp.argmin(dist, axis=-1)
        found = jnp.min(dist, axis=-1) <= PPN_INPUT / s
        det_ok = found & add_s(det.R[b, k], det.t[b, k])
        return {
            "valid": valid,
            "top1": top1,
            "recall": found,
            "conf_obj": conf_obj,
            "conf_bg": conf_bg,
            "centre_px": centre_px,
            "depth_pct": depth_pct,
            "rot_deg": rot_deg,
            "cell_add_s": cell_ok,
            "det_add_s": det_ok,
        }

    return run


PERCENT = ("top1", "recall", "cell_add_s", "det_add_s")


def score(run, variables, objects, batches) -> dict:
    """Means over the valid instances of `batches`: percentages for the booleans, medians for
    the pose errors."""
    parts = [jax.device_get(run(variables, objects, b)) for b in batches]
    r = {k: np.concatenate([p[k].reshape(-1) for p in parts]) for k in parts[0]}
    v = r.pop("valid").astype(bool)
    out = {"instances": int(v.sum())}
    for k, x in r.items():
        x = x[v]
        if k in PERCENT:
            out[k] = float(100.0 * x.mean())
        elif k.startswith("conf"):
            out[k] = float(x.mean())
        else:
            out[k] = float(np.median(x))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_learnability_args(parser, score_every=250)
    parser.add_argument("--precise-bn", type=int, default=0, metavar="N",
                        help="also score with batch-norm statistics recomputed for the current "
                        "weights over N training batches (jaxpose.batch_stats)")  # fmt: skip
    parser.add_argument("--score-train", type=int, default=0, metavar="N",
                        help="also score N training images, spread over its scenes and not "
                        "augmented: how well training fits what it saw (JSON key "
                        '"train")')  # fmt: skip
    parser.add_argument("--fixed-batches", type=int, default=0, metavar="N",
                        help="memorisation: train on the same N batches (drawn once) every "
                        'step; JSON key "train" then scores those batches as trained')  # fmt: skip
    args = parser.parse_intermixed_args(argv)  # overrides may sit between options
    if args.fixed_batches and args.score_train:
        parser.error("--fixed-batches scores its own batches as the training fit: "
                     "leave out --score-train")  # fmt: skip
    out = Path(args.out or f"bench/results/ppn_learnability_{jax.default_backend()}.json")

    cfg = load_config(args.config, [*args.overrides, "train.train_iterations=0"])
    try:
        cfg = anneal_by_time_config(cfg, args)
    except ValueError as e:
        parser.error(str(e))
    setup = learnability_setup(cfg, args, score_train=args.score_train)
    objects, model, loader = setup.objects, setup.model, setup.loader
    score_batches, n_steps, steps_per_epoch = (
        setup.score_batches,
        setup.n_steps,
        setup.steps_per_epoch,
    )
    optimizer = make_optimizer(cfg, steps_per_epoch, "ppn")
    variables = model.init(init_key(cfg.train.seed))
    opt_state = optimizer.init(variables["ppn"]["params"])

    @compile_options.jit
    def step(ppn, opt_state, batch, lambdas, scale):
        def loss_fn(params):
            v = {**variables, "ppn": {**ppn, "params": params}}
            key = jax.random.PRNGKey(0)  # no MARN: nothing random in the loss
            total, (terms, new_vars) = compute_losses(model, v, objects, batch, key, lambdas)
            return total, (terms, new_vars["ppn"])

        (_, (terms, new_ppn)), grads = jax.value_and_grad(loss_fn, has_aux=True)(ppn["params"])
        updates, opt_state = optimizer.update(grads, opt_state, ppn["params"])
        updates = jax.tree.map(lambda u: scale * u, updates)  # lr_factor: --anneal-by-time
        new_ppn = {**new_ppn, "params": optax.apply_updates(ppn["params"], updates)}
        return new_ppn, opt_state, terms

    run = score_fn(model)
    ppn = variables["ppn"]
    meta = setup.meta
    rows, scores, window = [], [], []
    head = (f"{'top-1 %':>8} {'recall %':>8} {'conf obj':>8} {'conf bg':>8} {'cell px':>8} "
            f"{'depth %':>8} {'rot deg':>8} {'cell ADD':>8} {'det ADD':>8}")  # fmt: skip

    fixed = []
    if args.fixed_batches:  # the same batches every step: can PPN fit what it sees?
        if args.fixed_batches > len(loader):
            parser.error(f"--fixed-batches {args.fixed_batches}: the training split gives "
                         f"{len(loader)} batches of {cfg.train.batch_size}")  # fmt: skip
        fixed_it = iter(loader)
        fixed = [device_batch(next(fixed_it)) for _ in range(args.fixed_batches)]
    fit_batches = fixed or setup.train_score_batches
    fit_name = "the fixed training batches" if fixed else "training images"

    stats_batches = []
    if args.precise_bn:
        stats_it = iter(loader)
        stats_batches = [device_batch(next(stats_it)) for _ in range(args.precise_bn)]

    @compile_options.jit
    def ppn_batch_stats(ppn_vars, batch):
        image_416, _ = prepare_ppn_input(batch["image"], batch["K"])
        _, new = model.ppn.apply(ppn_vars, image_416, train=True, mutable=["batch_stats"])
        return new["batch_stats"]

    def line(s: dict) -> str:
        return (f"{s['top1']:>8.1f} {s['recall']:>8.1f} {s['conf_obj']:>8.3f} "
                f"{s['conf_bg']:>8.3f} {s['centre_px']:>8.1f} {s['depth_pct']:>8.1f} "
                f"{s['rot_deg']:>8.1f} {s['cell_add_s']:>8.1f} {s['det_add_s']:>8.1f}")  # fmt: skip

    def do_score(i: int, elapsed: float) -> None:
        s = score(run, {**variables, "ppn": ppn}, objects, score_batches)
        s |= {"steps": i, "s": elapsed}
        text = f"  score @ {i:>5} ({s['instances']} inst, {args.score}):\n  {head}\n  {line(s)}"
        if fit_batches:
            s["train"] = score(run, {**variables, "ppn": ppn}, objects, fit_batches)
            text += f"\n  {line(s['train'])}   ({fit_name}, {s['train']['instances']} inst)"
        if stats_batches:
            precise = precise_batch_stats(ppn_batch_stats, ppn, stats_batches)
            s["precise_bn"] = score(run, {**variables, "ppn": precise}, objects, score_batches)
            text += f"   (running statistics)\n  {line(s['precise_bn'])}   (precise BN)"
        scores.append(s)
        print(text, flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows, "scores": scores}, indent=1))

    print(f"{'steps':>6} {'L_pose':>8} {'L_conf':>8} {'s':>6}")
    t0 = time.perf_counter()
    do_score(0, 0.0)
    it, i = iter(loader), 0
    while i < n_steps and time.perf_counter() - t0 < 60 * args.minutes:
        if fixed:
            batch = fixed[i % len(fixed)]
        else:
            try:
                batch = device_batch(next(it))
            except StopIteration:
                it = iter(loader)
                continue
        lambdas = lambdas_for_epoch(cfg, i // steps_per_epoch)
        lr = lr_factor(args, time.perf_counter() - t0)  # --anneal-by-time, else 1
        ppn, opt_state, terms = step(ppn, opt_state, batch, lambdas, lr)
        i += 1
        window.append({**{k: float(v) for k, v in terms.items()}, "lr_factor": lr})
        if i % args.window == 0:
            w = {k: float(np.mean([r[k] for r in window])) for k in window[0]}
            rows.append({"steps": i, **w})
            print(f"{i:>6} {w['L_pose']:>8.4f} {w['L_conf']:>8.4f} "
                  f"{time.perf_counter() - t0:>6.0f}", flush=True)  # fmt: skip
            window = []
        if i % args.score_every == 0:
            do_score(i, time.perf_counter() - t0)
    if not scores or scores[-1]["steps"] != i:
        do_score(i, time.perf_counter() - t0)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
