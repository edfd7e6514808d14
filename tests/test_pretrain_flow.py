"""FlowNetS pre-training on render pairs: the multi-scale loss against numpy, the pairs'
geometry, and the command's output grafted into MARN by `train.init_from`."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import dataset_overrides

from jaxpose import pretrain_flow, supervision
from jaxpose.checkpoints import graft_pretrained, init_key
from jaxpose.config import load_config
from jaxpose.data.bop import BopDataset
from jaxpose.data.loader import Loader
from jaxpose.objective import device_batch
from jaxpose.pipeline import PoseModel


def _pool_reference(flow, valid, f):
    n, h, w = valid.shape
    out = np.zeros((n, h // f, w // f, 2))
    ok = np.zeros((n, h // f, w // f), bool)
    for b in range(n):
        for i in range(h // f):
            for j in range(w // f):
                m = valid[b, i * f : (i + 1) * f, j * f : (j + 1) * f]
                if m.any():
                    out[b, i, j] = flow[b, i * f : (i + 1) * f, j * f : (j + 1) * f][m].mean(0)
                    ok[b, i, j] = True
    return out, ok


def test_multiscale_flow_loss_matches_numpy():
    rng = np.random.default_rng(0)
    n, s, div = 3, 64, 20.0
    flow = rng.normal(0, 5, (n, s, s, 2))
    valid = rng.random((n, s, s)) < 0.3
    valid[1, :32] = False  # whole blocks without a valid pixel
    mask = np.array([True, True, False])
    pyramid = {k: rng.normal(0, 0.3, (n, s >> k, s >> k, 2)) for k in (2, 3, 4, 5, 6)}
    loss, per = supervision.multiscale_flow_loss(
        {k: jnp.asarray(v, jnp.float32) for k, v in pyramid.items()},
        jnp.asarray(flow, jnp.float32),
        jnp.asarray(valid),
        jnp.asarray(mask),
        div,
    )
    want, wsum = 0.0, 0.0
    for k, pred in pyramid.items():
        target, ok = _pool_reference(flow, valid, 2**k)
        m = ok & mask[:, None, None]
        epe = np.linalg.norm(pred * div - target, axis=-1)[m].mean() / s
        np.testing.assert_allclose(float(per[k]), epe, rtol=1e-5)
        want += supervision.FLOWNET_LEVEL_WEIGHTS[k] * epe
        wsum += supervision.FLOWNET_LEVEL_WEIGHTS[k]
    np.testing.assert_allclose(float(loss), want / wsum, rtol=1e-5)


def test_flownet_sows_the_pyramid_its_output_is_made_of():
    cfg = load_config("configs/tiny", [])
    flownet = PoseModel(cfg=cfg, num_classes=2).marn.flownet()
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 64, 64, 3))
    y = jax.random.uniform(jax.random.PRNGKey(1), (2, 64, 64, 3))
    variables = jax.jit(flownet.init)(jax.random.PRNGKey(2), x, y)
    apply = jax.jit(flownet.apply, static_argnames="mutable")
    flow, state = apply(variables, x, y, mutable=("intermediates",))
    levels = {k: v[0] for k, v in state["intermediates"].items()}
    assert {k: v.shape for k, v in levels.items()} == {
        f"flow{k}": (2, 64 >> k, 64 >> k, 2) for k in (6, 5, 4, 3, 2)
    }
    # the output is flow2, bilinearly up-sampled (half-pixel) and times div_flow
    up = jax.image.resize(levels["flow2"], (2, 64, 64, 2), "bilinear") * flownet.div_flow
    np.testing.assert_allclose(np.asarray(flow), np.asarray(up), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(apply(variables, x, y)), np.asarray(flow))


def _batch(root, cfg, objects):
    ds = BopDataset(root, split="train")
    loader = Loader(ds, 2, objects.num_classes, cfg.data.max_objects, seed=0, shuffle=False)
    return device_batch(next(iter(loader)))


def test_flow_pairs_without_perturbation_have_zero_flow(tiny_dataset_root, tiny_objects):
    cfg = load_config(
        "configs/tiny",
        [*dataset_overrides(tiny_dataset_root), "train.perturb_rot_deg_min=0.0",
         "train.perturb_rot_deg_max=0.0", "train.perturb_trans_frac_max=0.0"],
    )  # fmt: skip
    batch = _batch(tiny_dataset_root, cfg, tiny_objects)
    pairs = pretrain_flow.flow_pairs(cfg, tiny_objects, batch, jax.random.PRNGKey(0), copies=3)
    b, o = batch["obj_idx"].shape
    assert pairs["render"].shape == pairs["real"].shape == (b * o * 3, 64, 64, 3)
    np.testing.assert_array_equal(
        np.asarray(pairs["mask"]), np.repeat(batch["obj_valid"].reshape(-1), 3)
    )
    keep = np.asarray(pairs["mask"])
    assert keep.sum() >= 3
    on_object = np.asarray(pairs["depth"])[keep] > 0
    valid = np.asarray(pairs["valid"])[keep]
    # at the ground truth every rendered pixel is valid and stays where it is
    assert on_object.sum() > 100 and (valid == on_object).mean() > 0.999
    np.testing.assert_allclose(np.asarray(pairs["flow"])[keep][valid], 0.0, atol=1e-3)


def test_pretrain_flow_writes_what_train_grafts(tiny_dataset_root, tmp_path, capsys):
    out = tmp_path / "flownet"
    overrides = [*dataset_overrides(tiny_dataset_root), "data.num_workers=0", "data.augment=false"]
    argv = ["--config", "configs/tiny", "--out", str(out), "--steps", "3"]
    pretrain_flow.main([*argv, *overrides, "--val-scenes", "0"])  # overrides between options
    log = json.loads((out / "pretrain_flow.json").read_text())
    assert log["steps"] == 3 and log["train"][-1]["step"] == 3
    assert np.isfinite(log["train"][-1]["loss"])
    assert "train.init_from=" in capsys.readouterr().out

    cfg = load_config("configs/tiny", [*overrides, f"train.init_from={out}"])
    model = PoseModel(cfg=cfg, num_classes=8)
    crop = jnp.zeros((1, 64, 64, 3))
    fresh = {"marn": dict(jax.jit(model.marn.init)(init_key(0), crop, crop))}  # PPN: untouched
    grafted, targets = graft_pretrained(fresh, cfg.train.init_from)
    assert targets == [("marn", "flownet")]
    from jaxpose.convert import load_variables

    saved, info = load_variables(out)
    assert info["target"] == ["marn", "flownet"]
    for a, b in zip(
        jax.tree.leaves(grafted["marn"]["params"]["flownet"]),
        jax.tree.leaves(saved["params"]),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # everything else is untouched
    for a, b in zip(
        jax.tree.leaves(grafted["marn"]["params"]["embedding"]),
        jax.tree.leaves(fresh["marn"]["params"]["embedding"]),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    with pytest.raises(SystemExit, match="exists"):
        pretrain_flow.main([*argv, *overrides])
    with pytest.raises(SystemExit, match="--val-scenes: .*hold out between 1 and 0 of the 1"):
        # the conftest dataset has one training scene
        pretrain_flow.main(["--config", "configs/tiny", "--out", str(tmp_path / "v"),
                            "--val-scenes", "1", *overrides])  # fmt: skip
    with pytest.raises(SystemExit, match="no FlowNetS"):
        pretrain_flow.main(
            ["--config", "configs/tiny", "--out", str(tmp_path / "x"), "model.variant=1"]
        )
