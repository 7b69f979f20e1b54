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
from drlab.framework.testing import check_golden, compare_images

DRLAB = [sys.executable, "-m", "drlab"]


def drlab(*args, cwd=None):
    return subprocess.run(
        [*DRLAB, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300
    )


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
    # segments partition the coverage
    seg, _ = read_exr(out / front["files"]["segments"], names)
    mask, _ = read_exr(out / front["files"]["mask"])
    assert np.allclose(seg.sum(-1), mask[..., 0], atol=1e-5)
    assert (seg[..., names.index("nose")] > 0.5).any()


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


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
    ],
)
def test_render_bad_input_exit_2_one_line_nothing_written(tmp_path, case):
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
    r = drlab("render", mesh, "--out", out, "--res", "8", *extra)
    assert r.returncode == 2, (case, r.stdout, r.stderr)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    if case not in ("bad_pass", "bad_rig", "bad_res"):
        assert mesh.name in lines[0], lines[0]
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
