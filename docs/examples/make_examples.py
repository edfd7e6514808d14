"""Writes the example pictures of docs/examples (README.md there says what each shows).

    python docs/examples/make_examples.py [--run runs/tiny] [--out docs/examples]

Without a trained run, from synthetic inputs: a held-out image of `data/synthetic_tiny_240`
(the tiny config's dataset, made on first use) with its ground truth, a "PPN" pose (ground
truth turned by 12 deg and moved 4-8 cm) and a "refined" pose (2 deg, 1 cm), drawn as
`python -m jaxpose.predict` draws; the outline of the box-shaped object with and without
`--no-outline`; accuracy curves of hand-made errors, one object with a single instance at
9.5 cm (where the toolbox's AUC reads 100 and the area under the curve 5); a made-up
training log with five evaluations for eval_metrics.png.
With --run, a trained run evaluated as MARN alone, e.g. (about 15 min on 2 busy CPU cores)

    python -m jaxpose.train --config configs/tiny --workdir runs/tiny train.eval_every=50 \
        data.max_eval_images=4
    python -m jaxpose.evaluate --checkpoint runs/tiny --max-images 12 --init perturbed-gt \
        --iterations 2

also tiny_overlay.png (`python -m jaxpose.predict --sample 22`), tiny_train_losses.png and
tiny_accuracy_perturbed-gt_it2.png (`python -m jaxpose.plots`); `--prefix cpu` names them
cpu_* (the `configs/cpu` run), `--run-only` skips the synthetic-input pictures.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from jaxpose import plots, predict
from jaxpose.data import synthetic
from jaxpose.data.bop import BopDataset
from jaxpose.objects import ObjectSet

DATA = Path("data/synthetic_tiny_240")
SAMPLE = 22  # test image with the box (obj 8) near the camera and the drill (obj 3) behind
ENLARGE = 2  # draw at 480 x 640: 2 px lines and legible labels


def _turned(R, t, deg, shift_m, seed):
    """Poses R (n, 3, 3), t (n, 3) turned by `deg` about random axes and moved by shift_m."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(R), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dR = Rotation.from_rotvec(np.radians(deg) * axes).as_matrix()
    dirs = rng.normal(size=(len(R), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shift = np.asarray(shift_m, np.float64).reshape(-1, 1)
    return (dR @ R).astype(np.float32), (t + shift * dirs).astype(np.float32)


def overlay_examples(out: Path) -> list[Path]:
    if not (DATA / "test").is_dir():
        synthetic.ensure_dataset(DATA, num_scenes=10, images_per_scene=24, num_test_scenes=2,
                                 max_objects=2, height=240, width=320)  # fmt: skip
    ds = BopDataset(DATA, split="test", preset="synthetic")
    objects = ObjectSet.from_dataset(ds, num_points=200)
    s = ds[SAMPLE]
    K = (np.diag([ENLARGE, ENLARGE, 1.0]) @ s.K).astype(np.float32)
    image = cv2.resize(s.rgb, None, fx=ENLARGE, fy=ENLARGE, interpolation=cv2.INTER_LINEAR)
    idx = np.array([ds.obj_index(int(o)) for o in s.instances.obj_id])
    R, t = s.instances.R, s.instances.t
    R_ppn, t_ppn = _turned(R, t, 12.0, [0.08, 0.04], seed=1)
    R_ref, t_ref = _turned(R, t, 2.0, [0.01, 0.01], seed=2)
    names = [ds.models_info[int(o)].name for o in s.instances.obj_id]
    labels = [f"{n} {score:.2f}" for n, score in zip(names, (0.91, 0.84), strict=False)]
    drawn = predict.draw_poses(
        image, K, objects, idx, R_ref, t_ref, idx, R, t, labels=labels, init_R=R_ppn,
        init_t=t_ppn,
    )  # fmt: skip
    written = [
        predict.write_image(
            out / "example_overlay.png", predict.add_legend(drawn, predict.legend_entries(True, 2))
        )
    ]
    # the box alone at its true pose, 4x: with the outline (over the box lines) and without
    box = [k for k, o in enumerate(s.instances.obj_id) if o == 8][:1]
    K4 = (np.diag([4.0, 4.0, 1.0]) @ s.K).astype(np.float32)
    big = cv2.resize(s.rgb, None, fx=4, fy=4, interpolation=cv2.INTER_LINEAR)
    pair = []
    for outline in (True, False):
        d = predict.draw_poses(big, K4, objects, idx[box], R[box], t[box], outline=outline)
        uv, _ = predict.project_boxes(K4, R[box], t[box], objects.meshes.bbox_min[idx[box]],
                                      objects.meshes.bbox_max[idx[box]])  # fmt: skip
        (x0, y0), (x1, y1) = uv[0].min(0).astype(int) - 24, uv[0].max(0).astype(int) + 24
        crop = d[max(y0, 0) : y1, max(x0, 0) : x1]
        entries = predict.legend_entries(False, 2, outline=outline)[1:]
        pair.append(predict.add_legend(np.ascontiguousarray(crop), entries))
    h = max(p.shape[0] for p in pair)
    pair = [np.pad(p, ((0, h - p.shape[0]), (0, 8), (0, 0)), constant_values=255) for p in pair]
    written.append(predict.write_image(out / "example_box_outline.png", np.concatenate(pair, 1)))
    return written


def accuracy_example(out: Path) -> Path:
    rng = np.random.default_rng(0)
    scales = {"perturbed GT": 0.012, "iter 1": 0.007, "iter 2": 0.005}
    many = {stage: list(rng.gamma(3.0, scale, 40)) + [None] * 3 for stage, scale in scales.items()}
    single = {"perturbed GT": [0.095], "iter 1": [0.031], "iter 2": [0.022]}
    curves = {stage: {"mug": single[stage], "drill": many[stage]} for stage in single}
    return plots.plot_accuracy_curves(
        curves, out / "example_accuracy.png", title="hand-made errors (perturbed-gt_it2)"
    )


def eval_example(out: Path) -> Path:
    """eval_metrics.png of a made-up log: five evaluations, refinement adding to PPN."""
    steps = np.array([1000.0, 2000, 3000, 4000, 5000])
    rise = 1.0 - np.exp(-steps / 2000.0)
    ev = {}
    for stage, gain in (("PPN", 1.0), ("iter1", 1.25), ("iter2", 1.35)):
        ev[f"{stage}/ADD(-S)"] = (steps, 40.0 * gain * rise)
        ev[f"{stage}/2D-Proj"] = (steps, 55.0 * gain * rise)
    ev["fps"] = (steps, np.array([9.8, 10.1, 10.0, 9.9, 10.2]))
    path = out / "example_eval_metrics.png"
    plots.eval_figure(ev).savefig(path)
    return path


def run_examples(run: Path, out: Path, prefix: str = "tiny") -> list[Path]:
    """From a trained run evaluated with `--init perturbed-gt --iterations 2`: the predict
    overlay of held-out sample SAMPLE, the loss curves and the perturbed-GT accuracy curves,
    as <prefix>_overlay.png, <prefix>_train_losses.png, <prefix>_accuracy_perturbed-gt_it2.png."""
    written = [out / f"{prefix}_overlay.png"]
    predict.main(["--checkpoint", str(run), "--sample", str(SAMPLE), "--out", str(written[0])])
    with tempfile.TemporaryDirectory() as tmp:
        plots.main(["--run", str(run), "--eval", "perturbed-gt_it2", "--out", tmp])
        (accuracy,) = Path(tmp).glob("accuracy_perturbed-gt_it2_*.png")
        for src, name in ((Path(tmp) / "train_losses.png", f"{prefix}_train_losses.png"),
                          (accuracy, f"{prefix}_accuracy_perturbed-gt_it2.png")):  # fmt: skip
            written.append(Path(shutil.copy(src, out / name)))
    return written


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained (and evaluated) run folder")
    p.add_argument("--out", default="docs/examples", help="folder for the pictures")
    p.add_argument("--prefix", default="tiny", help="file name prefix of the run's pictures")
    p.add_argument("--run-only", action="store_true", help="only the run's pictures")
    args = p.parse_args()
    out = Path(args.out)
    written = [] if args.run_only else [*overlay_examples(out), accuracy_example(out),
                                        eval_example(out)]  # fmt: skip
    if args.run is not None:
        written += run_examples(Path(args.run), out, args.prefix)
    print("wrote " + ", ".join(str(w) for w in written))


if __name__ == "__main__":
    main()
