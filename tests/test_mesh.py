"""framework.mesh: loading/validation of OBJ/PLY, saving, unit-sphere normalisation."""

import re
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


def test_obj_texture_coordinates_of_one_and_three_values(tmp_path):
    """OBJ's `vt u [v [w]]`: v defaults to 0, w is dropped (a one-value vt crashed the reader)."""
    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    (tmp_path / "u.obj").write_text(tri + "vt 0.1\nvt 0.2\nvt 0.3\nf 1/1 2/2 3/3\n")
    (tmp_path / "uvw.obj").write_text(
        tri + "vt 0.1 0.4 0.9\nvt 0.2 0.5 0\nvt 0.3 0.6 1\nf 1/1 2/2 3/3\n"
    )
    assert np.allclose(load_mesh(tmp_path / "u.obj").uvs, [[0.1, 0], [0.2, 0], [0.3, 0]])
    assert np.allclose(load_mesh(tmp_path / "uvw.obj").uvs, [[0.1, 0.4], [0.2, 0.5], [0.3, 0.6]])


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


def _mixed_ply(path, binary: bool, texcoord: bool = False):
    """A square pyramid as a PLY: one quad (the base) and four triangles, faces in that order."""
    import struct

    v = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, 1)]
    f = [(0, 3, 2, 1), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)]
    fmt = "binary_little_endian" if binary else "ascii"
    head = ["ply", f"format {fmt} 1.0", "element vertex 5", *[f"property float {c}" for c in "xyz"]]
    head += ["element face 5", "property list uchar int vertex_indices"]
    head += ["property list uchar float texcoord"] if texcoord else []
    head += ["end_header"]
    text = "\n".join(head) + "\n"
    if binary:
        body = b"".join(struct.pack("<3f", *p) for p in v)
        body += b"".join(struct.pack(f"<B{len(q)}i", len(q), *q) for q in f)
        path.write_bytes(text.encode() + body)
    else:
        tex = lambda q: f" {2 * len(q)}" + " 0.5" * (2 * len(q)) if texcoord else ""  # noqa: E731
        rows = [" ".join(map(str, p)) for p in v]
        rows += [f"{len(q)} " + " ".join(map(str, q)) + tex(q) for q in f]
        path.write_text(text + "\n".join(rows) + "\n")
    return path


def test_ply_with_quads_and_triangles_binary_or_with_a_second_face_list(tmp_path):
    """Faces of mixed sizes in a binary PLY (as Blender writes) and a per-face texcoord list
    (as MeshLab writes) load as the same surface as the plain ASCII file (trimesh's reader
    refused both): the quad fanned from its first corner, the faces in the file's order."""
    from drlab.framework.geometry.topology import oriented_rows

    want = load_mesh(_mixed_ply(tmp_path / "a.ply", binary=False))
    for name, kw in (("b.ply", dict(binary=True)), ("t.ply", dict(binary=False, texcoord=True))):
        got = load_mesh(_mixed_ply(tmp_path / name, **kw))
        assert got.faces.tolist() == [
            [0, 3, 2],
            [0, 2, 1],
            [0, 1, 4],
            [1, 2, 4],
            [2, 3, 4],
            [3, 0, 4],
        ]
        assert np.array_equal(oriented_rows(got.faces), oriented_rows(want.faces))
        assert np.allclose(got.vertices, want.vertices)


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


def _brute_force_crossings(v, f):
    """Every (unique edge, face) pair, edge not touching the face, where the open segment
    crosses the closed triangle: numpy over all pairs, no candidate search."""
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
    ei, fi = (g.ravel() for g in np.meshgrid(np.arange(len(e)), np.arange(len(f)), indexing="ij"))
    touch = (f[fi] == e[ei, :1]).any(1) | (f[fi] == e[ei, 1:]).any(1)
    ei, fi = ei[~touch], fi[~touch]
    p, q = v[e[ei, 0]], v[e[ei, 1]]
    a, b, c = (v[f[fi, k]] for k in range(3))
    # solve p + t (q - p) = a + u (b - a) + w (c - a) for (t, u, w)
    M = np.stack([p - q, b - a, c - a], -1)
    ok = np.abs(np.linalg.det(M)) > 1e-12
    sol = np.zeros((len(ei), 3))
    sol[ok] = np.linalg.solve(M[ok], (p - a)[ok][..., None])[..., 0]
    t, u, w = sol.T
    hit = ok & (t > 0) & (t < 1) & (u >= 0) & (w >= 0) & (u + w <= 1)
    return {(int(i), int(j)) for i, j in zip(ei[hit], fi[hit])}


def test_self_intersections_on_triangles_of_very_different_sizes():
    """A plane of two large triangles pierced near a corner by a fine sphere, plus small far
    triangles: the same crossing pairs as a brute-force test of every (edge, face) pair (a
    candidate search sized by the typical triangle instead of the largest missed the plane)."""
    plane_v = np.array([[-4.0, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0]])
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    sphere_v = np.asarray(s.vertices) + [3.2, -3.1, 0.0123]  # no vertex on the plane
    far = [np.array([[20.0 + k, 20, 0], [20.1 + k, 20, 0], [20 + k, 20.1, 0]]) for k in range(30)]
    v = np.concatenate([plane_v, sphere_v, *far])
    n0 = 4 + len(sphere_v)
    f = np.concatenate(
        [plane_f, np.asarray(s.faces) + 4, n0 + np.arange(3 * len(far)).reshape(-1, 3)]
    )
    got = {(int(i), int(j)) for i, j in self_intersections(v, f)}
    want = _brute_force_crossings(v, f)
    assert len(want) > 10 and got == want, (len(got), len(want))


# ---------------------------------------------------------------------------------------------
# coordinates far from 1, unreferenced vertices, separators and index types of the input path


def _obj(path, v, f, sep=" "):
    """An OBJ with coordinates written by repr (exact float64) and 1-based faces."""
    lines = [sep.join(["v", *(repr(float(x)) for x in p)]) for p in np.asarray(v)]
    lines += [sep.join(["f", *(str(int(i) + 1) for i in t)]) for t in np.asarray(f)]
    path.write_text("\n".join(lines) + "\n")
    return path


def _ico(subdivisions=1):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def test_huge_and_tiny_coordinates_refused_before_anything_overflows(tmp_path):
    """Squares of 1e200 overflow float64 (the degenerate-face check raised OverflowError): the
    radius is checked first, overflow-free, and past float32 a coordinate is refused too."""
    v, f = _ico()
    for scale in (1e200, 1e-200, 1e35, 1e300):
        p = _obj(tmp_path / f"sc_{scale:g}.obj", v * scale, f)
        _one_line_error(
            p, rf"mesh radius {re.escape(f'{scale:.3g}')} is outside .*\(1e-30 to 1e30\)"
        )
    # a unit mesh whose one unreferenced vertex is past float32: it would be inf in `vertices`
    p = _obj(tmp_path / "far_unused.obj", np.r_[v, [[1e200, 0, 0]]], f)
    _one_line_error(p, r"1 vertex position\(s\) are beyond float32's range")
    # the overflow-free extent agrees with the plain one and stays finite near float64's top
    from drlab.framework.geometry.mesh import extent

    c, r = extent(np.array([[-1.7e308, 0, 0], [1.7e308, 0, 0]]))
    assert np.array_equal(c, [0, 0, 0]) and r == 1.7e308
    c, r = extent(v * 1e200)
    assert r == pytest.approx(1e200, rel=1e-12)


def test_tab_separated_obj(tmp_path):
    v, f = _ico()
    spaces = load_mesh(_obj(tmp_path / "spaces.obj", v, f))
    tabs = load_mesh(_obj(tmp_path / "tabs.obj", v, f, sep="\t"))
    assert np.array_equal(tabs.vertices, spaces.vertices) and np.array_equal(tabs.faces, f)
    mixed = tmp_path / "mixed.obj"
    mixed.write_text("v\t0 0\t0\nv 1\t\t0 0\nv  0\f1 0\n\tf\t1\t2 3\n")
    m = load_mesh(mixed)
    assert m.n_vertices == 3 and np.array_equal(m.faces, [[0, 1, 2]])


def test_unreferenced_vertices_do_not_move_the_normalisation(tmp_path):
    """The faces' vertices set the centre and scale; unreferenced ones stay in the arrays (lego
    apply needs the file's vertex count and order) and a NaN among them is still a bad file."""
    from drlab.framework.geometry.mesh import normalization_for

    v, f = _ico()
    extra = np.random.default_rng(0).uniform(0, 10, (50, 3))
    m = load_mesh(_obj(tmp_path / "unref.obj", np.r_[extra[:3], v, extra[3:]], f + 3))
    assert m.n_vertices == len(v) + 50 and np.allclose(m.vertices[3 : 3 + len(v)], v)
    norm = normalization_for(m.positions64(), m.faces)
    assert np.allclose(norm.center, 0, atol=1e-12) and norm.scale == pytest.approx(1.0)
    assert normalization_for(m.positions64()).scale < 0.2  # all points: the old framing
    p = _obj(tmp_path / "nan_unused.obj", np.r_[v, [[np.nan, 0, 0]]], f)
    msg = _one_line_error(p, r"1 vertex position\(s\) are NaN or infinite")
    assert f"vertex {len(v) + 1} of {len(v) + 1}" in msg and "which no face uses" in msg


def test_coordinates_read_and_normalised_in_float64(tmp_path):
    """A radius-1e-3 sphere at 1e6 (float32 steps there: 0.06) keeps its shape: the file's
    float64 values are kept and centred before rounding; no face is called degenerate."""
    v, f = _ico(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = load_mesh(_obj(tmp_path / "small_far.obj", v * 1e-3 + 1e6, f))
    assert m.vertices.dtype == np.float32 and len(np.unique(m.vertices, axis=0)) < 10
    assert m.positions64().dtype == np.float64 and np.array_equal(m.positions64(), v * 1e-3 + 1e6)
    assert m.face_areas().min() > 0
    unit, norm = normalize_unit_sphere(m)
    assert np.abs(unit.vertices - v).max() < 1e-6 and norm.scale == pytest.approx(1e3)
    # an edit of `vertices` wins over the file's values; with_vertices drops them
    m.vertices[:] = 0
    assert not m.positions64().any() and m.with_vertices(v).source_vertices is None


def test_no_face_with_area_refused_some_degenerate_warn(tmp_path):
    v, f = _ico()
    for name, vv, ff in [
        ("collinear.obj", [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], [[0, 1, 2], [1, 2, 3]]),
        ("repeated.obj", v, [[0, 0, 1], [2, 2, 2]]),
    ]:
        _one_line_error(_obj(tmp_path / name, vv, ff), r"no face has area \(all 2 faces")
    _one_line_error(_obj(tmp_path / "point.obj", np.ones((3, 3)), [[0, 1, 2]]), "no face has area")
    with pytest.warns(UserWarning, match=r"2 degenerate \(zero-area\) face"):
        m = load_mesh(_obj(tmp_path / "some.obj", v, np.r_[f, [[0, 0, 1], [2, 2, 2]]]))
    assert m.n_faces == len(f) + 2


def test_ply_without_faces_and_indices_past_their_type(tmp_path):
    head = "ply\nformat ascii 1.0\nelement vertex 4\n" + "".join(
        f"property float {c}\n" for c in "xyz"
    )
    body = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n"
    p = tmp_path / "points.ply"
    p.write_text(
        head + "element face 0\nproperty list uchar int vertex_indices\nend_header\n" + body
    )
    _one_line_error(p, "empty mesh: 4 vertices but no faces")
    p.write_text(head + "end_header\n" + body)
    _one_line_error(p, "empty mesh: 4 vertices but no faces")
    # trimesh casts ASCII indices to the declared type: 3000000000000 wraps to -2147483648 in
    # an int, 259 to a valid-looking 3 in a uchar; the file's number is checked and named
    for itype, bad, faces in [
        ("int", "3000000000000", "3 0 1 2\n4 0 1 2 3000000000000\n"),  # mixed sizes: per line
        ("int", "3000000000000", "3 0 1 2\n3 0 2 3000000000000\n"),
        ("uchar", "259", "3 0 1 2\n3 0 2 259\n"),
        ("int", "-1", "3 0 1 2\n3 0 2 -1\n"),
    ]:
        p = tmp_path / f"big_{itype}.ply"
        p.write_text(
            head
            + f"element face 2\nproperty list uchar {itype} vertex_indices\nend_header\n"
            + body
            + faces
        )
        _one_line_error(p, rf"face index out of range \({bad} with 4 vertices\)")
    # other face properties around the index list
    p = tmp_path / "props.ply"
    p.write_text(
        head + "element face 1\nproperty uchar flags\nproperty list uchar int vertex_indices\n"
        "property float quality\nend_header\n" + body + "7 3 0 2 99999999999999999999 0.5\n"
    )
    _one_line_error(p, r"face index out of range \(99999999999999999999 with 4 vertices\)")
    p.write_text(p.read_text().replace("99999999999999999999", "3"))
    assert np.array_equal(load_mesh(p).faces, [[0, 2, 3]])


def test_small_faces_beside_one_far_vertex_are_not_degenerate(tmp_path):
    """One vertex moved to 1e6: the other faces are small next to the mesh's extent, not
    zero-area (a threshold from the bounding box called 8104 of the face's 8112 degenerate)."""
    v, f = _ico(3)
    v = v.copy()
    v[7] = [1e6, 2.5e5, -1.5e5]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = load_mesh(_obj(tmp_path / "outlier.obj", v, f))
    assert m.n_faces == len(f)


def _tri_grid_obj(n=4) -> tuple[list, list]:
    """`v` and `f` lines of an n x n vertex grid in the z=0 plane, two triangles a cell."""
    v = [f"v {i} {j} {0.1 * i * j}" for j in range(n) for i in range(n)]
    f = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i + 1
            f += [f"f {a} {a + 1} {a + n + 1}", f"f {a} {a + n + 1} {a + n}"]
    return v, f


def test_obj_of_several_materials_keeps_the_files_vertices(tmp_path):
    """A Blender-like OBJ whose faces switch material (`usemtl`) halfway: trimesh splits it by
    material and repeats the shared vertices (16 became 24 here); load_mesh keeps the file's
    16 vertices in file order and its faces."""
    v, f = _tri_grid_obj()
    p = tmp_path / "mats.obj"
    p.write_text("\n".join(["mtllib m.mtl", "o Grid", *v, "usemtl A", *f[:9], "usemtl B", *f[9:]]))
    plain = tmp_path / "plain.obj"
    plain.write_text("\n".join([*v, *f]) + "\n")
    a, b = load_mesh(p), load_mesh(plain)
    assert a.vertices.shape == (16, 3) and np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)


def test_obj_negative_indices_count_from_their_own_line(tmp_path):
    """OBJ's negative indices are relative to the vertices read before the face line (an
    exporter writing each object's faces after its own vertices relies on it)."""
    p = tmp_path / "rel.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 0 0\nv 6 0 0\nv 5 1 1\nf -3 -2 -1\n")
    assert load_mesh(p).faces.tolist() == [[0, 1, 2], [3, 4, 5]]
    p.write_text("v 0 0 0\nv 1 0 0\nf -3 -2 -1\nv 0 1 0\n")
    _one_line_error(p, r"face index out of range \(-3 with 2 vertices read before it\)")


def _two_boxes_obj(negative: bool, vt: bool, vn: bool) -> str:
    """Two 8-vertex boxes, each object's `v` (and `vt` / `vn`) lines followed by its faces,
    whose corners are `v[/vt][/vn]` references, relative (negative) or absolute."""
    text = ""
    for k, off in enumerate([(-0.6, 0, 0), (0.6, 0.2, -0.3)]):
        b = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
        b.apply_translation(off)
        n = len(b.vertices)
        text += f"o box{k}\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in b.vertices)
        text += "".join(f"vt {0.1 * j} {0.05 * j}\n" for j in range(n)) if vt else ""
        text += "".join(f"vn {x} {y} {z}\n" for x, y, z in b.vertex_normals) if vn else ""

        def ref(i, n=n, k=k):
            r = str(i - n) if negative else str(i + 1 + k * n)
            return r + (("/" + r) if vt else ("/" if vn else "")) + (("/" + r) if vn else "")

        text += "".join("f " + " ".join(ref(i) for i in f) + "\n" for f in b.faces)
    return text


@pytest.mark.parametrize("vt, vn", [(True, False), (False, True), (True, True)])
def test_obj_relative_references_with_uvs_or_normals_in_several_objects(tmp_path, vt, vn):
    """Negative `v/vt/vn` references in a file of two objects (an exporter's "relative
    indices" with UVs or normals) were refused as "unreadable or truncated" (trimesh's
    maintain_order path raised inside): they load as the absolute-index file does."""
    rel, ab = tmp_path / "rel.obj", tmp_path / "abs.obj"
    rel.write_text(_two_boxes_obj(True, vt, vn))
    ab.write_text(_two_boxes_obj(False, vt, vn))
    a, b = load_mesh(rel), load_mesh(ab)
    assert a.vertices.shape == (16, 3) and np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces) and a.faces.max() == 15 and a.faces[:12].max() == 7


def test_obj_texture_and_normal_references_are_checked(tmp_path):
    """A `vt` or `vn` index past the file's lines (or not an integer) was accepted and the UVs
    dropped silently: refused in one line naming the reference, as a bad vertex index is."""
    p = tmp_path / "t.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/5 2/1 3/1\n")
    _one_line_error(p, r"face texture coordinate index out of range \(5 with 1 vt lines\)")
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//7 3//1\n")
    _one_line_error(p, r"face normal index out of range \(7 with 1 vn lines\)")
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/-1 2/-1 3/-1\nvt 0 0\n")
    _one_line_error(p, r"\(-1 with 0 vt lines read before it\)")
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/x 2/1 3/1\n")
    _one_line_error(p, "texture coordinate index is not an integer")
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    assert load_mesh(p).uvs is not None


def test_obj_with_carriage_returns_only(tmp_path):
    """Old Mac line endings (a lone CR) were refused with trimesh's "unmatched data": read as
    the same file with LF endings."""
    v, f = _tri_grid_obj()
    cr, lf = tmp_path / "cr.obj", tmp_path / "lf.obj"
    cr.write_bytes(("\r".join([*v, *f]) + "\r").encode())
    lf.write_text("\n".join([*v, *f]) + "\n")
    a, b = load_mesh(cr), load_mesh(lf)
    assert a.vertices.shape == (16, 3) and np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)


def test_obj_with_a_utf8_bom_keeps_its_first_vertex(tmp_path):
    """A UTF-8 byte-order mark (Windows tools) before the first `v` line used to hide that
    vertex, so every face index was off by one vertex ('face index out of range')."""
    v, f = _tri_grid_obj()
    text = "\r\n".join([*v, *f]) + "\r\n"
    p = tmp_path / "bom.obj"
    p.write_bytes(b"\xef\xbb\xbf" + text.encode())
    plain = tmp_path / "plain.obj"
    plain.write_text(text)
    a, b = load_mesh(p), load_mesh(plain)
    assert a.vertices.shape == (16, 3) and np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)


def test_obj_polygons_split_as_trimesh_splits_them(tmp_path):
    """Quads and larger polygons: the triangles of the own parser (used when trimesh's result is
    not the file's) are those trimesh makes, in line order."""
    from drlab.framework.geometry.mesh import _split_polygons

    refs = np.array([0, 1, 2, 3, 4, 0, 1, 2, 3, 0, 1, 5])
    tris = _split_polygons(refs, np.array([5, 4, 3]))
    assert tris.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 1, 2], [2, 3, 0], [0, 1, 5]]
