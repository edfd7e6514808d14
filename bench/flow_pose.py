"""How good must MARN's flow be for the pose solved from it (`pipeline.pose_update="flow"`)?

On held-out images (as bench/marn_learnability.py: `--score val` or `test`), each ground-truth
pose perturbed as in training (fixed keys), then `--iterations` times: crop, render, a flow
render -> real, `flow_pose.pose_from_flow`. The flow is, per row of the table:
  true            the exact flow of the two poses (`objective.rendered_true_flow`), on its
                  valid (visible) pixels: the ceiling of the approach;
  true, shrink s, noise n
                  (1 - s) x the true flow + a smooth Gaussian field of std n px per component
                  (drawn at 1/8 of the crop, bilinearly upsampled), on every rendered pixel:
                  what a flow net that underestimates motion and errs smoothly would give;
  net             the config's FlowNetS (e.g. `train.init_from=runs/flow_x` from
                  `python -m jaxpose.pretrain_flow`, with the matching `model.marn_flow_width`).
Each row with depth solved and, with `--no-depth` rows too, with t_z kept.

    python bench/flow_pose.py --config configs/tiny --score val --val-scenes 4 --score-images 96 \
        [--net] [section.field=value ...]

Prints the ratio L_ref / L_ref_input per iteration, ADD(-S) at 10 % of the diameter, and the
final image-plane / depth errors (% of the diameter) and rotation error (deg); writes JSON
with every iteration's (`bench.common.summarize_errors`, index 0 the perturbed input).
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    add_learnability_args,
    learnability_setup,
    pose_error_parts,
    summarize_errors,
)
from jaxpose import compile_options  # noqa: E402
from jaxpose.checkpoints import graft_pretrained, init_key  # noqa: E402
from jaxpose.config import load_config  # noqa: E402
from jaxpose.flow_pose import pose_from_flow  # noqa: E402
from jaxpose.objective import rendered_true_flow, training_perturbation  # noqa: E402
from jaxpose.pipeline import real_crops  # noqa: E402
from renderers import render  # noqa: E402

NOISE_ROWS = ((0.0, 0.0), (0.3, 0.0), (0.5, 0.0), (0.0, 1.0), (0.0, 2.0), (0.0, 4.0), (0.3, 2.0))


def run_fn(cfg, objects, model, flownet_vars, iterations, source, shrink, noise, solve_depth):
    """jitted (batch, key) -> `pose_error_parts` of each stage, (T + 1, N) arrays (stage 0
    the perturbed input), valid (N,), diameter (N,)."""
    size = cfg.pipeline.crop_size
    flownet = model.marn.flownet()

    @compile_options.jit
    def run(batch, key):
        obj_idx, R, t = batch["obj_idx"], batch["R"], batch["t"]
        b, d = obj_idx.shape
        n = b * d
        idx = obj_idx.reshape(n)
        diameter = objects.meshes.diameter[obj_idx]
        R_c, t_c = training_perturbation(key, R, t, diameter, cfg)
        R_c, t_c = R_c.reshape(n, 3, 3), t_c.reshape(n, 3)
        pts = objects.meshes.points[obj_idx].reshape(n, -1, 3)
        sym = objects.symmetric[idx]
        R_g, t_g = R.reshape(n, 3, 3), t.reshape(n, 3)

        stages = [(R_c, t_c)]
        for it in range(iterations):
            real, K_crop, _ = real_crops(
                batch["image"], batch["K"], R_c.reshape(b, d, 3, 3), t_c.reshape(b, d, 3),
                objects.meshes.bbox_min[obj_idx], objects.meshes.bbox_max[obj_idx], cfg,
            )  # fmt: skip
            image = render(objects.meshes, idx, R_c, t_c, K_crop, height=size, width=size)
            weight = None
            if source == "net":
                flow = flownet.apply(flownet_vars, image.rgb, real, train=False)
            else:
                flow, valid = rendered_true_flow(
                    objects, idx, image.depth, K_crop, R_c, t_c, R_g, t_g
                )
                weight = valid.astype(jnp.float32)
                if shrink or noise:
                    k = jax.random.fold_in(key, 1 + it)
                    coarse = noise * jax.random.normal(k, (n, size // 8, size // 8, 2))
                    field = jax.image.resize(coarse, (n, size, size, 2), "linear")
                    flow, weight = (1.0 - shrink) * flow + field, None
            R_c, t_c, _ = pose_from_flow(
                image.depth, K_crop, R_c, t_c, flow, weight, solve_depth=solve_depth
            )
            stages.append((R_c, t_c))
        R_s, t_s = (jnp.stack(x) for x in zip(*stages, strict=True))  # (T + 1, N, ...)
        errors = pose_error_parts(R_s, t_s, R_g, t_g, pts, sym)
        return errors, batch["obj_valid"].reshape(n), diameter.reshape(n)

    return run


def score(run, batches) -> dict:
    """`summarize_errors` of every stage over the batches' valid instances."""
    outs = [jax.device_get(run(b, jax.random.PRNGKey(10_000 + k))) for k, b in enumerate(batches)]
    keep = np.concatenate([o[1] for o in outs])
    errors = {
        name: np.concatenate([o[0][name] for o in outs], axis=1)[:, keep] for name in outs[0][0]
    }
    return summarize_errors(errors, np.concatenate([o[2] for o in outs])[keep])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_learnability_args(parser, score_every=0)  # (no training here: --score-every unused)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--net", action="store_true", help="also the config's FlowNetS")
    parser.add_argument("--no-depth", action="store_true", help="also rows with t_z kept")
    args = parser.parse_intermixed_args(argv)  # overrides may sit between options
    out = Path(args.out or f"bench/results/flow_pose_{jax.default_backend()}.json")
    cfg = load_config(args.config, args.overrides)
    setup = learnability_setup(cfg, args)
    variables = setup.model.init(init_key(cfg.train.seed))
    if cfg.train.init_from:
        variables, _ = graft_pretrained(variables, cfg.train.init_from)
    marn = variables["marn"]
    flownet_vars = {"params": marn["params"]["flownet"]}
    if "flownet" in marn.get("batch_stats", {}):
        flownet_vars["batch_stats"] = marn["batch_stats"]["flownet"]

    rows = [("true", s, nz) for s, nz in NOISE_ROWS] + ([("net", 0.0, 0.0)] if args.net else [])
    results = []
    print(f"{'flow':<24} {'depth':>6} {'ratio per iteration':>24} {'ADD(-S) % in..last':>20} "
          f"{'lat %':>6} {'depth %':>7} {'rot':>5}")  # fmt: skip
    for solve_depth in (True, False) if args.no_depth else (True,):
        for source, shrink, noise in rows:
            t0 = time.perf_counter()
            run = run_fn(
                cfg, setup.objects, setup.model, flownet_vars, args.iterations, source, shrink,
                noise, solve_depth,
            )  # fmt: skip
            s = score(run, setup.score_batches)
            name = source if source == "net" or not (shrink or noise) else (
                f"true, shrink {shrink:g}, noise {noise:g}")  # fmt: skip
            s |= {"flow": name, "shrink": shrink, "noise_px": noise, "solve_depth": solve_depth}
            results.append(s)
            print(f"{name:<24} {'solved' if solve_depth else 'kept':>6} "
                  f"{' '.join(f'{r:.3f}' for r in s['ratio']):>24} "
                  f"{s['add_s_acc'][0]:>6.1f}..{s['add_s_acc'][-1]:<6.1f}       "
                  f"{s['lateral_pct'][-1]:>6.1f} {s['depth_pct'][-1]:>7.1f} "
                  f"{s['rot_deg'][-1]:>5.1f}"
                  f"   ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    meta = setup.meta | {"iterations": args.iterations, "init_from": cfg.train.init_from}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": results}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
