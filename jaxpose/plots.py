"""Curves as PNG files: accuracy vs threshold (ADD-S, 0 to 10 cm) and training curves.

    python -m jaxpose.plots --run runs/tiny --out runs/tiny/plots     # metrics.jsonl (+ eval/)
    python -m jaxpose.plots --eval eval/ablation --out eval/ablation   # errors.json of evaluate

Inputs: a run's `metrics.jsonl` (one JSON object a line: {"step", "split": "train" | "eval",
scalar keys...}, written by `jaxpose.train`) and the `errors.json` that `jaxpose.evaluate`
writes ({label: {stage: {object: {"adds", "add_s", "proj"}}}}, null for a missed instance).

matplotlib is optional: it is imported on first plot, with a clear error if missing. Figures are
made with `matplotlib.figure.Figure` (no pyplot), so no global backend or state is touched.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxpose.metrics import vocap_auc

# One colour per stage (PPN, iter 1, iter 2, ...), also per run; tests look for them in the PNGs.
STAGE_COLORS = ("#7f7f7f", "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
_SKIP_TRAIN_KEYS = ("epoch", "finite")


def _figure(**kwargs):
    try:
        from matplotlib.figure import Figure
    except ImportError as e:
        raise ImportError(
            "jaxpose.plots needs matplotlib, which is not installed: pip install matplotlib"
        ) from e
    return Figure(**kwargs)


def _errors_array(errors: Sequence[float | None]) -> np.ndarray:
    """Errors as float64 with None / NaN (a miss) as inf."""
    e = np.asarray([math.inf if v is None else float(v) for v in errors], np.float64)
    return np.where(np.isnan(e), math.inf, e)


def accuracy_curve(
    errors: Sequence[float | None], max_threshold: float = 0.1, num: int = 201
) -> tuple[np.ndarray, np.ndarray]:
    """Share of instances with error < threshold, thresholds 0 to max_threshold.

    errors: per-instance errors (metres for ADD / ADD-S), None or inf for a miss.
    Returns thresholds (num,) and accuracy (num,) in [0, 1] (0 where there are no errors).
    """
    if num < 2 or not max_threshold > 0:
        raise ValueError(f"need num >= 2 and max_threshold > 0, got {num}, {max_threshold}")
    e = _errors_array(errors)
    thresholds = np.linspace(0.0, max_threshold, num)
    if e.size == 0:
        return thresholds, np.zeros(num)
    acc = np.mean(e[None, :] < thresholds[:, None], axis=1)
    return thresholds, acc


def plot_accuracy_curves(
    curves: Mapping[str, Mapping[str, Sequence[float | None]]],
    path: str | os.PathLike,
    metric_label: str = "ADD-S",
    max_threshold: float = 0.1,
    title: str = "",
) -> Path:
    """One panel per object plus "All objects" (instances pooled), one line per series.

    curves: {series (a stage or a run): {object name: errors (m), None = miss}}. The legend
    gives each series' VOCap AUC (as the YCB-Video tables). Returns the PNG path.
    """
    objects: list[str] = []
    for by_obj in curves.values():
        objects += [o for o in by_obj if o not in objects]
    panels = [*objects, "All objects"]
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = _figure(figsize=(3.2 * cols, 2.8 * rows), dpi=100)
    for p, name in enumerate(panels):
        ax = fig.add_subplot(rows, cols, p + 1)
        for k, (series, by_obj) in enumerate(curves.items()):
            if name == "All objects":
                errs = [v for o in by_obj.values() for v in o]
            elif name in by_obj:
                errs = list(by_obj[name])
            else:
                continue
            thr, acc = accuracy_curve(errs, max_threshold)
            auc = 100.0 * vocap_auc(_errors_array(errs), max_threshold)
            ax.plot(
                thr * 100.0,
                acc * 100.0,
                color=STAGE_COLORS[k % len(STAGE_COLORS)],
                lw=1.5,
                label=f"{series} ({auc:.1f})",
            )
        ax.set_title(name, fontsize=9)
        ax.set_xlim(0, max_threshold * 100.0)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.set_xlabel(f"{metric_label} threshold (cm)", fontsize=8)
        ax.set_ylabel("accuracy (%)", fontsize=8)
        ax.legend(fontsize=6, title="AUC", title_fontsize=6, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# ----------------------------------------------------------------------------- training log


def read_metrics_jsonl(
    path: str | os.PathLike,
) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """`metrics.jsonl` -> {split: {key: (steps (n,), values (n,))}}, sorted by step.

    Non-numeric values are skipped; a line that is not a JSON object with "step" is an error
    that names the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training log {path} does not exist")
    raw: dict[str, dict[str, list[tuple[float, float]]]] = {}
    with open(path) as fh:
        for n, line in enumerate(fh, start=1):
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not valid JSON ({e})") from None
            if not isinstance(row, dict) or "step" not in row:
                raise ValueError(f"{path}:{n}: expected an object with a 'step' key")
            split = str(row.get("split", "train"))
            for k, v in row.items():
                if k in ("step", "split") or isinstance(v, bool) or not isinstance(v, int | float):
                    continue
                raw.setdefault(split, {}).setdefault(k, []).append((float(row["step"]), float(v)))
    out = {}
    for split, keys in raw.items():
        out[split] = {}
        for k, pairs in keys.items():
            a = np.asarray(sorted(pairs), np.float64)
            out[split][k] = (a[:, 0], a[:, 1])
    return out


def _plot_series(ax, series: Mapping[str, tuple[np.ndarray, np.ndarray]], log: bool) -> None:
    for k, (name, (x, y)) in enumerate(series.items()):
        ok = np.isfinite(y) & ((y > 0) if log else True)
        ax.plot(x[ok], y[ok], color=STAGE_COLORS[k % len(STAGE_COLORS)], lw=1.2, label=name,
                marker="o" if ok.sum() < 3 else None, ms=3)  # fmt: skip
    if log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("step", fontsize=8)
    ax.legend(fontsize=6)


def plot_training_curves(
    log: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], out_dir: str | os.PathLike
) -> list[Path]:
    """PNGs from a parsed training log: train_losses.png (the L_* terms, log scale),
    train_stats.png (other train scalars, one panel each) and eval_metrics.png (one panel per
    metric, one line per stage). Files without data are not written. Returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    train = log.get("train", {})
    losses = {k: v for k, v in train.items() if k.startswith("L_")}
    if losses:
        fig = _figure(figsize=(6, 4), dpi=100)
        ax = fig.add_subplot(1, 1, 1)
        _plot_series(
            ax, losses, log=all(np.all(v[1][np.isfinite(v[1])] > 0) for v in losses.values())
        )
        ax.set_title("training losses", fontsize=9)
        fig.tight_layout()
        fig.savefig(out_dir / "train_losses.png")
        written.append(out_dir / "train_losses.png")
    stats = {k: v for k, v in train.items() if k not in losses and k not in _SKIP_TRAIN_KEYS}
    if stats:
        written.append(_panels(stats, out_dir / "train_stats.png", "training", group=False))
    ev = log.get("eval", {})
    if ev:
        written.append(_panels(ev, out_dir / "eval_metrics.png", "evaluation", group=True))
    return written


def _panels(series, path: Path, title: str, group: bool) -> Path:
    """One panel per key; with group, keys "stage/metric" share the metric's panel."""
    panels: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for k, v in series.items():
        stage, _, metric = k.rpartition("/")
        if group and stage:
            panels.setdefault(metric, {})[stage] = v
        else:
            panels.setdefault(k, {})[k] = v
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = _figure(figsize=(3.6 * cols, 2.8 * rows), dpi=100)
    for p, (name, s) in enumerate(panels.items()):
        ax = fig.add_subplot(rows, cols, p + 1)
        _plot_series(ax, s, log=False)
        ax.set_title(name, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


# ----------------------------------------------------------------------------- CLI


def read_errors(path: str | os.PathLike) -> dict[str, Any]:
    """The errors.json of `jaxpose.evaluate` ({label: {stage: {object: {...}}}})."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"evaluation errors {path} do not exist (run jaxpose.evaluate)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected {{label: {{stage: {{object: errors}}}}}}")
    return data


def plot_evaluation(errors: Mapping[str, Any], out_dir: Path, metric: str = "adds") -> list[Path]:
    """accuracy_<label>.png per run (stages as lines) and, for several runs, accuracy_runs.png
    (the last stage of each run as lines)."""
    label = {"adds": "ADD-S", "add_s": "ADD(-S)"}[metric]
    written = []
    finals = {}
    for run, stages in errors.items():
        curves = {s: {o: e[metric] for o, e in objs.items()} for s, objs in stages.items()}
        written.append(
            plot_accuracy_curves(curves, out_dir / f"accuracy_{run}.png", label, title=str(run))
        )
        last = list(curves)[-1]
        finals[f"{run} {last}"] = curves[last]
    if len(errors) > 1:
        written.append(plot_accuracy_curves(finals, out_dir / "accuracy_runs.png", label))
    return written


def main(argv: Sequence[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.plots",
        description="Training curves (metrics.jsonl) and accuracy-threshold curves as PNG.",
    )
    p.add_argument("--run", default=None, help="training run folder (reads metrics.jsonl, and "
                   "eval/errors.json if present)")  # fmt: skip
    p.add_argument("--eval", default=None, help="output folder of jaxpose.evaluate")
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.add_argument("--metric", choices=("adds", "add_s"), default="adds",
                   help="error of the accuracy curves: ADD-S (default) or ADD(-S)")  # fmt: skip
    args = p.parse_args(argv)
    if args.run is None and args.eval is None:
        p.error("give --run and/or --eval")
    out = Path(args.out)
    written: list[Path] = []
    try:
        if args.run is not None:
            run = Path(args.run)
            if not run.is_dir():
                raise FileNotFoundError(f"run folder {run} does not exist")
            written += plot_training_curves(read_metrics_jsonl(run / "metrics.jsonl"), out)
            if args.eval is None and (run / "eval" / "errors.json").is_file():
                written += plot_evaluation(
                    read_errors(run / "eval" / "errors.json"), out, args.metric
                )
        if args.eval is not None:
            written += plot_evaluation(
                read_errors(Path(args.eval) / "errors.json"), out, args.metric
            )
    except (FileNotFoundError, ValueError, ImportError) as e:
        p.error(str(e))
    print("wrote " + ", ".join(str(w) for w in written))
    return written


if __name__ == "__main__":
    main()
