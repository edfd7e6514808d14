"""Tracking vs detection per frame on a synthetic video: ADD(-S) per frame and cost per frame.

    python bench/track.py --checkpoint RUN [--frames 40] [--video data/video_240_f40] \
        [--methods detect hold marn1 marn2 marn2+fit10 fit10 ...] [--out PATH]

The video (`jaxpose.data.video`: the run's image size, 2 built-in objects on smooth
trajectories, depth and ground truth per frame) is generated on first use. Methods:
  detect        `make_estimator` on every frame (PPN + MARN, the run's iterations); each
                ground-truth object takes the best-scoring detection of its class
  hold          frame 0's ground-truth poses held still (no computation): how far the objects
                move, the floor any tracker must beat
  marn{T}       `make_tracker`, MARN T iterations per frame, colour tracking score (no depth)
  marn{T}+fit{K}  the same, then fit_pose K steps to the frame's depth (depth tracking score)
  fit{K}        fit_pose alone (MARN 0 iterations), depth
  *-det         any tracker started by detection instead of frame 0's ground truth
  *@THR         any tracker with re-detection threshold THR (@0: never on a low score; the
                step's cost without PPN)
Trackers start from frame 0's ground truth (`init_state`), the honest way to measure a tracker
whose PPN finds nothing; the ground truth is used for nothing else. ADD(-S) (ADD-S for
symmetric objects) is `jaxpose.metrics`, correct below 10 % of the diameter; an object no valid
slot tracks counts as wrong. Cost: median wall time of a call on one frame (the first call,
which compiles, apart), re-detections included where they happen; then, as a shared machine's
load changes between methods, every method once more on frame 1 without re-detection (plus
"detect" and the first tracker's step when it re-detects), called in turn `--cost-repeats`
times (`interleaved_ms_per_call` in the JSON).

Prints a table and writes JSON (default bench/results/track_<backend>.json) with every frame's
errors.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import device_name  # noqa: E402
from jaxpose import metrics  # noqa: E402
from jaxpose.checkpoints import load_trained  # noqa: E402
from jaxpose.data.bop import BopDataset  # noqa: E402
from jaxpose.data.video import VideoConfig, ensure_video  # noqa: E402
from jaxpose.pipeline import make_estimator  # noqa: E402
from jaxpose.track import THRESHOLD, init_state, make_tracker, read_depth  # noqa: E402

METHOD = re.compile(
    r"^(?:marn(?P<T>\d+))?(?:\+?fit(?P<K>\d+))?(?P<det>-det)?(?:@(?P<thr>[0-9.]+))?$"
)


def load_video(root: Path):
    """Frames (F, H, W, 3) uint8, depth (F, H, W) m, K, gt obj_id (n,), R (F, n, 3, 3), t."""
    ds = BopDataset(root, split="test")
    scene = root / "test" / "000000"
    cams = json.loads((scene / "scene_camera.json").read_text())
    frames, depth, R, t = [], [], [], []
    for i in range(len(ds)):
        s = ds[i]
        frames.append(s.rgb)
        depth.append(read_depth(scene / "depth" / f"{i:06d}.png", cams[str(i)]["depth_scale"]))
        R.append(s.instances.R)
        t.append(s.instances.t)
        obj_id = s.instances.obj_id
    return ds, np.stack(frames), np.stack(depth), s.K, obj_id, np.stack(R), np.stack(t)


def errors_of(pred_obj, pred_R, pred_t, pred_valid, gt_idx, gt_R, gt_t, points, sym):
    """ADD(-S) in metres of each ground-truth object (inf where no valid prediction of its
    class): the first valid slot of the class (detections are sorted by score)."""
    out = []
    for g, o in enumerate(gt_idx):
        slots = np.flatnonzero(pred_valid & (pred_obj == o))
        if not len(slots):
            out.append(np.inf)
            continue
        s = slots[0]
        fn = metrics.adds if sym[o] else metrics.add
        out.append(fn(pred_R[s], pred_t[s], gt_R[g], gt_t[g], points[o]))
    return np.asarray(out)


def run_method(name, cfg, variables, objects, video, threshold):
    ds, frames, depth, K, obj_id, R_gt, t_gt = video
    gt_idx = np.array([ds.obj_index(int(o)) for o in obj_id])
    points = np.asarray(objects.meshes.points, np.float64)
    sym = np.asarray(objects.symmetric, bool)
    d = cfg.pipeline.max_detections
    times, errs, redetections, scores = [], [], 0, []
    if name == "hold":
        for f in range(len(frames)):
            errs.append(
                errors_of(
                    gt_idx,
                    R_gt[0],
                    t_gt[0],
                    np.ones(len(gt_idx), bool),
                    gt_idx,
                    R_gt[f],
                    t_gt[f],
                    points,
                    sym,
                )
            )
        return {"errors_m": np.stack(errs), "s_per_frame": [0.0] * len(frames), "compile_s": 0.0}
    if name == "detect":
        estimate = make_estimator(variables, objects, K, cfg)
        for f in range(len(frames)):
            t0 = time.perf_counter()
            p = jax.tree.map(np.asarray, jax.device_get(estimate(frames[f][None])))
            times.append(time.perf_counter() - t0)
            errs.append(
                errors_of(
                    p.obj_idx[0], p.R[0], p.t[0], p.valid[0], gt_idx, R_gt[f], t_gt[f], points, sym
                )
            )
        return {"errors_m": np.stack(errs), "s_per_frame": times[1:], "compile_s": times[0]}
    m = METHOD.match(name)
    if m is None or (m["T"] is None and m["K"] is None):
        raise SystemExit(f"--methods: unknown method {name!r} (see the module docstring)")
    T, K_fit = int(m["T"] or 0), int(m["K"] or 0)
    threshold = float(m["thr"]) if m["thr"] else threshold
    track = make_tracker(variables, objects, K, cfg, T, K_fit, threshold=threshold)
    if m["det"]:
        state = init_state(d)
    else:
        state = init_state(d, gt_idx, R_gt[0], t_gt[0])
    for f in range(len(frames)):
        dep = depth[f] if K_fit else None
        t0 = time.perf_counter()
        state, out = track(state, frames[f], dep)
        out = jax.tree.map(np.asarray, jax.device_get(out))
        times.append(time.perf_counter() - t0)
        redetections += int(out.redetected)
        scores.append(out.score.tolist())
        errs.append(
            errors_of(out.obj_idx, out.R, out.t, out.valid, gt_idx, R_gt[f], t_gt[f], points, sym)
        )
    return {
        "errors_m": np.stack(errs),
        "s_per_frame": times[1:],
        "compile_s": times[0],
        "redetections": redetections,
        "scores": scores,
    }


def interleaved_costs(names, cfg, variables, objects, video, threshold, repeats):
    """Median ms of one call per method on frame 1, the methods called in turn `repeats` times
    (a shared machine's load then weighs on all alike): trackers from frame 0's ground truth,
    without re-detection, plus "detect" and "<first tracker> re-detecting" (the step when PPN
    runs)."""
    ds, frames, depth, K, obj_id, R_gt, t_gt = video
    gt_idx = np.array([ds.obj_index(int(o)) for o in obj_id])
    d = cfg.pipeline.max_detections
    calls = {}
    for name in names:
        if name == "hold" or "@" in name or name.endswith("-det"):
            continue  # no cost / the same step as the method without the suffix
        if name == "detect":
            estimate = make_estimator(variables, objects, K, cfg)
            calls[name] = lambda e=estimate: e(frames[1][None])
            continue
        m = METHOD.match(name)
        T, K_fit = int(m["T"] or 0), int(m["K"] or 0)
        track = make_tracker(variables, objects, K, cfg, T, K_fit, threshold=threshold)
        state = init_state(d, gt_idx, R_gt[0], t_gt[0])
        dep = depth[1] if K_fit else None
        calls[name] = lambda tr=track, s=state, dep=dep: tr(s, frames[1], dep)
        if len(calls) == 1 + ("detect" in calls):
            redetect = state.replace(needs_detect=np.asarray(True))
            calls[f"{name} re-detecting"] = lambda tr=track, s=redetect, dep=dep: tr(
                s, frames[1], dep
            )
    times = {k: [] for k in calls}
    for fn in calls.values():
        jax.block_until_ready(fn())
    for _ in range(repeats):
        for k, fn in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


def summarize(name, r, diam):
    e = r["errors_m"]  # (F, n)
    correct = e < 0.1 * diam[None]
    per_frame = correct.mean(1)
    finite = np.where(np.isfinite(e), e, np.nan)
    ms = 1e3 * np.median(r["s_per_frame"]) if len(r["s_per_frame"]) else 0.0
    return {
        "method": name,
        "add_s_acc": float(correct.mean()),
        "add_s_acc_last10": float(per_frame[-10:].mean()),
        "mean_err_mm": float(1e3 * np.nanmean(finite)) if np.isfinite(e).any() else None,
        "last_err_mm": float(1e3 * np.nanmean(finite[-1])) if np.isfinite(e[-1]).any() else None,
        "ms_per_frame": float(ms),
        "mean_ms_per_frame": float(1e3 * np.mean(r["s_per_frame"])) if r["s_per_frame"] else 0.0,
        "first_call_s": float(r["compile_s"]),
        "redetections": r.get("redetections"),
        "acc_per_frame": per_frame.tolist(),
        "err_mm_per_frame": (1e3 * e).tolist(),
        "scores": r.get("scores"),
    }


HEADER = (
    f"{'method':<15} {'ADD(-S)':>8} {'last 10':>8} {'mean err mm':>11} "
    f"{'last mm':>8} {'ms/frame':>9} {'re-det':>6} {'1st call s':>10}"
)


def fmt(s):
    f = lambda v, p=1: "-" if v is None else f"{v:.{p}f}"
    return (
        f"{s['method']:<15} {100 * s['add_s_acc']:>7.1f}% {100 * s['add_s_acc_last10']:>7.1f}% "
        f"{f(s['mean_err_mm']):>11} {f(s['last_err_mm']):>8} {s['ms_per_frame']:>9.1f} "
        f"{f(s['redetections'], 0):>6} {s['first_call_s']:>10.1f}"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="trained run folder")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--video", default=None, help="video dataset folder (generated)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--methods",
        nargs="+",
        default=[
            "detect",
            "hold",
            "marn1",
            "marn2",
            "fit10",
            "marn1+fit10",
            "marn2+fit10",
            "marn1+fit50",
        ],
    )
    parser.add_argument("--threshold", type=float, default=THRESHOLD)
    parser.add_argument(
        "--cost-repeats", type=int, default=20, help="interleaved timing calls per method (0: none)"
    )
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    cfg, variables, objects, _, step = load_trained(args.checkpoint)
    h, w = cfg.data.image_height, cfg.data.image_width
    vcfg = VideoConfig(
        num_frames=args.frames,
        num_objects=min(2, cfg.pipeline.max_detections),
        seed=args.seed,
        height=h,
        width=w,
    )
    root = Path(args.video or f"data/video_{h}_f{args.frames}_s{args.seed}")
    ensure_video(root, vcfg, progress=False)
    video = load_video(root)
    gt_idx = np.array([video[0].obj_index(int(o)) for o in video[4]])
    diam = np.asarray(objects.meshes.diameter, np.float64)[gt_idx]
    out = Path(args.out or f"bench/results/track_{jax.default_backend()}.json")
    print(
        f"device: {device_name()}, jax {jax.__version__}; video {root}: {args.frames} frames "
        f"{h}x{w}, objects {list(map(int, video[4]))}, diameters "
        f"{np.round(1e3 * diam).astype(int).tolist()} mm"
    )
    print(HEADER)
    rows = []
    for name in args.methods:
        r = run_method(name, cfg, variables, objects, video, args.threshold)
        rows.append(summarize(name, r, diam))
        print(fmt(rows[-1]), flush=True)
        meta = {
            "device": device_name(),
            "backend": jax.default_backend(),
            "jax": jax.__version__,
            "checkpoint": str(args.checkpoint),
            "step": step,
            "video": str(root),
            "video_config": vcfg.to_json(),
            "threshold": args.threshold,
            "diameters_m": diam.tolist(),
        }
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    if args.cost_repeats:
        costs = interleaved_costs(
            [r["method"] for r in rows],
            cfg,
            variables,
            objects,
            video,
            args.threshold,
            args.cost_repeats,
        )
        print(f"cost of one call (ms, median of {args.cost_repeats}, methods interleaved):")
        for k, v in costs.items():
            print(f"  {k:<28} {v:8.1f}")
        data = json.loads(out.read_text())
        data["interleaved_ms_per_call"] = costs
        out.write_text(json.dumps(data, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    cv2.setNumThreads(1)
    main()
