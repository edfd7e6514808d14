"""Independent reference implementations of jaxpose's nets, for the tests and the benches.

- `reference.pretrained`: torchvision's ResNet18 and FlowNetS written by hand (the layouts and
  state-dict keys of the pretrained files), a float64 numpy darknet and its `.weights` writer;
- `reference.pose_model`: a PyTorch build of the whole estimator (PPN, MARN, the pipeline)
  and `flax_layout`, the map of its weights to jaxpose's Flax variables.

Needs torch (the `dev` extra). Not part of the installed package: tests and benches import it
from the repository root (pytest's `pythonpath`, the benches' `sys.path`).
"""
