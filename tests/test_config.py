"""jaxpose.config: overrides, config files and names; every error names the key or file."""

import dataclasses
from pathlib import Path

import pytest

from jaxpose.config import ConfigError, load_config, to_dict

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.py"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_config_loads_and_validates(path):
    cfg = load_config(str(path))
    assert dataclasses.is_dataclass(cfg) and cfg.name


def test_cpu_config_is_tiny_trained_longer():
    """configs/cpu changes only the schedule (L_conf's weighting included), PPN's rate, the
    number of training scenes, the bookkeeping and the evaluation's size."""
    tiny, cpu = to_dict(load_config("tiny")), to_dict(load_config("cpu"))
    changed = {
        f"{section}.{k}"
        for section, fields in tiny.items()
        if isinstance(fields, dict)
        for k, v in fields.items()
        if cpu[section][k] != v
    }
    assert changed == {
        "train.steps",
        "train.time_limit_s",
        "train.warmup_steps",
        "train.log_every",
        "train.eval_every",
        "train.checkpoint_every",
        "data.max_eval_images",
        "data.root",
        "data.synthetic_scenes",
        "train.ppn_learning_rate",
        "loss.lambda_switch_epoch",
    }


@pytest.mark.parametrize(
    "override, match",
    [
        ("train.stepz=3", r"unknown config key 'train.stepz' \(did you mean 'train.steps'\?"),
        ("steps=3", r"unknown config key 'steps' \(did you mean 'train.steps'\?"),
        ("trian.steps=3", r"unknown config key 'trian.steps' \(did you mean 'train.steps'"),
        ("train.steps.x=3", "unknown config key 'train.steps.x'"),
        ("train.steps=abc", "train.steps: expected an integer, got 'abc'"),
        ("train.steps=1.5", "train.steps: expected an integer, got '1.5'"),
        ("train.steps=", "train.steps: expected an integer, got ''"),
        ("train.learning_rate=fast", "train.learning_rate: expected a number, got 'fast'"),
        ("train.learning_rate=nan", "train.learning_rate: expected a number, got nan"),
        ("data.augment=maybe", "data.augment: expected a boolean, got 'maybe'"),
        ("model.dtype=float16", r"model.dtype: must be one of \('float32', 'bfloat16'\)"),
        ("model.variant=5", r"model.variant: must be one of \(1, 2, 3, 4\), got 5"),
        ("pipeline.crop_size=100", "pipeline.crop_size must be a multiple of 64, got 100"),
        ("model.ppn_rotation=euler", r"model.ppn_rotation: must be one of \('quat', '6d'\)"),
        ("data.synthetic_rotations=upright", r"data.synthetic_rotations: must be one of"),
        ("pipeline.zoom_later=-1", r"pipeline.zoom_later must be 0 .* got -1.0 with 'zoom'"),
        ("train.batch_size=0", "train.batch_size must be >= 1"),
        ("train.learning_rate=0", r"train.learning_rate must be > 0 .*got 0.0 and 0.0"),
        ("train.ppn_learning_rate=-1e-3", r"train.ppn_learning_rate >= 0 .*got 0.0003 and -0.001"),
        ("model.marn_width=0", r"model.\*_width must be > 0"),
        ("model.marn_pose_width=-1", r"model.marn_pose_width: >= 0"),
        ("model.ppn_head_width=-0.5", r"model.ppn_head_width: >= 0"),
        ("train.steps", "override 'train.steps' is not of the form section.field=value"),
        ("train=3", "train is a section, set one of its fields"),
    ],
)
def test_config_override_errors_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("configs/tiny", [override])


def test_config_fraction_override_is_accepted():
    assert load_config("configs/tiny", ["model.ppn_width=1/8"]).model.ppn_width == 0.125


@pytest.mark.parametrize(
    "source, match",
    [
        ("def get_config():\n    return override(Config(), **{'train.stepz': 3})\n",
         r"bad_cfg.py: unknown config key 'train.stepz' \(did you mean 'train.steps'"),
        ("def get_config():\n    return override(Config(), **{'train.steps': '3'})\n",
         r"bad_cfg.py: train.steps: expected int, got '3'"),
        ("def get_config(:\n", r"bad_cfg.py: cannot load the config \(SyntaxError"),
        ("import no_such_module_xyz\n", r"bad_cfg.py: cannot load the config \(ModuleNotFound"),
        ("x = 1\n", r"bad_cfg.py: defines no get_config\(\)"),
        ("def get_config():\n    return {'train': {}}\n", r"get_config\(\) must return jaxpose"),
    ],
)  # fmt: skip
def test_config_file_errors_name_the_file(tmp_path, source, match):
    path = tmp_path / "bad_cfg.py"
    path.write_text("from jaxpose.config import Config, override\n" + source)
    with pytest.raises(ConfigError, match=match):
        load_config(str(path))


def test_unknown_config_name():
    with pytest.raises(ConfigError, match=r"config 'configs/tiyn' not found \(looked for"):
        load_config("configs/tiyn")


def test_config_choices_are_the_ones_the_code_implements():
    """config._CHOICES repeats (config imports no model code) the values that the nets and the
    generator implement; a value added to one side only would be accepted and then fail, or be
    rejected though it works."""
    from jaxpose import config
    from jaxpose.data import synthetic
    from jaxpose.models import common, ppn

    assert config._CHOICES["model.ppn_rotation"] == ppn.ROTATIONS
    assert config._CHOICES["model.ppn_norm"] == common.NORMS
    assert config._CHOICES["model.marn_norm"] == common.NORMS
    assert config._CHOICES["data.synthetic_rotations"] == synthetic.ROTATIONS
