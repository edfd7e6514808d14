"""The built-in objects: 8 deterministic, procedurally built vertex-coloured meshes.

Six are asymmetric in shape and colour (5 to 27 cm); two are symmetric: `bowl` (continuous
symmetry about its z axis) and `box` (one discrete symmetry, 180 deg about z). Each model is
centred on its bounding box and stored like BOP: binary PLY in millimetres with vertex normals
and colours (`obj_{id:06d}.ply`) plus `models_info.json` (diameter, bounding box, symmetries).
Nothing ships as a binary file: `write_models(dir)` rebuilds the same bytes on every machine.

Meshes are assembled from parts (boxes, surfaces of revolution, prisms); each part has its own
vertices so colours and normals stay sharp at part boundaries. Faces wind counter-clockwise
seen from outside (outward normals).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "BuiltinObject",
    "builtin_objects",
    "models_info_entry",
    "object_diameter_mm",
    "write_models",
    "write_ply",
]

ColorFn = Callable[[np.ndarray], np.ndarray]  # object-frame points (N, 3) mm -> rgb (N, 3) [0, 1]


@dataclass(frozen=True)
class BuiltinObject:
    """One built-in model, in millimetres (BOP units).

    vertices_mm (V, 3) float32, normals (V, 3) float32 unit, faces (F, 3) int32, colors (V, 3)
    uint8; symmetries_discrete (k, 4, 4) float64 row-major object-frame transforms with t in mm;
    symmetries_continuous: tuple of {"axis": [3], "offset": [3] mm}.
    """

    obj_id: int
    name: str
    vertices_mm: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple[dict, ...] = ()


# ----------------------------------------------------------------------------- parts


@dataclass
class _Part:
    vertices: np.ndarray  # (V, 3) mm
    faces: np.ndarray  # (F, 3)
    color: ColorFn

    def moved(self, R: np.ndarray | None = None, offset=(0.0, 0.0, 0.0)) -> _Part:
        """The part placed by x -> R x + offset; its colour stays defined in its own frame."""
        R = np.eye(3) if R is None else np.asarray(R, np.float64)
        o = np.asarray(offset, np.float64)
        color = self.color
        return _Part(self.vertices @ R.T + o, self.faces, lambda p: color((p - o) @ R))


def _solid(rgb) -> ColorFn:
    rgb = np.asarray(rgb, np.float64)
    return lambda p: np.broadcast_to(rgb, p.shape).copy()


def _grid_faces(rows: int, cols: int, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of a (rows x cols) vertex grid indexed r * cols + c."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d = a + cols, a + 1
    e = b + 1
    # (a, b, e) winds with (b - a) x (e - a) = u x v for u along rows, v along columns.
    return np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)]) + offset


def _box(lo, hi, color: ColorFn, n: int = 6) -> _Part:
    """Axis-aligned box [lo, hi] (mm), each side an n x n grid (so colour patterns resolve)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    size = hi - lo
    verts, faces = [], []
    # Each side spans origin + [0, 1] u + [0, 1] v with u x v its outward normal: e_{a+1} x
    # e_{a+2} = e_a on the max side of axis a, swapped on the min side.
    for axis in range(3):
        u_ax, v_ax = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            origin = lo.copy()
            origin[axis] = hi[axis] if side else lo[axis]
            u = np.zeros(3)
            v = np.zeros(3)
            u[u_ax], v[v_ax] = size[u_ax], size[v_ax]
            if not side:
                u, v = v, u
            s = np.linspace(0.0, 1.0, n + 1)
            grid = origin + s[:, None, None] * u + s[None, :, None] * v
            faces.append(_grid_faces(n + 1, n + 1, sum(len(x) for x in verts)))
            verts.append(grid.reshape(-1, 3))
    return _Part(np.concatenate(verts), np.concatenate(faces), color)


def _lathe(
    segments: list[list[tuple[float, float]]],
    color: ColorFn,
    n_theta: int = 48,
    theta_range: tuple[float, float] | None = None,
) -> _Part:
    """Surface of revolution about z from (r, z) polylines (mm), each polyline its own strip.

    Traversing a polyline with the material on its left in the (r, z) half plane (outer walls
    upwards, inner walls downwards) gives outward normals. A partial `theta_range` (radians)
    leaves the strip open (used for the mug handle, a bent tube).
    """
    closed = theta_range is None
    if closed:
        theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    else:
        theta = np.linspace(theta_range[0], theta_range[1], n_theta)
    verts, faces = [], []
    for seg in segments:
        prof = np.asarray(seg, np.float64)
        rows, cols = len(prof), len(theta)
        ring = np.stack(
            [
                prof[:, None, 0] * np.cos(theta)[None],
                prof[:, None, 0] * np.sin(theta)[None],
                np.broadcast_to(prof[:, None, 1], (rows, cols)),
            ],
            axis=-1,
        ).reshape(-1, 3)
        base = sum(len(x) for x in verts)
        if closed:  # wrap the seam: append the first column again, as indices
            idx = np.arange(rows * cols).reshape(rows, cols)
            idx = np.concatenate([idx, idx[:, :1]], axis=1)
            f = _grid_faces(rows, cols + 1)
            flat = idx.ravel()
            faces.append(flat[f] + base)
        else:
            faces.append(_grid_faces(rows, cols, base))
        verts.append(ring)
    # Rows run along the profile (u = profile tangent), columns along theta (v); the outward
    # normal is theta-tangent x profile-tangent, so swap the winding of _grid_faces.
    f = np.concatenate(faces)[:, [0, 2, 1]]
    return _Part(np.concatenate(verts), f, color)


def _sphere(radius: float, color: ColorFn, n_phi: int = 16, n_theta: int = 32) -> _Part:
    phi = np.linspace(0.0, np.pi, n_phi + 1)
    prof = list(zip(radius * np.sin(phi), -radius * np.cos(phi), strict=True))
    return _lathe([prof], color, n_theta)


def _cylinder(radius: float, z0: float, z1: float, color: ColorFn, n_theta: int = 48) -> _Part:
    """Closed cylinder about z: bottom disc, wall, top disc (separate strips, sharp edges)."""
    return _lathe(
        [
            [(0.0, z0), (radius, z0)],
            list(zip([radius] * 6, np.linspace(z0, z1, 6), strict=True)),
            [(radius, z1), (0.0, z1)],
        ],
        color,
        n_theta,
    )


def _assemble(parts: list[_Part]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concatenates parts, centres on the bounding box; returns (verts, normals, faces, colors)."""
    verts, faces = [], []
    for p in parts:
        faces.append(p.faces + sum(len(v) for v in verts))
        verts.append(p.vertices)
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int32)
    centre = 0.5 * (v.min(0) + v.max(0))
    c = np.clip(np.concatenate([p.color(p.vertices) for p in parts]), 0.0, 1.0)
    v = v - centre
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted
    # Drop the zero-area triangles at the poles of surfaces of revolution, then the vertices
    # no face uses any more.
    keep = np.linalg.norm(fn, axis=1) > 1e-9
    f, fn = f[keep], fn[keep]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    f = (np.cumsum(used) - 1)[f].astype(np.int32)
    v, c = v[used], c[used]
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return v.astype(np.float32), n.astype(np.float32), f, np.round(c * 255).astype(np.uint8)


# ----------------------------------------------------------------------------- the objects


def _mix(c0, c1, s):
    s = np.clip(s, 0.0, 1.0)[:, None]
    return (1 - s) * np.asarray(c0, np.float64) + s * np.asarray(c1, np.float64)


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _lblock() -> list[_Part]:
    """An L of two bars and a peg: orange bar graded along x, blue upright striped in z."""
    bar = _box(
        (-75, -20, 0),
        (45, 20, 40),
        lambda p: _mix((1.0, 0.55, 0.1), (0.6, 0.1, 0.0), (p[:, 0] + 75) / 120),
        n=8,
    )
    upright = _box(
        (45, -20, 0),
        (85, 20, 110),
        lambda p: np.where((np.floor(p[:, 2:3] / 15) % 2) == 0, (0.1, 0.3, 0.9), (0.85, 0.9, 1.0)),
        n=8,
    )
    peg = _cylinder(10, 0, 25, _solid((0.1, 0.8, 0.2)), 24).moved(offset=(-55, 0, 40))
    return [bar, upright, peg]


def _mug() -> list[_Part]:
    """Open mug with a handle on +x and a red band over one quarter of its circumference."""
    prof_out = list(zip([40.0] * 9, np.linspace(0, 95, 9), strict=True))
    body = _lathe(
        [
            [(0, 0), (40, 0)],
            prof_out,
            [(40, 95), (35, 95)],
            list(zip([35.0] * 9, np.linspace(95, 6, 9), strict=True)),
            [(35, 6), (0, 6)],
        ],
        lambda p: np.where(
            ((np.arctan2(p[:, 1], p[:, 0]) > 0.3) & (np.arctan2(p[:, 1], p[:, 0]) < 1.9))[:, None],
            (0.85, 0.1, 0.1),
            (0.95, 0.95, 0.88),
        ),
        n_theta=64,
    )
    tube = [(6 * np.cos(a) + 22, 6 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 13)]
    handle = _lathe([tube], _solid((0.15, 0.15, 0.2)), 16, (-np.pi / 2, np.pi / 2))
    handle = handle.moved(_rot("x", 90), (40, 0, 50))
    return [body, handle]


def _drill() -> list[_Part]:
    """Green grip, grey barrel pointing +x from the top, yellow cone bit, red trigger."""
    grip = _box(
        (-20, -18, -80),
        (15, 18, 20),
        lambda p: _mix((0.1, 0.6, 0.2), (0.0, 0.3, 0.1), (p[:, 2] + 60) / 100),
        n=6,
    )
    barrel = _cylinder(
        22, -35, 105, lambda p: _mix((0.5, 0.5, 0.55), (0.25, 0.25, 0.3), p[:, 2] / 100 + 0.5), 32
    )
    barrel = barrel.moved(_rot("y", 90), (0, 0, 40))
    bit = _lathe([[(0, 0), (8, 0)], [(8, 0), (0, 45)]], _solid((0.95, 0.85, 0.1)), 16)
    bit = bit.moved(_rot("y", 90), (105, 0, 40))
    trigger = _box((15, -6, -5), (28, 6, 15), _solid((0.9, 0.1, 0.1)), n=2)
    return [grip, barrel, bit, trigger]


def _duck() -> list[_Part]:
    """Yellow ellipsoid body, head forward and up, orange beak along +x, dark tail up at -x."""
    body = _sphere(35, lambda p: _mix((1.0, 0.9, 0.2), (0.8, 0.6, 0.0), (35 - p[:, 2]) / 70))
    body = _Part(body.vertices * np.array([1.3, 1.0, 0.8]), body.faces, body.color)
    head = _sphere(20, _solid((1.0, 0.95, 0.35))).moved(offset=(30, 0, 38))
    beak = _lathe([[(0, 0), (7, 0)], [(7, 0), (0, 22)]], _solid((1.0, 0.45, 0.0)), 16)
    beak = beak.moved(_rot("y", 90), (46, 0, 36))
    tail = _lathe([[(0, 0), (9, 0)], [(9, 0), (0, 25)]], _solid((0.3, 0.25, 0.1)), 12)
    tail = tail.moved(_rot("y", -60), (-38, 0, 10))
    return [body, head, beak, tail]


def _hammer() -> list[_Part]:
    """Wooden handle along x with a grey head at +x reaching further to +y (claw, red tip)."""
    handle = _cylinder(
        12,
        -120,
        110,
        lambda p: _mix((0.75, 0.5, 0.25), (0.45, 0.25, 0.1), (p[:, 2] + 120) / 230),
        24,
    )
    handle = handle.moved(_rot("y", 90))
    head = _box(
        (105, -30, -15),
        (140, 60, 15),
        lambda p: np.where((p[:, 1] > 40)[:, None], (0.8, 0.1, 0.1), (0.6, 0.62, 0.65)),
        n=8,
    )
    return [handle, head]


def _dice() -> list[_Part]:
    """A 3 cm cube with a different colour on each face and a white knob on one corner."""
    palette = np.array(
        [
            (0.9, 0.1, 0.1),
            (0.1, 0.7, 0.1),
            (0.1, 0.2, 0.9),
            (0.95, 0.85, 0.1),
            (0.9, 0.3, 0.8),
            (0.1, 0.8, 0.85),
        ]
    )

    def color(p):
        k = np.argmax(np.abs(p), axis=1) * 2 + (p[np.arange(len(p)), np.argmax(np.abs(p), 1)] > 0)
        return palette[k]

    cube = _box((-15, -15, -15), (15, 15, 15), color, n=4)
    knob = _sphere(6, _solid((1.0, 1.0, 1.0)), 8, 16).moved(offset=(13, 13, 13))
    return [cube, knob]


def _bowl() -> list[_Part]:
    """Open bowl (continuous symmetry about z): colour depends only on (r, z)."""
    a = np.linspace(0.0, np.pi / 2, 10)
    outer = [(75 * np.sin(t) + 0.0, 60 - 60 * np.cos(t)) for t in a]
    outer[0] = (0.0, 0.0)
    inner = [(70 * np.sin(t), 60 - 55 * np.cos(t)) for t in a[::-1]]
    segs = [outer, [(75, 60), (70, 60)], inner]
    return [
        _lathe(segs, lambda p: _mix((0.2, 0.35, 0.8), (0.9, 0.9, 0.95), p[:, 2] / 60), n_theta=64)
    ]


def _sym_box() -> list[_Part]:
    """10 x 6 x 4 cm box: green top, purple bottom, sides striped in z. Only Rz(180) maps it
    onto itself (colour(x, y, z) == colour(-x, -y, z) everywhere, top != bottom)."""

    def color(p):
        side = np.where(
            (np.floor((p[:, 2:3] + 20) / 10) % 2) == 0, (0.95, 0.8, 0.1), (0.95, 0.5, 0.1)
        )
        side = np.where((np.abs(p[:, 1:2]) > np.abs(p[:, 0:1]) * 0.6), side * 0.6 + 0.3, side)
        top = np.array((0.2, 0.8, 0.3))
        bottom = np.array((0.45, 0.15, 0.55))
        out = np.where((p[:, 2:3] > 19.99), top, side)
        return np.where((p[:, 2:3] < -19.99), bottom, out)

    return [_box((-50, -30, -20), (50, 30, 20), color, n=6)]


_BUILDERS = (
    ("lblock", _lblock),
    ("mug", _mug),
    ("drill", _drill),
    ("duck", _duck),
    ("hammer", _hammer),
    ("dice", _dice),
    ("bowl", _bowl),
    ("box", _sym_box),
)


@functools.cache
def builtin_objects() -> tuple[BuiltinObject, ...]:
    """The 8 built-in objects, ids 1..8 (deterministic: no randomness involved)."""
    out = []
    for k, (name, build) in enumerate(_BUILDERS):
        v, n, f, c = _assemble(build())
        sym_d = np.zeros((0, 4, 4))
        sym_c: tuple[dict, ...] = ()
        if name == "box":
            sym_d = np.diag([-1.0, -1.0, 1.0, 1.0])[None]
        if name == "bowl":
            sym_c = ({"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},)
        out.append(BuiltinObject(k + 1, name, v, n, f, c, sym_d, sym_c))
    return tuple(out)


# ----------------------------------------------------------------------------- files


def object_diameter_mm(vertices: np.ndarray, chunk: int = 2048) -> float:
    """Largest distance between two vertices (brute force, float64), the BOP `diameter`."""
    v = np.unique(np.asarray(vertices, np.float64), axis=0)
    best = 0.0
    for s in range(0, len(v), chunk):
        d2 = ((v[s : s + chunk, None, :] - v[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def models_info_entry(obj: BuiltinObject) -> dict:
    """The BOP `models_info.json` record of one object (mm)."""
    v = obj.vertices_mm.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    entry = {
        "diameter": round(object_diameter_mm(v), 6),
        "min_x": round(float(lo[0]), 6),
        "min_y": round(float(lo[1]), 6),
        "min_z": round(float(lo[2]), 6),
        "size_x": round(float(hi[0] - lo[0]), 6),
        "size_y": round(float(hi[1] - lo[1]), 6),
        "size_z": round(float(hi[2] - lo[2]), 6),
    }
    if len(obj.symmetries_discrete):
        entry["symmetries_discrete"] = [T.ravel().tolist() for T in obj.symmetries_discrete]
    if obj.symmetries_continuous:
        entry["symmetries_continuous"] = [dict(s) for s in obj.symmetries_continuous]
    return entry


def write_ply(path: str | os.PathLike, obj: BuiltinObject, comment: str = "") -> None:
    """Binary little-endian PLY with x y z nx ny nz (float) red green blue (uchar), mm."""
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    fdt = np.dtype([("k", "u1"), ("i", "<i4", 3)])
    vrec = np.empty(len(obj.vertices_mm), vdt)
    vrec["p"], vrec["n"], vrec["c"] = obj.vertices_mm, obj.normals, obj.colors
    frec = np.empty(len(obj.faces), fdt)
    frec["k"], frec["i"] = 3, obj.faces
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment {comment or 'jaxpose built-in object ' + obj.name} (units: mm)",
        f"element vertex {len(vrec)}",
        *(f"property float {a}" for a in ("x", "y", "z", "nx", "ny", "nz")),
        *(f"property uchar {a}" for a in ("red", "green", "blue")),
        f"element face {len(frec)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())


def write_models(models_dir: str | os.PathLike) -> Path:
    """Writes `obj_{id:06d}.ply` for the built-in objects and `models_info.json`; returns dir."""
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    info = {}
    for obj in builtin_objects():
        write_ply(models_dir / f"obj_{obj.obj_id:06d}.ply", obj)
        info[str(obj.obj_id)] = models_info_entry(obj)
    (models_dir / "models_info.json").write_text(json.dumps(info, indent=2))
    return models_dir
