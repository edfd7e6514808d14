"""Evaluation: matching, the scoring loop on hand-made cases with known answers, tables, the BOP
results CSV (write -> read back gives the same poses; bop_toolkit's parsing rules), and the CLI
on a tiny run folder (one checkpoint and two side by side)."""

import dataclasses
import json
import math
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import cli_error, run_overrides

from jaxpose import evaluate, metrics
from jaxpose.bop_results import (
    HEADER,
    BopEstimate,
    BopResultsError,
    read_bop_results,
    result_filename,
    write_bop_results,
)
from jaxpose.data.bop import Instances, Sample
from jaxpose.pipeline import Poses

# ----------------------------------------------------------------------------- hand-made cases

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
DIAM = 0.1 * math.sqrt(3.0)  # 10% = 17.3 mm


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _objects():
    sym = np.eye(4)
    sym[:3, :3] = _rz(90)
    return [
        metrics.EvalObject("a", 1, CUBE, DIAM, symmetric=False),
        metrics.EvalObject("b", 2, CUBE, DIAM, symmetric=True, symmetries=[sym]),
    ]


def _sample(scene, im, obj_ids, ts):
    n = len(obj_ids)
    inst = Instances(
        obj_id=np.asarray(obj_ids, np.int32),
        R=np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3)).copy(),
        t=np.asarray(ts, np.float32).reshape(n, 3),
        mask_visib=None,
        visib_fract=np.ones(n, np.float32),
        bbox_visib=np.zeros((n, 4), np.int32),
        gt_idx=np.arange(n, dtype=np.int32),
    )
    return Sample(scene, im, np.zeros((4, 4, 3), np.uint8), K.astype(np.float32), inst)


def _poses(obj_idx, score, valid, R_iters, t_iters):
    return Poses(
        R=np.asarray(R_iters)[None, :, -1],
        t=np.asarray(t_iters)[None, :, -1],
        obj_idx=np.asarray(obj_idx)[None],
        score=np.asarray(score)[None],
        valid=np.asarray(valid)[None],
        R_iters=np.asarray(R_iters)[None],
        t_iters=np.asarray(t_iters)[None],
    )


def _known_case():
    """Image 1: a at (0, 0, 1), b at (0.1, 0, 1); image 2: a alone, missed.

    Estimates of image 1 (D = 3): a, shifted 18 mm in x by PPN (ADD 18 mm: over 10% of the
    diameter, under 2 cm, 9 px of 2D-Proj), exact after iteration 1; b turned 90 deg about z
    (a symmetry of the cube: ADD-S 0, 2D-Proj 0 with the symmetry) at both stages; a second,
    lower-scoring a far away (a false positive, unmatched). Image 2: only an invalid estimate.
    """
    samples = [
        _sample(1, 1, [1, 2], [[0, 0, 1], [0.1, 0, 1]]),
        _sample(1, 2, [1], [[0, 0, 1]]),
    ]
    eye, rz = np.eye(3), _rz(90)
    R1 = np.stack([np.stack([eye, eye]), np.stack([rz, rz]), np.stack([eye, eye])])
    t1 = np.array(
        [
            [[0.018, 0, 1], [0, 0, 1]],
            [[0.1, 0, 1], [0.1, 0, 1]],
            [[0.5, 0.5, 2], [0.5, 0.5, 2]],
        ]
    )
    preds = {
        (1, 1): _poses([0, 1, 0], [0.9, 0.8, 0.3], [True, True, True], R1, t1),
        (1, 2): _poses([0, 0, 0], [0.9, 0, 0], [False] * 3, R1, t1),
    }
    return samples, preds


def _run_known():
    samples, preds = _known_case()
    return evaluate.evaluate_predictions(
        lambda s: preds[(s.scene_id, s.im_id)], samples, _objects(), iterations=1
    )


def test_match_instances_greedy_by_score_same_object_once():
    gt = np.array([0, 0, 1, 2])
    est_obj = np.array([0, 0, 1, 0, 2])
    score = np.array([0.2, 0.9, 0.5, 0.95, 0.99])
    valid = np.array([True, True, True, True, False])
    # GT 0 takes the best valid estimate of object 0 (index 3), GT 1 the next (1); object 2's
    # only estimate is invalid -> miss
    np.testing.assert_array_equal(
        evaluate.match_instances(gt, est_obj, score, valid), [3, 1, 2, -1]
    )


def test_known_case_tables():
    r = _run_known()
    assert r["stages"] == ["PPN", "iter 1"] and r["images"] == 2
    ppn, it1 = r["tables"]["PPN"], r["tables"]["iter 1"]
    a_ppn, b_ppn = ppn.objects
    a_it1, b_it1 = it1.objects
    assert (a_ppn.count, b_ppn.count) == (2, 1)
    # a: PPN 18 mm off (wrong at 10% of 173 mm, right under 2 cm, 9 px), then exact; miss in 2
    assert a_ppn.add_s_acc == 0.0 and a_ppn.add_s_2cm_acc == 50.0 and a_ppn.proj2d_acc == 0.0
    assert a_it1.add_s_acc == 50.0 and a_it1.add_s_2cm_acc == 50.0 and a_it1.proj2d_acc == 50.0
    # b: rotated by its symmetry -> correct by ADD-S and by the symmetric 2D-Proj
    for b in (b_ppn, b_it1):
        assert b.add_s_acc == 100.0 and b.proj2d_acc == 100.0 and b.symmetric
    assert ppn.mean.add_s_acc == 50.0 and it1.mean.add_s_acc == 75.0
    assert ppn.pooled.add_s_acc == pytest.approx(100.0 / 3)
    # VOCap of errors (18 mm, miss): the toolbox's area gives 0.5 (hand-computed)
    assert a_ppn.adds_auc == pytest.approx(50.0)
    e = r["errors"]["PPN"][1]
    np.testing.assert_allclose(e["add"][0], 0.018, rtol=1e-12)
    assert math.isinf(e["add"][1])
    assert r["summary"]["PPN/ADD(-S)"] == 50.0 and r["summary"]["iter1/ADD(-S)"] == 75.0
    assert r["object_names"] == {1: "a", 2: "b"}


def test_known_case_estimates_for_bop():
    r = _run_known()
    for stage, k in (("PPN", 0), ("iter 1", 1)):
        est = r["estimates"][stage]
        # every valid estimate of image 1 (the false positive too), none of image 2
        assert [(e.im_id, e.obj_id) for e in est] == [(1, 1), (1, 2), (1, 1)]
        assert [e.score for e in est] == [0.9, 0.8, 0.3]
        assert len({e.time_s for e in est}) == 1 and est[0].time_s >= 0
        np.testing.assert_allclose(est[0].t_m, [[0.018, 0, 1], [0, 0, 1]][k])


def test_stage_and_ablation_tables_show_the_numbers():
    r = _run_known()
    text = evaluate.render_stages(r["tables"], ("add_s_acc", "proj2d_acc"))
    lines = text.splitlines()
    ppn_row = next(line for line in lines if line.startswith("PPN"))
    it_row = next(line for line in lines if line.startswith("iter 1"))
    assert ppn_row.split()[-3:] == ["3", "50.0", "50.0"]
    assert it_row.split()[-3:] == ["3", "75.0", "75.0"]
    assert "Object (ADD(-S))" in text and "Object (2D-Proj)" in text
    # b is symmetric: marked b*, and the last line says what the * means
    assert any(line.startswith("b*") for line in lines)
    assert lines[-1] == evaluate.SYMMETRIC_NOTE and lines[-1].startswith("* symmetric")
    md = evaluate.render_stages(r["tables"], ("add_s_acc",), markdown=True)
    assert "| PPN" in md and "|:-" in md
    assert md.endswith("\n\n\\" + evaluate.SYMMETRIC_NOTE)  # apart from the table, \* not a list
    asym = {s: dataclasses.replace(t, objects=t.objects[:1]) for s, t in r["tables"].items()}
    assert "symmetric" not in evaluate.render_stages(asym)

    from jaxpose.config import Config, override

    runs = [
        evaluate.RunResult(
            f"v{v}", "x", 0, override(Config(), **{"model.variant": v}), "ycbv", "test", r
        )
        for v in (1, 4)
    ]
    ab = evaluate.render_ablation(runs)
    v1 = next(line for line in ab.splitlines() if line.startswith("v1"))
    v4 = next(line for line in ab.splitlines() if line.startswith("v4"))
    assert v1.split()[:5] == ["v1", "1", "-", "yes", "-"]
    assert "multiple (8)" in v4
    assert "ADD(-S)<2cm" in ab and "ADD(-S) AUC" in ab  # ycbv's ablation columns
    assert ab.splitlines()[-1] == evaluate.SYMMETRIC_NOTE
    # ADD(-S) < 2 cm after iteration 1: a 50, b 100 -> mean 75
    assert v4.split()[-2] == "75.0"


def test_subset_indices_spread_over_the_split():
    np.testing.assert_array_equal(evaluate.subset_indices(10, None), np.arange(10))
    np.testing.assert_array_equal(evaluate.subset_indices(10, 3), [0, 4, 9])
    np.testing.assert_array_equal(evaluate.subset_indices(3, 10), [0, 1, 2])


def test_write_outputs_strict_json_markdown_and_csv(tmp_path):
    from jaxpose.config import Config

    r = _run_known()
    run = evaluate.RunResult("mine_1", "ckpt", 5, Config(), "lmo", "test", r)
    paths = evaluate.write_outputs([run], tmp_path, all_stages=True)
    names = sorted(p.name for p in paths)
    # bop_toolkit splits file names at "_": the method's underscores become "-"
    assert names == [
        "errors.json", "mine-1-PPN_lmo-test.csv", "mine-1_lmo-test.csv", "results.json",
        "results.md",
    ]  # fmt: skip

    def no_constants(x):
        raise AssertionError(f"non-standard JSON constant {x}")

    data = json.loads((tmp_path / "results.json").read_text(), parse_constant=no_constants)
    rec = data["runs"][0]
    assert rec["tables"]["iter 1"]["mean"]["add_s_acc"] == 75.0 and rec["iterations"] == 1
    errs = json.loads((tmp_path / "errors.json").read_text(), parse_constant=no_constants)
    assert errs["mine_1"]["PPN"]["a"]["add_s"][1] is None  # the miss
    assert "# mine_1" in (tmp_path / "results.md").read_text()
    back = read_bop_results(tmp_path / "mine-1_lmo-test.csv")
    _assert_same_estimates(back, r["estimates"]["iter 1"])


# ----------------------------------------------------------------------------- BOP results


def _random_estimates(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        if k % 2:
            R = R.astype(np.float32)  # estimator output precision
        t = rng.uniform(-0.3, 0.3, 3) + (0, 0, 1.0)
        out.append(
            BopEstimate(k // 3 + 1, k // 2, k % 5 + 1, float(rng.uniform()), R, t, k // 2 * 0.1)
        )
    return out


def _assert_same_estimates(back, want):
    assert len(back) == len(want)
    for b, w in zip(back, want, strict=True):
        assert (b.scene_id, b.im_id, b.obj_id) == (w.scene_id, w.im_id, w.obj_id)
        assert b.score == w.score and b.time_s == w.time_s
        np.testing.assert_array_equal(b.R, np.asarray(w.R, np.float64))  # exact
        np.testing.assert_allclose(b.t_m, w.t_m, rtol=1e-15, atol=0)


def test_bop_csv_round_trip_gives_the_same_poses(tmp_path):
    est = _random_estimates(12)
    path = write_bop_results(tmp_path / "jaxpose_lmo-test.csv", est)
    _assert_same_estimates(read_bop_results(path), est)


def test_bop_csv_follows_the_bop19_format(tmp_path):
    """Parsed as bop_toolkit's inout.load_bop_results does: header line, 7 comma-separated
    fields, R 9 space-separated numbers row-wise, t in mm, one time per image."""
    est = _random_estimates(6, seed=1)
    path = write_bop_results(tmp_path / "x_lmo-test.csv", est)
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER == "scene_id,im_id,obj_id,score,R,t,time"
    times = {}
    for line, e in zip(lines[1:], est, strict=True):
        f = line.split(",")
        assert len(f) == 7
        R = np.array(list(map(float, f[4].split()))).reshape(3, 3)
        t = np.array(list(map(float, f[5].split())))
        np.testing.assert_array_equal(R[0], np.asarray(e.R, np.float64)[0])  # row-wise
        np.testing.assert_allclose(t, np.asarray(e.t_m) * 1000.0, rtol=1e-15)  # millimetres
        times.setdefault((f[0], f[1]), set()).add(float(f[6]))
    assert all(len(v) == 1 for v in times.values())


def test_bop_csv_errors_name_file_and_line(tmp_path):
    est = _random_estimates(2)
    with pytest.raises(BopResultsError, match="one run time per image"):
        write_bop_results(
            tmp_path / "a.csv",
            [
                est[0],
                BopEstimate(est[0].scene_id, est[0].im_id, 1, 0.5, np.eye(3), np.zeros(3), 99.0),
            ],  # fmt: skip
        )
    with pytest.raises(BopResultsError, match="non-finite"):
        write_bop_results(
            tmp_path / "b.csv", [BopEstimate(1, 1, 1, 0.5, np.eye(3) * np.nan, np.zeros(3))]
        )
    bad = tmp_path / "bad.csv"
    bad.write_text(
        HEADER + "\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1000,0.1\n1,2,3,0.5,1 0 0,0 0 1,0.1\n"
    )
    with pytest.raises(BopResultsError, match=r"bad\.csv:3 R"):
        read_bop_results(bad)
    bad.write_text("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1000\n")
    with pytest.raises(BopResultsError, match=r"bad\.csv:1: expected 7"):
        read_bop_results(bad)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_bop_results(tmp_path / "nope.csv")


def test_result_filename_bop_convention():
    assert result_filename("jaxpose", "lmo", "test") == "jaxpose_lmo-test.csv"
    assert result_filename("my_method v2", "ycbv", "test") == "my-method-v2_ycbv-test.csv"


# ----------------------------------------------------------------------------- CLI


def test_cli_evaluates_a_run_folder(tiny_run, tmp_path, capsys):
    out = tmp_path / "eval"
    (run,) = evaluate.main(
        ["--checkpoint", str(tiny_run), "--out", str(out), "--max-images", "2", "--no-progress"]
    )
    text = capsys.readouterr().out
    assert "Object (ADD(-S))" in text and "Object (2D-Proj)" in text and "fps" in text
    r = run.result
    assert r["images"] == 2 and r["stages"] == ["PPN", "iter 1", "iter 2"] and r["fps"] > 0
    data = json.loads((out / "results.json").read_text())
    assert data["runs"][0]["step"] == 2 and data["runs"][0]["dataset"] == "synthetic"
    back = read_bop_results(out / "tiny-run_synthetic-test.csv")  # label: the folder's name
    _assert_same_estimates(back, r["estimates"]["iter 2"])
    assert len(back) > 0  # conf_threshold 0: the random nets detect something
    for name in ("results.md", "errors.json"):
        assert (out / name).is_file()


def test_cli_side_by_side_checkpoints(tiny_run, tmp_path, capsys):
    runs = evaluate.main(
        ["--checkpoint", str(tiny_run), str(tiny_run), "--labels", "v1", "v2", "--out",
         str(tmp_path), "--max-images", "1", "--no-progress"]
    )  # fmt: skip
    assert [r.label for r in runs] == ["v1", "v2"]
    text = capsys.readouterr().out
    ablation = text.split("== ablation")[1]
    assert "Flow vectors" in ablation and "\nv1 " in ablation and "\nv2 " in ablation
    assert "Ablation" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "v1_synthetic-test.csv").is_file()
    assert (tmp_path / "v2_synthetic-test.csv").is_file()


def test_perturbed_gt_init_scores_the_perturbation_then_refinement(tiny_run, capsys):
    """--init perturbed-gt: stage 0 is the ground truth perturbed as in training (an ADD error
    of at most one diameter plus the 45 deg rotation's chord on every instance); an
    identity-update MARN leaves it unchanged, a random one moves it."""
    from jaxpose.checkpoints import load_trained

    cfg, variables, objects, test_ds, _ = load_trained(tiny_run)
    model = evaluate.PoseModel(cfg=cfg, num_classes=objects.num_classes)
    kw = dict(max_images=2, iterations=2, init="perturbed-gt", perturb_seed=1)
    moved = evaluate.evaluate_dataset(model, variables, objects, test_ds, **kw)
    assert moved["stages"] == ["perturbed GT", "iter 1", "iter 2"]
    identity = {**variables, "marn": model.init(jax.random.key(0, impl="rbg"))["marn"]}
    still = evaluate.evaluate_dataset(model, identity, objects, test_ds, **kw)
    n_inst = sum(len(test_ds[int(i)].instances.obj_id) for i in evaluate.subset_indices(
        len(test_ds), 2))  # fmt: skip
    diam = {o.obj_id: o.diameter_m for o in evaluate.objects_info(test_ds, objects)}
    seen, changed = 0, False
    for obj_id, e0 in still["errors"]["perturbed GT"].items():
        add0 = np.asarray(e0["add"])
        seen += len(add0)
        chord = 2 * math.sin(math.radians(45) / 2) * diam[obj_id]  # |(dR - I) R p|, |p| <= diam
        assert np.all(np.isfinite(add0)) and np.all(add0 > 0), obj_id
        assert np.all(add0 <= diam[obj_id] * cfg.train.perturb_trans_frac_max + chord + 1e-6)
        for stage in ("iter 1", "iter 2"):  # identity update: the pose does not move
            np.testing.assert_allclose(still["errors"][stage][obj_id]["add"], add0, atol=1e-6)
        # the same seed perturbs the same way whatever MARN does
        np.testing.assert_allclose(moved["errors"]["perturbed GT"][obj_id]["add"], add0)
        changed |= not np.allclose(moved["errors"]["iter 2"][obj_id]["add"], add0, atol=1e-5)
    assert seen == n_inst > 0 and changed


def test_cli_default_folder_per_evaluation(tiny_run, tmp_path, capsys):
    """Without --out each evaluation writes CHECKPOINT/eval/<init>_it<T>: a perturbed-GT
    evaluation after the PPN one keeps both, and plots draws both (after the tests above, so
    the estimators are compiled already)."""
    from jaxpose import plots

    run_dir = tmp_path / "tiny_run"
    shutil.copytree(tiny_run, run_dir, ignore=shutil.ignore_patterns("eval"))
    common = ["--checkpoint", str(run_dir), "--max-images", "2", "--no-progress"]
    evaluate.main(common)
    evaluate.main([*common, "--init", "perturbed-gt", "--iterations", "2", "--perturb-seed", "1"])
    assert "symmetric object" in capsys.readouterr().out  # the synthetic bowl and box
    found = {p.parent.name for p in (run_dir / "eval").glob("*/results.json")}
    assert found == {"ppn_it2", "perturbed-gt_it2"}
    stages = {
        name: json.loads((run_dir / "eval" / name / "results.json").read_text())["runs"][0][
            "tables"
        ].keys()
        for name in found
    }
    assert "PPN" in stages["ppn_it2"] and "perturbed GT" in stages["perturbed-gt_it2"]
    written = plots.main(["--eval", str(run_dir / "eval"), "--out", str(tmp_path / "plots")])
    assert sorted(p.name for p in written) == [
        "accuracy_evaluations.png", "accuracy_perturbed-gt_it2_tiny_run.png",
        "accuracy_ppn_it2_tiny_run.png",
    ]  # fmt: skip


def test_cli_errors_name_the_folder(tmp_path, capsys):
    missing = tmp_path / "no_such_run"
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(missing)])
    assert str(missing) in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(empty), "--no-progress"])
    assert "config.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(empty), str(empty), "--labels", "a"])
    assert "--labels" in capsys.readouterr().err


def test_console_script_is_cli_returning_none(monkeypatch, capsys):
    """`jaxpose-evaluate` runs `cli` (setuptools' wrapper does sys.exit(cli()): main's list of
    runs would print and exit 1 after a successful evaluation)."""
    import inspect
    import sys
    import tomllib

    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    scripts = tomllib.loads(pyproject.read_text())["project"]["scripts"]
    assert scripts["jaxpose-evaluate"] == "jaxpose.evaluate:cli"
    assert inspect.signature(evaluate.cli).return_annotation in (None, "None")
    monkeypatch.setattr(sys, "argv", ["jaxpose-evaluate", "--checkpoint", "/no/such/run"])
    with pytest.raises(SystemExit) as err:
        evaluate.cli()
    assert err.value.code == 2 and "/no/such/run" in capsys.readouterr().err


@pytest.mark.slow
def test_real_training_run(tiny_dataset_root, tmp_path):
    """A run made by train_and_evaluate (2 steps), then evaluate / predict / plots on it."""
    from jaxpose import plots, predict
    from jaxpose.config import load_config
    from jaxpose.train import train_and_evaluate

    cfg = load_config("configs/tiny", [*run_overrides(tiny_dataset_root), "train.eval_every=2",
                                       "data.max_eval_images=2", "train.log_every=1"])  # fmt: skip
    work = tmp_path / "run"
    train_and_evaluate(cfg, work)
    (run,) = evaluate.main(["--checkpoint", str(work), "--no-progress", "--max-images", "2"])
    assert run.step == 2
    predict.main(["--checkpoint", str(work), "--sample", "0", "--out", str(tmp_path / "p.png")])
    written = plots.main(["--run", str(work), "--out", str(tmp_path / "plots")])
    assert any(p.name == "train_losses.png" for p in written)


# ----------------------------------------------------------------------------- CLI errors


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize(
    "argv, match",
    [
        (["--split", "val"], r"split folder .*val does not exist \(folders: \["),
        (["--targets", "../t.json"], "targets_file: '../t.json' leaves the dataset root"),
        (["--targets", "nothere.json"], "missing BOP file .*nothere.json"),
        (["--dataset-root", "nowhere"], "--dataset-root nowhere is not a folder"),
        (["--step", "5"], r"no checkpoint step 5 in .*checkpoints \(steps: \[2\]\)"),
    ],
)
def test_evaluate_cli_bad_dataset_arguments(tiny_run, capsys, argv, match):
    from jaxpose import evaluate

    err = cli_error(capsys, evaluate.main, ["--checkpoint", str(tiny_run), "--no-progress", *argv])
    assert f"--checkpoint {tiny_run}" in err
    assert re.search(match, err), err


def test_default_out_names_split_and_step_only_when_given():
    """Evaluations of one run that differ in --init, --iterations, --split or --step write to
    different folders; the plain one keeps its name."""
    run = evaluate.RunResult("a", "/r", 7, None, "bop", "test", {"stages": ["PPN", "iter 1"]})
    out = lambda *a: evaluate.default_out("/r", *a).relative_to("/r").as_posix()  # noqa: E731
    assert out("ppn", [run]) == "eval/ppn_it1"
    assert out("perturbed-gt", [run]) == "eval/perturbed-gt_it1"
    assert out("ppn", [run], "val") == "eval/ppn_it1_val"
    assert out("ppn", [run], None, 50) == "eval/ppn_it1_step50"
    assert out("ppn", [run], "train", 0) == "eval/ppn_it1_train_step0"
