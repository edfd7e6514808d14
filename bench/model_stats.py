"""Size and cost of each default (paper-size) net: parameters, XLA FLOPs, forward time.

    python bench/model_stats.py                           # all nets, float32, batch 1
    python bench/model_stats.py --nets flownet ppn --dtype bfloat16 --batch 8

Nets and inputs: ResNet18Embedding (d_em 32) on a 256 x 256 crop; FlowNetS on two 256 x 256
crops; Darknet19Backbone and PPN (13 classes, LINEMOD) on 416 x 416; MARN (variant 4, both
sub-nets, attention, pose block) on two 256 x 256 crops. Eval mode (running batch-norm stats).
FLOPs are XLA's cost analysis of the compiled forward (`flops`: a multiply-add counts 2).
Time: median of `--repeats` calls after `--warmup` (10th / 90th percentiles as spread), compile
time apart. Weights are random (speed does not depend on them). Runs unchanged on CPU and GPU;
prints a table and writes bench/results/model_stats_<backend>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import compile_with_flops, device_name, time_calls  # noqa: E402
from jaxpose.decode import PPN_INPUT  # noqa: E402
from jaxpose.models.darknet import Darknet19Backbone  # noqa: E402
from jaxpose.models.flownet import FlowNetS  # noqa: E402
from jaxpose.models.ppn import PPN  # noqa: E402
from jaxpose.models.resnet import ResNet18Embedding  # noqa: E402

CROP = 256


def _marn(dtype):
    from jaxpose.models.marn import MARN

    return MARN(dtype=dtype)


# name -> (module factory(dtype), input (H, W), number of image inputs)
NETS = {
    "resnet18_embedding": (lambda dt: ResNet18Embedding(dtype=dt), CROP, 1),
    "flownets": (lambda dt: FlowNetS(dtype=dt), CROP, 2),
    "darknet19_backbone": (lambda dt: Darknet19Backbone(dtype=dt), PPN_INPUT, 1),
    "ppn": (lambda dt: PPN(num_classes=13, dtype=dt), PPN_INPUT, 1),
    "marn": (_marn, CROP, 2),
}
ALIASES = {"resnet": "resnet18_embedding", "flownet": "flownets", "darknet": "darknet19_backbone"}


def count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def stats(name: str, dtype, batch: int, warmup: int, repeats: int) -> dict:
    make, size, n_in = NETS[name]
    module = make(dtype)
    xs = [
        jax.random.uniform(jax.random.key(i), (batch, size, size, 3), jnp.float32)
        for i in range(n_in)
    ]
    # rbg keys: same statistics, much faster init compile on CPU
    variables = jax.jit(module.init)(jax.random.key(0, impl="rbg"), *xs)
    params = variables["params"]
    row = {"net": name, "input_hw": [size, size], "batch": batch, "params": count(params)}
    if name == "resnet18_embedding":
        row["params_encoder"] = count(params["encoder"])
    if name == "ppn":
        row["params_backbone"] = count(params["backbone"])
    if name == "marn":
        row["params_by_submodule"] = {k: count(v) for k, v in params.items()}

    compiled, row["compile_s"], row["flops"] = compile_with_flops(module.apply, (variables, *xs))
    times = time_calls(compiled, (variables, *xs), repeats, warmup).wall_s
    row["forward_ms"] = 1e3 * float(np.median(times))
    row["forward_ms_p10_p90"] = [1e3 * float(np.percentile(times, q)) for q in (10, 90)]
    return row


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--nets", nargs="+", default=list(NETS), help=f"subset of {list(NETS)}")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", default=None, help="JSON path (default bench/results/...)")
    args = p.parse_args(argv)
    nets = [ALIASES.get(n, n) for n in args.nets]
    unknown = [n for n in nets if n not in NETS]
    if unknown:
        p.error(f"unknown nets {unknown}; choose from {list(NETS)}")
    dtype = jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32

    device = device_name()
    print(f"device: {device}, dtype {args.dtype}, batch {args.batch}")
    rows = []
    print(f"{'net':20s} {'params':>12s} {'GFLOPs':>9s} {'forward ms':>11s} {'compile s':>10s}")
    for name in nets:
        row = stats(name, dtype, args.batch, args.warmup, args.repeats)
        rows.append(row)
        gflops = f"{row['flops'] / 1e9:9.2f}" if row["flops"] else f"{'n/a':>9s}"
        print(
            f"{name:20s} {row['params']:12,d} {gflops} {row['forward_ms']:11.1f} "
            f"{row['compile_s']:10.1f}",
            flush=True,
        )
    result = {
        "device": device,
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "dtype": args.dtype,
        "cpu_count": os.cpu_count(),
        # other work on a shared machine inflates CPU times: the load average says how much
        "load_avg_1_5_15": list(os.getloadavg()),
        "nets": rows,
    }
    out = Path(
        args.out or Path(__file__).parent / "results" / f"model_stats_{jax.default_backend()}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
