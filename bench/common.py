"""What the benchmarks share: the name of the device they ran on, compiling and timing calls."""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import resource
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import numpy as np

from jaxpose import compile_options


def device_name(cpu_count: Literal["devices", "cores"] = "devices") -> str:
    """JAX's first device: its kind on GPU; on CPU the processor and JAX's device count, or the
    machine's cores for benches bound by host threads (Warp kernels, loader workers)."""
    d = jax.devices()[0]
    if d.platform != "cpu":
        return getattr(d, "device_kind", d.platform)
    cpu = platform.processor() or platform.machine()
    if cpu_count == "cores":
        return f"cpu ({cpu}, {os.cpu_count()} cores)"
    return f"cpu ({cpu}, {jax.local_device_count()} device)"


def compile_with_flops(fn: Callable, args: Sequence[Any]) -> tuple[Callable, float, float | None]:
    """jit(fn) compiled for `args`: (compiled, compile seconds, XLA's FLOPs or None where the
    backend gives no cost analysis; a multiply-add counts 2, a loop body once).

    Only the CPU backend's figure is kept: on GPU, XLA's cost analysis leaves out the library
    calls (cuDNN convolutions, cuBLAS matmuls) that hold nearly all the work (an H200 gave
    0.1 GFLOP for a PPN frame that the CPU counts at 31.5, 2026-12-19). The count is a property
    of the model, so the CPU rows' figures hold for every device.
    """
    t0 = time.perf_counter()
    compiled = compile_options.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    flops = None
    if jax.default_backend() != "cpu":
        return compiled, compile_s, flops
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        flops = float(cost.get("flops", 0.0)) or None
    except Exception:  # cost analysis is best effort on some backends
        pass
    return compiled, compile_s, flops


@dataclasses.dataclass(frozen=True)
class Timings:
    """Seconds of each timed call, (repeats,) float64: wall clock and the process's CPU time
    (user + system, all threads), the latter read outside the wall-clock window."""

    wall_s: np.ndarray
    cpu_s: np.ndarray

    def summary(self) -> dict[str, float]:
        """Median and spread (10th / 90th percentile) of the wall times, seconds."""
        return {
            "median_s": float(np.median(self.wall_s)),
            "p10_s": float(np.percentile(self.wall_s, 10)),
            "p90_s": float(np.percentile(self.wall_s, 90)),
        }


def time_calls(
    fn: Callable,
    args: Sequence[Any],
    repeats: int,
    warmup: int = 0,
    sync: Callable[[Any], Any] = jax.block_until_ready,
) -> Timings:
    """`repeats` timed calls fn(*args) after `warmup` untimed ones; each call's window ends
    when sync(result) returns (default: JAX's results are ready)."""
    for _ in range(warmup):
        sync(fn(*args))
    walls, cpus = [], []
    for _ in range(repeats):
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        sync(fn(*args))
        walls.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpus.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    return Timings(np.asarray(walls), np.asarray(cpus))


def add_learnability_args(parser: Any, score_every: int) -> None:
    """The options the learnability benches share (`marn_learnability`, `ppn_learnability`)."""
    parser.add_argument("--config", default="configs/tiny")
    parser.add_argument("--minutes", type=float, default=30.0, help="training time budget")
    parser.add_argument("--steps", type=int, default=0, help="stop after this many steps")
    parser.add_argument("--score", choices=("val", "test"), default="val")
    parser.add_argument("--val-scenes", type=int, default=1)
    parser.add_argument("--score-every", type=int, default=score_every)
    parser.add_argument("--score-images", type=int, default=32)
    parser.add_argument("--window", type=int, default=50, help="steps per training row")
    parser.add_argument("--train-scenes", type=int, default=0, metavar="N",
                        help="train on the first N scenes of the training split that the "
                        "held-out ones leave (fewer views, the same held-out images; 0: "
                        "all)")  # fmt: skip
    parser.add_argument("--anneal-by-time", action="store_true",
                        help="run train.schedule's cosine over the --minutes budget of wall "
                        "clock (from the first score, compile and scores included) instead of "
                        "over train.steps, so that a time cap ends every run's schedule "
                        "whatever its step rate; only --steps, if given, caps the "
                        "steps")  # fmt: skip
    parser.add_argument("--out", default=None, help="JSON (default bench/results/...)")
    parser.add_argument("overrides", nargs="*", help="config overrides section.field=value")


def anneal_by_time_config(cfg: Any, args: Any) -> Any:
    """The config a learnability bench trains with: unchanged without `--anneal-by-time`;
    with it, `train.schedule=constant` (the warm-up, then the peak rate), and the bench's loop
    scales each update by `time_cosine` of the elapsed wall clock. Raises ValueError if the
    config's schedule is not the cosine that this replaces."""
    from jaxpose.config import override

    if not getattr(args, "anneal_by_time", False):
        return cfg
    if cfg.train.schedule != "cosine":
        raise ValueError(f"--anneal-by-time replaces train.schedule=cosine; the config has "
                         f"train.schedule={cfg.train.schedule!r}")  # fmt: skip
    return override(cfg, **{"train.schedule": "constant"})


def time_cosine(elapsed_s: float, budget_s: float, floor: float = 0.01) -> float:
    """`--anneal-by-time`'s factor on the learning rate: a cosine from 1 at 0 s to `floor` at
    `budget_s` and after (`floor` is `checkpoints.make_optimizer`'s end of the cosine, 1 % of
    the peak), as optax's cosine decay over the steps gives with the elapsed fraction of the
    time in place of the step's. Raises ValueError for a budget <= 0."""
    if budget_s <= 0:
        raise ValueError(f"budget_s: expected > 0, got {budget_s}")
    p = min(max(elapsed_s / budget_s, 0.0), 1.0)
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * p))


def lr_factor(args: Any, elapsed_s: float) -> float:
    """The factor a learnability bench scales its updates by, `elapsed_s` after its first
    score: 1 without `--anneal-by-time`, else `time_cosine` over the `--minutes` budget."""
    if not getattr(args, "anneal_by_time", False):
        return 1.0
    return time_cosine(elapsed_s, 60 * args.minutes)


def first_scenes(dataset: Any, num_scenes: int) -> Any:
    """The samples of the first `num_scenes` scene ids of `dataset` (all of them for 0 or for
    at least its scene count): fewer views with the held-out scenes unchanged. Raises
    ValueError for a negative count."""
    from jaxpose.data.bop import hold_out_scenes

    if num_scenes < 0:
        raise ValueError(f"num_scenes: expected >= 0, got {num_scenes}")
    n = len({s for s, _ in dataset.image_ids()})
    if num_scenes == 0 or num_scenes >= n:
        return dataset
    return hold_out_scenes(dataset, n - num_scenes)[0]


@dataclasses.dataclass
class Learnability:
    """What a learnability bench trains and scores on: the objects and model of the config,
    the loader of fresh augmented training batches, the held-out batches of 4 images, the
    step count (`--steps`, else the config's; unbounded under `--anneal-by-time`), the steps
    per epoch and the batches of 4 training images (not augmented) that `--score-train` asks
    for (empty without it)."""

    objects: Any
    model: Any
    loader: Any
    score_batches: list
    n_steps: int
    steps_per_epoch: int
    meta: dict
    train_score_batches: list = dataclasses.field(default_factory=list)


def learnability_setup(cfg: Any, args: Any, score_train: int = 0) -> Learnability:
    """The data of a learnability bench: `--score val` holds the last `--val-scenes` scenes of
    the training split out (training leaves them), `--score test` scores the test split;
    `--score-images` of them, in order. `--train-scenes N` trains on the first N of the
    remaining scenes; `score_train` training images, spread evenly over them and not
    augmented, become `train_score_batches` (how well training fits what it saw)."""
    from jaxpose.checkpoints import total_steps
    from jaxpose.config import to_dict
    from jaxpose.data.bop import Subset, hold_out_scenes
    from jaxpose.data.datasets import build_datasets, make_augment
    from jaxpose.data.loader import Loader
    from jaxpose.objective import device_batch
    from jaxpose.objects import ObjectSet
    from jaxpose.pipeline import PoseModel

    train_ds, test_ds = build_datasets(cfg)
    if args.score == "val":
        train_ds, score_ds = hold_out_scenes(train_ds, args.val_scenes)
    else:
        score_ds = test_ds
    train_ds = first_scenes(train_ds, args.train_scenes)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    loader = Loader(train_ds, cfg.train.batch_size, objects.num_classes, cfg.data.max_objects,
                    seed=cfg.train.seed, augment=make_augment(cfg),
                    num_workers=cfg.data.num_workers)  # fmt: skip

    def batches(ds, n: int) -> list:  # the first n images of ds in batches of 4, in order
        ordered = Loader(ds, 4, objects.num_classes, cfg.data.max_objects, seed=0,
                         shuffle=False, num_workers=0, drop_last=False)  # fmt: skip
        return [device_batch(b) for _, b in zip(range(-(-n // 4)), ordered, strict=False)]

    n_score = min(args.score_images, len(score_ds))
    score_batches = batches(score_ds, n_score)
    n_fit = min(score_train, len(train_ds))
    fit = np.linspace(0, len(train_ds) - 1, n_fit).round().astype(int)  # spread over the scenes
    steps_per_epoch = max(len(loader), 1)
    anneal = bool(getattr(args, "anneal_by_time", False))
    meta = {"config": args.config, "cfg": to_dict(cfg), "score": args.score,
            "train_images": len(train_ds), "score_images": n_score, "score_train_images": n_fit,
            "anneal_by_time": anneal,
            "backend": jax.default_backend(), "device": device_name(),
            "jax": jax.__version__}  # fmt: skip
    return Learnability(
        objects=objects,
        model=model,
        loader=loader,
        score_batches=score_batches,
        # --anneal-by-time: the time budget ends the run, not train.steps (unless --steps)
        n_steps=args.steps or (sys.maxsize if anneal else total_steps(cfg, steps_per_epoch)),
        steps_per_epoch=steps_per_epoch,
        meta=meta,
        train_score_batches=batches(Subset(train_ds, fit), n_fit) if n_fit else [],
    )


def cut_passes(ds, cut, objects, cfg, passes: int, augment: bool, seed: int) -> dict:
    """What `cut(batch, key)` cuts from `passes` passes over `ds` in batches of 4 images
    (shuffled by `seed`, augmented as training is if `augment`), each batch with its own key
    `PRNGKey(1000 * seed + k)`: `cut` returns a dict of (N, ...) arrays with a "valid" (N,)
    mask; the rows it marks valid, concatenated over every batch, without "valid"."""
    from jaxpose.data.datasets import make_augment
    from jaxpose.data.loader import Loader
    from jaxpose.objective import device_batch

    loader = Loader(ds, 4, objects.num_classes, cfg.data.max_objects, seed=seed,
                    augment=make_augment(cfg) if augment else None, num_workers=0,
                    drop_last=False)  # fmt: skip
    parts, k = [], 0
    for _ in range(passes):
        for b in loader:
            parts.append(jax.device_get(cut(device_batch(b), jax.random.PRNGKey(1000 * seed + k))))
            k += 1
    flat = {key: np.concatenate([q[key] for q in parts]) for key in parts[0]}
    keep = flat.pop("valid")
    return {key: v[keep] for key, v in flat.items()}


def cached_splits(path: str | None, make: Callable[[], tuple[dict, dict]]) -> tuple[dict, dict]:
    """(train, val) dicts of arrays: read from the .npz at `path` if it exists (keys
    "train/<name>", "val/<name>"), else `make()`, written there when a path is given. The
    file does not record what made it."""
    from pathlib import Path

    cache = Path(path) if path else None
    if cache is not None and cache.exists():
        with np.load(cache) as z:
            train = {k[6:]: z[k] for k in z.files if k.startswith("train/")}
            val = {k[4:]: z[k] for k in z.files if k.startswith("val/")}
        return train, val
    train, val = make()
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **{f"train/{k}": v for k, v in train.items()},
                 **{f"val/{k}": v for k, v in val.items()})  # fmt: skip
    return train, val


def pose_error_parts(R, t, R_g, t_g, points, symmetric) -> dict:
    """Errors of poses against the ground truth, and their parts (what is and is not learned).

    R (..., N, 3, 3), t (..., N, 3) m: the poses, leading axes (e.g. refinement stages)
    broadcast against the ground truth R_g (N, 3, 3), t_g (N, 3) m; points (N, P, 3) m model
    points, symmetric (N,) bool. Returns (..., N) arrays: "dist" ADD(-S) m (ADD-S for symmetric
    objects), "lateral" m the image-plane error |t_xy / t_z - t_xy* / t_z*| t_z*, "depth" m
    |t_z - t_z*| and "rot" deg. Pure, for use under jit.
    """
    import jax.numpy as jnp

    from jaxpose import geometry, losses

    lead = R.shape[:-2]  # (..., N): the ground truth broadcast explicitly to the poses' axes
    R_g, t_g = jnp.broadcast_to(R_g, R.shape), jnp.broadcast_to(t_g, t.shape)
    points = jnp.broadcast_to(points, lead + points.shape[-2:])
    z, z_g = jnp.maximum(t[..., 2:], 1e-6), t_g[..., 2:]
    return {
        "dist": losses.add_s_distance(R, t, R_g, t_g, points, symmetric),
        "lateral": geometry.safe_norm(t[..., :2] / z - t_g[..., :2] / z_g) * z_g[..., 0],
        "depth": jnp.abs(t[..., 2] - t_g[..., 2]),
        "rot": geometry.rotation_error_deg(R, R_g),
    }


def summarize_errors(errors: dict, diameter: np.ndarray) -> dict:
    """Per stage (index 0 = the input) of `pose_error_parts`'s (S, N) arrays over the valid
    instances, diameter (N,) m: mean ADD(-S) (L_ref_m), its ratio to the input's, ADD(-S)
    accuracy at 10 % of the diameter, the mean image-plane and depth errors in % of the
    diameter and the mean rotation error in degrees."""
    d = np.asarray(errors["dist"])
    mean = d.mean(axis=1)
    return {
        "instances": int(d.shape[1]),
        "L_ref_m": mean.tolist(),
        "ratio": (mean[1:] / max(mean[0], 1e-12)).tolist(),
        "add_s_acc": (100.0 * (d < 0.1 * diameter[None]).mean(axis=1)).tolist(),
        "lateral_pct": (100.0 * (errors["lateral"] / diameter[None]).mean(axis=1)).tolist(),
        "depth_pct": (100.0 * (errors["depth"] / diameter[None]).mean(axis=1)).tolist(),
        "rot_deg": np.asarray(errors["rot"]).mean(axis=1).tolist(),
    }
