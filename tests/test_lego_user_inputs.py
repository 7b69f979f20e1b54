"""`drlab lego apply` and `drlab face sample` on meshes as a user's own tools write them: the
exports that keep the model's vertices are stylised like the original, those that do not are
refused in one line naming the file and the problem (exit 2, nothing written), and a run whose
style is empty or moves the whole head says so."""

import numpy as np
import pytest
import torch
from lego_fakes import fake_lego_run

from drlab.framework.cli.main import main


def _fake_run(path, fm, offset):
    """A run directory whose D_T adds the constant `offset` (3,) to D_S (model units)."""
    return fake_lego_run(path, fm, offset, style="f")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(runs by name: offset, none, far; a sampled face's OBJ text, its vertices, the model)."""
    from drlab.framework.faces.builtin import builtin_face

    fm = builtin_face()
    d = tmp_path_factory.mktemp("user")
    runs = {
        name: _fake_run(d / name, fm, off)
        for name, off in (("offset", [0.0, 0.01, 0.02]), ("none", [0.0, 0.0, 0.0]),
                          ("far", [10.0, 0.0, 0.0]))
    }  # fmt: skip
    assert main(["face", "sample", "--n", "1", "--seed", "5", "--out", str(d / "faces")]) == 0
    src = d / "faces" / "face_000.obj"
    return runs, src, fm, d


def _exports(text: str, v: np.ndarray, f: np.ndarray) -> dict:
    """{name: OBJ bytes} of one mesh as other tools write it, all with the same vertices."""
    V = [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.tolist()]
    F = [f"f {a} {b} {c}" for a, b, c in (f + 1).tolist()]
    h = len(F) // 2
    perm = np.random.default_rng(0).permutation(len(F))
    rot = [f"f {b} {c} {a}" for a, b, c in (f + 1).tolist()]
    n = len(V)
    neg = [f"f {a - n - 1} {b - n - 1} {c - n - 1}" for a, b, c in (f + 1).tolist()]
    blender = ["# Blender", "mtllib face.mtl", "o Face", *V, "s 0", "usemtl Skin", *F[:h],
               "usemtl Lips", *F[h:]]  # fmt: skip
    return {
        "bom_crlf": b"\xef\xbb\xbf" + "\r\n".join([*V, *F, ""]).encode(),
        "two_materials": "\n".join([*blender, ""]).encode(),
        "faces_shuffled": "\n".join([*V, *[F[i] for i in perm], ""]).encode(),
        "corners_rotated": "\n".join([*V, *rot, ""]).encode(),
        "negative": "\n".join([*V, *neg, ""]).encode(),
        "sampled": text.encode(),
    }


def test_exports_that_keep_the_vertices_get_the_same_style(setup, tmp_path, capsys):
    """BOM + CRLF, two materials (trimesh repeats their shared vertices), shuffled faces,
    rotated corners, negative indices: each output equals the plain sample's, vertex for
    vertex, with the input's faces as they were (before: the BOM and the materials were refused
    or mis-read, the face order and corners refused as 'not the topology' with equal counts)."""
    from drlab.framework.geometry.mesh import load_mesh

    runs, src, fm, _ = setup
    m = load_mesh(src)
    files = []
    for name, data in _exports(src.read_text(), m.positions64(), fm.faces.numpy()).items():
        files.append(tmp_path / f"{name}.obj")
        files[-1].write_bytes(data)
    out = tmp_path / "out"
    argv = ["lego", "apply", str(runs["offset"]), *map(str, files), "--out", str(out)]
    assert main(argv + ["--fit-steps", "2"]) == 0, capsys.readouterr().err
    want = load_mesh(out / "sampled.obj").vertices
    assert np.abs(want - m.vertices - np.array([0.0, 0.01, 0.02])).max() < 1e-5
    for p in files:
        got = load_mesh(out / p.name)
        assert np.abs(got.vertices - want).max() < 1e-6, p.name
        # the input's own faces, in its order and from its corners
        assert np.array_equal(got.faces, load_mesh(p).faces), p.name


@pytest.mark.parametrize(
    "edit, msg",
    [
        ("flip", "every face is wound the other way round"),
        ("extra_vertex", "4059 vertices, the face model has 4058"),
        ("drop_face", "8111 triangles, the face model has 8112"),
        ("retriangulate", "of 8112 triangles are not the face model's"),
        ("duplicate_face", "1 triangle(s) appear twice and 1 of the face model's are missing"),
        ("flip_two", "2 of 8112 triangles are wound the other way round"),
    ],
)
def test_exports_that_change_the_vertices_are_refused_in_one_line(
    setup, tmp_path, capsys, edit, msg
):
    """Refusals that say what differs (before, each said 'must have the face model's
    topology ... got 4058 vertices, 8112 faces', the same counts it asked for)."""
    from drlab.framework.geometry.mesh import load_mesh

    runs, src, fm, _ = setup
    v, f = load_mesh(src).positions64(), fm.faces.numpy().copy()
    if edit == "flip":
        f = f[:, ::-1]
    elif edit == "extra_vertex":
        v = np.vstack([v, v[:1]])
    elif edit == "drop_face":
        f = f[:-1]
    elif edit == "duplicate_face":  # triangle 2 a copy of triangle 1 (said: 0 of 8112 are not)
        f[1] = f[0]
    elif edit == "flip_two":
        f[:2] = f[:2, ::-1]
    else:  # the shared edge of the first two triangles flipped where they form a quad
        f = _flip_one_diagonal(f)
    p = tmp_path / f"{edit}.obj"
    lines = [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.tolist()]
    p.write_text("\n".join(lines + [f"f {a} {b} {c}" for a, b, c in (f + 1).tolist()]) + "\n")
    out = tmp_path / "out"
    assert main(["lego", "apply", str(runs["offset"]), str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{p}: " in err[0] and msg in err[0], err
    assert not out.exists()


def _flip_one_diagonal(f: np.ndarray) -> np.ndarray:
    """(F, 3) faces with the diagonal of one quad (two triangles sharing an edge) flipped."""
    a, b, c = f[0]
    for j in range(1, len(f)):
        t = f[j].tolist()
        if a in t and c in t and b not in t:  # across the edge c-a: (c, a, d) in some rotation
            d = next(x for x in t if x not in (a, c))
            out = f.copy()
            out[0], out[j] = [a, b, d], [b, c, d]
            return out
    raise AssertionError("no quad found")


def test_an_empty_or_whole_head_style_is_named_in_a_warning(setup, tmp_path, capsys):
    """A D_T that adds nothing (an exemplar pair of equal meshes) and one that moves every
    vertex by 10 (a stylised exemplar translated as a whole) each warn once, naming the run's
    file; a real style does not warn."""
    runs, src, _, _ = setup
    for name, msg in (("none", "adds nothing"), ("far", "moved or turned as a whole")):
        out = tmp_path / name
        argv = ["lego", "apply", str(runs[name]), str(src), "--out", str(out), "--fit-steps", "1"]
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert err.count("warning") == 1 and msg in err and "dt.pt" in err, err
    out = tmp_path / "offset"
    assert main(["lego", "apply", str(runs["offset"]), str(src), "--out", str(out)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_face_sample_refuses_more_than_its_total_of_meshes(tmp_path, capsys):
    """--n 10000 --expressions 100 would have written 1,010,000 OBJ files (~300 GB)."""
    out = tmp_path / "o"
    argv = ["face", "sample", "--n", "10000", "--expressions", "100", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1010000 meshes" in err[0] and "at most 10000" in err[0], err
    assert not out.exists()


def test_an_exemplar_pair_in_the_models_triangles_trains_and_a_moved_one_warns(setup, tmp_path):
    """The training side of a user pair (`ExemplarPair.load`, behind identity_mesh= /
    stylized_mesh=): faces in another order load with the same vertices; a stylised mesh that
    is the identity moved as a whole warns that the move is what would be learned; the zoo's
    styles, local edits, do not warn."""
    import warnings

    from drlab.framework.geometry.mesh import load_mesh, save_mesh
    from drlab.runs.lego.styles import ZOO, ExemplarPair, get_style, pair_warning

    _, src, fm, _ = setup
    m = load_mesh(src)
    bumped = m.vertices.copy()
    bumped[fm.label_mask("nose").numpy()] += np.array([0.0, 0.0, 0.02], np.float32)
    shuffled = m.with_vertices(bumped)
    order = np.random.default_rng(0).permutation(len(m.faces))
    shuffled.faces = np.roll(m.faces[order], 1, axis=1).copy()
    save_mesh(tmp_path / "shuffled.obj", shuffled)
    moved = m.with_vertices(m.vertices + np.array([0.3, 0.0, 0.0], np.float32))
    save_mesh(tmp_path / "moved.obj", moved)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pair = ExemplarPair.load(src, tmp_path / "shuffled.obj", fm)
    assert torch.allclose(pair.stylized, torch.from_numpy(bumped), atol=1e-6)
    with pytest.warns(UserWarning, match="moved.obj: .*whole head"):
        ExemplarPair.load(src, tmp_path / "moved.obj", fm)
    g = torch.Generator().manual_seed(1)
    for name in ZOO:
        beta = torch.randn(fm.n_shape, generator=g)
        assert pair_warning(fm.vertices(beta), get_style(name).apply(fm, beta)) is None, name


def _similar(v: np.ndarray, deg: float, scale: float, shift) -> np.ndarray:
    """v (N, 3) turned by `deg` about y through its centroid, scaled about it, then moved."""
    a = np.deg2rad(deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    c = v.mean(0)
    return c + scale * (v - c) @ R.T + np.asarray(shift, np.float64)


def test_the_models_frame_depends_on_the_shape_only_and_keeps_the_models_own_faces(setup):
    """`to_model_frame`: a face of the model comes back as it is (no alignment); any other mesh
    gets the same model-frame vertices whatever its turn, scale or position, small ones
    included. Before, a mesh within 10 degrees and 20 % of the mean face was used as it was."""
    from drlab.framework.geometry.mesh import load_mesh
    from drlab.runs.lego.styles import to_model_frame

    _, src, fm, _ = setup
    v = load_mesh(src).positions64()
    same, sim = to_model_frame(torch.from_numpy(v), fm)
    assert sim is None and torch.equal(same, torch.from_numpy(v))
    sculpt = v.copy()
    sculpt[fm.label_mask("nose").numpy()] += (0.0, 0.0, 0.02)  # not a face of the model
    ref, sim = to_model_frame(torch.from_numpy(sculpt), fm)
    assert sim is not None
    # the scale is Umeyama's onto the mean face, kept through the rotation refinement
    from drlab.framework.geometry.alignment import similarity_transform

    scaled = torch.from_numpy(_similar(sculpt, 4.0, 1.1, 0))
    _, s2 = to_model_frame(scaled, fm)
    assert s2.scale == similarity_transform(scaled.double(), fm.template.double()).scale
    for deg, scale, shift in ((3.0, 1.0, 0), (9.9, 1.0, 0), (0.0, 1.1, 0), (0.0, 0.9, 0.05),
                              (30.0, 1000.0, (3e3, 0, 1e3)), (180.0, 1e-3, 0)):  # fmt: skip
        got, _ = to_model_frame(torch.from_numpy(_similar(sculpt, deg, scale, shift)), fm)
        assert float((got - ref).abs().max()) < 1e-9, (deg, scale)


def test_lego_apply_gives_a_turned_or_scaled_face_the_turned_or_scaled_style(setup, tmp_path):
    """`drlab lego apply` is equivariant: the same face turned by 3 or 10 degrees more, scaled
    by 1.1 or moved 1e4 units away gets the first copy's style turned and scaled with it (to
    1e-5 of the style: the networks run in float32), and the face far from the origin keeps
    its float64 vertices but for what the style adds. Before, a face turned by less than 10
    degrees got the style unturned (17 % of its size off at 9.9 degrees on a trained run), and
    the far face came back rounded by float32 and a 7-digit OBJ (up to 5e-3 moved)."""
    from drlab.framework.geometry.mesh import Mesh, load_mesh, save_mesh

    runs, src, fm, _ = setup
    m = load_mesh(src)
    v = m.positions64()
    # the first copy turned by 0.5 degree: not a face of the model as it is, so all are aligned
    cases = {"a": (0.5, 1.0, 0), "b": (3.5, 1.0, 0), "c": (10.4, 1.0, 0), "d": (0.5, 1.1, 0),
             "e": (0.5, 1.0, (1e4, -2e4, 5e3))}  # fmt: skip
    for name, (deg, scale, shift) in cases.items():
        w = _similar(v, deg, scale, shift)
        save_mesh(tmp_path / f"{name}.obj", Mesh(w, m.faces, name=name, source_vertices=w))
    out = tmp_path / "out"
    inputs = [str(tmp_path / f"{name}.obj") for name in cases]
    assert main(["lego", "apply", str(runs["offset"]), *inputs, "--out", str(out)]) == 0
    added = {
        name: load_mesh(out / f"{name}.obj").positions64()
        - load_mesh(tmp_path / f"{name}.obj").positions64()
        for name in cases
    }
    size = np.linalg.norm(added["a"], axis=1).max()
    assert size > 0.01
    for name, (deg, scale, _) in cases.items():
        t = np.deg2rad(deg - 0.5)  # the turn from the first copy to this one
        R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
        want = scale * added["a"] @ R.T
        assert np.abs(added[name] - want).max() < 1e-5 * size, name  # float32 networks


def test_an_exemplar_pair_that_differs_by_rounding_only_is_refused(setup, tmp_path):
    """identity_mesh= and a stylized_mesh= that is the same mesh written with 6 decimals: one
    line naming the file, not a run that learns the rounding as a style."""
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.geometry.mesh import load_mesh
    from drlab.runs.lego.styles import ExemplarPair

    _, src, fm, _ = setup
    m = load_mesh(src)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in m.positions64().tolist()]
    lines += [f"f {a} {b} {c}" for a, b, c in (m.faces + 1).tolist()]
    (tmp_path / "again.obj").write_text("\n".join(lines) + "\n")
    with pytest.raises(DrlabInputError, match="again.obj: .*rounding, not a style"):
        ExemplarPair.load(src, tmp_path / "again.obj", fm)


def _with_stray_vertex(src, path, far):
    """`src` with vertex 101's x set to `far`, written to `path`."""
    from drlab.framework.geometry.mesh import load_mesh

    m = load_mesh(src)
    v = m.positions64().copy()
    v[100, 0] = far
    lines = [f"v {a:.17g} {b:.17g} {c:.17g}" for a, b, c in v.tolist()]
    lines += [f"f {a} {b} {c}" for a, b, c in (m.faces + 1).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("far", [1e30, 10.0])
def test_an_exemplar_pair_with_a_stray_vertex_is_refused(setup, tmp_path, far):
    """One vertex of the stylised mesh at x = 1e30 (or 10: 16 radii of the face) is a
    stray vertex, not a style: one line naming the file and the vertex (1e30 was accepted, and
    the run died at its first step with an infinite loss, leaving a run directory)."""
    from drlab.framework.errors import DrlabInputError
    from drlab.runs.lego.styles import ExemplarPair

    _, src, fm, _ = setup
    bad = _with_stray_vertex(src, tmp_path / "stray.obj", far)
    with pytest.raises(DrlabInputError, match=r"stray.obj: vertex 101 .* a stray vertex"):
        ExemplarPair.load(src, bad, fm)


@pytest.mark.parametrize("far", [30.0, 1e6])
def test_apply_refuses_a_mesh_with_a_stray_vertex(setup, tmp_path, capsys, far):
    """`drlab lego apply` of a face with one vertex 30 units off (48 median radii): the
    alignment's scale came from every vertex, so the whole output was 57 % wrong (55x at 300,
    vertices moved by 2e5 at 1e6), exit 0 and nothing said. Now one line, exit 2, nothing
    written; a vertex 3 units off (5 radii, output fine) still runs."""
    runs, src, _, _ = setup
    bad = _with_stray_vertex(src, tmp_path / "stray.obj", far)
    out = tmp_path / "out"
    assert main(["lego", "apply", str(runs["offset"]), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vertex 101" in err[0] and "stray vertex" in err[0], err
    assert not out.exists()


def test_a_whole_head_move_in_a_user_pair_warns_once(setup, tmp_path):
    """The lego run checks the pair before its run directory exists and loads it again to run:
    the whole-head warning comes from the run's load only (it was printed twice)."""
    import warnings

    from drlab.framework.geometry.mesh import load_mesh, save_mesh
    from drlab.runs.lego.experiment import LegoConfig, check_inputs

    _, src, fm, _ = setup
    m = load_mesh(src)
    save_mesh(tmp_path / "moved.obj", m.with_vertices(m.vertices + np.float32([0.3, 0, 0])))
    cfg = LegoConfig(identity_mesh=str(src), stylized_mesh=str(tmp_path / "moved.obj"))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_inputs(cfg)
    assert not [w for w in seen if "whole head" in str(w.message)]
