"""`drlab doctor` / `drlab render` from outside (subprocess), bad inputs, and the golden-image
helper on drlab's own renders."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drlab.framework.imaging.files import read_exr
from drlab.framework.testing import check_golden, compare_images, drlab_main

DRLAB = [sys.executable, "-m", "drlab"]


def drlab(*args, cwd=None):
    return subprocess.run(
        [*DRLAB, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def drlab_here(capsys, *args):
    """`drlab ARGS` through `main()` in this process (a refusal costs no interpreter start:
    ~3 s a case); rc, stdout and stderr as `subprocess.run` gives them. The entry point
    itself is tested by `test_bad_inputs.py::test_bad_inputs_through_the_entry_point`."""
    from types import SimpleNamespace

    rc = drlab_main(args)
    out, err = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out, stderr=err)


def test_doctor_reports_and_renders():
    r = drlab("doctor")
    assert r.returncode == 0, r.stderr
    for key in ("variant", "libLLVM", "mitsuba", "drjit", "torch", "threads", "gpu", "render"):
        assert key in r.stdout
    assert "ok" in r.stdout.splitlines()[-1]


def test_render_builtin_face_hierarchical(tmp_path):
    out = tmp_path / "d"
    r = drlab(
        "render",
        "builtin:face",
        "--rig",
        "hierarchical",
        "--passes",
        "normals,mask,depth,segments",
        "--res",
        "24",
        "--spp",
        "2",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["mesh"] == "builtin:face" and set(m["normalization"]) >= {"center", "scale"}
    assert len(m["views"]) == 10
    levels = [v["level"] for v in m["views"]]
    assert levels.count("part") == 4 and levels.count("closeup") == 3 and levels.count("full") == 3
    names = m["label_names"]
    assert names == ["skin", "eyebrows", "eyes", "nose", "upper_lip", "lower_lip"]
    for v in m["views"]:
        t = np.asarray(v["to_world"])
        assert t.shape == (4, 4) and np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6)
        assert {"fov_deg", "fov_axis", "width", "height"} <= set(v)
        for p, f in v["files"].items():
            img, chans = read_exr(out / f)
            assert img.dtype == np.float32 and img.shape[:2] == (v["height"], v["width"])
            expected = {
                "normals": ["R", "G", "B"],
                "mask": ["Y"],
                "depth": ["Y"],
                "segments": names,
            }[p]
            assert sorted(chans) == sorted(expected)
            assert (out / f.replace(".exr", ".png")).exists()
    # cameras are in input coordinates: the full front view looks at the mesh centre
    front = next(v for v in m["views"] if v["name"] == "full_front")
    t = np.asarray(front["to_world"])
    c = np.asarray(m["normalization"]["center"])
    d = c - t[:3, 3]
    assert np.dot(d / np.linalg.norm(d), t[:3, 2]) > 0.999
    # mask and segments against an independent reference: a numpy z-buffer rasteriser of the
    # same mesh through each view's manifest camera (pinhole, Mitsuba's axes: +z forward, x left)
    from drlab.framework.cli.render import load_mesh_arg

    mesh, _ = load_mesh_arg("builtin:face")
    agree, n_inner = 0, 0
    for v in m["views"]:
        seg, _ = read_exr(out / v["files"]["segments"], names)
        mask, _ = read_exr(out / v["files"]["mask"])
        cover, label = rasterize_labels(mesh, v)
        binary = mask[..., 0] > 0.5
        if cover.sum() >= 300:  # at 24 px the full views are mostly boundary pixels
            iou = (binary & cover).sum() / (binary | cover).sum()
            assert iou > 0.95, (v["name"], iou)
        inner = (mask[..., 0] > 0.99) & (label >= 0)  # covered, the triangle has one label
        agree += int((seg.argmax(-1) == label)[inner].sum())
        n_inner += int(inner.sum())
        if v["name"] == "closeup_front":  # the big segments show up where the reference has them
            for lab in ("skin", "nose", "eyes"):
                k = names.index(lab)
                assert (seg[..., k][label == k] > 0.5).mean() > 0.8, lab
    assert n_inner > 2000 and agree / n_inner > 0.97, (agree, n_inner)


def rasterize_labels(mesh, view) -> tuple:
    """(coverage (H, W) bool, label index (H, W) int, -1 where uncovered or where the nearest
    triangle's vertices carry different labels) at pixel centres, from the manifest camera."""
    T = np.asarray(view["to_world"], np.float64)
    W, H = view["width"], view["height"]
    half = np.tan(np.radians(view["fov_deg"]) / 2)
    f = (W if view["fov_axis"] == "x" else H) / 2 / half  # focal length in pixels
    pc = (np.asarray(mesh.vertices, np.float64) - T[:3, 3]) @ T[:3, :3]  # camera frame
    px = W / 2 - f * pc[:, 0] / pc[:, 2]  # x points left in the image
    py = H / 2 - f * pc[:, 1] / pc[:, 2]  # y up, rows down
    tri = np.asarray(mesh.faces)
    lab_v = np.asarray(mesh.labels)[tri]
    tri_label = np.where((lab_v == lab_v[:, :1]).all(1), lab_v[:, 0], -1)
    ax, ay = px[tri], py[tri]  # (F, 3)
    iz = 1.0 / pc[tri, 2]  # 1/z is affine in screen space
    cover = np.zeros((H, W), bool)
    label = np.full((H, W), -1)
    for r in range(H):  # rows x (all triangles at once)
        y = r + 0.5
        x = np.arange(W) + 0.5
        d = (ay[:, 1] - ay[:, 2]) * (ax[:, 0] - ax[:, 2]) + (ax[:, 2] - ax[:, 1]) * (
            ay[:, 0] - ay[:, 2]
        )
        ok = np.abs(d) > 1e-12
        d = np.where(ok, d, 1.0)
        w0 = ((ay[:, 1] - ay[:, 2])[:, None] * (x[None] - ax[:, 2:3])) + (
            (ax[:, 2] - ax[:, 1])[:, None] * (y - ay[:, 2:3])
        )
        w1 = ((ay[:, 2] - ay[:, 0])[:, None] * (x[None] - ax[:, 2:3])) + (
            (ax[:, 0] - ax[:, 2])[:, None] * (y - ay[:, 2:3])
        )
        w0, w1 = w0 / d[:, None], w1 / d[:, None]
        w2 = 1 - w0 - w1
        inside = ok[:, None] & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)  # (F, W)
        z = 1.0 / (w0 * iz[:, :1] + w1 * iz[:, 1:2] + w2 * iz[:, 2:3])
        z = np.where(inside & (z > 0), z, np.inf)
        best = z.argmin(0)
        hit = np.isfinite(z[best, np.arange(W)])
        cover[r] = hit
        label[r] = np.where(hit, tri_label[best], -1)
    return cover, label


def test_render_over_a_render_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "r"
    r = drlab_here(
        capsys,
        "render",
        "builtin:face",
        "--rig",
        "orbit:2",
        "--res",
        "8",
        "--spp",
        "1",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    old = json.loads((out / "manifest.json").read_text())
    (out / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = drlab_here(
        capsys, "render", "builtin:face", "--res", "8", "--out", out
    )  # no --overwrite: refused
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--overwrite" in r.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    r = drlab_here(
        capsys,
        "render",
        "builtin:face",
        "--passes",
        "mask",
        "--res",
        "8",
        "--out",
        out,
        "--overwrite",
    )
    assert r.returncode == 0, r.stderr
    new = json.loads((out / "manifest.json").read_text())
    listed = {f for v in new["views"] for k in ("files", "previews") for f in v[k].values()}
    assert listed == {"front_mask.exr", "front_mask.png"}
    # only the new render and the user's file are left: the old views are gone
    assert {p.name for p in out.iterdir()} == listed | {"manifest.json", "notes.txt"}
    assert (out / "notes.txt").read_text() == "mine" and old["rig"] == "orbit:2"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".r.")]


def test_tiny_and_huge_meshes_render_like_unit_ones(tmp_path):
    """The render is set up in the normalised frame: a mesh in 1e-10 (or 1e10) units gives the
    same mask and normals as the unit one, and depth in its own units."""
    import trimesh

    from drlab.framework.cli.render import render_to_dir
    from drlab.framework.geometry.mesh import Mesh

    ico = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(ico.vertices) * [1.0, 0.8, 0.6] + [0.3, -0.2, 0.1]
    res = {}
    for scale in (1.0, 1e-10, 1e10):
        mesh = Mesh(v * scale, np.asarray(ico.faces), name="e")
        out = tmp_path / f"s{scale:g}"
        render_to_dir(mesh, None, "e", "front", ["mask", "depth", "normals"], 16, 2, 1, out)
        res[scale] = {p: read_exr(out / f"front_{p}.exr")[0] for p in ("mask", "depth", "normals")}
    unit = res[1.0]
    assert unit["mask"].mean() > 0.1
    for scale in (1e-10, 1e10):
        got = res[scale]
        assert np.abs(got["mask"] - unit["mask"]).max() < 1e-3, scale
        assert np.abs(got["normals"] - unit["normals"]).max() < 1e-3, scale
        hit = unit["mask"][..., 0] > 0.99
        rel = got["depth"][hit] / (unit["depth"][hit] * scale)
        assert np.abs(rel - 1).max() < 1e-3, scale


def test_orbit_views_from_behind_are_lit_as_the_front_one(tmp_path):
    """`drlab render --rig orbit:N --passes shaded` turns its key light with each camera: a
    sphere (the same from every side) looks the same in all 4 views, up to sampling noise.
    With the light left at the front, the back view was black (mean 0.0 against 0.16)."""
    import trimesh

    from drlab.framework.cli.render import render_to_dir
    from drlab.framework.geometry.mesh import Mesh

    ico = trimesh.creation.icosphere(subdivisions=3)
    mesh = Mesh(np.asarray(ico.vertices) * 2.0 + [5.0, 1.0, -3.0], np.asarray(ico.faces), name="s")
    render_to_dir(mesh, None, "s", "orbit:4", ["shaded"], 24, 16, 1, tmp_path / "o")
    means = [read_exr(tmp_path / "o" / f"orbit{i:02d}_shaded.exr")[0].mean() for i in range(4)]
    assert min(means) > 0.05, means
    assert max(means) - min(means) < 0.03 * max(means), means


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def write_obj(path: Path, v, f, sep=" ") -> Path:
    """An OBJ with coordinates written by repr (exact float64) and 1-based faces."""
    lines = [sep.join(["v", *(repr(float(x)) for x in p)]) for p in np.asarray(v)]
    lines += [sep.join(["f", *(str(int(i) + 1) for i in t)]) for t in np.asarray(f)]
    return write(path, "\n".join(lines) + "\n")


def _ellipsoid():
    """(vertices, faces) of an off-centre ellipsoid: no symmetry hides a misplaced frame."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(ico.vertices) * [1.0, 0.8, 0.6] + [0.3, -0.2, 0.1], np.asarray(ico.faces)


def test_far_meshes_and_unreferenced_vertices_render_like_the_plain_mesh(tmp_path):
    """Read in float64 and normalised before the float32 rounding: the mesh offset by 1e4 or
    1e5, and a 1e-3 copy at 1e6 (float32 steps there: 0.06), render like the plain one; so does
    the plain one with 50 unreferenced points in [0, 10]^3 (the faces' vertices set the frame),
    and with zero-area faces out to a far point (not drawn: they do not set it either)."""
    from drlab.framework.cli.render import render_to_dir
    from drlab.framework.geometry.mesh import load_mesh

    v, f = _ellipsoid()
    extra = np.random.default_rng(0).uniform(0, 10, (50, 3))
    n = len(v)
    meshes = {
        "plain": (v, f),
        "off1e4": (v + 1e4, f),
        "off1e5": (v + 1e5, f),
        "small_far": (v * 1e-3 + 1e6, f),
        "unreferenced": (np.r_[extra[:20], v, extra[20:]], f + 20),
        # a point-like face and a needle one (collinear corners) reaching 100 units out
        "zero_area_far": (
            np.r_[v, [[100.0, 0, 0], [200.0, 0, 0], [150.0, 0, 0]]],
            np.r_[f, [[n, n, n], [n, n + 1, n + 2]]],
        ),
    }
    res = {}
    for name, (vv, ff) in meshes.items():
        mesh = load_mesh(write_obj(tmp_path / f"{name}.obj", vv, ff))
        m = render_to_dir(mesh, None, name, "front", ["mask", "normals"], 24, 2, 1, tmp_path / name)
        res[name] = {
            p: read_exr(tmp_path / name / f"front_{p}.exr")[0] for p in ("mask", "normals")
        }
        res[name]["center"] = np.asarray(m["normalization"]["center"])
    plain = res["plain"]
    assert 0.1 < plain["mask"].mean() < 0.9
    for name in meshes:
        for p in ("mask", "normals"):
            assert np.abs(res[name][p] - plain[p]).max() < 1e-4, (name, p)
    assert np.allclose(res["off1e5"]["center"], plain["center"] + 1e5, rtol=0, atol=1e-9)
    assert np.allclose(res["unreferenced"]["center"], plain["center"], rtol=0, atol=1e-12)


def test_hierarchical_rig_on_a_mesh_without_pivots_says_where_it_aims(tmp_path, capsys):
    """A mesh that is no face: the part views aim at the built-in face's pivots, and it says so."""
    from drlab.framework.cli.render import render_to_dir
    from drlab.framework.geometry.mesh import load_mesh

    v, f = _ellipsoid()
    mesh = load_mesh(write_obj(tmp_path / "e.obj", v, f))
    render_to_dir(mesh, None, "e.obj", "hierarchical", ["mask"], 8, 1, 1, tmp_path / "out")
    assert "e.obj: no face pivots" in capsys.readouterr().err


def test_segments_of_a_flipped_built_in_face_say_what_is_wrong(tmp_path):
    """The built-in face with every triangle wound backwards gets no labels; the refusal says
    why (it said only 'this mesh has none')."""
    from drlab.framework.cli.render import render_to_dir
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import load_mesh

    m = builtin_face().mesh()
    mesh = load_mesh(write_obj(tmp_path / "f.obj", m.vertices, m.faces[:, ::-1]))
    with pytest.raises(DrlabInputError, match="wound the other way round"):
        render_to_dir(mesh, None, "f.obj", "front", ["segments"], 8, 1, 1, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_render_manifest_records_the_absolute_mesh_path(tmp_path):
    """The mesh as typed is relative to where drlab ran: manifest.json gets the absolute,
    resolved path (here of a tab-separated OBJ, which parses like a space-separated one)."""
    v, f = _ellipsoid()
    (tmp_path / "m").mkdir()
    (tmp_path / "w").mkdir()
    write_obj(tmp_path / "m" / "sphere.obj", v, f, sep="\t")
    r = drlab(
        "render",
        "../m/sphere.obj",
        "--passes",
        "mask",
        "--res",
        "8",
        "--spp",
        "1",
        "--out",
        "o",
        cwd=tmp_path / "w",
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "w" / "o" / "manifest.json").read_text())
    assert m["mesh"] == str((tmp_path / "m" / "sphere.obj").resolve())
    assert read_exr(tmp_path / "w" / "o" / "front_mask.exr")[0].mean() > 0.1


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "truncated_obj",
        "nan_obj",
        "bad_index",
        "empty",
        "garbage_ply",
        "bad_pass",
        "bad_rig",
        "bad_res",
        "no_labels",
        "huge",
        "no_area",
        "ply_no_faces",
    ],
)
def test_render_bad_input_exit_2_one_line_nothing_written(tmp_path, case, capsys):
    good = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    mesh, extra = tmp_path / "m.obj", []
    if case == "missing":
        mesh = tmp_path / "nope.obj"
    elif case == "truncated_obj":
        write(mesh, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2")
    elif case == "nan_obj":
        write(mesh, "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    elif case == "bad_index":
        write(mesh, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    elif case == "empty":
        write(mesh, "# nothing\n")
    elif case == "huge":  # squares of 1e200 overflow: the radius is checked before
        write(mesh, "v 0 0 0\nv 1e200 0 0\nv 0 1e200 0\nf 1 2 3\n")
    elif case == "no_area":  # every face zero-area: blank images, refused
        write(mesh, "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n")
    elif case == "ply_no_faces":
        mesh = tmp_path / "m.ply"
        mesh.write_text(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
        )
    elif case == "garbage_ply":
        mesh = tmp_path / "m.ply"
        mesh.write_bytes(
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"
        )
    else:
        write(mesh, good)
        extra = {
            "bad_pass": ["--passes", "normals,albedo"],
            "bad_rig": ["--rig", "orbit:x"],
            "bad_res": ["--res", "0"],
            "no_labels": ["--passes", "segments"],
        }[case]
    out = tmp_path / "out"
    r = drlab_here(capsys, "render", mesh, "--out", out, "--res", "8", *extra)
    assert r.returncode == 2, (case, r.stdout, r.stderr)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    if case not in ("bad_pass", "bad_rig", "bad_res"):
        assert mesh.name in lines[0], lines[0]
    want = {
        "huge": "mesh radius 7.07e+199",
        "no_area": "no face has area",
        "ply_no_faces": "3 vertices",
    }
    assert want.get(case, "") in lines[0], lines[0]
    assert not out.exists(), f"{case}: output written"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")], (
        "temporary folder left behind"
    )


def test_golden_helper_on_a_low_res_render(tmp_path, golden):
    """drlab's own golden: the built-in face, front view, 32 px (tests/goldens/face_front_*.exr)."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import front_rig
    from drlab.framework.render.settings import RenderSettings

    fm = builtin_face()
    r = MeshRenderer(
        fm.faces.numpy(),
        fm.template.shape[0],
        front_rig(32),
        ["normals", "mask"],
        settings=RenderSettings(spp=64),
    )
    with torch.no_grad():
        out = r.render(fm.template, seed=0)[0]
    golden.check("face_front_mask", out["mask"], atol=0.01, pixel_tol=0.2)
    golden.check("face_front_normals", out["normals"], atol=0.01, pixel_tol=0.2)
    # the helper must fail on a different image and write goldens when updating
    shifted = torch.roll(out["mask"], 3, dims=1)
    with pytest.raises(AssertionError, match="mean"):
        check_golden(
            "face_front_mask", shifted, Path(__file__).parent / "goldens", atol=0.01, update=False
        )
    check_golden("tmp_img", shifted, tmp_path, update=True)
    assert compare_images(shifted, read_exr(tmp_path / "tmp_img.exr")[0]).max_abs_error == 0
    with pytest.raises(AssertionError, match="does not exist"):
        check_golden("missing", shifted, tmp_path, update=False)


def test_outputs_get_the_umasks_permissions_not_mkstemps(tmp_path):
    """Results are staged in a temporary folder and renamed into place; mkdtemp/mkstemp make
    them 0700/0600, which would hide a render from the user's group. Under umask 022 the
    folder must be 0755 and every file 0644, as a plain mkdir/open gives."""
    import os
    import stat

    out = tmp_path / "d"
    r = subprocess.run(
        [
            "sh",
            "-c",
            'umask 022 && exec "$@"',
            "sh",
            *DRLAB,
            "render",
            "builtin:face",
            "--rig",
            "front",
            "--passes",
            "mask",
            "--res",
            "16",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o755
    files = sorted(out.iterdir())
    assert files and all(stat.S_IMODE(f.stat().st_mode) == 0o644 for f in files), [
        (f.name, oct(stat.S_IMODE(f.stat().st_mode))) for f in files
    ]


def test_a_mesh_in_the_built_in_topology_gets_its_labels_and_own_pivots(tmp_path):
    """An OBJ of the built-in face model's topology (`drlab face sample`, or an edit in any
    units and pose that keeps the vertex order) renders the segments pass and the hierarchical
    rig: the model's labels, and pivots measured on the mesh's own vertices (a similarity copy
    of the mesh gets the similarity-mapped pivots); a mesh of other faces gets neither."""
    from drlab.framework.cli.render import builtin_topology
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.faces.model import compute_pivots

    fm = builtin_face()
    g = torch.Generator().manual_seed(4)
    mesh = fm.mesh(torch.randn(fm.n_shape, generator=g))
    _, piv = builtin_topology(mesh)
    own = compute_pivots(mesh.vertices, mesh.faces, mesh.labels, mesh.label_names)
    for k in own:  # in the model's frame already: the template's similarity is ~identity
        assert np.abs(piv[k] - own[k]).max() < 2e-3, k
    a = 0.4
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([12.0, -30.0, 5.0])
    moved = mesh.with_vertices(100.0 * mesh.vertices.astype(np.float64) @ R.T + t)
    moved.labels = None
    found = builtin_topology(moved)
    assert found is not None and np.array_equal(found[0].labels, mesh.labels)
    for k in piv:
        want = 100.0 * piv[k] @ R.T + t
        assert np.abs(found[1][k] - want).max() < 1e-3 * 100, k
    other = mesh.with_vertices(mesh.vertices)
    other.faces = other.faces[:, [0, 2, 1]].copy()  # same vertices, faces wound the other way
    assert builtin_topology(other) is None
    shuffled = mesh.with_vertices(mesh.vertices)
    shuffled.faces = np.roll(mesh.faces[::-1], 1, axis=1).copy()  # the model's, reordered
    assert np.array_equal(builtin_topology(shuffled)[0].labels, mesh.labels)

    write_obj(tmp_path / "face.obj", moved.vertices, moved.faces)
    r = drlab(
        *"render face.obj --rig hierarchical --passes segments,mask --res 16 --spp 1".split(),
        "--out",
        "o",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "built-in face's topology" in r.stderr
    seg, names = read_exr(tmp_path / "o" / "part_nose_segments.exr")
    nose = seg[..., list(names).index("nose")]
    mask = read_exr(tmp_path / "o" / "part_nose_mask.exr")[0][..., 0]
    assert nose.mean() > 0.1  # the nose view is centred on the mesh's own nose
    assert np.abs(seg.sum(-1) - mask).max() < 1e-4  # the labels partition the coverage
    # one stray vertex: it would set the alignment that places the pivots (the refusal blamed
    # the rig, "pivots lack ['right_eye']"); now it names the vertex
    v = moved.vertices.astype(np.float64).copy()
    v[100, 0] = 1e6
    write_obj(tmp_path / "stray.obj", v, moved.faces)
    r = drlab(*"render stray.obj --rig hierarchical --res 16 --out s".split(), cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "vertex 101" in r.stderr and "stray vertex" in r.stderr
    assert not (tmp_path / "s").exists()
