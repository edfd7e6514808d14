"""Can a net read the ideal update from the crops at all? A diagnostic on precomputed crops.

`bench/marn_learnability.py` answers the issue's question (MARN on train.py's objective, fresh
batches, held-out scenes) but pays for a render and a data step per MARN step. This diagnostic
takes that cost once: it cuts (render, real crop, ideal update) tuples from `--epochs` passes
over the training split (augmented, perturbed as in training, zoom or fixed crops as the
config says) and from the held-out validation scene (4 perturbations per instance, not
augmented), then trains a net on `supervision.update_loss` alone, with large batches of those
tuples. It is not the training objective (no L_ref, no flow, a fixed set of perturbations),
so it says whether and how fast the update can be learned, not whether `train.py` learns it.

    python bench/update_regression.py --net marn --lr 3e-4 --rot-weight 0 --seconds 600
        [--net cnn] [--trans-only] [--only rot|depth|plane] [--plane-scale 0.3]
        [--depth-weight 10] [--first depth:3000] [--train-scenes 79] [--batch 16] [--epochs 6]
        [--flow-weight 1]
        [--tuples cut.npz] [section.field=value ...]

`--net cnn` is a plain 5-layer CNN on the stacked crops (an independent reference net);
`--rot-weight` weights the rotation term of L_update (`loss.update_rot_weight`); `--trans-only`
perturbs translation only; `--only rot|depth|plane` perturbs one factor of the error alone
(rotation, depth along the ray, or the image plane across it) at the paper's magnitudes;
`--plane-scale` scales the image-plane part of the paper's perturbations (the residual that a
first iteration leaves), `--depth-weight` weights L_update's depth term and `--first
FACTOR:STEPS` trains on one factor alone before the rest (a curriculum); `--train-scenes N`
cuts the training tuples from the first N scenes only (fewer distinct views, same validation);
`--flow-weight` adds L_flow (FlowNetS against the true render -> real flow, cut with the
tuples) to the objective; `--tuples` keeps the cut tuples in a .npz file (read when it exists,
so variants of the net train on the same tuples without cutting again; the file does not
record the config it was cut with). Prints, per `--eval-every` steps, L_update of the net over
that of the identity update (1.0: nothing learned), the centre-shift error over the target's
size, FlowNetS's end-point error over that of zero flow, and per component the depth error
over the ideal depth update's size and the rotation error over the ideal rotation's angle
(asymmetric objects), for training tuples and validation tuples, and writes JSON.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import cached_splits, cut_passes, first_scenes  # noqa: E402
from jaxpose import compile_options, supervision  # noqa: E402
from jaxpose.checkpoints import init_key  # noqa: E402
from jaxpose.config import load_config, to_dict  # noqa: E402
from jaxpose.data.bop import hold_out_scenes  # noqa: E402
from jaxpose.data.datasets import build_datasets  # noqa: E402
from jaxpose.data.targets import perturb_pose  # noqa: E402
from jaxpose.geometry import quat_to_rotmat, rotation_error_deg  # noqa: E402
from jaxpose.models.common import apply_module  # noqa: E402
from jaxpose.objective import rendered_true_flow, training_perturbation  # noqa: E402
from jaxpose.objects import ObjectSet  # noqa: E402
from jaxpose.pipeline import MAX_DZ_LOG, PoseModel, real_crops  # noqa: E402
from renderers import render  # noqa: E402


class PlainCNN(nn.Module):
    """Five 3x3 conv + BatchNorm + ReLU layers on concat(render, real), an FC, zero-initialised
    outputs in MARN's units (the identity update at init)."""

    width: int = 32
    dc_scale_px: float = 8.0
    dz_scale: float = 0.1

    @nn.compact
    def __call__(self, render, image, train=False, mask=None):
        x = jnp.concatenate([render, image], axis=-1)
        for k, ch in enumerate((1, 1, 2, 2, 4)):
            x = nn.Conv(ch * self.width, (3, 3), strides=(2, 2) if k else (1, 1), padding=1)(x)
            x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9)(x))
        x = nn.relu(nn.Dense(256)(x.reshape(x.shape[0], -1)))
        y = nn.Dense(7, kernel_init=nn.initializers.zeros)(x)
        identity = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (x.shape[0], 4))
        return dict(
            dq=identity + y[:, :4], dc_px=self.dc_scale_px * y[:, 4:6], dz=self.dz_scale * y[:, 6]
        )


def single_factor_perturbation(key, R, t, diameter_m, cfg, factor: str):
    """A perturbation of one factor only, at the paper's magnitudes: "rot" rotates by an angle
    uniform in `train.perturb_rot_deg_*` about a random axis; "depth" moves the object along the
    ray through its centre, "plane" across it, by a length uniform in 0 .. perturb_trans_frac_max
    diameters. R (..., 3, 3), t (..., 3) -> (R0, t0)."""
    c = cfg.train
    mode = (1.0, 0.0, 0.0) if factor == "rot" else (0.0, 1.0, 0.0)
    R0, t0 = perturb_pose(
        key,
        R,
        t,
        diameter_m,
        rot_range_deg=(c.perturb_rot_deg_min, c.perturb_rot_deg_max),
        trans_range_frac=(0.0, c.perturb_trans_frac_max),
        mode_probs=mode,
    )
    if factor == "rot":
        return R0, t
    ray = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    d = t0 - t
    along = jnp.sum(d * ray, axis=-1, keepdims=True)
    if factor == "depth":  # the full length along the ray, its sign from the draw
        step = jnp.where(along < 0, -1.0, 1.0) * jnp.linalg.norm(d, axis=-1, keepdims=True) * ray
    else:
        across = d - along * ray
        n = jnp.linalg.norm(across, axis=-1, keepdims=True)
        step = across / jnp.maximum(n, 1e-9) * jnp.linalg.norm(d, axis=-1, keepdims=True)
    return R, t + step


def scale_image_plane(t, t0, scale: float):
    """t0 with the part of t0 - t across the ray through t scaled by `scale` and the part along
    it (the depth change) kept. t, t0 (..., 3) -> (..., 3)."""
    ray = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    along = jnp.sum((t0 - t) * ray, axis=-1, keepdims=True) * ray
    return t + along + scale * (t0 - t - along)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/tiny")
    ap.add_argument("--net", choices=("marn", "cnn"), default="marn")
    ap.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (constant)")
    ap.add_argument("--rot-weight", type=float, default=1.0)
    ap.add_argument("--trans-only", action="store_true")
    ap.add_argument(
        "--only",
        choices=("rot", "depth", "plane"),
        default=None,
        help="one factor of the error: rotation only (train.perturb_rot_deg_*), depth only "
        "(along the ray through the centre) or image plane only (across it), each with the "
        "paper's magnitudes",
    )
    ap.add_argument(
        "--plane-scale",
        type=float,
        default=1.0,
        help="scale of the perturbation's image-plane part (across the ray), e.g. the residual "
        "that a first iteration leaves",
    )
    ap.add_argument(
        "--depth-weight", type=float, default=1.0, help="weight of L_update's depth term"
    )
    ap.add_argument(
        "--first",
        default=None,
        metavar="FACTOR:STEPS",
        help="a curriculum: the first STEPS steps on tuples perturbed in FACTOR (rot, depth, "
        "plane) alone, cut as many times (--epochs), then the perturbations above; scored on "
        "the latter throughout",
    )
    ap.add_argument(
        "--train-scenes",
        type=int,
        default=None,
        help="cut training tuples from the first N training scenes only (default: all but the "
        "last, the validation scene)",
    )
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=6, help="passes over the training split")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seconds", type=float, default=600.0, help="training time budget")
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--flow-weight", type=float, default=0.0, help="weight of L_flow (MARN)")
    ap.add_argument(
        "--tuples", default=None, help="cache of the cut tuples (.npz): read if there, else written"
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("overrides", nargs="*", help="config overrides section.field=value")
    a = ap.parse_intermixed_args(argv)  # overrides may sit between options
    if a.only is not None and (a.trans_only or a.plane_scale != 1.0):
        ap.error("--only perturbs one factor: it excludes --trans-only and --plane-scale")
    first_factor, first_steps = None, 0
    if a.first is not None:
        first_factor, _, n = a.first.partition(":")
        if first_factor not in ("rot", "depth", "plane") or not n.isdigit():
            ap.error(
                f"--first: expected FACTOR:STEPS with FACTOR rot, depth or plane, got {a.first!r}"
            )
        first_steps = int(n)
    extra = ["train.perturb_rot_deg_min=0", "train.perturb_rot_deg_max=0"] if a.trans_only else []
    cfg = load_config(a.config, ["train.marn_gt_fraction=1.0", *extra, *a.overrides])
    p = cfg.pipeline
    zoom = p.crop_mode == "zoom"
    train_ds, _ = build_datasets(cfg)
    train_ds, val_ds = hold_out_scenes(train_ds, 1)
    if a.train_scenes:  # the first N of the remaining scenes: fewer views, the same validation
        n = len({s for s, _ in train_ds.image_ids()})
        if not 0 < a.train_scenes <= n:
            ap.error(
                f"--train-scenes: expected 1 .. {n} (the split's scenes but one), "
                f"got {a.train_scenes}"
            )
        train_ds = first_scenes(train_ds, a.train_scenes)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    meshes = objects.meshes

    # the flow targets (a third of a tuple's memory) only for L_flow, or for a --tuples cache,
    # which a later run with L_flow may read
    keep_flow = bool(a.flow_weight) or a.tuples is not None

    @functools.cache  # one compiled cut per factor: the training and validation tuples share it
    def make_cut(only: str | None):
        return compile_options.jit(lambda batch, key: cut(batch, key, only))

    def cut(batch, key, only):
        obj_idx, R, t = batch["obj_idx"], batch["R"], batch["t"]
        n = obj_idx.size
        if only is None:
            R0, t0 = training_perturbation(key, R, t, meshes.diameter[obj_idx], cfg)
            if a.plane_scale != 1.0:
                t0 = scale_image_plane(t, t0, a.plane_scale)
        else:
            R0, t0 = single_factor_perturbation(key, R, t, meshes.diameter[obj_idx], cfg, only)
        real, K_crop, ok = real_crops(
            batch["image"],
            batch["K"],
            R0,
            t0,
            meshes.bbox_min[obj_idx],
            meshes.bbox_max[obj_idx],
            cfg,
        )
        R0, t0, R, t = R0.reshape(n, 3, 3), t0.reshape(n, 3), R.reshape(n, 3, 3), t.reshape(n, 3)
        s = p.crop_size
        rendered = render(
            meshes, obj_idx.reshape(n), R0, t0, K_crop, height=s, width=s, stop_gradient=True
        )
        target = supervision.ideal_update(R0, t0, R, t, K_crop, zoom)
        if keep_flow:
            target["flow"], target["flow_valid"] = rendered_true_flow(
                objects, obj_idx.reshape(n), rendered.depth, K_crop, R0, t0, R, t
            )
        valid = ok & batch["obj_valid"].reshape(n)
        sym = objects.symmetric[obj_idx].reshape(n)
        return {"render": rendered.rgb, "real": real, "sym": sym, **target, "valid": valid}

    def tuples(ds, passes: int, augment: bool, seed: int, only=a.only) -> dict[str, np.ndarray]:
        return cut_passes(ds, make_cut(only), objects, cfg, passes, augment, seed)

    t0 = time.perf_counter()
    train, val = cached_splits(
        a.tuples, lambda: (tuples(train_ds, a.epochs, True, 1), tuples(val_ds, 4, False, 2))
    )
    if first_factor is not None:
        first = tuples(train_ds, a.epochs, True, 3, only=first_factor)
        print(
            f"{len(first['render'])} training tuples of {first_factor} alone for the first "
            f"{first_steps} steps",
            flush=True,
        )
    print(
        f"{len(train['render'])} training / {len(val['render'])} validation tuples in "
        f"{time.perf_counter() - t0:.0f} s",
        flush=True,
    )

    if a.net == "marn":
        net = model.marn
        variables = model.init(init_key(cfg.train.seed))["marn"]
    else:
        net = PlainCNN(dc_scale_px=p.dc_scale_px, dz_scale=model.marn.dz_scale)
        z = jnp.zeros((2, p.crop_size, p.crop_size, 3))
        variables = net.init(jax.random.PRNGKey(cfg.train.seed), z, z)
    optimizer = optax.adam(a.lr)
    opt_state = optimizer.init(variables["params"])

    max_dz = MAX_DZ_LOG if zoom else p.max_dt_z_m

    def loss(out, d, rot_weight, flow_weight=0.0, depth_weight=1.0):
        flow = 0.0
        if flow_weight:
            ones = jnp.ones(d["sym"].shape, bool)
            flow = flow_weight * supervision.flow_loss(
                out["flow"], d["flow"], d["flow_valid"], ones
            )
        return flow + supervision.update_loss(
            out,
            {"dq": d["dq"], "dc_px": d["dc_px"], "dz": d["dz"]},
            d["sym"],
            jnp.ones(d["sym"].shape, bool),
            dc_unit_px=p.dc_scale_px,
            dz_unit=model.marn.dz_scale,
            max_dc_px=p.max_dc_px,
            max_dz=max_dz,
            rot_weight=rot_weight,
            depth_weight=depth_weight,
        )

    @compile_options.jit
    def step(variables, opt_state, d):
        def f(params):
            out, new = apply_module(
                net, {**variables, "params": params}, d["render"], d["real"], train=True
            )
            return loss(out, d, a.rot_weight, a.flow_weight, a.depth_weight), new

        (value, new), grads = jax.value_and_grad(f, has_aux=True)(variables["params"])
        updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        return (
            {**new, "params": optax.apply_updates(variables["params"], updates)},
            opt_state,
            value,
        )

    def ratio(err, size, tiny):
        """err / size; NaN where the factor is not perturbed (size below `tiny`: px, log depth
        ratio, deg), as a ratio to a rounding error says nothing."""
        return jnp.where(size > tiny, err / jnp.maximum(size, tiny), jnp.nan)

    @compile_options.jit
    def errors(variables, d):
        out, _ = apply_module(net, variables, d["render"], d["real"], train=False)
        identity = {
            "dq": jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), out["dq"].shape),
            "dc_px": jnp.zeros_like(out["dc_px"]),
            "dz": jnp.zeros_like(out["dz"]),
        }
        dc = jnp.clip(d["dc_px"], -p.max_dc_px, p.max_dc_px)
        dc_err = jnp.mean(jnp.linalg.norm(out["dc_px"] - dc, axis=-1))
        ones = jnp.ones(d["sym"].shape, bool)
        flow = out.get("flow")
        flow_ratio = (
            jnp.nan
            if flow is None or "flow" not in d
            else supervision.flow_loss(flow, d["flow"], d["flow_valid"], ones)
            / supervision.flow_loss(jnp.zeros_like(flow), d["flow"], d["flow_valid"], ones)
        )
        dz = jnp.clip(d["dz"], -max_dz, max_dz)
        rot_t = rotation_error_deg(quat_to_rotmat(d["dq"]), jnp.eye(3))
        rot_e = rotation_error_deg(quat_to_rotmat(out["dq"]), quat_to_rotmat(d["dq"]))
        asym = ~d["sym"]
        return (
            loss(out, d, 1.0) / loss(identity, d, 1.0),
            ratio(dc_err, jnp.mean(jnp.linalg.norm(dc, axis=-1)), 1e-2),
            flow_ratio,
            ratio(jnp.mean(jnp.abs(out["dz"] - dz)), jnp.mean(jnp.abs(dz)), 1e-4),
            ratio(jnp.sum(jnp.where(asym, rot_e, 0.0)), jnp.sum(jnp.where(asym, rot_t, 0.0)), 1e-2),
        )

    def score(d, n=256):
        r = errors(variables, {k: v[:n] for k, v in d.items()})
        return {
            "update_ratio": float(r[0]),
            "dc_ratio": float(r[1]),
            "flow_ratio": float(r[2]),
            "dz_ratio": float(r[3]),  # mean |dz - dz_ideal| / mean |dz_ideal|
            "rot_ratio": float(r[4]),  # angle of dq to the ideal / the ideal's angle (asymmetric)
        }

    out_path = Path(a.out or f"bench/results/update_regression_{a.net}.json")
    meta = {
        "args": vars(a),
        "cfg": to_dict(cfg),
        "train_tuples": len(train["render"]),
        "val_tuples": len(val["render"]),
        "device": jax.devices()[0].device_kind,
    }
    rows, window = [], []
    rng = np.random.default_rng(0)
    print(
        f"{'step':>6} {'s':>5} {'loss':>7} | train: L_upd ratio, dc ratio, EPE ratio | "
        "val: L_upd, dc, EPE, dz, rot"
    )
    t0 = time.perf_counter()
    for i in range(a.steps + 1):
        if i % a.eval_every == 0 or time.perf_counter() - t0 > a.seconds:
            row = {
                "step": i,
                "s": time.perf_counter() - t0,
                "loss": float(np.mean(window)) if window else None,
                "train": score(train),
                "val": score(val),
            }
            rows.append(row)
            window = []
            tr, va = row["train"], row["val"]
            print(
                f"{i:>6} {row['s']:>5.0f} {row['loss'] or float('nan'):>7.3f} | "
                f"{tr['update_ratio']:.3f} {tr['dc_ratio']:.3f} {tr['flow_ratio']:.3f} | "
                f"{va['update_ratio']:.3f} {va['dc_ratio']:.3f} {va['flow_ratio']:.3f} "
                f"{va['dz_ratio']:.3f} {va['rot_ratio']:.3f} (train dz {tr['dz_ratio']:.3f}, "
                f"rot {tr['rot_ratio']:.3f})",
                flush=True,
            )
            out_path.parent.mkdir(parents=True, exist_ok=True)
            out_path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
            if time.perf_counter() - t0 > a.seconds:
                break
        source = first if i < first_steps else train
        idx = rng.integers(0, len(source["render"]), a.batch)
        variables, opt_state, value = step(
            variables, opt_state, {k: v[idx] for k, v in source.items()}
        )
        window.append(float(value))
        if i == 0:  # the budget counts training, not the compile of the first step
            t0 = time.perf_counter()
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
