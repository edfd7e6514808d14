"""Plots: accuracy curves on hand-made errors (known values, consistent with VOCap), the
training-log parser, and PNGs checked for the series' colours, not only for existence."""

import json
import math

import numpy as np
import pytest

from jaxpose import plots
from jaxpose.metrics import vocap_auc
from jaxpose.predict import read_image

pytest.importorskip("matplotlib")


def _rgb(hex_color):
    return np.array([int(hex_color[k : k + 2], 16) for k in (1, 3, 5)])


def _has_colour(image, hex_color, tol=40, min_pixels=20):
    d = np.abs(image.astype(int) - _rgb(hex_color)).sum(-1)
    return int((d < tol).sum()) >= min_pixels


def test_accuracy_curve_known_values():
    thr, acc = plots.accuracy_curve([0.01, 0.03, None, math.inf, 0.2], max_threshold=0.1, num=11)
    np.testing.assert_allclose(thr, np.linspace(0, 0.1, 11))
    # strictly below the threshold counts; misses (None, inf) and 0.2 never do
    np.testing.assert_allclose(acc, [0, 0, 0.2, 0.2, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4])
    thr, acc = plots.accuracy_curve([], num=5)
    assert acc.tolist() == [0.0] * 5
    with pytest.raises(ValueError):
        plots.accuracy_curve([0.1], num=1)


def test_accuracy_curve_area_is_the_vocap_auc():
    """The toolbox's AUC is the area under this curve up to its right-endpoint rule, which
    overestimates by at most one step of the curve (1 / n) over the whole range."""
    rng = np.random.default_rng(0)
    errors = np.concatenate([rng.uniform(0, 0.12, 200), [math.inf] * 20])
    thr, acc = plots.accuracy_curve(errors, 0.1, num=20001)
    area = np.trapezoid(acc, thr) / 0.1
    assert 0 <= vocap_auc(errors) - area <= 1.0 / len(errors) + 1e-4
    assert area == pytest.approx(np.mean(np.clip(0.1 - errors, 0, None)) / 0.1, abs=1e-3)


def test_read_metrics_jsonl_groups_by_split_and_sorts(tmp_path):
    rows = [
        {"step": 20, "split": "train", "L_total": 1.0, "finite": True, "note": "x"},
        {"step": 10, "split": "train", "L_total": 2.0},
        {"step": 20, "split": "eval", "PPN/ADD(-S)": 5.0},
    ]
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    log = plots.read_metrics_jsonl(path)
    steps, values = log["train"]["L_total"]
    assert steps.tolist() == [10, 20] and values.tolist() == [2.0, 1.0]
    assert "finite" not in log["train"] and "note" not in log["train"]  # bools, strings
    assert log["eval"]["PPN/ADD(-S)"][1].tolist() == [5.0]
    path.write_text('{"step": 1}\n{oops\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2"):
        plots.read_metrics_jsonl(path)
    with pytest.raises(FileNotFoundError, match="nope"):
        plots.read_metrics_jsonl(tmp_path / "nope.jsonl")


def test_training_curves_png_content(tmp_path):
    log = {
        "train": {
            "L_total": (np.arange(1.0, 6.0), np.array([5.0, 4, 3, 2, 1])),
            "L_pose": (np.arange(1.0, 6.0), np.array([3.0, 2, 2, 1, 0.5])),
            "grad_norm": (np.arange(1.0, 6.0), np.ones(5)),
        },
        "eval": {
            "PPN/ADD(-S)": (np.array([5.0]), np.array([10.0])),
            "iter2/ADD(-S)": (np.array([5.0]), np.array([20.0])),
        },
    }
    paths = plots.plot_training_curves(log, tmp_path)
    assert [p.name for p in paths] == ["train_losses.png", "train_stats.png", "eval_metrics.png"]
    losses = read_image(tmp_path / "train_losses.png")
    assert _has_colour(losses, plots.STAGE_COLORS[0]) and _has_colour(losses, plots.STAGE_COLORS[1])
    ev = read_image(tmp_path / "eval_metrics.png")
    # one panel (ADD(-S)), a marker per stage
    assert _has_colour(ev, plots.STAGE_COLORS[0]) and _has_colour(ev, plots.STAGE_COLORS[1])
    assert plots.plot_training_curves({}, tmp_path / "none") == []


def test_accuracy_curves_png_content(tmp_path):
    curves = {
        "PPN": {"a": [0.05, None], "b": [0.01]},
        "iter 1": {"a": [0.01, 0.02], "b": [0.005]},
    }
    path = plots.plot_accuracy_curves(curves, tmp_path / "acc.png")
    im = read_image(path)
    assert im.shape[0] > 100 and im.shape[1] > 300  # 3 panels: a, b, All objects
    for k in range(2):
        assert _has_colour(im, plots.STAGE_COLORS[k], min_pixels=100), k


def test_cli_run_and_eval_folders(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    rows = [{"step": s, "split": "train", "L_total": 1.0 / s} for s in (1, 2, 3)]
    rows.append({"step": 3, "split": "eval", "iter1/ADD(-S)": 30.0})
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    errors = {
        "v1": {"PPN": {"a": {"adds": [0.02, None], "add_s": [0.03, None], "proj": [4.0, None]}}},
        "v2": {"PPN": {"a": {"adds": [0.01, 0.2], "add_s": [0.01, 0.2], "proj": [1.0, 9.0]}}},
    }
    (run / "eval" / "errors.json").write_text(json.dumps(errors))
    out = tmp_path / "plots"
    written = plots.main(["--run", str(run), "--out", str(out)])
    names = sorted(p.name for p in written)
    assert names == [
        "accuracy_runs.png", "accuracy_v1.png", "accuracy_v2.png", "eval_metrics.png",
        "train_losses.png",
    ]  # fmt: skip
    assert _has_colour(read_image(out / "accuracy_runs.png"), plots.STAGE_COLORS[1])
    with pytest.raises(SystemExit):
        plots.main(["--run", str(tmp_path / "gone"), "--out", str(out)])
    assert "gone" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plots.main(["--eval", str(tmp_path), "--out", str(out)])
    assert "errors.json" in capsys.readouterr().err


def test_missing_matplotlib_is_a_clear_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_mpl(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mpl)
    with pytest.raises(ImportError, match="pip install matplotlib"):
        plots._figure()
