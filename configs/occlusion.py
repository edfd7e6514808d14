"""LINEMOD-Occlusion (BOP `lmo`): 4 refinement iterations, pasted occluders.

    python -m jaxpose.train --config configs/occlusion --workdir runs/lmo data.root=/path/to/bop/lmo

Paper: ADD(-S) 58.37.
"""

from jaxpose.config import Config, override


def get_config() -> Config:
    return override(
        Config(name="occlusion"),
        **{
            "data.dataset": "lmo",
            "data.root": "data/bop/lmo",
            "data.train_split": "train_pbr",
            "data.test_split": "test",
            "data.max_objects": 8,
            "data.occlusion_paste": True,
            "data.max_eval_images": 100_000,
            "pipeline.iterations": 4,
            "pipeline.max_detections": 8,
            "train.train_iterations": 4,
        },
    )
