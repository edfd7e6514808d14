"""Tiny nets and a tiny synthetic dataset: tests, CI and a first run on a laptop CPU.

    python -m jaxpose.train --config configs/tiny --workdir runs/tiny

Generates `data/synthetic_tiny` (a few hundred small images), trains tiny PPN + MARN
(1/16 of the channels, 64 x 64 crops, 1,000 model points) for 150 steps and evaluates on the
held-out synthetic scenes: a few minutes on 2 CPU cores. Expect the losses to fall; accuracy
of such a short run is low, it proves the loop, not the method.
"""

from jaxpose.config import Config, override


def get_config() -> Config:
    return override(
        Config(name="tiny"),
        **{
            "model.ppn_width": 1 / 16,
            "model.marn_width": 1 / 16,
            "data.root": "data/synthetic_tiny",
            "data.synthetic_scenes": 4,
            "data.synthetic_images_per_scene": 16,
            "data.synthetic_test_scenes": 1,
            "data.synthetic_max_objects": 2,
            "data.max_objects": 2,
            "data.num_workers": 1,
            "data.max_eval_images": 8,
            "pipeline.crop_size": 64,
            "pipeline.max_detections": 2,
            "loss.num_points": 1000,
            "train.batch_size": 2,
            "train.steps": 150,
            "train.warmup_steps": 10,
            "train.learning_rate": 3e-4,
            "train.train_iterations": 1,
            "train.freeze_flow_epochs": 0,
            "train.log_every": 10,
            "train.eval_every": 150,
            "train.checkpoint_every": 50,
        },
    )
