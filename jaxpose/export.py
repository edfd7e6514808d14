"""The estimator as a file of StableHLO (`jax.export`), called without the training code.

    python -m jaxpose.export --checkpoint runs/tiny --out tiny_ppn.jxp            # PPN + decode
    python -m jaxpose.export --checkpoint runs/tiny --out tiny_full.jxp --part full

    from jaxpose.export import load
    estimate = load("tiny_ppn.jxp")          # needs jax only: no flax, no jaxpose model code
    out = estimate(images, K)                # dict of arrays, see below

Two parts can be exported, each with the variables baked in as constants:
  * "ppn": `pipeline.detect` (resize to 416, PPN, decode with NMS): images (B, H, W, 3) float32
    [0, 1] (uint8 is converted) and K (B, 3, 3) or (3, 3) pixels -> the `decode.Detections`
    fields as a dict (class_idx, cell_ij, quat, R, center_px, t_z_m, t, box_xyxy, score, valid).
    The batch is symbolic by default (one file serves any B); H, W are fixed at export. The
    loader needs jax and numpy only; `platforms=("cpu", "cuda")` lowers both in one file (no GPU
    needed to export).
  * "full": `pipeline.estimate_poses` (PPN, decode, MARN refinement with the warp renderer):
    -> the `pipeline.Poses` fields as a dict (R, t, obj_idx, score, valid, R_iters, t_iters), for
    a fixed batch (the renderer's launch sizes are static Python ints) and iteration count.

Why "full" needs more than jax to load. The renderer's kernels are `warp.jax_kernel` calls,
i.e. StableHLO `custom_call`s to XLA FFI targets named after the kernel (`rasterize_0`,
`shade_fwd_0`, `silhouette_pairs_0`, `antialias_fwd_0`) that warp registers in the process
that builds them. Three things stand in the way (messages measured with jax 0.10.2, warp-lang
1.20.1):
  1. `jax.export` refuses custom calls without a compatibility guarantee: "ValueError: Cannot
     serialize code with custom calls whose targets have no compatibility guarantees ...
     stablehlo.custom_call @rasterize_0(...)". We allow warp's targets by name
     (`DisabledSafetyCheck.custom_call`); serialising then works.
  2. A process that has not built the warp kernels has no handler: "JaxRuntimeError:
     NOT_FOUND: No FFI handler registered for rasterize_0 on a platform Host (canonical host)"
     (also after `import renderers`: the kernels are built on first use).
  3. Warp keeps each call's static scalars (crop and object counts, raster mode, row chunk) and
     launch grid in a Python dict of the process that traced it, keyed by a `launch_id`
     integer that is the only attribute of the custom call. With the targets registered but not
     that dict: "JaxRuntimeError: UNKNOWN: FFI callback error: KeyError: 0"; and a loading
     process that had traced renders of its own would find *its* descriptor under that id.
So `export_full` records the launch descriptors of its trace in the file's header, and `load`
re-creates the kernels through `renderers.interop` (registering the targets under the same
names) and puts the descriptors back under the same ids; exports draw their ids from a random
range (>= 2**40) so they cannot meet the small ids of the loading process's own traces. The
loading process then needs jax, warp-lang and the `renderers` package (which imports
flax.struct and trimesh for its mesh types), not jaxpose; this reaches into warp internals
(`warp._src.jax.ffi`: `FfiKernel.launch_descriptors`, `FfiLaunchDesc`), checked on load with an
error naming what is missing. What would make it plain `jax.export`: warp passing the static
scalars as FFI attributes (serialised with the module) instead of a per-process table, and
a public way to register a kernel's FFI target without tracing it.

File layout: b"JAXPOSE-EXPORT\\n", the header length (uint64 little-endian), a UTF-8 JSON
header (format, part, platforms, batch, image_hw, iterations, versions, warp launch
descriptors), then `Exported.serialize()` (needs the `flatbuffers` package). Deserialising
runs whatever custom calls the file names: load trusted files only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import secrets
import struct
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from jaxpose.objects import ObjectSet
    from jaxpose.pipeline import PoseModel

MAGIC = b"JAXPOSE-EXPORT\n"
FORMAT_VERSION = 1
PARTS = ("ppn", "full")
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
# launch ids of an export's warp calls start in [2**40, 2**41): far above those of the loading
# process's own traces (warp counts them from 0 per kernel)
_LAUNCH_ID_BASE = 1 << 40


def _fields(x: Any) -> dict[str, jax.Array]:
    return {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}


def _specs(batch: int | None, image_hw: tuple[int, int]) -> tuple[jax.ShapeDtypeStruct, ...]:
    b = jax.export.symbolic_shape("b")[0] if batch is None else batch
    h, w = image_hw
    return (
        jax.ShapeDtypeStruct((b, h, w, 3), jnp.float32),
        jax.ShapeDtypeStruct((b, 3, 3), jnp.float32),
    )


def _check_export_args(batch: int | None, image_hw: Sequence[int], platforms: Any) -> None:
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
        raise ValueError(f"batch must be an int >= 1 or None (symbolic), got {batch!r}")
    if len(image_hw) != 2 or not all(isinstance(s, int) and s > 0 for s in image_hw):
        raise ValueError(f"image_hw must be (height, width) > 0, got {image_hw!r}")
    if platforms is not None:
        bad = [p for p in platforms if p not in PLATFORMS]
        if bad or not platforms:
            raise ValueError(
                f"platforms must be a non-empty subset of {PLATFORMS}, got {platforms}"
            )


def ppn_function(
    model: PoseModel, variables: Any, objects: ObjectSet
) -> Callable[[jax.Array, jax.Array], dict[str, jax.Array]]:
    """`(images (B, H, W, 3) float32 [0, 1], K (B, 3, 3)) -> Detections fields` with the PPN
    variables and the objects' box corners closed over (they become constants of the export)."""
    from jaxpose.pipeline import detect

    def ppn(images, K):
        return _fields(detect(model, variables, objects, images, K))

    return ppn


def full_function(
    model: PoseModel, variables: Any, objects: ObjectSet, iterations: int
) -> Callable[[jax.Array, jax.Array], dict[str, jax.Array]]:
    """`(images, K) -> Poses fields`: PPN, decode and `iterations` MARN refinements."""
    from jaxpose.pipeline import estimate_poses

    def full(images, K):
        return _fields(estimate_poses(model, variables, objects, images, K, iterations))

    return full


def export_ppn(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    image_hw: tuple[int, int],
    batch: int | None = None,
    platforms: Sequence[str] | None = None,
) -> tuple[jax.export.Exported, dict[str, Any]]:
    """PPN + decode as a `jax.export.Exported` and its file header (see the module docstring).

    image_hw: (H, W) pixels of the images it will take; batch: B, or None for a symbolic batch;
    platforms: e.g. ("cpu", "cuda"); None: the default backend's.
    """
    _check_export_args(batch, image_hw, platforms)
    fn = ppn_function(model, variables, objects)
    exported = jax.export.export(jax.jit(fn), platforms=platforms)(*_specs(batch, image_hw))
    return exported, _header("ppn", exported, batch, image_hw, model, None)


def export_full(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    image_hw: tuple[int, int],
    batch: int = 1,
    iterations: int | None = None,
    platforms: Sequence[str] | None = None,
) -> tuple[jax.export.Exported, dict[str, Any]]:
    """The whole estimator (PPN, decode, MARN with the warp renderer) as an Exported and its
    file header, which carries the warp launch descriptors `load` needs (module docstring).

    batch: B >= 1 (static: warp's launch sizes are Python ints; a symbolic batch fails in the
    renderer with "TypeError: '_DimExpr' object cannot be interpreted as an integer").
    """
    if batch is None:
        raise ValueError("batch: the full model needs a fixed batch (the renderer's launch sizes)")
    _check_export_args(batch, image_hw, platforms)
    from warp._src.jax import ffi as warp_ffi

    iterations = model.cfg.pipeline.iterations if iterations is None else int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    specs = _specs(batch, image_hw)
    # a first trace (of another closure: jit caches traces per function) builds the warp kernels,
    # so their launch counters can be moved to this export's random range before the real trace
    jax.eval_shape(full_function(model, variables, objects, iterations), *specs)
    kernels = list(warp_ffi._FFI_KERNEL_REGISTRY.values())
    base = _LAUNCH_ID_BASE + secrets.randbelow(_LAUNCH_ID_BASE)
    for k in kernels:
        k.launch_id = max(k.launch_id, base)
    allow = [jax.export.DisabledSafetyCheck.custom_call(k.name) for k in kernels]
    fn = full_function(model, variables, objects, iterations)
    exported = jax.export.export(jax.jit(fn), platforms=platforms, disabled_checks=allow)(*specs)
    header = _header("full", exported, batch, image_hw, model, iterations)
    header["warp_targets"] = _warp_launches(exported, {k.name: k for k in kernels})
    return exported, header


def _header(part, exported, batch, image_hw, model, iterations) -> dict[str, Any]:
    cfg = model.cfg
    return {
        "format": FORMAT_VERSION,
        "part": part,
        "platforms": list(exported.platforms),
        "batch": batch,
        "image_hw": list(image_hw),
        "iterations": iterations,
        "num_classes": model.num_classes,
        "max_detections": cfg.pipeline.max_detections,
        "config": cfg.name,
        "jax_version": jax.__version__,
        "warp_version": _warp_version() if part == "full" else None,
    }


def _warp_version() -> str:
    import warp

    return warp.config.version


def _warp_launches(exported: jax.export.Exported, kernels: dict[str, Any]) -> dict[str, Any]:
    """{target: {kernel, num_outputs, in_out, launches: {launch_id: {static, launch_dims}}}} of
    every warp custom call in the exported module, from the launch descriptors of this process
    (in_out: the kernel's accumulating arguments in signature order, as `renderers.interop`
    wraps it)."""
    out: dict[str, Any] = {}
    for line in exported.mlir_module().splitlines():
        m = re.search(r"stablehlo\.custom_call @([\w.$-]+)\(", line)
        if m is None or m.group(1) not in kernels:
            continue
        lid = re.search(r"launch_id = (-?\d+) : i64", line)
        if lid is None:
            raise RuntimeError(f"warp custom call {m.group(1)} has no launch_id attribute: {line}")
        k = kernels[m.group(1)]
        desc = k.launch_descriptors[int(lid.group(1))]
        entry = out.setdefault(
            k.name,
            {
                "kernel": k.kernel.key,
                "num_outputs": k.num_outputs,
                "in_out": [a.name for a in k.input_args if a.in_out],
                "launches": {},
            },
        )
        entry["launches"][lid.group(1)] = {
            "static": {n: v.value for n, v in desc.static_inputs.items()},
            "launch_dims": None if desc.launch_dims is None else list(desc.launch_dims),
        }
    return out


def to_bytes(exported: jax.export.Exported, header: dict[str, Any]) -> bytes:
    """The file's bytes: magic, header length, JSON header, `Exported.serialize()`."""
    try:
        blob = exported.serialize()
    except ImportError as e:  # jax's serialisation is a flatbuffer
        raise ImportError(f"{e} (pip install flatbuffers)") from e
    text = json.dumps(header).encode()
    return MAGIC + struct.pack("<Q", len(text)) + text + bytes(blob)


def save(path: str | Path, exported: jax.export.Exported, header: dict[str, Any]) -> int:
    """Write the export to `path`; returns its size in bytes."""
    data = to_bytes(exported, header)
    Path(path).write_bytes(data)
    return len(data)


def from_bytes(data: bytes, where: str = "data") -> tuple[dict[str, Any], bytes]:
    """(header, serialised Exported) of a file's bytes; ValueError naming `where` otherwise."""
    n = len(MAGIC)
    if data[:n] != MAGIC or len(data) < n + 8:
        raise ValueError(f"{where}: not a jaxpose export (no {MAGIC!r} header)")
    (size,) = struct.unpack("<Q", data[n : n + 8])
    try:
        header = json.loads(data[n + 8 : n + 8 + size].decode())
    except (UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{where}: corrupt jaxpose export header ({e})") from None
    version = header.get("format") if isinstance(header, dict) else None
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{where}: jaxpose export format {version}, this jaxpose reads format {FORMAT_VERSION}"
        )
    if header.get("part") not in PARTS:
        raise ValueError(f"{where}: unknown part {header.get('part')!r} (expected one of {PARTS})")
    return header, data[n + 8 + size :]


class ExportedEstimator:
    """A loaded export: `estimate(images, K) -> dict of arrays` (module docstring).

    images (B, H, W, 3) uint8 or float in [0, 1] with (H, W) = header["image_hw"] (and B =
    header["batch"] unless symbolic); K (3, 3) or (B, 3, 3) pixels. Works under jax.jit.
    """

    def __init__(self, exported: jax.export.Exported, header: dict[str, Any]):
        self.exported = exported
        self.header = header

    @property
    def part(self) -> str:
        return self.header["part"]

    def __call__(self, images: Any, K: Any) -> dict[str, jax.Array]:
        images, K = self._check(images, K)
        return self.exported.call(images, K)

    def _check(self, images: Any, K: Any) -> tuple[jax.Array, jax.Array]:
        h, w = self.header["image_hw"]
        batch = self.header["batch"]
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[-1] != 3:
            raise ValueError(f"images: expected shape (B, H, W, 3) RGB, got {shape}")
        if shape[1:3] != (h, w):
            raise ValueError(
                f"images: this export takes {h} x {w} images, got {shape[1]} x {shape[2]} "
                "(export again with another image size)"
            )
        if batch is not None and shape[0] != batch:
            raise ValueError(f"images: this export takes a batch of {batch}, got {shape[0]}")
        dtype = jnp.result_type(images)
        if dtype == jnp.uint8:
            images = jnp.asarray(images, jnp.float32) / 255.0
        elif jnp.issubdtype(dtype, jnp.floating):
            images = jnp.asarray(images, jnp.float32)
        else:
            raise ValueError(f"images: expected uint8 or float dtype, got {dtype}")
        K = jnp.asarray(K, jnp.float32)
        if K.shape == (3, 3):
            K = jnp.broadcast_to(K, (shape[0], 3, 3))
        if K.shape != (shape[0], 3, 3):
            raise ValueError(f"K: expected (3, 3) or ({shape[0]}, 3, 3) intrinsics, got {K.shape}")
        return images, K


def load(path: str | Path) -> ExportedEstimator:
    """Load a file of `save` / the CLI. "ppn" needs jax only; "full" first registers warp's FFI
    targets and launch descriptors (module docstring), which needs warp-lang and `renderers`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such export file")
    return loads(path.read_bytes(), str(path))


def loads(data: bytes, where: str = "data") -> ExportedEstimator:
    """`load` of the bytes of a file."""
    header, blob = from_bytes(data, where)
    if header["part"] == "full":
        register_warp_targets(header.get("warp_targets") or {}, where)
    try:
        exported = jax.export.deserialize(bytearray(blob))
    except ImportError as e:
        raise ImportError(f"{e} (pip install flatbuffers)") from e
    except Exception as e:  # flatbuffers raise assorted errors on truncated data
        raise ValueError(f"{where}: corrupt serialised module ({type(e).__name__}: {e})") from None
    return ExportedEstimator(exported, header)


def register_warp_targets(targets: dict[str, Any], where: str = "export") -> None:
    """Build the renderer's warp kernels named in a "full" header (registering their FFI
    targets under the names the module calls) and put back its launch descriptors.

    Raises RuntimeError naming what is missing: warp or `renderers` not importable, warp
    internals of another version, a target built under another name, or a launch id of this
    process that holds another descriptor.
    """
    try:
        from warp._src.jax.ffi import FfiLaunchDesc

        from renderers import interop
    except ImportError as e:
        raise RuntimeError(
            f"{where}: a 'full' export calls the warp renderer; loading it needs warp-lang and "
            f"the jaxpose `renderers` package importable ({e})"
        ) from e
    for target, spec in targets.items():
        kernel = interop._ffi(spec["kernel"], spec["num_outputs"], tuple(spec["in_out"]))
        if not hasattr(kernel, "launch_descriptors") or kernel.name != target:
            raise RuntimeError(
                f"{where}: warp built kernel {spec['kernel']!r} as FFI target "
                f"{getattr(kernel, 'name', '?')!r}, the export calls {target!r} (another "
                "warp-lang version, or the kernel wrapped otherwise in this process)"
            )
        for lid, desc in spec["launches"].items():
            static = {a.name: a.type(desc["static"][a.name]) for a in kernel.input_args
                      if not a.is_array}  # fmt: skip
            dims = None if desc["launch_dims"] is None else tuple(desc["launch_dims"])
            old = kernel.launch_descriptors.get(int(lid))
            if old is not None and (
                {n: v.value for n, v in old.static_inputs.items()} != desc["static"]
                or (None if old.launch_dims is None else tuple(old.launch_dims)) != dims
            ):
                raise RuntimeError(
                    f"{where}: warp launch id {lid} of {target} is taken in this process by "
                    "another call (another export loaded here?)"
                )
            kernel.launch_descriptors[int(lid)] = FfiLaunchDesc(static, dims)


# ----------------------------------------------------------------------------- CLI


def _parse(argv: Sequence[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.export",
        description="Export a trained run's estimator with jax.export (StableHLO) to a file "
        "that jaxpose.export.load calls without the training code.",
    )
    p.add_argument("--checkpoint", required=True, help="run folder of jaxpose.train")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    p.add_argument("--out", required=True, help="file to write")
    p.add_argument("--part", choices=PARTS, default="ppn", help="ppn (default) or full")
    p.add_argument(
        "--batch", type=int, default=None, help="images per call (ppn: any by default; full: 1)"
    )
    p.add_argument("--height", type=int, default=None, help="image height (default: config's)")
    p.add_argument("--width", type=int, default=None, help="image width (default: config's)")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations (full)")
    p.add_argument(
        "--platforms", default=None, help="comma-separated, e.g. cpu,cuda (default: this backend)"
    )
    args = p.parse_args(argv)
    if not Path(args.checkpoint).is_dir():
        p.error(f"--checkpoint: folder {args.checkpoint} does not exist")
    out = Path(args.out)
    if out.is_dir():
        p.error(f"--out: {out} is a folder; give a file name")
    if not out.parent.is_dir():
        p.error(f"--out: folder {out.parent} does not exist")
    if args.batch is not None and args.batch < 1:
        p.error(f"--batch must be >= 1, got {args.batch}")
    for name in ("height", "width"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.iterations is not None:
        if args.part != "full":
            p.error("--iterations: only with --part full (PPN has no refinement)")
        if args.iterations < 0:
            p.error(f"--iterations must be >= 0, got {args.iterations}")
    if args.platforms is not None:
        names = [s.strip() for s in args.platforms.split(",") if s.strip()]
        bad = [s for s in names if s not in PLATFORMS]
        if bad or not names:
            p.error(f"--platforms: {args.platforms!r}: expected a comma-separated subset of "
                    f"{', '.join(PLATFORMS)}")  # fmt: skip
        args.platforms = tuple(names)
    return p, args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The CLI; returns the header written, with the export time and file size."""
    parser, args = _parse(argv)
    from jaxpose.checkpoints import load_trained
    from jaxpose.pipeline import PoseModel

    try:
        cfg, variables, objects, _, step = load_trained(args.checkpoint, args.step)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        parser.error(f"--checkpoint: {e}")
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    image_hw = (args.height or cfg.data.image_height, args.width or cfg.data.image_width)
    t0 = time.perf_counter()
    if args.part == "ppn":
        exported, header = export_ppn(model, variables, objects, image_hw, args.batch,
                                      args.platforms)  # fmt: skip
    else:
        exported, header = export_full(model, variables, objects, image_hw, args.batch or 1,
                                       args.iterations, args.platforms)  # fmt: skip
    header["checkpoint_step"] = step
    size = save(args.out, exported, header)
    seconds = time.perf_counter() - t0
    b = "any" if header["batch"] is None else header["batch"]
    print(f"wrote {args.out}: {args.part}, {size / 1e6:.2f} MB, batch {b}, "
          f"{image_hw[0]} x {image_hw[1]} images, platforms {','.join(header['platforms'])}, "
          f"step {step}, exported in {seconds:.1f} s")  # fmt: skip
    return {**header, "export_s": seconds, "size_bytes": size}


def cli() -> None:
    """The `jaxpose-export` console script: `main` without its return value, which the
    script's wrapper would hand to sys.exit (printed, exit status 1)."""
    main()


if __name__ == "__main__":
    main()
