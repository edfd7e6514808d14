"""Evaluation with the standard protocol: ADD(-S), 2D-Proj, ADD-S AUC per object and stage.

    python -m jaxpose.evaluate --checkpoint runs/tiny [--split test] [--iterations N]
    python -m jaxpose.evaluate --checkpoint runs/v1 runs/v2 runs/v3 runs/v4 \
        --labels v1 v2 v3 v4 --out eval/ablation          # the paper's ablation table
    python -m jaxpose.evaluate --checkpoint runs/tiny --init perturbed-gt   # MARN alone

Each evaluation writes its own folder, `CHECKPOINT/eval/<init>_it<T>` (e.g. `eval/ppn_it2`,
`eval/perturbed-gt_it4`; `_<split>` and `_step<N>` are added where --split / --step name
them) unless --out names one, so a second evaluation does not replace the first;
`python -m jaxpose.plots --run CHECKPOINT` draws every one it finds there.

`evaluate_dataset` runs the estimator over a BOP split and scores PPN alone (stage 0) and the
pose after each refinement iteration (stages 1..T). Matching follows the BOP convention: for
each ground-truth instance, the highest-scoring not-yet-used valid estimate of the same object
in that image; an instance with none is a miss (infinite error: counted wrong, 0 in the AUC).
Every valid estimate, matched or not, goes to the BOP results CSV.

Tables (paper layout): LINEMOD / Occlusion / synthetic report ADD(-S) at 10% of the diameter and
2D-Proj at 5 px; YCB-Video adds ADD-S AUC, ADD(-S) AUC (0 to 10 cm) and ADD(-S) < 2 cm. The
stages of one run are printed side by side; several checkpoints as the ablation table.

Timing: the first image is run once before the loop (compilation, reported as `compile_s`);
`fps` is images per second of the estimator call alone (image on the host -> poses on the
host), without reading files; the BOP CSV's `time` is that call's time for each image.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxpose import compile_options, metrics
from jaxpose.bop_results import BopEstimate, result_filename, write_bop_results
from jaxpose.checkpoints import load_trained
from jaxpose.objective import training_perturbation
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel, jitted_estimator, refine

# Metric columns (keys of metrics.METRIC_LABELS) of each benchmark's tables (paper, Sec. 4).
DATASET_METRICS: dict[str, tuple[str, ...]] = {
    "lm": ("add_s_acc", "proj2d_acc"),
    "lmo": ("add_s_acc", "proj2d_acc"),
    "synthetic": ("add_s_acc", "proj2d_acc"),
    "ycbv": ("add_s_2cm_acc", "adds_auc", "add_s_auc", "proj2d_acc"),
}
# The ablation table's two numbers: ADD(-S) < 2 cm and AUC on YCB-V; ADD and 2D-Proj elsewhere.
ABLATION_METRICS: dict[str, tuple[str, ...]] = {
    "ycbv": ("add_s_2cm_acc", "add_s_auc"),
}
DEFAULT_ABLATION_METRICS = ("add_s_acc", "proj2d_acc")
# What each MARN variant uses (paper, Table "ablation"): flow vectors, visual features, attention.
VARIANT_COMPONENTS: dict[int, tuple[str, str, str]] = {
    1: ("-", "yes", "-"),
    2: ("yes", "yes", "-"),
    3: ("yes", "yes", "single"),
    4: ("yes", "yes", "multiple"),
}


def match_instances(
    gt_obj_idx: np.ndarray, est_obj_idx: np.ndarray, est_score: np.ndarray, est_valid: np.ndarray
) -> np.ndarray:
    """For each GT instance (n,) the index of its estimate among D, or -1 (miss).

    Greedy by descending score among valid estimates of the same object, each used once.
    """
    match = np.full(len(gt_obj_idx), -1, np.int64)
    used = np.zeros(len(est_obj_idx), bool)
    order = np.argsort(-np.asarray(est_score), kind="stable")
    for g, obj in enumerate(gt_obj_idx):
        for e in order:
            if est_valid[e] and not used[e] and est_obj_idx[e] == obj:
                match[g] = e
                used[e] = True
                break
    return match


def stage_names(iterations: int, first: str = "PPN") -> list[str]:
    return [first] + [f"iter {k}" for k in range(1, iterations + 1)]


def dataset_kind(dataset: Any) -> str:
    """ "lm", "lmo", "ycbv" or "synthetic" (also for a BOP folder without a preset)."""
    preset = getattr(dataset, "preset", None)
    return preset.name if preset is not None else "synthetic"


def subset_indices(n_total: int, max_images: int | None) -> np.ndarray:
    """Indices of at most `max_images` samples spread evenly over the split (all if None), so
    a short periodic evaluation sees every scene rather than the first one only."""
    if max_images is None or max_images >= n_total:
        return np.arange(n_total)
    if max_images <= 0:
        return np.zeros(0, np.int64)
    return np.unique(np.linspace(0, n_total - 1, max_images).round().astype(np.int64))


def evaluate_predictions(
    predict: Callable[[Any], Any],
    samples: Sequence[Any],
    eval_objects: Sequence[metrics.EvalObject],
    iterations: int,
    metric_keys: Sequence[str] = DEFAULT_ABLATION_METRICS,
    progress: bool = False,
    warmup: bool = True,
    first_stage: str = "PPN",
) -> dict[str, Any]:
    """The evaluation loop, for any estimator.

    predict(sample) -> Poses-like with numpy fields obj_idx, score, valid (1, D) and
      R_iters (1, D, T + 1, 3, 3), t_iters (1, D, T + 1, 3) metres, obj_idx indexing
      `eval_objects`. samples: a sequence of `data.bop.Sample` (a BopDataset or a list).
    Returns the dict documented in `evaluate_dataset`.
    """
    names = stage_names(iterations, first_stage)
    obj_ids = [o.obj_id for o in eval_objects]
    index_of = {o: k for k, o in enumerate(obj_ids)}
    accs = {s: metrics.MetricAccumulator(eval_objects) for s in names}
    estimates: dict[str, list[BopEstimate]] = {s: [] for s in names}
    compile_s = 0.0
    if warmup and len(samples):
        t0 = time.perf_counter()
        predict(samples[0])
        compile_s = time.perf_counter() - t0
    seconds = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(samples), desc="evaluate", dynamic_ncols=True)
    for i in range(len(samples)):
        sample = samples[i]
        t0 = time.perf_counter()
        poses = predict(sample)
        dt = time.perf_counter() - t0
        seconds += dt
        obj_idx = np.asarray(poses.obj_idx)[0]
        score = np.asarray(poses.score, np.float64)[0]
        valid = np.asarray(poses.valid, bool)[0]
        R_iters = np.asarray(poses.R_iters, np.float64)[0]
        t_iters = np.asarray(poses.t_iters, np.float64)[0]
        if R_iters.shape[1] != len(names):
            raise ValueError(
                f"predict returned {R_iters.shape[1]} stages, expected {len(names)} "
                f"(PPN + {iterations} iterations)"
            )
        gt_ids = np.asarray(sample.instances.obj_id, np.int64).reshape(-1)
        unknown = [int(o) for o in gt_ids if int(o) not in index_of]
        if unknown:
            raise ValueError(
                f"scene {sample.scene_id} image {sample.im_id}: objects {unknown} are not among "
                f"the evaluated objects {obj_ids}"
            )
        gt_idx = np.array([index_of[int(o)] for o in gt_ids], np.int64)
        match = match_instances(gt_idx, obj_idx, score, valid)
        found = match >= 0
        e = np.maximum(match, 0)
        for k, s in enumerate(names):
            if len(gt_ids):
                accs[s].update(
                    gt_ids,
                    R_iters[e, k],
                    t_iters[e, k],
                    sample.instances.R,
                    sample.instances.t,
                    sample.K,
                    found=found,
                )
            for d in np.flatnonzero(valid):
                estimates[s].append(
                    BopEstimate(
                        scene_id=int(sample.scene_id),
                        im_id=int(sample.im_id),
                        obj_id=int(obj_ids[int(obj_idx[d])]),
                        score=float(score[d]),
                        R=R_iters[d, k],
                        t_m=t_iters[d, k],
                        time_s=dt,
                    )
                )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(fps=f"{(i + 1) / max(seconds, 1e-9):.2f}")
    if bar is not None:
        bar.close()
    n = len(samples)
    tables = {s: accs[s].table() for s in names}
    errors = {s: {o.obj_id: accs[s].errors(o.obj_id) for o in eval_objects} for s in names}
    fps = n / seconds if seconds > 0 else 0.0
    summary = summarize(tables, fps)
    return {
        "tables": tables,
        "summary": summary,
        "text": render_stages(tables, metric_keys),
        "fps": fps,
        "images": n,
        "seconds": seconds,
        "compile_s": compile_s,
        "stages": names,
        "metrics": tuple(metric_keys),
        "errors": errors,
        "estimates": estimates,
        "object_names": {o.obj_id: o.name for o in eval_objects},
    }


def summarize(tables: Mapping[str, metrics.EvalTable], fps: float) -> dict[str, float]:
    """Flat scalars for the training log: the object-mean of each metric per stage, and fps."""
    keys = {
        "ADD(-S)": "add_s_acc",
        "2D-Proj": "proj2d_acc",
        "ADD(-S)<2cm": "add_s_2cm_acc",
        "ADD-S_AUC": "adds_auc",
    }
    out = {}
    for s, t in tables.items():
        for label, attr in keys.items():
            out[f"{s.replace(' ', '')}/{label}"] = getattr(t.mean, attr)
    out["fps"] = fps
    return out


def evaluate_dataset(
    model: PoseModel,
    variables: Any,
    objects: ObjectSet,
    dataset: Any,
    max_images: int | None = None,
    iterations: int | None = None,
    progress: bool = False,
    init: str = "ppn",
    perturb_seed: int = 0,
) -> dict[str, Any]:
    """Score the estimator on `dataset` (a BopDataset whose obj_ids are the ObjectSet's order).

    max_images: evaluate at most this many images, spread evenly over the split.
    init: "ppn" (the method: PPN's detections, then refinement) or "perturbed-gt" (MARN alone,
    the DeepIM-style diagnostic: every ground-truth pose perturbed as in training, by
    train.perturb_* of the config, seeded per image by `perturb_seed`, then refined; stage 0
    is the perturbed input, so the table shows what refinement does, whatever PPN can).
    Returns a dict with "tables" {stage: metrics.EvalTable}; "summary": flat scalars for
    logging (object-mean ADD(-S), 2D-Proj, ADD(-S) < 2 cm, ADD-S AUC per stage, fps); "text":
    the stages side by side in the paper's layout; "fps", "images", "seconds" (estimator time),
    "compile_s"; "stages" (names); "metrics" (the dataset's table columns); "errors"
    {stage: {obj_id: {"add", "adds", "add_s", "proj"} arrays, inf = miss}} for the curves;
    "estimates" {stage: [BopEstimate]} every valid estimate, for the BOP results CSV;
    "object_names" {obj_id: name}.
    """
    iterations = model.cfg.pipeline.iterations if iterations is None else iterations
    eval_objects = objects_info(dataset, objects)
    samples = _Subset(dataset, subset_indices(len(dataset), max_images))
    if init == "ppn":
        run = jitted_estimator(model, iterations)

        def predict(sample):
            K = np.asarray(sample.K, np.float32)
            return jax.device_get(run(variables, objects, K, np.asarray(sample.rgb)[None]))

        first = "PPN"
    elif init == "perturbed-gt":
        index_of = {o.obj_id: k for k, o in enumerate(eval_objects)}
        predict = _perturbed_gt_predictor(
            model, variables, objects, index_of, iterations, perturb_seed
        )
        first = "perturbed GT"
    else:
        raise ValueError(f"init: expected 'ppn' or 'perturbed-gt', got {init!r}")
    kind = dataset_kind(dataset)
    return evaluate_predictions(
        predict,
        samples,
        eval_objects,
        iterations,
        metric_keys=DATASET_METRICS.get(kind, DEFAULT_ABLATION_METRICS),
        progress=progress,
        first_stage=first,
    )


@functools.cache
def _jitted_perturb_and_refine(model: PoseModel, iterations: int):
    @compile_options.jit
    def run(marn_vars, objects, image, K, R, t, obj_idx, key):
        diameter = objects.meshes.diameter[obj_idx]
        R0, t0 = training_perturbation(key, R, t, diameter, model.cfg)
        return refine(model, marn_vars, objects, image, K, R0, t0, obj_idx, iterations)

    return run


def _perturbed_gt_predictor(model, variables, objects, index_of, iterations, seed):
    """predict(sample) for init="perturbed-gt": one slot per GT instance, padded to a power of
    two (few compiled shapes); padding slots are invalid."""
    run = _jitted_perturb_and_refine(model, iterations)

    def predict(sample):
        inst = sample.instances
        n = len(inst.obj_id)
        d = 1 << max(n - 1, 0).bit_length()
        idx = np.zeros((1, d), np.int32)
        R = np.broadcast_to(np.eye(3, dtype=np.float32), (1, d, 3, 3)).copy()
        t = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (1, d, 1))
        idx[0, :n] = [index_of[int(o)] for o in inst.obj_id]
        R[0, :n] = inst.R
        t[0, :n] = inst.t
        image = np.asarray(sample.rgb, np.float32)[None] / 255.0
        K = np.asarray(sample.K, np.float32)[None]
        key = jax.random.fold_in(
            jax.random.fold_in(jax.random.PRNGKey(seed), int(sample.scene_id)), int(sample.im_id)
        )
        ref = jax.device_get(run(variables["marn"], objects, image, K, R, t, idx, key))
        valid = np.asarray(ref.valid).reshape(1, d) & (np.arange(d) < n)[None]
        return types.SimpleNamespace(
            obj_idx=idx,
            score=valid.astype(np.float32),
            valid=valid,
            R_iters=np.asarray(ref.R_iters).reshape(1, d, iterations + 1, 3, 3),
            t_iters=np.asarray(ref.t_iters).reshape(1, d, iterations + 1, 3),
        )

    return predict


class _Subset:
    def __init__(self, dataset: Any, indices: np.ndarray):
        self.dataset, self.indices = dataset, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Any:
        return self.dataset[int(self.indices[i])]


def objects_info(dataset: Any, objects: ObjectSet) -> list[metrics.EvalObject]:
    """Per object of `dataset.obj_ids`: model points, diameter (m), symmetry for the metrics."""
    points = np.asarray(objects.meshes.points, np.float64)
    diam = np.asarray(objects.meshes.diameter, np.float64)
    sym = np.asarray(objects.symmetric, bool)
    if len(dataset.obj_ids) != points.shape[0]:
        raise ValueError(
            f"dataset has {len(dataset.obj_ids)} objects {tuple(dataset.obj_ids)}, the model's "
            f"ObjectSet {points.shape[0]}: evaluate on the objects the model was trained on"
        )
    out = []
    for o, obj_id in enumerate(dataset.obj_ids):
        info = dataset.models_info[obj_id]
        syms = np.asarray(getattr(info, "symmetries_discrete", np.zeros((0, 4, 4))), np.float64)
        out.append(
            metrics.EvalObject(
                name=getattr(info, "name", None) or f"obj_{int(obj_id):02d}",
                obj_id=int(obj_id),
                points_m=points[o],
                diameter_m=float(diam[o]),
                symmetric=bool(sym[o]),
                symmetries=list(syms.reshape(-1, 4, 4)),
            )
        )
    return out


# ----------------------------------------------------------------------------- tables


def render_stages(
    tables: Mapping[str, metrics.EvalTable],
    metric_keys: Sequence[str] = DEFAULT_ABLATION_METRICS,
    markdown: bool = False,
) -> str:
    """One run: the object-mean of each metric per stage (rows PPN, iter 1, ...), then for each
    metric the per-object table with the stages side by side."""
    blocks = [render_means(tables, metric_keys, markdown=markdown, row_title="Stage")]
    blocks += [metrics.render_comparison(tables, metric=m, markdown=markdown) for m in metric_keys]
    return "\n\n".join(blocks + symmetric_note(tables.values(), markdown))


SYMMETRIC_NOTE = (
    "* symmetric object: ADD(-S) uses ADD-S (mean distance to the nearest model point), 2D-Proj "
    "the best of its listed symmetries"
)


def symmetric_note(tables: Iterable[metrics.EvalTable], markdown: bool = False) -> list[str]:
    """[the footnote explaining the `*` after object names] if a table has a symmetric
    object, else []."""
    if not any(r.symmetric for t in tables for r in t.objects):
        return []
    return ["\\" + SYMMETRIC_NOTE if markdown else SYMMETRIC_NOTE]  # a bare * starts a list


def render_means(
    tables: Mapping[str, metrics.EvalTable],
    metric_keys: Sequence[str],
    markdown: bool = False,
    row_title: str = "Method",
    extra: Mapping[str, Sequence[str]] | None = None,
    extra_header: Sequence[str] = (),
) -> str:
    """Rows = tables (stages or runs), columns = optional extra cells then the object-mean of
    each metric, e.g. the paper's "Method | ADD(-S) | 2D-Proj" summaries."""
    for m in metric_keys:
        if m not in metrics.METRIC_LABELS:
            raise ValueError(f"metric {m!r} unknown; choose from {list(metrics.METRIC_LABELS)}")
    header = [row_title, *extra_header, "N", *(metrics.METRIC_LABELS[m] for m in metric_keys)]
    rows = []
    for name, t in tables.items():
        cells = list((extra or {}).get(name, ()))
        rows.append(
            [name, *cells, str(t.pooled.count), *(_fmt(getattr(t.mean, m)) for m in metric_keys)]
        )
    return metrics._grid(header, rows, markdown, rule_before=0)


def _fmt(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.1f}"


@dataclasses.dataclass
class RunResult:
    """One evaluated checkpoint: its label, folder, step, config and `evaluate_dataset` dict."""

    label: str
    checkpoint: str
    step: int
    cfg: Any
    dataset: str
    split: str
    result: dict[str, Any]

    @property
    def final_stage(self) -> str:
        return self.result["stages"][-1]


def render_ablation(runs: Sequence[RunResult], markdown: bool = False) -> str:
    """Several checkpoints side by side, as the paper's ablation table: one row per run with the
    MARN variant's components and the object-mean metrics after the last iteration; then the
    per-object tables of those final stages, one column per run."""
    kind = runs[0].dataset
    keys = ABLATION_METRICS.get(kind, DEFAULT_ABLATION_METRICS)
    finals = {r.label: r.result["tables"][r.final_stage] for r in runs}
    extra = {}
    for r in runs:
        v = int(r.cfg.model.variant)
        flow, visual, attn = VARIANT_COMPONENTS.get(v, ("?", "?", "?"))
        if v == 4:
            attn = f"multiple ({r.cfg.model.num_attention_maps})"
        extra[r.label] = [str(v), flow, visual, attn, r.final_stage]
    head = ["Variant", "Flow vectors", "Visual features", "Attention maps", "Stage"]
    blocks = [render_means(finals, keys, markdown, "Run", extra, head)]
    blocks += [metrics.render_comparison(finals, metric=m, markdown=markdown) for m in keys]
    return "\n\n".join(blocks + symmetric_note(finals.values(), markdown))


# ----------------------------------------------------------------------------- files


def _json_safe(x: Any) -> Any:
    """NaN / inf -> None (JSON has neither), numpy -> python, recursively."""
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run_record(run: RunResult) -> dict[str, Any]:
    """The JSON record of one run: metadata, summary and every stage's table."""
    r = run.result
    return _json_safe(
        {
            "label": run.label,
            "checkpoint": run.checkpoint,
            "step": run.step,
            "config": run.cfg.name,
            "variant": run.cfg.model.variant,
            "dataset": run.dataset,
            "split": run.split,
            "iterations": len(r["stages"]) - 1,
            "images": r["images"],
            "fps": r["fps"],
            "seconds": r["seconds"],
            "compile_s": r["compile_s"],
            "device": jax.devices()[0].device_kind,
            "summary": r["summary"],
            "tables": {s: t.to_dict() for s, t in r["tables"].items()},
        }
    )


def errors_record(runs: Sequence[RunResult]) -> dict[str, Any]:
    """Per-instance errors for the curves: {label: {stage: {object name: {"adds", "add_s",
    "proj"}}}} with None for a miss; read by `jaxpose.plots`."""
    out: dict[str, Any] = {}
    for run in runs:
        names = run.result["object_names"]
        per_stage = {}
        for s, by_obj in run.result["errors"].items():
            per_stage[s] = {
                names[o]: {k: e[k] for k in ("adds", "add_s", "proj")}
                for o, e in by_obj.items()
                if len(e["add"])
            }
        out[run.label] = per_stage
    return _json_safe(out)


def write_outputs(runs: Sequence[RunResult], out: Path, all_stages: bool = False) -> list[Path]:
    """results.json, results.md, errors.json and one BOP CSV per run (final stage; every stage
    with all_stages) under `out`. Returns the written paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    md = []
    if len(runs) > 1:
        md += ["# Ablation (last iteration of each run)", "", render_ablation(runs, True), ""]
    for run in runs:
        r = run.result
        md += [
            f"# {run.label}: {run.checkpoint} (step {run.step}), {run.dataset} {run.split}",
            "",
            f"{r['images']} images, {r['fps']:.2f} fps, {len(r['stages']) - 1} iterations",
            "",
            render_stages(r["tables"], r["metrics"], markdown=True),
            "",
        ]
        stages = r["stages"] if all_stages else [run.final_stage]
        for s in stages:
            method = run.label if s == run.final_stage else f"{run.label}-{s.replace(' ', '')}"
            name = result_filename(method, run.dataset, run.split.replace("_", "-"))
            paths.append(write_bop_results(out / name, r["estimates"][s]))
    results = {"runs": [run_record(r) for r in runs]}
    for name, text in (
        ("results.json", json.dumps(results, indent=1)),
        ("results.md", "\n".join(md)),
        ("errors.json", json.dumps(errors_record(runs))),
    ):
        (out / name).write_text(text)
        paths.append(out / name)
    return paths


# ----------------------------------------------------------------------------- CLI


def default_out(
    checkpoint: str | Path,
    init: str,
    runs: Sequence[RunResult],
    split: str | None = None,
    step: int | None = None,
) -> Path:
    """CHECKPOINT/eval/<init>_it<T>[_<split>][_step<N>]: one folder per kind of evaluation (T:
    the iterations run, the config's unless --iterations says otherwise; the split and the step
    only where --split / --step name them), so `--init perturbed-gt` and `--init ppn`, or two
    splits or steps, do not overwrite each other."""
    name = f"{init}_it{len(runs[0].result['stages']) - 1}"
    if split:
        name += f"_{split}"
    if step is not None:
        name += f"_step{step}"
    return Path(checkpoint) / "eval" / name


def eval_dataset_for(cfg: Any, test_ds: Any, args: argparse.Namespace) -> Any:
    """The split to evaluate: the run's held-out split unless --dataset-root / --split /
    --targets / --min-visib say otherwise (same objects, in the model's order; no masks)."""
    from jaxpose.data.bop import BopDataset

    root = Path(args.dataset_root) if args.dataset_root else Path(test_ds.root)
    if not root.is_dir():
        raise FileNotFoundError(f"--dataset-root {root} is not a folder")
    return BopDataset(
        root,
        split=args.split or test_ds.split,
        obj_ids=test_ds.obj_ids,
        preset=test_ds.preset,
        targets_file=args.targets,
        load_masks=False,
        min_visib_fract=args.min_visib,
    )


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.evaluate",
        description="Score trained runs with ADD(-S), 2D-Proj (and YCB-V's AUC / 2 cm) per object "
        "and refinement stage; write JSON, Markdown and BOP results CSVs.",
    )
    p.add_argument("--checkpoint", nargs="+", required=True, help="run folder(s) of jaxpose.train")
    p.add_argument("--labels", nargs="+", default=None, help="one label per checkpoint")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    p.add_argument("--dataset-root", default=None, help="BOP dataset folder (default the run's)")
    p.add_argument("--split", default=None, help="split folder (default the run's held-out one)")
    p.add_argument("--targets", default=None, help="targets JSON inside the dataset root, e.g. "
                   "test_targets_bop19.json")  # fmt: skip
    p.add_argument("--min-visib", type=float, default=0.0, help="drop less visible instances")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations")
    p.add_argument("--init", choices=("ppn", "perturbed-gt"), default="ppn",
                   help="what refinement starts from: PPN's detections (the method) or ground "
                   "truth perturbed as in training (MARN alone)")  # fmt: skip
    p.add_argument("--perturb-seed", type=int, default=0, help="seed of --init perturbed-gt")
    p.add_argument("--max-images", type=int, default=None, help="at most this many (spread)")
    p.add_argument("--out", default=None, help="output folder (default "
                   "CHECKPOINT/eval/<init>_it<iterations>[_<split>][_step<N>], "
                   "e.g. eval/ppn_it2)")  # fmt: skip
    p.add_argument("--all-stages", action="store_true", help="a BOP CSV for every stage")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.labels is not None and len(args.labels) != len(args.checkpoint):
        p.error(f"--labels: {len(args.labels)} labels for {len(args.checkpoint)} checkpoints")
    labels = args.labels or [Path(c).resolve().name for c in args.checkpoint]
    if len(set(labels)) != len(labels):
        p.error(f"labels must be distinct, got {labels} (pass --labels)")
    args.labels = labels
    if args.iterations is not None and args.iterations < 0:
        p.error("--iterations must be >= 0")
    if args.max_images is not None and args.max_images < 1:
        p.error("--max-images must be >= 1")
    for c in args.checkpoint:
        if not Path(c).is_dir():
            p.error(f"--checkpoint: folder {c} does not exist")
    return p, args


def main(argv: Sequence[str] | None = None) -> list[RunResult]:
    parser, args = parse_args(argv)
    runs = []
    for ckpt, label in zip(args.checkpoint, args.labels, strict=True):
        try:
            cfg, variables, objects, test_ds, step = load_trained(ckpt, args.step)
            dataset = eval_dataset_for(cfg, test_ds, args)
        except (FileNotFoundError, ValueError, RuntimeError) as e:
            parser.error(f"--checkpoint {ckpt}: {e}")
        model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
        print(
            f"{label}: {ckpt} step {step}, {dataset.root} {dataset.split}: {len(dataset)} images",
            file=sys.stderr,
            flush=True,
        )
        result = evaluate_dataset(
            model,
            variables,
            objects,
            dataset,
            max_images=args.max_images,
            iterations=args.iterations,
            progress=not args.no_progress,
            init=args.init,
            perturb_seed=args.perturb_seed,
        )
        run = RunResult(label, str(ckpt), step, cfg, dataset_kind(dataset), dataset.split, result)
        runs.append(run)
        print(
            f"\n== {label} ({result['images']} images, {result['fps']:.2f} fps on "
            f"{jax.devices()[0].device_kind}, compile {result['compile_s']:.1f} s)\n"
        )
        print(result["text"], flush=True)
    if len(runs) > 1:
        print("\n== ablation (last iteration)\n")
        print(render_ablation(runs))
    out = (
        Path(args.out)
        if args.out
        else default_out(args.checkpoint[0], args.init, runs, args.split, args.step)
    )
    paths = write_outputs(runs, out, all_stages=args.all_stages)
    print("\nwrote " + ", ".join(str(p) for p in paths))
    return runs


def cli() -> None:
    """The `jaxpose-evaluate` console script: `main` without its return value, which the
    script's wrapper would hand to sys.exit (printed, exit status 1)."""
    main()


if __name__ == "__main__":
    main()
