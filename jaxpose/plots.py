"""Curves as PNG files: accuracy vs threshold (ADD-S, 0 to 10 cm) and training curves.

    python -m jaxpose.plots --run runs/tiny --out runs/tiny/plots   # metrics.jsonl + all of eval/
    python -m jaxpose.plots --run runs/tiny --eval ppn_it2 --out runs/tiny/plots  # one of them
    python -m jaxpose.plots --eval eval/ablation --out eval/ablation   # errors.json of evaluate

Inputs: a run's `metrics.jsonl` (one JSON object a line: {"step", "split": "train" | "eval",
scalar keys...}, written by `jaxpose.train`) and the `errors.json` that `jaxpose.evaluate`
writes ({label: {stage: {object: {"adds", "add_s", "proj"}}}}, null for a missed instance),
one per evaluation folder: `RUN/eval/<init>_it<T>/` (or the `--out` of evaluate; a run's older
single `RUN/eval/errors.json` is read too, named "eval").

Files: train_losses.png (loss terms, log scale, and L_ref / L_ref_input: below 1 the refinement
improves its input poses), train_stats.png, eval_metrics.png (the periodic evaluation over
training steps, and by stage at the last one); per evaluation E and run L accuracy_E_L.png
(stages as lines), accuracy_E_runs.png for an evaluation of several runs, and
accuracy_evaluations.png (the last stage of each) when several evaluations are drawn.

matplotlib is optional: it is imported on first plot, with a clear error if missing. Figures are
made with `matplotlib.figure.Figure` (no pyplot), so no global backend or state is touched.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxpose.metrics import vocap_auc

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# One colour per stage (PPN, iter 1, iter 2, ...), also per run; tests look for them in the PNGs.
STAGE_COLORS = ("#7f7f7f", "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
                "#e377c2", "#17becf", "#bcbd22")  # fmt: skip
# Line styles and markers cycled with the colours, so curves lying on each other stay apart.
LINE_STYLES = ("-", "--", "-.", ":")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")
_SKIP_TRAIN_KEYS = ("epoch", "finite")
# Units of the y axes (keys of metrics.jsonl; the eval keys are "stage/metric").
_UNITS = {"ADD(-S)": "%", "2D-Proj": "%", "ADD(-S)<2cm": "%", "ADD-S_AUC": "%", "fps": "images/s"}
AUC_NOTE = (
    "AUC: the YCB-Video toolbox's VOCap (as in the tables). It counts each instance from the "
    "threshold just below its error, so it exceeds the area under the drawn curve by up to "
    "100/n points; 'area' is that area where the two differ by 1 point or more."
)


def _figure(**kwargs) -> Figure:
    try:
        from matplotlib.figure import Figure
    except ImportError as e:
        raise ImportError(
            "jaxpose.plots needs matplotlib, which is not installed: pip install matplotlib"
        ) from e
    return Figure(**kwargs)


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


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


def curve_area(errors: Sequence[float | None], max_threshold: float = 0.1) -> float:
    """Area under `accuracy_curve` over [0, max_threshold], divided by max_threshold, in
    [0, 1]: an instance with error e < max_threshold counts from e on, so it adds
    (max_threshold - e) / max_threshold; misses add 0. No instances -> 0."""
    e = _errors_array(errors)
    if e.size == 0:
        return 0.0
    return float(np.mean(np.clip(max_threshold - e, 0.0, None)) / max_threshold)


def plot_accuracy_curves(
    curves: Mapping[str, Mapping[str, Sequence[float | None]]],
    path: str | os.PathLike,
    metric_label: str = "ADD-S",
    max_threshold: float = 0.1,
    title: str = "",
) -> Path:
    """One panel per object plus "All objects" (instances pooled), one line per series.

    curves: {series (a stage or a run): {object name: errors (m), None = miss}}. The legend
    gives each series' VOCap AUC (as the YCB-Video tables) and the number of instances n, plus
    the area under the drawn curve where n is small enough for the two to differ (AUC_NOTE,
    printed under the panels). Returns the PNG path.
    """
    return _save(accuracy_figure(curves, metric_label, max_threshold, title), Path(path))


def accuracy_figure(
    curves: Mapping[str, Mapping[str, Sequence[float | None]]],
    metric_label: str = "ADD-S",
    max_threshold: float = 0.1,
    title: str = "",
) -> Figure:
    """The matplotlib Figure of `plot_accuracy_curves`."""
    objects: list[str] = []
    for by_obj in curves.values():
        objects += [o for o in by_obj if o not in objects]
    panels = [*objects, "All objects"]
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = _figure(figsize=(3.4 * cols, 3.0 * rows + 0.5), dpi=100)
    for p, name in enumerate(panels):
        ax = fig.add_subplot(rows, cols, p + 1)
        drawn = []
        for k, (series, by_obj) in enumerate(curves.items()):
            if name == "All objects":
                errs = [v for o in by_obj.values() for v in o]
            elif name in by_obj:
                errs = list(by_obj[name])
            else:
                continue
            thr, acc = accuracy_curve(errs, max_threshold)
            (line,) = ax.plot(
                thr * 100.0,
                acc * 100.0,
                color=STAGE_COLORS[k % len(STAGE_COLORS)],
                ls=LINE_STYLES[k % len(LINE_STYLES)],
                lw=1.5,
            )
            auc = 100.0 * vocap_auc(_errors_array(errs), max_threshold)
            area = 100.0 * curve_area(errs, max_threshold)
            label = f"{series}: {auc:.1f}" + (f" (area {area:.1f})" if auc - area >= 1 else "")
            drawn.append((line, label, len(errs)))
        counts = {n for _, _, n in drawn}
        for line, label, n in drawn:  # n once in the title, or per line where it differs
            line.set_label(label if len(counts) == 1 else f"{label}, n = {n}")
        heading = f"AUC, n = {counts.pop()}" if len(counts) == 1 else "AUC"
        ax.legend(fontsize=6, title=heading, title_fontsize=6, loc="lower right")
        ax.set_title(name, fontsize=9)
        ax.set_xlim(0, max_threshold * 100.0)
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.set_xlabel(f"{metric_label} threshold (cm)", fontsize=8)
        ax.set_ylabel("accuracy (%)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.text(0.01, 0.005, AUC_NOTE, fontsize=6, wrap=True, va="bottom")
    fig.tight_layout(rect=(0, 0.35 / (3.0 * rows + 0.5), 1, 1))
    return fig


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


def _plot_series(
    ax,
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    log: bool,
    ylabel: str,
    markers: bool = False,
) -> None:
    """One line per series, each with its own colour, line style and marker (markers at about
    12 points of a long series, at every point with `markers` or where there are few). A key
    "X_input" (the same loss on the refinement's input, e.g. L_ref_input) takes X's colour as
    a wide, pale dashed band under X: where the two are equal X runs inside it."""
    keys = list(series)
    for k, (name, (x, y)) in enumerate(series.items()):
        ok = np.isfinite(y) & ((y > 0) if log else True)
        base = name.removesuffix("_input")
        if base != name and base in series:
            color = STAGE_COLORS[keys.index(base) % len(STAGE_COLORS)]
            style = dict(ls="--", lw=3.0, alpha=0.45, zorder=1, marker="x")
        else:
            color = STAGE_COLORS[k % len(STAGE_COLORS)]
            ls = "-" if name + "_input" in series else LINE_STYLES[k % len(LINE_STYLES)]
            style = dict(ls=ls, lw=1.2, zorder=2, marker=MARKERS[k % len(MARKERS)])
        n = int(ok.sum())
        every = 1 if markers or n <= 12 else n // 12
        ax.plot(x[ok], y[ok], color=color, label=name, mfc="none", markevery=every,
                ms=6 if n == 1 else 4, **style)  # fmt: skip
    if log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("training step", fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.legend(fontsize=6)


def _ratio(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]):
    """a / b at the steps both have."""
    steps, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return steps, a[1][ia] / b[1][ib]


def losses_figure(losses: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Figure:
    """train_losses.png: the L_* terms (log scale where all are positive); with L_ref and
    L_ref_input a second panel of their ratio (< 1: refinement improves its input poses)."""
    pair = "L_ref" in losses and "L_ref_input" in losses
    fig = _figure(figsize=(7, 6.5 if pair else 4.5), dpi=100)
    if pair:
        ax, ax_ratio = fig.subplots(2, 1, height_ratios=(2.2, 1))
    else:
        ax = fig.add_subplot(1, 1, 1)
    log = all(np.all(v[1][np.isfinite(v[1])] > 0) for v in losses.values())
    _plot_series(ax, losses, log=log, ylabel="loss" + (" (log scale)" if log else ""))
    ax.set_title("training losses", fontsize=9)
    if pair:
        steps, r = _ratio(losses["L_ref"], losses["L_ref_input"])
        ok = np.isfinite(r)
        ax_ratio.axhline(1.0, color="k", lw=0.8, ls=":")
        every = max(1, int(ok.sum()) // 12)
        ax_ratio.plot(steps[ok], r[ok], color="#d62728", lw=1.2, marker="o", ms=3,
                      markevery=every, label="L_ref / L_ref_input")  # fmt: skip
        ax_ratio.set_xlim(ax.get_xlim())
        ax_ratio.set_xlabel("training step", fontsize=8)
        ax_ratio.set_ylabel("L_ref / L_ref_input", fontsize=8)
        ax_ratio.set_title("< 1: refinement improves its input poses", fontsize=8)
        ax_ratio.grid(alpha=0.3)
        ax_ratio.tick_params(labelsize=7)
        ax_ratio.legend(fontsize=6)
    fig.tight_layout()
    return fig


def _ylabel(key: str) -> str:
    unit = _UNITS.get(key.rpartition("/")[2])
    return f"{key} ({unit})" if unit else key


def _percent_axis(ax) -> None:
    """y from 0 (no negative percentages around a flat 0), at least to 5 %."""
    ax.set_ylim(0.0, max(ax.get_ylim()[1], 5.0))


def eval_figure(series: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Figure:
    """eval_metrics.png: per metric a panel over training steps, one line per stage (a
    marker at every evaluation, the values written beside them when there is only one),
    then the object-mean metrics by stage at the last evaluation step."""
    panels: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for k, v in series.items():
        stage, _, metric = k.rpartition("/")
        panels.setdefault(metric, {})[stage or metric] = v
    by_stage = {m: s for m, s in panels.items() if len(s) > 1 or next(iter(s)) != m}
    n = len(panels) + (1 if by_stage else 0)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig = _figure(figsize=(3.8 * cols, 3.0 * rows), dpi=100)
    for p, (metric, s) in enumerate(panels.items()):
        ax = fig.add_subplot(rows, cols, p + 1)
        _plot_series(ax, s, log=False, ylabel=_ylabel(metric), markers=True)
        steps = np.unique(np.concatenate([x for x, _ in s.values()]))
        if len(steps) == 1:  # one evaluation: say the numbers, the dots alone do not
            for k, (_, (x, y)) in enumerate(s.items()):
                ax.annotate(f"{y[-1]:.1f}", (x[-1], y[-1]), xytext=(6, 0), va="center",
                            textcoords="offset points", fontsize=7,
                            color=STAGE_COLORS[k % len(STAGE_COLORS)])  # fmt: skip
            ax.set_xlim(steps[0] - 1, steps[0] + 1)
            ax.set_xticks(steps)
        if _UNITS.get(metric) == "%":
            _percent_axis(ax)
        ax.set_title(metric, fontsize=9)
    if by_stage:
        ax = fig.add_subplot(rows, cols, len(panels) + 1)
        last = max(float(x[-1]) for s in by_stage.values() for x, _ in s.values())
        for k, (metric, s) in enumerate(by_stage.items()):
            stages = list(s)
            vals = [y[x == last][-1] if np.any(x == last) else np.nan for x, y in s.values()]
            ax.plot(stages, vals, color=STAGE_COLORS[(k + 1) % len(STAGE_COLORS)],
                    ls=LINE_STYLES[k % len(LINE_STYLES)], marker=MARKERS[k % len(MARKERS)],
                    ms=4, lw=1.2, label=_ylabel(metric))  # fmt: skip
        ax.set_title(f"by stage at step {last:g}", fontsize=9)
        ax.set_xlabel("stage", fontsize=8)
        ax.set_ylabel("object mean (%)", fontsize=8)
        _percent_axis(ax)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.suptitle("evaluation during training", fontsize=10)
    fig.tight_layout()
    return fig


def stats_figure(series: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Figure:
    """train_stats.png: one panel per scalar."""
    cols = min(3, len(series))
    rows = math.ceil(len(series) / cols)
    fig = _figure(figsize=(3.6 * cols, 2.8 * rows), dpi=100)
    for p, (name, v) in enumerate(series.items()):
        ax = fig.add_subplot(rows, cols, p + 1)
        _plot_series(ax, {name: v}, log=False, ylabel=_ylabel(name))
        ax.set_title(name, fontsize=9)
    fig.suptitle("training", fontsize=10)
    fig.tight_layout()
    return fig


def plot_training_curves(
    log: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], out_dir: str | os.PathLike
) -> list[Path]:
    """PNGs from a parsed training log: train_losses.png (`losses_figure`), train_stats.png
    (other train scalars, one panel each) and eval_metrics.png (`eval_figure`). Files without
    data are not written. Returns the paths."""
    out_dir = Path(out_dir)
    written = []
    train = log.get("train", {})
    losses = {k: v for k, v in train.items() if k.startswith("L_")}
    if losses:
        written.append(_save(losses_figure(losses), out_dir / "train_losses.png"))
    stats = {k: v for k, v in train.items() if k not in losses and k not in _SKIP_TRAIN_KEYS}
    if stats:
        written.append(_save(stats_figure(stats), out_dir / "train_stats.png"))
    ev = log.get("eval", {})
    if ev:
        written.append(_save(eval_figure(ev), out_dir / "eval_metrics.png"))
    return written


# ----------------------------------------------------------------------------- evaluations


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


def find_evaluations(folder: str | os.PathLike) -> dict[str, Path]:
    """{name: folder holding errors.json}: `folder` itself if it holds one (as evaluate's
    --out or a run's older single eval/), and each subfolder that does (as a run's
    eval/<init>_it<T>), named by their folder names, sorted."""
    folder = Path(folder)
    found = {folder.name: folder} if (folder / "errors.json").is_file() else {}
    if folder.is_dir():
        for sub in sorted(p for p in folder.iterdir() if (p / "errors.json").is_file()):
            found[sub.name] = sub
    return found


def resolve_evaluations(names: Sequence[str], run: Path | None) -> dict[str, Path]:
    """--eval arguments -> {name: folder}: each a folder of evaluate's (or one holding
    several), or with --run the name of a folder in RUN/eval. Errors list what exists."""
    out: dict[str, Path] = {}
    for name in names:
        path = Path(name)
        if not path.is_dir() and run is not None and (run / "eval" / name).is_dir():
            path = run / "eval" / name
        found = find_evaluations(path)
        if not found:
            known = sorted(find_evaluations(run / "eval")) if run is not None else []
            hint = f"; {run / 'eval'} has {known}" if known else ""
            raise FileNotFoundError(
                f"--eval {name}: no errors.json in {path} or its subfolders (run "
                f"jaxpose.evaluate){hint}"
            )
        out.update(found)
    return out


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(text)).strip("-") or "x"


def plot_evaluations(
    evaluations: Mapping[str, Mapping[str, Any]], out_dir: str | os.PathLike, metric: str = "adds"
) -> list[Path]:
    """Accuracy curves of evaluations {name: errors.json data}: accuracy_<name>_<label>.png
    per run (stages as lines), accuracy_<name>_runs.png for an evaluation of several runs (the
    last stage of each), accuracy_evaluations.png for several evaluations (the last stage of
    every run of each). metric: "adds" (ADD-S) or "add_s" (ADD(-S))."""
    label = {"adds": "ADD-S", "add_s": "ADD(-S)"}[metric]
    out_dir = Path(out_dir)
    written = []
    every = {}
    for name, errors in evaluations.items():
        finals = {}
        for run, stages in errors.items():
            curves = {s: {o: e[metric] for o, e in objs.items()} for s, objs in stages.items()}
            path = out_dir / f"accuracy_{_slug(name)}_{_slug(run)}.png"
            written.append(plot_accuracy_curves(curves, path, label, title=f"{run} ({name})"))
            last = list(curves)[-1]
            finals[f"{run} {last}"] = curves[last]
            every[f"{name}: {run} {last}"] = curves[last]
        if len(errors) > 1:
            path = out_dir / f"accuracy_{_slug(name)}_runs.png"
            written.append(plot_accuracy_curves(finals, path, label, title=str(name)))
    if len(evaluations) > 1:
        path = out_dir / "accuracy_evaluations.png"
        written.append(plot_accuracy_curves(every, path, label, title="evaluations"))
    return written


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(
        prog="python -m jaxpose.plots",
        description="Training curves (metrics.jsonl) and accuracy-threshold curves as PNG.",
    )
    p.add_argument("--run", default=None, help="training run folder: its metrics.jsonl and "
                   "every evaluation found in RUN/eval (unless --eval names which)")  # fmt: skip
    p.add_argument("--eval", nargs="+", default=None, metavar="EVAL",
                   help="evaluation(s) to draw: output folders of jaxpose.evaluate, folders "
                   "holding several (e.g. RUN/eval), or with --run folder names in RUN/eval "
                   "(e.g. ppn_it2 perturbed-gt_it4)")  # fmt: skip
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.add_argument("--metric", choices=("adds", "add_s"), default="adds",
                   help="error of the accuracy curves: ADD-S (default) or ADD(-S)")  # fmt: skip
    args = p.parse_args(argv)
    if args.run is None and args.eval is None:
        p.error("give --run and/or --eval")
    out = Path(args.out)
    written: list[Path] = []
    try:
        run = None if args.run is None else Path(args.run)
        if run is not None:
            if not run.is_dir():
                raise FileNotFoundError(f"run folder {run} does not exist")
            written += plot_training_curves(read_metrics_jsonl(run / "metrics.jsonl"), out)
        if args.eval is not None:
            folders = resolve_evaluations(args.eval, run)
        else:
            folders = find_evaluations(run / "eval")
        evaluations = {name: read_errors(f / "errors.json") for name, f in folders.items()}
        written += plot_evaluations(evaluations, out, args.metric)
    except (FileNotFoundError, ValueError, ImportError) as e:
        p.error(str(e))
    if folders:
        print("evaluations: " + ", ".join(f"{n} ({f})" for n, f in folders.items()))
    print("wrote " + ", ".join(str(w) for w in written))
    return written


def cli() -> None:
    """The `jaxpose-plots` console script: `main` without its return value, which the script's
    wrapper would hand to sys.exit (printed, exit status 1)."""
    main()


if __name__ == "__main__":
    main()
