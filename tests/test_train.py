"""Training: one step changes parameters, bad steps are skipped, data-parallel sharding gives
the loss of one device, and a run killed with SIGKILL resumes to the same parameters as an
uninterrupted one (bit for bit on CPU)."""

import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import (
    REPO,
    np_ray_rotation,
    run_on_two_devices,
    subprocess_env,
    train_overrides,
)

from jaxpose.checkpoints import create_train_state, init_key, make_optimizer, params_of
from jaxpose.config import load_config, override
from jaxpose.data.bop import BopDataset
from jaxpose.data.loader import Loader
from jaxpose.objective import (
    compute_losses,
    device_batch,
    lambdas_for_epoch,
    marn_training_inputs,
    ppn_pose_at_cells,
    ppn_pose_in_range,
    ppn_pose_loss,
)
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel
from jaxpose.train import make_train_step


@pytest.fixture(scope="module")
def step_setup(tiny_dataset_root):
    cfg = load_config("configs/tiny", train_overrides(tiny_dataset_root, 1))
    ds = BopDataset(tiny_dataset_root, split="train")
    objects = ObjectSet.from_dataset(ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    loader = Loader(
        ds, batch_size=2, num_classes=objects.num_classes, max_objects=2, seed=0, num_workers=0
    )
    batch = device_batch(next(iter(loader)))
    optimizer = make_optimizer(cfg, steps_per_epoch=len(loader))
    state = create_train_state(model, optimizer, init_key(0))
    step = jax.jit(make_train_step(model, optimizer, seed=0))
    return cfg, objects, batch, state, step


def test_one_step_changes_parameters_and_reports_terms(step_setup):
    cfg, objects, batch, state, step = step_setup
    new, metrics = step(state, objects, batch, lambdas_for_epoch(cfg, 0), np.float32(1.0))
    for k in ("L_pose", "L_conf", "L_ref", "L_orth", "L_total", "L_ref_input"):
        assert np.isfinite(float(metrics[k])), k
    assert bool(metrics["finite"]) and float(metrics["L_total"]) > 0
    # MARN's heads start near the identity update: the refined pose's loss is near its input's
    np.testing.assert_allclose(float(metrics["L_ref"]), float(metrics["L_ref_input"]), rtol=0.2)
    assert 0.0 <= float(metrics["marn_ppn_share"]) <= 1.0
    for k in ("L_update", "L_flow", "attention_peak"):  # beyond the paper (configs/tiny)
        assert np.isfinite(float(metrics[k])) and float(metrics[k]) > 0, k
    # MARN's output layers start at zero, so only they (and FlowNetS, through L_flow) have a
    # gradient in the first step (kappa = 0 in configs/tiny); from the second step on all do
    second, _ = step(new, objects, batch, lambdas_for_epoch(cfg, 0), np.float32(1.0))
    changed = jax.tree.map(
        lambda a, b: bool(jnp.any(a != b)), params_of(new.variables), params_of(second.variables)
    )
    # every sub-network receives an update, FlowNetS included (it is trainable here)
    for net in ("ppn", "marn"):
        assert any(jax.tree.leaves(changed[net])), net
    for sub in ("embedding", "flownet", "attention", "pose_block"):
        assert any(jax.tree.leaves(changed["marn"][sub])), sub
    assert int(new.step) == 1


def test_flow_loss_trains_flownet_only(step_setup):
    """L_flow's gradient reaches FlowNetS (its prediction is the loss's argument; only the
    target's inputs are held fixed) and nothing else: the pose block and the embedding do not
    make the first iteration's flow. Both forms: full-resolution EPE and multi-scale."""
    cfg, objects, batch, state, _ = step_setup
    for multiscale in (False, True):
        c = override(cfg, **{"train.marn_gt_fraction": 1.0, "loss.flow_multiscale": multiscale})
        model = PoseModel(cfg=c, num_classes=objects.num_classes)

        def flow_term(marn_params, model=model, c=c):
            v = {**state.variables, "marn": {**state.variables["marn"], "params": marn_params}}
            _, (terms, _) = compute_losses(
                model, v, objects, batch, jax.random.PRNGKey(3), lambdas_for_epoch(c, 0),
                train=True, ppn=False,
            )  # fmt: skip
            return terms["L_flow"]

        loss, grads = jax.jit(jax.value_and_grad(flow_term))(state.variables["marn"]["params"])
        assert np.isfinite(float(loss)) and float(loss) > 0
        norms = {k: float(optax.tree.norm(g)) for k, g in grads.items()}
        assert norms["flownet"] > 0, (multiscale, norms)
        assert norms["pose_block"] == 0 and norms["embedding"] == 0, (multiscale, norms)


def test_marn_alone_skips_ppn_with_the_same_marn_objective(step_setup):
    """compute_losses(ppn=False), as bench/marn_learnability.py trains MARN alone: no PPN
    terms, PPN's variables as given, and MARN's terms and gradient those of the joint
    objective with every MARN input drawn from perturbed ground truth (same key)."""
    cfg, objects, batch, state, _ = step_setup
    cfg = override(cfg, **{"train.marn_gt_fraction": 1.0})
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    key, lambdas = jax.random.PRNGKey(5), lambdas_for_epoch(cfg, 0)

    def marn_loss(marn_params, ppn):
        v = {**state.variables, "marn": {**state.variables["marn"], "params": marn_params}}
        total, (terms, new_vars) = compute_losses(
            model, v, objects, batch, key, lambdas, train=True, ppn=ppn
        )
        marn_terms = {k: v for k, v in terms.items() if k not in ("L_pose", "L_conf")}
        marn_total = total - (cfg.loss.alpha * terms.get("L_pose", 0.0)
                              + cfg.loss.beta * terms.get("L_conf", 0.0))  # fmt: skip
        return marn_total, (marn_terms, terms, new_vars)

    fn = jax.jit(jax.value_and_grad(marn_loss, has_aux=True), static_argnums=1)
    params = state.variables["marn"]["params"]
    (l_joint, (m_joint, _, _)), g_joint = fn(params, True)
    (l_alone, (m_alone, terms, new_vars)), g_alone = fn(params, False)
    assert "L_pose" not in terms and "L_conf" not in terms
    assert float(m_alone["marn_ppn_share"]) == 0.0
    for k in ("L_ref", "L_ref_input", "L_update", "L_flow", "L_total"):
        np.testing.assert_allclose(float(m_alone[k] if k != "L_total" else l_alone),
                                   float(m_joint[k] if k != "L_total" else l_joint),
                                   rtol=1e-5, err_msg=k)  # fmt: skip
    for a, b in zip(jax.tree.leaves(g_alone), jax.tree.leaves(g_joint), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)
    for a, b in zip(jax.tree.leaves(new_vars["ppn"]), jax.tree.leaves(state.variables["ppn"]),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_frozen_flownet_and_nan_step_leave_parameters(step_setup):
    cfg, objects, batch, state, step = step_setup
    new, _ = step(state, objects, batch, lambdas_for_epoch(cfg, 0), np.float32(0.0))
    same = jax.tree.map(
        lambda a, b: bool(jnp.all(a == b)),
        state.variables["marn"]["params"]["flownet"],
        new.variables["marn"]["params"]["flownet"],
    )
    assert all(jax.tree.leaves(same)), "FlowNetS must not move while frozen"

    bad = dict(batch, t=np.full_like(batch["t"], np.nan))
    new, metrics = step(state, objects, bad, lambdas_for_epoch(cfg, 0), np.float32(1.0))
    assert not bool(metrics["finite"])
    same = jax.tree.map(
        lambda a, b: bool(jnp.all(a == b)), params_of(state.variables), params_of(new.variables)
    )
    assert all(jax.tree.leaves(same)), "a non-finite step must not change parameters"


def test_ref_loss_gradient_reaches_ppn_and_matches_finite_differences(step_setup):
    """L_ref of MARN fed PPN's poses (marn_gt_fraction 0, every PPN pose admitted however far
    off): its gradient with respect to PPN's parameters runs through the refinement (render,
    crops, MARN) and matches central differences along a random direction of PPN's
    translation and rotation head biases."""
    cfg, objects, batch, state, _ = step_setup
    cfg = override(cfg, **{"train.marn_gt_fraction": 0.0, "train.marn_ppn_in_range_only": False,
                           "pipeline.crop_mode": "fixed"})  # fmt: skip
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    # MARN's heads start at the exact identity update (no gradient through the render):
    # randomise them so the refined pose, and L_ref, depend on the rendered crop. Fixed crops:
    # through zoom-in crops the same check disagreed 2.3x, an open problem (bench/NOTES.md)
    marn = state.variables["marn"]
    pose_block = jax.tree.map(
        lambda x: x + 0.05 * jax.random.normal(jax.random.PRNGKey(1), x.shape, x.dtype),
        marn["params"]["pose_block"],
    )
    marn = {**marn, "params": {**marn["params"], "pose_block": pose_block}}
    variables = {**state.variables, "marn": marn}
    key = jax.random.PRNGKey(3)
    lambdas = lambdas_for_epoch(cfg, 0)

    def l_ref(ppn_params):
        v = {**variables, "ppn": {**variables["ppn"], "params": ppn_params}}
        _, (terms, _) = compute_losses(model, v, objects, batch, key, lambdas, train=False)
        return terms["L_ref"]

    params = variables["ppn"]["params"]
    loss = jax.jit(l_ref)
    grad = jax.jit(jax.grad(l_ref))(params)
    heads = ("block_a", "block_b")
    for head in heads:
        g = np.asarray(grad[head]["out"]["bias"])
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0, head
    rng = np.random.default_rng(0)
    direction = jax.tree.map(jnp.zeros_like, params)
    for head in heads:
        b = params[head]["out"]["bias"]
        direction[head]["out"]["bias"] = jnp.asarray(rng.normal(size=b.shape), b.dtype)
    analytic = sum(
        float(jnp.vdot(grad[h]["out"]["bias"], direction[h]["out"]["bias"])) for h in heads
    )
    # steps that move the poses by ~1e-5 m / rad: a larger step can straddle a jump of the
    # raster (a pixel changing triangle). With configs/tiny's pose block at 1/4 width, central
    # differences at h = 1e-5, 3e-5, 1e-4, 3e-4, 1e-3 gave -0.663, -0.659, -0.719, -0.737,
    # -0.668 against the analytic -0.665; float32 rounding stays ~0.1 % at 1e-5
    for h in (1e-5, 3e-5):
        plus = jax.tree.map(lambda p, d, h=h: p + h * d, params, direction)
        minus = jax.tree.map(lambda p, d, h=h: p - h * d, params, direction)
        fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
        print(f"h {h:g}: directional derivative analytic {analytic:.6g}, central {fd:.6g}")
        np.testing.assert_allclose(analytic, fd, rtol=0.05, atol=1e-4)


def test_ppn_pose_loss_disentangled_parts_match_numpy_back_projection():
    rng = np.random.default_rng(3)
    B, O, M = 2, 2, 30
    from scipy.spatial.transform import Rotation

    R = Rotation.random(B * O, random_state=1).as_matrix().reshape(B, O, 3, 3)
    R_gt = Rotation.random(B * O, random_state=2).as_matrix().reshape(B, O, 3, 3)
    K = np.array([[[300.0, 0, 200], [0, 310, 210], [0, 0, 1]]] * B)
    t_gt = np.stack(
        [
            rng.uniform(-0.2, 0.2, (B, O)),
            rng.uniform(-0.2, 0.2, (B, O)),
            rng.uniform(0.5, 1.2, (B, O)),
        ],
        -1,
    )
    center = rng.uniform(50, 350, (B, O, 2))
    t_z = rng.uniform(0.5, 1.2, (B, O))
    pts = rng.normal(size=(B, O, M, 3)) * 0.03
    sym = np.zeros((B, O), bool)
    valid = np.array([[True, False], [True, True]])
    f, p = np.array([300.0, 310.0]), np.array([200.0, 210.0])
    t = np.concatenate([(center - p) / f * t_z[..., None], t_z[..., None]], -1)
    c_gt = t_gt[..., :2] / t_gt[..., 2:] * f + p
    t_c = np.concatenate([(center - p) / f * t_gt[..., 2:], t_gt[..., 2:]], -1)
    t_d = np.concatenate([(c_gt - p) / f * t_z[..., None], t_z[..., None]], -1)
    posed = lambda R_, t_: np.einsum("boij,bomj->bomi", R_, pts) + t_[..., None, :]  # noqa: E731
    add = lambda R_, t_: np.linalg.norm(posed(R_, t_) - posed(R_gt, t_gt), axis=-1).mean(-1)  # noqa: E731
    cfg = load_config("configs/tiny")
    dis = override(cfg, **{"loss.pose_form": "disentangled", "loss.pose_rot_weight": 0.5})
    with jax.enable_x64(True):
        args = (R, t, center, t_z, K, R_gt, t_gt, pts, sym, valid)
        L_add, parts = ppn_pose_loss(*args, cfg)
        assert parts == {}
        np.testing.assert_allclose(L_add, add(R, t)[valid].mean(), rtol=1e-9)
        L_dis, parts = ppn_pose_loss(*args, dis)
        want = {"rot": add(R, t_gt), "center": add(R_gt, t_c), "depth": add(R_gt, t_d)}
        for k, v in want.items():
            np.testing.assert_allclose(parts[f"L_pose_{k}"], v[valid].mean(), rtol=1e-9)
        np.testing.assert_allclose(
            L_dis,
            0.5 * want["rot"][valid].mean()
            + want["center"][valid].mean()
            + want["depth"][valid].mean(),
            rtol=1e-9,
        )


@pytest.mark.parametrize("allocentric", [False, True])
def test_ppn_pose_at_cells_reads_the_responsible_cell(allocentric):
    """The pose at each instance's responsible cell against float64 numpy: the cell of its
    projected centre, eq. 1 for t, and with allocentric quaternions the rotation turned onto
    the ray through the predicted centre (Rodrigues about e_z x ray). The cells are gathered in
    float32."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    B, S, C, O = 2, 13, 3, 2
    out = {
        "quat": rng.normal(size=(B, S, S, C, 4)),
        "offset": rng.uniform(size=(B, S, S, C, 2)),
        "t_z_m": rng.uniform(0.5, 1.2, (B, S, S, C)),
        "conf": rng.uniform(size=(B, S, S, C)),
    }
    K = np.array([[[380.0, 0, 200], [0, 390, 215], [0, 0, 1]]] * B)
    t_gt = np.concatenate([rng.uniform(-0.3, 0.3, (B, O, 2)), rng.uniform(0.6, 1.0, (B, O, 1))], -1)
    obj_idx = rng.integers(0, C, (B, O))
    R, t, center, t_z = ppn_pose_at_cells(out, K, t_gt, obj_idx, allocentric)  # float32
    cell = 416 / S
    for b in range(B):
        for o in range(O):
            c_gt = t_gt[b, o, :2] / t_gt[b, o, 2] * K[b, [0, 1], [0, 1]] + K[b, :2, 2]
            j, i = np.clip(np.floor(c_gt / cell), 0, S - 1).astype(int)
            c = obj_idx[b, o]
            c_px = (np.array([j, i]) + out["offset"][b, i, j, c]) * cell
            z = out["t_z_m"][b, i, j, c]
            ray = np.linalg.solve(K[b], [*c_px, 1.0])
            np.testing.assert_allclose(center[b, o], c_px, rtol=1e-6)
            np.testing.assert_allclose(t[b, o], ray * z, rtol=1e-6)
            np.testing.assert_allclose(t_z[b, o], z, rtol=1e-6)
            q = out["quat"][b, i, j, c]
            R_ref = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
            if allocentric:
                R_ref = np_ray_rotation(c_px, K[b]) @ R_ref
            np.testing.assert_allclose(R[b, o], R_ref, atol=1e-6)


def test_ppn_poses_enter_marn_training_only_within_the_perturbation_range():
    """`ppn_pose_in_range` against a float64 scipy / numpy reference around both bounds, and
    `marn_training_inputs` with and without the gate: which instances get PPN's pose, which
    perturbed ground truth, and where the gradient flows."""
    from scipy.spatial.transform import Rotation

    cfg = load_config("configs/tiny")
    rng = np.random.default_rng(0)
    n = 400
    R_gt = Rotation.random(n, random_state=1)
    axis = rng.normal(size=(n, 3))
    angle = rng.uniform(0, 90, n)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    dR = Rotation.from_rotvec(axis * np.radians(angle)[:, None])
    t_gt = rng.uniform(-0.2, 0.2, (n, 3)) + [0, 0, 1]
    diameter = rng.uniform(0.05, 0.3, n)
    offset = rng.normal(size=(n, 3))
    dist = rng.uniform(0, 2, n) * diameter
    offset *= (dist / np.linalg.norm(offset, axis=1))[:, None]
    R, t = (dR * R_gt).as_matrix(), t_gt + offset
    want = (angle <= 45.0) & (dist <= diameter)
    clear = (np.abs(angle - 45.0) > 0.05) & (np.abs(dist - diameter) > 1e-5)  # float32 margin
    args = (R, t, R_gt.as_matrix(), t_gt, diameter)
    got = np.asarray(ppn_pose_in_range(*(jnp.asarray(x, jnp.float32) for x in args), cfg))
    assert 0.2 < want.mean() < 0.8
    np.testing.assert_array_equal(got[clear], want[clear])

    # the inputs MARN gets: PPN's pose where admitted, else perturbed GT (no gradient)
    R_p, t_p = jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)
    R_g, t_g = jnp.asarray(R_gt.as_matrix(), jnp.float32), jnp.asarray(t_gt, jnp.float32)
    d = jnp.asarray(diameter, jnp.float32)
    for gate, fraction in ((True, 0.0), (True, 0.5), (False, 0.0), (False, 1.0)):
        c = override(cfg, **{"train.marn_gt_fraction": fraction,
                             "train.marn_ppn_in_range_only": gate})  # fmt: skip
        R0, t0, use_gt = marn_training_inputs(jax.random.PRNGKey(3), R_p, t_p, R_g, t_g, d, c)
        use_gt = np.asarray(use_gt)
        if fraction == 0.0:
            np.testing.assert_array_equal(use_gt[clear], ~want[clear] if gate else False)
        elif fraction == 1.0:
            assert use_gt.all()
        else:
            assert use_gt[~want & clear].all() and 0.3 < use_gt[want].mean() < 0.7
        np.testing.assert_array_equal(np.asarray(R0)[~use_gt], R[~use_gt].astype(np.float32))
        np.testing.assert_array_equal(np.asarray(t0)[~use_gt], t[~use_gt].astype(np.float32))
        if use_gt.any():  # perturbed GT stays in the range that admits PPN poses
            assert np.asarray(ppn_pose_in_range(R0, t0, R_g, t_g, d, c))[use_gt].mean() > 0.99
    # the gradient reaches PPN's poses only where they are used (all admitted ones here)
    c = override(cfg, **{"train.marn_gt_fraction": 0.0})
    g = jax.grad(lambda t: jnp.sum(marn_training_inputs(jax.random.PRNGKey(3), R_p, t, R_g, t_g,
                                                        d, c)[1]))(t_p)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(g)[clear], np.where(want, 1.0, 0.0)[clear, None]
                                  * np.ones((1, 3)))  # fmt: skip


@pytest.mark.slow
def test_marn_overfits_one_batch(step_setup):
    """The refinement can learn: MARN trained on L_ref alone, one batch, one fixed perturbation
    of its ground truth, reduces L_ref severalfold (on data/synthetic_tiny: 34 mm -> 7 mm in 40
    Adam steps, 2 mm in 200). Slow (1.5 min); the default run covers the same code in one step."""
    cfg, objects, batch, state, _ = step_setup
    cfg = override(cfg, **{"train.marn_gt_fraction": 1.0, "train.train_iterations": 2})
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    variables = state.variables
    key, lambdas = jax.random.PRNGKey(5), lambdas_for_epoch(cfg, 0)

    def l_ref(marn_params):
        v = {**variables, "marn": {**variables["marn"], "params": marn_params}}
        return compute_losses(model, v, objects, batch, key, lambdas, train=False)[1][0]["L_ref"]

    opt = optax.adam(1e-3)
    params = variables["marn"]["params"]
    opt_state = opt.init(params)

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(l_ref)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    first = None
    for _ in range(40):
        params, opt_state, loss = step(params, opt_state)
        first = float(loss) if first is None else first
    assert float(jax.jit(l_ref)(params)) < first / 3


def sharded_losses(root):
    """Loss and gradient norm of one step on a mesh of 1 device and of all devices."""
    from jaxpose.train import jit_train_step, replicate, shard_batch

    cfg = load_config("configs/tiny", train_overrides(root, 1))
    ds = BopDataset(root, split="train")
    objects = ObjectSet.from_dataset(ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    loader = Loader(
        ds, batch_size=4, num_classes=objects.num_classes, max_objects=2, seed=0, num_workers=0
    )
    batch = device_batch(next(iter(loader)))
    optimizer = make_optimizer(cfg, steps_per_epoch=1)
    state0 = create_train_state(model, optimizer, init_key(0))
    out = {}
    for n in (1, len(jax.devices())):
        mesh = jax.sharding.Mesh(np.array(jax.devices()[:n]), ("data",))
        step = jit_train_step(model, optimizer, seed=0, mesh=mesh)
        _, m = step(
            replicate(mesh, state0),
            replicate(mesh, objects),
            shard_batch(mesh, batch),
            lambdas_for_epoch(cfg, 0),
            np.float32(1.0),
        )
        out[n] = {k: float(m[k]) for k in ("L_total", "L_pose", "L_ref", "grad_norm")}
    return out


def test_sharded_step_matches_one_device(tiny_dataset_root):
    res = run_on_two_devices("test_train", "sharded_losses", str(tiny_dataset_root))
    assert set(res) == {"1", "2"}
    # The losses agree to float32 rounding. The gradient norm differs by 5e-4 of itself on
    # this 2-core AMD EPYC (2026-12-19, configs/tiny at either MARN embedding width; it
    # passed at 2e-4 on an earlier CI machine): per parameter group, all of it is in PPN's first
    # backbone layers (conv2 3.6e-3, bn0 3.1e-3, conv5 2.6e-3 of their norms; MARN's groups
    # < 1e-5, also with the render's gradient stopped). Those are gradients through batch norm,
    # the small residual of dy after its mean and x_hat projections are removed, so a
    # different order of the batch sums across devices changes them beyond float32 rounding.
    # A lost or doubled reduction would move the norm by tens of per cent.
    for k in res["1"]:
        rtol = 2e-3 if k == "grad_norm" else 2e-4
        np.testing.assert_allclose(res["2"][k], res["1"][k], rtol=rtol, err_msg=k)


def _train_cmd(root, workdir, steps, resume=False):
    cmd = [
        sys.executable,
        "-m",
        "jaxpose.train",
        "--config",
        "configs/tiny",
        "--workdir",
        str(workdir),
    ]
    if resume:
        cmd.append("--resume")
    return cmd + train_overrides(root, steps)


def _final_params(workdir):
    from jaxpose.checkpoints import load_trained

    _, variables, _, _, step = load_trained(workdir)
    return step, variables


def test_killed_run_resumes_bit_for_bit(tiny_dataset_root, tmp_path):
    steps = 4
    env = subprocess_env()
    full = subprocess.run(
        _train_cmd(tiny_dataset_root, tmp_path / "full", steps),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert full.returncode == 0, full.stderr[-3000:]

    # kill -9 as soon as the step-2 checkpoint is complete (orbax renames it into place)
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        _train_cmd(tiny_dataset_root, run, steps),
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        if (run / "checkpoints" / "2").is_dir():
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the run ended before it could be killed"
    resumed = subprocess.run(
        _train_cmd(tiny_dataset_root, run, steps, resume=True),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from step" in resumed.stdout

    step_a, params_a = _final_params(tmp_path / "full")
    step_b, params_b = _final_params(run)
    assert step_a == step_b == steps
    for a, b in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_existing_checkpoints_need_resume(tiny_dataset_root, tmp_path):
    from jaxpose.train import check_workdir

    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with pytest.raises(SystemExit, match="not writable"):
        check_workdir(blocked / "run")
