"""framework.mesh: loading/validation of OBJ/PLY, saving, unit-sphere normalisation."""

import warnings

import numpy as np
import pytest
import torch
import trimesh

from drlab.framework.errors import DrlabInputError, MeshError
from drlab.framework.geometry.mesh import (
    Mesh,
    Normalization,
    load_mesh,
    normalize_unit_sphere,
    save_mesh,
    self_intersections,
)

QUAD_OBJ_WITH_UV = """mtllib does_not_exist.mtl
o quad
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
usemtl missing_material
f 1/1/1 2/2/1 3/3/1 4/4/1
"""


def _box_ply(tmp_path, encoding):
    path = tmp_path / f"box_{encoding}.ply"
    path.write_bytes(trimesh.exchange.ply.export_ply(trimesh.creation.box(), encoding=encoding))
    return path


def _one_line_error(path, match):
    with pytest.raises(MeshError, match=match) as e:
        load_mesh(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    assert isinstance(e.value, DrlabInputError)
    return msg


def test_obj_with_uvs_and_missing_mtl(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(QUAD_OBJ_WITH_UV)
    m = load_mesh(p)
    assert m.n_vertices == 4 and m.faces.shape == (2, 3)  # quad triangulated
    assert np.allclose(m.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])  # order kept
    assert m.uvs is not None and np.allclose(m.uvs, m.vertices[:, :2])
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int64 and m.name == "quad"
    assert np.allclose(m.face_normals(), [0, 0, 1])  # CCW -> +z
    assert m.faces.max() == 3


def test_obj_keeps_vertex_order_when_uv_indices_differ(tmp_path):
    p = tmp_path / "split.obj"
    p.write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 2/1 4/2 3/3\n"
    )
    m = load_mesh(p)
    assert np.allclose(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    assert m.uvs is None  # UVs are per corner here, not per vertex
    # an unreferenced first vertex stays where it is (indices are not remapped)
    p = tmp_path / "unref.obj"
    p.write_text("v 5 5 5\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 2 3 4\n")
    m = load_mesh(p)
    assert (
        m.n_vertices == 4 and np.array_equal(m.faces, [[1, 2, 3]]) and np.allclose(m.vertices[0], 5)
    )


def test_ply_ascii_binary_and_save_roundtrip(tmp_path):
    ref = trimesh.creation.box()
    for enc in ("ascii", "binary"):
        m = load_mesh(_box_ply(tmp_path, enc))
        assert np.allclose(m.vertices, ref.vertices) and np.array_equal(m.faces, ref.faces)
    labels = np.arange(8) % 3
    m = Mesh(
        ref.vertices, ref.faces, uvs=ref.vertices[:, :2], labels=labels, label_names=("a", "b", "c")
    )
    for ext in (".obj", ".ply"):
        out = save_mesh(tmp_path / f"saved{ext}", m)
        back = load_mesh(out)
        assert np.allclose(back.vertices, m.vertices, atol=1e-6) and np.array_equal(
            back.faces, m.faces
        )
    assert np.allclose(load_mesh(tmp_path / "saved.obj").uvs, m.uvs)
    tm = m.to_trimesh()
    assert tm.is_watertight and tm.volume == pytest.approx(1.0)
    assert np.array_equal(m.label_mask("b"), labels == 1)
    w = m.with_vertices(m.vertices * 2)
    assert (
        np.array_equal(w.labels, m.labels)
        and w.label_names == m.label_names
        and np.allclose(w.vertices, 2 * m.vertices)
    )
    with pytest.raises(ValueError):
        m.with_vertices(np.zeros((3, 3)))


def test_missing_file_and_unsupported_extension(tmp_path):
    _one_line_error(tmp_path / "nope.obj", "file not found")
    p = tmp_path / "mesh.stl"
    p.write_text("solid x\nendsolid x\n")
    _one_line_error(p, r"unsupported mesh format '\.stl'")


def test_garbage_and_empty_files(tmp_path):
    g = tmp_path / "garbage.ply"
    g.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    _one_line_error(g, "not a PLY file")
    g2 = tmp_path / "garbage.obj"
    g2.write_bytes(bytes(range(256)) * 4)
    _one_line_error(g2, "binary data|malformed|unreadable")
    e = tmp_path / "empty.obj"
    e.write_text("")
    _one_line_error(e, "empty file")
    nofaces = tmp_path / "points.obj"
    nofaces.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    _one_line_error(nofaces, "empty mesh: 3 vertices but no faces")
    comments = tmp_path / "comments.obj"
    comments.write_text("# nothing here\n")
    _one_line_error(comments, "empty mesh: no vertices")


def test_nan_vertices_and_index_out_of_range(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    _one_line_error(p, "1 vertex position.*NaN or infinite")
    p = tmp_path / "inf.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 inf 0\nf 1 2 3\n")
    _one_line_error(p, "NaN or infinite")
    p = tmp_path / "oob.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    _one_line_error(p, "face index out of range")
    # PLY with an index beyond the vertex count
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n"
    )
    p = tmp_path / "oob.ply"
    p.write_text(ply)
    _one_line_error(p, "out of range|unreadable")


def test_truncated_files(tmp_path):
    # ascii PLY cut short: trimesh silently reads fewer faces; we must refuse
    full = _box_ply(tmp_path, "ascii").read_bytes()
    p = tmp_path / "cut_ascii.ply"
    p.write_bytes(full[: len(full) - 60])
    _one_line_error(p, "truncated PLY")
    # binary PLY cut short (trimesh raises ValueError): a clear error instead
    full = _box_ply(tmp_path, "binary").read_bytes()
    p = tmp_path / "cut_binary.ply"
    p.write_bytes(full[: len(full) - 30])
    _one_line_error(p, "truncated")
    # header promising more vertices than present
    p = tmp_path / "short_header.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\n"
        "property float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    _one_line_error(p, "truncated PLY")
    # PLY without end_header
    p = tmp_path / "no_header_end.ply"
    p.write_bytes(full[:60])
    _one_line_error(p, "end_header|truncated")
    # OBJ cut in the middle of a vertex line / a face line
    p = tmp_path / "cut_v.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv 0.5 0.")
    _one_line_error(p, "malformed OBJ.*fewer than 3 coordinates.*truncated")
    p = tmp_path / "cut_f.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4")
    _one_line_error(p, "malformed OBJ.*face line.*truncated")
    p = tmp_path / "cut_number.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv 1 1 0.5e")
    _one_line_error(p, "not a number|truncated")


def test_non_triangle_faces_and_degenerate_warning(tmp_path):
    p = tmp_path / "pentagon.obj"
    p.write_text(
        "v 1 0 0\nv 0.31 0.95 0\nv -0.81 0.59 0\nv -0.81 -0.59 0\nv 0.31 -0.95 0\nf 1 2 3 4 5\n"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = load_mesh(p)
    assert m.faces.shape == (3, 3)
    assert m.face_areas().sum() == pytest.approx(0.5 * 5 * np.sin(2 * np.pi / 5), rel=0.02)
    p = tmp_path / "degenerate.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\nf 3 3 1\n")
    with pytest.warns(UserWarning, match=r"2 degenerate \(zero-area\) face"):
        m = load_mesh(p)
    assert m.n_faces == 3


def test_normalization_roundtrip_and_matrices():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200, 3)) * [3.0, 1.0, 0.5] + [10.0, -4.0, 2.0]
    mesh = Mesh(v, np.array([[0, 1, 2]]))
    unit, norm = normalize_unit_sphere(mesh)
    r = np.linalg.norm(unit.vertices, axis=1)
    assert r.max() == pytest.approx(1.0, abs=1e-6) and (r <= 1 + 1e-6).all()
    assert np.allclose(
        0.5 * (unit.vertices.min(0) + unit.vertices.max(0)), 0, atol=1e-6
    )  # bbox centre
    assert np.allclose(norm.invert(unit.vertices), mesh.vertices, atol=1e-4)
    # 4x4 matrices agree with apply/invert and are inverses
    h = np.c_[v, np.ones(len(v))]
    assert np.allclose((h @ norm.matrix().T)[:, :3], norm.apply(v))
    assert np.allclose(norm.matrix() @ norm.inverse_matrix(), np.eye(4))
    # torch tensors keep dtype/device; the dict round-trips
    t = torch.tensor(v, dtype=torch.float32)
    assert torch.allclose(norm.invert(norm.apply(t)), t, atol=1e-4)
    d = norm.as_dict()
    assert set(d) >= {"center", "scale", "matrix", "inverse_matrix"}
    again = Normalization.from_dict(d)
    assert np.allclose(again.center, norm.center) and again.scale == norm.scale
    with pytest.raises(MeshError):
        normalize_unit_sphere(Mesh(np.ones((3, 3)), np.array([[0, 1, 2]])))


def test_self_intersection_detector():
    a = trimesh.creation.box()
    assert len(self_intersections(a.vertices, a.faces)) == 0
    b = trimesh.creation.box()
    b.apply_translation([0.5, 0.3, 0.2])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + 8])
    assert len(self_intersections(v, f)) > 0
    b.apply_translation([2.0, 0, 0])  # apart again
    v = np.concatenate([a.vertices, b.vertices])
    assert len(self_intersections(v, f)) == 0
