"""`jaxpose.fit_pose` on held-out images: ADD(-S) before and after fitting, and its cost.

Every instance of the test split of the config's dataset (tiny: the built-in synthetic set, 2
held-out scenes x 24 images, 240 x 320) starts from its ground-truth pose perturbed in one of
two ranges (fixed keys): "train" as MARN's training inputs (`objective.training_perturbation`:
5-45 deg and / or 0-1 diameter), "small" (3-10 deg and 5-15 % of the diameter, both). Then
`fit_pose` runs K steps with the mask term alone and with mask + RGB, against the dataset's
ground-truth visible masks (`mask_visib`, standing in for a segmenter) and the image, and with
the RGB term alone against the image without any mask. All
instances go through one call (N = every test instance, each with its own image); the time
of a call for one image (N = max_objects instances) is measured too.

    python bench/fit_pose.py [--config configs/tiny] [--steps 10 50] [--out PATH]
        [--learning-rate 0.2] [--checkpoint RUN [--iterations 2]] [section.field=value ...]

With --checkpoint (a trained run on the same dataset), a third range, "train+marn": the
training-range starts refined by the run's MARN (`--iterations`), i.e. `fit_pose` after MARN.

Prints a table and writes JSON (default bench/results/fit_pose_<backend>.json). ADD(-S) is
`jaxpose.metrics` (ADD-S for symmetric objects) at 10 % of the diameter.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import device_name, time_calls  # noqa: E402
from jaxpose import compile_options, metrics  # noqa: E402
from jaxpose.checkpoints import load_trained  # noqa: E402
from jaxpose.config import load_config  # noqa: E402
from jaxpose.data.datasets import build_datasets  # noqa: E402
from jaxpose.data.targets import perturb_pose  # noqa: E402
from jaxpose.fit import Observation, fit_pose  # noqa: E402
from jaxpose.objective import training_perturbation  # noqa: E402
from jaxpose.objects import ObjectSet  # noqa: E402
from jaxpose.pipeline import PoseModel, refine  # noqa: E402

# (mask weight, RGB weight); "rgb" fits to the image alone, without the observed mask (the
# render's own silhouette selects the compared pixels): what a user without a segmenter or
# depth could do
SETTINGS = {"mask": (1.0, 0.0), "mask+rgb": (1.0, 1.0), "rgb": (0.0, 1.0)}


def load_instances(ds, objects: ObjectSet, max_objects: int) -> dict[str, np.ndarray]:
    """Every instance of the dataset with its image and visible mask, and the per-image slots
    (image index, instance indices padded with -1 to max_objects)."""
    rows = {k: [] for k in ("image", "mask", "K", "obj_idx", "R", "t", "visib")}
    slots = []
    for i in range(len(ds)):
        s = ds[i]
        inst = s.instances
        first = len(rows["obj_idx"])
        for k in range(len(inst)):
            rows["image"].append(i)
            rows["mask"].append(inst.mask_visib[k])
            rows["K"].append(s.K)
            rows["obj_idx"].append(ds.obj_index(int(inst.obj_id[k])))
            rows["R"].append(inst.R[k])
            rows["t"].append(inst.t[k])
            rows["visib"].append(inst.visib_fract[k])
        idx = list(range(first, len(rows["obj_idx"])))[:max_objects]
        slots.append(idx + [-1] * (max_objects - len(idx)))
        if i == 0:
            images = np.zeros((len(ds), *s.rgb.shape), np.uint8)
        images[i] = s.rgb
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["images"], out["slots"] = images, np.asarray(slots)
    return out


def add_s_correct(objects: ObjectSet, obj_idx, R, t, R_gt, t_gt) -> np.ndarray:
    points = np.asarray(objects.meshes.points, np.float64)
    diam = np.asarray(objects.meshes.diameter, np.float64)
    sym = np.asarray(objects.symmetric)
    err = [
        (metrics.adds if sym[o] else metrics.add)(R[k], t[k], R_gt[k], t_gt[k], points[o])
        for k, o in enumerate(obj_idx)
    ]
    return metrics.add_correct(np.asarray(err), diam[obj_idx])


def perturbations(data, objects, cfg, key) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    R, t = jnp.asarray(data["R"]), jnp.asarray(data["t"])
    diam = objects.meshes.diameter[data["obj_idx"]]
    small = perturb_pose(key, R, t, diam, (3.0, 10.0), (0.05, 0.15), mode_probs=(0.0, 0.0, 1.0))
    train = training_perturbation(key, R, t, diam, cfg)
    return {k: jax.device_get(v) for k, v in (("train", train), ("small", small))}


def refined_by_marn(
    run: str, iterations: int, data, images: jax.Array, start
) -> tuple[np.ndarray, np.ndarray]:
    """The starts (R0, t0) of every instance refined by a trained run's MARN; images (N, H, W,
    3) float [0, 1], each instance's own."""
    cfg, variables, objects, _, _ = load_trained(run)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    fn = compile_options.jit(
        lambda img, K, R0, t0, o: refine(
            model, variables["marn"], objects, img, K, R0, t0, o, iterations
        )
    )
    R, t = [], []
    for k in range(0, len(data["obj_idx"]), 8):  # 8 instances per call
        sl = slice(k, k + 8)
        ref = fn(images[sl], jnp.asarray(data["K"][sl], jnp.float32),
                 jnp.asarray(start[0][sl])[:, None], jnp.asarray(start[1][sl])[:, None],
                 jnp.asarray(data["obj_idx"][sl], jnp.int32)[:, None])  # fmt: skip
        R.append(np.asarray(ref.R_iters[:, -1]))
        t.append(np.asarray(ref.t_iters[:, -1]))
    return np.concatenate(R), np.concatenate(t)


def timed_call(fn, args, repeats: int):
    """(the last result, `time_calls` timings) of `repeats` calls fn(*args)."""
    kept = []

    def call(*x):
        kept.append(fn(*x))
        return kept[-1]

    timing = time_calls(call, args, repeats)
    return kept[-1], timing


@functools.cache
def fitter(steps: int, learning_rate: float, with_mask: bool = True):
    """jit(fit_pose) for `steps`, the weights as arguments (one compile for the settings with
    the observed mask; without it (`with_mask=False`) the mask argument and weight are unused)."""

    @compile_options.jit
    def fit(objects, obj_idx, R0, t0, K, image, mask, w_mask, w_rgb):
        obs = Observation(image=image, mask=mask if with_mask else None)
        weights = {"mask": w_mask, "rgb": w_rgb} if with_mask else {"rgb": w_rgb}
        return fit_pose(
            objects,
            obj_idx,
            R0,
            t0,
            K,
            obs,
            steps=steps,
            learning_rate=learning_rate,
            weights=weights,
        )

    return fit


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/tiny")
    ap.add_argument("--steps", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--learning-rate", type=float, default=0.2, help="fit_pose's (default)")
    ap.add_argument("--repeats", type=int, default=1, help="timed calls per setting")
    ap.add_argument("--checkpoint", default=None, help="a trained run: fit after its MARN too")
    ap.add_argument("--iterations", type=int, default=2, help="MARN iterations (--checkpoint)")
    ap.add_argument("--out", default=None)
    ap.add_argument("overrides", nargs="*", help="config overrides section.field=value")
    a = ap.parse_intermixed_args(argv)  # overrides may sit between options
    cfg = load_config(a.config, a.overrides)
    _, test_ds = build_datasets(cfg)
    objects = ObjectSet.from_dataset(test_ds, cfg.loss.num_points)
    t_load = time.perf_counter()
    data = load_instances(test_ds, objects, cfg.data.max_objects)
    n = len(data["obj_idx"])
    print(
        f"{n} instances in {len(test_ds)} test images ({time.perf_counter() - t_load:.0f} s to "
        f"load); visible fraction median {np.median(data['visib']):.2f}",
        flush=True,
    )
    starts = perturbations(data, objects, cfg, jax.random.PRNGKey(0))
    obj_idx = jnp.asarray(data["obj_idx"], jnp.int32)
    images = jnp.asarray(data["images"], jnp.float32)[data["image"]] / 255.0  # (N, H, W, 3)
    if a.checkpoint:
        starts["train+marn"] = refined_by_marn(
            a.checkpoint, a.iterations, data, images, starts["train"]
        )
    masks = jnp.asarray(data["mask"])
    K = jnp.asarray(data["K"], jnp.float32)

    rows, compile_s, compiled = [], {}, {}
    lr = a.learning_rate
    for steps in a.steps:
        for rng_name, (R0, t0) in starts.items():
            before = add_s_correct(objects, data["obj_idx"], R0, t0, data["R"], data["t"])
            for setting, weights in SETTINGS.items():
                args = (objects, obj_idx, R0, t0, K, images, masks, *weights)
                with_mask = weights[0] > 0
                key = (steps, with_mask)
                if key not in compiled:
                    t_compile = time.perf_counter()
                    compiled[key] = fitter(steps, lr, with_mask).lower(*args).compile()
                    compile_s[f"{steps}{'' if with_mask else ' (no mask)'}"] = (
                        time.perf_counter() - t_compile
                    )
                fit = compiled[key]
                res, timing = timed_call(fit, args, a.repeats)
                after = add_s_correct(
                    objects,
                    data["obj_idx"],
                    np.asarray(res.R),
                    np.asarray(res.t),
                    data["R"],
                    data["t"],
                )
                rows.append(
                    dict(
                        range=rng_name,
                        setting=setting,
                        steps=steps,
                        learning_rate=lr,
                        instances=n,
                        valid=int(np.sum(res.valid)),
                        add_s_before=100 * float(before.mean()),
                        add_s_after=100 * float(after.mean()),
                        ms_per_call=1e3 * float(np.median(timing.wall_s)),
                        cpu_ms_per_call=1e3 * float(np.median(timing.cpu_s)),
                    )
                )
                r = rows[-1]
                print(
                    f"{rng_name:10s} {setting:8s} K={steps:3d}  ADD(-S) "
                    f"{r['add_s_before']:5.1f} -> {r['add_s_after']:5.1f} %  "
                    f"{r['ms_per_call']:6.0f} ms / call of {n} "
                    f"(CPU {r['cpu_ms_per_call']:.0f} ms)",
                    flush=True,
                )

    # one image's instances (N = max_objects, padding slots repeat the first instance)
    per_image = []
    slot = np.where(data["slots"][0] >= 0, data["slots"][0], data["slots"][0][0])
    image0 = jnp.asarray(data["images"][data["image"][slot[0]]], jnp.float32) / 255.0
    R0, t0 = starts["small"]
    for steps in a.steps:
        args = (objects, obj_idx[slot], R0[slot], t0[slot], K[slot[0]], image0, masks[slot])
        fits = {m: fitter(steps, lr, m).lower(*args, 1.0, 1.0).compile() for m in (True, False)}
        for setting, weights in SETTINGS.items():
            fit = fits[weights[0] > 0]
            timing = time_calls(fit, (*args, *weights), repeats=max(a.repeats, 3), warmup=1)
            per_image.append(
                dict(
                    setting=setting,
                    steps=steps,
                    instances=len(slot),
                    ms_per_call=1e3 * float(np.median(timing.wall_s)),
                    cpu_ms_per_call=1e3 * float(np.median(timing.cpu_s)),
                )
            )

    print(f"\nfit_pose on {device_name('cores')}, {n} held-out instances, ADD(-S) at 10 % diam.")
    print("All instances in one call (process CPU time: the machine may be shared):")
    header = ["range", "setting", "K", "ADD(-S) before", "after", "ms/call", "CPU ms/call"]
    print("  ".join(f"{h:>14s}" for h in header))
    for r in rows:
        cells = [
            r["range"],
            r["setting"],
            str(r["steps"]),
            f"{r['add_s_before']:.1f} %",
            f"{r['add_s_after']:.1f} %",
            f"{r['ms_per_call']:.0f}",
            f"{r['cpu_ms_per_call']:.0f}",
        ]
        print("  ".join(f"{c:>14s}" for c in cells))
    print(f"\none image (N = {len(slot)} instances, shared image):")
    for r in per_image:
        print(
            f"  {r['setting']:8s} K={r['steps']:3d}  {r['ms_per_call']:6.0f} ms / call "
            f"(process CPU {r['cpu_ms_per_call']:.0f} ms)"
        )
    out = Path(a.out or f"bench/results/fit_pose_{jax.default_backend()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(
        config=a.config,
        overrides=a.overrides,
        device=device_name("cores"),
        instances=n,
        images=len(test_ds),
        masks="dataset mask_visib (ground truth)",
        ranges={
            "train": "objective.training_perturbation",
            "small": "3-10 deg, 5-15 % diam",
            "train+marn": f"train, refined by {a.checkpoint} ({a.iterations} iterations)",
        },  # fmt: skip
        compile_s=compile_s,
    )
    out.write_text(json.dumps({"meta": meta, "rows": rows, "per_image": per_image}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
