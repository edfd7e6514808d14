"""Can a net from random weights read an object's rotation from a crop of it? A probe for PPN.

PPN's rotation has stayed at about the best constant's on held-out and on training images in
every run (`bench/ppn_learnability.py`), at any width, head or frame tried. This probe takes
the detector away: it cuts a crop around each asymmetric instance at its true pose
(`pipeline.real_crops` with the ground truth: the object centred, the window `--zoom` times
its projected box, or with `--zoom 0` the paper's fixed crop at native resolution, where the
object keeps its size in the image) from `--epochs` augmented passes over the training split,
and trains a plain CNN (`RotationCNN`: five conv + BatchNorm + ReLU layers, an FC, a 6D
rotation per class) to give the instance's rotation, allocentric by default
(`geometry.ray_rotation`: the view along the ray through the centre, which is what a crop
shows), with large batches of those crops. `--perturbed` cuts each window for the pose
perturbed as MARN's training inputs are (`objective.training_perturbation`), as MARN's real
crop is cut: can the true rotation be read from the crop that MARN sees? Symmetric objects are
left out: their rotation is not defined by the image.

    python bench/rotation_probe.py --config configs/tiny --loss points --zoom 1 --seconds 600 \
        [--frame egocentric] [--width 32] [--head fc|gap] [--perturbed] [--val-scenes 4] \
        [--epochs 6] [--batch 32] [--lr 1e-3] [--tuples crops.npz] [section.field=value ...]

`--loss points` is PPN's L_pose with the true translation (the mean distance of the model
points under the two rotations: `loss.pose_form=disentangled`'s rotation part); `--loss matrix`
the squared Frobenius distance of the two matrices, a loss convex in the net's 6D output up
to Gram-Schmidt. Scored every `--eval-every` steps on the validation scenes (the last
`--val-scenes` of the training split, not augmented) and on as many training crops: the median
geodesic error (deg), the share within 10 / 20 / 45 deg, against a constant rotation per
object (`constant_rotations`: the chordal mean of each object's training rotations, the
constant of least squared Frobenius error, scored on the same crops). Prints a table and
writes JSON (default bench/results/rotation_probe_<backend>.json).
"""

from __future__ import annotations

import argparse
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

from bench.common import cached_splits, cut_passes, device_name  # noqa: E402
from jaxpose import compile_options  # noqa: E402
from jaxpose.checkpoints import init_key  # noqa: E402
from jaxpose.config import load_config, to_dict  # noqa: E402
from jaxpose.data.bop import hold_out_scenes  # noqa: E402
from jaxpose.data.datasets import build_datasets  # noqa: E402
from jaxpose.geometry import (  # noqa: E402
    project_points,
    ray_rotation,
    rot6d_to_rotmat,
    rotation_error_deg,
)
from jaxpose.models.common import apply_module  # noqa: E402
from jaxpose.objective import training_perturbation  # noqa: E402
from jaxpose.objects import ObjectSet  # noqa: E402
from jaxpose.pipeline import real_crops  # noqa: E402

LOSSES = ("points", "matrix")
HEADS = ("fc", "gap")
FRAMES = ("allocentric", "egocentric")


class RotationCNN(nn.Module):
    """Five 3x3 conv + BatchNorm + ReLU layers (stride 2 after the first) on the crop, an FC of
    256, and a 6D rotation per class (`geometry.rot6d_to_rotmat`), starting at the identity.
    head "fc": the FC reads the last feature map flattened (a weight per position, so where a
    part lies can be read off); "gap": its spatial mean (translation-invariant, as a
    convolutional head at one grid cell: the layout must be carried by the channels).

    crop (N, S, S, 3) float [0, 1], obj_idx (N,) int -> R (N, 3, 3)."""

    num_classes: int
    width: int = 32
    head: str = "fc"

    @nn.compact
    def __call__(self, crop, obj_idx, train=False):
        if self.head not in HEADS:
            raise ValueError(f"RotationCNN head must be one of {HEADS}, got {self.head!r}")
        x = crop
        for k, ch in enumerate((1, 1, 2, 2, 4)):
            x = nn.Conv(ch * self.width, (3, 3), strides=(2, 2) if k else (1, 1), padding=1)(x)
            x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9)(x))
        x = jnp.mean(x, axis=(1, 2)) if self.head == "gap" else x.reshape(x.shape[0], -1)
        x = nn.relu(nn.Dense(256)(x))
        identity = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), self.num_classes)
        y = nn.Dense(
            6 * self.num_classes,
            kernel_init=nn.initializers.zeros,
            bias_init=lambda *_: identity,
        )(x)
        y = jnp.take_along_axis(y.reshape(-1, self.num_classes, 6), obj_idx[:, None, None], 1)
        return rot6d_to_rotmat(y[:, 0])


def rotation_loss(R, R_gt, points, form: str):
    """Mean over the batch. points (N, M, 3) model points (m); "points": the mean distance
    ||(R - R_gt) x|| (m); "matrix": ||R - R_gt||_F^2."""
    if form == "points":
        d = jnp.einsum("nij,nmj->nmi", R - R_gt, points)
        return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12))
    return jnp.mean(jnp.sum((R - R_gt) ** 2, axis=(-2, -1)))


def constant_rotations(R: np.ndarray, obj_idx: np.ndarray, num_classes: int) -> np.ndarray:
    """The chordal L2 mean of each object's rotations (the rotation nearest, in Frobenius norm,
    to their average matrix: SVD with the determinant's sign fixed); the identity for an object
    without any. R (N, 3, 3), obj_idx (N,) -> (num_classes, 3, 3) float64."""
    out = np.tile(np.eye(3), (num_classes, 1, 1))
    for c in range(num_classes):
        sel = obj_idx == c
        if not sel.any():
            continue
        u, _, vt = np.linalg.svd(np.mean(R[sel].astype(np.float64), axis=0))
        s = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        out[c] = u @ s @ vt
    return out


def summarize(err_deg: np.ndarray) -> dict:
    """Median geodesic error and the share (%) within 10 / 20 / 45 deg."""
    e = np.asarray(err_deg, np.float64)
    return {
        "median_deg": float(np.median(e)),
        **{f"within_{k}": float(100.0 * np.mean(e <= k)) for k in (10, 20, 45)},
        "n": int(e.size),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/tiny")
    ap.add_argument("--loss", choices=LOSSES, default="points")
    ap.add_argument("--frame", choices=FRAMES, default="allocentric")
    ap.add_argument("--zoom", type=float, default=None,
                    help="the window at ZOOM x the projected box (0: the paper's fixed crop at "
                    "native resolution); default: the config's crop")  # fmt: skip
    ap.add_argument("--perturbed", action="store_true",
                    help="cut each window for the pose perturbed as MARN's training inputs are "
                    "(the object off-centre and off-scale, as in MARN's real crop); the target "
                    "stays the true rotation")  # fmt: skip
    ap.add_argument("--val-scenes", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=6, help="augmented passes cut for training")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (constant)")
    ap.add_argument("--width", type=int, default=32, help="RotationCNN's first conv channels")
    ap.add_argument("--head", choices=HEADS, default="fc", help="RotationCNN's read-out")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seconds", type=float, default=600.0, help="training time budget")
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--tuples", default=None, help="cache of the cut crops (.npz)")
    ap.add_argument("--out", default=None)
    ap.add_argument("overrides", nargs="*", help="config overrides section.field=value")
    a = ap.parse_intermixed_args(argv)
    if a.val_scenes < 1:
        ap.error(f"--val-scenes: expected >= 1, got {a.val_scenes}")
    if a.zoom is not None and a.zoom < 0:
        ap.error(f"--zoom: expected >= 0, got {a.zoom}")
    extra = []
    if a.zoom == 0:  # the paper's fixed crop: the window at native resolution
        extra = ["pipeline.crop_mode=fixed"]
    elif a.zoom is not None:
        extra = ["pipeline.crop_mode=zoom", f"pipeline.zoom={a.zoom}"]
    cfg = load_config(a.config, [*a.overrides, *extra])
    train_ds, _ = build_datasets(cfg)
    train_ds, val_ds = hold_out_scenes(train_ds, a.val_scenes)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    meshes = objects.meshes

    @compile_options.jit
    def cut(batch, key):
        obj_idx, R, t, K = batch["obj_idx"], batch["R"], batch["t"], batch["K"]
        R_c, t_c = R, t  # the pose the window is cut for
        if a.perturbed:
            R_c, t_c = training_perturbation(key, R, t, meshes.diameter[obj_idx], cfg)
        bmin, bmax = meshes.bbox_min[obj_idx], meshes.bbox_max[obj_idx]
        crop, _, ok = real_crops(batch["image"], K, R_c, t_c, bmin, bmax, cfg)
        c_px = project_points(K[:, None], t[..., None, :])[0][..., 0, :]  # (B, D, 2)
        R_allo = jnp.swapaxes(ray_rotation(c_px, K[:, None]), -1, -2) @ R
        n = obj_idx.size
        target = R_allo if a.frame == "allocentric" else R
        keep = ok & batch["obj_valid"].reshape(n) & ~objects.symmetric[obj_idx].reshape(n)
        return {"crop": crop, "R": target.reshape(n, 3, 3), "obj_idx": obj_idx.reshape(n),
                "valid": keep}  # fmt: skip

    t0 = time.perf_counter()
    train, val = cached_splits(
        a.tuples,
        lambda: (
            cut_passes(train_ds, cut, objects, cfg, a.epochs, True, 1),
            cut_passes(val_ds, cut, objects, cfg, 1, False, 2),
        ),
    )
    n_train, n_val = len(train["crop"]), len(val["crop"])
    print(f"{n_train} training / {n_val} validation crops in {time.perf_counter() - t0:.0f} s")
    if n_train < a.batch or n_val == 0:
        raise SystemExit(f"too few crops ({n_train} training, {n_val} validation)")
    # training crops scored beside the validation ones: the first of every pass's instances
    fit = {k: v[: min(n_val, n_train)] for k, v in train.items()}

    const = constant_rotations(train["R"], train["obj_idx"], objects.num_classes)
    baseline = {
        name: summarize(
            np.asarray(rotation_error_deg(jnp.asarray(const[d["obj_idx"]]), jnp.asarray(d["R"])))
        )
        for name, d in (("val", val), ("train", fit))
    }
    print(f"constant per object (chordal mean): val {baseline['val']['median_deg']:.1f} deg "
          f"median, train {baseline['train']['median_deg']:.1f}")  # fmt: skip

    net = RotationCNN(objects.num_classes, a.width, a.head)
    s = cfg.pipeline.crop_size
    variables = net.init(init_key(cfg.train.seed), jnp.zeros((2, s, s, 3)), jnp.zeros(2, int))
    optimizer = optax.adam(a.lr)
    opt_state = optimizer.init(variables["params"])
    points = meshes.points

    @compile_options.jit
    def step(variables, opt_state, crop, R, obj_idx):
        def f(params):
            out, new = apply_module(net, {**variables, "params": params}, crop, obj_idx,
                                    train=True)  # fmt: skip
            return rotation_loss(out, R, points[obj_idx], a.loss), new

        (value, new), grads = jax.value_and_grad(f, has_aux=True)(variables["params"])
        updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        return (
            {**new, "params": optax.apply_updates(variables["params"], updates)},
            opt_state,
            value,
        )

    @compile_options.jit
    def errors(variables, crop, R, obj_idx):
        out, _ = apply_module(net, variables, crop, obj_idx, train=False)
        return rotation_error_deg(out, R)

    def score(d):
        e = [errors(variables, d["crop"][i : i + 256], d["R"][i : i + 256],
                    d["obj_idx"][i : i + 256]) for i in range(0, len(d["crop"]), 256)]  # fmt: skip
        return summarize(np.concatenate([np.asarray(x) for x in e]))

    rng = np.random.default_rng(cfg.train.seed)
    rows, losses, k, t_train = [], [], 0, time.perf_counter()
    print(f"{'step':>6} {'loss':>9} {'val median':>10} {'<=20':>6} {'<=45':>6} "
          f"{'train median':>12} {'<=20':>6}")  # fmt: skip
    while True:
        done = k >= a.steps or time.perf_counter() - t_train > a.seconds
        if k % a.eval_every == 0 or done:
            row = {"step": k, "seconds": time.perf_counter() - t_train,
                   "loss": float(np.mean(losses)) if losses else None,
                   "val": score(val), "train": score(fit)}  # fmt: skip
            rows.append(row)
            loss_text = f"{row['loss']:9.4f}" if losses else f"{'-':>9}"
            print(f"{k:>6} {loss_text} {row['val']['median_deg']:10.1f} "
                  f"{row['val']['within_20']:6.1f} {row['val']['within_45']:6.1f} "
                  f"{row['train']['median_deg']:12.1f} {row['train']['within_20']:6.1f}",
                  flush=True)  # fmt: skip
            losses = []
        if done:
            break
        i = rng.choice(n_train, a.batch, replace=False)
        variables, opt_state, value = step(
            variables, opt_state, train["crop"][i], train["R"][i], train["obj_idx"][i]
        )
        losses.append(float(value))
        k += 1

    out = Path(a.out or f"bench/results/rotation_probe_{jax.default_backend()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"device": device_name(), "args": vars(a), "crops": {"train": n_train, "val": n_val},
            "config": to_dict(cfg)}  # fmt: skip
    out.write_text(json.dumps({"meta": meta, "constant": baseline, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
