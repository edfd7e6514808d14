"""BOP results files (BOP Challenge 2019+ format): write pose estimates, read them back.

One CSV per dataset split, scored by the official bop_toolkit
(`scripts/eval_bop19_pose.py --result_filenames=NAME.csv`):

    scene_id,im_id,obj_id,score,R,t,time
    48,1,2,0.91,r11 r12 r13 r21 r22 r23 r31 r32 r33,t1 t2 t3,0.104

R is the rotation model -> camera, row-wise, 9 numbers separated by spaces; t the translation
in millimetres; time the run time of the whole image in seconds (the same on every row of an
image, -1 if not measured), as bop_toolkit's `check_bop_results` requires. The file name must
read `METHOD_DATASET-SPLIT.csv` with no underscore in METHOD (`result_filename`).

In memory (`BopEstimate`) translations are metres, the project's unit; the conversion to and
from millimetres happens only here. Floats are written with Python's shortest round-trip repr,
so reading a file back gives the same float64 values (translations to within one rounding of
the mm <-> m scaling).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "HEADER",
    "BopEstimate",
    "BopResultsError",
    "read_bop_results",
    "result_filename",
    "write_bop_results",
]

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


class BopResultsError(ValueError):
    """A results file or estimate is malformed; the message names the file and line."""


@dataclass(frozen=True)
class BopEstimate:
    """One pose estimate: R (3, 3) float64 model -> camera, t_m (3,) float64 metres,
    score (higher = more confident), time_s the image's run time in seconds (-1: unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_m: np.ndarray
    time_s: float = -1.0


def result_filename(method: str, dataset: str, split: str) -> str:
    """`METHOD_DATASET-SPLIT.csv`; underscores in the method become '-' (bop_toolkit splits
    the name at '_')."""
    method = re.sub(r"[_\s,]+", "-", method.strip()) or "jaxpose"
    if "_" in dataset or "_" in split:
        raise ValueError(f"dataset {dataset!r} and split {split!r} must not contain '_'")
    return f"{method}_{dataset}-{split}.csv"


def _num(x: float) -> str:
    return repr(float(x))


def _check_estimate(e: BopEstimate, k: int) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(e.R, np.float64)
    t = np.asarray(e.t_m, np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise BopResultsError(
            f"estimate {k}: R must be (3, 3) and t (3,), got {R.shape} and {t.shape}"
        )
    values = [*R.ravel(), *t, e.score, e.time_s]
    if not all(math.isfinite(float(v)) for v in values):
        raise BopResultsError(
            f"estimate {k} (scene {e.scene_id}, image {e.im_id}): non-finite value"
        )
    return R, t


def write_bop_results(path: str | os.PathLike, estimates: Iterable[BopEstimate]) -> Path:
    """Write estimates as a BOP results CSV (see module docstring); returns the path.

    Raises BopResultsError for a non-finite pose or a mis-shaped R / t, or when the rows of one
    image disagree on the time (bop_toolkit would reject the file).
    """
    path = Path(path)
    lines = [HEADER]
    times: dict[tuple[int, int], float] = {}
    for k, e in enumerate(estimates):
        R, t = _check_estimate(e, k)
        key = (int(e.scene_id), int(e.im_id))
        if key in times and abs(times[key] - float(e.time_s)) > 1e-3:
            raise BopResultsError(
                f"estimate {k}: scene {key[0]} image {key[1]} has times {times[key]} and "
                f"{e.time_s}; BOP wants one run time per image"
            )
        times.setdefault(key, float(e.time_s))
        lines.append(
            ",".join(
                [
                    str(int(e.scene_id)),
                    str(int(e.im_id)),
                    str(int(e.obj_id)),
                    _num(e.score),
                    " ".join(_num(v) for v in R.ravel()),
                    " ".join(_num(v * 1000.0) for v in t),
                    _num(e.time_s),
                ]
            )
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)  # readers never see half a file
    return path


def _floats(text: str, n: int, what: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != n:
        raise BopResultsError(f"{what}: expected {n} numbers separated by spaces, got {text!r}")
    try:
        a = np.array([float(p) for p in parts], np.float64)
    except ValueError:
        raise BopResultsError(f"{what}: not a number in {text!r}") from None
    if not np.all(np.isfinite(a)):
        raise BopResultsError(f"{what}: non-finite value in {text!r}")
    return a


def read_bop_results(path: str | os.PathLike) -> list[BopEstimate]:
    """Parse a BOP results CSV (header optional, as in bop_toolkit) into BopEstimates (t in m).

    Errors name the file and line: missing file, wrong number of fields, non-numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BOP results file {path} does not exist")
    out = []
    with open(path) as fh:
        for n, line in enumerate(fh, start=1):
            line = line.strip()
            if not line or (n == 1 and line.startswith("scene_id")):
                continue
            where = f"{path}:{n}"
            fields = line.split(",")
            if len(fields) != 7:
                raise BopResultsError(
                    f"{where}: expected 7 comma-separated fields ({HEADER}), got {len(fields)}"
                )
            try:
                scene_id, im_id, obj_id = (int(f) for f in fields[:3])
                score, time_s = float(fields[3]), float(fields[6])
            except ValueError:
                raise BopResultsError(f"{where}: bad id, score or time in {line!r}") from None
            R = _floats(fields[4], 9, f"{where} R").reshape(3, 3)
            t_mm = _floats(fields[5], 3, f"{where} t")
            out.append(BopEstimate(scene_id, im_id, obj_id, score, R, t_mm / 1000.0, time_s))
    return out
