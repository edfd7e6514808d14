"""The objects a model knows: meshes padded and stacked, with their symmetry flags.

The pipeline, the objective and evaluation take an `ObjectSet`; data code builds one
(`ObjectSet.from_dataset`, `jaxpose.data.synthetic.builtin_object_set`) without importing
the pipeline.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxpose import geometry
from renderers import MeshBatch


@struct.dataclass
class ObjectSet:
    """The objects of a dataset, padded and stacked so one jitted pipeline serves them all.

    meshes: the renderer's MeshBatch (vertices, faces, colours, `points` (O, M, 3) m,
      `diameter` (O,) m, `bbox_min`/`bbox_max` (O, 3) m).
    symmetric: (O,) bool, objects scored with ADD-S / trained with L_pose,sym.
    """

    meshes: MeshBatch
    symmetric: jax.Array

    @property
    def num_classes(self) -> int:
        return int(self.symmetric.shape[0])

    def box_corners(self) -> jax.Array:
        """(O, 8, 3) corners of each model's 3D bounding box, metres."""
        return geometry.box_corners(self.meshes.bbox_min, self.meshes.bbox_max)

    @classmethod
    def from_dataset(cls, dataset: Any, num_points: int, seed: int = 0) -> ObjectSet:
        """Load, convert (mm -> m) and stack the models of a BopDataset (obj_ids order)."""
        from renderers import load_mesh, stack_meshes

        meshes = [load_mesh(dataset.model_path(o), units="mm") for o in dataset.obj_ids]
        symmetric = [bool(dataset.models_info[o].symmetric) for o in dataset.obj_ids]
        return cls(
            meshes=stack_meshes(meshes, num_points=num_points, seed=seed),
            symmetric=jnp.asarray(symmetric, bool),
        )
