"""Evaluation with the standard protocol: ADD(-S), 2D-Proj, ADD-S AUC per object and stage.

`evaluate_dataset` runs the estimator over a BOP split and scores PPN alone (stage 0) and the
pose after each refinement iteration (stages 1..T). Matching follows the BOP convention: for
each ground-truth instance, the highest-scoring not-yet-used valid estimate of the same object
in that image; an instance with none is a miss (infinite error: counted wrong, 0 in the AUC).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from jaxpose import metrics
from jaxpose.pipeline import ObjectSet, PoseModel, estimate_poses


def match_instances(
    gt_obj_idx: np.ndarray, est_obj_idx: np.ndarray, est_score: np.ndarray, est_valid: np.ndarray
) -> np.ndarray:
    """For each GT instance (n,) the index of its estimate among D, or -1 (miss).

    Greedy by descending score among valid estimates of the same object, each used once.
    """
    match = np.full(len(gt_obj_idx), -1, np.int64)
    used = np.zeros(len(est_obj_idx), bool)
    order = np.argsort(-est_score, kind="stable")
    for g, obj in enumerate(gt_obj_idx):
        for e in order:
            if est_valid[e] and not used[e] and est_obj_idx[e] == obj:
                match[g] = e
                used[e] = True
                break
    return match


def stage_names(iterations: int) -> list[str]:
    return ["PPN"] + [f"iter {k}" for k in range(1, iterations + 1)]


def evaluate_dataset(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    dataset: Any,
    max_images: int | None = None,
    iterations: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Score the estimator on `dataset` (a BopDataset). Returns a dict with

    "tables": {stage name: metrics table}, "summary": flat scalars for logging (mean ADD(-S)
    and 2D-Proj per stage), "text": the tables rendered in the paper's layout, "fps".
    """
    iterations = model.cfg.pipeline.iterations if iterations is None else iterations
    names = stage_names(iterations)
    infos = objects_info(dataset, objects)
    accs = {s: metrics.Accumulator(infos) for s in names}
    run = _jitted_estimator(model, iterations)
    points = np.asarray(objects.meshes.points, np.float64)
    obj_ids = list(dataset.obj_ids)
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    seconds = 0.0
    indices = range(n)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="evaluate")
    for i in indices:
        sample = dataset[i]
        image = np.asarray(sample.rgb, np.float32)[None] / 255.0
        K = np.asarray(sample.K, np.float32)[None]
        t0 = time.perf_counter()
        poses = jax.device_get(run(variables, objects, image, K))
        seconds += time.perf_counter() - t0
        gt_idx = np.array([obj_ids.index(int(o)) for o in sample.instances.obj_id], np.int64)
        match = match_instances(gt_idx, poses.obj_idx[0], poses.score[0], poses.valid[0])
        for g, e in enumerate(match):
            o = int(gt_idx[g])
            R_g = np.asarray(sample.instances.R[g], np.float64)
            t_g = np.asarray(sample.instances.t[g], np.float64)
            for k, s in enumerate(names):
                if e < 0:
                    accs[s].add_miss(o)
                else:
                    R_e = np.asarray(poses.R_iters[0, e, k], np.float64)
                    t_e = np.asarray(poses.t_iters[0, e, k], np.float64)
                    accs[s].add(o, R_e, t_e, R_g, t_g, points[o], np.asarray(sample.K, np.float64))
    tables = {s: accs[s].table() for s in names}
    summary = {}
    for s in names:
        key = s.replace(" ", "")
        summary[f"{key}/ADD(-S)"] = tables[s].mean.add_s
        summary[f"{key}/2D-Proj"] = tables[s].mean.proj2d
    fps = n / seconds if seconds > 0 else 0.0
    summary["fps"] = fps
    text = metrics.render_tables(tables)
    return {"tables": tables, "summary": summary, "text": text, "fps": fps, "images": n}


def objects_info(dataset: Any, objects: ObjectSet) -> list[metrics.ObjectInfo]:
    """Per object: id, name, diameter (m), symmetric flag, discrete symmetries (k, 4, 4) m."""
    out = []
    diam = np.asarray(objects.meshes.diameter, np.float64)
    sym = np.asarray(objects.symmetric, bool)
    for o, obj_id in enumerate(dataset.obj_ids):
        info = dataset.models_info[obj_id]
        out.append(
            metrics.ObjectInfo(
                obj_id=int(obj_id),
                name=getattr(info, "name", None) or f"obj_{int(obj_id):02d}",
                diameter_m=float(diam[o]),
                symmetric=bool(sym[o]),
                symmetries=np.asarray(info.symmetries_discrete, np.float64).reshape(-1, 4, 4),
            )
        )
    return out


_CACHE: dict[Any, Any] = {}


def _jitted_estimator(model: PoseModel, iterations: int):
    key = (model, iterations)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(
            lambda v, o, img, K: estimate_poses(model, v, o, img, K, iterations)
        )
    return _CACHE[key]
