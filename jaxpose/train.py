"""Joint training of PPN and MARN: `python -m jaxpose.train --config configs/<name> --workdir DIR`.

The loop, top to bottom (Flax-examples style, no trainer framework):
  load config -> data (generated on first use for the synthetic set) -> objects -> state ->
  for each step: batch -> jitted `train_step` (sharded over all local devices) -> log ->
  checkpoint -> evaluate.

One step (paper, Sec. training): PPN on the 416 x 416 image gives the pose at each object's
responsible cell (L_pose, ADD or ADD-S form) and the confidence grid (L_conf, lambda weights
5 / 0.5 until `loss.lambda_switch_epoch`, then 1 / 1). MARN starts from a mix of perturbed
ground-truth poses (5-45 deg, 0-1 diameter; share `train.marn_gt_fraction`, no gradient) and
PPN's own poses (gradient flows through the render and the crops into PPN; with
`train.marn_ppn_in_range_only` only those within that perturbation range), refines them
`train.train_iterations` times (L_ref on every iteration's pose, averaged), with L_orth on the
attention maps. L_total = alpha L_pose + beta L_conf + gamma L_ref + kappa L_orth, Adam with
warm-up and cosine decay, gradient clipping, FlowNetS frozen for `train.freeze_flow_epochs`
when its weights were imported. Beyond the paper (0 in its L_total): L_update and L_flow,
direct supervision of MARN by the ideal update and the true flow (`jaxpose.supervision`).
The log also reports L_ref_input, the same loss on MARN's input poses (not trained on): while
L_ref stays above it, the refinement makes poses worse.

Randomness is `fold_in(PRNGKey(seed), step)` and the loader's position is checkpointed, so a
resumed run repeats exactly the batches and keys of an uninterrupted one. Ctrl-C / SIGTERM stop
the loop at the next step boundary (`stop_on_signals`), exit code 130; `--resume` continues.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxpose import compile_options
from jaxpose.checkpoints import (
    CheckpointIO,
    TrainState,
    create_train_state,
    graft_pretrained,
    init_key,
    latest_checkpoint,
    make_optimizer,
    params_of,
    total_steps,
    with_params,
)
from jaxpose.config import Config, ConfigError, load_config, to_dict
from jaxpose.data.datasets import build_datasets, make_augment
from jaxpose.evaluate import evaluate_dataset
from jaxpose.objective import compute_losses, device_batch, lambdas_for_epoch, orth_scale
from jaxpose.objects import ObjectSet
from jaxpose.pipeline import PoseModel


def make_train_step(model: PoseModel, optimizer: optax.GradientTransformation, seed: int):
    """The pure step: (state, objects, batch, lambdas, flow_trainable) -> (state, metrics).

    A non-finite loss or gradient leaves parameters and optimiser state untouched; the metrics
    report it (`finite`), and the host applies `train.nan_policy`.
    """

    def train_step(state: TrainState, objects: ObjectSet, batch, lambdas, flow_trainable):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), state.step)

        def loss_fn(params):
            return compute_losses(
                model,
                with_params(state.variables, params),
                objects,
                batch,
                key,
                lambdas,
                orth_scale=orth_scale(model.cfg, state.step),
            )

        (total, (terms, new_vars)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params_of(state.variables)
        )
        if "flownet" in grads["marn"]:
            grads["marn"]["flownet"] = jax.tree.map(
                lambda g: g * flow_trainable, grads["marn"]["flownet"]
            )
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(total) & jnp.isfinite(grad_norm)
        updates, opt_state = optimizer.update(grads, state.opt_state, params_of(state.variables))
        params = optax.apply_updates(params_of(state.variables), updates)
        new_state = TrainState(
            variables=with_params(new_vars, params), opt_state=opt_state, step=state.step + 1
        )
        # keep the old state on a bad step (but count it, so the next step draws new keys)
        kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), new_state, state)
        kept = kept.replace(step=state.step + 1)
        metrics = {**terms, "grad_norm": grad_norm, "finite": finite}
        return kept, metrics

    return train_step


# ---------------------------------------------------------------------------------------------
# Host side: data, sharding, checkpoints, logging.


def make_mesh() -> Mesh:
    return Mesh(np.array(jax.devices()), ("data",))


def shard_batch(mesh: Mesh, batch: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    """Put a host batch on the devices, split along the batch axis (multi-host aware)."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def replicate(mesh: Mesh, tree: Any) -> Any:
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def jit_train_step(
    model: PoseModel, optimizer: optax.GradientTransformation, seed: int, mesh: Mesh, donate=False
):
    """`make_train_step` jitted for `mesh` (batch from `shard_batch`, the rest `replicate`d).

    The mesh is set while the step traces and runs, so the renderer renders each device's own
    crops (`renderers.interop._per_shard`) rather than gathering the batch onto every device.
    `donate`: the input state's buffers are reused for the output state.
    """
    step = compile_options.jit(
        make_train_step(model, optimizer, seed), donate_argnums=(0,) if donate else ()
    )

    def sharded_step(state: TrainState, objects: ObjectSet, batch, lambdas, flow_trainable):
        with jax.set_mesh(mesh):
            return step(state, objects, batch, lambdas, flow_trainable)

    return sharded_step


def check_workdir(workdir: Path) -> None:
    """Fail before training if the workdir cannot be written (permissions, full disk)."""
    if workdir.exists() and not workdir.is_dir():
        raise SystemExit(f"workdir {workdir} is a file, not a folder: choose another --workdir")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / ".write_probe"
        probe.write_bytes(b"\0" * 1024 * 1024)
        probe.unlink()
    except OSError as e:
        raise SystemExit(f"workdir {workdir} is not writable: {e}") from e
    free = shutil.disk_usage(workdir).free
    if free < 200 * 1024 * 1024:
        raise SystemExit(f"workdir {workdir}: only {free / 2**20:.0f} MiB free, need >= 200 MiB")


class Logger:
    """Scalars to `metrics.jsonl` and TensorBoard event files (tensorboardX).

    start: the step the run starts from (the restored checkpoint's, 0 for a new run). Rows
    past it, logged by an earlier run after its last checkpoint, are dropped, and TensorBoard
    hides its events past it, so that no step appears twice.
    """

    def __init__(self, workdir: Path, start: int = 0):
        self.path = workdir / "metrics.jsonl"
        dropped = drop_rows_after(self.path, start)
        if dropped:
            print(f"{self.path}: dropped {dropped} rows past step {start}", flush=True)
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tensorboard"), purge_step=start + 1)
        except ImportError:  # optional: the JSONL log is the record
            self.tb = None

    def write(self, step: int, scalars: dict[str, float], prefix: str = "train") -> None:
        row = {"step": step, "split": prefix, **{k: float(v) for k, v in scalars.items()}}
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(f"{prefix}/{k}", float(v), step)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def drop_rows_after(path: Path, step: int) -> int:
    """Rewrite a `metrics.jsonl` without its rows past `step` (and lines cut short by a killed
    run), atomically (temporary file, rename); returns how many were dropped."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            if int(json.loads(line)["step"]) <= step:
                kept.append(line + "\n")
                continue
        except (ValueError, KeyError, TypeError):
            pass
        dropped += 1
    if dropped:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, path)
    return dropped


class SetupError(Exception):
    """Bad input found while a run is set up (dataset, pretrained weights, checkpoint); the
    message names the file. The CLI prints it as one line."""


@contextlib.contextmanager
def _setup_errors():
    try:
        yield
    except (OSError, ValueError, RuntimeError) as e:
        raise SetupError(str(e)) from e


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped the run at a step boundary; str() is the line the CLI prints.

    thread_running: the first step's compile or an evaluation was abandoned and still runs
    in its thread; the process must then end with `os._exit` (XLA aborts the process when
    Python shuts down under a running compile).
    """

    def __init__(self, step: int, last_checkpoint: int | None, thread_running: bool):
        then = "--resume" if last_checkpoint is not None else "--resume-or-start"
        last = "none" if last_checkpoint is None else str(last_checkpoint)
        super().__init__(
            f"interrupted at step {step}; last checkpoint step {last}; continue with {then}"
        )
        self.step, self.last_checkpoint = step, last_checkpoint
        self.thread_running = thread_running


@dataclasses.dataclass
class StopRequest:
    """The signal that asked the loop to stop (None: none yet); read at step boundaries."""

    signum: int | None = None


@contextlib.contextmanager
def stop_on_signals(stop: StopRequest):
    """SIGINT and SIGTERM set `stop.signum` instead of ending the process; the first one also
    puts back the system default, so that a second one ends it at once. The previous handlers
    return on exit. Outside the main thread (where Python cannot install handlers) a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    signals = (signal.SIGINT, signal.SIGTERM)

    def handler(signum, frame):
        stop.signum = signum
        for s in signals:
            signal.signal(s, signal.SIG_DFL)

    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


def unless_stopped(fn, stop: StopRequest):
    """fn() run in a daemon thread while this one waits, so that a signal is noticed during
    a long XLA compilation (Python runs its handlers in the main thread only, between
    bytecodes). Returns fn's result, or None when a stop came first: fn then keeps running in
    its thread, abandoned."""
    out: dict[str, Any] = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as e:  # re-raised in the caller's thread
            out["error"] = e

    thread = threading.Thread(target=target, name="jaxpose-compile", daemon=True)
    thread.start()
    while thread.is_alive():
        if stop.signum is not None:
            return None
        thread.join(0.1)
    if "error" in out:
        raise out["error"]
    return out["value"]


def train_and_evaluate(
    cfg: Config, workdir: str | Path, resume: bool = False, resume_or_start: bool = False
) -> dict[str, Any]:
    """Train per `cfg`, checkpointing and logging under `workdir`; returns the final metrics.

    resume: continue from the latest checkpoint; none there is a SetupError unless
    `resume_or_start`, which then starts a new run. SIGINT / SIGTERM stop the loop at the next
    step boundary (a checkpoint being written is finished, none is started) and raise
    TrainingInterrupted; a second signal ends the process at once.
    """
    from jaxpose.data.loader import Loader

    workdir = Path(workdir)
    resume = resume or resume_or_start
    if resume and not resume_or_start and latest_checkpoint(workdir / "checkpoints") is None:
        raise SetupError(
            f"--resume: {workdir} holds no checkpoint (no finished step in "
            f"{workdir / 'checkpoints'}); check --workdir, or pass --resume-or-start to start "
            "a new run there"
        )
    check_workdir(workdir)
    if cfg.train.distributed:
        jax.distributed.initialize()
    (workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))

    with _setup_errors():
        train_ds, test_ds = build_datasets(cfg)
        objects = ObjectSet.from_dataset(train_ds, cfg.loss.num_points)
    model = PoseModel(cfg=cfg, num_classes=objects.num_classes)
    mesh = make_mesh()
    n_dev, n_proc = len(jax.devices()), jax.process_count()
    if cfg.train.batch_size % n_dev:
        raise SystemExit(
            f"train.batch_size={cfg.train.batch_size} must be a multiple of the {n_dev} devices"
        )
    loader = Loader(
        train_ds,
        batch_size=cfg.train.batch_size // n_proc,
        num_classes=objects.num_classes,
        max_objects=cfg.data.max_objects,
        seed=cfg.train.seed + jax.process_index(),
        shuffle=True,
        augment=make_augment(cfg),
        num_workers=cfg.data.num_workers,
    )
    steps_per_epoch = max(len(loader), 1)
    n_steps = total_steps(cfg, steps_per_epoch)
    optimizer = make_optimizer(cfg, steps_per_epoch)
    state = create_train_state(model, optimizer, init_key(cfg.train.seed))

    flow_pretrained = False
    if cfg.train.init_from:
        with _setup_errors():
            variables, targets = graft_pretrained(state.variables, cfg.train.init_from)
        state = state.replace(variables=variables)
        flow_pretrained = any(t[:2] == ("marn", "flownet") for t in targets)
    ckpt = CheckpointIO(workdir / "checkpoints", cfg.train.keep_checkpoints, cleanup_tmp=True)
    start = 0
    if resume and ckpt.latest_step() is not None:
        with _setup_errors():
            state, meta = ckpt.restore(ckpt.latest_step(), state)
        loader.restore(meta["loader"])
        start = int(state.step)
        print(f"resumed from step {start} ({workdir / 'checkpoints'})", flush=True)
    elif ckpt.latest_step() is not None and not resume:
        raise SystemExit(
            f"{workdir} already holds checkpoints: pass --resume or use a new --workdir"
        )

    objects_d = replicate(mesh, objects)
    state = replicate(mesh, state)
    step_fn = jit_train_step(model, optimizer, cfg.train.seed, mesh, donate=True)
    logger = Logger(workdir, start)
    progress: Any = _NoProgress()  # the bar opens after the first step, so its ETA skips compile
    last_eval: dict[str, Any] = {}
    window_t, window_n = time.perf_counter(), 0
    step = start
    started = time.perf_counter()
    pending = None  # the previous step's metrics, read after the next step is dispatched
    stop = StopRequest()
    abandoned = False  # a compile or evaluation left running in its thread by a stop

    def run_step(state: TrainState, batch: dict[str, np.ndarray], step: int):
        epoch = step // steps_per_epoch
        flow_on = np.float32(epoch >= cfg.train.freeze_flow_epochs or not flow_pretrained)
        return step_fn(
            state,
            objects_d,
            shard_batch(mesh, device_batch(batch)),
            lambdas_for_epoch(cfg, epoch),
            flow_on,
        )

    def finish(step: int, metrics: dict[str, jax.Array]) -> None:
        """Host side of a step: NaN policy, logging (reading metrics waits for the step)."""
        nonlocal window_t, window_n
        window_n += cfg.train.batch_size  # images of the steps finished since the last log
        if not bool(metrics["finite"]):
            msg = f"step {step}: non-finite loss or gradient (L_total={float(metrics['L_total'])})"
            if cfg.train.nan_policy == "stop":
                raise FloatingPointError(
                    msg + "; parameters left unchanged (train.nan_policy=stop)"
                )
            progress.write(
                msg + "; step skipped, parameters unchanged (train.nan_policy=skip)",
                file=sys.stderr,
            )
        if step % cfg.train.log_every == 0 or step == n_steps:
            elapsed = time.perf_counter() - window_t
            scalars = {k: float(v) for k, v in metrics.items()}
            scalars["images_per_s"] = window_n / max(elapsed, 1e-9)
            scalars["epoch"] = (step - 1) // steps_per_epoch
            logger.write(step, scalars)
            shown = {k: f"{v:.4f}" for k, v in scalars.items() if k.startswith("L_")}
            progress.set_postfix(shown | {"img/s": f"{scalars['images_per_s']:.1f}"})
            window_t, window_n = time.perf_counter(), 0

    def checkpoint_and_evaluate(step: int, force: bool) -> None:
        nonlocal last_eval, abandoned
        if force or step % cfg.train.checkpoint_every == 0:
            meta = {"loader": loader.state(), "config": to_dict(cfg)}
            ckpt.save(step, jax.device_get(state), meta)
        if cfg.train.eval_every > 0 and (force or step % cfg.train.eval_every == 0):
            variables = jax.device_get(state.variables)
            result = unless_stopped(
                lambda: evaluate_dataset(
                    model, variables, objects, test_ds, max_images=cfg.data.max_eval_images
                ),
                stop,
            )
            if result is None:  # stopped during the evaluation (its compile): drop it
                abandoned = True
                return
            last_eval = result
            logger.write(step, last_eval["summary"], prefix="eval")
            progress.write(last_eval["text"])

    it = iter(loader)
    with stop_on_signals(stop):
        try:
            while step < n_steps and stop.signum is None:
                limit = cfg.train.time_limit_s
                if limit > 0 and time.perf_counter() - started > limit:
                    progress.write(f"time limit {limit:.0f} s reached at step {step}")
                    break
                try:
                    batch = next(it)
                except StopIteration:
                    it = iter(loader)
                    continue
                if step == start:
                    print("compiling the first train step (later ones reuse it) ...", flush=True)
                    t0 = time.perf_counter()
                    out = unless_stopped(functools.partial(run_step, state, batch, step), stop)
                    if out is None:
                        abandoned = True
                        break
                    state, metrics = out
                    print(f"compiled in {time.perf_counter() - t0:.0f} s", flush=True)
                    progress = _progress(cfg, step + 1, n_steps)
                    window_t = time.perf_counter()
                else:
                    state, metrics = run_step(state, batch, step)
                    progress.update(1)
                step += 1
                if pending is not None:
                    finish(*pending)
                pending = (step, metrics)
                if step < n_steps:
                    checkpoint_and_evaluate(step, force=False)
            if pending is not None:
                finish(*pending)
            progress.close()  # the final tables print below the bar, not on its line
            if step > start and stop.signum is None:
                checkpoint_and_evaluate(step, force=True)
        finally:
            progress.close()
            loader.close()
            logger.close()
            ckpt.close()
        if stop.signum is not None:
            raise TrainingInterrupted(step, ckpt.latest_step(), thread_running=abandoned)
    return {"step": step, "eval": last_eval}


class _NoProgress:
    def update(self, n: int) -> None: ...
    def set_postfix(self, values: dict) -> None: ...
    def close(self) -> None: ...

    def write(self, text: str, file=None) -> None:
        print(text, file=file or sys.stdout, flush=True)


def _progress(cfg: Config, start: int, total: int):
    try:
        from tqdm import tqdm
    except ImportError:  # e.g. a bare accelerator image: log lines still go to metrics.jsonl
        return _NoProgress()
    return tqdm(
        total=total, initial=start, disable=not cfg.train.progress, desc="train", dynamic_ncols=True
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m jaxpose.train",
        description="Train PPN + MARN jointly. Overrides: section.field=value, e.g. train.steps=5",
        epilog="Ctrl-C or SIGTERM stops at the next step boundary (a checkpoint being written "
        "is finished), prints 'interrupted at step N; last checkpoint step M; ...' and exits "
        "with 130; a second one ends the process at once. Continue with --resume.",
    )
    parser.add_argument(
        "--config", default="configs/synthetic", help="config file (configs/<name>)"
    )
    parser.add_argument("--workdir", default=None, help="run folder (default runs/<config name>)")
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument(
        "--resume",
        action="store_true",
        help="continue from the latest checkpoint of --workdir (an error if it has none)",
    )
    resume.add_argument(
        "--resume-or-start",
        action="store_true",
        help="continue from the latest checkpoint, or start a new run if --workdir has none",
    )
    parser.add_argument("overrides", nargs="*", help="section.field=value")
    args = parser.parse_intermixed_args(argv)  # overrides may sit between options
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        parser.error(str(e))
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    try:
        result = train_and_evaluate(
            cfg, workdir, resume=args.resume, resume_or_start=args.resume_or_start
        )
    except SetupError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    except TrainingInterrupted as e:
        print(e, file=sys.stderr, flush=True)
        if e.thread_running:  # XLA aborts the process if Python shuts down under a compile
            sys.stdout.flush()
            os._exit(130)
        raise SystemExit(130) from None
    except KeyboardInterrupt:  # before the loop, which handles signals itself
        parser.exit(130, "interrupted before the first step\n")
    print(json.dumps({"step": result["step"], **result["eval"].get("summary", {})}, indent=1))


if __name__ == "__main__":
    main()
