"""Time of one training step (`jaxpose.train`'s jitted step), per config, on this machine.

    python bench/train_step.py --configs tiny cpu --repeats 20
    python bench/train_step.py --configs tiny --compiler-options off      # XLA's defaults

The step is `jaxpose.train.jit_train_step` (PPN + MARN forward and backward, renders, losses,
Adam) on one device, on batches of the config's own training data (generated on first use,
augmented as in training), the first `--warmup` steps apart; each timed step waits for its
result. `--compiler-options off` compiles with XLA's defaults instead of
`jaxpose.compiler_options()` (on CPU: convolutions outside YNNPACK fusions). Prints a table
and writes JSON (default bench/results/train_step_<backend>.json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import device_name  # noqa: E402
from jaxpose import compile_options  # noqa: E402


def build_step(name: str, overrides: list[str]):
    """(cfg, step, state, objects, batches, lambdas, flow_on, raw) of `configs/<name>`: the
    jitted step of `jaxpose.train` on one device, an iterator of its training batches, and
    the step function before jit (`raw`, for bench/op_profile.py)."""
    from jaxpose.checkpoints import create_train_state, init_key, make_optimizer
    from jaxpose.config import load_config
    from jaxpose.data.datasets import build_datasets, make_augment
    from jaxpose.data.loader import Loader
    from jaxpose.objective import device_batch, lambdas_for_epoch
    from jaxpose.objects import ObjectSet
    from jaxpose.pipeline import PoseModel
    from jaxpose.train import jit_train_step, make_mesh, make_train_step, replicate, shard_batch

    cfg = load_config(f"configs/{name}", overrides)
    train_ds, _ = build_datasets(cfg)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    loader = Loader(train_ds, cfg.train.batch_size, objects.num_classes, cfg.data.max_objects,
                    seed=0, augment=make_augment(cfg), num_workers=0)  # fmt: skip
    optimizer = make_optimizer(cfg, max(len(loader), 1))
    mesh = make_mesh()
    state = replicate(mesh, create_train_state(model, optimizer, init_key(0)))
    step = jit_train_step(model, optimizer, cfg.train.seed, mesh, donate=True)
    batches = (shard_batch(mesh, device_batch(b)) for b in loader)
    lambdas, flow_on = lambdas_for_epoch(cfg, 0), np.float32(1.0)
    raw = make_train_step(model, optimizer, cfg.train.seed)
    return cfg, step, state, replicate(mesh, objects), batches, lambdas, flow_on, raw


def time_config(name: str, overrides: list[str], warmup: int, repeats: int) -> dict:
    cfg, step, state, objects, batches, lambdas, flow_on, _ = build_step(name, overrides)
    times = []
    t_compile = time.perf_counter()
    for k in range(warmup + repeats):
        batch = next(batches)  # data time not counted
        t0 = time.perf_counter()
        state, metrics = step(state, objects, batch, lambdas, flow_on)
        jax.block_until_ready(metrics["L_total"])
        if k == 0:
            compile_s = time.perf_counter() - t_compile
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    t = np.asarray(times)
    return {"config": name, "overrides": overrides, "batch": cfg.train.batch_size,
            "ppn_width": cfg.model.ppn_width, "marn_width": cfg.model.marn_width,
            "train_iterations": cfg.train.train_iterations, "crop": cfg.pipeline.crop_size,
            "compile_s": compile_s, "median_s": float(np.median(t)),
            "p10_s": float(np.percentile(t, 10)), "p90_s": float(np.percentile(t, 90)),
            "images_per_s": cfg.train.batch_size / float(np.median(t))}  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["tiny"])
    p.add_argument("--compiler-options", choices=("on", "off"), default="on")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default=None)
    p.add_argument("overrides", nargs="*", help="config overrides for every config")
    args = p.parse_intermixed_args(argv)  # overrides may sit between options
    if args.compiler_options == "off":
        compile_options.compiler_options.cache_clear()
        os.environ[compile_options.ENV_SWITCH] = "0"
    options = compile_options.compiler_options()
    print(f"device: {device_name()}, jax {jax.__version__}, compiler options {options or '{}'}")
    print(
        f"{'config':<10} {'B':>3} {'compile s':>9} {'s / step':>9} {'p10-p90 s':>13} {'img / s':>8}"
    )
    rows = []
    for name in args.configs:
        r = time_config(name, args.overrides, args.warmup, args.repeats)
        rows.append(r)
        spread = f"{r['p10_s']:6.3f}-{r['p90_s']:.3f}"
        print(f"{name:<10} {r['batch']:3d} {r['compile_s']:9.1f} {r['median_s']:9.3f} {spread} "
              f"{r['images_per_s']:8.2f}", flush=True)  # fmt: skip
    out = Path(args.out or f"bench/results/train_step_{jax.default_backend()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"device": device_name(), "jax": jax.__version__, "compiler_options": options,
            "warmup": args.warmup, "repeats": args.repeats}  # fmt: skip
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
