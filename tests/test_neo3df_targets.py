"""NEO-3DF on a user's own label maps (`runs.neo3df.targets`, the fit's pose): files and cameras
refused with one line before anything is written, a drlab render manifest of a head in other
units mapped onto the face model, the face model required in view, and a similarity pose fitted
so a turned / shifted head is matched. No Mitsuba render: seconds."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from drlab.framework.errors import DrlabInputError
from drlab.framework.faces.builtin import builtin_face
from drlab.runs.neo3df import targets as T
from drlab.scenes.face_segments import default_camera

ROOT = Path(__file__).resolve().parent.parent
RES = 32

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fm():
    return builtin_face()


def _label_map(fm, cam) -> np.ndarray:
    """(H, W) uint8 label map: skin over the mean face's projected box, a 2x2 square of every
    other label inside it (every label present)."""
    x0, y0, x1, y1 = (int(round(v)) for v in T.projected_box(cam, fm.template.double().numpy()))
    lab = np.zeros((cam.height, cam.width), np.uint8)
    lab[y0:y1, x0:x1] = 1
    cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
    for k in range(2, 7):
        lab[cy - 6 + 2 * k : cy - 4 + 2 * k, cx - 1 : cx + 1] = k
    return lab


def _write(tmp_path, fm, view: dict = None, doc: dict = None, lab=None, name="t"):
    """(png, json) paths of a target: `view` overrides the default camera's entries, `doc`
    extra manifest keys."""
    cam = default_camera(RES)
    png = tmp_path / f"{name}.png"
    Image.fromarray(_label_map(fm, cam) if lab is None else lab, "L").save(png)
    v = {**cam.as_dict(), **(view or {})}
    cj = tmp_path / f"{name}.json"
    cj.write_text(json.dumps({"label_names": list(fm.label_names), "views": [v], **(doc or {})}))
    return str(png), str(cj)


def test_a_good_target_loads_in_the_model_frame(tmp_path, fm):
    png, cj = _write(tmp_path, fm)
    (t,) = T.load_external(png, cj, fm)
    assert t.masks.shape == (6, RES, RES)
    np.testing.assert_allclose(t.camera.to_world, default_camera(RES).to_world)


def _rot(tw, fn):
    m = np.array(tw, dtype=np.float64)
    m[:3, :3] = fn(m[:3, :3])
    return m.tolist()


@pytest.mark.parametrize(
    "view, message",
    [
        ({"width": 8, "height": 8}, "8x8 px: each side must be 16..4096"),
        ({"width": 32.7}, "camera width=32.7: must be an integer"),
        ({"height": True}, "camera height=True: must be an integer"),
        ("scaled", "rotation is not orthonormal"),
        ("mirror", "rotation is a mirror (determinant -1)"),
        ("away", "the face model is not in view of camera"),
        ("far", "the size of the target's face pixels"),
    ],
)
def test_unusable_cameras_are_refused_naming_the_file(tmp_path, fm, view, message):
    """Each of these was accepted before: a 1x1 target crashed the process (SIGFPE), a scaled
    or mirrored rotation and a camera that does not see the face fitted nothing, silently."""
    tw = default_camera(RES).to_world
    if view == "scaled":
        view = {"to_world": _rot(tw, lambda r: 2 * r)}
    elif view == "mirror":
        view = {"to_world": _rot(tw, lambda r: r @ np.diag([-1.0, 1, 1]))}
    elif view == "away":
        view = {"to_world": _rot(tw, lambda r: r @ np.diag([-1.0, 1, -1]))}
    elif view == "far":  # a camera of a head in mm, in a bare view (no normalization)
        m = np.array(tw)
        m[:3, 3] *= 100
        view = {"to_world": m.tolist()}
    h, w = (int(view.get(k, RES)) for k in ("height", "width"))
    lab = np.ones((h, w), np.uint8) if "width" in view or "height" in view else None
    png, cj = _write(tmp_path, fm, view, lab=lab)
    with pytest.raises(DrlabInputError) as exc:
        T.load_external(png, cj, fm)
    assert message in str(exc.value) and "\n" not in str(exc.value), exc.value
    assert str(exc.value).startswith(png) or str(exc.value).startswith(cj)


def test_a_jpeg_named_png_is_refused_as_such(tmp_path, fm):
    png, cj = _write(tmp_path, fm)
    Image.open(png).save(png, format="JPEG")
    with pytest.raises(DrlabInputError, match="is a JPEG file, not a PNG"):
        T.load_external(png, cj, fm)


def test_a_manifest_in_other_units_is_mapped_onto_the_model(tmp_path, fm):
    """A head in mm, moved: `drlab render` records its normalization and cameras in mm; the
    cameras are mapped so the model's normalised frame is the head's (same image of the face)."""
    norm = T.model_normalization(fm)
    s_u, c_u = float(norm.scale) / 100.0, np.array([12.0, -30.0, 5.0])
    cam = default_camera(RES)
    m = np.array(cam.to_world)
    # the same camera relative to the head: model point p <-> head point c_u + 100 (p - c_m)
    m[:3, 3] = c_u + 100.0 * (m[:3, 3] - np.asarray(norm.center))
    doc = {"normalization": {"center": c_u.tolist(), "scale": s_u}}
    png, cj = _write(tmp_path, fm, {"to_world": m.tolist()}, doc)
    with pytest.warns(UserWarning, match="cameras mapped from the mesh's frame"):
        (t,) = T.load_external(png, cj, fm)
    np.testing.assert_allclose(t.camera.to_world, cam.to_world, atol=1e-9)
    with pytest.raises(DrlabInputError, match="size of the target"):  # unmapped: refused
        m2 = {"to_world": m.tolist()}
        T.load_external(*_write(tmp_path, fm, m2, name="bare"), fm)


def test_an_absent_segment_is_named_in_a_warning(tmp_path, fm):
    cam = default_camera(RES)
    lab = _label_map(fm, cam)
    lab[lab == 2] = 1  # no eyebrows
    png, cj = _write(tmp_path, fm, lab=lab)
    with pytest.warns(UserWarning, match="no pixel of eyebrows in any view"):
        T.load_external(png, cj, fm)


def test_views_with_targets_is_a_config_error(tmp_path, fm):
    from drlab.framework.errors import ConfigError
    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment

    png, cj = _write(tmp_path, fm)
    with pytest.raises(ConfigError, match="views=\\[front,side\\]: with target_png"):
        load_experiment_config(
            get_experiment("neo3df"),
            [f"target_png={png}", f"target_camera={cj}", "views=[front,side]"],
        )


def test_cli_refuses_a_camera_that_does_not_see_the_face(tmp_path, fm):
    tw = _rot(default_camera(RES).to_world, lambda r: r @ np.diag([-1.0, 1, -1]))
    png, cj = _write(tmp_path, fm, {"to_world": tw})
    out = tmp_path / "run"
    drlab = ROOT / ".venv" / "bin" / "drlab"
    cmd = [str(drlab)] if drlab.exists() else [sys.executable, "-m", "drlab"]
    r = subprocess.run(
        cmd
        + ["run", "neo3df", "quick=true", f"target_png={png}", f"target_camera={cj}"]
        + ["--no-tensorboard", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "not in view" in err[0] and png in err[0], r.stderr
    assert not out.exists()


# ------------------------------------------------------------------------------- the pose
def test_apply_pose_is_a_similarity():
    from drlab.runs.neo3df.fit import apply_pose

    V = torch.tensor([[1.0, 0, 0], [0, 2.0, 0]], dtype=torch.float64)
    pose = torch.tensor([0, 0, math.pi / 2, 0.5, 0, 0, math.log(2.0)], dtype=torch.float64)
    out = apply_pose(V, pose)
    np.testing.assert_allclose(out.numpy(), [[0.5, 2.0, 0], [-3.5, 0, 0]], atol=1e-12)
    assert torch.equal(apply_pose(V, torch.zeros(7, dtype=torch.float64)), V)


def test_a_pose_stage_recovers_a_turned_and_shifted_face(fm):
    """Target: the mean face turned 0.12 rad in the image plane and shifted 0.04 sideways (a
    user's head is seldom where the model sits); the identity alone cannot match it, the pose
    stage recovers both (its gradient at pose 0 is finite)."""
    from test_neo3df_fit import SplatScene

    from drlab.losses.silhouette import soft_iou_loss
    from drlab.runs.neo3df.fit import FitSettings, JointFit, Stage, View, apply_pose
    from drlab.runs.neo3df.part_blend import PartBlend

    scene = SplatScene(fm)
    gt = torch.tensor([0, 0, 0.12, 0.04, 0, 0, 0], dtype=torch.float32)
    with torch.no_grad():
        tgt = scene.render(apply_pose(fm.template, gt))
    blend = PartBlend(fm)
    losses = {"soft_iou": (soft_iou_loss, 1.0)}

    def fit(groups):
        stages = [Stage("s", 40, groups, False, 1.5, 0.5)]
        f = JointFit(fm, blend, [View("f", scene, tgt)], stages, FitSettings(lr=0.1), losses)
        for s in range(f.n_steps):
            rec = f.step(s, seed=s)
        return f, rec["loss/soft_iou"]

    f, loss_pose = fit(("pose",))
    _, loss_id = fit(("identity",))
    p = f.pose()
    assert abs(float(p[2]) - 0.12) < 0.03, p  # the in-plane turn
    seen = torch.cat(scene.idx)  # what the view sees: image-plane (x, y) of those vertices
    want = apply_pose(fm.template, gt)[seen, :2]
    err = (f.vertices()[seen, :2] - want).pow(2).sum(1).mean().sqrt()
    err0 = (fm.template[seen, :2] - want).pow(2).sum(1).mean().sqrt()
    assert float(err) < 0.15 * float(err0), (float(err), float(err0))
    assert loss_pose < 0.95 * loss_id, (loss_pose, loss_id)  # identity alone cannot turn it


def test_a_head_turned_35_degrees_starts_from_the_nearest_turn(fm):
    """The pose starts at the candidate turn whose render matches best (probe 48: a head turned
    30 degrees, fitted from no turn, ended turned the other way, mIoU 0.30; with the starts,
    the CLI's fit reaches 0.925, and -45 degrees 0.904)."""
    import math

    from test_neo3df_fit import SplatScene

    from drlab.losses.silhouette import soft_iou_loss
    from drlab.runs.neo3df.fit import FitSettings, JointFit, Stage, View, apply_pose
    from drlab.runs.neo3df.part_blend import PartBlend

    scene = SplatScene(fm)
    turn = math.radians(35)
    with torch.no_grad():
        tgt = scene.render(apply_pose(fm.template, torch.tensor([0, turn, 0, 0, 0, 0, 0.0])))
    stages = [Stage("s", 40, ("pose",), False, 1.5, 0.5)]
    losses = {"soft_iou": (soft_iou_loss, 1.0)}
    f = JointFit(fm, PartBlend(fm), [View("f", scene, tgt)], stages, FitSettings(lr=0.1), losses)
    starts = [math.radians(t) for t in (0, -15, 15, -30, 30, -45, 45)]
    assert f.choose_start_pose(starts, seed=1) == pytest.approx(math.radians(30))
    for s in range(f.n_steps):
        f.step(s, seed=s)
    assert float(f.pose()[1]) == pytest.approx(turn, abs=0.08)


def test_quick_with_targets_does_not_claim_to_cap_res_or_cases(tmp_path, fm):
    """The target's camera sets the resolution and there is one case: quick=true said
    `res=300 -> 96` and `cases=4 -> 1` although the run used the camera's 32 px anyway."""
    import warnings

    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment
    from drlab.framework.lab.runner import warn_quick_caps
    from drlab.runs.neo3df.experiment import _effective

    png, cj = _write(tmp_path, fm)
    ovr = ["quick=true", f"target_png={png}", f"target_camera={cj}", "res=300", "cases=4"]
    cfg = load_experiment_config(get_experiment("neo3df"), ovr)[0]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        warn_quick_caps(_effective, cfg, ovr)
    said = " ".join(str(x.message) for x in w)
    assert "res=" not in said and "cases=" not in said, said


def test_one_png_takes_the_manifest_view_named_as_it(tmp_path, fm):
    """A 3-view manifest with one label PNG: the view named as the PNG's stem is its camera.
    Before, the run was refused with "pick one with view=NAME", a key that does not exist."""
    from drlab.scenes.face_segments import load_target

    cam = default_camera(RES)
    views = []
    for k, name in enumerate(["orbit00", "orbit01", "orbit02"]):
        v = cam.as_dict()
        v["name"], v["fov_deg"] = name, 30.0 + k  # told apart by their fov
        views.append(v)
    cj = tmp_path / "manifest.json"
    cj.write_text(json.dumps({"label_names": list(fm.label_names), "views": views}))
    png = tmp_path / "orbit01.png"
    Image.fromarray(_label_map(fm, cam), "L").save(png)
    assert load_target(png, cj).camera.fov_deg == 31.0
    other = tmp_path / "mine.png"
    Image.fromarray(_label_map(fm, cam), "L").save(other)
    with pytest.raises(DrlabInputError, match="name the PNG after its view") as e:
        load_target(other, cj)
    assert "view=" not in str(e.value)


def test_several_pngs_take_the_manifest_views_they_are_named_after(tmp_path, fm):
    """Two PNGs with a 2-view manifest, given in the other order: each takes the view of its
    name (they had gone by position: orbit01.png fitted through orbit00's camera, mIoU 0.48
    against 0.78). Names that do not pick distinct views keep the manifest's order."""
    from drlab.scenes.face_segments import load_targets

    cam = default_camera(RES)
    views = []
    for k, name in enumerate(["orbit00", "orbit01"]):
        v = cam.as_dict()
        v["name"], v["fov_deg"] = name, 30.0 + k
        views.append(v)
    cj = tmp_path / "manifest.json"
    cj.write_text(json.dumps({"label_names": list(fm.label_names), "views": views}))
    for stem in ("orbit00", "orbit01", "a", "b"):
        Image.fromarray(_label_map(fm, cam), "L").save(tmp_path / f"{stem}.png")
    named = load_targets([tmp_path / "orbit01.png", tmp_path / "orbit00.png"], cj)
    assert [t.camera.name for t in named] == ["orbit01", "orbit00"]
    assert [t.camera.fov_deg for t in named] == [31.0, 30.0]
    plain = load_targets([tmp_path / "b.png", tmp_path / "a.png"], cj)
    assert [t.camera.name for t in plain] == ["orbit00", "orbit01"]


def test_keys_a_label_map_run_does_not_use_warn_and_do_not_fail(tmp_path, fm):
    """With target_png, res / cases / target_kinds were ignored without a word, and res=64 was
    refused over coarse_res=112, a key the user had not set."""
    import warnings

    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment

    png, cj = _write(tmp_path, fm)
    ovr = [f"target_png={png}", f"target_camera={cj}", "res=64", "cases=5"]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        load_experiment_config(get_experiment("neo3df"), ovr)
    said = " ".join(str(x.message) for x in w)
    assert "res, cases are not used" in said, said


@pytest.mark.parametrize("value", [1.7, True, "1"])
def test_label_values_must_be_integers(tmp_path, fm, value):
    """1.7 and true were read as 1 (int() truncates); a camera width of 128.0 was refused."""
    names = list(fm.label_names)
    lv = {n: i + 1 for i, n in enumerate(names)}
    lv[names[0]] = value
    png, cj = _write(tmp_path, fm, doc={"label_values": lv})
    with pytest.raises(DrlabInputError, match="'label_values' must map names to integers"):
        T.load_external(png, cj, fm)


def test_a_class_table_with_background_0_is_taken(tmp_path, fm):
    """A parser's class table names its background 0; it had been refused ("label values must
    be >= 1"). Another class at 0 still is."""
    from drlab.scenes.face_segments import load_target

    values = {n: i + 1 for i, n in enumerate(fm.label_names)}
    png, cj = _write(tmp_path, fm, doc={"label_values": {"background": 0, **values}})
    assert load_target(png, cj).label_map.max() == len(fm.label_names)
    png, cj = _write(tmp_path, fm, doc={"label_values": {**values, "skin": 0}}, name="u")
    with pytest.raises(DrlabInputError, match="label value of 'skin' must be >= 1"):
        load_target(png, cj)
