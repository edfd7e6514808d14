"""Where one frame's time goes, per XLA instruction and per model part (issue 18).

    python bench/op_profile.py --case full --iterations 2          # PPN + 2 iterations
    python bench/op_profile.py --case ppn --top 30 --out bench/results/op_profile_cpu_ppn.json
    python bench/op_profile.py --case train --config tiny        # one training step

Compiles the estimator as `bench/fps.py` does (paper-size nets, 480 x 640, B = 1, random
weights, every detection slot refined), or `--case train` the training step of `--config`
(`bench/train_step.py`: `jaxpose.train`'s step on the config's own data), runs it
`--repeats` times under `jax.profiler.trace`, and adds up the trace's events per HLO
instruction of the compiled program (the thunks XLA CPU runs; a `while` loop's body
instructions count once per trip, the loop itself not, so nothing is counted twice). Each
instruction is attributed to the model part its metadata names (the Flax module path in
`op_name`: `MARN/flownet/conv6_1`, `PPN/backbone/...`) and to a kind (conv, dot, elementwise,
copy, custom-call = the Warp renderer). Prints the instructions with the most time, then the
time per part at `--depth` path components, and
writes both as JSON. Times are per call (a frame, or a training step): the sum over the
repeats / repeats.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import device_name  # noqa: E402
from bench.fps import HEIGHT, WIDTH, bench_config, builtin_objects  # noqa: E402
from jaxpose import compile_options  # noqa: E402
from jaxpose.data.bop import LINEMOD_K  # noqa: E402
from jaxpose.pipeline import PoseModel, detect, estimate_poses  # noqa: E402

_INSTR = re.compile(r"^\s*(?:ROOT )?%(\S+) = (.*)$")
_OPCODE = re.compile(r"^(?:\([^=]*?\)|\S+) ([a-z][\w-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TARGET = re.compile(r'custom_call_target="([^"]*)"')
_CONTAINERS = ("while", "conditional", "call")


def hlo_instructions(hlo_text: str) -> dict[str, dict[str, str]]:
    """name -> {opcode, kind, op_name} of every instruction of a compiled HLO module's text;
    a fusion's kind is read from the computation it calls (a convolution or dot inside it)."""
    bodies, current = collections.defaultdict(str), None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%(\S+) ", line)
        if head and line.rstrip().endswith("{"):
            current = head.group(1)
        elif current is not None:
            bodies[current] += line + "\n"
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        name, rest = m.groups()
        op = _OPCODE.match(rest)
        opcode = op.group(1) if op else "?"
        op_name = _OP_NAME.search(rest)
        called = re.search(r"calls=%([\w.-]+)", rest)
        body = bodies.get(called.group(1), "") if called else ""
        out[name] = {"opcode": opcode, "kind": _kind(opcode, rest, body),
                     "op_name": op_name.group(1) if op_name else ""}  # fmt: skip
    return out


def _kind(opcode: str, rest: str, body: str) -> str:
    """One of: conv, dot, custom-call (the Warp renderer), elementwise (other fusions and ops),
    copy (copies, transposes, concatenations, slices), sort, other."""
    if opcode == "custom-call":
        return "custom-call"  # the Warp renderer's kernels: the model's only custom calls
    if opcode == "convolution" or " convolution(" in body:
        return "conv"
    if opcode == "dot" or " dot(" in body:
        return "dot"
    if opcode in ("copy", "transpose", "concatenate", "slice", "dynamic-slice", "pad",
                  "dynamic-update-slice", "bitcast", "reshape", "broadcast"):  # fmt: skip
        return "copy"
    if opcode in ("fusion", "select", "add", "multiply", "reduce", "exponential", "maximum"):
        return "elementwise"
    return "sort" if opcode == "sort" else "other"


_TRANSFORMS = ("jit", "jvp", "transpose", "vmap", "pjit", "remat", "checkpoint", "shard_map")
_SCOPES = ("while", "body", "cond", "closed_call", "checkpoint", "remat", "pjit")


def module_path(op_name: str, depth: int) -> str:
    """The model part of an instruction: `depth` components of its Flax module path, read
    from the op_name after the outer jit and the transform wrappers (`jit(fn)/jvp()/while/
    body/...`); a wrapped function's own name is kept (`jvp(jit(_resize))` -> `_resize`)."""
    keep = []
    for part in [p for p in op_name.split("/") if p][1:]:
        while "(" in part and part.endswith(")") and part.split("(", 1)[0] in _TRANSFORMS:
            part = part.split("(", 1)[1][:-1]
        if part and part not in _SCOPES:
            keep.append(part)
    # the last component is the primitive (conv_general_dilated, dot_general, add, ...)
    keep = keep[:-1] if len(keep) > 1 else keep
    return "/".join(keep[:depth]) if keep else "(no metadata)"


def trace_times(logdir: Path) -> tuple[dict[str, float], dict[str, int]]:
    """Total duration (us) and count per event name of the newest trace under `logdir`."""
    files = sorted(logdir.glob("**/*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise RuntimeError(f"jax.profiler.trace wrote no *.trace.json.gz under {logdir}")
    with gzip.open(files[-1]) as f:
        events = json.load(f)["traceEvents"]
    dur, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            dur[e["name"]] += float(e.get("dur", 0.0))
            count[e["name"]] += 1
    return dur, count


def profile(fn, args, repeats: int) -> tuple[dict[str, float], dict[str, int], str, float]:
    """Per-instruction time (us per call) and trips, the HLO text, the wall ms per call."""
    compiled = compile_options.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))  # warm-up
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            t0 = time.perf_counter()
            for _ in range(repeats):
                jax.block_until_ready(compiled(*args))
            wall = (time.perf_counter() - t0) / repeats * 1e3
        dur, count = trace_times(Path(tmp))
    return ({k: v / repeats for k, v in dur.items()}, {k: c // repeats for k, c in count.items()},
            compiled.as_text(), wall)  # fmt: skip


def tables(dur, count, hlo: dict, depth: int, top: int) -> tuple[list[dict], list[dict]]:
    rows = []
    for name, us in dur.items():
        info = hlo.get(name)
        if info is None or info["opcode"] in _CONTAINERS:
            continue  # runtime events, or a loop whose body instructions are counted
        rows.append({"instruction": name, "ms": us / 1e3, "trips": count[name],
                     "kind": info["kind"], "part": module_path(info["op_name"], depth),
                     "op_name": info["op_name"]})  # fmt: skip
    rows.sort(key=lambda r: -r["ms"])
    parts = collections.defaultdict(lambda: collections.Counter())
    for r in rows:
        parts[r["part"]]["ms"] += r["ms"]
        parts[r["part"]][r["kind"]] += r["ms"]
    by_part = [{"part": p, **c} for p, c in parts.items()]
    by_part.sort(key=lambda r: -r["ms"])
    return rows[:top], by_part


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--case", choices=("ppn", "full", "train"), default="full")
    p.add_argument("--config", default="tiny", help="--case train: configs/<name>")
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--detections", type=int, default=1)
    p.add_argument("--width", type=float, default=1.0, help="net width (1: the paper's)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--depth", type=int, default=3, help="module path components per part")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", default=None, help="JSON (default: none)")
    args = p.parse_args(argv)
    args.dtypes = ["float32"]

    if args.case == "train":
        from bench.train_step import build_step

        _, _, state, objects, batches, lambdas, flow_on, raw = build_step(args.config, [])
        fn, fn_args = raw, (state, objects, next(batches), lambdas, flow_on)
        case = f"train step, configs/{args.config}"
    else:
        objects = builtin_objects(num_points=1000)
        cfg = bench_config(args, "float32", args.detections)
        model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
        key = jax.random.PRNGKey(0)
        variables = model.init(key)
        images = jax.random.uniform(key, (1, HEIGHT, WIDTH, 3), jnp.float32)
        K = jnp.asarray(LINEMOD_K, jnp.float32)[None]
        T = args.iterations if args.case == "full" else 0

        def fn(v, o, img, K):
            if T == 0:
                return detect(model, v, o, img, K)
            return estimate_poses(model, v, o, img, K, T)

        fn_args = (variables, objects, images, K)
        case = "PPN, B = 1" if T == 0 else f"full T={T}, D={args.detections}, B = 1"
    dur, count, text, wall = profile(fn, fn_args, args.repeats)
    top, by_part = tables(dur, count, hlo_instructions(text), args.depth, args.top)
    total = sum(r["ms"] for r in by_part)
    print(f"{case}, {device_name()}: {wall:.0f} ms per call (wall, under the profiler);"
          f" instructions add up to {total:.0f} ms")  # fmt: skip
    print(f"\n{'ms':>8} {'trips':>5}  {'kind':<30} {'part':<40} instruction")
    for r in top:
        print(f"{r['ms']:8.1f} {r['trips']:5d}  {r['kind']:<30} {r['part']:<40} {r['instruction']}")
    kinds = sorted({k for r in by_part for k in r if k not in ("part", "ms")})
    print(f"\n{'ms':>8} {'share':>6}  {'part':<40} " + " ".join(f"{k[:14]:>14}" for k in kinds))
    for r in by_part:
        if r["ms"] < 0.005 * total:
            continue
        cells = " ".join(f"{r.get(k, 0.0):14.1f}" for k in kinds)
        print(f"{r['ms']:8.1f} {100 * r['ms'] / total:5.1f}%  {r['part']:<40} {cells}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        meta = {"case": case, "width": args.width, "repeats": args.repeats, "wall_ms": wall,
                "device": device_name(), "jax": jax.__version__}  # fmt: skip
        Path(args.out).write_text(json.dumps({"meta": meta, "top": top, "by_part": by_part},
                                             indent=1))  # fmt: skip
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
