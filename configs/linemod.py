"""LINEMOD (BOP `lm`): 2 refinement iterations, the paper's loss weights and augmentation.

    python -m jaxpose.train --config configs/linemod --workdir runs/lm data.root=/path/to/bop/lm

Expects the BOP `lm` folder (models, train or train_pbr, test, test_targets_bop19.json).
Paper: ADD(-S) 93.87 after refinement, 2D-Proj 96.12 for PPN alone (with pretrained
YOLOv2 / ResNet18 / FlowNetS weights: import them with `python -m jaxpose.convert`).
"""

from jaxpose.config import Config, override


def get_config() -> Config:
    return override(
        Config(name="linemod"),
        **{
            "data.dataset": "lm",
            "data.root": "data/bop/lm",
            "data.train_split": "train_pbr",
            "data.test_split": "test",
            "data.max_objects": 1,
            "data.max_eval_images": 100_000,
            "pipeline.iterations": 2,
            "pipeline.max_detections": 4,
            "train.train_iterations": 2,
        },
    )
