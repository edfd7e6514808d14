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


def _brute_force_area(errors, max_threshold=0.1, num=200001):
    thr = np.linspace(0.0, max_threshold, num)
    e = np.array([math.inf if v is None else v for v in errors])
    return np.trapezoid(np.mean(e[None, :] < thr[:, None], axis=1), thr) / max_threshold


def test_curve_area_is_the_integral_of_the_accuracy_curve():
    rng = np.random.default_rng(1)
    for errors in ([0.095], [None], [], [0.0, 0.2, None], list(rng.uniform(0, 0.15, 50))):
        want = _brute_force_area(errors) if errors else 0.0
        assert plots.curve_area(errors) == pytest.approx(want, abs=1e-4), errors


def test_vocap_at_one_instance_against_brute_force():
    """One instance at 9.5 cm: accuracy is 0 up to 9.5 cm, so the area under the curve is 5 %.
    The YCB-Video toolbox's VOCap (metrics.vocap_auc, as plot_accuracy_keyframe.m: accuracy
    (1..n)/n taken at each error's threshold from the left) gives 100 %: its right-endpoint
    rule overestimates by up to 1/n, all of it at n = 1. The tables keep the toolbox's value
    (comparable with the papers); the figure shows n and, where they differ, the area."""
    assert vocap_auc([0.095]) == pytest.approx(1.0)
    assert _brute_force_area([0.095]) == pytest.approx(0.05, abs=1e-4)
    assert plots.curve_area([0.095]) == pytest.approx(0.05)
    # the bias is at most 1 / n, and shrinks as 1 / n
    rng = np.random.default_rng(0)
    for n in (1, 2, 10, 100):
        errors = list(rng.uniform(0, 0.1, n))
        bias = vocap_auc(errors) - _brute_force_area(errors)
        assert -1e-4 <= bias <= 1.0 / n + 1e-4, n


def test_accuracy_legend_gives_n_and_the_area_where_it_differs():
    rng = np.random.default_rng(0)
    many = list(rng.uniform(0.0, 0.1, 400))
    curves = {"perturbed GT": {"mug": [0.095], "drill": many}, "iter 1": {"mug": [0.02]}}
    fig = plots.accuracy_figure(curves, title="perturbed-gt_it2")
    assert fig._suptitle.get_text() == "perturbed-gt_it2"
    axes = _labelled(fig)
    assert [ax.get_title() for ax in axes] == ["mug", "drill", "All objects"]
    mug, drill, pooled = (ax.get_legend() for ax in axes)
    assert mug.get_title().get_text() == "AUC, n = 1"
    assert [t.get_text() for t in mug.get_texts()] == [
        "perturbed GT: 100.0 (area 5.0)",
        "iter 1: 100.0 (area 80.0)",
    ]
    assert drill.get_title().get_text() == "AUC, n = 400"
    (text,) = [t.get_text() for t in drill.get_texts()]
    assert text == f"perturbed GT: {100 * vocap_auc(many):.1f}"  # n = 400: no area needed
    assert pooled.get_title().get_text() == "AUC"  # the series pool 401 and 1 instances
    assert [t.get_text() for t in pooled.get_texts()] == [
        f"perturbed GT: {100 * vocap_auc([0.095, *many]):.1f}, n = 401",
        "iter 1: 100.0 (area 80.0), n = 1",
    ]
    assert any("VOCap" in t.get_text() for t in fig.texts)  # the footnote on the AUC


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


def _labelled(fig):
    """Every axes of fig with its title, x and y labels set."""
    for ax in fig.axes:
        assert ax.get_xlabel() and ax.get_ylabel(), ax.get_title()
    return fig.axes


def test_l_ref_and_its_input_are_told_apart():
    """Equal L_ref and L_ref_input (a MARN that does not move the pose) used to be one line:
    now the input is a wide pale dashed band with other markers, and a ratio panel reads 1."""
    steps = np.arange(10.0, 160.0, 10.0)
    values = np.linspace(0.2, 0.1, len(steps))
    losses = {
        "L_total": (steps, values * 3),
        "L_ref": (steps, values),
        "L_ref_input": (steps, values.copy()),
    }
    fig = plots.losses_figure(losses)
    ax, ax_ratio = _labelled(fig)
    lines = {line.get_label(): line for line in ax.get_lines()}
    ref, ref_in = lines["L_ref"], lines["L_ref_input"]
    np.testing.assert_array_equal(ref.get_ydata(), ref_in.get_ydata())
    assert ref.get_color() == ref_in.get_color()  # the same loss, on other poses
    assert ref.get_linestyle() != ref_in.get_linestyle()
    assert ref.get_marker() != ref_in.get_marker()
    assert (
        ref_in.get_linewidth() > 2 * ref.get_linewidth() and ref_in.get_zorder() < ref.get_zorder()
    )
    assert len({line.get_marker() for line in ax.get_lines()}) == 3
    assert ax.get_yscale() == "log"
    (ratio,) = [line for line in ax_ratio.get_lines() if line.get_label() == "L_ref / L_ref_input"]
    np.testing.assert_allclose(ratio.get_ydata(), 1.0)
    assert "L_ref / L_ref_input" in ax_ratio.get_ylabel()
    # without L_ref_input: one panel
    assert len(plots.losses_figure({"L_total": losses["L_total"]}).axes) == 1


def test_eval_metrics_curves_over_steps_and_by_stage():
    steps = np.array([100.0, 200.0, 300.0])
    ev = {
        "PPN/ADD(-S)": (steps, np.array([1.0, 2, 3])),
        "iter1/ADD(-S)": (steps, np.array([2.0, 4, 6])),
        "PPN/2D-Proj": (steps, np.array([5.0, 6, 7])),
        "iter1/2D-Proj": (steps, np.array([6.0, 8, 9])),
        "fps": (steps, np.array([3.0, 3, 3])),
    }
    axes = _labelled(plots.eval_figure(ev))
    assert [ax.get_title() for ax in axes] == ["ADD(-S)", "2D-Proj", "fps", "by stage at step 300"]
    add = {line.get_label(): line for line in axes[0].get_lines()}
    assert set(add) == {"PPN", "iter1"}
    for line in add.values():  # a curve over the steps, a marker at every evaluation
        assert len(line.get_xdata()) == 3 and line.get_marker() not in (None, "None", "")
        assert line.get_markevery() == 1
    assert axes[0].get_ylabel() == "ADD(-S) (%)" and axes[2].get_ylabel() == "fps (images/s)"
    by_stage = {line.get_label(): line for line in axes[3].get_lines()}
    np.testing.assert_array_equal(by_stage["ADD(-S) (%)"].get_ydata(), [3.0, 6.0])
    # a single evaluation: markers, with the values written beside them
    one = {k: (x[-1:], y[-1:]) for k, (x, y) in ev.items()}
    axes = plots.eval_figure(one).axes
    texts = sorted(t.get_text() for t in axes[0].texts)
    assert texts == ["3.0", "6.0"]
    assert all(line.get_marker() not in (None, "None", "") for line in axes[0].get_lines())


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


def _errors(scale):
    return {
        "PPN": {"a": {"adds": [0.02 * scale, None], "add_s": [0.03, None], "proj": [4.0, None]}}
    }


def test_cli_run_and_eval_folders(tmp_path, capsys):
    """A run with the older single eval/errors.json (two runs side by side) and two folders of
    the current layout, eval/<init>_it<T>: all drawn by default, each file named by its
    evaluation; --eval picks some, by name (with --run) or by folder."""
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    rows = [{"step": s, "split": "train", "L_total": 1.0 / s} for s in (1, 2, 3)]
    rows.append({"step": 3, "split": "eval", "iter1/ADD(-S)": 30.0})
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "eval" / "errors.json").write_text(json.dumps({"v1": _errors(1), "v2": _errors(2)}))
    for name in ("ppn_it2", "perturbed-gt_it4"):
        (run / "eval" / name).mkdir()
        (run / "eval" / name / "errors.json").write_text(json.dumps({"run": _errors(3)}))
    out = tmp_path / "plots"
    written = plots.main(["--run", str(run), "--out", str(out)])
    names = sorted(p.name for p in written)
    assert names == [
        "accuracy_eval_runs.png", "accuracy_eval_v1.png", "accuracy_eval_v2.png",
        "accuracy_evaluations.png", "accuracy_perturbed-gt_it4_run.png", "accuracy_ppn_it2_run.png",
        "eval_metrics.png", "train_losses.png",
    ]  # fmt: skip
    assert "perturbed-gt_it4" in capsys.readouterr().out
    assert _has_colour(read_image(out / "accuracy_eval_runs.png"), plots.STAGE_COLORS[1])
    # the comparison has the last stage of every run of every evaluation: 4 lines
    assert _has_colour(read_image(out / "accuracy_evaluations.png"), plots.STAGE_COLORS[3])
    written = plots.main(["--run", str(run), "--eval", "ppn_it2", "--out", str(tmp_path / "one")])
    assert sorted(p.name for p in written) == [
        "accuracy_ppn_it2_run.png", "eval_metrics.png", "train_losses.png"
    ]  # fmt: skip
    folder = run / "eval" / "perturbed-gt_it4"
    written = plots.main(["--eval", str(folder), "--out", str(tmp_path / "two")])
    assert [p.name for p in written] == ["accuracy_perturbed-gt_it4_run.png"]
    with pytest.raises(SystemExit):
        plots.main(["--run", str(run), "--eval", "ppn_it9", "--out", str(out)])
    err = capsys.readouterr().err
    assert "ppn_it9" in err and "ppn_it2" in err  # what there is to choose from
    with pytest.raises(SystemExit):
        plots.main(["--run", str(tmp_path / "gone"), "--out", str(out)])
    assert "gone" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plots.main(["--eval", str(tmp_path), "--out", str(out)])
    assert "errors.json" in capsys.readouterr().err


def test_console_script_exits_0(tmp_path, monkeypatch):
    """`jaxpose-plots` runs `cli`: setuptools' wrapper calls sys.exit(cli()), and main's list
    of paths would make that exit status 1."""
    import sys
    import tomllib
    from pathlib import Path

    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    scripts = tomllib.loads(pyproject.read_text())["project"]["scripts"]
    assert scripts["jaxpose-plots"] == "jaxpose.plots:cli"
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"step": 1, "L_total": 1.0}\n')
    monkeypatch.setattr(sys, "argv", ["jaxpose-plots", "--run", str(run), "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as done:
        sys.exit(plots.cli())
    assert done.value.code is None and (tmp_path / "train_losses.png").is_file()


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
