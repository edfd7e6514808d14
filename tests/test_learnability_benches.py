"""bench/marn_learnability.py and bench/ppn_learnability.py end to end on the tiny test
dataset: they train (the nets change), score held-out images at step 0 and at the end, and
write the JSON that bench/NOTES.md quotes, with the numbers at initialisation that the nets'
heads fix (MARN's zero-initialised pose head: the identity update, ratio 1; PPN's: a nearly
flat confidence of 0.5)."""

import json

import numpy as np
import pytest
from conftest import dataset_overrides

from bench import marn_learnability, ppn_learnability

STEPS = 3


def _common(root, out) -> list[str]:
    return [
        "--config", "configs/tiny", "--steps", str(STEPS), "--score", "test",
        "--score-images", "2", "--score-every", str(STEPS), "--window", "1", "--out", str(out),
        *dataset_overrides(root), "data.num_workers=0", "loss.num_points=200",
        f"train.steps={STEPS}",
    ]  # fmt: skip


def test_marn_learnability_trains_and_scores(tiny_dataset_root, tmp_path):
    out = tmp_path / "marn.json"
    marn_learnability.main(
        [
            *_common(tiny_dataset_root, out),
            "--iterations",
            "2",
            "--anneal-by-time",  # over 5 minutes: the 3 steps run at falling rates near 1
            "--minutes",
            "5",
            "model.variant=1",
            "loss.flow_weight=0",
        ]  # fmt: skip
    )
    d = json.loads(out.read_text())
    assert d["meta"]["score"] == "test" and d["meta"]["cfg"]["train"]["marn_gt_fraction"] == 1.0
    assert d["meta"]["anneal_by_time"] and d["meta"]["cfg"]["train"]["schedule"] == "constant"
    lr = [r["lr_factor"] for r in d["rows"]]
    assert all(0.01 < x < 1.0 for x in lr) and lr == sorted(lr, reverse=True), lr
    first, last = d["scores"][0], d["scores"][-1]
    assert (first["steps"], last["steps"]) == (0, STEPS) and first["instances"] >= 1
    # the identity update: refinement moves nothing yet (up to float32 rounding of the update)
    np.testing.assert_allclose(first["ratio"], 1.0, atol=1e-5)
    assert len(first["add_s_acc"]) == 3 and len(first["lateral_pct"]) == 3  # input + 2 its.
    assert np.max(np.abs(np.subtract(last["ratio"], 1.0))) > 1e-4  # the Adam steps moved MARN
    assert np.all(np.isfinite(last["ratio"]))
    assert [r["steps"] for r in d["rows"]] == list(range(1, STEPS + 1))
    for r in d["rows"]:
        assert r["L_ref"] > 0 and r["L_ref_input"] > 0 and np.isfinite(r["L_total"])


def test_ppn_learnability_trains_and_scores(tiny_dataset_root, tmp_path):
    out = tmp_path / "ppn.json"
    ppn_learnability.main([*_common(tiny_dataset_root, out), "--score-train", "3"])
    d = json.loads(out.read_text())
    assert d["meta"]["cfg"]["train"]["train_iterations"] == 0  # PPN alone
    assert not d["meta"]["anneal_by_time"] and all(r["lr_factor"] == 1.0 for r in d["rows"])
    # the training images scored beside the held-out ones, at every score
    assert d["meta"]["score_train_images"] == 3
    assert all(s["train"]["instances"] >= 1 for s in d["scores"])
    assert d["scores"][-1]["train"]["conf_obj"] != d["scores"][0]["train"]["conf_obj"]
    first, last = d["scores"][0], d["scores"][-1]
    assert (first["steps"], last["steps"]) == (0, STEPS) and first["instances"] >= 1
    np.testing.assert_allclose([first["conf_obj"], first["conf_bg"]], 0.5, atol=1e-2)
    assert last["conf_obj"] != first["conf_obj"]  # trained
    for k in ("top1", "recall", "cell_add_s", "det_add_s"):
        assert 0.0 <= last[k] <= 100.0
    assert [r["steps"] for r in d["rows"]] == list(range(1, STEPS + 1))
    assert all(r["L_pose"] > 0 and r["L_conf"] > 0 for r in d["rows"])


def test_ppn_learnability_fixed_batches_fit_what_it_trains_on(tiny_dataset_root, tmp_path):
    """--fixed-batches 1: every step sees one batch, which the "train" scores are of; 20 Adam
    steps at 1e-3 on it lower L_pose (memorisation), which fresh batches need not do."""
    out = tmp_path / "ppn_fixed.json"
    steps = 20
    args = _common(tiny_dataset_root, out)
    args[args.index("--steps") + 1] = str(steps)
    args[args.index("--score-every") + 1] = str(steps)
    args[-1] = f"train.steps={steps}"
    ppn_learnability.main([*args, "--fixed-batches", "1", "train.learning_rate=1e-3"])
    d = json.loads(out.read_text())
    assert d["meta"]["score_train_images"] == 0  # the fixed batch, not --score-train's images
    first, last = d["scores"][0]["train"], d["scores"][-1]["train"]
    assert first["instances"] == last["instances"] >= 1
    rows = d["rows"]
    assert np.mean([r["L_pose"] for r in rows[-5:]]) < np.mean([r["L_pose"] for r in rows[:5]])


def test_ppn_learnability_rejects_fit_options_it_cannot_honour(tiny_dataset_root, tmp_path, capsys):
    args = _common(tiny_dataset_root, tmp_path / "x.json")
    with pytest.raises(SystemExit):
        ppn_learnability.main([*args, "--fixed-batches", "1", "--score-train", "2"])
    assert "leave out --score-train" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # 4 training images give 2 batches of 2
        ppn_learnability.main([*args, "--fixed-batches", "5"])
    assert "--fixed-batches 5: the training split gives 2 batches" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # no cosine for --anneal-by-time to run over the time
        ppn_learnability.main([*args, "--anneal-by-time", "train.schedule=constant"])
    assert "--anneal-by-time replaces train.schedule=cosine" in capsys.readouterr().err
