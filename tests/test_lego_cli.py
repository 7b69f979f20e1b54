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
    from drlab.runs.lego.deformation import (
        DeformConfig,
        face_model_digest,
        least_squares_init,
        make_network,
    )

    fm = builtin_face()
    dcfg = DeformConfig(
        width=32, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=32
    )
    ds = make_network(fm, dcfg)
    least_squares_init(ds, fm, n_samples=500)
    dt = make_network(fm, dcfg)
    dt.load_state_dict(ds.state_dict())
    with torch.no_grad():
        dt.base_b[-1] += torch.tensor([0.0, 0.01, 0.02])
    d = tmp_path_factory.mktemp("run")
    from dataclasses import asdict

    torch.save(
        {
            "dt": dt.state_dict(),
            "ds": ds.state_dict(),
            "net": asdict(dcfg),
            "face_model_digest": face_model_digest(fm),
            "style": "fake",
        },
        d / "dt.pt",
    )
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
