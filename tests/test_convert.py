"""Importers: reference nets (torch, numpy darknet) with random weights, saved in the real file
formats, converted, and compared forward (max relative error < 1e-4, float32)."""

import ast
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from conftest import cli_error
from flax import traverse_util

from jaxpose import convert
from jaxpose.models.darknet import Darknet19Backbone
from jaxpose.models.flownet import FlowNetS
from jaxpose.models.resnet import (
    IMAGENET_MEAN_RGB,
    IMAGENET_STD_RGB,
    ResNet18Embedding,
    ResNet18Encoder,
)
from reference import pretrained as ref

REPO = Path(__file__).resolve().parent.parent
W = 1 / 16  # torch nets
W_DARKNET = 1 / 32


def _rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))


def _abstract(module, *inputs):
    return jax.eval_shape(module.init, jax.random.key(0), *inputs)


def _num_params(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def _resnet_torch(width, seed=0):
    torch.manual_seed(seed)
    net = ref.TorchResNet18(width)
    ref.randomize_batch_norm_(net, seed)
    return net.eval()


def _flownet_torch(width, batch_norm, seed=0):
    torch.manual_seed(seed)
    net = ref.TorchFlowNetS(width, batch_norm)
    ref.randomize_batch_norm_(net, seed)
    return net.eval()


def test_resnet18_import_matches_torch(tmp_path):
    net = _resnet_torch(W)
    path = tmp_path / "resnet18.pth"
    torch.save(net.state_dict(), path)  # torchvision releases are bare state dicts
    sd, _ = convert.load_torch_checkpoint(path)
    x = np.random.default_rng(0).random((2, 67, 75, 3), dtype=np.float32)
    variables = convert.resnet18_variables(sd, _abstract(ResNet18Embedding(W), jnp.asarray(x)))
    enc = {k: v["encoder"] for k, v in variables.items()}
    ours = jax.jit(ResNet18Encoder(W).apply)(enc, jnp.asarray(x))

    x_t = (x - np.asarray(IMAGENET_MEAN_RGB, np.float32)) / np.asarray(IMAGENET_STD_RGB, np.float32)
    with torch.no_grad():
        theirs = net.features(torch.from_numpy(x_t.transpose(0, 3, 1, 2).copy()))
    for name, t in theirs.items():
        t = t.numpy().transpose(0, 2, 3, 1)
        assert ours[name].shape == t.shape, name
        assert _rel_err(ours[name], t) < 1e-4, name
    # the embedding decoder is not in the file and stays as the template had it
    assert isinstance(variables["params"]["dec1"]["kernel"], jax.ShapeDtypeStruct)

    # old torchvision checkpoints lack num_batches_tracked
    old = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    again = convert.resnet18_variables(old, _abstract(ResNet18Encoder(W), jnp.asarray(x)))
    np.testing.assert_array_equal(
        again["params"]["conv1"]["kernel"], enc["params"]["conv1"]["kernel"]
    )


@pytest.mark.parametrize("batch_norm", [False, True])
def test_flownets_import_matches_torch(tmp_path, batch_norm):
    net = _flownet_torch(W, batch_norm)
    path = tmp_path / "flownets.pth.tar"
    # FlowNetPytorch's checkpoint layout
    ckpt = {"epoch": 3, "arch": "flownets" + "_bn" * batch_norm, "state_dict": net.state_dict()}
    torch.save({**ckpt, "best_EPE": 2.5, "div_flow": 20.0}, path)
    sd, meta = convert.load_torch_checkpoint(path)
    assert meta["div_flow"] == 20.0 and meta["arch"] == ckpt["arch"]

    rng = np.random.default_rng(1)
    x_r, x_im = (rng.random((2, 72, 88, 3), dtype=np.float32) for _ in range(2))
    module = FlowNetS(W, batch_norm=batch_norm)
    variables = convert.flownets_variables(sd, _abstract(module, x_r, x_im), str(path))
    ours = jax.jit(module.apply)(variables, x_r, x_im)
    theirs = ref.flownet_reference_flow(net, x_r, x_im)
    assert ours.shape == theirs.shape == (2, 72, 88, 2)
    assert _rel_err(ours, theirs) < 1e-4


def _darknet_setup(tmp_path, **write_kw):
    layers = ref.yolov2_layers(W_DARKNET)
    convs = ref.random_darknet_convs(layers, seed=3)
    path = tmp_path / "yolov2.weights"
    ref.write_darknet_weights(path, convs, **write_kw)
    return layers, convs, path


@pytest.mark.parametrize("reorg", ["darknet", "space_to_depth"])
def test_darknet_import_matches_numpy(tmp_path, reorg):
    rng = np.random.default_rng(2)
    # YOLOv2's layer 30 (125 filters for VOC, here 7) is in the file and must be skipped
    out = {"bias": rng.standard_normal(7), "weight": rng.standard_normal((7, 32, 1, 1))}
    layers, convs, path = _darknet_setup(tmp_path, extra=[out])
    x = rng.random((2, 96, 64, 3), dtype=np.float32)
    module = Darknet19Backbone(W_DARKNET, reorg=reorg)
    variables, info = convert.darknet_variables(path, _abstract(module, x))
    assert info["output_filters_skipped"] == 7 and len(info["layers_imported"]) == 22
    assert info["header"] == {"major": 0, "minor": 2, "revision": 0, "seen": 32013312}
    ours = jax.jit(module.apply)(variables, x)
    theirs = ref.numpy_darknet_forward(layers, convs, x, reorg=reorg)
    assert ours.shape == theirs.shape == (2, 3, 2, 32)
    assert _rel_err(ours, theirs) < 1e-4


def test_darknet_reorg_permutations_differ():
    x = np.arange(2 * 4 * 6 * 8, dtype=np.float64).reshape(2, 4, 6, 8)  # NCHW
    from jaxpose.models.darknet import darknet_reorg, space_to_depth

    ours = np.asarray(darknet_reorg(jnp.asarray(x.transpose(0, 2, 3, 1), jnp.float32)))
    np.testing.assert_array_equal(ours, ref.darknet_reorg_c(x).transpose(0, 2, 3, 1))
    plain = np.asarray(space_to_depth(jnp.asarray(x.transpose(0, 2, 3, 1), jnp.float32)))
    assert plain.shape == ours.shape and not np.array_equal(plain, ours)
    assert sorted(plain.ravel()) == sorted(ours.ravel())


def test_darknet19_conv23_prefix(tmp_path):
    # darknet19_448.conv.23: layers 0-22 only (18 convs); old header with int32 `seen`
    layers = ref.yolov2_layers(W_DARKNET)
    convs = ref.random_darknet_convs(layers, seed=4)
    path = tmp_path / "darknet19_448.conv.23"
    ref.write_darknet_weights(path, convs[:18], major=0, minor=1, seen=1234)
    x = jnp.zeros((1, 64, 64, 3))
    from jaxpose.models.ppn import PPN

    template = _abstract(PPN(2, W_DARKNET), x)  # also accepts the PPN around the backbone
    variables, info = convert.darknet_variables(path, template)
    assert info["header"]["seen"] == 1234 and info["layers_imported"][-1] == 22
    bb = variables["params"]["backbone"]
    np.testing.assert_array_equal(bb["conv22"]["kernel"], convs[17]["weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(bb["bn0"]["scale"], convs[0]["gamma"])
    np.testing.assert_array_equal(
        variables["batch_stats"]["backbone"]["bn5"]["var"], convs[3]["var"]
    )
    for untouched in ("conv23", "conv29"):
        assert isinstance(bb[untouched]["kernel"], jax.ShapeDtypeStruct)
    assert isinstance(variables["params"]["block_a"]["out"]["kernel"], jax.ShapeDtypeStruct)


def test_errors_list_offending_keys(tmp_path):
    sd = {k: v.numpy() for k, v in _resnet_torch(W).state_dict().items()}
    template = _abstract(ResNet18Encoder(2 * W), jnp.zeros((1, 64, 64, 3)))
    with pytest.raises(convert.ConversionError, match=r"shape(.|\n)*layer1_0/conv1/kernel"):
        convert.resnet18_variables(sd, template)
    template = _abstract(ResNet18Encoder(W), jnp.zeros((1, 64, 64, 3)))
    broken = {**sd, "layer5.0.conv1.weight": sd["conv1.weight"]}
    del broken["layer4.1.bn2.running_var"]
    with pytest.raises(convert.ConversionError) as e:
        convert.resnet18_variables(broken, template, "my.pth")
    msg = str(e.value)
    assert "my.pth" in msg and "layer5.0.conv1.weight" in msg
    assert "batch_stats/layer4_1/bn2/var" in msg

    flow_sd = {k: v.numpy() for k, v in ref.TorchFlowNetS(W, True).state_dict().items()}
    x = jnp.zeros((1, 64, 64, 3))
    with pytest.raises(convert.ConversionError, match="batch_norm=True"):
        convert.flownets_variables(flow_sd, _abstract(FlowNetS(W), x, x))

    _, _, path = _darknet_setup(tmp_path)
    with open(path, "ab") as f:
        f.write(b"\0" * 12)
    with pytest.raises(convert.ConversionError, match="match no layout"):
        convert.darknet_variables(path, _abstract(Darknet19Backbone(W_DARKNET), x))
    # a GroupNorm module has no place for a file's batch norms, and the error says why
    gn = _abstract(ResNet18Encoder(W, norm="group"), jnp.zeros((1, 64, 64, 3)))
    with pytest.raises(convert.ConversionError, match=r"bn1(.|\n)*gn1(.|\n)*GroupNorm"):
        convert.resnet18_variables(sd, gn)
    _, _, path = _darknet_setup(tmp_path)
    with pytest.raises(convert.ConversionError, match="GroupNorm"):
        convert.darknet_variables(path, _abstract(Darknet19Backbone(W_DARKNET, norm="group"), x))
    with pytest.raises(FileNotFoundError, match="nothere.pth"):
        convert.load_torch_checkpoint(tmp_path / "nothere.pth")


def test_full_size_keys_and_shapes():
    """Default-width nets: every key maps and every shape agrees (no forward pass)."""
    x = jnp.zeros((1, 64, 64, 3))
    sd = {k: v.numpy() for k, v in ref.TorchResNet18().state_dict().items()}
    variables = convert.resnet18_variables(sd, _abstract(ResNet18Embedding(), x))
    assert _num_params(variables["params"]["encoder"]) == 11_176_512
    for batch_norm in (False, True):
        sd = {k: v.numpy() for k, v in ref.TorchFlowNetS(1.0, batch_norm).state_dict().items()}
        assert len([k for k in sd if "bn" not in k and not k.endswith(".1.weight")]) >= 33
        variables = convert.flownets_variables(sd, _abstract(FlowNetS(batch_norm=batch_norm), x, x))
        leaves = jax.tree.leaves(variables)
        assert not any(isinstance(v, jax.ShapeDtypeStruct) for v in leaves)
        if not batch_norm:
            assert len(leaves) == 33 and _num_params(variables["params"]) == 38_675_536
    # darknet: the module's conv shapes are yolov2.cfg's (the file layout is tested above)
    flat = traverse_util.flatten_dict(_abstract(Darknet19Backbone(), x)["params"])
    from jaxpose.models.darknet import conv_layer_indices

    for i, (n, c, k) in zip(
        conv_layer_indices(), ref.darknet_conv_shapes(ref.yolov2_layers(1.0)), strict=True
    ):
        assert flat[(f"conv{i}", "kernel")].shape == (k, k, c, n)


def test_cli_writes_orbax_checkpoint(tmp_path):
    net = _flownet_torch(W, batch_norm=True, seed=5)
    path = tmp_path / "flownets_bn.pth.tar"
    torch.save({"state_dict": net.state_dict(), "div_flow": 20.0, "arch": "flownets_bn"}, path)
    out = tmp_path / "converted"
    convert.main(["flownets", str(path), str(out), "--width", str(W)])
    variables, info = convert.load_variables(out)
    assert info["target"] == ["marn", "flownet"]
    assert info["module_fields"] == {"width": W, "batch_norm": True, "div_flow": 20.0}
    assert json.loads((out / "convert_info.json").read_text())["kind"] == "flownets"
    np.testing.assert_allclose(
        variables["params"]["conv1"]["kernel"],
        net.state_dict()["conv1.0.weight"].numpy().transpose(2, 3, 1, 0),
    )
    np.testing.assert_allclose(
        variables["batch_stats"]["conv6_1_bn"]["var"],
        net.state_dict()["conv6_1.1.running_var"].numpy(),
    )
    with pytest.raises(FileExistsError):
        convert.main(["flownets", str(path), str(out), "--width", str(W)])
    # graft into a trainer-style tree
    model = {"ppn": {"params": {}}, "marn": {"params": {"flownet": variables["params"], "x": 1}}}
    model["marn"]["batch_stats"] = {"flownet": variables["batch_stats"]}
    grafted = convert.graft(model, variables, ("marn", "flownet"))
    assert grafted["marn"]["params"]["x"] == 1
    with pytest.raises(convert.ConversionError, match="marn/(params|batch_stats)/embedding"):
        convert.graft(model, variables, ("marn", "embedding"))


# ----------------------------------------------------------------------------- bad input


def test_convert_cli_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "short.weights").write_bytes(b"abc")
    rng = np.random.default_rng(0)
    header = np.array([0, 2, 0], "<i4").tobytes() + np.zeros(1, "<i8").tobytes()
    (tmp_path / "odd.weights").write_bytes(header + rng.random(100).astype("<f4").tobytes())
    (tmp_path / "taken" / "variables").mkdir(parents=True)
    for argv, needle in [
        (["resnet18", "nothere.pth", "o1"], "checkpoint file not found: nothere.pth"),
        (["darknet", "nothere.weights", "o2"], "darknet weights file not found: nothere.weights"),
        (["darknet", str(tmp_path / "short.weights"), "o3"], "short.weights: 3 bytes is too short"),
        (["darknet", str(tmp_path / "odd.weights"), "o4", "--width", "0.0625"],
         "odd.weights: 100 floats after the header match no layout"),
    ]:  # fmt: skip
        err = cli_error(capsys, convert.main, argv)
        assert needle in err.splitlines()[0], err
    assert not any((tmp_path / o).exists() for o in ("o1", "o2", "o3", "o4"))
    with pytest.raises(FileExistsError, match="taken/variables exists"):  # checked first
        convert.main(["darknet", "x.weights", str(tmp_path / "taken")])


class _Sentinel:
    """Unpickling this creates a file: proof of code execution."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("payload", ["code", "not-a-tensor", "garbage"])
def test_torch_import_rejects_unsafe_or_broken_files(tmp_path, payload):
    torch = pytest.importorskip("torch")
    path = tmp_path / f"{payload}.pth"
    sentinel = tmp_path / "pwned"
    if payload == "code":
        torch.save({"conv1.weight": torch.zeros(1), "x": _Sentinel(sentinel)}, path)
        match = "not a readable torch checkpoint"
    elif payload == "not-a-tensor":
        torch.save({"conv1.weight": 3}, path)
        match = "state_dict entry 'conv1.weight' is not a tensor"
    else:
        path.write_bytes(b"PK\x03\x04 garbage")
        match = "not a readable torch checkpoint"
    with pytest.raises(convert.ConversionError, match=f"{payload}.pth: {match}"):
        convert.load_torch_checkpoint(path)
    assert not sentinel.exists()  # weights_only: nothing was executed


def test_convert_output_folder_errors(tmp_path):
    out = tmp_path / "conv"
    convert.save_variables(out, {"params": {"w": jnp.arange(3.0)}}, {"target": ["marn", "x"]})
    with pytest.raises(FileExistsError, match="conv/variables exists"):
        convert.save_variables(out, {"params": {"w": jnp.arange(3.0)}}, {})
    with pytest.raises(FileNotFoundError, match="nothere: not a jaxpose.convert output"):
        convert.load_variables(tmp_path / "nothere")
    broken = Path(shutil.copytree(out, tmp_path / "broken"))
    (broken / "variables" / "_METADATA").write_text("{garbage")
    with pytest.raises(convert.ConversionError, match="broken/variables: cannot read the variab"):
        convert.load_variables(broken)
    (out / "convert_info.json").write_text("{oops")
    with pytest.raises(convert.ConversionError, match="conv/convert_info.json: not valid JSON"):
        convert.load_variables(out)


def save_on_second_device(out: str) -> dict:
    """Run in a 2-device process: variables placed on the second device, saved to `out`."""
    import jax as jax_

    w = jax_.device_put(jnp.arange(6.0).reshape(2, 3), jax_.devices()[1])
    convert.save_variables(out, {"params": {"w": w}}, {"target": ["marn", "flownet"]})
    return {"devices": [str(d) for d in w.devices()]}


def test_load_variables_from_another_machines_devices(tmp_path):
    """A folder saved where the arrays lived on a device this process lacks (a GPU-trained
    FlowNetS read on a CPU; here the second of two CPU devices) loads onto this one."""
    from conftest import run_on_two_devices

    out = tmp_path / "elsewhere"
    saved = run_on_two_devices("test_convert", "save_on_second_device", str(out))
    assert saved["devices"] != [str(jax.devices()[0])]
    variables, info = convert.load_variables(out)
    np.testing.assert_array_equal(
        np.asarray(variables["params"]["w"]), np.arange(6.0).reshape(2, 3)
    )
    assert info["target"] == ["marn", "flownet"]


def test_graft_lists_the_mismatching_keys():
    model = {"marn": {"params": {"embedding": {"conv": {"kernel": jnp.zeros((3, 3, 3, 8))}}}}}
    wrong = {"params": {"conv": {"kernel": jnp.zeros((3, 3, 3, 16))}, "extra": {"b": jnp.zeros(2)}}}
    with pytest.raises(convert.ConversionError, match="embedding does not .* at: extra/b, conv/k"):
        convert.graft(model, wrong, ("marn", "embedding"))


# ----------------------------------------------------------------------------- security


SOURCE_DIRS = ("jaxpose", "renderers", "bench", "reference")


_PICKLERS = {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib", "shelve"}


def _constant(call: ast.Call, name: str):
    """The value of keyword `name` if it is a literal, else the string "<expr>" (None if absent)."""
    for k in call.keywords:
        if k.arg == name:
            return k.value.value if isinstance(k.value, ast.Constant) else "<expr>"
    return None


def unsafe_deserialisation(source: str, name: str = "<src>") -> list[str]:
    """Imports of pickle-like modules (and of `torch.load` by name), `torch.load` without a
    literal `weights_only=True`, `np.load(..., allow_pickle=...)` other than False, and
    `read_pickle` calls, in Python source."""
    found = []
    for node in ast.walk(ast.parse(source, name)):
        where = f"{name}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names
                      if a.name.split(".")[0] in _PICKLERS]  # fmt: skip
        elif isinstance(node, ast.ImportFrom):
            module = (node.module or "").split(".")[0]
            torch_load = module == "torch" and any(a.name == "load" for a in node.names)
            if module in _PICKLERS or torch_load:
                found.append(f"{where} from {node.module} import ...")
        elif isinstance(node, ast.Call):
            func = ast.unparse(node.func)
            head, last = func.split(".")[0], func.split(".")[-1]
            if last == "load" and "torch" in func and _constant(node, "weights_only") is not True:
                found.append(f"{where} {func}(...) without weights_only=True")
            if last == "load" and head in ("np", "numpy"):
                if _constant(node, "allow_pickle") not in (None, False):
                    found.append(f"{where} {func}(..., allow_pickle=...)")
            if last == "read_pickle":
                found.append(f"{where} {func}(...)")
    return found


@pytest.mark.parametrize(
    "snippet, flagged",
    [
        ("import pickle", True),
        ("import dill as d", True),
        ("from pickle import loads", True),
        ("from torch import load", True),
        ("torch.load(f)", True),
        ("torch.load(f, weights_only=False)", True),
        ("torch.load(f, map_location='cpu', weights_only=True)", False),
        ("np.load(f, allow_pickle=True)", True),
        ("np.load(f)", False),
        ("pd.read_pickle(f)", True),
        ("x = 'pickle is only mentioned here'", False),
    ],
)
def test_unsafe_deserialisation_scanner(snippet, flagged):
    assert bool(unsafe_deserialisation(snippet)) == flagged


def test_sources_do_not_unpickle():
    files = sorted(p for d in SOURCE_DIRS for p in (REPO / d).rglob("*.py"))
    assert len(files) > 30
    found = [f for p in files
             for f in unsafe_deserialisation(p.read_text(), str(p.relative_to(REPO)))]  # fmt: skip
    assert not found, "\n".join(found)
    uses = [p for p in files if "torch.load(" in p.read_text()]
    assert REPO / "jaxpose" / "convert.py" in uses  # the scan does see the one torch reader
