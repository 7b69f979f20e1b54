"""`drlab run neo3df quick=true`: the smoke run end to end (schema, files, the fit helps), the
external path with two views, config and input errors (exit 2, one line, nothing written)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DRLAB = ROOT / ".venv" / "bin" / "drlab"
SEGMENTS = ("skin", "eyebrows", "eyes", "nose", "upper_lip", "lower_lip")


def _drlab(*args, timeout=600):
    cmd = [str(DRLAB)] if DRLAB.exists() else [sys.executable, "-m", "drlab"]
    return subprocess.run(
        cmd + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """Two cases: a model's own face (clean) and one outside the span (edited), front + side."""
    out = tmp_path_factory.mktemp("neo3df") / "run"
    r = _drlab(
        "run",
        "neo3df",
        "quick=true",
        "target_kinds=[clean,edited]",
        "views=[front,side]",
        "--no-tensorboard",
        "--out",
        str(out),
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def test_summary_schema_and_improvement(quick_run):
    s = json.loads((quick_run / "summary.json").read_text())
    for key in (
        "cases",
        "iou_before",
        "iou_after",
        "miou_before",
        "miou_after",
        "offset_error_before",
        "offset_error_after",
        "identity_error_before",
        "identity_error_after",
        "miou_after_model",
        "miou_after_in_span",
        "miou_after_out_of_span",
        "per_kind",
        "per_family",
    ):
        assert key in s, key
    assert s["cases"] == 2 and s["views"] == ["front", "side"]
    for key in ("iou_before", "iou_after"):
        assert set(s[key]) == set(SEGMENTS)
        assert all(0.0 <= v <= 1.0 for v in s[key].values())
    per = s["per_case"]
    assert [c["kind"] for c in per] == ["clean", "edited"]
    assert math.isclose(s["miou_after"], sum(c["miou_after"] for c in per) / 2, rel_tol=1e-6)
    assert abs(s["miou_before"] - sum(s["iou_before"].values()) / 6) < 1e-6
    assert set(s["per_kind"]) == {"clean", "edited"}
    assert set(s["per_family"]) == {"own", "out_of_span"}
    assert s["miou_after_in_span"] == pytest.approx(per[0]["miou_after"])
    assert s["miou_after_out_of_span"] == pytest.approx(per[1]["miou_after"])
    # the model's own face has ground truth for identity and offsets, the edited one has not
    assert per[0]["identity_error_before"] > 0 and per[0]["offset_error_before"] > 0
    assert per[1]["identity_error_before"] is None and per[1]["offset_error_after"] is None
    assert s["identity_error_before"] == pytest.approx(per[0]["identity_error_before"])
    assert per[0]["part_z_error_before"] > 0 and per[0]["part_y_error_after"] >= 0
    assert per[1]["part_z_error_after"] is None
    assert s["part_z_error_after"] == pytest.approx(per[0]["part_z_error_after"])
    # even the smoke run moves the face toward the targets, from the mean face
    for c in per:
        assert c["miou_after"] > c["miou_before"] + 0.05, c
    # scored from a camera no fit saw too, the fitted face against the true one
    for c in per:
        assert 0.0 < c["miou_after_heldout_view"] <= 1.0, c
    assert s["miou_after_heldout_view"] == pytest.approx(
        sum(c["miou_after_heldout_view"] for c in per) / 2
    )
    assert s["miou_before_heldout_view"] < s["miou_after_heldout_view"]


def test_a_face_outside_the_models_family(tmp_path):
    """kind `warped`: a smooth 3D warp of a model face, no ground truth for the parameters,
    its own family in the summary, scored from the held-out camera as well."""
    out = tmp_path / "run"
    r = _drlab(
        "run",
        "neo3df",
        "quick=true",
        "cases=1",
        "target_kinds=[warped]",
        "--no-tensorboard",
        "--out",
        str(out),
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert set(s["per_family"]) == {"out_of_family"}
    assert s["miou_after_out_of_family"] == pytest.approx(s["miou_after"])
    (c,) = s["per_case"]
    assert c["kind"] == "warped" and c["identity_error_before"] is None
    assert c["miou_after"] > c["miou_before"] + 0.05
    assert 0.0 < c["miou_after_heldout_view"] <= 1.0
    res = json.loads((out / "images" / "case00" / "result.json").read_text())
    assert len(res["edit"]["bumps"]) == 5 and res["target_miou_vs_unedited"] < 1.0
    # the written 3D answers re-score from the held-out camera as the run did (other seeds)
    import torch

    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import load_mesh
    from drlab.losses.silhouette import hard_iou
    from drlab.runs.neo3df.experiment import Neo3dfConfig, heldout_camera, mean_seen
    from drlab.scenes.face_segments import FaceSegments

    fm, cfg = builtin_face(), Neo3dfConfig()
    fitted = load_mesh(out / "images" / "case00" / "fitted.obj")
    truth = load_mesh(out / "images" / "case00" / "truth.obj")
    assert fitted.vertices.shape == truth.vertices.shape == tuple(fm.template.shape)
    assert (fitted.faces == fm.faces.numpy()).all()
    cam = heldout_camera(cfg)
    scene = FaceSegments(fm, cam, spp=16, sppp=1)
    with torch.no_grad():
        p, g = (scene.render(torch.from_numpy(m.vertices), seed=5) for m in (fitted, truth))
    assert mean_seen(hard_iou(p, g)) == pytest.approx(c["miou_after_heldout_view"], abs=0.02)


def test_per_case_files(quick_run):
    from drlab.scenes.face_segments import load_target

    for c in range(2):
        d = quick_run / "images" / f"case{c:02d}"
        umis = sorted(p.name for p in d.glob("*umi*.png"))
        assert umis == [
            "umi_after.png",
            "umi_after_side.png",
            "umi_before.png",
            "umi_before_side.png",
        ]
        for stem in ("render_before", "render_after", "render_gt", "render_target"):
            for suffix in ("", "_side"):
                for ext in (".png", ".exr"):
                    assert (d / f"{stem}{suffix}{ext}").is_file(), stem + suffix + ext
        assert (d / "after_segments.exr").is_file() and (d / "result.json").is_file()
        # the targets are written in the external-target format and load back
        for suffix in ("", "_side"):
            t = load_target(
                d / f"target_labels{suffix}.png", d / f"camera{suffix}.json", label_names=SEGMENTS
            )
            assert t.masks.shape == (6, t.camera.height, t.camera.width)
            assert float(t.masks.sum()) > 0
        r = json.loads((d / "result.json").read_text())
        assert set(r["miou_after_views"]) == {"front", "side"}
    assert not list(quick_run.rglob(".*.tmp*"))  # no torn atomic writes left behind
    s = json.loads((quick_run / "summary.json").read_text())
    recs = [
        json.loads(line)
        for line in (quick_run / "metrics.jsonl").read_text().splitlines()
        if line.strip()
    ]
    assert len(recs) == 2 * s["steps_per_case"]
    # stages 1-2 log the soft IoU, stages 3-4 their own joint_losses (fuzzy IoU by default)
    data = [r.get("loss/soft_iou", r.get("loss/fuzzy_iou")) for r in recs]
    assert all(v is not None and math.isfinite(v) for v in data)
    assert any("loss/soft_iou" in r for r in recs) and any("loss/fuzzy_iou" in r for r in recs)
    assert sum("eval/miou_after" in r for r in recs) == 2
    edit = json.loads((quick_run / "images" / "case01" / "result.json").read_text())["edit"]
    assert edit["brow_dy_left"] == pytest.approx(-edit["brow_dy_right"])


def _external_run(out, views) -> dict:
    """summary.json of a quick run on external targets: views = [(label PNG, camera JSON)]."""
    r = _drlab(
        "run",
        "neo3df",
        "quick=true",
        "target_png=" + ",".join(str(p) for p, _ in views),
        "target_camera=" + ",".join(str(c) for _, c in views),
        "--no-tensorboard",
        "--out",
        str(out),
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


def test_external_target_with_two_views(quick_run, tmp_path):
    """The external path: two label maps + cameras, from the mean face (identity unknown)."""
    d = quick_run / "images" / "case00"
    front = (d / "target_labels.png", d / "camera.json")
    side = (d / "target_labels_side.png", d / "camera_side.json")
    s = _external_run(tmp_path / "ext", [front, side])
    assert s["cases"] == 1 and s["views"] == ["front", "side"] and s["target_kinds"] == ["external"]
    assert s["identity_error_before"] is None
    assert s["miou_after"] > s["miou_before"] + 0.05
    sizes = [json.loads(c.read_text())["views"][0] for _, c in (front, side)]
    assert s["view_sizes"] == {"front": [sizes[0]["width"], sizes[0]["height"]],
                               "side": [sizes[1]["width"], sizes[1]["height"]]}  # fmt: skip
    # the views in the other order: the same fit and the same IoU (the evaluation's seed
    # followed the view's place in the list: mIoU 0.862 against 0.909 for one fit)
    w = _external_run(tmp_path / "swapped", [side, front])
    assert w["miou_after"] == s["miou_after"] and w["miou_before"] == s["miou_before"]


def _skin_iou_against(run_dir: Path, clean_png: Path) -> float:
    """Skin IoU of a run's final render (after_segments.exr) against a clean label PNG."""
    import numpy as np
    import torch
    from PIL import Image

    from drlab.framework.imaging.files import read_exr
    from drlab.losses.silhouette import hard_iou

    a, ch = read_exr(run_dir / "images" / "case00" / "after_segments.exr")
    pred = torch.from_numpy(np.ascontiguousarray(a[..., list(ch).index("skin")]))[None].float()
    lab = np.asarray(Image.open(clean_png)).astype(np.int64)
    return float(hard_iou(pred, torch.from_numpy(lab == 1)[None].float())[0])


def test_hair_over_the_forehead_is_left_out_not_background(quick_run, tmp_path):
    """A parser's "hair" class over the forehead (the camera JSON names it; the face model has
    no such segment) counted as background, so the fit shrank the face away from it. Left out
    (the default), the fit's skin against the unoccluded face is better than as background;
    the run's target_labels.png keeps the left-out pixels (255, ignore_values)."""
    import numpy as np
    from PIL import Image

    d = quick_run / "images" / "case00"  # a clean case: its target is the face itself
    lab = np.asarray(Image.open(d / "target_labels.png")).astype(np.uint8)
    ys, xs = np.nonzero(lab)
    cut = int(ys.min() + 0.28 * (ys.max() - ys.min()))
    hair = lab.copy()
    top = np.zeros(lab.shape, bool)
    top[:cut, max(0, xs.min() - 4) : xs.max() + 4] = True
    hair[top] = 7
    Image.fromarray(hair).save(tmp_path / "hair.png")
    doc = json.loads((d / "camera.json").read_text())
    doc["label_names"] = list(SEGMENTS) + ["hair"]
    (tmp_path / "hair.json").write_text(json.dumps(doc))
    iou = {}
    for mode in ("ignore", "background"):
        r = _drlab(
            "run", "neo3df", "joint_steps=40", "local_steps=0", "eval_spp=4",
            f"target_png={tmp_path / 'hair.png'}",
            f"target_camera={tmp_path / 'hair.json'}", f"extra_labels={mode}",
            "--no-tensorboard", "--out", str(tmp_path / mode),
        )  # fmt: skip
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert r.stderr.count("'hair' (value 7") == 1  # one warning, not one per reading
        iou[mode] = _skin_iou_against(tmp_path / mode, d / "target_labels.png")
    assert iou["ignore"] > iou["background"] + 0.03, iou
    saved = tmp_path / "ignore" / "images" / "case00"
    assert json.loads((saved / "camera.json").read_text())["ignore_values"] == [255]
    assert (np.asarray(Image.open(saved / "target_labels.png")) == 255).sum() == top.sum()


@pytest.mark.parametrize(
    "args, message",
    [
        (["lr=-1"], "lr=-1.0: must be > 0"),
        (["views=[front,top]"], "views=[front,top]: distinct names from front, side"),
        (["target_kinds=[clean,bogus]"], "target_kinds=[clean,bogus]"),
        (["expression=[jaw_open,wink]"], "unknown ['wink']"),
        (["coarse_res=500"], "coarse_res=500: must be 0 or between 8 and res"),
        (["blur_joint=[1.0]"], "blur_joint=[1.0]: must be [start, end]"),
        (["prior_joint=[1.0,0.0]"], "prior_joint=[1.0,0.0]: must be [start, end] with factors > 0"),
        (["losses.soft_iou=0"], "losses: no data term"),
        (["joint_losses.nope=1"], "joint_losses.nope=1.0: unknown loss 'nope'"),
        (["target_png=a.png"], "target_camera=: give both"),
        (["target_png=/no/a.png", "target_camera=/no/a.json"], "target_png=/no/a.png: label PNG"),
    ],
)
def test_config_values_are_checked_when_the_config_is_built(args, message):
    from drlab.framework.errors import ConfigError
    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment

    with pytest.raises(ConfigError) as exc:
        load_experiment_config(get_experiment("neo3df"), args)
    assert message in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["target_png=/nonexistent/labels.png", "target_camera=/nonexistent/camera.json"],
            "target_png=/nonexistent/labels.png: label PNG not found",
        ),
        (["losses.nope=1"], "losses.nope"),
    ],
)
def test_bad_input_is_a_one_line_cli_error_before_anything_is_written(tmp_path, args, message):
    out = tmp_path / "bad"
    r = _drlab("run", "neo3df", "quick=true", "--no-tensorboard", *args, "--out", str(out))
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and message in err[0], r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert not out.exists()


def test_help_documents_every_field():
    from dataclasses import fields

    from drlab.framework.lab.config import field_docs
    from drlab.framework.lab.registry import get_experiment
    from drlab.framework.lab.runner import describe
    from drlab.runs.neo3df.experiment import Neo3dfConfig

    docs = field_docs(Neo3dfConfig)
    missing = [f.name for f in fields(Neo3dfConfig) if not docs.get(f.name)]
    assert not missing, missing
    text = describe(get_experiment("neo3df"))
    assert "identity_steps" in text and "multi-start" in text


def test_part_placement_error_is_the_rms_of_the_parts_mean_shift():
    """Moving one part's vertices by (dx, dy, dz) and the other vertices anyhow: the placement
    error is (|dy|, |dz|) / sqrt(n_parts) (only the parts' mean displacement counts)."""
    import torch

    from drlab.runs.neo3df.experiment import part_placement_error

    g = torch.Generator().manual_seed(0)
    V = torch.randn(50, 3, generator=g, dtype=torch.float64)
    masks = [torch.arange(50) < 10, (torch.arange(50) >= 10) & (torch.arange(50) < 25)]
    W = V.clone()
    W[masks[0]] += torch.tensor([0.3, -0.02, 0.05], dtype=torch.float64)
    W[30:] += 1.0  # not a part
    y, z = part_placement_error(W, V, masks)
    assert y == pytest.approx(0.02 / math.sqrt(2)) and z == pytest.approx(0.05 / math.sqrt(2))
    assert part_placement_error(V, V, masks) == (0.0, 0.0)


def test_resume_with_other_steps_per_case_is_refused_and_keeps_the_run(quick_run, tmp_path):
    """Each case is a fit of its own: a resume whose overrides change the steps per case cannot
    extend the finished fits. It had refitted from the step where the old cases ended and
    appended the new fit to the old results (one target counted twice, two configs averaged in
    one summary, exit 0)."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns(".lock"))
    kept = {n: (run / n).read_bytes() for n in ("summary.json", "config.yaml", "metrics.jsonl")}
    r = _drlab("run", "neo3df", "--resume", str(run), "quick=false", "--no-tensorboard")
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "fits each case in" in lines[0], r.stderr
    assert {n: (run / n).read_bytes() for n in kept} == kept
