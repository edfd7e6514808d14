"""Object meshes: load with trimesh, sample surface points, stack into padded batches.

Host-side numpy code (nothing here runs under jit). A :class:`Mesh` is one object in metres;
:func:`stack_meshes` pads several into a :class:`MeshBatch` (a pytree of fixed-size jax arrays)
so that one jitted renderer serves every object of a dataset.

Units: vertices in metres after loading (BOP models are in millimetres: ``units="mm"``).
Colours are float32 RGB in [0, 1]. Texture convention (trimesh's ``uv_to_color``): texel
column ``u * (Wt - 1)``, row ``(1 - v) * (Ht - 1)``, wrapping.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Sequence

import flax.struct
import jax.numpy as jnp
import numpy as np
import trimesh

DEFAULT_COLOR = 0.8  # grey for meshes without colour information

_UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
# Plausible object sizes (bounding-box diagonal): outside, the units were probably wrong.
PLAUSIBLE_SIZE_M = (0.005, 5.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """One triangle mesh, host-side numpy.

    Attributes:
      vertices: (V, 3) float32, metres, object frame.
      faces: (F, 3) int32 vertex indices.
      vertex_colors: (V, 3) float32 RGB in [0, 1].
      vertex_normals: (V, 3) float32 unit normals, object frame.
      uv: (V, 2) float32 texture coordinates or None.
      texture: (Ht, Wt, 3) float32 RGB in [0, 1] or None (set together with ``uv``).
      path: the file it was loaded from, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    vertex_normals: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    path: str | None = None

    def __post_init__(self) -> None:
        name = self.path or "<mesh>"
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
            raise ValueError(f"{name}: vertices must be (V, 3) with V > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"{name}: faces must be (F, 3) triangles with F > 0, got {f.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: vertices contain non-finite values")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f"{name}: face indices out of range [0, {v.shape[0]})")
        for field, width in (("vertex_colors", 3), ("vertex_normals", 3), ("uv", 2)):
            a = getattr(self, field)
            if a is not None and np.asarray(a).shape != (v.shape[0], width):
                raise ValueError(f"{name}: {field} must be ({v.shape[0]}, {width})")
        if (self.uv is None) != (self.texture is None):
            raise ValueError(f"{name}: uv and texture must be given together")
        if self.texture is not None:
            tex = np.asarray(self.texture)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.shape[0] < 1 or tex.shape[1] < 1:
                raise ValueError(f"{name}: texture must be (Ht, Wt, 3), got {tex.shape}")
        set_ = lambda k, a: object.__setattr__(self, k, a)
        set_("vertices", v.astype(np.float32))
        set_("faces", f.astype(np.int32))
        set_("vertex_colors", np.asarray(self.vertex_colors, np.float32))
        set_("vertex_normals", np.asarray(self.vertex_normals, np.float32))
        if self.uv is not None:
            set_("uv", np.asarray(self.uv, np.float32))
            set_("texture", np.asarray(self.texture, np.float32))

    @property
    def bbox_min(self) -> np.ndarray:
        return self.vertices.min(axis=0)

    @property
    def bbox_max(self) -> np.ndarray:
        return self.vertices.max(axis=0)


def _rgb01(colors: np.ndarray) -> np.ndarray:
    c = np.asarray(colors)
    c = c[:, :3].astype(np.float32)
    if np.issubdtype(np.asarray(colors).dtype, np.integer):
        c = c / 255.0
    return np.clip(c, 0.0, 1.0)


def mesh_from_trimesh(tm: trimesh.Trimesh, units: str = "m", path: str | None = None) -> Mesh:
    """Convert a trimesh.Trimesh (any units, vertex/face colour or texture visuals) to a Mesh."""
    name = path or "<trimesh>"
    if units not in _UNIT_SCALE:
        raise ValueError(f"units must be one of {sorted(_UNIT_SCALE)}, got {units!r}")
    if not isinstance(tm, trimesh.Trimesh):
        raise ValueError(f"{name}: not a triangle mesh (got {type(tm).__name__})")
    if len(tm.faces) == 0 or len(tm.vertices) == 0:
        raise ValueError(f"{name}: mesh has no triangle faces")
    visual = tm.visual
    uv = texture = None
    if visual.kind == "face":
        # Per-face colours become per-vertex colours of unshared vertices.
        face_rgb = _rgb01(visual.face_colors)
        tm = trimesh.Trimesh(
            tm.vertices[tm.faces].reshape(-1, 3),
            np.arange(3 * len(tm.faces)).reshape(-1, 3),
            process=False,
        )
        colors = np.repeat(face_rgb, 3, axis=0)
    elif visual.kind == "texture":
        material = visual.material
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
        if image is not None and visual.uv is not None and len(visual.uv) == len(tm.vertices):
            uv = np.asarray(visual.uv, np.float32)
            texture = np.asarray(image.convert("RGB"), np.float32) / 255.0
            colors = _rgb01(visual.to_color().vertex_colors)
        else:
            main = getattr(material, "main_color", None)
            base = np.full(3, DEFAULT_COLOR) if main is None else _rgb01(np.asarray(main)[None])[0]
            colors = np.tile(base, (len(tm.vertices), 1))
    elif visual.kind == "vertex":
        colors = _rgb01(visual.vertex_colors)
    else:
        colors = np.full((len(tm.vertices), 3), DEFAULT_COLOR, np.float32)
    normals = np.asarray(tm.vertex_normals, np.float64)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(norm > 1e-12, normals / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
    vertices = np.asarray(tm.vertices, np.float64) * _UNIT_SCALE[units]
    check_scale(vertices, name, units)
    return Mesh(
        vertices=vertices,
        faces=np.asarray(tm.faces),
        vertex_colors=colors,
        vertex_normals=normals,
        uv=uv,
        texture=texture,
        path=path,
    )


def check_scale(vertices_m: np.ndarray, name: str = "<mesh>", units: str = "m") -> float:
    """Warn (UserWarning) if an object's bounding-box diagonal, in metres after conversion from
    `units`, lies outside PLAUSIBLE_SIZE_M: a mesh in mm read as metres is 1000x too big, one
    in metres read as mm 1000x too small. Returns the diagonal in metres."""
    v = np.asarray(vertices_m, np.float64)
    size = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    lo, hi = PLAUSIBLE_SIZE_M
    if size > hi:
        hint = "millimetres read as metres? pass units='mm'" if units == "m" else "wrong units?"
        warnings.warn(
            f"{name}: object is {size:.4g} m across (> {hi} m) with units={units!r}: {hint}",
            UserWarning,
            stacklevel=3,
        )
    elif 0 < size < lo:
        hint = "metres read as millimetres? pass units='m'" if units == "mm" else "wrong units?"
        warnings.warn(
            f"{name}: object is {size:.4g} m across (< {lo} m) with units={units!r}: {hint}",
            UserWarning,
            stacklevel=3,
        )
    return size


def load_mesh(path: str | os.PathLike, units: str = "mm") -> Mesh:
    """Load a PLY/OBJ (anything trimesh reads) as a Mesh in metres.

    Args:
      path: mesh file. BOP ``models/obj_XXXXXX.ply`` files are in millimetres.
      units: units of the file, "mm" (default, BOP) or "m".
    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: empty or unreadable file, no triangles, or bad units; the message names the
        file. A UserWarning (`check_scale`) flags an implausible object size (wrong units).
    """
    path = os.fspath(path)
    if units not in _UNIT_SCALE:
        raise ValueError(f"load_mesh({path!r}): units must be 'mm' or 'm', got {units!r}")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a folder, not a mesh file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: mesh file is empty (0 bytes)")
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise ValueError(f"{path}: could not read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(tm, trimesh.Trimesh) or len(getattr(tm, "faces", ())) == 0:
        raise ValueError(f"{path}: file contains no triangle faces")
    return mesh_from_trimesh(tm, units=units, path=path)


def sample_points(mesh: Mesh, num: int = 10000, seed: int = 0) -> np.ndarray:
    """Area-uniform random surface points, (num, 3) float32 metres, deterministic in ``seed``."""
    if num <= 0:
        raise ValueError(f"sample_points: num must be positive, got {num}")
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError(f"{mesh.path or '<mesh>'}: mesh has zero surface area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), size=num, p=area / total)
    r1 = np.sqrt(rng.random(num))
    r2 = rng.random(num)
    w = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, tri[face]).astype(np.float32)


def mesh_diameter(mesh: Mesh) -> float:
    """Largest distance between two vertices, metres (the BOP ``diameter``)."""
    pts = np.unique(mesh.vertices.astype(np.float64), axis=0)
    if len(pts) > 64:
        try:
            from scipy.spatial import ConvexHull

            pts = pts[ConvexHull(pts).vertices]
        except Exception:  # flat or degenerate point sets: brute force below
            pass
    best = 0.0
    for start in range(0, len(pts), 1024):
        d = np.linalg.norm(pts[start : start + 1024, None] - pts[None], axis=-1)
        best = max(best, float(d.max()))
    return best


def is_closed(mesh: Mesh) -> bool:
    """Watertight, consistently wound and outward facing (positive volume), after welding
    vertices at identical positions (UV / colour seams)."""
    welded = trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.faces, process=True)
    return bool(welded.is_volume)


def mesh_topology(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge adjacency for silhouette detection.

    Edge k of face f joins its vertices (k+1) % 3 and (k+2) % 3 (it is opposite vertex k).
    Vertices at identical positions are welded first, so UV or colour seams are not boundaries.

    Returns:
      neighbors: (F, 3) int32, the face across edge k, -1 for boundary or non-manifold edges.
      opposite: (F, 3) int32, that neighbour's vertex not on the edge (-1 where no neighbour).
    """
    faces = np.asarray(faces, np.int64)
    num_f = len(faces)
    _, weld = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    wf = weld[faces]
    ka, kb = (np.arange(3) + 1) % 3, (np.arange(3) + 2) % 3
    ea, eb = wf[:, ka], wf[:, kb]  # (F, 3)
    lo, hi = np.minimum(ea, eb), np.maximum(ea, eb)
    key = (lo * (weld.max() + 1) + hi).reshape(-1)
    valid = (lo != hi).reshape(-1)
    key = np.where(valid, key, -1 - np.arange(3 * num_f))  # degenerate edges never match
    order = np.argsort(key, kind="stable")
    sk = key[order]
    start = np.ones(len(sk), bool)
    start[1:] = sk[1:] != sk[:-1]
    group = np.cumsum(start) - 1
    size = np.bincount(group)[group]
    neighbors = np.full(3 * num_f, -1, np.int64)
    opposite = np.full(3 * num_f, -1, np.int64)
    pair_first = np.nonzero(start & (size == 2))[0]
    e1, e2 = order[pair_first], order[pair_first + 1]
    f1, k1 = e1 // 3, e1 % 3
    f2, k2 = e2 // 3, e2 % 3
    neighbors[e1], neighbors[e2] = f2, f1
    opposite[e1], opposite[e2] = faces[f2, k2], faces[f1, k1]
    return neighbors.reshape(num_f, 3).astype(np.int32), opposite.reshape(num_f, 3).astype(np.int32)


@flax.struct.dataclass
class MeshBatch:
    """O meshes padded to common sizes, as jax arrays (a pytree; pass it into jit).

    Attributes (O objects, Vmax / Fmax padded vertex / face counts, M points):
      vertices (O, Vmax, 3) float32 m; faces (O, Fmax, 3) int32 (padding rows are 0);
      face_mask (O, Fmax) bool; vertex_colors (O, Vmax, 3) float32 [0, 1];
      vertex_normals (O, Vmax, 3) float32; uv (O, Vmax, 2) float32 (0 without texture);
      textures (O, Ht, Wt, 3) float32 (zero padded; (O, 1, 1, 3) if no mesh has one);
      texture_hw (O, 2) int32 valid texture size per object; has_texture (O,) bool;
      points (O, M, 3) float32 m surface samples; diameter (O,) float32 m;
      bbox_min, bbox_max (O, 3) float32 m;
      face_neighbors, face_opposite (O, Fmax, 3) int32 (see :func:`mesh_topology`);
      closed (O,) bool: watertight with consistent outward winding (after welding equal
      positions), so back faces are never visible from outside and the rasteriser skips them;
      textured: static bool, whether any object has a texture (skips texture sampling if not).
    """

    vertices: jnp.ndarray
    faces: jnp.ndarray
    face_mask: jnp.ndarray
    vertex_colors: jnp.ndarray
    vertex_normals: jnp.ndarray
    uv: jnp.ndarray
    textures: jnp.ndarray
    texture_hw: jnp.ndarray
    has_texture: jnp.ndarray
    points: jnp.ndarray
    diameter: jnp.ndarray
    bbox_min: jnp.ndarray
    bbox_max: jnp.ndarray
    face_neighbors: jnp.ndarray
    face_opposite: jnp.ndarray
    closed: jnp.ndarray
    textured: bool = flax.struct.field(pytree_node=False, default=False)

    @property
    def num_objects(self) -> int:
        return self.vertices.shape[0]


def stack_meshes(meshes: Sequence[Mesh], num_points: int = 10000, seed: int = 0) -> MeshBatch:
    """Pad and stack meshes into a MeshBatch; object index o is ``meshes[o]``.

    Points are sampled per object with ``seed + o``.
    """
    meshes = list(meshes)
    if not meshes:
        raise ValueError("stack_meshes: need at least one mesh")
    for i, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise TypeError(f"stack_meshes: meshes[{i}] is {type(m).__name__}, not Mesh")
    num_o = len(meshes)
    v_max = max(len(m.vertices) for m in meshes)
    f_max = max(len(m.faces) for m in meshes)
    tex = [m.texture for m in meshes if m.texture is not None]
    ht = max([t.shape[0] for t in tex], default=1)
    wt = max([t.shape[1] for t in tex], default=1)

    vertices = np.zeros((num_o, v_max, 3), np.float32)
    faces = np.zeros((num_o, f_max, 3), np.int32)
    face_mask = np.zeros((num_o, f_max), bool)
    colors = np.zeros((num_o, v_max, 3), np.float32)
    normals = np.zeros((num_o, v_max, 3), np.float32)
    normals[..., 2] = 1.0
    uv = np.zeros((num_o, v_max, 2), np.float32)
    textures = np.zeros((num_o, ht, wt, 3), np.float32)
    texture_hw = np.ones((num_o, 2), np.int32)
    has_texture = np.zeros(num_o, bool)
    neighbors = np.full((num_o, f_max, 3), -1, np.int32)
    opposite = np.full((num_o, f_max, 3), -1, np.int32)
    closed = np.zeros(num_o, bool)
    for o, m in enumerate(meshes):
        nv, nf = len(m.vertices), len(m.faces)
        vertices[o, :nv] = m.vertices
        faces[o, :nf] = m.faces
        face_mask[o, :nf] = True
        colors[o, :nv] = m.vertex_colors
        normals[o, :nv] = m.vertex_normals
        if m.texture is not None:
            uv[o, :nv] = m.uv
            h, w = m.texture.shape[:2]
            textures[o, :h, :w] = m.texture
            texture_hw[o] = (h, w)
            has_texture[o] = True
        neighbors[o, :nf], opposite[o, :nf] = mesh_topology(m.vertices, m.faces)
        closed[o] = is_closed(m)
    return MeshBatch(
        vertices=jnp.asarray(vertices),
        faces=jnp.asarray(faces),
        face_mask=jnp.asarray(face_mask),
        vertex_colors=jnp.asarray(colors),
        vertex_normals=jnp.asarray(normals),
        uv=jnp.asarray(uv),
        textures=jnp.asarray(textures),
        texture_hw=jnp.asarray(texture_hw),
        has_texture=jnp.asarray(has_texture),
        points=jnp.asarray(
            np.stack([sample_points(m, num_points, seed + o) for o, m in enumerate(meshes)])
        ),
        diameter=jnp.asarray(np.array([mesh_diameter(m) for m in meshes], np.float32)),
        bbox_min=jnp.asarray(np.stack([m.bbox_min for m in meshes])),
        bbox_max=jnp.asarray(np.stack([m.bbox_max for m in meshes])),
        face_neighbors=jnp.asarray(neighbors),
        face_opposite=jnp.asarray(opposite),
        closed=jnp.asarray(closed),
        textured=bool(has_texture.any()),
    )
