"""Pose-estimation metrics (evaluation side: numpy, float64), per-object tables.

Errors follow bop_toolkit's `pose_error.py` (`add`, `adi`, `proj`) and the YCB-Video toolbox
(`plot_accuracy_keyframe.m`, VOCap); see `shared/REFERENCES.md`.

- ADD `add`: mean ||(R_e x + t_e) - (R_g x + t_g)|| over model points x, metres.
- ADD-S `adds`: for each ground-truth-posed point the distance to the nearest estimate-posed
  point, averaged (GT -> estimate, exact nearest neighbour, chunked to bound memory).
- 2D-Proj `proj2d`: mean pixel distance of the projected model points; for symmetric objects
  the minimum over the given discrete symmetries (4x4, metres) and the identity.
- ADD(-S): ADD for asymmetric objects, ADD-S for symmetric ones. Correct if < 10% of the
  diameter (LINEMOD, Occlusion) or < 2 cm (YCB-Video); 2D-Proj correct if < 5 px.
- `vocap_auc`: area under the accuracy-threshold curve for thresholds 0 to 10 cm (YCB-Video).

A missed instance (no detection) has error `inf` everywhere: it counts as incorrect and sits
at the top of the VOCap curve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "EvalObject",
    "EvalTable",
    "MetricAccumulator",
    "ObjectResult",
    "add",
    "add_correct",
    "adds",
    "cm_correct",
    "nearest_neighbor_distances",
    "proj2d",
    "proj2d_correct",
    "render_comparison",
    "render_table",
    "vocap_auc",
]

# Elements of one (chunk x N) distance matrix in `nearest_neighbor_distances`: 2^22 float64 is
# 32 MiB, a handful of such temporaries stays far below 1 GB for 10,000 x 10,000 points.
_NN_CHUNK_ELEMENTS = 1 << 22


def _pose(R, t, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(-1)
    if R.shape != (3, 3):
        raise ValueError(f"{name}: R must have shape (3, 3), got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"{name}: t must have 3 entries, got shape {t.shape}")
    return R, t


def _points(points) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points: expected a non-empty (M, 3) array, got shape {p.shape}")
    return p


def _transform(R: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ R.T + t


def add(R_est, t_est, R_gt, t_gt, points) -> float:
    """ADD: mean 3D distance (metres) of model points `(M, 3)` m under the two poses."""
    R_e, t_e = _pose(R_est, t_est, "estimate")
    R_g, t_g = _pose(R_gt, t_gt, "ground truth")
    p = _points(points)
    return float(np.mean(np.linalg.norm(_transform(R_e, t_e, p) - _transform(R_g, t_g, p), axis=1)))


def _kdtree():
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # scipy is optional at runtime
        return None
    return cKDTree


def nearest_neighbor_distances(
    queries, references, chunk_size: int | None = None, method: str = "auto"
) -> np.ndarray:
    """Exact distance `(Nq,)` from each query point `(Nq, 3)` to its nearest reference `(Nr, 3)`.

    method "brute": brute force over chunks of `chunk_size` queries (default: as many as keep
    one chunk x Nr float64 matrix at 32 MiB), so peak memory is O(chunk_size * Nr), not
    O(Nq * Nr): about 33 MiB for 10,000 x 10,000 points (about 1 s on one core). The nearest
    reference is found with the expanded |q - r|^2 = |q|^2 - 2 q.r + |r|^2 on centred points
    and its distance recomputed directly. method "kdtree": scipy's cKDTree (exact as well,
    ~20 ms for 10,000 x 10,000). "auto" (default) takes the KD-tree when scipy is installed.
    """
    if method not in ("auto", "brute", "kdtree"):
        raise ValueError(f"method: expected 'auto', 'brute' or 'kdtree', got {method!r}")
    q = np.asarray(queries, np.float64)
    r = np.asarray(references, np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries: expected shape (N, 3), got {q.shape}")
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] == 0:
        raise ValueError(f"references: expected a non-empty (N, 3) array, got {r.shape}")
    if chunk_size is None:
        chunk_size = max(1, _NN_CHUNK_ELEMENTS // r.shape[0])
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    tree = _kdtree() if method != "brute" else None
    if method == "kdtree" and tree is None:
        raise ImportError("method='kdtree' needs scipy (pip install scipy)")
    if tree is not None:
        return np.asarray(tree(r).query(q, k=1)[0], np.float64)
    centre = r.mean(axis=0)
    q = q - centre
    r = r - centre
    r_sq = np.sum(r * r, axis=1)
    out = np.empty(q.shape[0], np.float64)
    for start in range(0, q.shape[0], chunk_size):
        qc = q[start : start + chunk_size]
        # |q|^2 is constant per row, so it does not change the argmin.
        d = qc @ r.T
        d *= -2.0
        d += r_sq
        idx = np.argmin(d, axis=1)
        del d
        out[start : start + chunk_size] = np.linalg.norm(qc - r[idx], axis=1)
    return out


def adds(
    R_est, t_est, R_gt, t_gt, points, chunk_size: int | None = None, method: str = "auto"
) -> float:
    """ADD-S (bop_toolkit `adi`): mean over GT-posed points of the distance to the nearest
    estimate-posed point, metres. Exact; see `nearest_neighbor_distances` for `method` and
    the memory bound that `chunk_size` sets."""
    R_e, t_e = _pose(R_est, t_est, "estimate")
    R_g, t_g = _pose(R_gt, t_gt, "ground truth")
    p = _points(points)
    gt, est = _transform(R_g, t_g, p), _transform(R_e, t_e, p)
    d = nearest_neighbor_distances(gt, est, chunk_size, method)
    return float(np.mean(d))


def _project(K: np.ndarray, x: np.ndarray) -> np.ndarray | None:
    if np.any(x[:, 2] <= 0):
        return None
    y = x @ K.T
    return y[:, :2] / y[:, 2:]


def proj2d(
    R_est,
    t_est,
    R_gt,
    t_gt,
    K,
    points,
    symmetries: Sequence[np.ndarray] | None = None,
) -> float:
    """2D-Proj: mean pixel distance of model points projected with K `(3, 3)` under both poses.

    symmetries: optional discrete symmetries of the model (4x4, object frame, metres); the
      error is the minimum over the identity and the ground truth composed with each one
      (T_gt @ S). An estimate with a point at z <= 0 gives inf (a failure, not a number).
    """
    R_e, t_e = _pose(R_est, t_est, "estimate")
    R_g, t_g = _pose(R_gt, t_gt, "ground truth")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    p = _points(points)
    uv_e = _project(K, _transform(R_e, t_e, p))
    if uv_e is None:
        return math.inf
    best = math.inf
    for S in [np.eye(4), *(symmetries or [])]:
        S = np.asarray(S, np.float64)
        if S.shape != (4, 4):
            raise ValueError(f"symmetries: each must be a 4x4 matrix, got {S.shape}")
        uv_g = _project(K, _transform(R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g, p))
        if uv_g is not None:
            best = min(best, float(np.mean(np.linalg.norm(uv_e - uv_g, axis=1))))
    return best


def add_correct(err_m, diameter_m, fraction: float = 0.1) -> np.ndarray:
    """ADD(-S) correct: err < fraction * diameter (LINEMOD / Occlusion: 10%). inf -> False."""
    return np.asarray(err_m, np.float64) < fraction * np.asarray(diameter_m, np.float64)


def cm_correct(err_m, threshold_m: float = 0.02) -> np.ndarray:
    """ADD(-S) correct at a fixed distance (YCB-Video: 2 cm). inf -> False."""
    return np.asarray(err_m, np.float64) < threshold_m


def proj2d_correct(err_px, threshold_px: float = 5.0) -> np.ndarray:
    """2D-Proj correct: err < 5 px. inf -> False."""
    return np.asarray(err_px, np.float64) < threshold_px


def vocap_auc(errors_m, max_threshold: float = 0.1) -> float:
    """ADD(-S) / ADD-S AUC (YCB-Video VOCap), in [0, 1]; multiply by 100 for the tables.

    As YCB_Video_toolbox's `plot_accuracy_keyframe.m`: errors above max_threshold (and misses,
    inf) become inf; sorted errors d with accuracy (1..n)/n (n counts the infs); over the finite
    entries, mrec = [0, d, max], mpre = [0, acc, acc[-1]] with a running max from the left (a
    no-op here since acc only grows; the toolbox has it); the area sums (mrec[i] - mrec[i-1])
    * mpre[i] where mrec changes, divided by max_threshold. No instances or all missed -> 0.
    For the "all objects" figure pool the instances (do not average the classes).
    """
    D = np.asarray(errors_m, np.float64).reshape(-1)
    if np.any(np.isnan(D)):
        raise ValueError("errors_m: NaN in the errors (use inf for misses)")
    D = np.where(D > max_threshold, np.inf, D)
    d = np.sort(D)
    n = d.size
    if n == 0:
        return 0.0
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    if not np.any(finite):
        return 0.0
    rec, prec = d[finite], acc[finite]
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.maximum.accumulate(np.concatenate([[0.0], prec, [prec[-1]]]))
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


# ----------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class ObjectResult:
    """One row of a results table. Percentages in [0, 100]; NaN where a row has no instances.

    add_s_acc: ADD(-S) < fraction (10%) of the diameter; add_s_2cm_acc: ADD(-S) < 2 cm;
    proj2d_acc: 2D-Proj < 5 px; adds_auc: ADD-S AUC (all objects with ADD-S);
    add_s_auc: ADD(-S) AUC (ADD for asymmetric, ADD-S for symmetric objects).
    """

    name: str
    obj_id: int
    count: int
    symmetric: bool
    add_s_acc: float
    add_s_2cm_acc: float
    proj2d_acc: float
    adds_auc: float
    add_s_auc: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


METRIC_LABELS: dict[str, str] = {
    "add_s_acc": "ADD(-S)",
    "add_s_2cm_acc": "ADD(-S)<2cm",
    "proj2d_acc": "2D-Proj",
    "adds_auc": "ADD-S AUC",
    "add_s_auc": "ADD(-S) AUC",
}


@dataclass(frozen=True)
class EvalTable:
    """Per-object rows plus `mean` (average of the object rows, the paper's MEAN) and `pooled`
    (every instance pooled, the YCB-Video toolbox's "All objects")."""

    objects: tuple[ObjectResult, ...]
    mean: ObjectResult
    pooled: ObjectResult

    def to_dict(self) -> dict:
        return {
            "objects": [o.to_dict() for o in self.objects],
            "mean": self.mean.to_dict(),
            "pooled": self.pooled.to_dict(),
        }

    def render(self, metrics: Sequence[str] | None = None, markdown: bool = False) -> str:
        return render_table(self, metrics, markdown=markdown)

    def to_markdown(self, metrics: Sequence[str] | None = None) -> str:
        return render_table(self, metrics, markdown=True)


def _row_name(r: ObjectResult) -> str:
    return r.name + ("*" if r.symmetric else "")


def _fmt(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.1f}"


def _grid(header: list[str], rows: list[list[str]], markdown: bool, rule_before: int) -> str:
    """Rows of cells as an aligned text table (or markdown); a rule before the last rows."""
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]

    def line(cells):
        parts = [cells[0].ljust(widths[0])] + [
            c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)
        ]
        return ("| " + " | ".join(parts) + " |") if markdown else "  ".join(parts)

    out = [line(header)]
    if markdown:
        out.append(
            "|"
            + "|".join([":" + "-" * (widths[0] + 1)] + ["-" * (w + 1) + ":" for w in widths[1:]])
            + "|"
        )
    else:
        out.append("-" * len(out[0]))
    for k, r in enumerate(rows):
        if k == len(rows) - rule_before and not markdown:
            out.append("-" * len(out[0]))
        out.append(line(r))
    return "\n".join(out)


def render_table(
    table: EvalTable, metrics: Sequence[str] | None = None, markdown: bool = False
) -> str:
    """One method: rows = objects (symmetric ones marked *), then All (pooled) and Mean;
    columns = the given metrics (keys of METRIC_LABELS), default all."""
    metrics = list(metrics or METRIC_LABELS)
    for m in metrics:
        if m not in METRIC_LABELS:
            raise ValueError(f"metrics: unknown metric {m!r}; choose from {list(METRIC_LABELS)}")
    header = ["Object", "N", *(METRIC_LABELS[m] for m in metrics)]
    named = [(_row_name(r), r) for r in table.objects]
    named += [("All (pooled)", table.pooled), ("Mean", table.mean)]
    rows = [[name, str(r.count), *(_fmt(getattr(r, m)) for m in metrics)] for name, r in named]
    return _grid(header, rows, markdown, rule_before=2)


def render_comparison(
    tables: Mapping[str, EvalTable], metric: str = "add_s_acc", markdown: bool = False
) -> str:
    """Several methods / refinement iterations side by side, as the paper's tables: rows =
    objects (union, in first-seen order; * symmetric), last row Mean; one column per table."""
    if metric not in METRIC_LABELS:
        raise ValueError(f"metric: unknown metric {metric!r}; choose from {list(METRIC_LABELS)}")
    names: dict[int, ObjectResult] = {}
    for t in tables.values():
        for r in t.objects:
            names.setdefault(r.obj_id, r)
    header = [f"Object ({METRIC_LABELS[metric]})", *tables]
    rows = []
    for obj_id, r in names.items():
        cells = [_row_name(r)]
        for t in tables.values():
            match = [o for o in t.objects if o.obj_id == obj_id]
            cells.append(_fmt(getattr(match[0], metric)) if match else "-")
        rows.append(cells)
    rows.append(["Mean", *(_fmt(getattr(t.mean, metric)) for t in tables.values())])
    return _grid(header, rows, markdown, rule_before=1)


# ----------------------------------------------------------------------------- accumulator


@dataclass
class EvalObject:
    """An evaluated object: model points `(M, 3)` m (object frame), diameter m, symmetry."""

    name: str
    obj_id: int
    points_m: np.ndarray
    diameter_m: float
    symmetric: bool = False
    symmetries: Sequence[np.ndarray] = ()  # discrete, 4x4 metres; used by 2D-Proj if symmetric

    def __post_init__(self):
        self.points_m = _points(self.points_m)
        if not (self.diameter_m > 0):
            raise ValueError(f"diameter_m of object {self.name!r} must be > 0")


@dataclass
class _Errors:
    add: list[float] = field(default_factory=list)
    adds: list[float] = field(default_factory=list)
    proj: list[float] = field(default_factory=list)


class MetricAccumulator:
    """Collects per-instance errors during an evaluation loop, then builds an `EvalTable`.

    `update` takes a batch of ground-truth instances with the matched estimates (numpy or jax
    arrays); `found=False` marks a miss (error inf). `add_errors` takes precomputed errors.
    chunk_size / nn_method: the ADD-S nearest-neighbour search (`nearest_neighbor_distances`).
    """

    def __init__(
        self,
        objects: Sequence[EvalObject],
        diameter_fraction: float = 0.1,
        threshold_m: float = 0.02,
        threshold_px: float = 5.0,
        auc_max_m: float = 0.1,
        chunk_size: int | None = None,
        nn_method: str = "auto",
    ):
        self.objects = list(objects)
        ids = [o.obj_id for o in self.objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"objects: duplicate obj_id in {ids}")
        self._by_id = {o.obj_id: o for o in self.objects}
        self.diameter_fraction = diameter_fraction
        self.threshold_m = threshold_m
        self.threshold_px = threshold_px
        self.auc_max_m = auc_max_m
        self.chunk_size = chunk_size
        self.nn_method = nn_method
        self._errors = {o.obj_id: _Errors() for o in self.objects}

    def _object(self, obj_id: int) -> EvalObject:
        try:
            return self._by_id[int(obj_id)]
        except KeyError:
            raise ValueError(
                f"obj_id: unknown object {obj_id}; known {list(self._by_id)}"
            ) from None

    def add_errors(self, obj_id: int, add_m: float, adds_m: float, proj_px: float) -> None:
        """Records one instance's ADD, ADD-S (metres) and 2D-Proj (pixels); inf for a miss."""
        e = self._errors[self._object(obj_id).obj_id]
        e.add.append(float(add_m))
        e.adds.append(float(adds_m))
        e.proj.append(float(proj_px))

    def update(self, obj_id, R_est, t_est, R_gt, t_gt, K, found=None) -> None:
        """A batch of instances: obj_id `(B,)`, R `(B, 3, 3)`, t `(B, 3)` m, K `(B, 3, 3)`,
        found `(B,)` bool (default all True)."""
        obj_id = np.asarray(obj_id).reshape(-1)
        B = obj_id.shape[0]
        R_est, R_gt = np.asarray(R_est).reshape(B, 3, 3), np.asarray(R_gt).reshape(B, 3, 3)
        t_est, t_gt = np.asarray(t_est).reshape(B, 3), np.asarray(t_gt).reshape(B, 3)
        K = np.broadcast_to(np.asarray(K), (B, 3, 3))
        found = np.ones(B, bool) if found is None else np.asarray(found, bool).reshape(B)
        for b in range(B):
            obj = self._object(obj_id[b])
            if not found[b] or not (
                np.all(np.isfinite(R_est[b])) and np.all(np.isfinite(t_est[b]))
            ):
                self.add_errors(obj.obj_id, math.inf, math.inf, math.inf)
                continue
            pose = (R_est[b], t_est[b], R_gt[b], t_gt[b])
            syms = obj.symmetries if obj.symmetric else None
            self.add_errors(
                obj.obj_id,
                add(*pose, obj.points_m),
                adds(*pose, obj.points_m, self.chunk_size, self.nn_method),
                proj2d(*pose, K[b], obj.points_m, symmetries=syms),
            )

    def errors(self, obj_id: int) -> dict[str, np.ndarray]:
        """Recorded errors of one object: add, adds, add_s (ADD or ADD-S by symmetry), proj."""
        obj = self._object(obj_id)
        e = self._errors[obj.obj_id]
        add_, adds_ = np.asarray(e.add, np.float64), np.asarray(e.adds, np.float64)
        return {
            "add": add_,
            "adds": adds_,
            "add_s": adds_ if obj.symmetric else add_,
            "proj": np.asarray(e.proj, np.float64),
        }

    def _row(self, name, obj_id, symmetric, add_s, adds_, proj, thr_m) -> ObjectResult:
        n = add_s.size
        pct = (lambda ok: float(100.0 * np.mean(ok))) if n else (lambda ok: math.nan)
        return ObjectResult(
            name=name,
            obj_id=obj_id,
            count=n,
            symmetric=symmetric,
            add_s_acc=pct(add_s < thr_m),
            add_s_2cm_acc=pct(cm_correct(add_s, self.threshold_m)),
            proj2d_acc=pct(proj2d_correct(proj, self.threshold_px)),
            adds_auc=100.0 * vocap_auc(adds_, self.auc_max_m) if n else math.nan,
            add_s_auc=100.0 * vocap_auc(add_s, self.auc_max_m) if n else math.nan,
        )

    def table(self, include_empty: bool = False) -> EvalTable:
        """Per-object rows (objects without instances only if include_empty), mean, pooled."""
        rows, pooled = [], {"add_s": [], "adds": [], "proj": [], "thr": []}
        for obj in self.objects:
            e = self.errors(obj.obj_id)
            if e["add"].size == 0 and not include_empty:
                continue
            thr = self.diameter_fraction * obj.diameter_m
            rows.append(
                self._row(
                    obj.name, obj.obj_id, obj.symmetric, e["add_s"], e["adds"], e["proj"], thr
                )
            )
            for k in ("add_s", "adds", "proj"):
                pooled[k].append(e[k])
            pooled["thr"].append(np.full(e["add"].size, thr))
        cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in pooled.items()}
        pooled_row = self._row("All", -1, False, cat["add_s"], cat["adds"], cat["proj"], cat["thr"])
        with_data = [r for r in rows if r.count > 0]

        def avg(attr):
            return float(np.mean([getattr(r, attr) for r in with_data])) if with_data else math.nan

        mean_row = ObjectResult(
            name="Mean",
            obj_id=-1,
            count=sum(r.count for r in rows),
            symmetric=False,
            **{m: avg(m) for m in METRIC_LABELS},
        )
        return EvalTable(objects=tuple(rows), mean=mean_row, pooled=pooled_row)
