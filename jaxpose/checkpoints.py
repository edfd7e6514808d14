"""Train state and its checkpoints: the state struct and optimiser, orbax I/O with a sha256
manifest checked on restore, pretrained sub-networks grafted in, and a trained run loaded from
its workdir (`load_trained`, what evaluation and prediction start from)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct

from jaxpose.config import Config, ConfigError, from_dict
from jaxpose.data.datasets import build_datasets
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel


@struct.dataclass
class TrainState:
    """Everything a step changes: variables (params + batch stats), optimiser state, step."""

    variables: Any
    opt_state: Any
    step: jax.Array


def params_of(variables: Any) -> dict[str, Any]:
    return {k: v["params"] for k, v in variables.items()}


def with_params(variables: Any, params: dict[str, Any]) -> Any:
    return {k: {**v, "params": params[k]} for k, v in variables.items()}


def make_optimizer(
    cfg: Config, steps_per_epoch: int, part: str | None = None
) -> optax.GradientTransformation:
    """Adam with warm-up and the `train.schedule` decay, after global-norm gradient clipping.

    part: None for the params of the whole model ({"ppn": ..., "marn": ...}), "ppn" or "marn"
    for one sub-network's params alone (the learnability benches). PPN's peak rate is
    `train.ppn_learning_rate` where that is > 0, else `train.learning_rate` as MARN's.
    """
    if part not in (None, "ppn", "marn"):
        raise ValueError(f"part must be None, 'ppn' or 'marn', got {part!r}")
    t = cfg.train
    total = max(total_steps(cfg, steps_per_epoch), 1)
    warmup = max(min(t.warmup_steps, total - 1), 1)

    def adam(lr: float) -> optax.GradientTransformation:
        if t.schedule == "cosine":
            schedule = optax.warmup_cosine_decay_schedule(
                lr / warmup, lr, warmup, max(total, warmup + 1), lr * 0.01
            )
        else:
            schedule = optax.join_schedules(
                [optax.linear_schedule(lr / warmup, lr, warmup), optax.constant_schedule(lr)],
                [warmup],
            )
        return optax.adam(schedule)

    ppn_lr = t.ppn_learning_rate if t.ppn_learning_rate > 0 else t.learning_rate
    clip = optax.clip_by_global_norm(t.grad_clip_norm)
    if part is not None:
        return optax.chain(clip, adam(ppn_lr if part == "ppn" else t.learning_rate))
    if ppn_lr == t.learning_rate:  # one Adam: the optimiser state of runs before the split
        return optax.chain(clip, adam(t.learning_rate))

    def labels(params: dict[str, Any]) -> dict[str, Any]:  # each leaf: the name of its net
        return {name: jax.tree.map(lambda _, n=name: n, p) for name, p in params.items()}

    split = optax.multi_transform({"ppn": adam(ppn_lr), "marn": adam(t.learning_rate)}, labels)
    return optax.chain(clip, split)


def total_steps(cfg: Config, steps_per_epoch: int) -> int:
    return cfg.train.steps if cfg.train.steps > 0 else cfg.train.epochs * steps_per_epoch


def create_train_state(
    model: PoseModel, optimizer: optax.GradientTransformation, key: jax.Array
) -> TrainState:
    variables = model.init(key)
    return TrainState(
        variables=variables,
        opt_state=optimizer.init(params_of(variables)),
        step=jnp.zeros((), jnp.int32),
    )


def init_key(seed: int) -> jax.Array:
    """The key of parameter initialisation ("rbg": several times faster to compile on CPU)."""
    return jax.random.key(seed, impl="rbg")


CHECKSUMS = "sha256.json"


def file_checksums(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` (but the manifest itself), by relative path."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.name.startswith(CHECKSUMS):  # the manifest, its temporary
            with open(p, "rb") as f:
                out[p.relative_to(folder).as_posix()] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


def write_checksums(folder: Path) -> None:
    """The manifest of a finished step folder, written atomically (temporary file, rename)."""
    tmp = folder / f"{CHECKSUMS}.tmp"
    tmp.write_text(json.dumps(file_checksums(folder), indent=0))
    os.replace(tmp, folder / CHECKSUMS)


def verify_checksums(folder: Path) -> bool:
    """Check a step folder against its manifest: False when it has none (a checkpoint of an older
    jaxpose, or a run killed between orbax's commit and the manifest), RuntimeError naming the
    first files that are missing or differ (orbax itself does not notice a flipped byte inside
    a compressed chunk)."""
    manifest = folder / CHECKSUMS
    if not manifest.is_file():
        return False
    try:
        want = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(
            f"cannot restore checkpoint {folder}: corrupt or incomplete files "
            f"({CHECKSUMS} unreadable: {e})"
        ) from e
    have = file_checksums(folder)
    bad = [f"{k} missing" if k not in have else f"{k} differs" for k in sorted(want)
           if have.get(k) != want[k]]  # fmt: skip
    if bad:
        raise RuntimeError(
            f"cannot restore checkpoint {folder}: corrupt or incomplete files (sha256 check "
            f"against {CHECKSUMS}: {len(bad)} of {len(want)} files: {', '.join(bad[:5])}"
            + (", ..." if len(bad) > 5 else "")
            + ")"
        )
    return True


class CheckpointIO:
    """orbax CheckpointManager: keep N, atomic (written to a temporary folder, then renamed),
    then a sha256 manifest of the step folder that `restore` checks."""

    def __init__(self, directory: Path, keep: int, cleanup_tmp: bool = False):
        """cleanup_tmp: delete orbax's unfinished temporary step folders (left by a run killed
        mid-save); only for the run that writes here, never a reader beside a running one."""
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=cleanup_tmp,
        )
        self.manager = ocp.CheckpointManager(directory.resolve(), options=opts)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def close(self) -> None:
        """Wait for any save in flight to be committed (renamed into place), then release;
        `latest_step` still answers."""
        self.manager.wait_until_finished()
        self.manager.close()

    def save(self, step: int, state: TrainState, meta: dict[str, Any]) -> None:
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        self.manager.wait_until_finished()
        if jax.process_index() == 0:  # one writer of the manifest on a multi-host run
            write_checksums(Path(self.manager.directory) / str(step))

    def restore(self, step: int, like: TrainState) -> tuple[TrainState, dict[str, Any]]:
        """The checkpoint of `step` in the structure and shapes of `like` (arrays or
        ShapeDtypeStructs). Errors name the step folder: FileNotFoundError for a step that is
        not there (listing those that are), ValueError for a checkpoint of another config
        (listing every path whose shape or presence differs) or one holding non-finite values,
        RuntimeError for corrupt or incomplete files (sha256 manifest, then orbax's checks)."""
        folder = Path(self.manager.directory) / str(step)
        steps = sorted(self.manager.all_steps())
        if step not in steps:
            raise FileNotFoundError(
                f"no checkpoint step {step} in {self.manager.directory} (steps: {steps or 'none'})"
            )
        if not verify_checksums(folder):
            print(f"note: checkpoint {folder} has no {CHECKSUMS}; restoring it unverified")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            stored = ocp.PyTreeCheckpointHandler().metadata(folder / "state").tree
        except Exception as e:  # orbax raises many types; name the checkpoint and the cause
            raise RuntimeError(
                f"cannot restore checkpoint {folder}: corrupt or incomplete files "
                f"({_short_cause(e)})"
            ) from e
        problems = _tree_mismatch(stored, abstract)
        if problems:  # the optimiser state mirrors the parameters: list kernels, params first
            shown = [p for p in problems if p.startswith("variables/")] or problems
            shown.sort(key=lambda p: ("/kernel:" not in p, "/params/" not in p, p))
            raise ValueError(
                f"checkpoint {folder} does not match the config (another model width, variant, "
                f"dtype or object count?); {len(shown)} mismatching paths:\n  "
                + "\n  ".join(shown[:20])
                + ("\n  ..." if len(shown) > 20 else "")
            )
        try:
            restored = self.manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        except Exception as e:
            raise RuntimeError(
                f"cannot restore checkpoint {folder}: corrupt or incomplete files "
                f"({_short_cause(e)})"
            ) from e
        bad = [
            _path_str(p)
            for p, x in jax.tree_util.tree_flatten_with_path(restored.state)[0]
            if jnp.issubdtype(x.dtype, jnp.floating) and not np.isfinite(np.asarray(x)).all()
        ]
        if bad:
            raise ValueError(f"checkpoint {folder} holds non-finite values at: {', '.join(bad)}")
        return restored.state, restored.meta


def latest_checkpoint(directory: Path) -> int | None:
    """The latest finished checkpoint step under `directory` (None: none, or no folder);
    reads only."""
    if not directory.is_dir():
        return None
    opts = ocp.CheckpointManagerOptions(read_only=True)
    with ocp.CheckpointManager(directory.resolve(), options=opts) as manager:
        return manager.latest_step()


def _path_str(path: tuple) -> str:
    """A pytree key path as `variables/ppn/params/...` (dict keys, attributes, indices)."""
    names = (getattr(k, "key", getattr(k, "name", getattr(k, "idx", k))) for k in path)
    return "/".join(str(n) for n in names)


def _tree_mismatch(stored: Any, abstract: Any) -> list[str]:
    """Paths whose presence, shape or dtype differ between checkpoint metadata and a tree."""
    have = {_path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(stored)[0]}
    want = {_path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    out = [f"{k}: config {tuple(v.shape)}, not in the checkpoint" for k, v in want.items()
           if k not in have]  # fmt: skip
    out += [f"{k}: checkpoint {tuple(v.shape)}, not in the config" for k, v in have.items()
            if k not in want]  # fmt: skip
    for k in want.keys() & have.keys():
        a, b = have[k], want[k]
        if tuple(a.shape) != tuple(b.shape) or np.dtype(a.dtype) != np.dtype(b.dtype):
            out.append(
                f"{k}: checkpoint {tuple(a.shape)} {np.dtype(a.dtype)}, "
                f"config {tuple(b.shape)} {np.dtype(b.dtype)}"
            )
    return sorted(out)


def _short_cause(e: Exception) -> str:
    """The first line of an orbax / tensorstore error, without its long spec dump."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text.split(" [tensorstore_spec=")[0][:300]


def graft_pretrained(variables: Any, paths: str) -> tuple[Any, list[tuple[str, ...]]]:
    """Replace sub-networks by imported pretrained weights (`python -m jaxpose.convert` outputs).

    paths: comma-separated folders; each one's convert_info.json names its target, e.g.
    ("marn", "embedding"). Shapes must match the config's nets (the error lists the keys).
    Returns the variables and the targets replaced.
    """
    from jaxpose import convert

    targets = []
    for path in [p.strip() for p in paths.split(",") if p.strip()]:
        converted, info = convert.load_variables(path)
        target = tuple(info["target"])
        variables = convert.graft(variables, converted, target)
        targets.append(target)
        print(f"initialised {'/'.join(target)} from {path}", flush=True)
    return variables, targets


def load_trained(
    workdir: str | Path, step: int | None = None
) -> tuple[Config, Any, ObjectSet, Any, int]:
    """A trained run's (config, variables, objects, test dataset, step) from its workdir.

    Reads `workdir/config.json` and the latest (or given) checkpoint; the objects and the
    held-out dataset are those of the config. Errors name the folder and what is missing.
    """
    workdir = Path(workdir)
    if not workdir.is_dir():
        raise FileNotFoundError(f"checkpoint folder {workdir} does not exist")
    cfg_path = workdir / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path} missing: {workdir} is not a jaxpose training run")
    try:
        cfg = from_dict(json.loads(cfg_path.read_text()))
    except (json.JSONDecodeError, ConfigError) as e:
        raise ValueError(f"{cfg_path}: not a valid jaxpose config: {e}") from e
    if not (workdir / "checkpoints").is_dir():
        raise FileNotFoundError(f"{workdir / 'checkpoints'} missing: {workdir} holds no checkpoint")
    ckpt = CheckpointIO(workdir / "checkpoints", cfg.train.keep_checkpoints)
    step = ckpt.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{workdir / 'checkpoints'} holds no checkpoint")
    train_ds, test_ds = build_datasets(cfg)
    objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    steps_per_epoch = 1
    optimizer = make_optimizer(cfg, steps_per_epoch)
    like = jax.eval_shape(lambda: create_train_state(model, optimizer, init_key(cfg.train.seed)))
    state, _ = ckpt.restore(step, like)
    return cfg, state.variables, objects, test_ds, int(step)
