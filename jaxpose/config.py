"""Typed, validated configuration: frozen dataclasses, one file per setting under `configs/`.

A config file is a Python module with `get_config() -> Config` (big_vision style); size or
dataset variants import another config and override a few fields with `override`. Every field
can be overridden from the command line as `section.field=value`; unknown keys and values of
the wrong type are errors that name the key.

    cfg = load_config("configs/tiny", overrides=["train.steps=20", "model.dtype=bfloat16"])
"""

from __future__ import annotations

import dataclasses
import difflib
import fractions
import importlib.util
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes. `*_width` multiplies every channel count (1.0 = the paper's nets)."""

    ppn_width: float = 1.0
    # width of PPN's three decoder blocks alone (0: ppn_width); the blocks run on the 13 x 13
    # grid, so widening them costs little beside the backbone
    ppn_head_width: float = 0.0
    marn_width: float = 1.0
    marn_pose_width: float = 0.0  # width of MARN's residual pose block alone (0: marn_width)
    marn_flow_width: float = 0.0  # width of MARN's FlowNetS alone (0: marn_width)
    flownet_batch_norm: bool = False  # FlowNetS-BN layout (BatchNorm after each encoder conv)
    d_em: int = 32  # per-pixel embedding channels of the ResNet18 branch
    num_attention_maps: int = 8  # N; (d_em + 2) N = 272 channels into the pose block
    variant: int = 4  # MARN ablation variant 1-4 (paper, Sec. ablation); 4 = production
    dtype: str = "float32"  # compute dtype of all conv nets: float32 | bfloat16
    depth_prior_m: float = 0.8  # PPN depth head: t_z = depth_prior_m * exp(raw)
    # PPN rotation head: "quat" (the paper's quaternion) or "6d" (Zhou et al.'s continuous 6D
    # representation, beyond the paper; `jaxpose.models.ppn`)
    ppn_rotation: str = "quat"
    # PPN's rotation as seen along the ray through the object's centre (allocentric, beyond the
    # paper): a convolutional head sees the same appearance give the same output anywhere in
    # the image (`geometry.ray_rotation`); False: in the camera frame (egocentric, the paper)
    ppn_allocentric: bool = False
    # PPN's normalisation layers: "batch" (the paper's, what darknet weights hold) or "group"
    # (GroupNorm, beyond the paper: batch 2's statistics are noisy, and with them the net
    # computes another function in training than in inference; `jaxpose.models.common`)
    ppn_norm: str = "batch"
    # MARN's ResNet18 embedding's normalisation layers: "batch" (the paper's) or "group"
    marn_norm: str = "batch"
    reorg: str = "space_to_depth"  # passthrough layer: space_to_depth | darknet (C-trained YOLOv2)


@dataclass(frozen=True)
class DataConfig:
    """Where the images come from. `dataset="synthetic"` generates the built-in set on first use."""

    dataset: str = "synthetic"  # synthetic | lm | lmo | ycbv
    root: str = "data/synthetic"  # BOP dataset folder (created for synthetic)
    train_split: str = "train"
    test_split: str = "test"
    synthetic_scenes: int = 20  # train scenes generated on first use
    synthetic_images_per_scene: int = 25
    synthetic_test_scenes: int = 2
    synthetic_max_objects: int = 3
    synthetic_seed: int = 0
    # the objects' rotations: "uniform" over SO(3), or "hemisphere" (LINEMOD-like views from
    # the object's upper hemisphere, `jaxpose.data.synthetic.hemisphere_rotation`)
    synthetic_rotations: str = "uniform"
    image_height: int = 480
    image_width: int = 640
    max_objects: int = 4  # padded object slots per image
    num_workers: int = 2
    augment: bool = True
    occlusion_paste: bool = False  # pasted occluders (Occlusion setting)
    max_eval_images: int = 50


@dataclass(frozen=True)
class PipelineConfig:
    """Inference-time structure: decode, crops and the refinement scan."""

    iterations: int = 2  # 2 on LINEMOD, 4 on Occlusion / YCB-V
    crop_size: int = 256  # H = W of the MARN crops
    # fixed: the paper's crop_size window at native resolution; zoom: a window of `zoom` x the
    # projected box's larger side resized to crop_size (DeepIM), K_crop carrying the scale
    crop_mode: str = "fixed"
    zoom: float = 1.5
    # the zoom of iterations 2..T (0: `zoom`): once the first iteration has centred the object,
    # a tighter window gives the net more pixels of it (beyond the paper)
    zoom_later: float = 0.0
    # the paper masks the real crop to the current pose's projected box padded by epsilon_px;
    # False keeps the whole window (where a far-off start leaves the true object outside the box)
    box_mask: bool = True
    epsilon_px: float = 10.0  # projected-box padding of the real-image mask
    mask_softness_px: float = 1.0  # logistic edge of that mask (0 = hard), gives pose gradients
    conf_threshold: float = 0.3
    nms_iou: float = 0.3
    max_detections: int = 4
    stop_gradient_render: bool = False  # DeepIM-style: no gradient through the render
    # cut the gradient between refinement iterations (each starts from the last one's pose as a
    # constant; the first keeps the gradient into the initial pose): from random weights with
    # train.train_iterations=2, the gradient of the second iteration's losses through the render
    # and crop that its start pose sets drives MARN's rotation off (bench/NOTES.md, 2026-12-23)
    stop_gradient_iterations: bool = False
    # no gradient through where the real crop is cut (its window and K_crop follow the pose)
    stop_gradient_crop: bool = False
    # the refinement scan unrolled into straight-line code: inside XLA CPU's while loop the
    # convolutions' gradients keep layouts that run 5-11x slower (bench/NOTES.md, issue 18)
    unroll_iterations: bool = True
    dc_scale_px: float = 10.0  # MARN centre head output unit, crop pixels
    dt_z_scale_m: float = 0.05  # MARN depth head output unit, metres (fixed crops)
    dz_log_scale: float = 0.1  # MARN depth head output unit, log depth ratio (zoom crops)
    max_dc_px: float = 64.0  # clamp of one update's centre shift, crop pixels
    # how an iteration's new pose is made: "regress" (the paper: MARN's dq, dc, dz heads through
    # `bounded_update`) or "flow" (beyond the paper: the rigid motion that best explains MARN's
    # flow on the render's 3D points, `jaxpose.flow_pose`; variants 2-4), depth solved too
    # unless `flow_pose_depth` is False
    pose_update: str = "regress"
    flow_pose_iterations: int = 8
    flow_pose_depth: bool = True
    max_dt_z_m: float = 0.25
    min_t_z_m: float = 0.05  # poses are kept in front of the camera


@dataclass(frozen=True)
class LossConfig:
    """L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth (paper)."""

    alpha: float = 0.1
    beta: float = 0.05
    gamma: float = 0.1
    kappa: float = 0.01
    lambda_obj: float = 5.0  # L_conf weight on cells holding an object centre, early phase
    lambda_noobj: float = 0.5
    lambda_switch_epoch: int = 10  # from this epoch on both lambdas are 1
    num_points: int = 10_000  # model points M for L_pose / L_ref
    # L_pose as the paper writes it ("add": ADD(-S) of PPN's whole pose) or taken apart by
    # component ("disentangled": rotation, image centre and depth each against the ground
    # truth with the others exact, `losses.pose_loss_disentangled`), the rotation term
    # weighted by pose_rot_weight
    pose_form: str = "add"
    pose_rot_weight: float = 1.0
    sym_chunk: int = 1024
    # Beyond the paper, for nets that start from random weights (0 = the paper's L_total):
    # L_update, supervision of MARN's raw outputs by the ideal update to the ground truth, and
    # L_flow, end-point error of FlowNetS against the true render -> real flow
    update_weight: float = 0.0
    # weight of L_update's rotation term: early on rotation cannot be read from the crops yet and
    # its noisy gradient swamps the translation terms (bench/NOTES.md, issue 13)
    update_rot_weight: float = 1.0
    flow_weight: float = 0.0
    # L_flow as FlowNet trains (`supervision.multiscale_flow_loss` on FlowNetS's flow6..flow2)
    # instead of the end-point error of its full-resolution output alone
    flow_multiscale: bool = False
    orth_warmup_steps: int = 0  # kappa ramps linearly from 0 over these steps


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedule and the bookkeeping of a run."""

    seed: int = 0
    batch_size: int = 8
    epochs: int = 30
    steps: int = 0  # if > 0, stop after this many steps (overrides epochs)
    time_limit_s: float = 0.0  # if > 0, stop (checkpoint, evaluate) once training ran this long
    learning_rate: float = 1e-4
    # > 0: PPN's own peak rate, MARN keeping learning_rate (0: one rate for both); from random
    # weights PPN learns at 1e-3 where MARN learns nothing (bench/NOTES.md, issue 13)
    ppn_learning_rate: float = 0.0
    warmup_steps: int = 200
    schedule: str = "cosine"  # cosine | constant
    grad_clip_norm: float = 10.0
    # FlowNetS frozen for the first epochs (paper), only when its weights are imported
    # (train.init_from): freezing a randomly initialised FlowNetS would freeze noise
    freeze_flow_epochs: int = 2
    marn_gt_fraction: float = 0.5  # share of MARN inputs from perturbed GT; rest from PPN poses
    # PPN poses outside the perturbation range below (rotation or translation error) are
    # replaced by perturbed GT: early in training they are hundreds of mm off, beyond what one
    # bounded update can fix, and their L_ref drowns the signal of the refinable inputs
    marn_ppn_in_range_only: bool = True
    perturb_rot_deg_min: float = 5.0
    perturb_rot_deg_max: float = 45.0
    perturb_trans_frac_max: float = 1.0  # of the object diameter
    train_iterations: int = 2  # refinement iterations unrolled in training
    nan_policy: str = "skip"  # skip | stop: what a non-finite loss does
    log_every: int = 10
    eval_every: int = 500  # and after the last step; 0: no evaluation at all, not even then
    checkpoint_every: int = 200
    keep_checkpoints: int = 3
    distributed: bool = False  # call jax.distributed.initialize() (multi-host)
    init_from: str = ""  # comma-separated `python -m jaxpose.convert` outputs (pretrained nets)
    progress: bool = True


@dataclass(frozen=True)
class Config:
    name: str = "synthetic"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


_CHOICES = {
    "model.dtype": ("float32", "bfloat16"),
    "model.variant": (1, 2, 3, 4),
    "model.reorg": ("space_to_depth", "darknet"),
    "model.ppn_rotation": ("quat", "6d"),
    "model.ppn_norm": ("batch", "group"),
    "model.marn_norm": ("batch", "group"),
    "pipeline.crop_mode": ("fixed", "zoom"),
    "pipeline.pose_update": ("regress", "flow"),
    "data.dataset": ("synthetic", "lm", "lmo", "ycbv"),
    "data.synthetic_rotations": ("uniform", "hemisphere"),
    "train.schedule": ("cosine", "constant"),
    "train.nan_policy": ("skip", "stop"),
}


class ConfigError(ValueError):
    """A config key or value is wrong; the message names the key."""


def _unknown(key: str, known: list[str], also: list[str] | None = None) -> ConfigError:
    """The error for an unknown key, with the closest known one (or one of `also`, full keys
    elsewhere in the config) as a suggestion."""
    section, _, name = key.rpartition(".")
    close = [f"{section}.{c}" if section else c for c in difflib.get_close_matches(name, known, 1)]
    close = close or [k for k in also or [] if k.rpartition(".")[2] == name][:1]
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ConfigError(f"unknown config key {key!r} ({hint}known here: {', '.join(sorted(known))})")


def override(cfg: Any, _prefix: str = "", **changes: Any) -> Any:
    """`dataclasses.replace` with nested keys: `override(cfg, **{"train.steps": 10})`."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    names = [f.name for f in dataclasses.fields(cfg)]
    for head in list(nested) + list(flat):
        if head not in names:
            raise _unknown(_prefix + head, names)
    for head, sub in nested.items():
        if not dataclasses.is_dataclass(getattr(cfg, head)):
            raise ConfigError(f"{_prefix + head} is not a section, set it as {_prefix + head}=...")
        flat[head] = override(getattr(cfg, head), _prefix=f"{_prefix}{head}.", **sub)
    return dataclasses.replace(cfg, **flat)


def _coerce(key: str, text: str, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if tp is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected a boolean, got {text!r}")
    if tp is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            raise ConfigError(f"{key}: expected an integer, got {text!r}") from None
    if tp is float:
        try:  # fractions too: model.ppn_width=1/16
            value = float(fractions.Fraction(text.strip())) if "/" in text else float(text)
        except (ValueError, ZeroDivisionError):
            raise ConfigError(f"{key}: expected a number, got {text!r}") from None
        return value
    if tp is str:
        return text
    if origin in (tuple, list):
        try:
            values = json.loads(text)
        except json.JSONDecodeError:
            raise ConfigError(f"{key}: expected a JSON list, got {text!r}") from None
        return tuple(values)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if text.lower() in ("none", "null"):
            return None
        return _coerce(key, text, args[0])
    raise ConfigError(f"{key}: cannot parse values of type {tp}")


def _field_type(cfg: Any, path: list[str], key: str) -> Any:
    obj = cfg
    for i, part in enumerate(path):
        if not dataclasses.is_dataclass(obj):
            raise ConfigError(f"unknown config key {key!r}")
        hints = typing.get_type_hints(type(obj))
        if part not in hints:
            nested = [f"{s.name}.{f.name}" for s in dataclasses.fields(obj)
                      if dataclasses.is_dataclass(getattr(obj, s.name))
                      for f in dataclasses.fields(getattr(obj, s.name))]  # fmt: skip
            raise _unknown(key, list(hints), nested if i == 0 else [])
        if i == len(path) - 1:
            return hints[part]
        obj = getattr(obj, part)
    raise ConfigError(f"unknown config key {key!r}")


def validate(cfg: Config) -> Config:
    """Type-check every field and the enumerated choices; returns `cfg`."""

    def walk(obj: Any, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            key = f"{prefix}{f.name}"
            value = getattr(obj, f.name)
            tp = hints[f.name]
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
                continue
            ok = (
                (tp is bool and isinstance(value, bool))
                or (tp is int and isinstance(value, int) and not isinstance(value, bool))
                or (tp is float and isinstance(value, int | float) and not isinstance(value, bool))
                or (tp is str and isinstance(value, str))
            )
            if not ok:
                raise ConfigError(f"{key}: expected {tp.__name__}, got {value!r}")
            if tp is float and math.isnan(value):
                raise ConfigError(f"{key}: expected a number, got nan")
            if key in _CHOICES and value not in _CHOICES[key]:
                raise ConfigError(f"{key}: must be one of {_CHOICES[key]}, got {value!r}")

    walk(cfg, "")
    p = cfg.pipeline
    if p.iterations < 0 or cfg.train.train_iterations < 0:
        raise ConfigError("pipeline.iterations and train.train_iterations must be >= 0")
    if p.pose_update == "flow" and cfg.model.variant == 1:
        raise ConfigError("pipeline.pose_update='flow' needs MARN's flow: model.variant 2, 3 or 4")
    if p.zoom_later < 0 or (p.zoom_later > 0 and p.crop_mode != "zoom"):
        raise ConfigError(
            "pipeline.zoom_later must be 0 (the first iteration's zoom) or > 0 with "
            f"pipeline.crop_mode='zoom', got {p.zoom_later} with {p.crop_mode!r}"
        )
    if p.crop_size % 64:
        raise ConfigError(f"pipeline.crop_size must be a multiple of 64, got {p.crop_size}")
    if not 0.0 <= cfg.train.marn_gt_fraction <= 1.0:
        raise ConfigError("train.marn_gt_fraction must lie in [0, 1]")
    if cfg.train.batch_size < 1:
        raise ConfigError("train.batch_size must be >= 1")
    if cfg.train.learning_rate <= 0 or cfg.train.ppn_learning_rate < 0:
        raise ConfigError(
            "train.learning_rate must be > 0 and train.ppn_learning_rate >= 0 (0: PPN at "
            f"train.learning_rate), got {cfg.train.learning_rate} and "
            f"{cfg.train.ppn_learning_rate}"
        )
    if cfg.loss.pose_form not in ("add", "disentangled"):
        raise ConfigError(
            f"loss.pose_form must be 'add' or 'disentangled', got {cfg.loss.pose_form!r}"
        )
    if cfg.loss.pose_rot_weight < 0:
        raise ConfigError(f"loss.pose_rot_weight must be >= 0, got {cfg.loss.pose_rot_weight}")
    m = cfg.model
    if (
        min(m.ppn_width, m.marn_width) <= 0
        or min(m.marn_pose_width, m.marn_flow_width, m.ppn_head_width) < 0
    ):
        raise ConfigError(
            "model.*_width must be > 0 (model.marn_pose_width: >= 0, model.marn_flow_width: "
            ">= 0; 0 = marn_width; model.ppn_head_width: >= 0; 0 = ppn_width)"
        )
    return cfg


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply `section.field=value` strings, typed by the dataclass fields."""
    changes = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip().lstrip("-")
        if not sep:
            raise ConfigError(f"override {item!r} is not of the form section.field=value")
        tp = _field_type(cfg, key.split("."), key)
        if dataclasses.is_dataclass(tp):
            raise ConfigError(f"{key} is a section, set one of its fields")
        changes[key] = _coerce(key, text, tp)
    return validate(override(cfg, **changes))


def resolve_config_path(name: str) -> Path:
    """`configs/tiny`, `configs/tiny.py` or `tiny` -> the config file's path."""
    candidates = [
        Path(name),
        Path(name + ".py"),
        Path("configs") / name,
        Path("configs") / (name + ".py"),
    ]
    repo_configs = Path(__file__).resolve().parent.parent / "configs"
    candidates += [repo_configs / Path(name).name, repo_configs / (Path(name).name + ".py")]
    for c in candidates:
        if c.is_file() and c.suffix == ".py":
            return c
    raise ConfigError(
        f"config {name!r} not found (looked for {', '.join(map(str, candidates[:4]))})"
    )


def load_config(name: str, overrides: list[str] | None = None) -> Config:
    """Load `get_config()` from a config file and apply command-line overrides."""
    path = resolve_config_path(name)
    spec = importlib.util.spec_from_file_location(f"jaxpose_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    try:
        spec.loader.exec_module(module)
        if not hasattr(module, "get_config"):
            raise ConfigError("defines no get_config()")
        cfg = module.get_config()
        if not isinstance(cfg, Config):
            raise ConfigError("get_config() must return jaxpose.config.Config")
        validate(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    except Exception as e:  # a broken config file: name it (the cause stays chained)
        raise ConfigError(f"{path}: cannot load the config ({type(e).__name__}: {e})") from e
    return apply_overrides(cfg, overrides or [])


def to_dict(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(data: dict[str, Any]) -> Config:
    """Inverse of `to_dict` (checkpoint metadata); unknown keys are errors."""
    flat: dict[str, Any] = {}

    def walk(d: dict[str, Any], prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, prefix + k + ".")
            else:
                flat[prefix + k] = tuple(v) if isinstance(v, list) else v

    walk(data, "")
    return validate(override(Config(), **flat))
