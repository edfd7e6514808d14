"""jaxpose: differentiable PPN + MARN 6D object pose estimation in JAX.

The public API, imported on first use (JAX, Flax, orbax and the renderer take seconds to
load; `import jaxpose` alone loads none of them):

    estimate = jaxpose.make_estimator(variables, objects, K, cfg)
    poses = estimate(images)
    fit = jaxpose.fit_pose(objects, obj_idx, R0, t0, K, jaxpose.Observation(image, mask))
    track = jaxpose.make_tracker(variables, objects, K, cfg)
    state, out = track(jaxpose.init_state(cfg.pipeline.max_detections), frame)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from jaxpose.checkpoints import load_trained
    from jaxpose.compile_options import compiler_options
    from jaxpose.config import load_config
    from jaxpose.fit import FitResult, Observation, fit_pose
    from jaxpose.objects import ObjectSet
    from jaxpose.pipeline import PoseModel, make_estimator
    from jaxpose.track import TrackState, init_state, make_tracker

__all__ = [
    "FitResult",
    "ObjectSet",
    "Observation",
    "PoseModel",
    "TrackState",
    "compiler_options",
    "fit_pose",
    "init_state",
    "load_config",
    "load_trained",
    "make_estimator",
    "make_tracker",
]

_HOME = {
    "FitResult": "jaxpose.fit",
    "ObjectSet": "jaxpose.objects",
    "Observation": "jaxpose.fit",
    "PoseModel": "jaxpose.pipeline",
    "TrackState": "jaxpose.track",
    "compiler_options": "jaxpose.compile_options",
    "fit_pose": "jaxpose.fit",
    "init_state": "jaxpose.track",
    "load_config": "jaxpose.config",
    "load_trained": "jaxpose.checkpoints",
    "make_estimator": "jaxpose.pipeline",
    "make_tracker": "jaxpose.track",
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module 'jaxpose' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
