"""jax.export of the estimator: PPN alone loaded in a fresh process without flax or the model
code gives the jitted outputs; the full model (warp FFI renderer) fails as documented without
warp's targets and descriptors and matches once `load` registers them; the CLI's errors."""

import re
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import cli_error, random_like, subprocess_env

from jaxpose import export as jx
from jaxpose.config import load_config, override
from jaxpose.pipeline import PoseModel


@pytest.fixture(scope="module")
def setup(tiny_dataset_root, tiny_objects):
    from jaxpose.data.bop import BopDataset

    cfg = override(
        load_config("configs/tiny"),
        **{"pipeline.conf_threshold": 0.0, "loss.num_points": 50, "pipeline.max_detections": 2},
    )
    model = PoseModel(cfg=cfg, num_classes=tiny_objects.num_classes)
    # random_like: seconds, where model.init compiles for half a minute on 2 cores
    variables = random_like(jax.eval_shape(model.init, jax.random.key(0, impl="rbg")), 0)
    sample = BopDataset(tiny_dataset_root, split="train")[0]
    images = (sample.rgb[None] / 255.0).astype(np.float32)  # batch 1, 96 x 128
    K = np.asarray(sample.K, np.float32)[None]
    return model, variables, tiny_objects, images, K


def _run(script: str, *args) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", script, *map(str, args)],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def _assert_same(got, want):
    """Equal to float32 rounding: the symbolic-batch module compiles to other fusions (one ulp
    seen on a box corner at 353 px). The rotation (quat, R) is 1e-5: it normalises a raw
    quaternion, which grows those differences (2.0e-6 on quat, 3.8e-6 on R seen, 2026-12-19,
    once MARN's wider embedding changed which random weights `random_like` draws for PPN: it
    draws in tree order, marn before ppn)."""
    assert sorted(got) == sorted(want)
    for k in want:
        a, b = np.asarray(got[k]), np.asarray(want[k])
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if np.issubdtype(b.dtype, np.floating):
            tol = 1e-5 if k in ("quat", "R") else 1e-6
            np.testing.assert_allclose(a, b, atol=tol, rtol=tol, err_msg=k)
        else:
            np.testing.assert_array_equal(a, b, err_msg=k)


@pytest.fixture(scope="module")
def ppn_file(setup, tmp_path_factory):
    """PPN exported for CPU and CUDA with a symbolic batch, and the jitted original's outputs."""
    model, variables, objects, images, K = setup
    exported, header = jx.export_ppn(
        model, variables, objects, images.shape[1:3], platforms=("cpu", "cuda")
    )
    assert exported.platforms == ("cpu", "cuda") and header["batch"] is None
    path = tmp_path_factory.mktemp("export") / "ppn.jxp"
    jx.save(path, exported, header)
    want = jax.jit(jx.ppn_function(model, variables, objects))(images, K)
    return path, {k: np.asarray(v) for k, v in want.items()}


LOAD_PPN = """
import sys
import numpy as np
from jaxpose.export import load

estimate = load(sys.argv[1])
inputs = np.load(sys.argv[2])
out = estimate(inputs["images"], inputs["K"])
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax", "warp",
               "renderers") or m.startswith(("jaxpose.models", "jaxpose.pipeline")))
print("HEAVY", heavy)
"""


def test_ppn_loads_without_training_code(setup, ppn_file, tmp_path):
    _, _, _, images, K = setup
    path, want = ppn_file
    np.savez(tmp_path / "in.npz", images=images, K=K)
    stdout = _run(LOAD_PPN, path, tmp_path / "in.npz", tmp_path / "out.npz")
    assert "HEAVY []" in stdout, stdout
    _assert_same(dict(np.load(tmp_path / "out.npz")), want)


def test_load_checks_inputs(setup, ppn_file, tmp_path):
    _, _, _, images, K = setup
    estimate = jx.load(ppn_file[0])
    with pytest.raises(ValueError, match="images: this export takes 96 x 128"):
        estimate(images[:, :64], K)
    with pytest.raises(ValueError, match="images: expected shape"):
        estimate(images[..., 0], K)
    with pytest.raises(ValueError, match="K: expected"):
        estimate(images, np.eye(4))
    (tmp_path / "bad.jxp").write_text("not an export")
    with pytest.raises(ValueError, match="bad.jxp: not a jaxpose export"):
        jx.load(tmp_path / "bad.jxp")
    with pytest.raises(FileNotFoundError, match="missing.jxp"):
        jx.load(tmp_path / "missing.jxp")


LOAD_FULL = """
import sys
import jax
import numpy as np
from jaxpose import export as jx

data = open(sys.argv[1], "rb").read()
inputs = np.load(sys.argv[2])
images, K = inputs["images"], inputs["K"]
header, blob = jx.from_bytes(data)
exported = jax.export.deserialize(bytearray(blob))

def error(f):
    try:
        jax.block_until_ready(f())
        return "no error"
    except Exception as e:
        return f"{type(e).__name__}: {e}"

# plain jax.export: warp has built no kernel in this process, no FFI handler
print("NO_TARGETS", error(lambda: exported.call(images, K)))
from renderers import interop
for target, spec in header["warp_targets"].items():
    interop._ffi(spec["kernel"], spec["num_outputs"], tuple(spec["in_out"]))
# handlers registered, but not the export's launch descriptors
print("NO_DESCRIPTORS", error(lambda: exported.call(images, K)))
out = jx.loads(data)(images, K)
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
print("MODEL_CODE", sorted(m for m in sys.modules if m.startswith(("jaxpose.models",
      "jaxpose.pipeline", "jaxpose.checkpoints"))))
"""


def test_full_model_needs_warp_targets(setup, tmp_path):
    model, variables, objects, images, K = setup
    hw = images.shape[1:3]
    specs = (
        jax.ShapeDtypeStruct(images.shape, np.float32),
        jax.ShapeDtypeStruct(K.shape, np.float32),
    )
    fn = jx.full_function(model, variables, objects, 1)
    with pytest.raises(ValueError, match=r"no compatibility guarantees(.|\n)*@rasterize_0"):
        jax.export.export(jax.jit(fn))(*specs)  # plain jax.export refuses warp's custom calls
    with pytest.raises(ValueError, match="batch"):
        jx.export_full(model, variables, objects, hw, batch=None)

    exported, header = jx.export_full(model, variables, objects, hw, batch=1, iterations=1)
    assert set(header["warp_targets"]) >= {"rasterize_0", "shade_fwd_0", "antialias_fwd_0"}
    jx.save(tmp_path / "full.jxp", exported, header)
    want = jax.jit(jx.full_function(model, variables, objects, 1))(images, K)
    np.savez(tmp_path / "in.npz", images=images, K=K)
    stdout = _run(LOAD_FULL, tmp_path / "full.jxp", tmp_path / "in.npz", tmp_path / "out.npz")
    assert "NO_TARGETS JaxRuntimeError: NOT_FOUND: No FFI handler registered for" in stdout
    assert "NO_DESCRIPTORS JaxRuntimeError: UNKNOWN: FFI callback error: KeyError" in stdout
    assert "MODEL_CODE []" in stdout, stdout
    _assert_same(dict(np.load(tmp_path / "out.npz")), {k: np.asarray(v) for k, v in want.items()})


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--checkpoint", "{tmp}/nothing", "--out", "{tmp}/f"], "--checkpoint: folder"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/no/f"], "--out: folder"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}"], "--out: .* is a folder"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/f", "--batch", "0"], "--batch must be"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/f", "--platforms", "gpu"], "--platforms"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/f", "--iterations", "2"], "--iterations"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/f", "--part", "marn"], "--part"),
        (["--checkpoint", "{tmp}", "--out", "{tmp}/f"], "--checkpoint: .*config.json missing"),
    ],
)
def test_cli_errors_name_the_argument(capsys, tmp_path, argv, message):
    err = cli_error(capsys, jx.main, [a.format(tmp=tmp_path) for a in argv])
    assert re.search(message, err), err


def test_cli_exports_a_trained_run(tiny_run, tmp_path):
    info = jx.main(["--checkpoint", str(tiny_run), "--out", str(tmp_path / "run.jxp")])
    assert info["part"] == "ppn" and info["checkpoint_step"] == 2
    estimate = jx.load(tmp_path / "run.jxp")
    h, w = info["image_hw"]
    out = estimate(
        np.zeros((1, h, w, 3), np.uint8), np.array([[100.0, 0, w / 2], [0, 100, h / 2], [0, 0, 1]])
    )
    assert out["R"].shape == (1, info["max_detections"], 3, 3)
    assert np.isfinite(np.asarray(out["t"])).all()
