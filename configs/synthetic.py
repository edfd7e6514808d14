"""Default: the paper's nets on the built-in synthetic dataset (generated on first use).

    python -m jaxpose.train --config configs/synthetic --workdir runs/synthetic

Generates `data/synthetic` (20 scenes x 25 images of the 8 built-in objects, 480 x 640) if it
is missing, then trains PPN and MARN jointly with 2 refinement iterations. Full-size nets: meant
for a GPU; on a CPU use `configs/tiny`. How long a run needs before PPN detects and MARN
improves on it has not been measured yet (see bench/NOTES.md); check both with
`python -m jaxpose.evaluate --checkpoint DIR` and `--init perturbed-gt`.
"""

from jaxpose.config import Config


def get_config() -> Config:
    return Config(name="synthetic")
