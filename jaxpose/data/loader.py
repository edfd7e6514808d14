"""Fixed-shape training batches with worker threads, prefetch and a resumable position.

    loader = Loader(dataset, batch_size=8, num_classes=len(dataset.obj_ids), max_objects=4,
                    seed=0, augment=Augmenter())
    for batch in loader:        # one epoch from the current position
        ...
    state = loader.state()      # {"epoch", "index", ...}: store with the checkpoint
    loader.restore(state)       # the next batches are those an uninterrupted run would get

Order: epoch e visits the samples in the permutation rng([seed, e]); sample number k of the
epoch is augmented with its own Generator rng([seed, e, k]), so batches do not depend on the
number of workers or on thread timing. Threads (not processes): PNG decoding, OpenCV and most
numpy work release the GIL, and threads share the dataset's caches.

A batch (B = batch_size, O = max_objects, S = grid, C = num_classes):
  image (B, H, W, 3) float32 [0, 1] (original resolution, or image_hw when given);
  K (B, 3, 3) and K_416 (B, 3, 3) float32 (the camera of `image` and of its 416 x 416 resize);
  obj_idx (B, O) int32 index into dataset.obj_ids (0 where padded); R (B, O, 3, 3), t (B, O, 3)
  float32 metres; obj_valid (B, O) bool; visib_fract (B, O) float32;
  conf, offset, t_z_m, quat, cell_mask: the PPN targets (B, S, S, C, ...) of `targets.ppn_targets`;
  scene_id, im_id, sample_index (B,) int64; sample_valid (B,) bool (False only in the padding
  of a last partial batch, drop_last=False).
Images with more than O instances keep the O most visible ones.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import numpy as np

from jaxpose.data.bop import Sample
from jaxpose.data.targets import ppn_targets, resize_intrinsics
from jaxpose.decode import PPN_INPUT

__all__ = ["Loader"]


class Loader:
    """Iterates fixed-shape numpy batches of a dataset (see the module docstring).

    Args:
      dataset: `len()`, `dataset[i] -> Sample`, `dataset.obj_ids` (e.g. a BopDataset).
      batch_size, num_classes (C of the PPN targets, >= len(obj_ids)), max_objects (O).
      seed: order and augmentation seed. shuffle: permute each epoch (else dataset order).
      augment: callable (rng, sample, dataset) -> sample, e.g. `augment.Augmenter()`.
      num_workers: threads building batches (0: build in the calling thread).
      prefetch: batches built ahead of the consumer (at least num_workers are in flight).
      drop_last: skip a last partial batch (else pad it, with sample_valid False).
      image_hw: resize every image to (H, W) (K scaled); default: keep the dataset's size,
        which must then be the same for all images.
      grid: PPN grid size S.
    """

    def __init__(
        self,
        dataset: Any,
        batch_size: int,
        num_classes: int,
        max_objects: int,
        seed: int,
        shuffle: bool = True,
        augment: Callable[..., Sample] | None = None,
        num_workers: int = 2,
        prefetch: int = 2,
        drop_last: bool = True,
        image_hw: tuple[int, int] | None = None,
        grid: int = 13,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        if max_objects < 1:
            raise ValueError(f"max_objects: expected >= 1, got {max_objects}")
        n_obj = len(dataset.obj_ids)
        if num_classes < n_obj:
            raise ValueError(f"num_classes={num_classes} < the dataset's {n_obj} objects")
        if len(dataset) == 0 or (drop_last and len(dataset) < batch_size):
            raise ValueError(
                f"dataset has {len(dataset)} samples, too few for one batch of {batch_size}"
            )
        self.dataset = dataset
        self.batch_size = batch_size
        self.num_classes = num_classes
        self.max_objects = max_objects
        self.seed = int(seed)
        self.shuffle = shuffle
        self.augment = augment
        self.num_workers = max(0, int(num_workers))
        self.prefetch = max(1, int(prefetch))
        self.drop_last = drop_last
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.grid = grid
        self._class = {int(o): k for k, o in enumerate(dataset.obj_ids)}
        self._epoch = 0
        self._index = 0  # batches of the current epoch handed out
        self._pool = (
            cf.ThreadPoolExecutor(self.num_workers, thread_name_prefix="jaxpose-loader")
            if self.num_workers
            else None
        )
        self._pending: collections.deque = collections.deque()  # ((epoch, b), future)
        self._perm_cache: tuple[int, np.ndarray] | None = None

    # ------------------------------------------------------------------ position

    def __len__(self) -> int:
        """Batches per epoch."""
        n = len(self.dataset)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def state(self) -> dict[str, int]:
        """The position after the batches handed out so far (JSON-serialisable)."""
        return {
            "epoch": self._epoch,
            "index": self._index,
            "seed": self.seed,
            "num_samples": len(self.dataset),
            "batch_size": self.batch_size,
        }

    def restore(self, state: dict[str, int]) -> None:
        """Continue from a `state()`; the dataset, seed and batch size must be the same."""
        for key in ("seed", "num_samples", "batch_size"):
            mine = self.state()[key]
            if key in state and int(state[key]) != mine:
                raise ValueError(f"loader state: {key}={state[key]} but this loader has {mine}")
        epoch, index = int(state["epoch"]), int(state["index"])
        if not 0 <= index <= len(self):
            raise ValueError(f"loader state: index {index} outside [0, {len(self)}]")
        self._cancel()
        self._epoch, self._index = epoch, index
        if self._index == len(self):
            self._epoch, self._index = epoch + 1, 0

    def close(self) -> None:
        self._cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            try:
                pool.shutdown(wait=False, cancel_futures=True)
            except AttributeError:  # at interpreter exit: concurrent.futures' queue module is gone
                pass

    # ------------------------------------------------------------------ iteration

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Yields the remaining batches of the current epoch, then moves to the next epoch."""
        epoch = self._epoch
        while self._epoch == epoch and self._index < len(self):
            yield self.next_batch()

    def next_batch(self) -> dict[str, np.ndarray]:
        """The next batch, rolling over into the next epoch at the end of one."""
        pos = (self._epoch, self._index)
        if self._pool is None:
            batch = self.build_batch(*pos)
        else:
            if not self._pending or self._pending[0][0] != pos:
                self._cancel()
            self._fill(pos)
            _, fut = self._pending.popleft()
            batch = fut.result()
        self._index += 1
        if self._index >= len(self):
            self._epoch, self._index = self._epoch + 1, 0
        if self._pool is not None:
            self._fill((self._epoch, self._index))
        return batch

    def _advance(self, pos: tuple[int, int]) -> tuple[int, int]:
        e, b = pos
        return (e, b + 1) if b + 1 < len(self) else (e + 1, 0)

    def _fill(self, pos: tuple[int, int]) -> None:
        """Keeps max(prefetch, num_workers) batches from pos on in flight."""
        want = max(self.prefetch, self.num_workers)
        nxt = self._advance(self._pending[-1][0]) if self._pending else pos
        while len(self._pending) < want:
            self._pending.append((nxt, self._pool.submit(self.build_batch, *nxt)))
            nxt = self._advance(nxt)

    def _cancel(self) -> None:
        while self._pending:
            _, fut = self._pending.popleft()
            fut.cancel()

    # ------------------------------------------------------------------ batches

    def permutation(self, epoch: int) -> np.ndarray:
        """Sample order of an epoch."""
        if self._perm_cache is None or self._perm_cache[0] != epoch:
            n = len(self.dataset)
            perm = (
                np.random.default_rng([self.seed, epoch]).permutation(n)
                if self.shuffle
                else np.arange(n)
            )
            self._perm_cache = (epoch, perm)
        return self._perm_cache[1]

    def build_batch(self, epoch: int, b: int) -> dict[str, np.ndarray]:
        """Batch b of epoch `epoch` (pure function of the position; called by the workers)."""
        perm = self.permutation(epoch)
        n = len(perm)
        ks = [b * self.batch_size + k for k in range(self.batch_size)]
        items = [self._item(epoch, k % n, int(perm[k % n])) for k in ks]
        batch = {key: np.stack([it[key] for it in items]) for key in items[0]}
        batch["sample_valid"] = np.array([k < n for k in ks])
        return batch

    def _item(self, epoch: int, k: int, index: int) -> dict[str, np.ndarray]:
        sample = self.dataset[index]
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, epoch, k])
            sample = self.augment(rng, sample, self.dataset)
        rgb, K = sample.rgb, np.asarray(sample.K, np.float32)
        h, w = rgb.shape[:2]
        if self.image_hw is not None and (h, w) != self.image_hw:
            K = resize_intrinsics(K, (h, w), self.image_hw)
            rgb = cv2.resize(rgb, self.image_hw[::-1], interpolation=cv2.INTER_LINEAR)
            h, w = self.image_hw
        elif self.image_hw is None:
            first = getattr(self, "_first_hw", None)
            if first is None:
                self._first_hw = first = (h, w)
            if (h, w) != first:
                raise ValueError(
                    f"scene {sample.scene_id} image {sample.im_id} is {h}x{w}, earlier images "
                    f"{first[0]}x{first[1]}: pass image_hw to resize all images to one size"
                )
        inst = sample.instances
        O = self.max_objects
        keep = np.argsort(-inst.visib_fract, kind="stable")[:O]
        n = len(keep)
        obj_idx = np.zeros(O, np.int32)
        obj_idx[:n] = [self._class[int(o)] for o in inst.obj_id[keep]]
        R = np.tile(np.eye(3, dtype=np.float32), (O, 1, 1))
        R[:n] = inst.R[keep]
        t = np.zeros((O, 3), np.float32)
        t[:n] = inst.t[keep]
        valid = np.arange(O) < n
        visib = np.zeros(O, np.float32)
        visib[:n] = inst.visib_fract[keep]
        K_416 = resize_intrinsics(K, (h, w), (PPN_INPUT, PPN_INPUT))
        tg = ppn_targets(
            obj_idx, R, t, K_416, self.num_classes, self.grid, (PPN_INPUT, PPN_INPUT), valid
        )
        return {
            "image": rgb.astype(np.float32) / np.float32(255),
            "K": K,
            "K_416": K_416,
            "obj_idx": obj_idx,
            "R": R,
            "t": t,
            "obj_valid": valid,
            "visib_fract": visib,
            **tg,
            "scene_id": np.int64(sample.scene_id),
            "im_id": np.int64(sample.im_id),
            "sample_index": np.int64(index),
        }
