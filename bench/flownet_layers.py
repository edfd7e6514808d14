"""Per-layer CPU time of FlowNetS, XLA against PyTorch: where jaxpose's FlowNetS loses time.

Each encoder convolution and decoder transposed convolution of FlowNetS at width 1, one
256 x 256 crop pair (batch 1), timed alone with random inputs and weights: `lax` ops under
`jax.jit` against `torch.nn.functional` (eager, 2 threads). Also times the sub-pixel form of
the k4 s2 transposed convolution (four 2 x 2 phase convolutions, 4x fewer multiply-adds than
XLA's input-dilated form) and checks it against `lax.conv_transpose`.

    python bench/flownet_layers.py [--out bench/results/flownet_layers_cpu.json]

Needs torch (the dev extra). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import time_calls  # noqa: E402

DN = ("NHWC", "HWIO", "NHWC")
SIZE = 256
# (name, in channels, out channels, kernel, stride, input side) as jaxpose.models.flownet
ENCODER = (
    ("conv1", 6, 64, 7, 2, SIZE),
    ("conv2", 64, 128, 5, 2, SIZE // 2),
    ("conv3", 128, 256, 5, 2, SIZE // 4),
    ("conv3_1", 256, 256, 3, 1, SIZE // 8),
    ("conv4", 256, 512, 3, 2, SIZE // 8),
    ("conv4_1", 512, 512, 3, 1, SIZE // 16),
    ("conv5", 512, 512, 3, 2, SIZE // 16),
    ("conv5_1", 512, 512, 3, 1, SIZE // 32),
    ("conv6", 512, 1024, 3, 2, SIZE // 32),
    ("conv6_1", 1024, 1024, 3, 1, SIZE // 64),
)
# (name, in channels, out channels, input side): ConvTranspose2d(k4, s2, p1)
DECODER = (
    ("deconv5", 1024, 512, SIZE // 64),
    ("deconv4", 1026, 256, SIZE // 32),
    ("deconv3", 770, 128, SIZE // 16),
    ("deconv2", 386, 64, SIZE // 8),
)
# torch ConvTranspose2d(k4, s2, p1) per axis: even outputs 2m take x[m-1] w[3] + x[m] w[1],
# odd outputs 2m + 1 take x[m] w[2] + x[m+1] w[0]
PHASE_TAPS = ((3, 1), (2, 0))


def median_ms(fn, args, repeats: int) -> float:
    """Median wall time of fn(*args) after one warm-up call (JAX results waited for)."""
    return 1e3 * float(np.median(time_calls(fn, args, repeats, warmup=1).wall_s))


def deconv_lax(x, k):
    """x (B, n, n, C_in), k (4, 4, C_out, C_in) as Flax's ConvTranspose(transpose_kernel=True)."""
    return jax.lax.conv_transpose(
        x, k, (2, 2), ((2, 2), (2, 2)), dimension_numbers=DN, transpose_kernel=True
    )


def deconv_subpixel(x, k):
    """The same transposed convolution as four 2 x 2 convolutions interleaved (depth to space)."""
    b, n, _, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    rows = []
    for ry in (0, 1):
        cols = []
        for rx in (0, 1):
            kk = k[jnp.array(PHASE_TAPS[ry])][:, jnp.array(PHASE_TAPS[rx])]  # (2, 2, out, in)
            window = xp[:, ry : ry + n + 1, rx : rx + n + 1]
            cols.append(
                jax.lax.conv_general_dilated(
                    window, jnp.transpose(kk, (0, 1, 3, 2)), (1, 1), "VALID", dimension_numbers=DN
                )
            )
        rows.append(jnp.stack(cols, axis=3))  # (B, n, n, 2, C)
    y = jnp.stack(rows, axis=2)  # (B, n, 2, n, 2, C)
    return y.reshape(b, 2 * n, 2 * n, y.shape[-1])


def main(argv=None) -> None:
    import torch
    import torch.nn.functional as F

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--out", default="bench/results/flownet_layers_cpu.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rows = []
    print(f"{'layer':<9} {'in':>5} {'out':>5} {'side':>4} {'XLA ms':>8} {'torch ms':>9} "
          f"{'sub-pixel ms':>12}")  # fmt: skip

    def report(row):
        rows.append(row)
        sub = f"{row['subpixel_ms']:.2f}" if "subpixel_ms" in row else "-"
        print(f"{row['layer']:<9} {row['in']:>5} {row['out']:>5} {row['side']:>4} "
              f"{row['xla_ms']:>8.2f} {row['torch_ms']:>9.2f} {sub:>12}", flush=True)  # fmt: skip

    with torch.no_grad():
        for name, ci, co, k, s, side in ENCODER:
            x = rng.random((1, side, side, ci), np.float32)
            w = (0.01 * rng.standard_normal((k, k, ci, co))).astype(np.float32)
            p = (k - 1) // 2

            def conv(x, w, s=s, p=p):
                return jax.lax.conv_general_dilated(x, w, (s, s), ((p, p), (p, p)),
                                                    dimension_numbers=DN)  # fmt: skip

            f = jax.jit(conv)
            xt = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()
            wt = torch.from_numpy(w).permute(3, 2, 0, 1).contiguous()
            report({
                "layer": name, "in": ci, "out": co, "side": side, "kernel": k, "stride": s,
                "xla_ms": median_ms(f, (jnp.asarray(x), jnp.asarray(w)), args.repeats),
                "torch_ms": median_ms(lambda a, b, s=s, p=p: F.conv2d(a, b, stride=s, padding=p),
                                      (xt, wt), args.repeats),
            })  # fmt: skip
        for name, ci, co, side in DECODER:
            x = jnp.asarray(rng.random((1, side, side, ci), np.float32))
            w = jnp.asarray((0.01 * rng.standard_normal((4, 4, co, ci))).astype(np.float32))
            ref, sub = jax.jit(deconv_lax), jax.jit(deconv_subpixel)
            err = float(jnp.max(jnp.abs(ref(x, w) - sub(x, w))))
            scale = float(jnp.max(jnp.abs(ref(x, w))))
            if err > 1e-4 * scale:
                raise AssertionError(f"{name}: sub-pixel form differs by {err} (scale {scale})")
            xt = torch.from_numpy(np.array(x)).permute(0, 3, 1, 2).contiguous()
            # torch's (in, out, kh, kw) weight of the same layer: the Flax kernel permuted
            wt = torch.from_numpy(np.array(w)).permute(3, 2, 0, 1).contiguous()
            report({
                "layer": name, "in": ci, "out": co, "side": side, "kernel": 4, "stride": 2,
                "xla_ms": median_ms(ref, (x, w), args.repeats),
                "subpixel_ms": median_ms(sub, (x, w), args.repeats),
                "torch_ms": median_ms(lambda a, b: F.conv_transpose2d(a, b, stride=2, padding=1),
                                      (xt, wt), args.repeats),
                "subpixel_max_abs_diff": err,
            })  # fmt: skip
    total_x = sum(r["xla_ms"] for r in rows)
    total_t = sum(r["torch_ms"] for r in rows)
    print(f"{'total':<9} {'':>5} {'':>5} {'':>4} {total_x:>8.2f} {total_t:>9.2f}")
    meta = {"jax": jax.__version__, "torch": torch.__version__, "backend": jax.default_backend(),
            "torch_threads": args.threads, "repeats": args.repeats, "batch": 1}  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
