"""renderers.mesh: loading (PLY / OBJ, colours, textures, units), sampling, diameter, topology,
stacking. References: trimesh itself, float64 numpy brute force."""

import warnings
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import trimesh
from conftest import write_bad_file

from renderers import load_mesh, mesh_diameter, mesh_from_trimesh, sample_points, stack_meshes
from renderers.mesh import mesh_topology


def _colored_box_mm():
    tm = trimesh.creation.box((60.0, 40.0, 80.0))  # millimetres, as BOP models
    rng = np.random.default_rng(0)
    colors = np.concatenate(
        [rng.integers(0, 256, (len(tm.vertices), 3)), np.full((len(tm.vertices), 1), 255)], 1
    ).astype(np.uint8)
    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=colors)
    return tm, colors


def test_load_ply_vertex_colors_mm_to_m(tmp_path):
    tm, colors = _colored_box_mm()
    path = tmp_path / "obj_000001.ply"
    tm.export(path)
    mesh = load_mesh(path)  # units="mm" by default
    np.testing.assert_allclose(mesh.vertices, tm.vertices * 1e-3, atol=1e-7)
    np.testing.assert_array_equal(mesh.faces, tm.faces)
    np.testing.assert_allclose(mesh.vertex_colors, colors[:, :3] / 255.0, atol=1e-6)
    assert mesh.uv is None and mesh.texture is None
    assert mesh.path == str(path)
    np.testing.assert_allclose(mesh.bbox_min, [-0.03, -0.02, -0.04], atol=1e-7)
    np.testing.assert_allclose(mesh.bbox_max, [0.03, 0.02, 0.04], atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-5)
    with pytest.warns(UserWarning, match="millimetres read as metres"):
        in_m = load_mesh(path, units="m")  # a 108 m object: the units check warns
    np.testing.assert_allclose(in_m.vertices, tm.vertices, atol=1e-5)


def test_load_obj_texture_and_uv(tmp_path):
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    tm = trimesh.Trimesh(
        box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False
    )
    rng = np.random.default_rng(1)
    uv = rng.random((len(tm.vertices), 2))
    image = PIL.Image.fromarray(rng.integers(0, 256, (8, 16, 3)).astype(np.uint8))
    tm.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    path = tmp_path / "textured.obj"
    tm.export(path)
    mesh = load_mesh(path, units="m")
    assert mesh.texture is not None and mesh.texture.shape == (8, 16, 3)
    np.testing.assert_allclose(mesh.texture, np.asarray(image) / 255.0, atol=1e-6)
    # OBJ export may reorder vertices: match (position, uv) rows
    ref = np.concatenate([tm.vertices, uv], 1)
    got = np.concatenate([mesh.vertices, mesh.uv], 1)
    assert len(got) == len(ref)
    dist = np.linalg.norm(got[:, None] - ref[None], axis=-1)
    assert np.all(dist.min(axis=1) < 1e-5) and np.all(dist.min(axis=0) < 1e-5)
    # vertex colours fall back to the texture at each vertex (trimesh's uv_to_color)
    expect = trimesh.visual.color.uv_to_color(mesh.uv, image)[:, :3] / 255.0
    np.testing.assert_allclose(mesh.vertex_colors, expect, atol=1e-6)


def test_face_colors_become_vertex_colors():
    tm = trimesh.creation.box((1.0, 1.0, 1.0))
    face_rgb = np.random.default_rng(2).integers(0, 256, (len(tm.faces), 3)).astype(np.uint8)
    tm.visual = trimesh.visual.ColorVisuals(tm, face_colors=face_rgb)
    mesh = mesh_from_trimesh(tm)
    assert len(mesh.vertices) == 3 * len(tm.faces)
    np.testing.assert_allclose(mesh.vertex_colors[mesh.faces[:, 0]], face_rgb / 255.0, atol=1e-6)
    np.testing.assert_allclose(mesh.vertices[mesh.faces], tm.vertices[tm.faces], atol=1e-6)


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.ply"
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_mesh(missing)
    points = tmp_path / "points.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(points)
    with pytest.raises(ValueError, match="points.ply"):
        load_mesh(points)
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n")
    with pytest.raises(ValueError, match="corrupt.ply"):
        load_mesh(corrupt)
    with pytest.raises(ValueError, match="units"):
        load_mesh(missing, units="cm")


def test_sample_points_deterministic_and_area_uniform():
    mesh = mesh_from_trimesh(trimesh.creation.box((0.1, 0.2, 0.4)))
    a = sample_points(mesh, 6000, seed=3)
    np.testing.assert_array_equal(a, sample_points(mesh, 6000, seed=3))
    assert not np.array_equal(a, sample_points(mesh, 6000, seed=4))
    assert a.shape == (6000, 3) and a.dtype == np.float32
    # on the surface: some coordinate is at its half extent
    half = np.array([0.05, 0.1, 0.2])
    assert np.all(np.min(np.abs(np.abs(a) - half), axis=1) < 1e-6)
    # area-uniform: share of points on the +-x, +-y, +-z faces matches the face areas
    areas = np.array([0.2 * 0.4, 0.1 * 0.4, 0.1 * 0.2])
    on_face = np.argmin(np.abs(np.abs(a) - half), axis=1)
    share = np.bincount(on_face, minlength=3) / len(a)
    np.testing.assert_allclose(share, areas / areas.sum(), atol=0.02)


def test_diameter_against_brute_force():
    tm = trimesh.creation.icosphere(2, radius=1.0)
    tm.vertices *= np.array([0.03, 0.05, 0.08])
    mesh = mesh_from_trimesh(tm)
    v = tm.vertices
    brute = np.max(np.linalg.norm(v[:, None] - v[None], axis=-1))
    assert mesh_diameter(mesh) == pytest.approx(brute, rel=1e-6)
    flat = mesh_from_trimesh(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 2, 0]], [[0, 1, 2]]))
    assert mesh_diameter(flat) == pytest.approx(np.sqrt(5.0), rel=1e-6)


def test_topology_closed_mesh_and_seams():
    tm = trimesh.creation.icosphere(1)
    nbr, opp = mesh_topology(tm.vertices, tm.faces)
    assert np.all(nbr >= 0)
    for f in range(len(tm.faces)):
        for k in range(3):
            g = nbr[f, k]
            edge = {tm.faces[f, (k + 1) % 3], tm.faces[f, (k + 2) % 3]}
            assert edge <= set(tm.faces[g]) and f in nbr[g]
            assert opp[f, k] in tm.faces[g] and opp[f, k] not in edge
    # split into unshared vertices (UV seams everywhere): welding restores the same adjacency
    split_v = tm.vertices[tm.faces].reshape(-1, 3)
    split_f = np.arange(len(split_v)).reshape(-1, 3)
    nbr2, opp2 = mesh_topology(split_v, split_f)
    np.testing.assert_array_equal(nbr2, nbr)
    np.testing.assert_allclose(split_v[opp2], tm.vertices[opp])
    # an open mesh has boundary edges
    half = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    nbr3, _ = mesh_topology(half.vertices, half.faces)
    assert (nbr3 >= 0).sum() == 2 and (nbr3 < 0).sum() == 4


def test_stack_meshes_padding():
    small = mesh_from_trimesh(trimesh.creation.box((0.1, 0.1, 0.1)))
    big = mesh_from_trimesh(trimesh.creation.icosphere(2, radius=0.05))
    batch = stack_meshes([small, big], num_points=50, seed=7)
    v_max, f_max = len(big.vertices), len(big.faces)
    assert batch.vertices.shape == (2, v_max, 3) and batch.faces.shape == (2, f_max, 3)
    assert batch.face_mask.sum(axis=1).tolist() == [12, f_max]
    np.testing.assert_array_equal(np.asarray(batch.faces[0, 12:]), 0)
    np.testing.assert_allclose(batch.vertices[0, :8], small.vertices)
    assert batch.points.shape == (2, 50, 3)
    np.testing.assert_allclose(batch.points[1], sample_points(big, 50, seed=8))
    np.testing.assert_allclose(batch.diameter, [np.sqrt(0.03), 0.1], rtol=1e-5)
    np.testing.assert_allclose(batch.bbox_max[0], [0.05, 0.05, 0.05], atol=1e-7)
    assert not batch.textured and batch.textures.shape == (2, 1, 1, 3)
    assert np.all(np.asarray(batch.face_neighbors[1]) >= 0)
    with pytest.raises(ValueError, match="at least one"):
        stack_meshes([])


# ----------------------------------------------------------------------------- bad files


@pytest.mark.parametrize(
    "name, kind, match",
    [
        ("missing.ply", None, "mesh file not found: .*missing.ply"),
        ("empty.ply", "empty", "empty.ply: mesh file is empty"),
        ("text.ply", "text", "text.ply: could not read mesh"),
        ("image.ply", "png", "image.ply: could not read mesh"),
        ("points.ply", "points", "points.ply: file contains no triangle faces"),
        ("folder.ply", "folder", "folder.ply: is a folder"),
        ("mesh.xyz123", "text", "mesh.xyz123: could not read mesh"),
    ],
)
def test_mesh_file_errors_name_the_file(tmp_path, name, kind, match):
    path = tmp_path / name
    if kind is not None:
        write_bad_file(path, kind)
    with pytest.raises((FileNotFoundError, ValueError), match=match):
        load_mesh(path)


def _box_ply(path: Path, size_m: float, scale: float) -> Path:
    trimesh.creation.box((size_m * scale,) * 3).export(path)
    return path


@pytest.mark.parametrize(
    "size_m, file_scale, units, match",
    [
        (0.1, 1000.0, "m", r"173.2 m across \(> 5.0 m\) with units='m'.*pass units='mm'"),
        (0.1, 1.0, "mm", r"0.0001732 m across \(< 0.005 m\) with units='mm'.*pass units='m'"),
    ],
)
def test_mesh_with_wrong_units_warns(tmp_path, size_m, file_scale, units, match):
    path = _box_ply(tmp_path / "box.ply", size_m, file_scale)
    with pytest.warns(UserWarning, match=match):
        load_mesh(path, units=units)
    right = "mm" if units == "m" else "m"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the right units: no warning
        mesh = load_mesh(path, units=right)
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), size_m, rtol=1e-5)
