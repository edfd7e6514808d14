"""YCB-Video (BOP `ycbv`): 4 refinement iterations; metrics ADD-S AUC and ADD(-S) < 2 cm.

    python -m jaxpose.train --config configs/ycbv --workdir runs/ycbv data.root=/path/to/bop/ycbv

Paper: ADD-S AUC 83.1, ADD(-S) < 2 cm 73.6 (ablation: variants 1-4 via model.variant).
"""

from jaxpose.config import Config, override


def get_config() -> Config:
    return override(
        Config(name="ycbv"),
        **{
            "data.dataset": "ycbv",
            "data.root": "data/bop/ycbv",
            "data.train_split": "train_real",
            "data.test_split": "test",
            "data.max_objects": 8,
            "data.max_eval_images": 100_000,
            "pipeline.iterations": 4,
            "pipeline.max_detections": 8,
            "train.train_iterations": 4,
        },
    )
