"""Test-wide JAX settings (catch silent broadcasting, deterministic CPU runs), the tiny dataset,
run folder and objects the tests share, and the helpers several test files use."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA's backend (LLVM) at optimisation level 0, here and in the tests' subprocesses (they inherit
# the environment): the tests' programs are small and run once or a few times, so compiling them
# is most of the suite's time, and level 0 compiles about 1.5x faster. The HLO passes (fusion,
# layout, jaxpose's CPU compiler options) are those of a user's run; only the machine code is
# less tuned. JAX_DISABLE_MOST_OPTIMIZATIONS=0 runs the suite fully optimised.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

TINY_HW = (96, 128)  # synthetic test images: small, so pipeline tests stay fast on 2 cores
# the tiny test dataset, as `synthetic.ensure_dataset` arguments (and as config overrides)
TINY_DATA = dict(num_scenes=1, images_per_scene=4, num_test_scenes=1, max_objects=2, seed=0)
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    """A tiny built-in synthetic BOP dataset (1 train scene x 4 images, 1 test scene), 96 x 128."""
    from jaxpose.data import synthetic

    root = tmp_path_factory.mktemp("data") / "synthetic_tiny"
    synthetic.ensure_dataset(
        root,
        **TINY_DATA,
        height=TINY_HW[0],
        width=TINY_HW[1],
        progress=False,
    )
    return root


@pytest.fixture(scope="session")
def tiny_objects(tiny_dataset_root):
    """The tiny dataset's objects (train split), 50 model points each."""
    from jaxpose.data.bop import BopDataset
    from jaxpose.objects import ObjectSet

    return ObjectSet.from_dataset(BopDataset(tiny_dataset_root, split="train"), num_points=50)


def dataset_overrides(root) -> list[str]:
    """Config overrides for the conftest dataset (its generation parameters: nothing
    regenerates)."""
    return [
        f"data.root={root}",
        f"data.image_height={TINY_HW[0]}",
        f"data.image_width={TINY_HW[1]}",
        f"data.synthetic_scenes={TINY_DATA['num_scenes']}",
        f"data.synthetic_images_per_scene={TINY_DATA['images_per_scene']}",
        f"data.synthetic_test_scenes={TINY_DATA['num_test_scenes']}",
        f"data.synthetic_max_objects={TINY_DATA['max_objects']}",
        f"data.synthetic_seed={TINY_DATA['seed']}",
    ]


def train_overrides(root, steps) -> list[str]:
    """configs/tiny trained on the conftest dataset for `steps` steps, a checkpoint and a log
    row every step, no evaluation, no augmentation, no loader threads."""
    return [
        *dataset_overrides(root),
        "data.augment=false",
        "data.num_workers=0",
        "loss.num_points=200",
        f"train.steps={steps}",
        "train.checkpoint_every=1",
        "train.log_every=1",
        "train.eval_every=0",
        "train.progress=false",
    ]


def run_overrides(root) -> list[str]:
    """configs/tiny on the conftest dataset as the tiny run folder records it."""
    return [
        *dataset_overrides(root),
        "loss.num_points=200",
        "pipeline.conf_threshold=0.0",  # random nets: keep detections to draw and score
        "pipeline.iterations=2",
        "train.steps=2",
        "train.progress=false",
    ]


def subprocess_env(**extra) -> dict[str, str]:
    """The environment of a jaxpose subprocess: this checkout importable, CPU only."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    env.update(extra)
    return env


# 2 simulated devices, no more than CI's cores: with 4 on 2 cores test_train's sharded step
# deadlocked in a collective (CI, 2026-12-17: "Expected 4 threads to join the rendezvous", 0 %
# CPU; reproduced here; presumably the devices waiting in it held the threads the others
# needed to reach it).
# With 2 it still deadlocked (2026-12-17: in CI, both tries, and here on an idle machine): each
# device waited in a different all-gather (op_id 1 and op_id 381), XLA CPU's thunk executor
# having started independent collectives in different orders on the two devices, each holding
# one of the pool's two threads. Those were 28 all-gathers of whole-batch inputs to the
# renderer's custom calls, which XLA cannot split; the renderer now runs per device under the
# step's mesh (`renderers.interop._per_shard`, `jaxpose.train.jit_train_step`); 8 smaller
# ones are left (index gathers and their scatter-add adjoints). The gradients' all-reduces
# then deadlocked the same way in CI (op_id 72 against 90, both tries; not reproduced here):
# on CPU every collective that waits holds a thread of XLA's intra-op pool, whose size is the
# core count unless NPROC says otherwise (XLA's cpu_client.cc), so with 2 threads two devices
# that start independent collectives in different orders wait for each other forever. NPROC
# sets the pool's size (NPROC=64 gave 141 threads in the process, against 17); at 160 it
# exceeds the 2 x 77 collectives of the step's two devices (63 all-reduces, 8 all-gathers, 6
# collective-permutes), so every one of them can wait while the others proceed. Should XLA
# still abort on a rendezvous timeout, the run is tried once more; the timeouts (XLA's default
# 40 s would abort a device thread that merely waits for a core) are 150 s, so a deadlock
# costs minutes.
TWO_DEVICE_XLA_FLAGS = (
    "--xla_force_host_platform_device_count=2"
    " --xla_cpu_collective_timeout_seconds=150"
    " --xla_cpu_collective_call_terminate_timeout_seconds=150"
)
RENDEZVOUS_ABORT = "Termination timeout for `"


def run_on_two_devices(module: str, function: str, *args: str) -> dict:
    """`tests/<module>.py`'s `function(*args)` in a fresh process with 2 simulated CPU devices
    (above: NPROC, timeouts, one more try only after XLA's rendezvous abort); its JSON result."""
    code = (
        f"import json, sys; sys.path.insert(0, {str(REPO / 'tests')!r}); "
        f"from {module} import {function}; "
        f"print('RESULT ' + json.dumps({function}(*{list(args)!r})))"
    )
    for attempt in range(2):
        proc = subprocess.run(
            [sys.executable, "-c", code],
            env=subprocess_env(XLA_FLAGS=TWO_DEVICE_XLA_FLAGS, NPROC="160"),
            capture_output=True,
            text=True,
            timeout=600,
        )
        if proc.returncode == 0 or RENDEZVOUS_ABORT not in proc.stderr:
            break
        print(f"attempt {attempt + 1}: XLA aborted on a collective rendezvous timeout")
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def random_like(abstract, key):
    """Random variables / zero optimiser state with the checkpoint's structure: LeCun-normal
    kernels, zero biases, unit BN scales and variances (as flax's init, minus MARN's zero head,
    so refinement moves)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    rng = np.random.default_rng(key)
    out = []
    for path, leaf in leaves:
        names = [str(getattr(p, "key", getattr(p, "name", p))) for p in path]
        shape, dtype = leaf.shape, leaf.dtype
        if "opt_state" in names or not np.issubdtype(dtype, np.floating):
            out.append(np.zeros(shape, dtype))
        elif names[-1] in ("var", "scale"):
            out.append(np.ones(shape, dtype))
        elif names[-1] == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            out.append((rng.normal(size=shape) / math.sqrt(fan_in)).astype(dtype))
        else:
            out.append(np.zeros(shape, dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset_root) -> Path:
    """A run folder as jaxpose.train leaves it (config.json, orbax checkpoint at step 2), with
    random weights: writing the checkpoint directly costs seconds where compiling a training
    step costs a minute on the 2-core CI machine. Shared by the tests of checkpoints, evaluate,
    predict and plots; tests/test_evaluate.py::test_real_training_run (slow) covers a run made
    by train_and_evaluate."""
    from jaxpose.checkpoints import CheckpointIO, create_train_state, init_key, make_optimizer
    from jaxpose.config import load_config, to_dict
    from jaxpose.data.datasets import build_datasets
    from jaxpose.objects import ObjectSet
    from jaxpose.pipeline import PoseModel

    workdir = Path(tiny_dataset_root).parent / "tiny_run"
    workdir.mkdir()
    cfg = load_config("configs/tiny", run_overrides(tiny_dataset_root))
    (workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    train_ds, _ = build_datasets(cfg)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    optimizer = make_optimizer(cfg, 1)
    abstract = jax.eval_shape(lambda: create_train_state(model, optimizer, init_key(0)))
    state = random_like(abstract, 0)
    state = state.replace(step=np.asarray(2, np.int32))
    CheckpointIO(workdir / "checkpoints", 3).save(2, state, {"loader": {}, "config": to_dict(cfg)})
    return workdir


def edit_json(path: Path, fn) -> None:
    """Rewrite a JSON file with fn(data): fn edits data in place or returns the new content."""
    data = json.loads(path.read_text())
    out = fn(data)
    path.write_text(json.dumps(data if out is None else out))


def cli_error(capsys, main, argv) -> str:
    """Run an argparse CLI that must fail; return its one-line `error:` message."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2, e.value.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert lines, err
    return err[err.index(lines[0]) :]


def write_bad_file(path: Path, kind: str) -> Path:
    """A file that is not what its name says: empty, text, garbage bytes behind a PNG magic,
    a PNG image, a point cloud, or a folder."""
    import cv2
    import trimesh

    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("hello, not a mesh or an image\n")
    elif kind == "garbage":
        path.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    elif kind == "png":
        cv2.imwrite(str(path.with_suffix(".png")), np.zeros((4, 4, 3), np.uint8))
        path.with_suffix(".png").rename(path)
    elif kind == "points":
        trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(path)
    elif kind == "folder":
        path.mkdir()
    return path


def all_finite(tree) -> bool:
    """Every numeric leaf of a pytree finite."""
    return all(
        bool(np.isfinite(np.asarray(x, np.float64)).all())
        for x in jax.tree.leaves(tree)
        if np.issubdtype(np.asarray(x).dtype, np.number)
    )


def np_gram_schmidt(x) -> np.ndarray:
    """float64 reference of `geometry.rot6d_to_rotmat`, x (..., 6) -> (..., 3, 3): columns
    a1 / |a1|, the rest of a2 normalised, and their cross product."""
    x = np.asarray(x, np.float64)
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    r = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def np_ray_rotation(c_px, K) -> np.ndarray:
    """float64 reference of `geometry.ray_rotation` for one pixel c_px (2,) of K (3, 3):
    Rodrigues about e_z x ray by the angle between the optical axis and the ray."""
    from scipy.spatial.transform import Rotation

    r = np.linalg.solve(np.asarray(K, np.float64), [c_px[0], c_px[1], 1.0])
    r /= np.linalg.norm(r)
    axis = np.cross([0.0, 0.0, 1.0], r)
    n = np.linalg.norm(axis)
    rotvec = np.zeros(3) if n < 1e-12 else axis / n * np.arccos(np.clip(r[2], -1.0, 1.0))
    return Rotation.from_rotvec(rotvec).as_matrix()


def pytest_configure(config):
    """Share compiled programs between this process and the training subprocesses of the tests
    (kill / resume runs compile the same step): JAX's persistent compilation cache, in a folder
    per pytest-xdist worker under $JAXPOSE_TEST_JAX_CACHE (default: the temp dir's
    jaxpose-test-jax-cache). JAX writes an entry in place, so workers sharing one folder could
    read each other's half-written entries."""
    import tempfile

    base = os.environ.get(
        "JAXPOSE_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "jaxpose-test-jax-cache")
    )
    cache = os.path.join(base, os.environ.get("PYTEST_XDIST_WORKER", "main"))
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache  # the subprocesses' too
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
