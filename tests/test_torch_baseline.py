"""The PyTorch baseline (reference/pose_model.py) is the architecture of jaxpose's Flax nets.

Tiny widths and inputs: every parameter and batch statistic of the torch build has the name
and shape of the Flax one (so parameter counts and FLOPs agree), the outputs agree on copied
weights, the pipeline runs with the right shapes eager (float32, bfloat16 autocast) and under
torch.compile's tracer without graph breaks, and the benchmark CLI writes its JSON and ratios.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flax import traverse_util  # noqa: E402

from jaxpose.data import bop  # noqa: E402
from jaxpose.models.flownet import FlowNetS  # noqa: E402
from jaxpose.models.marn import MARN  # noqa: E402
from jaxpose.models.ppn import PPN  # noqa: E402
from jaxpose.models.resnet import ResNet18Embedding  # noqa: E402
from reference import pose_model as tr  # noqa: E402
from reference.pretrained import randomize_batch_norm_  # noqa: E402

W = 0.125  # tiny nets
CROP = 64  # MARN needs multiples of 64
PPN_IN = 64
NUM_CLASSES = 3


def _flax_shapes(module, *inputs) -> dict[tuple[str, ...], tuple[int, ...]]:
    variables = jax.eval_shape(lambda *x: module.init(jax.random.key(0), *x), *inputs)
    return {k: tuple(v.shape) for k, v in traverse_util.flatten_dict(dict(variables)).items()}


def _nets():
    x_ppn = jax.ShapeDtypeStruct((1, PPN_IN, PPN_IN, 3), jnp.float32)
    x_crop = jax.ShapeDtypeStruct((1, CROP, CROP, 3), jnp.float32)
    return {
        "ppn": (PPN(NUM_CLASSES, width=W), (x_ppn,), lambda: tr.TorchPPN(NUM_CLASSES, W)),
        "embedding": (ResNet18Embedding(width=W), (x_crop,), lambda: tr.TorchResNet18Embedding(W)),
        "flownet": (FlowNetS(width=W), (x_crop, x_crop), lambda: tr.TorchFlowNet(W)),
        "marn": (MARN(width=W), (x_crop, x_crop), lambda: tr.TorchMARN(W, crop_hw=(CROP, CROP))),
    }


@pytest.mark.parametrize("net", ["ppn", "embedding", "flownet", "marn"])
def test_parameters_match_flax(net):
    flax_module, inputs, make_torch = _nets()[net]
    want = _flax_shapes(flax_module, *inputs)
    torch_module = make_torch()
    got = {k: v.shape for k, v in tr.flax_layout(torch_module).items()}
    assert sorted(got) == sorted(want)  # same names, so the same layers
    assert {k: got[k] for k in want} == want
    n_flax = sum(int(np.prod(s)) for k, s in want.items() if k[0] == "params")
    n_torch = sum(p.numel() for p in torch_module.parameters())
    assert n_torch == n_flax > 0


def test_default_width_parameter_counts():
    """At the paper's width, with the pipeline's defaults (8 classes, 256 crops)."""
    x416 = jax.ShapeDtypeStruct((1, 416, 416, 3), jnp.float32)
    x256 = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
    model = tr.TorchPoseModel(num_classes=8)
    for flax_module, inputs, torch_module in (
        (PPN(8), (x416,), model.ppn),
        (MARN(), (x256, x256), model.marn),
    ):
        want = _flax_shapes(flax_module, *inputs)
        n_flax = sum(int(np.prod(s)) for k, s in want.items() if k[0] == "params")
        assert sum(p.numel() for p in torch_module.parameters()) == n_flax
    assert sum(p.numel() for p in model.marn.flownet.parameters()) == 38_675_536


def _randomized(module, seed):
    torch.manual_seed(seed)
    randomize_batch_norm_(module, seed)
    with torch.no_grad():
        for m in module.modules():  # the zero-initialised pose heads too
            if isinstance(m, torch.nn.Linear):
                m.weight.normal_(0.0, 1.0 / np.sqrt(m.in_features))
                m.bias.normal_(0.0, 0.1)
    return module.eval()


def _flax_variables(torch_module):
    tree = traverse_util.unflatten_dict(
        {k: jnp.asarray(v) for k, v in tr.flax_layout(torch_module).items()}
    )
    return {k: tree[k] for k in ("params", "batch_stats") if k in tree}


def _nchw(x: np.ndarray):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def test_ppn_outputs_match_flax():
    torch_ppn = _randomized(tr.TorchPPN(NUM_CLASSES, W), 0)
    x = np.random.default_rng(0).random((2, PPN_IN, PPN_IN, 3), np.float32)
    want = jax.jit(PPN(NUM_CLASSES, width=W).apply)(_flax_variables(torch_ppn), jnp.asarray(x))
    with torch.no_grad():
        got = torch_ppn(_nchw(x))
    for key in ("quat", "offset", "t_z_m", "conf"):
        assert got[key].shape == want[key].shape, key
        np.testing.assert_allclose(got[key].numpy(), np.asarray(want[key]), rtol=2e-3, atol=2e-4)


def test_marn_outputs_match_flax():
    torch_marn = _randomized(tr.TorchMARN(W, crop_hw=(CROP, CROP)), 1)
    rng = np.random.default_rng(1)
    render, image = (rng.random((2, CROP, CROP, 3), np.float32) for _ in range(2))
    apply = jax.jit(MARN(width=W).apply)
    want = apply(_flax_variables(torch_marn), jnp.asarray(render), jnp.asarray(image))
    with torch.no_grad():
        got = torch_marn(_nchw(render), _nchw(image))
    for key in ("flow", "attention", "dq", "dc_px", "dz"):
        assert got[key].shape == want[key].shape, key
        scale = float(np.max(np.abs(np.asarray(want[key]))))
        np.testing.assert_allclose(
            got[key].numpy(), np.asarray(want[key]), rtol=2e-3, atol=1e-4 * scale + 1e-6
        )


def _tiny_pipeline():
    torch.manual_seed(0)
    model = tr.TorchPoseModel(NUM_CLASSES, W, W, crop_size=CROP, ppn_input=PPN_IN).eval()
    images = torch.rand(2, 3, 96, 128)
    K = torch.from_numpy(bop.LINEMOD_K.astype(np.float32)).expand(2, 3, 3).contiguous()
    return model, images, K


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_pipeline_shapes(dtype):
    model, images, K = _tiny_pipeline()
    d = 3
    render = tr.fixed_render(2 * d, CROP, "cpu")
    with torch.no_grad(), torch.autocast("cpu", dtype, enabled=dtype != torch.float32):
        R, t, cls = model.detect(images, K, d)
        assert R.shape == (2, d, 3, 3) and t.shape == (2, d, 3) and cls.shape == (2, d)
        for _ in range(2):
            R, t = model.refine_step(images, K, R, t, cls, render)
    assert R.shape == (2, d, 3, 3) and t.shape == (2, d, 3)
    assert R.dtype == t.dtype == torch.float32
    assert torch.all(torch.isfinite(R)) and torch.all(t[..., 2] >= model.min_t_z_m)
    eye = torch.eye(3).expand(2, d, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-4, rtol=0)
    assert torch.all((cls >= 0) & (cls < NUM_CLASSES))


def test_identity_update_keeps_pose():
    """At init the pose heads are zero: a refinement step returns the input pose."""
    model, images, K = _tiny_pipeline()
    with torch.no_grad():
        R, t, cls = model.detect(images, K, 2)
        R1, t1 = model.refine_step(images, K, R, t, cls, tr.fixed_render(4, CROP, "cpu"))
    torch.testing.assert_close(R1, R, atol=1e-5, rtol=0)
    torch.testing.assert_close(t1, t, atol=1e-5, rtol=1e-5)


@pytest.mark.slow  # ~10-20 s of tracing; test_pipeline_shapes runs the same code eagerly
def test_compile_traces_without_graph_breaks():
    """Dynamo captures each compiled unit as one graph (backend "eager": no codegen)."""
    model, images, K = _tiny_pipeline()
    render = tr.fixed_render(4, CROP, "cpu")
    detect = torch.compile(model.detect, backend="eager", fullgraph=True, dynamic=False)
    step = torch.compile(model.refine_step, backend="eager", fullgraph=True, dynamic=False)
    with torch.no_grad():
        R, t, cls = detect(images, K, 2)
        R, t = step(images, K, R, t, cls, render)
        R_e, t_e, cls_e = model.detect(images, K, 2)
    assert torch.equal(cls, cls_e) and t.shape == (2, 2, 3)


def _bench(args: list[str]) -> None:
    """bench/torch_reference.py as a user runs it, from the repository root."""
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "bench/torch_reference.py", *args]
    r = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_cli_writes_json_and_compares(tmp_path):
    out = tmp_path / "torch_cpu.json"
    common = ["--width", str(W), "--crop", str(CROP), "--ppn-input", str(PPN_IN), "--height",
              "96", "--width-px", "128", "--num-classes", "3", "--out", str(out)]  # fmt: skip
    _bench(common + ["--modes", "eager", "--iterations", "0", "2", "--detections", "2",
                     "--dtypes", "float32", "--warmup", "0", "--repeats", "2"])  # fmt: skip
    data = json.loads(out.read_text())
    rows = data["rows"]
    assert [(r["case"], r["detections"]) for r in rows] == [("PPN", 0), ("full T=2", 2)]
    meta = data["meta"]
    assert meta["torch"] == torch.__version__ and meta["device"].startswith("cpu")
    assert "fixed rendered crop" in meta["renderer"]
    assert all(r["ms_per_frame"] > 0 and r["gflops_per_frame"] > 0 for r in data["rows"])
    assert data["rows"][1]["gflops_per_frame"] > data["rows"][0]["gflops_per_frame"]
    # jaxpose results in bench/fps.py's format; one case missing on purpose
    fake = {"meta": {"device": "cpu"}, "rows": [dict(data["rows"][1], ms_per_frame=0.5 *
            data["rows"][1]["ms_per_frame"], mode=None)]}  # fmt: skip
    fps_json = tmp_path / "fps_cpu.json"
    fps_json.write_text(json.dumps(fake))
    _bench(common + ["--compare-only", "--compare", str(fps_json)])
    comparison = json.loads(out.read_text())["comparison"]
    assert len(comparison) == 1
    assert comparison[0]["ratio_vs_eager"] == pytest.approx(2.0)
