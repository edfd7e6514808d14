"""PyTorch baseline of the jaxpose estimator: the same nets, timed eager and with torch.compile.

    python bench/torch_reference.py                       # defaults for this device, all cases
    python bench/torch_reference.py --batches 1 16 64 --modes eager compile --dtypes bfloat16
    python bench/torch_reference.py --compare bench/results/fps_gpu.json    # + jaxpose / torch
    python bench/torch_reference.py --compare-only --compare bench/results/fps_gpu.json

The nets are `reference.pose_model`: a plain PyTorch build (NCHW, `nn.Conv2d`,
`F.grid_sample`) of the architecture of `jaxpose.models`, layer for layer
(tests/test_torch_baseline.py checks every parameter shape against the Flax modules and the
outputs against them on copied weights).

Cases as bench/fps.py (480 x 640 input): PPN alone (resize to 416 with antialias, PPN, decode)
and the full model with 2 and 4 refinement iterations with 1 and 4 detections per image
(every detection slot is refined: the cost follows D). Per iteration: real crop (grid_sample
window on the projected centre, soft projected-box mask), MARN on (rendered, real), bounded
pose update. Differences from jaxpose, both in the table header and the JSON:
  - renderer: replaced by a fixed rendered crop (one tensor, not recomputed per iteration);
  - decode: top-256 candidates + "fast NMS" (one IoU matrix, suppress by any higher-scoring
    same-class box) instead of jaxpose's sequential greedy NMS.

Modes: `eager`; `compile` (torch.compile, default mode); `compile-ro` (mode
"reduce-overhead": CUDA graphs); `compile-max` (mode "max-autotune"); `compile-freeze`
(default mode with inductor freezing: weights folded as constants). dtypes: float32 and
bfloat16 (torch.autocast; parameters stay float32, as jaxpose's compute dtype). The compiled
units are the detect stage (resize + PPN + decode) and one refinement step (crop + MARN +
update), so T = 2 and T = 4 share compiled code; compile time (first call minus steady state)
is reported apart and is ~0 for a case whose graphs an earlier case compiled.
Steady state: median of `--repeats` calls after `--warmup` (spread: 10th / 90th percentile),
torch.cuda.synchronize() around every call on GPU. FLOPs per frame: convolutions and matmuls
(torch.utils.flop_counter, a multiply-add counts 2), counted once per case in eager float32.
Weights are random (speed does not depend on them).
Writes bench/results/torch_<cpu|gpu>.json (device name, torch version) and prints a table in
bench/fps.py's layout plus a `mode` column; `--compare FPS_JSON` adds jaxpose / torch ratios.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import time_calls  # noqa: E402
from jaxpose.data.bop import LINEMOD_K  # noqa: E402
from jaxpose.decode import PPN_INPUT  # noqa: E402
from reference.pose_model import TorchPoseModel, fixed_render  # noqa: E402

HEIGHT, WIDTH = 480, 640
RENDERER_NOTE = "replaced by a fixed rendered crop (not timed, same crop every iteration)"
DECODE_NOTE = "top-256 candidates + fast NMS (one IoU matrix) instead of sequential greedy NMS"

MODES = {
    "eager": None,
    "compile": {"mode": "default"},
    "compile-ro": {"mode": "reduce-overhead"},
    "compile-max": {"mode": "max-autotune"},
    "compile-freeze": {"mode": "default", "freezing": True},
}
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def torch_device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"cpu ({model}, {torch.get_num_threads()} threads)"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_frame(
    model: TorchPoseModel,
    mode: str,
    iterations: int,
    detections: int,
    max_detections: int,
    dtype: torch.dtype,
    render: torch.Tensor,
    units: dict,
) -> Callable:
    """The timed function images, K -> (R, t); compiled units are cached in `units`.

    The detect stage always decodes `max_detections` (the decode's cost is the NMS over all
    candidates, not D), so its compiled graph depends on the batch only.
    """
    opts = MODES[mode]
    if opts is None:
        detect, step = model.detect, model.refine_step
    else:
        if mode not in units:
            kw = {"mode": opts["mode"], "dynamic": False}
            units[mode] = (
                torch.compile(model.detect, **kw),
                torch.compile(model.refine_step, **kw),
            )
        detect, step = units[mode]
    device_type = render.device.type
    cudagraphs = opts is not None and opts["mode"] == "reduce-overhead"

    def frame(images, K):
        if cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        with torch.no_grad(), torch.autocast(device_type, dtype, enabled=dtype != torch.float32):
            R, t, cls = detect(images, K, max_detections)
            R, t, cls = R[:, :detections], t[:, :detections], cls[:, :detections]
            for _ in range(iterations):
                R, t = step(images, K, R, t, cls, render)
                if cudagraphs:  # outputs of a replay are overwritten by the next one
                    R, t = R.clone(), t.clone()
        return R, t

    return frame


def count_flops(frame: Callable, args) -> float | None:
    try:
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            frame(*args)
        return float(counter.get_total_flops())
    except Exception as e:  # best effort
        print(f"  flop count failed: {e}")
        return None


def time_frame(frame: Callable, args, device, warmup: int, repeats: int) -> dict[str, float]:
    def sync(_):
        _sync(device)

    _sync(device)
    first = float(time_calls(frame, args, 1, sync=sync).wall_s[0])
    summary = time_calls(frame, args, repeats, warmup, sync=sync).summary()
    return {
        "first_call_s": first,
        "compile_s": max(first - summary["median_s"], 0.0),
        **summary,
    }


def _configure_mode(mode: str) -> None:
    opts = MODES[mode] or {}
    try:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = bool(opts.get("freezing", False))
    except ImportError:
        pass


def run(args, device: torch.device, out_rows: list[dict] | None = None) -> list[dict]:
    rows = [] if out_rows is None else out_rows
    torch.manual_seed(0)
    memory_format = torch.channels_last if args.channels_last else torch.contiguous_format
    base = TorchPoseModel(
        num_classes=args.num_classes,
        ppn_width=args.width,
        marn_width=args.width,
        crop_size=args.crop,
        ppn_input=args.ppn_input,
    )
    base = base.eval().to(device)
    models = {}
    for name, dt in DTYPES.items():  # one copy per dtype: compute_dtype is a constant of each
        m = copy.deepcopy(base) if name != "float32" else base
        m.marn.attention.compute_dtype = dt
        models[name] = m.to(memory_format=memory_format)
    flops_cache: dict[tuple, float | None] = {}
    try:
        from torch import _dynamo

        _dynamo.config.cache_size_limit = 256
        if hasattr(_dynamo.config, "recompile_limit"):
            _dynamo.config.recompile_limit = 256
    except ImportError:
        pass
    g = torch.Generator().manual_seed(0)
    units: dict[tuple[str, str], dict] = {}  # compiled units per (mode, model copy)
    d_max = max(args.detections)
    cases = [(0, args.detections[0])] if 0 in args.iterations else []
    cases += [(t, d) for d in args.detections for t in args.iterations if t > 0]
    for dtype_name in args.dtypes:
        model = models[dtype_name]
        for iterations, detections in cases:
            for batch in args.batches:
                images = torch.rand(batch, 3, args.height, args.width_px, generator=g)
                images = images.to(device).contiguous(memory_format=memory_format)
                K = (
                    torch.from_numpy(LINEMOD_K.astype(np.float32))
                    .to(device)
                    .expand(batch, 3, 3)
                    .contiguous()
                )
                render = fixed_render(batch * detections, args.crop, device)
                render = render.contiguous(memory_format=memory_format)
                key = (iterations, detections if iterations else 0, batch)
                for mode in args.modes:  # eager and compiled back to back
                    _configure_mode(mode)
                    unit_cache = units.setdefault((mode, dtype_name), {})
                    dt = DTYPES[dtype_name]
                    frame = make_frame(
                        model, mode, iterations, detections, d_max, dt, render, unit_cache
                    )
                    try:
                        if key not in flops_cache and mode == "eager":
                            flops_cache[key] = count_flops(frame, (images, K))
                        r = time_frame(frame, (images, K), device, args.warmup, args.repeats)
                    except Exception as e:  # e.g. out of memory, compile failure: record it
                        msg = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                        case = f"{mode} {dtype_name} D={detections} T={iterations} B={batch}"
                        print(f"  failed: {case}: {msg}", flush=True)
                        if device.type == "cuda":
                            torch.cuda.empty_cache()
                        continue
                    flops = flops_cache.get(key)
                    row = {
                        "case": "PPN" if iterations == 0 else f"full T={iterations}",
                        "iterations": iterations,
                        "detections": detections if iterations else 0,
                        "batch": batch,
                        "dtype": dtype_name,
                        "mode": mode,
                        **r,
                        "ms_per_frame": 1e3 * r["median_s"] / batch,
                        "fps": batch / r["median_s"],
                        "gflops_per_frame": flops / batch / 1e9 if flops else None,
                    }
                    rows.append(row)
                    print(format_row(row), flush=True)
                    if args.out:
                        save(args, device, rows)
                del images, render
    _configure_mode("eager")
    return rows


HEADER = (
    f"{'case':<12} {'D':>2} {'B':>4} {'dtype':<9} {'mode':<14} {'ms/frame':>9} {'fps':>9}"
    f" {'p10-p90 ms/frame':>18} {'compile s':>9} {'GFLOP/f':>8}"
)


def format_row(r: dict) -> str:
    spread = f"{1e3 * r['p10_s'] / r['batch']:.2f}-{1e3 * r['p90_s'] / r['batch']:.2f}"
    gf = f"{r['gflops_per_frame']:.1f}" if r.get("gflops_per_frame") else "-"
    return (
        f"{r['case']:<12} {r['detections']:>2} {r['batch']:>4} {r['dtype']:<9} {r['mode']:<14}"
        f" {r['ms_per_frame']:>9.2f} {r['fps']:>9.1f} {spread:>18} {r['compile_s']:>9.1f}"
        f" {gf:>8}"
    )


def metadata(args, device: torch.device) -> dict:
    meta = {
        "device": torch_device_name(device),
        "device_type": device.type,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cpu_threads": torch.get_num_threads(),
        "input_hw": [args.height, args.width_px],
        "ppn_input": args.ppn_input,
        "crop": args.crop,
        "num_classes": args.num_classes,
        "width": args.width,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "memory_format": "channels_last" if args.channels_last else "contiguous",
        "modes": {m: MODES[m] for m in args.modes},
        "bfloat16": "torch.autocast (parameters float32)",
        "renderer": RENDERER_NOTE,
        "decode": DECODE_NOTE,
        "flops": "convolutions and matmuls, torch.utils.flop_counter (multiply-add = 2)",
        "compile_s": "first call minus steady-state median; graphs are shared between cases",
    }
    if device.type == "cuda":
        meta["cudnn"] = torch.backends.cudnn.version()
        meta["tf32"] = {
            "cudnn_conv": torch.backends.cudnn.allow_tf32,
            "matmul": torch.backends.cuda.matmul.allow_tf32,
        }
    else:
        meta["load_average_1_5_15"] = list(os.getloadavg())
    return meta


def save(args, device: torch.device, rows: list[dict], comparison: list[dict] | None = None):
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {"meta": metadata(args, device), "rows": rows}
    if comparison is not None:
        data["comparison"] = comparison
    out.write_text(json.dumps(data, indent=1))


def _row_key(r: dict) -> tuple:
    """(iterations, detections, batch, dtype, case): the case too, so that bench/fps.py's
    tracking rows ("track T=2", MARN without PPN) never stand in for "full T=2"."""
    return (int(r["iterations"]), int(r["detections"]), int(r["batch"]), r["dtype"], r["case"])


def compare(torch_rows: list[dict], jax_rows: list[dict]) -> list[dict]:
    """jaxpose / torch speed ratios (fps over fps, > 1: jaxpose faster) per case."""
    jax_by_key = {_row_key(r): r for r in jax_rows}
    keys = sorted({_row_key(r) for r in torch_rows}, key=lambda k: (k[3], k[0], k[1], k[2]))
    out = []
    for key in keys:
        jr = jax_by_key.get(key)
        if jr is None:
            continue
        entry = {
            "case": jr["case"],
            "iterations": key[0],
            "detections": key[1],
            "batch": key[2],
            "dtype": key[3],
            "jax_ms_per_frame": jr["ms_per_frame"],
        }
        best = None
        for r in torch_rows:
            if _row_key(r) != key:
                continue
            entry[f"torch_{r['mode']}_ms_per_frame"] = r["ms_per_frame"]
            entry[f"ratio_vs_{r['mode']}"] = r["ms_per_frame"] / jr["ms_per_frame"]
            if best is None or r["ms_per_frame"] < best["ms_per_frame"]:
                best = r
        entry["best_torch_mode"] = best["mode"]
        entry["ratio_vs_best_torch"] = best["ms_per_frame"] / jr["ms_per_frame"]
        out.append(entry)
    return out


def print_comparison(comparison: list[dict], modes: list[str]) -> None:
    head = f"{'case':<12} {'D':>2} {'B':>4} {'dtype':<9} {'jax ms/f':>9}"
    for m in modes:
        head += f" {m + ' ms/f':>18} {'x':>6}"
    print(head + f" {'vs best':>8}")
    for e in comparison:
        line = (
            f"{e['case']:<12} {e['detections']:>2} {e['batch']:>4} {e['dtype']:<9}"
            f" {e['jax_ms_per_frame']:>9.2f}"
        )
        for m in modes:
            ms = e.get(f"torch_{m}_ms_per_frame")
            line += f" {ms:>18.2f} {e[f'ratio_vs_{m}']:>6.2f}" if ms else f" {'-':>18} {'-':>6}"
        print(line + f" {e['ratio_vs_best_torch']:>8.2f}")
    print("x = jaxpose fps / torch fps in the same case (> 1: jaxpose faster)")


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default=None, help="cuda | cpu (default: cuda if available)")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=DTYPES)
    parser.add_argument("--modes", nargs="+", default=None, choices=MODES)
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 2, 4])
    parser.add_argument("--detections", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--width", type=float, default=1.0, help="channel multiplier (1 = paper)")
    parser.add_argument("--num-classes", type=int, default=8)
    parser.add_argument("--height", type=int, default=HEIGHT)
    parser.add_argument("--width-px", type=int, default=WIDTH)
    parser.add_argument("--ppn-input", type=int, default=PPN_INPUT)
    parser.add_argument("--crop", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--tf32",
        choices=["default", "on", "off"],
        default="default",
        help="float32 convs / matmuls on GPU (torch default: TF32 in convs only)",
    )
    parser.add_argument("--out", default=None, help="JSON (default bench/results/torch_<dev>.json)")
    parser.add_argument("--merge", action="store_true", help="keep rows of --out not re-measured")
    parser.add_argument("--compare", default=None, help="bench/fps.py JSON of the same device")
    parser.add_argument("--compare-only", action="store_true", help="no timing: compare --out")
    args = parser.parse_args(argv)

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    gpu = device.type == "cuda"
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.batches is None:
        args.batches = [1, 16, 64] if gpu else [1]
    if args.modes is None:
        args.modes = ["eager", "compile"]
    if args.warmup is None:
        args.warmup = 5 if gpu else 1
    if args.repeats is None:
        args.repeats = 30 if gpu else 3
    if args.channels_last is None:
        args.channels_last = True
    if args.out is None:
        args.out = f"bench/results/torch_{'gpu' if gpu else 'cpu'}.json"
    if gpu:
        torch.backends.cudnn.benchmark = True
        if args.tf32 != "default":  # torch's default: TF32 in cuDNN convs, not in matmuls
            torch.backends.cuda.matmul.allow_tf32 = args.tf32 == "on"
            torch.backends.cudnn.allow_tf32 = args.tf32 == "on"

    if args.compare_only:
        rows = json.loads(Path(args.out).read_text())["rows"]
    else:
        print(f"device: {torch_device_name(device)}, torch {torch.__version__}, "
              f"input {args.height}x{args.width_px}, renderer {RENDERER_NOTE}")  # fmt: skip
        print(f"decode: {DECODE_NOTE}")
        print(HEADER)
        rows = []
        if args.merge and Path(args.out).exists():
            rows = json.loads(Path(args.out).read_text())["rows"]
        kept = len(rows)
        run(args, device, rows)
        new = {(_row_key(r), r["mode"]) for r in rows[kept:]}
        rows = [r for r in rows[:kept] if (_row_key(r), r["mode"]) not in new] + rows[kept:]
        save(args, device, rows)
        print(f"wrote {args.out}")
    if args.compare:
        fps = json.loads(Path(args.compare).read_text())
        print(f"\njaxpose ({args.compare}: {fps['meta'].get('device')}) / torch ({args.out})")
        comparison = compare(rows, fps["rows"])
        modes = list(dict.fromkeys(r["mode"] for r in rows))
        print_comparison(comparison, modes)
        save(args, device, rows, comparison)
    return rows


if __name__ == "__main__":
    main()
