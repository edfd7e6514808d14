"""Does MARN learn to refine? Trained on the training split, scored on images it never saw.

MARN alone (PPN does not run: `compute_losses(ppn=False)`) trains on fresh batches of the
training split (augmented as the config says), from perturbed ground truth only, on the
objective of `jaxpose.objective` (gamma L_ref + kappa L_orth + the config's L_update and L_flow
weights: the MARN terms of `train.py`'s with `train.marn_gt_fraction=1`), with BatchNorm in
training mode and the optimiser and schedule of `checkpoints.make_optimizer`. Every
`--score-every` steps it scores held-out images (`--score val`: the last `--val-scenes` scenes
of the training split, which training then leaves out; `--score test`: the test split) in
inference mode: each ground-truth pose perturbed as in training with fixed keys, then refined.
The answer is
ratio = L_ref / L_ref_input per iteration (1.0: no refinement learned) and ADD(-S) accuracy
(10 % of the diameter) of the perturbed input and after each iteration.

    python bench/marn_learnability.py --config configs/tiny --minutes 30 --score test
        [--out bench/results/marn_learnability_cpu.json] [section.field=value ...]

`--anneal-by-time` runs the cosine of `train.schedule` over the `--minutes` budget of wall
clock instead of over `train.steps` (the rows' "lr_factor"), so that a time cap, as in the GPU
sweeps where several runs share a card, ends each run's schedule whatever its step rate.

Prints a table per score and writes JSON (rewritten after each score, so a run that is cut
off keeps what it measured).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    add_learnability_args,
    anneal_by_time_config,
    learnability_setup,
    lr_factor,
    pose_error_parts,
    summarize_errors,
)
from jaxpose import compile_options  # noqa: E402
from jaxpose.checkpoints import graft_pretrained, init_key, make_optimizer  # noqa: E402
from jaxpose.config import load_config  # noqa: E402
from jaxpose.objective import (  # noqa: E402
    compute_losses,
    device_batch,
    lambdas_for_epoch,
    orth_scale,
    training_perturbation,
)
from jaxpose.pipeline import PoseModel, refine  # noqa: E402


def score_fn(model: PoseModel, iterations: int):
    """jitted (marn_vars, objects, batch, key) -> per-stage errors, valid (N,), diameter (N,).

    The errors are a dict of (T + 1, N) arrays, stage 0 the perturbed input: "dist" ADD(-S) m,
    and its parts: "lateral" m (the image-plane error, |t_xy / t_z - t_xy* / t_z*| t_z*),
    "depth" m (|t_z - t_z*|) and "rot" deg; and (1, N) "oracle_*": ADD(-S) m of the input with
    its image-plane error, its translation error, or its image-plane and rotation errors
    removed.
    """

    @compile_options.jit
    def run(marn_vars, objects, batch, key):
        obj_idx, R, t = batch["obj_idx"], batch["R"], batch["t"]
        diameter = objects.meshes.diameter[obj_idx]
        R0, t0 = training_perturbation(key, R, t, diameter, model.cfg)
        ref = refine(
            model, marn_vars, objects, batch["image"], batch["K"], R0, t0, obj_idx, iterations
        )
        n = obj_idx.size
        pts = objects.meshes.points[obj_idx].reshape(n, -1, 3)
        sym = objects.symmetric[obj_idx].reshape(n)
        R_g, t_g = R.reshape(n, 3, 3), t.reshape(n, 3)
        R_it = jnp.moveaxis(ref.R_iters, 1, 0)  # (T + 1, N, 3, 3)
        t_it = jnp.moveaxis(ref.t_iters, 1, 0)  # (T + 1, N, 3)
        errors = pose_error_parts(R_it, t_it, R_g, t_g, pts, sym)
        # the input with parts of its error removed: what a perfect refinement of only those
        # parts would score (the image-plane part: the true centre at the input's depth)
        R_in, t_in = R_it[0], t_it[0]
        t_lat = jnp.concatenate([t_g[:, :2] / t_g[:, 2:] * t_in[:, 2:], t_in[:, 2:]], -1)
        oracle = {
            "lateral": (R_in, t_lat),
            "translation": (R_in, t_g),
            "lateral_rotation": (R_g, t_lat),
        }
        for k, (R_o, t_o) in oracle.items():  # (1, N)
            errors[f"oracle_{k}"] = pose_error_parts(R_o, t_o, R_g, t_g, pts, sym)["dist"][None]
        valid = batch["obj_valid"].reshape(n) & ref.valid
        return errors, valid, diameter.reshape(n)

    return run


def score(run, marn_vars, objects, batches) -> dict:
    """Per stage (index 0 = the perturbed input): mean ADD(-S) (L_ref_m), its ratio to the
    input's, ADD(-S) accuracy at 10 % of the diameter, and the mean lateral / depth error in %
    of the diameter and the mean rotation error in degrees (what is and is not learned); the
    oracle ratios of `score_fn`'s oracle poses (what removing one part alone can give)."""
    parts, valids, diams = [], [], []
    for k, batch in enumerate(batches):
        e, v, diam = jax.device_get(run(marn_vars, objects, batch, jax.random.PRNGKey(10_000 + k)))
        parts.append(e), valids.append(v), diams.append(diam)
    keep = np.concatenate(valids)
    e = {name: np.concatenate([p[name] for p in parts], axis=1)[:, keep] for name in parts[0]}
    out = summarize_errors(e, np.concatenate(diams)[keep])
    l_in = max(out["L_ref_m"][0], 1e-12)
    # the ratio a refinement that removed only those parts of the input's error would get
    out["oracle_ratio"] = {k[len("oracle_") :]: float(v.mean() / l_in)
                           for k, v in e.items() if k.startswith("oracle_")}  # fmt: skip
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_learnability_args(parser, score_every=250)
    parser.add_argument("--iterations", type=int, default=2, help="iterations when scoring")
    args = parser.parse_intermixed_args(argv)  # overrides may sit between options
    out = Path(args.out or f"bench/results/marn_learnability_{jax.default_backend()}.json")

    cfg = load_config(args.config, ["train.marn_gt_fraction=1.0", *args.overrides])
    try:
        cfg = anneal_by_time_config(cfg, args)
    except ValueError as e:
        parser.error(str(e))
    setup = learnability_setup(cfg, args)
    objects, model, loader = setup.objects, setup.model, setup.loader
    score_batches, n_steps, steps_per_epoch = (
        setup.score_batches,
        setup.n_steps,
        setup.steps_per_epoch,
    )
    optimizer = make_optimizer(cfg, steps_per_epoch, "marn")
    variables = model.init(init_key(cfg.train.seed))
    if cfg.train.init_from:  # e.g. a FlowNetS from `python -m jaxpose.pretrain_flow`
        variables, _ = graft_pretrained(variables, cfg.train.init_from)
    opt_state = optimizer.init(variables["marn"]["params"])

    @compile_options.jit
    def step(marn, opt_state, batch, i, scale):
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), i)

        def loss_fn(params):
            v = {**variables, "marn": {**marn, "params": params}}
            total, (terms, new_vars) = compute_losses(
                model, v, objects, batch, key, lambdas_for_epoch(cfg, 0),
                train=True, orth_scale=orth_scale(cfg, i), ppn=False,
            )  # fmt: skip
            return total, (terms, new_vars["marn"])

        (_, (terms, new_marn)), grads = jax.value_and_grad(loss_fn, has_aux=True)(marn["params"])
        updates, opt_state = optimizer.update(grads, opt_state, marn["params"])
        updates = jax.tree.map(lambda u: scale * u, updates)  # lr_factor: --anneal-by-time
        new_marn = {**new_marn, "params": optax.apply_updates(marn["params"], updates)}
        return new_marn, opt_state, terms

    run = score_fn(model, args.iterations)
    marn = variables["marn"]
    meta = setup.meta
    rows, scores, window = [], [], []

    def do_score(i: int, elapsed: float) -> None:
        s = score(run, marn, objects, score_batches) | {"steps": i, "s": elapsed}
        scores.append(s)
        ratios = " ".join(f"{r:.3f}" for r in s["ratio"])
        accs = " ".join(f"{a:5.1f}" for a in s["add_s_acc"])
        parts = "  ".join(
            f"{name} " + "/".join(f"{x:.1f}" for x in s[key])
            for name, key in (("lat%", "lateral_pct"), ("depth%", "depth_pct"), ("rot", "rot_deg"))
        )
        print(f"  score @ {i:>5} ({s['instances']} inst, {args.score}): ratio {ratios}   "
              f"ADD(-S) input..iter {accs}   {parts}", flush=True)  # fmt: skip
        if i == 0:
            oracle = ", ".join(f"{k} {v:.3f}" for k, v in s["oracle_ratio"].items())
            print(f"  ratio if only these parts of the input's error were removed: {oracle}")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows, "scores": scores}, indent=1))

    print(f"{'steps':>6} {'L_ref mm':>9} {'input mm':>9} {'ratio':>7} {'L_upd':>7} "
          f"{'L_flow':>7} {'peak':>7} {'s':>6}")  # fmt: skip
    t0 = time.perf_counter()
    do_score(0, 0.0)
    it, i = iter(loader), 0
    while i < n_steps and time.perf_counter() - t0 < 60 * args.minutes:
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        lr = lr_factor(args, time.perf_counter() - t0)  # --anneal-by-time, else 1
        marn, opt_state, terms = step(marn, opt_state, device_batch(batch), i, lr)
        i += 1
        window.append({**{k: float(v) for k, v in terms.items()}, "lr_factor": lr})
        if i % args.window == 0:
            w = {k: float(np.mean([r.get(k, np.nan) for r in window])) for k in window[0]}
            w["ratio"] = float(np.mean([r["L_ref"] / max(r["L_ref_input"], 1e-12) for r in window]))
            rows.append({"steps": i, **w})
            print(f"{i:>6} {1e3 * w['L_ref']:>9.1f} {1e3 * w['L_ref_input']:>9.1f} "
                  f"{w['ratio']:>7.3f} {w.get('L_update', 0):>7.3f} {w.get('L_flow', 0):>7.4f} "
                  f"{w.get('attention_peak', 0):>7.1f} {time.perf_counter() - t0:>6.0f}",
                  flush=True)  # fmt: skip
            window = []
        if i % args.score_every == 0:
            do_score(i, time.perf_counter() - t0)
    if not scores or scores[-1]["steps"] != i:
        do_score(i, time.perf_counter() - t0)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
