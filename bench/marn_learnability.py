"""Does MARN learn to refine? L_ref against L_ref_input while MARN alone trains on one batch.

MARN (PPN untouched) is trained with Adam on L_ref of one fixed batch of a dataset, from
perturbed ground truth only (`train.marn_gt_fraction=1`), with a new perturbation every step:
to lower L_ref below L_ref_input (the loss of its input poses) it must read the misalignment
from the crops; a constant output cannot do it. The ratio L_ref / L_ref_input per window of
steps, and on held-out perturbations at the end, is the answer (1.0: no refinement learned).

    python bench/marn_learnability.py --steps 300 --lr 1e-3 [--config configs/tiny]
        [--out bench/results/marn_learnability_cpu.json] [section.field=value ...]

Prints a table and writes JSON. With one fixed perturbation instead (`--fixed`) the same loop
is the overfit check of `tests/test_train.py::test_marn_overfits_one_batch`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
import optax

from jaxpose.config import load_config
from jaxpose.data.loader import Loader
from jaxpose.pipeline import ObjectSet, PoseModel
from jaxpose.train import (
    build_datasets,
    compute_losses,
    device_batch,
    init_key,
    lambdas_for_epoch,
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/tiny")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--window", type=int, default=50, help="steps per printed row")
    parser.add_argument("--held-out", type=int, default=20, help="perturbations scored at the end")
    parser.add_argument("--fixed", action="store_true", help="one fixed perturbation (overfit)")
    parser.add_argument("--out", default=None, help="JSON (default bench/results/...)")
    parser.add_argument("overrides", nargs="*", help="config overrides section.field=value")
    args = parser.parse_args(argv)
    out = Path(args.out or f"bench/results/marn_learnability_{jax.default_backend()}.json")

    overrides = ["train.marn_gt_fraction=1.0", "train.train_iterations=1", *args.overrides]
    cfg = load_config(args.config, overrides)
    ds, _ = build_datasets(cfg)  # the training split, generated if it is the synthetic one
    objects = ObjectSet.from_dataset(ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    loader = Loader(ds, batch_size=args.batch, num_classes=objects.num_classes,
                    max_objects=cfg.data.max_objects, seed=0, num_workers=0)  # fmt: skip
    batch = device_batch(next(iter(loader)))
    variables = model.init(init_key(0))
    marn = variables["marn"]
    opt = optax.adam(args.lr)
    lambdas = lambdas_for_epoch(cfg, 0)

    def losses(params, key):
        v = {**variables, "marn": {**marn, "params": params}}
        terms = compute_losses(model, v, objects, batch, key, lambdas, train=False)[1][0]
        return terms["L_ref"], terms["L_ref_input"]

    @jax.jit
    def step(params, opt_state, key):
        (l_ref, l_in), grads = jax.value_and_grad(losses, has_aux=True)(params, key)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, l_ref, l_in

    params, opt_state = marn["params"], opt.init(marn["params"])
    rows, window = [], []
    t0 = time.perf_counter()
    print(f"{'steps':>6} {'L_ref mm':>9} {'input mm':>9} {'ratio':>7} {'s':>6}")
    for i in range(args.steps):
        key = jax.random.PRNGKey(1000 if args.fixed else 1000 + i)
        params, opt_state, l_ref, l_in = step(params, opt_state, key)
        window.append((float(l_ref), float(l_in)))
        if (i + 1) % args.window == 0 or i + 1 == args.steps:
            w = np.asarray(window)
            rows.append({"steps": i + 1, "L_ref_m": float(w[:, 0].mean()),
                         "L_ref_input_m": float(w[:, 1].mean()),
                         "ratio": float(np.mean(w[:, 0] / w[:, 1]))})  # fmt: skip
            r = rows[-1]
            print(f"{r['steps']:>6} {1e3 * r['L_ref_m']:>9.1f} {1e3 * r['L_ref_input_m']:>9.1f} "
                  f"{r['ratio']:>7.3f} {time.perf_counter() - t0:>6.0f}", flush=True)  # fmt: skip
            window = []
    score = jax.jit(losses)
    held = np.asarray([[float(x) for x in score(params, jax.random.PRNGKey(5_000_000 + j))]
                       for j in range(args.held_out)])  # fmt: skip
    held_ratio = float(np.mean(held[:, 0] / held[:, 1]))
    print(f"held-out perturbations: ratio {held_ratio:.4f}, L_ref {1e3 * held[:, 0].mean():.1f} "
          f"mm, input {1e3 * held[:, 1].mean():.1f} mm")  # fmt: skip
    meta = {"config": args.config, "overrides": overrides, "steps": args.steps, "lr": args.lr,
            "batch": args.batch, "fixed": args.fixed, "backend": jax.default_backend(),
            "jax": jax.__version__}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows, "held_out_ratio": held_ratio}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
