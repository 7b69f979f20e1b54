"""`drlab face sample` and `drlab lego apply`: outputs in the face model's topology, the style
D_T adds on top of D_S, and one-line exit-2 refusals that write nothing."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lego_fakes import fake_lego_run

from drlab.framework.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def _drlab(*args, cwd=ROOT):
    drlab = ROOT / ".venv" / "bin" / "drlab"
    cmd = [str(drlab)] if drlab.exists() else [sys.executable, "-m", "drlab"]
    env = dict(os.environ, DRLAB_TENSORBOARD="0")
    return subprocess.run(cmd + list(args), cwd=cwd, env=env, capture_output=True, text=True)


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    """A run directory whose D_T adds a constant offset to D_S (so the expected output is
    known exactly): D_T's last SIREN bias is D_S's + OFFSET."""
    from drlab.framework.faces.builtin import builtin_face

    fm = builtin_face()
    d = fake_lego_run(tmp_path_factory.mktemp("run"), fm, [0.0, 0.01, 0.02])
    return d, fm


def test_face_sample_writes_the_model_topology(tmp_path, capsys):
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import load_mesh

    out = tmp_path / "faces"
    assert (
        main(["face", "sample", "--n", "2", "--seed", "4", "--expressions", "1", "--out", str(out)])
        == 0
    )
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "codes.json",
        "face_000.obj",
        "face_000_expr_00.obj",
        "face_001.obj",
        "face_001_expr_00.obj",
    ]
    fm = builtin_face()
    codes = json.loads((out / "codes.json").read_text())
    m = load_mesh(out / "face_001.obj")
    assert np.array_equal(m.faces, fm.faces.numpy())
    want = fm.vertices(torch.tensor(codes["identities"][1])).numpy()
    assert np.abs(m.vertices - want).max() < 1e-5
    # the same seed gives the same faces
    again = tmp_path / "again"
    assert (
        main(
            ["face", "sample", "--n", "2", "--seed", "4", "--expressions", "1", "--out", str(again)]
        )
        == 0
    )
    assert (again / "face_001_expr_00.obj").read_text() == (
        out / "face_001_expr_00.obj"
    ).read_text()


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--n", "0"], "--n 0"),
        (["--n", "2", "--expressions", "-1"], "--expressions"),
        (["--n", "x"], "invalid int"),
    ],
)
def test_face_sample_bad_input(tmp_path, capsys, args, msg):
    out = tmp_path / "o"
    assert main(["face", "sample", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drlab face:") and msg in err[0]
    assert not out.exists()


def test_lego_apply_adds_dt_minus_ds_to_the_input(fake_run, tmp_path, capsys):
    from drlab.framework.geometry.mesh import load_mesh

    run_dir, fm = fake_run
    src = tmp_path / "in"
    assert main(["face", "sample", "--n", "2", "--seed", "1", "--out", str(src)]) == 0
    out = tmp_path / "out"
    rc = main(
        [
            "lego",
            "apply",
            str(run_dir),
            str(src / "face_000.obj"),
            str(src / "face_001.obj"),
            "--out",
            str(out),
            "--fit-steps",
            "2",
        ]
    )
    assert rc == 0
    for stem in ("face_000", "face_001"):
        a, b = load_mesh(src / f"{stem}.obj"), load_mesh(out / f"{stem}.obj")
        assert b.vertices.shape == a.vertices.shape and np.array_equal(a.faces, b.faces)
        assert np.abs(b.vertices - a.vertices - np.array([0.0, 0.01, 0.02])).max() < 1e-5
    rep = json.loads((out / "apply.json").read_text())
    assert [m["output"] for m in rep["meshes"]] == ["face_000.obj", "face_001.obj"]


def test_lego_apply_brings_a_mesh_in_other_units_and_pose_into_the_models_frame(
    fake_run, tmp_path, capsys
):
    """A sample of the face model exported in millimetres-like units, turned and moved, gets
    the style the model-frame mesh gets, mapped back: the fake D_T's constant offset comes
    back rotated and scaled by the inverse of the mesh's similarity (to 2 % of its size; the
    model's own shape codes can take up part of a scale, so the fitted scale is not exact)."""
    from scipy.spatial.transform import Rotation

    from drlab.framework.geometry.mesh import Mesh, load_mesh, save_mesh

    run_dir, fm = fake_run
    src = tmp_path / "in"
    assert main(["face", "sample", "--n", "1", "--seed", "2", "--out", str(src)]) == 0
    a = load_mesh(src / "face_000.obj")
    R = Rotation.from_euler("xyz", [80.0, -20.0, 35.0], degrees=True).as_matrix()
    s, t = 40.0, np.array([120.0, -35.0, 9.0])
    save_mesh(tmp_path / "moved.obj", Mesh(s * a.vertices @ R.T + t, a.faces, name="moved"))
    out = tmp_path / "out"
    args = ["lego", "apply", str(run_dir), str(src / "face_000.obj"), str(tmp_path / "moved.obj")]
    assert main(args + ["--out", str(out), "--fit-steps", "2"]) == 0
    offset = np.array([0.0, 0.01, 0.02])
    b = load_mesh(out / "moved.obj")
    added = b.vertices - s * a.vertices @ R.T - t
    expected = s * offset @ R.T
    assert np.abs(added - expected).max() < 0.02 * np.linalg.norm(expected)
    rep = {m["output"]: m for m in json.loads((out / "apply.json").read_text())["meshes"]}
    assert rep["face_000.obj"]["alignment"] is None  # in the frame: used as it is
    assert abs(rep["moved.obj"]["alignment"]["scale"] * s - 1) < 0.02
    # the added displacement in the file's units: x40 for the moved copy (it was model units)
    for name, k in (("face_000.obj", 1.0), ("moved.obj", s)):
        m = rep[name]
        assert m["mean_added_in_file_units"] == pytest.approx(np.linalg.norm(offset) * k, rel=0.02)
        assert m["mean_added_displacement"] == pytest.approx(np.linalg.norm(offset), rel=0.02)
    # fitted in the model's frame, the moved copy fits no worse than the original
    assert rep["moved.obj"]["fit_error"] <= 1.1 * rep["face_000.obj"]["fit_error"]


def test_similarity_transform_recovers_a_known_one_and_never_reflects():
    from scipy.spatial.transform import Rotation

    from drlab.framework.geometry.alignment import similarity_transform

    g = torch.Generator().manual_seed(0)
    X = torch.randn(50, 3, generator=g, dtype=torch.float64)
    R = torch.as_tensor(Rotation.from_euler("zyx", [170.0, 40.0, -65.0], degrees=True).as_matrix())
    t = torch.tensor([3.0, -1.0, 0.5], dtype=torch.float64)
    sim = similarity_transform(X, 2.5 * X @ R.T + t)
    assert sim.scale == pytest.approx(2.5, rel=1e-10)
    assert torch.allclose(sim.rotation, R, atol=1e-10) and torch.allclose(sim.translation, t)
    assert torch.allclose(sim.apply_inverse_to_vectors(sim.apply(X) - t), X, atol=1e-10)
    mirrored = X * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    fit = similarity_transform(X, mirrored)
    assert torch.linalg.det(fit.rotation) == pytest.approx(1.0)
    # the best PROPER similarity of a mirror image: for its rotation the least-squares scale is
    # <Yc, R Xc> / |Xc|^2, and turning R a little (t re-fitted) only raises the residual
    Xc, Yc = X - X.mean(0), mirrored - mirrored.mean(0)
    R = fit.rotation
    assert fit.scale == pytest.approx(float((Yc * (Xc @ R.T)).sum() / (Xc**2).sum()), rel=1e-9)
    assert fit.scale < 0.9  # a mirror image is no rotated copy: the fit shrinks it

    def residual(s, R):
        return float(((s * Xc @ R.T - Yc) ** 2).sum())

    best = residual(fit.scale, R)
    for k in range(6):
        dR = torch.as_tensor(Rotation.from_rotvec(1e-3 * torch.randn(3, generator=g)).as_matrix())
        assert residual(fit.scale, dR @ R) > best, k
    assert residual(1.01 * fit.scale, R) > best and residual(0.99 * fit.scale, R) > best


def test_lego_apply_refuses_bad_input_writing_nothing(fake_run, tmp_path, capsys):
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import save_mesh

    run_dir, fm = fake_run
    good = tmp_path / "good.obj"
    save_mesh(good, fm.mesh())
    foreign = tmp_path / "foreign.obj"
    save_mesh(foreign, builtin_face(10).mesh())
    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\nv 1 0\nf 1 2 3\n")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "x.txt").write_text("x")
    cases = [
        ([str(tmp_path / "missing_run"), str(good)], "no such run directory"),
        ([str(tmp_path), str(good)], "no dt.pt"),
        ([str(run_dir), str(foreign)], "topology"),
        ([str(run_dir), str(broken)], "broken.obj"),
        ([str(run_dir), str(good), str(good)], "both write"),
        ([str(run_dir), str(tmp_path / "nope.obj")], "nope.obj"),
    ]
    for i, (args, msg) in enumerate(cases):
        out = tmp_path / f"out{i}"
        rc = main(["lego", "apply", *args, "--out", str(out)])
        lines = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(lines) == 1, (args, lines)
        assert lines[0].startswith("drlab lego:") and msg in lines[0], lines[0]
        assert not out.exists(), args
    # the installed command: exit code 2, one line, the occupied folder untouched
    r = _drlab("lego", "apply", str(run_dir), str(good), "--out", str(taken))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "not empty" in r.stderr
    assert sorted(p.name for p in taken.iterdir()) == ["x.txt"]


def test_prefer_reports_which_losses_point_at_the_ground_truth(tmp_path, capsys):
    """`drlab lego prefer` on no_nose at 32 px: the masked normal loss scores each identity's
    own flattened nose far below transfer's (which leaves the difference of the noses), and the
    JSON and the table agree; bad arguments exit 2 and write nothing."""
    out = tmp_path / "prefer.json"
    rc = main(["lego", "prefer", "--styles", "no_nose", "--identities", "2", "--res", "32",
               "--out", str(out)])  # fmt: skip
    assert rc == 0
    r = json.loads(out.read_text())["styles"]["no_nose"]
    assert set(r) == {"lego_across", "lego_in", "lego_style", "lego_geo"}
    assert r["lego_style"]["gt_lower"] == 1.0
    assert r["lego_style"]["gt"] < 0.5 * r["lego_style"]["transfer"]
    for k in r:  # each loss's descent from transfer's result: a cosine, and the error after it
        assert -1 <= r[k]["descent_cos"] <= 1 and r[k]["step_error"] > 0 < r[k]["transfer_error"]
        # every loss is evaluated at both meshes (GT and transfer differ for no_nose)
        assert r[k]["gt"] != r[k]["transfer"], k
    assert r["lego_style"]["descent_cos"] > 0.2  # the normal loss's gradient points towards GT
    out_text = capsys.readouterr().out
    assert "| no_nose | " in out_text and "Descent from TR" in out_text
    for args, msg in (
        (["--styles", "nope"], "unknown style nope"),
        (["--identities", "0"], "--identities 0: must be >= 1"),
        (["--support-mask", "-1"], "--support-mask -1.0: must be finite and >= 0"),
        (["--out", str(out)], "exists"),
    ):
        bad = tmp_path / "never.json"
        argv = ["lego", "prefer", "--out", str(bad), *args]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1
        assert not bad.exists()


def test_a_user_exemplar_pair_in_other_units_is_moved_into_the_frame_together(tmp_path):
    """Both meshes of an exemplar pair get the identity mesh's similarity, so the style (their
    difference) arrives in the model's frame rotated and rescaled, not distorted."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import Mesh, save_mesh
    from drlab.runs.lego.styles import ExemplarPair, get_style

    fm = builtin_face()
    beta = torch.randn(1, fm.n_shape, generator=torch.Generator().manual_seed(3))
    ident = fm.vertices(beta)[0].double()
    styl = get_style("no_nose").apply(fm, beta, None)[0].double()
    faces = fm.faces.numpy()
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    for name, v in (("i", ident), ("s", styl)):
        save_mesh(tmp_path / f"{name}.obj", Mesh((10 * v @ R.T + 3).numpy(), faces, name=name))
    pair = ExemplarPair.load(tmp_path / "i.obj", tmp_path / "s.obj", fm)
    assert pair.alignment is not None and abs(pair.alignment.scale * 10 - 1) < 0.02
    style_in, style_out = styl - ident, (pair.stylized - pair.identity).double()
    assert (style_out - style_in).norm(dim=-1).max() < 0.03 * style_in.norm(dim=-1).max()


def test_lego_apply_collapsed_unfit_and_wrong_style(fake_run, tmp_path, capsys):
    """A mesh collapsed to a point is refused before the alignment (it used to fail inside the
    similarity fit with a traceback); a mesh the codes cannot express (flattened) is stylised
    with a warning naming it; --style of another run lists the style the run has."""
    from drlab.framework.geometry.mesh import Mesh, save_mesh

    run_dir, fm = fake_run
    faces = fm.faces.numpy()
    collapsed = tmp_path / "collapsed.obj"
    save_mesh(collapsed, Mesh(np.ones((fm.n_vertices, 3)), faces))
    rc = main(["lego", "apply", str(run_dir), str(collapsed), "--out", str(tmp_path / "o1")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "collapsed.obj" in err[-1] and not (tmp_path / "o1").exists(), err
    flat = tmp_path / "flat.obj"
    v = fm.template.double().numpy().copy()
    v[:, 2] = 0.0  # the face pressed flat: no code expresses it
    save_mesh(flat, Mesh(v, faces))
    rc = main(["lego", "apply", str(run_dir), str(flat), "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 0 and "flat.obj: fit error" in err and "warning" in err, err
    assert (tmp_path / "o2" / "flat.obj").exists()
    rc = main(
        [
            "lego",
            "apply",
            str(run_dir),
            str(flat),
            "--style",
            "cat_ears",
            "--out",
            str(tmp_path / "o3"),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "styles: fake" in err, err
