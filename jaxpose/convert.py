"""Import pretrained weights into jaxpose's Flax variable trees; save them as orbax checkpoints.

Sources (pretrained weights cannot be downloaded here; users bring their own files):
- torchvision ResNet18 state dict (`resnet18-*.pth`) -> `ResNet18Embedding` (its `encoder`;
  the decoder keeps its random init) or a bare `ResNet18Encoder`. `fc.*` is ignored.
- FlowNetPytorch checkpoints (`flownets_*.pth.tar`: a dict with `state_dict`, `div_flow`, ...;
  FlowNetS or FlowNetSBN) -> `FlowNetS(batch_norm=...)`.
- darknet `.weights` (full `yolov2.weights`, or the `darknet19_448.conv.23` prefix) ->
  `Darknet19Backbone` or the `backbone` of a `PPN`. The detection conv (layer 30) of a full
  YOLOv2 file is skipped. Layer 29 of C-trained weights expects `reorg="darknet"`.

Torch files are read only with `torch.load(..., weights_only=True)` (no arbitrary unpickling);
torch is imported lazily and only needed for `.pth` files. Every mismatch (missing key,
unexpected key, wrong shape) is collected and raised together in one `ConversionError`.

Output (`python -m jaxpose.convert KIND INPUT OUTPUT_DIR`): `OUTPUT_DIR/variables` is an orbax
checkpoint of the module's variables {"params": ..., "batch_stats": ...}; `OUTPUT_DIR/
convert_info.json` records the source, the module fields and where the variables go in the
trainer's tree (`target`, e.g. ["marn", "embedding"]: see `graft`).
"""

from __future__ import annotations

import argparse
import json
import re
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from jaxpose.models import darknet as darknet_lib

Variables = dict[str, Any]
Path_ = tuple[str, ...]
_SKIP = ("<skip>",)

# Where each kind's variables sit in the trainer's {"ppn": vars, "marn": vars} tree.
TARGETS: dict[str, tuple[str, str]] = {
    "resnet18": ("marn", "embedding"),
    "flownets": ("marn", "flownet"),
    "darknet": ("ppn", "backbone"),
}


class ConversionError(ValueError):
    """A pretrained file does not match the target module; the message lists every problem."""


# ----------------------------------------------------------------------------- generic merge


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(x.shape)


def _merge(
    template: Mapping[str, Any],
    updates: dict[Path_, np.ndarray],
    prefix: Path_,
    source: str,
    unexpected: list[str] | None = None,
    required: Callable[[Path_], bool] | None = None,
) -> Variables:
    """Replace template leaves at (collection, *prefix, *path) by `updates`, checking shapes.

    Every template leaf under `prefix` for which `required` holds (default: all) must be
    supplied. Raises ConversionError listing missing, unexpected and mis-shaped keys.
    """
    flat = traverse_util.flatten_dict(dict(template))
    full = {(p[0], *prefix, *p[1:]): v for p, v in updates.items()}
    errors = []
    bad_keys = [f"  {k}" for k in unexpected or []]
    bad_keys += ["  " + "/".join(p) for p in full if p not in flat]
    if bad_keys:
        errors.append("keys in the file with no place in the module:\n" + "\n".join(bad_keys))
    n = len(prefix)
    missing = [
        p
        for p in flat
        if p[1 : 1 + n] == prefix and p not in full and (required is None or required(p[1 + n :]))
    ]
    if missing:
        errors.append(
            "module variables the file does not provide:\n"
            + "\n".join("  " + "/".join(p) for p in missing)
        )
    shapes = [
        f"  {'/'.join(p)}: file {_shape(v)}, module {_shape(flat[p])}"
        for p, v in full.items()
        if p in flat and _shape(v) != _shape(flat[p])
    ]
    if shapes:
        errors.append("shape mismatches (wrong width or variant?):\n" + "\n".join(shapes))
    if errors and any(
        seg.startswith("gn") or seg.endswith("_gn") for p in flat for seg in p[1 + n :]
    ):
        errors.append(
            "the module normalises with GroupNorm (model.ppn_norm / model.marn_norm = "
            "'group'), pretrained files hold batch norms: import them into 'batch'"
        )
    if errors:
        raise ConversionError(f"{source}: cannot convert:\n" + "\n".join(errors))
    for p, v in full.items():
        flat[p] = jnp.asarray(v, dtype=flat[p].dtype)
    return traverse_util.unflatten_dict(flat)


def _auto_prefix(template: Mapping[str, Any], child: str) -> Path_:
    """(child,) when the template is the wrapping module (e.g. PPN around `backbone`)."""
    return (child,) if child in template.get("params", {}) else ()


# ----------------------------------------------------------------------------- torch files


def load_torch_checkpoint(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a `.pth` / `.pth.tar` with `torch.load(weights_only=True)`.

    Returns (state_dict as float numpy arrays, other top-level entries such as `div_flow`).
    Accepts a bare state dict or a dict with `state_dict`; strips a DataParallel `module.`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    try:
        import torch
    except ImportError as e:  # torch is an optional dependency
        raise ImportError(f"reading {path} needs PyTorch (pip install torch)") from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ConversionError(f"{path}: not a readable torch checkpoint ({e})") from e
    if not isinstance(obj, Mapping):
        raise ConversionError(f"{path}: expected a dict, got {type(obj).__name__}")
    meta: dict[str, Any] = {}
    if "state_dict" in obj:
        sd = obj["state_dict"]
        meta = {k: v for k, v in obj.items() if k != "state_dict" and _is_plain(v)}
    else:
        sd = obj
    out = {}
    for k, v in sd.items():
        if not hasattr(v, "detach"):
            raise ConversionError(f"{path}: state_dict entry {k!r} is not a tensor")
        out[k] = v.detach().cpu().numpy()
    if out and all(k.startswith("module.") for k in out):
        out = {k[len("module.") :]: v for k, v in out.items()}
    return out, meta


def _is_plain(v: Any) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def _torch_to_updates(
    state_dict: Mapping[str, np.ndarray], module_map: Callable[[str], Path_ | None]
) -> tuple[dict[Path_, np.ndarray], list[str]]:
    """torch keys -> {(collection, *module path, leaf): array}; returns (updates, unmapped).

    Conv / ConvTranspose weights both go through transpose(2, 3, 1, 0): OIHW -> HWIO, and
    (in, out, kh, kw) -> (kh, kw, out, in), which is Flax's `transpose_kernel=True` layout.
    """
    bn_modules = {k.rsplit(".", 1)[0] for k in state_dict if k.endswith(".running_mean")}
    bn_leaves = {
        "weight": ("params", "scale"),
        "bias": ("params", "bias"),
        "running_mean": ("batch_stats", "mean"),
        "running_var": ("batch_stats", "var"),
    }
    updates: dict[Path_, np.ndarray] = {}
    unmapped = []
    for key, value in state_dict.items():
        module, leaf = key.rsplit(".", 1) if "." in key else ("", key)
        path = module_map(module)
        if path == _SKIP or leaf == "num_batches_tracked":
            continue
        arr = np.asarray(value, np.float32)
        if path is None:
            unmapped.append(key)
        elif module in bn_modules and leaf in bn_leaves:
            coll, name = bn_leaves[leaf]
            updates[(coll, *path, name)] = arr
        elif leaf == "weight" and arr.ndim == 4:
            updates[("params", *path, "kernel")] = arr.transpose(2, 3, 1, 0)
        elif leaf == "weight" and arr.ndim == 2:
            updates[("params", *path, "kernel")] = arr.T
        elif leaf == "bias":
            updates[("params", *path, "bias")] = arr
        else:
            unmapped.append(key)
    return updates, unmapped


def _resnet_module_map(module: str) -> Path_ | None:
    if module in ("conv1", "bn1"):
        return (module,)
    if module == "fc":
        return _SKIP
    m = re.fullmatch(r"layer([1-4])\.([01])\.(conv1|bn1|conv2|bn2)", module)
    if m:
        return (f"layer{m[1]}_{m[2]}", m[3])
    m = re.fullmatch(r"layer([1-4])\.([01])\.downsample\.([01])", module)
    if m:
        return (f"layer{m[1]}_{m[2]}", "downsample_conv" if m[3] == "0" else "downsample_bn")
    return None


def _flownet_module_map(module: str) -> Path_ | None:
    m = re.fullmatch(r"(conv[1-6](?:_1)?)\.([01])", module)
    if m:
        return (m[1],) if m[2] == "0" else (f"{m[1]}_bn",)
    m = re.fullmatch(r"(deconv[2-5])\.0", module)
    if m:
        return (m[1],)
    if re.fullmatch(r"predict_flow[2-6]|upsampled_flow[3-6]_to_[2-5]", module):
        return (module,)
    return None


def resnet18_variables(
    state_dict: Mapping[str, np.ndarray], template: Mapping[str, Any], source: str = "state_dict"
) -> Variables:
    """torchvision ResNet18 state dict -> variables of `ResNet18Embedding` or `ResNet18Encoder`.

    template: the module's variables (arrays or ShapeDtypeStructs); leaves outside the
    encoder (the embedding decoder) are returned unchanged.
    """
    updates, unmapped = _torch_to_updates(state_dict, _resnet_module_map)
    return _merge(template, updates, _auto_prefix(template, "encoder"), source, unmapped)


def state_dict_has_batch_norm(state_dict: Mapping[str, np.ndarray]) -> bool:
    """True for a FlowNetSBN checkpoint (`conv1.1.running_mean` present)."""
    return any(k.endswith(".running_mean") for k in state_dict)


def flownets_variables(
    state_dict: Mapping[str, np.ndarray], template: Mapping[str, Any], source: str = "state_dict"
) -> Variables:
    """FlowNetPytorch FlowNetS / FlowNetSBN state dict -> `FlowNetS` variables (all of them)."""
    file_bn = state_dict_has_batch_norm(state_dict)
    module_bn = "batch_stats" in template
    if file_bn != module_bn:
        raise ConversionError(
            f"{source}: the file is FlowNetS{'BN' if file_bn else ''} (batch norm "
            f"{'present' if file_bn else 'absent'}) but the module has batch_norm={module_bn}; "
            f"build FlowNetS(batch_norm={file_bn})"
        )
    updates, unmapped = _torch_to_updates(state_dict, _flownet_module_map)
    return _merge(template, updates, (), source, unmapped)


# ----------------------------------------------------------------------------- darknet


def read_darknet_weights(path: str | Path) -> tuple[dict[str, int], np.ndarray]:
    """darknet `.weights`: header (major, minor, revision, seen) and the float32 payload.

    `seen` is int64 when major * 10 + minor >= 2 (and both < 1000), int32 otherwise
    (darknet src/parser.c `load_weights_upto`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"darknet weights file not found: {path}")
    data = path.read_bytes()
    if len(data) < 16:
        raise ConversionError(f"{path}: {len(data)} bytes is too short for a darknet header")
    major, minor, revision = struct.unpack("<iii", data[:12])
    wide = major * 10 + minor >= 2 and major < 1000 and minor < 1000
    (seen,) = struct.unpack("<q" if wide else "<i", data[12 : 20 if wide else 16])
    body = data[20 if wide else 16 :]
    if len(body) % 4:
        raise ConversionError(f"{path}: payload of {len(body)} bytes is not float32 aligned")
    header = {"major": major, "minor": minor, "revision": revision, "seen": seen}
    return header, np.frombuffer(body, "<f4").astype(np.float32)


def darknet_variables(
    path: str | Path, template: Mapping[str, Any]
) -> tuple[Variables, dict[str, Any]]:
    """darknet `.weights` -> `Darknet19Backbone` (or PPN) variables, plus an info dict.

    Conv layers are read in file order (darknet indices `conv_layer_indices()`), each as
    beta, gamma, running mean, running var, OIHW weights. Accepted payload sizes: layers 0-22
    (`darknet19_448.conv.23`; the rest keep the template's values), layers 0-29, or 0-29 plus
    YOLOv2's detection conv (bias + 1x1 weights, skipped).
    """
    header, floats = read_darknet_weights(path)
    prefix = _auto_prefix(template, "backbone")
    flat = traverse_util.flatten_dict(dict(template))
    indices = darknet_lib.conv_layer_indices()
    shapes = []
    for i in indices:
        key = ("params", *prefix, f"conv{i}", "kernel")
        if key not in flat:
            raise ConversionError(f"{path}: template has no {'/'.join(key)}; not a darknet tree")
        shapes.append(_shape(flat[key]))  # (k, k, cin, cout)
    sizes = [4 * s[3] + int(np.prod(s)) for s in shapes]
    ends = np.cumsum(sizes)
    n19 = sum(1 for _, kind, _, _ in darknet_lib.DARKNET19_LAYERS if kind == "conv")
    total, out_ch = floats.size, shapes[-1][3]
    extra = total - int(ends[-1])
    info: dict[str, Any] = {"header": header, "source": str(path), "output_filters_skipped": 0}
    if total == ends[n19 - 1]:
        n_conv = n19
    elif extra == 0:
        n_conv = len(indices)
    elif extra > 0 and extra % (out_ch + 1) == 0:
        n_conv = len(indices)
        info["output_filters_skipped"] = extra // (out_ch + 1)
    else:
        raise ConversionError(
            f"{path}: {total} floats after the header match no layout of this module "
            f"(width from the template): layers 0-22 need {int(ends[n19 - 1])}, layers 0-29 "
            f"need {int(ends[-1])}, plus k * ({out_ch} + 1) for a YOLOv2 output conv of k "
            "filters. Wrong width, or not a YOLOv2 / darknet19 file?"
        )
    updates: dict[Path_, np.ndarray] = {}
    offset = 0

    def take(n: int) -> np.ndarray:
        nonlocal offset
        offset += n
        return floats[offset - n : offset]

    for i, (k, _, cin, cout) in zip(indices[:n_conv], shapes[:n_conv], strict=True):
        updates[("params", f"bn{i}", "bias")] = take(cout)
        updates[("params", f"bn{i}", "scale")] = take(cout)
        updates[("batch_stats", f"bn{i}", "mean")] = take(cout)
        updates[("batch_stats", f"bn{i}", "var")] = take(cout)
        w = take(cout * cin * k * k).reshape(cout, cin, k, k)
        updates[("params", f"conv{i}", "kernel")] = w.transpose(2, 3, 1, 0)
    imported = {f"conv{i}" for i in indices[:n_conv]} | {f"bn{i}" for i in indices[:n_conv]}
    variables = _merge(template, updates, prefix, str(path), required=lambda p: p[0] in imported)
    info["layers_imported"] = list(indices[:n_conv])
    if n_conv == len(indices):
        info["note"] = "layer 29 was trained after darknet's reorg: use reorg='darknet'"
    return variables, info


# ----------------------------------------------------------------------------- checkpoints


def save_variables(directory: str | Path, variables: Variables, info: dict[str, Any]) -> Path:
    """Write `directory/variables` (orbax) and `directory/convert_info.json`; no pickle."""
    import orbax.checkpoint as ocp

    directory = Path(directory).absolute()
    if (directory / "variables").exists():
        raise FileExistsError(f"{directory / 'variables'} exists; choose another output folder")
    directory.mkdir(parents=True, exist_ok=True)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(directory / "variables", jax.tree.map(jnp.asarray, variables))
    ckptr.wait_until_finished()
    (directory / "convert_info.json").write_text(json.dumps(info, indent=2, default=str))
    return directory


def load_variables(directory: str | Path) -> tuple[Variables, dict[str, Any]]:
    """Read what `save_variables` wrote: (variables, info)."""
    import orbax.checkpoint as ocp

    directory = Path(directory).absolute()
    info_path = directory / "convert_info.json"
    if not info_path.is_file() or not (directory / "variables").is_dir():
        raise FileNotFoundError(
            f"{directory}: not a jaxpose.convert output (needs variables/ and convert_info.json)"
        )
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConversionError(f"{info_path}: not valid JSON ({e})") from None
    try:
        # onto this process's first device whatever the saving machine's were (a FlowNetS
        # pre-trained on a GPU, grafted on a CPU): orbax otherwise asks for the saved devices
        ckptr = ocp.StandardCheckpointer()
        stored = ckptr.metadata(directory / "variables").item_metadata
        here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        like = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here), stored)
        variables = ckptr.restore(directory / "variables", like)
    except Exception as e:  # orbax / tensorstore raise many types; name the folder
        cause = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        raise ConversionError(
            f"{directory / 'variables'}: cannot read the variables ({cause})"
        ) from e
    return variables, info


def graft(
    model_variables: Mapping[str, Any], converted: Mapping[str, Any], target: tuple[str, str]
) -> dict[str, Any]:
    """Put converted module variables into the trainer's {"ppn": vars, "marn": vars} tree.

    target = (net, submodule), e.g. ("marn", "embedding"): replaces
    model_variables[net][collection][submodule] for every collection of `converted`, after
    checking that the tree structure and every shape agree.
    """
    net, sub = target
    out = {k: dict(v) for k, v in model_variables.items()}
    if net not in out:
        raise ConversionError(f"model variables have no {net!r} (keys {sorted(out)})")
    for coll, tree in converted.items():
        old = out[net].get(coll, {}).get(sub)
        if old is None:
            raise ConversionError(f"model variables have no {net}/{coll}/{sub}")
        a = traverse_util.flatten_dict(dict(old))
        b = traverse_util.flatten_dict(dict(tree))
        bad = sorted(set(a) ^ set(b)) + [k for k in a if k in b and _shape(a[k]) != _shape(b[k])]
        if bad:
            raise ConversionError(
                f"{net}/{coll}/{sub} does not match the converted tree at: "
                + ", ".join("/".join(k) for k in bad)
            )
        out[net][coll] = {**out[net][coll], sub: tree}
    return out


# ----------------------------------------------------------------------------- CLI


def _module(kind: str, args: argparse.Namespace, batch_norm: bool = False):
    """(module, its fields for convert_info.json, example inputs for init)."""
    from jaxpose.models.darknet import Darknet19Backbone
    from jaxpose.models.flownet import FlowNetS
    from jaxpose.models.resnet import ResNet18Embedding

    x = jnp.zeros((1, 64, 64, 3), jnp.float32)
    if kind == "resnet18":
        fields = {"width": args.width, "d_em": args.d_em}
        return ResNet18Embedding(**fields), fields, (x,)
    if kind == "flownets":
        fields = {"width": args.width, "batch_norm": batch_norm}
        return FlowNetS(**fields), fields, (x, x)
    fields = {"width": args.width, "reorg": args.reorg}
    return Darknet19Backbone(**fields), fields, (x,)


def _convert_with_init(module, inputs, seed: int, convert: Callable[[Any], Any]):
    """Convert against an abstract template; initialise for real only if leaves are left over."""
    key = jax.random.key(seed)
    variables = convert(jax.eval_shape(module.init, key, *inputs))
    if any(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(variables)):
        variables = convert(jax.jit(module.init)(key, *inputs))
    return variables


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.convert",
        description="Convert pretrained ResNet18 / FlowNetS / darknet weights to an orbax "
        "checkpoint of jaxpose variables.",
    )
    p.add_argument("kind", choices=sorted(TARGETS), help="which network the file holds")
    p.add_argument("input", type=Path, help=".pth / .pth.tar (torch) or .weights (darknet)")
    p.add_argument("output", type=Path, help="output folder (variables/ + convert_info.json)")
    p.add_argument("--width", type=float, default=1.0, help="channel width of the module")
    p.add_argument("--d-em", type=int, default=32, help="resnet18: embedding channels")
    p.add_argument(
        "--reorg", choices=darknet_lib.REORG_MODES, default="darknet",
        help="darknet: reorg permutation recorded for the module (C weights: darknet)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="init seed of non-imported variables")
    args = p.parse_args(argv)
    if (args.output / "variables").exists():  # before any work (tests/test_convert.py expects
        # this FileExistsError rather than the one-line SystemExit of the other errors)
        raise FileExistsError(f"{args.output / 'variables'} exists; choose another output folder")
    try:
        _run(args)
    except (FileNotFoundError, ConversionError, ImportError) as e:
        p.error(str(e))


def _run(args: argparse.Namespace) -> Path:
    """The CLI's work: read `args.input`, convert for `args.kind`, save to `args.output`."""
    info: dict[str, Any] = {"kind": args.kind, "source": str(args.input)}
    if args.kind == "darknet":
        module, fields, inputs = _module(args.kind, args)
        found: dict[str, Any] = {}

        def convert(template):
            variables, dinfo = darknet_variables(args.input, template)
            found.update(dinfo)
            return variables

        variables = _convert_with_init(module, inputs, args.seed, convert)
        info.update(found)
    else:
        sd, meta = load_torch_checkpoint(args.input)
        info["checkpoint_meta"] = meta
        module, fields, inputs = _module(args.kind, args, state_dict_has_batch_norm(sd))
        fn = resnet18_variables if args.kind == "resnet18" else flownets_variables
        variables = _convert_with_init(
            module, inputs, args.seed, lambda t: fn(sd, t, str(args.input))
        )
        if "div_flow" in meta:
            fields["div_flow"] = meta["div_flow"]
    info["module_fields"] = fields
    info["target"] = list(TARGETS[args.kind])
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables.get("params", {})))
    out = save_variables(args.output, dict(variables), info)
    print(f"{args.kind}: {n:,} parameters from {args.input} -> {out}/variables")
    print(f"module fields {fields}; graft into {'/'.join(TARGETS[args.kind])}")
    if "note" in info:
        print("note:", info["note"])
    return out


if __name__ == "__main__":
    main()
