"""An hour on 2 CPU cores: configs/tiny's nets trained 70x longer, on 8x the images.

    python -m jaxpose.train --config configs/cpu --workdir runs/cpu

`configs/tiny`'s nets (1/16-width PPN and FlowNetS, MARN's embedding and pose block at 1/4, an
8-channel embedding, 64 x 64 zoom-in crops, not box-masked) on the built-in synthetic set at 240
x 320 with 80 training scenes x 24 images instead of 10 (`data/synthetic_tiny_80`, generated on
first use in about 2 minutes; the 2 held-out scenes are drawn as for `configs/tiny`), for 11,000
steps of batch 2 (about 11 passes over the 1,968 training images; a step costs about 0.22 s, so
about 41 minutes), a cosine schedule over those steps from Adam 1e-3 for PPN and 3e-4 for MARN
(`train.ppn_learning_rate`: PPN learns at 1e-3, MARN does not), and a stop after 55 minutes of
training (`train.time_limit_s`) whatever the step; then the final checkpoint and the ADD(-S) /
2D-Proj table on all 48 held-out images.

L_conf keeps the early weighting (lambda 5 on object cells, 0.5 elsewhere) to the end
(`loss.lambda_switch_epoch` past the run): on `bench/ppn_learnability.py`'s validation scenes,
the switch to 1 / 1 at epoch 10 of an 80-scene run took the confidence at the objects from
0.38-0.44 to 0.15-0.17 and halved the recall at the 0.3 threshold (31.4 -> 13.9 %, 32.1 ->
16.1 %), where a run whose 10,000 steps ended before the switch kept 0.40 and 33.8 %
(bench/NOTES.md, 2026-12-24). What one run gave, with its curves: docs/examples/README.md and
bench/NOTES.md ("configs/cpu").
"""

from jaxpose.config import Config, load_config, override


def get_config() -> Config:
    return override(
        load_config("tiny"),  # configs/tiny.py, resolved as `--config tiny` is
        name="cpu",
        **{
            "train.steps": 11000,
            "train.time_limit_s": 3300.0,
            "train.warmup_steps": 100,
            "train.log_every": 50,
            "train.eval_every": 11000,  # once, after the last step (0 would skip that too)
            "train.checkpoint_every": 500,
            "data.max_eval_images": 48,
            "data.root": "data/synthetic_tiny_80",
            "data.synthetic_scenes": 80,
            "train.ppn_learning_rate": 1e-3,
            "loss.lambda_switch_epoch": 1000,  # never, in this run: the docstring says why
        },
    )
