"""Tiny nets and a tiny synthetic dataset: tests, CI and a first run on a laptop CPU.

    python -m jaxpose.train --config configs/tiny --workdir runs/tiny

Generates `data/synthetic_tiny_240` (10 training scenes x 24 images, 2 held-out scenes, 240 x
320) and trains tiny PPN + MARN (PPN and MARN's FlowNetS at 1/16 of the channels, MARN's
ResNet18 embedding and pose block at 1/4, an 8-channel embedding, 64 x 64 zoom-in crops of twice
the projected box, not box-masked, 1,000 model points) for 150 steps, then evaluates on the
held-out scenes: a few minutes on 2 CPU cores. It proves the loop, not the method: such a short
run neither detects nor refines yet (bench/NOTES.md, "Does MARN learn to refine?").

Beyond the paper, for nets from random weights: zoom-in crops (objects fill the crop whatever
their size), L_update (MARN's outputs supervised by the ideal update) and L_flow (FlowNetS
supervised by the true render -> real flow), kappa = 0 (the paper's kappa L_orth dwarfs
gamma L_ref at init and drives the attention maps to one-hot; measured in issue 13), L_update
without its rotation term and Adam at 3e-4 (on precomputed crops, with the rotation term or at
1e-3 a net from scratch learns nothing on held-out crops; without it, at 3e-4, it learns the
centre shift and depth: bench/NOTES.md, 2026-12-17). MARN's pose block at 1/4 width (at 1/16,
272 -> 8 -> 2 -> 8 channels, it stays at the identity update) and d_em = 8 (the attention
product and the pose block's first conv are most of a step at d_em = 32; at 8 a step costs
about 0.4x and learns about as fast per step): with both, MARN's held-out L_ref ratio leaves
1.0 within 1,000 steps of bench/marn_learnability.py (bench/NOTES.md, 2026-12-17, second).
The embedding at 1/4 width (`model.marn_width`; FlowNetS kept at 1/16 by
`model.marn_flow_width`): at 1/16 its first convs have 4 channels; at 1/4 a step costs about
the same (the embedding of 64 x 64 crops is a small part of it) and, on the validation scenes,
MARN's held-out L_ref ratio after 2,500 steps is 0.88 instead of 0.93-0.94 (bench/NOTES.md,
2026-12-19). The zoom-in window at 2x the projected box (`pipeline.zoom`, 1.5 before) and the
real crop not masked to the box (`pipeline.box_mask=False`; the paper masks it to the box
padded by 10 px): with the mask, 15 % of the training perturbations put the true object's
centre outside what the crop shows, without it at zoom 2 none do; on the validation scenes
MARN's ratio after 2,500 steps is 0.83 / 0.84 instead of 0.88 (bench/NOTES.md, 2026-12-19,
second).
"""

from jaxpose.config import Config, override


def get_config() -> Config:
    return override(
        Config(name="tiny"),
        **{
            "model.ppn_width": 1 / 16,
            "model.marn_width": 1 / 4,
            "model.marn_flow_width": 1 / 16,
            "model.marn_pose_width": 1 / 4,
            "model.d_em": 8,
            "data.root": "data/synthetic_tiny_240",
            "data.image_height": 240,
            "data.image_width": 320,
            "data.synthetic_scenes": 10,
            "data.synthetic_images_per_scene": 24,
            "data.synthetic_test_scenes": 2,
            "data.synthetic_max_objects": 2,
            "data.max_objects": 2,
            "data.num_workers": 1,
            "data.max_eval_images": 8,
            "pipeline.crop_size": 64,
            "pipeline.crop_mode": "zoom",
            "pipeline.zoom": 2.0,
            "pipeline.box_mask": False,
            "pipeline.dc_scale_px": 8.0,
            "pipeline.max_detections": 2,
            "loss.num_points": 1000,
            "loss.kappa": 0.0,
            "loss.update_weight": 1.0,
            "loss.update_rot_weight": 0.0,
            "loss.flow_weight": 1.0,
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
