"""Frames per second of the estimator at 480 x 640 input, CPU or GPU (whatever JAX runs on).

    python bench/fps.py                      # defaults for the current backend
    python bench/fps.py --batches 1 16 64 --dtypes float32 bfloat16 --iterations 0 2 4

Cases: PPN alone (iterations 0: resize, PPN, decode), the full model with 2 and 4 refinement
iterations (render + crops + MARN per detection), with 1 and with several detections per
image (the pipeline's shapes are static: every detection slot is refined, so the cost follows
`max_detections`, not what PPN finds), batch 1 and larger, float32 and bfloat16 compute.
Compile time is reported apart; steady state is the median of `--repeats` timed calls after
`--warmup` calls (spread: 10th / 90th percentile). FLOPs per frame come from XLA's cost analysis
of the compiled function, on CPU only (on GPU it leaves out cuDNN and cuBLAS calls,
`bench.common.compile_with_flops`; the table then shows "-"); the refinement is unrolled
(`pipeline.unroll_iterations`), so XLA counts every iteration (were it a rolled loop, XLA would
count its body once, and a full-model row's `gflops_per_frame` would be rescaled to PPN's plus
`iterations` times the body's, `loop_body_counted_once` keeping XLA's raw figure). Weights are
random (speed does not depend on them).
Prints a table and writes JSON to bench/results/fps_<device>.json.

Tracking (`jaxpose.track`, batch 1, first dtype, each detection count): "track T=n" is one
tracking step that does not re-detect (MARN n iterations on every slot + the tracking score; no
PPN), "fit_pose K=n" is `jaxpose.fit_pose` alone, n Adam steps to the frame's depth for the D
slots (fit_pose's default 64 x 64 window). XLA counts their loop bodies once: their GFLOPs are
XLA's raw figure. `--track-iterations` / `--fit-steps` with no values skip them; `--iterations`
with none skips the estimator rows.

`--stages` adds a breakdown of one refinement iteration (for the first dtype, each batch and
detection count): the render of all crops, the real crops, MARN on all crop pairs, each timed
alone, so the cost of a full-model frame can be attributed (see bench/NOTES.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import compile_with_flops, device_name, time_calls  # noqa: E402
from jaxpose.config import Config, override  # noqa: E402
from jaxpose.data.bop import LINEMOD_K  # noqa: E402
from jaxpose.models import common as model_common  # noqa: E402
from jaxpose.objects import ObjectSet  # noqa: E402
from jaxpose.pipeline import PoseModel, detect, estimate_poses  # noqa: E402

HEIGHT, WIDTH = 480, 640


def builtin_objects(num_points: int) -> ObjectSet:
    """The built-in synthetic objects (the same meshes the synthetic dataset uses)."""
    from jaxpose.data import synthetic

    return synthetic.builtin_object_set(num_points=num_points)


def time_case(fn, args, warmup: int, repeats: int) -> dict[str, float]:
    compiled, compile_s, flops = compile_with_flops(fn, args)
    timings = time_calls(compiled, args, repeats, warmup)
    return {"compile_s": compile_s, **timings.summary(), "flops": flops}


def bench_config(args, dtype: str, detections: int) -> Config:
    """The paper-size default config at `args.width`, `dtype` and D = `detections` slots; the
    confidence threshold is 0 so every slot is refined (the cost does not depend on weights)."""
    return override(
        Config(),
        **{
            "model.dtype": dtype,
            "model.ppn_width": args.width,
            "model.marn_width": args.width,
            "pipeline.max_detections": detections,
            "pipeline.conf_threshold": 0.0,
        },
    )


def make_row(case: str, iterations: int, detections: int, batch: int, dtype: str, r: dict):
    """A table / JSON row from `time_case`'s timings of one call on `batch` frames."""
    return {
        "case": case,
        "iterations": iterations,
        "detections": detections,
        "batch": batch,
        "dtype": dtype,
        **r,
        "ms_per_frame": 1e3 * r["median_s"] / batch,
        "fps": batch / r["median_s"],
        "gflops_per_frame": (r["flops"] / batch / 1e9) if r["flops"] else None,
    }


def run(args) -> list[dict]:
    rows = []
    if not args.iterations:
        return rows
    objects = builtin_objects(num_points=1000)
    key = jax.random.PRNGKey(0)
    for dtype in args.dtypes:
        for detections in args.detections:
            cfg = bench_config(args, dtype, detections)
            model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
            variables = model.init(key)
            for iterations in args.iterations:
                if iterations == 0 and detections != args.detections[0]:
                    continue  # PPN alone does not depend on the number of detections
                for batch in args.batches:
                    images = jax.random.uniform(key, (batch, HEIGHT, WIDTH, 3), jnp.float32)
                    K = jnp.broadcast_to(jnp.asarray(LINEMOD_K, jnp.float32), (batch, 3, 3))

                    def fn(v, o, img, K, iterations=iterations, model=model):
                        if iterations == 0:
                            return detect(model, v, o, img, K)
                        return estimate_poses(model, v, o, img, K, iterations)

                    try:
                        r = time_case(
                            fn, (variables, objects, images, K), args.warmup, args.repeats
                        )
                    except Exception as e:  # e.g. out of memory at a large batch: record it
                        print(f"  failed: {dtype} D={detections} T={iterations} B={batch}: {e}")
                        continue
                    case = "PPN" if iterations == 0 else f"full T={iterations}"
                    row = make_row(
                        case, iterations, detections if iterations else 0, batch, dtype, r
                    )
                    row["unrolled"] = cfg.pipeline.unroll_iterations
                    rows.append(row)
                    add_loop_flops(rows)
                    print(format_row(row), flush=True)
                    if args.out:
                        save(args, rows)
    return rows


def track_rows(args, objects, dtype: str) -> list[dict]:
    """One tracking step without re-detection (MARN T iterations) and fit_pose with depth (K
    steps) on one frame, for each detection count (module docstring)."""
    from jaxpose.fit import Observation, fit_pose
    from jaxpose.track import init_state, track_step

    rows = []
    key = jax.random.PRNGKey(2)
    frame = jax.random.uniform(key, (HEIGHT, WIDTH, 3), jnp.float32)
    depth = jnp.full((HEIGHT, WIDTH), 0.8, jnp.float32)
    K = jnp.asarray(LINEMOD_K, jnp.float32)
    for detections in args.detections:
        cfg = bench_config(args, dtype, detections)
        model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
        variables = model.init(key)
        idx = jnp.arange(detections, dtype=jnp.int32) % objects.num_classes
        R = jnp.broadcast_to(jnp.eye(3), (detections, 3, 3))
        t = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.8]), (detections, 3))
        state = init_state(detections, idx, R, t)  # valid, score 1: the step does not detect
        cases = []
        for T in args.track_iterations:

            def f_track(v, o, K, s, f, T=T, model=model):
                return track_step(model, v, o, K, s, f, None, T)

            cases.append((f"track T={T}", T, f_track, (variables, objects, K, state, frame)))
        for steps in args.fit_steps:

            def f_fit(o, idx, R, t, K, f, d, steps=steps):
                obs = Observation(image=f, depth=d)
                return fit_pose(o, idx, R, t, K, obs, steps=steps, weights={"depth": 1.0})

            cases.append((f"fit_pose K={steps}", 0, f_fit, (objects, idx, R, t, K, frame, depth)))
        for name, iterations, fn, fargs in cases:
            try:
                r = time_case(fn, fargs, args.warmup, args.repeats)
            except Exception as e:  # record and go on
                print(f"  failed: {name} D={detections}: {e}")
                continue
            row = make_row(name, iterations, detections, 1, dtype, r)
            rows.append(row)
            print(format_row(row), flush=True)
    return rows


def stage_rows(args, objects, dtype: str) -> list[dict]:
    """Time the stages of one refinement iteration alone: render, real crop, MARN."""
    from jaxpose.models.common import apply_module
    from jaxpose.pipeline import real_crops
    from renderers import render

    rows = []
    key = jax.random.PRNGKey(1)
    for detections in args.detections:
        cfg = bench_config(args, dtype, detections)
        model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
        marn_vars = model.init(key)["marn"]
        size = cfg.pipeline.crop_size
        for batch in args.batches:
            n = batch * detections
            images = jax.random.uniform(key, (batch, HEIGHT, WIDTH, 3), jnp.float32)
            K = jnp.broadcast_to(jnp.asarray(LINEMOD_K, jnp.float32), (batch, 3, 3))
            idx = jnp.arange(n, dtype=jnp.int32) % objects.num_classes
            R = jnp.broadcast_to(jnp.eye(3), (n, 3, 3))
            t = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.8]), (n, 3))
            K_crop = jnp.broadcast_to(jnp.asarray(LINEMOD_K, jnp.float32), (n, 3, 3))
            meshes = objects.meshes
            bmin = meshes.bbox_min[idx].reshape(batch, detections, 3)
            bmax = meshes.bbox_max[idx].reshape(batch, detections, 3)
            Rb, tb = R.reshape(batch, detections, 3, 3), t.reshape(batch, detections, 3)
            crop_a = jax.random.uniform(key, (n, size, size, 3), jnp.float32)

            def f_render(R, t, K_crop, idx=idx, meshes=meshes, size=size):
                return render(meshes, idx, R, t, K_crop, height=size, width=size).rgb

            def f_crop(images, K, Rb, tb, bmin=bmin, bmax=bmax, cfg=cfg):
                return real_crops(images, K, Rb, tb, bmin, bmax, cfg)[0]

            def f_marn(v, a, b, model=model):
                return apply_module(model.marn, v, a, b, train=False)[0]

            cases = {
                "render": (f_render, (R, t, K_crop)),
                "real crop": (f_crop, (images, K, Rb, tb)),
                "MARN": (f_marn, (marn_vars, crop_a, crop_a)),
            }
            for name, (fn, fargs) in cases.items():
                try:
                    r = time_case(fn, fargs, args.warmup, args.repeats)
                except Exception as e:  # record and go on
                    print(f"  failed: stage {name} D={detections} B={batch}: {e}")
                    continue
                row = make_row(f"stage {name}", 1, detections, batch, dtype, r)
                rows.append(row)
                print(format_row(row), flush=True)
    return rows


HEADER = (
    f"{'case':<17} {'D':>2} {'B':>4} {'dtype':<9} {'ms/frame':>9} {'fps':>9} "
    f"{'p10-p90 ms/frame':>18} {'compile s':>9} {'GFLOP/f':>8}"
)


def format_row(r: dict) -> str:
    spread = f"{1e3 * r['p10_s'] / r['batch']:.2f}-{1e3 * r['p90_s'] / r['batch']:.2f}"
    gf = f"{r['gflops_per_frame']:.1f}" if r["gflops_per_frame"] else "-"
    return (
        f"{r['case']:<17} {r['detections']:>2} {r['batch']:>4} {r['dtype']:<9} "
        f"{r['ms_per_frame']:>9.2f} {r['fps']:>9.1f} {spread:>18} {r['compile_s']:>9.1f} {gf:>8}"
    )


def add_loop_flops(rows: list[dict]) -> None:
    """XLA's cost analysis counts the body of a rolled refinement `lax.scan` once: rescale
    such full-model rows (`unrolled` False; unrolled, the default, XLA counts every iteration)
    to PPN + T x (one iteration), from the PPN row of the same batch and dtype."""
    ppn = {(r["batch"], r["dtype"]): r["flops"] for r in rows if r["case"] == "PPN"}
    for r in rows:
        base = ppn.get((r["batch"], r["dtype"]))
        if not r["case"].startswith("full") or not r["flops"] or not base or r.get("unrolled"):
            continue
        r.setdefault("loop_body_counted_once", {"flops": r["flops"]})
        raw = r["loop_body_counted_once"]["flops"]
        r["flops"] = base + r["iterations"] * (raw - base)
        r["gflops_per_frame"] = r["flops"] / r["batch"] / 1e9


def save(args, rows):
    add_loop_flops(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "device": device_name(),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "input_hw": [HEIGHT, WIDTH],
        "width": args.width,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "renderer": "included (warp rasteriser + JAX shading)",
        "matmul_conv_max_pixels": model_common.MATMUL_CONV_MAX_PIXELS,
    }
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


def main(argv=None):
    gpu = jax.default_backend() == "gpu"
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64] if gpu else [1, 16])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--iterations", type=int, nargs="*", default=[0, 2, 4])
    parser.add_argument("--track-iterations", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--fit-steps", type=int, nargs="*", default=[10, 50])
    parser.add_argument("--detections", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--width", type=float, default=1.0, help="channel multiplier (1.0 = paper)")
    parser.add_argument("--warmup", type=int, default=5 if gpu else 1)
    parser.add_argument("--repeats", type=int, default=30 if gpu else 3)
    parser.add_argument("--stages", action="store_true", help="also time render / crop / MARN")
    parser.add_argument(
        "--matmul-conv-pixels",
        type=int,
        default=model_common.MATMUL_CONV_MAX_PIXELS,
        help="CPU convs with at most this many output pixels run as a matmul (0: never; "
        "jaxpose.models.common.cpu_conv)",
    )
    parser.add_argument(
        "--out", default=None, help="JSON path (default bench/results/fps_<backend>.json)"
    )
    args = parser.parse_args(argv)
    model_common.MATMUL_CONV_MAX_PIXELS = args.matmul_conv_pixels
    if args.out is None:
        args.out = f"bench/results/fps_{jax.default_backend()}.json"
    print(f"device: {device_name()}, jax {jax.__version__}, input {HEIGHT}x{WIDTH}")
    print(HEADER)
    rows = run(args)
    save(args, rows)
    if args.track_iterations or args.fit_steps:
        rows += track_rows(args, builtin_objects(num_points=1000), args.dtypes[0])
        save(args, rows)
    if args.stages:
        rows += stage_rows(args, builtin_objects(num_points=1000), args.dtypes[0])
        save(args, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
