"""jaxpose.checkpoints: load_trained on a tiny run folder and damaged copies of it (missing,
another config, corrupt files, a manifest that does not match, non-finite values), and the
evaluate and predict CLIs naming the broken checkpoint."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_error, edit_json

from jaxpose import predict

# orbax's background threads may log "Event loop is closed" after a failed restore
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


@pytest.fixture
def run_copy(tiny_run, tmp_path):
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


def test_checkpoint_folder_missing_or_incomplete(tmp_path, run_copy):
    from jaxpose.checkpoints import load_trained

    with pytest.raises(FileNotFoundError, match="checkpoint folder .*no_run does not exist"):
        load_trained(tmp_path / "no_run")
    with pytest.raises(FileNotFoundError, match="no checkpoint step 7 in .*run/checkpoints.*[2]"):
        load_trained(run_copy, step=7)
    shutil.rmtree(run_copy / "checkpoints")
    with pytest.raises(FileNotFoundError, match=r"run/checkpoints missing: .*run holds no"):
        load_trained(run_copy)
    assert not (run_copy / "checkpoints").exists()  # reading creates nothing
    (run_copy / "config.json").write_text('{"model": {"ppn_widht": 0.5}}')
    with pytest.raises(ValueError, match=r"config.json: not a valid .*'model.ppn_widht'"):
        load_trained(run_copy)
    (run_copy / "config.json").write_text('{"train": {"steps": "ten"}}')
    with pytest.raises(ValueError, match=r"config.json: .*train.steps: expected int, got 'ten'"):
        load_trained(run_copy)
    (run_copy / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json missing: .* not a jaxpose training"):
        load_trained(run_copy)


SHAPES = r"checkpoint \(.+\) float32, config \(.+\) float32"


@pytest.mark.parametrize("cli", ["predict", "evaluate"])
def test_cli_checkpoint_folder_that_does_not_exist(tmp_path, capsys, cli):
    from jaxpose import evaluate

    main = predict.main if cli == "predict" else evaluate.main
    argv = ["--checkpoint", str(tmp_path / "no_run")]
    argv += ["--sample", "0", "--out", str(tmp_path / "o.png")] if cli == "predict" else []
    err = cli_error(capsys, main, argv)
    assert f"--checkpoint: folder {tmp_path / 'no_run'} does not exist" in err, err


@pytest.mark.parametrize(
    "field, value, path",
    [
        ("marn_width", 0.5, r"variables/marn/params/embedding/\S+/kernel: " + SHAPES),
        ("ppn_width", 0.125, r"variables/ppn/params/backbone/conv0/kernel: " + SHAPES),
        ("variant", 1, r"variables/marn/params/flownet/\S+: checkpoint \(.*\), not in the config"),
        ("d_em", 16, r"variables/marn/params/embedding/embed/kernel: checkpoint \(3, 3, 8, 8\) "
                     r"float32, config \(3, 3, 8, 16\) float32"),
    ],
)  # fmt: skip
def test_checkpoint_of_another_config_lists_the_paths(run_copy, field, value, path):
    from jaxpose.checkpoints import load_trained

    edit_json(run_copy / "config.json", lambda c: c["model"].update({field: value}))
    with pytest.raises(ValueError, match="does not match the config") as e:
        load_trained(run_copy)
    msg = str(e.value)
    assert str(run_copy / "checkpoints" / "2") in msg
    assert re.search(path, msg), msg


def _state_files(run: Path) -> list[Path]:
    return sorted(p for p in (run / "checkpoints/2/state").rglob("*") if p.is_file())


def _truncate_data(run):
    for p in _state_files(run):
        if p.parent.name == "d":
            p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _garble_data(run):
    for p in _state_files(run):
        if p.parent.name == "d":
            b = np.frombuffer(p.read_bytes(), np.uint8).copy()
            b[len(b) // 4 : len(b) // 2] ^= 0x5A
            p.write_bytes(b.tobytes())


def _flip_one_byte(run):
    p = max((p for p in _state_files(run) if p.parent.name == "d"), key=lambda p: p.stat().st_size)
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x01
    p.write_bytes(bytes(b))


CORRUPTIONS = {
    "one flipped byte": _flip_one_byte,
    "truncated data files": _truncate_data,
    "garbled data files": _garble_data,
    "garbled _METADATA": lambda r: (r / "checkpoints/2/state/_METADATA").write_text("{garbage"),
    "truncated manifest": lambda r: (r / "checkpoints/2/state/manifest.ocdbt").write_bytes(b"x"),
    "zero-length files": lambda r: [p.write_bytes(b"") for p in _state_files(r)],
    "state folder removed": lambda r: shutil.rmtree(r / "checkpoints/2/state"),
    "garbled meta JSON": lambda r: (r / "checkpoints/2/meta/metadata").write_text("{bad"),
    "empty step folder": lambda r: [p.unlink() for p in (r / "checkpoints/2").rglob("*")
                                    if p.is_file()],
}  # fmt: skip


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupt_checkpoint_names_the_folder(run_copy, corruption):
    from jaxpose.checkpoints import load_trained

    CORRUPTIONS[corruption](run_copy)
    folder = run_copy / "checkpoints" / "2"
    with pytest.raises(RuntimeError, match="corrupt or incomplete files") as e:
        load_trained(run_copy)
    assert f"cannot restore checkpoint {folder}:" in str(e.value)
    assert "tensorstore_spec" not in str(e.value)  # the cause, not orbax's spec dump


def test_checkpoint_manifest_names_the_files_and_is_optional(tiny_run, run_copy, capsys):
    from jaxpose.checkpoints import CHECKSUMS, load_trained

    folder = run_copy / "checkpoints" / "2"
    manifest = json.loads((folder / CHECKSUMS).read_text())
    assert {f"state/{p.relative_to(folder / 'state').as_posix()}" for p in _state_files(run_copy)
            } <= set(manifest)  # fmt: skip
    _flip_one_byte(run_copy)
    match = r"sha256 check against .*: 1 of \d+ files: state/\S+/d/\S+ differs"
    with pytest.raises(RuntimeError, match=match):
        load_trained(run_copy)
    shutil.rmtree(folder)  # intact, without a manifest (older jaxpose, or killed before it)
    shutil.copytree(Path(tiny_run) / "checkpoints" / "2", folder)
    (folder / CHECKSUMS).unlink()
    load_trained(run_copy)
    assert (
        f"checkpoint {folder} has no {CHECKSUMS}; restoring it unverified"
        in capsys.readouterr().out
    )


def test_checkpoint_with_non_finite_values(run_copy):
    from jaxpose.checkpoints import (
        CheckpointIO,
        TrainState,
        load_trained,
        make_optimizer,
        params_of,
    )

    cfg, variables, _, _, _ = load_trained(run_copy)
    variables["ppn"]["params"]["backbone"]["conv0"]["kernel"] = np.full_like(
        variables["ppn"]["params"]["backbone"]["conv0"]["kernel"], np.nan
    )
    opt_state = make_optimizer(cfg, 1).init(params_of(variables))
    state = TrainState(variables=variables, opt_state=opt_state, step=np.asarray(3, np.int32))
    CheckpointIO(run_copy / "checkpoints", 3).save(3, state, {"loader": {}})
    match = r"checkpoints/3 holds non-finite values at: variables/ppn/params/backbone/conv0/kernel$"
    with pytest.raises(ValueError, match=match):
        load_trained(run_copy)


def test_evaluate_and_predict_cli_name_the_broken_checkpoint(run_copy, tmp_path, capsys):
    from jaxpose import evaluate

    edit_json(run_copy / "config.json", lambda c: c["model"].update(variant=2))
    err = cli_error(capsys, evaluate.main, ["--checkpoint", str(run_copy), "--no-progress"])
    assert f"--checkpoint {run_copy}" in err and "does not match the config" in err, err
    assert "variables/marn/params/attention" in err, err
    edit_json(run_copy / "config.json", lambda c: c["model"].update(variant=4))
    _garble_data(run_copy)
    argv = ["--checkpoint", str(run_copy), "--sample", "0", "--out", str(tmp_path / "o.png")]
    err = cli_error(capsys, predict.main, argv)
    assert f"cannot restore checkpoint {run_copy / 'checkpoints' / '2'}" in err, err


@pytest.mark.parametrize("ppn_lr", [0.0, 1e-3])
def test_optimizer_gives_ppn_its_own_rate(ppn_lr):
    """Adam's first update is -lr * sign(g) (to its eps): PPN's parameters move by
    `train.ppn_learning_rate` where it is set, MARN's by `train.learning_rate`, whether the
    optimiser holds the whole model or one net alone (the learnability benches)."""
    import jax.numpy as jnp

    from jaxpose.checkpoints import make_optimizer
    from jaxpose.config import load_config

    cfg = load_config(
        "configs/tiny",
        ["train.learning_rate=3e-4", f"train.ppn_learning_rate={ppn_lr}",
         "train.schedule=constant", "train.warmup_steps=1", "train.steps=10"],
    )  # fmt: skip
    want = {"ppn": ppn_lr or 3e-4, "marn": 3e-4}
    params = {"ppn": {"w": jnp.ones(3)}, "marn": {"w": jnp.ones(2)}}
    grads = {"ppn": {"w": jnp.full(3, 0.5)}, "marn": {"w": jnp.full(2, -2.0)}}
    opt = make_optimizer(cfg, 1)
    updates, _ = opt.update(grads, opt.init(params), params)
    for net, lr in want.items():
        sign = np.sign(np.asarray(grads[net]["w"]))
        np.testing.assert_allclose(updates[net]["w"], -lr * sign, rtol=1e-4)
        alone = make_optimizer(cfg, 1, net)
        u, _ = alone.update(grads[net], alone.init(params[net]), params[net])
        np.testing.assert_allclose(u["w"], -lr * sign, rtol=1e-4)
    with pytest.raises(ValueError, match="part must be"):
        make_optimizer(cfg, 1, "flow")
