"""Data throughput: synthetic generator and loader images per second on this machine.

    python bench/data.py                         # 480 x 640, 2 scenes x 10 images, batch 8
    python bench/data.py --images-per-scene 25 --workers 0 1 2 4 --batches 20

Generator: `synthetic.generate` at the given size (render on JAX's default device, composite,
PNG writes), after one warm-up image that pays the compile; also the render + composite step
alone (`render_scene`). Loader: batches of the generated train split (480 x 640 float32
images + PPN targets) with and without `augment.Augmenter` (occluders on), for each worker
count, after `--warmup` batches. Prints a table and writes JSON to
bench/results/data_<backend>.json (cpu, gpu).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import device_name  # noqa: E402
from jaxpose.data import bop, synthetic  # noqa: E402
from jaxpose.data.augment import Augmenter  # noqa: E402
from jaxpose.data.loader import Loader  # noqa: E402


def bench_generator(root: Path, args) -> dict:
    cfg = synthetic.SyntheticConfig(
        num_scenes=args.scenes, images_per_scene=args.images_per_scene, num_test_scenes=0,
        max_objects=args.max_objects, height=args.height, width=args.width, seed=0,
    )  # fmt: skip
    warm = synthetic.SyntheticConfig(**{**cfg.__dict__, "num_scenes": 1, "images_per_scene": 1})
    t0 = time.perf_counter()
    synthetic.generate(root / "warmup", warm, progress=False)
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    synthetic.generate(root / "ds", cfg, progress=False)
    total_s = time.perf_counter() - t0
    n = cfg.num_scenes * cfg.images_per_scene

    # Render + composite alone (no background, blur or files), same poses as the generator.
    meshes, diam = synthetic.load_meshes(str(root / "ds" / "models"))
    K = cfg.K
    times = []
    for i in range(n):
        rng = np.random.default_rng([0, 0, 0, i])
        idx, R, t = synthetic.random_layout(rng, cfg, diam, K)
        t0 = time.perf_counter()
        synthetic.render_scene(meshes, idx, R, t, K, cfg.height, cfg.width, (0, 0, -1), 0.5, 0.5,
                               cfg.max_objects)  # fmt: skip
        times.append(time.perf_counter() - t0)
    return {
        "images": n,
        "first_image_s": first_s,
        "images_per_s": n / total_s,
        "render_composite_ms": 1000 * float(np.median(times)),
        "height": cfg.height,
        "width": cfg.width,
        "max_objects": cfg.max_objects,
    }


def bench_loader(root: Path, args) -> list[dict]:
    ds = bop.BopDataset(root, split="train", preset="synthetic")
    rows = []
    for augment in (False, True):
        for workers in args.workers:
            loader = Loader(
                ds, batch_size=args.batch_size, num_classes=len(ds.obj_ids),
                max_objects=args.max_objects, seed=0, num_workers=workers, prefetch=2,
                augment=Augmenter(occlusion_paste=True) if augment else None,
            )  # fmt: skip
            for _ in range(args.warmup):
                loader.next_batch()
            t0 = time.perf_counter()
            for _ in range(args.batches):
                loader.next_batch()
            dt = time.perf_counter() - t0
            loader.close()
            rows.append({
                "augment": augment, "workers": workers, "batch_size": args.batch_size,
                "images_per_s": args.batches * args.batch_size / dt,
                "ms_per_batch": 1000 * dt / args.batches,
            })  # fmt: skip
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--images-per-scene", type=int, default=10)
    p.add_argument("--max-objects", type=int, default=3)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument(
        "--out", default=None, help="JSON path (default bench/results/data_<backend>.json)"
    )
    args = p.parse_args(argv)

    device = device_name("cores")
    tmp = Path(tempfile.mkdtemp(prefix="jaxpose_bench_data_"))
    try:
        gen = bench_generator(tmp, args)
        print(f"device: {device}")
        print(f"generator {gen['height']}x{gen['width']}, 1-{gen['max_objects']} objects: "
              f"{gen['images_per_s']:.2f} images/s over {gen['images']} images "
              f"(render + composite {gen['render_composite_ms']:.1f} ms/image, "
              f"first image incl. compile {gen['first_image_s']:.1f} s)")  # fmt: skip
        loader = bench_loader(tmp / "ds", args)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nloader, batch {args.batch_size}, {args.height}x{args.width} float32 + PPN targets")
    print(f"{'augment':>8} {'workers':>8} {'images/s':>10} {'ms/batch':>10}")
    for r in loader:
        print(f"{str(r['augment']):>8} {r['workers']:>8} {r['images_per_s']:>10.1f} "
              f"{r['ms_per_batch']:>10.1f}")  # fmt: skip
    result = {
        "device": device,
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "generator": gen,
        "loader": loader,
    }
    out = Path(args.out or Path(__file__).parent / "results" / f"data_{jax.default_backend()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
