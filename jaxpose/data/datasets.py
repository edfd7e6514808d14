"""The datasets of a config: train and held-out BOP datasets (the synthetic set generated on
first use) and the training augmentation."""

from __future__ import annotations

from pathlib import Path

from jaxpose.config import Config


def build_datasets(cfg: Config):
    """Train and held-out datasets of the config; the synthetic set is generated if missing."""
    from jaxpose.data import bop

    d = cfg.data
    root = Path(d.root)
    if d.dataset == "synthetic":
        from jaxpose.data import synthetic

        synthetic.ensure_dataset(
            root,
            num_scenes=d.synthetic_scenes,
            images_per_scene=d.synthetic_images_per_scene,
            num_test_scenes=d.synthetic_test_scenes,
            max_objects=d.synthetic_max_objects,
            seed=d.synthetic_seed,
            height=d.image_height,
            width=d.image_width,
            rotations=d.synthetic_rotations,
        )
        preset = "synthetic"
    else:
        preset = d.dataset
    if not root.is_dir():
        raise FileNotFoundError(f"data.root {root} is not a folder (dataset {d.dataset!r})")
    # instances less than 10% visible get no target and are not scored (BOP convention)
    train_ds = bop.BopDataset(root, split=d.train_split, preset=preset, min_visib_fract=0.1)
    test_ds = bop.BopDataset(root, split=d.test_split, preset=preset, min_visib_fract=0.1)
    return train_ds, test_ds


def make_augment(cfg: Config):
    if not cfg.data.augment:
        return None
    from jaxpose.data.augment import Augmenter

    return Augmenter(occlusion_paste=cfg.data.occlusion_paste)
