"""Default: the paper's nets on the built-in synthetic dataset (generated on first use).

    python -m jaxpose.train --config configs/synthetic --workdir runs/synthetic

Generates `data/synthetic` (20 scenes x 25 images of the 8 built-in objects, 480 x 640) if it
is missing, then trains PPN and MARN jointly with 2 refinement iterations. Full-size nets: meant
for a GPU (about 10 minutes on one H100 give a PPN that detects and a MARN that improves on it);
on a CPU use `configs/tiny`.
"""

from jaxpose.config import Config


def get_config() -> Config:
    return Config(name="synthetic")
