"""scenes.face_segments: camera, per-segment coverage and its gradient, the ARAP part blend,
the external-target loader (label PNG + manifest camera JSON) and its errors."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from drlab.framework.errors import DrlabInputError
from drlab.framework.faces.builtin import builtin_face
from drlab.runs.neo3df.part_blend import PARTS, PartBlend, offset_names
from drlab.scenes.face_segments import (
    FaceSegments,
    border_softness_px,
    default_camera,
    extra_blur_px,
    gaussian_blur,
    label_map_to_masks,
    load_target,
    load_targets,
    masks_to_label_map,
    parser_like,
    save_target,
    segments_rgb,
)

RES = 64


@pytest.fixture(scope="module")
def fm():
    return builtin_face()


@pytest.fixture(scope="module")
def scene(fm):
    return FaceSegments(fm, default_camera(RES), spp=8, sppp=1)


@pytest.fixture(scope="module")
def blend(fm):
    return PartBlend(fm)


def test_default_camera_is_the_seeds_frontal_224_view(fm):
    cam = default_camera()
    assert (cam.width, cam.height) == (224, 224)
    m = np.asarray(cam.to_world)
    assert np.allclose(m[:3, 2], [0, 0, -1])  # looks along -z at the face
    # every part vertex projects inside the image, the nose pivot near the centre
    names = fm.label_names
    for p in PARTS:
        px = cam.project(fm.template[fm.labels == names.index(p)].numpy())
        assert (px > 0).all() and (px < 224).all(), p
    c = cam.project(fm.pivots["nose"].numpy()[None])[0]
    assert np.allclose(c, 112, atol=3)
    with pytest.raises(DrlabInputError):
        default_camera(res=2)


def test_segments_cover_the_projected_parts(fm, scene):
    seg = scene.render(fm.template).detach()
    assert seg.shape == (6, RES, RES)
    total = seg.sum(0)
    assert float(total.max()) <= 1.0 + 1e-4  # occlusion-correct: labels never overlap
    cam = scene.camera
    for k, name in enumerate(fm.label_names):
        area = float(seg[k].sum())
        assert area > 3, name
        if name == "skin":
            continue
        # coverage-weighted centroid vs the projected centroid of the part's vertices
        ys, xs = torch.meshgrid(torch.arange(RES) + 0.5, torch.arange(RES) + 0.5, indexing="ij")
        cx = float((seg[k] * xs).sum()) / area
        cy = float((seg[k] * ys).sum()) / area
        proj = cam.project(fm.template[fm.labels == k].numpy()).mean(0)
        assert abs(cx - proj[0]) < 1.5 and abs(cy - proj[1]) < 2.0, (name, cx, cy, proj)


def test_part_blend_handles_exact_and_zero_offset_is_rest(fm, blend):
    rest = fm.template.double()
    assert torch.allclose(
        blend.deform(rest, torch.zeros(5, 2, dtype=torch.float64)), rest, atol=1e-9
    )
    off = torch.tensor(
        [[0.02, -0.01], [0.0, 0.0], [-0.015, 0.01], [0.01, 0.0], [0.0, 0.02]], dtype=torch.float64
    )
    V = blend.deform(rest, off)
    from drlab.framework.geometry.labels import face_labels

    fl = torch.from_numpy(face_labels(fm.labels.numpy(), fm.faces.numpy()))
    names = fm.label_names
    owner = {}
    for k, p in enumerate(PARTS):  # every vertex of a part's rendered faces is a handle
        for v in torch.unique(fm.faces[fl == names.index(p)]).tolist():
            owner.setdefault(v, []).append(k)
    assert sorted(owner) == sorted(blend.moving_idx.tolist())
    shared = [v for v, ks in owner.items() if len(ks) > 1]
    assert 0 < len(shared) < 40  # the lips' corners/crease only
    for v, ks in owner.items():
        want = torch.tensor([0.0, *off[ks].mean(0).tolist()], dtype=torch.float64)
        assert torch.allclose(V[v] - rest[v], want, atol=1e-9), (v, ks)
    assert torch.allclose(V[blend.anchor_idx], rest[blend.anchor_idx])
    assert len(blend.anchor_idx) > 1000
    skin = fm.labels == 0
    move = (V - rest)[skin].norm(dim=1)
    assert 0 < float(move.max()) <= float(off.abs().max()) * 1.5  # the skin follows smoothly
    assert offset_names()[:3] == ["eyebrows/y", "eyebrows/z", "eyes/y"]


def test_segment_gradient_wrt_part_offset(fm, blend):
    """d/dy of the eyebrows' row moment: autograd (projective boundary term through the ARAP
    blend) vs central differences (many samples) vs the pinhole model (the part moves rigidly,
    so its image moves up by dy * f / depth pixels: d moment / dy = -area * f / depth)."""
    rest = fm.template
    k = fm.label_names.index("eyebrows")
    rows = (torch.arange(RES, dtype=torch.float32) + 0.5)[:, None]
    grad_scene = FaceSegments(fm, default_camera(RES), spp=4, sppp=16)
    fd_scene = FaceSegments(fm, default_camera(RES), spp=256, sppp=1)

    def moment(sc, off, seed):
        return (sc.render(blend.deform(rest, off), seed=seed)[k] * rows).sum()

    off = torch.zeros(5, 2, requires_grad=True)
    g = torch.stack(
        [torch.autograd.grad(moment(grad_scene, off, 100 + s), off)[0] for s in range(8)]
    ).mean(0)
    h = 0.01
    with torch.no_grad():
        e = torch.zeros(5, 2)
        e[0, 0] = h
        fd = float(moment(fd_scene, e, 200) - moment(fd_scene, -e, 200)) / (2 * h)
        area = float(fd_scene.render(rest, seed=7)[k].sum())
    fy = fd_scene.camera.focal_px()[1]
    depth = 3.0 - float(rest[fm.labels == k, 2].mean())
    model = -area * fy / depth
    assert abs(fd - model) < 0.1 * abs(model), (fd, model)
    assert abs(float(g[0, 0]) / fd - 1) < 0.1, (float(g[0, 0]), fd)  # slope, 8 gradient seeds
    # the other parts' y offsets barely change the eyebrows' moment
    assert abs(float(g[2, 0])) < 0.1 * abs(float(g[0, 0]))


@pytest.mark.parametrize("laplacian", ["combinatorial", "cotangent"])
def test_blend_gradient_through_free_skin_vertices(fm, blend, laplacian):
    """A loss on the FREE (skin) vertices the ARAP solve places (no handle in it): its gradient
    w.r.t. the part offsets (through the handles' coupling to the free block) and w.r.t. the
    identity (through the rest shape: right-hand sides, rotations, cotangent weights) vs central
    differences; slope |AD/FD - 1| < 0.1 along random directions (float64, so it is ~1e-6).
    A sign flip in the adjoint of the free-vertex solve makes the slope -1."""
    n = fm.n_vertices
    free = torch.ones(n, dtype=torch.bool)
    free[blend.handle_idx] = False
    assert int(free.sum()) > 500
    g = torch.Generator().manual_seed(0)
    w = torch.randn(int(free.sum()), 3, generator=g, dtype=torch.float64)
    S = fm.shapedirs.double()

    def loss(off, beta):
        rest = fm.template.double() + torch.einsum("nck,k->nc", S, beta)
        V = blend.deform(rest, off, laplacian=laplacian)
        return (w * V[free]).sum()

    off0 = 0.02 * torch.randn(5, 2, generator=g, dtype=torch.float64)
    beta0 = 0.5 * torch.randn(fm.n_shape, generator=g, dtype=torch.float64)
    off = off0.clone().requires_grad_()
    beta = beta0.clone().requires_grad_()
    g_off, g_beta = torch.autograd.grad(loss(off, beta), (off, beta))
    for grad, x0, which in ((g_off, off0, "offsets"), (g_beta, beta0, "beta")):
        d = torch.randn(x0.shape, generator=g, dtype=torch.float64)
        h = 1e-4 if which == "offsets" else 1e-3
        with torch.no_grad():
            if which == "offsets":
                fd = (loss(off0 + h * d, beta0) - loss(off0 - h * d, beta0)) / (2 * h)
            else:
                fd = (loss(off0, beta0 + h * d) - loss(off0, beta0 - h * d)) / (2 * h)
        ad = (grad * d).sum()
        assert abs(float(fd)) > 1e-3, (which, float(fd))
        assert abs(float(ad / fd) - 1) < 0.1, (which, laplacian, float(ad), float(fd))


def test_local_basis_is_a_partition_of_unity(fm):
    """The local field: a constant coefficient on all of one part's centres translates exactly
    that part's handles (the other parts stay), and the field is smooth across a part."""
    b = PartBlend(fm)
    B = b.local_basis(centres_per_part=4)
    assert B.shape == (len(b.moving_idx), 4 * len(PARTS))
    rest = fm.template.double()
    k = PARTS.index("eyes")
    c = torch.zeros(B.shape[1], 2, dtype=torch.float64)
    c[4 * k : 4 * k + 4] = torch.tensor([0.01, -0.02], dtype=torch.float64)
    H = b.handle_positions(rest, torch.zeros(5, 2, dtype=torch.float64), local=c)
    d = H[: len(b.moving_idx)] - rest[b.moving_idx]
    only_eyes = b.weights[:, k] == 1
    assert torch.allclose(d[only_eyes], torch.tensor([0.01, -0.02, 0.0], dtype=torch.float64))
    untouched = b.weights[:, k] == 0
    assert float(d[untouched].abs().max()) == 0.0
    with pytest.raises(DrlabInputError, match="local must be"):
        b.deform(rest, torch.zeros(5, 2, dtype=torch.float64), local=torch.zeros(3, 2))


def test_label_png_round_trip(tmp_path, fm):
    cam = default_camera(32)
    lm = np.zeros((32, 32), np.int64)
    lm[2:10, 3:20] = 1
    lm[12:20, 5:9] = 3
    lm[25:30, :] = 6
    masks = label_map_to_masks(lm, 6)
    assert np.array_equal(masks_to_label_map(masks), lm)
    save_target(tmp_path / "t.png", tmp_path / "cam.json", masks, cam, fm.label_names)
    t = load_target(tmp_path / "t.png", tmp_path / "cam.json", label_names=fm.label_names)
    assert torch.equal(t.masks, masks)
    assert np.allclose(t.camera.to_world, cam.to_world) and t.camera.width == 32
    # another label order in the file: the masks come back in the order asked for
    rev = list(reversed(fm.label_names))
    lm_rev = np.where(lm > 0, 7 - lm, 0)
    Image.fromarray(lm_rev.astype(np.uint8)).save(tmp_path / "rev.png")
    doc = json.loads((tmp_path / "cam.json").read_text())
    doc["label_names"] = rev
    (tmp_path / "rev.json").write_text(json.dumps(doc))
    t2 = load_target(tmp_path / "rev.png", tmp_path / "rev.json", label_names=fm.label_names)
    assert torch.equal(t2.masks, masks)
    # explicit values (e.g. a face parser's ids), 16-bit PNG
    vals = {n: 10 * (i + 1) for i, n in enumerate(fm.label_names)}
    Image.fromarray(np.where(lm > 0, 10 * lm, 0).astype(np.uint16)).save(tmp_path / "v.png")
    t3 = load_target(
        tmp_path / "v.png", tmp_path / "cam.json", label_names=fm.label_names, label_values=vals
    )
    assert torch.equal(t3.masks, masks)


def test_a_value_shared_by_two_segments_is_refused(tmp_path, fm):
    """`label_values` mapping two of the scene's segments to one value (a parser with one
    "lips" class) was loaded, each lip getting the other's pixels (fitted to IoU 0.42 / 0.54):
    refused, naming both."""
    _hair_target(tmp_path, fm)  # writes t.png / cam.json (and a hair variant, unused here)
    vals = {n: i + 1 for i, n in enumerate(fm.label_names)}
    vals["lower_lip"] = vals["upper_lip"]
    with pytest.raises(DrlabInputError, match="'upper_lip' and 'lower_lip' share the label value"):
        load_target(tmp_path / "t.png", tmp_path / "cam.json", label_names=fm.label_names,
                    label_values=vals)  # fmt: skip


def _hair_target(tmp_path, fm, names_extra=("hair",), value=7):
    """A 32 px label map with skin and upper lip (t.png + cam.json) and the same with a 4-row
    band of class `value` named names_extra[0] (hair.png + hair.json); returns (hair png,
    hair json, the clean masks, the band)."""
    cam = default_camera(32)
    lm = np.zeros((32, 32), np.int64)
    lm[2:10, 3:20] = 1
    lm[25:30, :] = 5
    masks = label_map_to_masks(lm, 6)
    save_target(tmp_path / "t.png", tmp_path / "cam.json", masks, cam, fm.label_names)
    band = np.zeros((32, 32), bool)
    band[0:4, 2:18] = True  # over skin (rows 2-3) and background (rows 0-1)
    lm[band] = value
    Image.fromarray(lm.astype(np.uint8)).save(tmp_path / "hair.png")
    doc = json.loads((tmp_path / "cam.json").read_text())
    doc["label_names"] = [*fm.label_names, *names_extra]
    (tmp_path / "hair.json").write_text(json.dumps(doc))
    return tmp_path / "hair.png", tmp_path / "hair.json", masks, band


def test_a_class_the_scene_lacks_is_left_out_by_default_or_background(tmp_path, fm):
    """A parser's "hair" over the forehead counted as background, so the fit pulled the face
    away from it (measured, a 128 px fringe over 28 % of the face's height: skin IoU against the
    unoccluded face 0.838 as background, 0.934 left out, 0.975 with no hair). By default its
    pixels are left out (`valid` 0 there, every mask 0), with a warning; extra_labels=
    background gives the old reading, also named in a warning."""
    png, cj, masks, band = _hair_target(tmp_path, fm)
    with pytest.warns(
        UserWarning, match=r"hair.png: label\(s\) 'hair' \(value 7, 64 px\).*left out"
    ):
        t = load_target(png, cj, label_names=fm.label_names)
    assert t.valid is not None and t.valid.shape == (32, 32)
    assert torch.equal(t.valid, torch.from_numpy(~band).float())
    assert torch.equal(t.masks, masks * t.valid)  # skin under the hair is not claimed either
    assert (t.label_map[band] == 0).all()
    with pytest.warns(UserWarning, match="count as background"):
        b = load_target(png, cj, label_names=fm.label_names, extra_labels="background")
    assert b.valid is None and torch.equal(b.masks, masks * torch.from_numpy(~band).float())
    with pytest.raises(DrlabInputError, match="extra_labels='nope'"):
        load_target(png, cj, label_names=fm.label_names, extra_labels="nope")


def test_a_background_class_stays_background_and_ignore_values_are_left_out(tmp_path, fm):
    """A class named "background" is no object (no warning, every pixel counts); the JSON's
    ``ignore_values`` (a parser's 255 "unknown") are left out; a value both ignored and a
    segment's, a non-list or a value < 1 is refused naming the key."""
    import warnings

    png, cj, masks, band = _hair_target(tmp_path, fm, names_extra=("background",))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = load_target(png, cj, label_names=fm.label_names)
    assert t.valid is None
    png, cj, masks, band = _hair_target(tmp_path, fm, names_extra=(), value=255)
    doc = json.loads(cj.read_text())
    with pytest.raises(DrlabInputError, match=r"pixel value\(s\) \[255\] are no label"):
        load_target(png, cj, label_names=fm.label_names)
    doc["ignore_values"] = [255]
    cj.write_text(json.dumps(doc))
    t = load_target(png, cj, label_names=fm.label_names)
    assert torch.equal(t.valid, torch.from_numpy(~band).float())
    for bad, msg in (([1], "value 1 of the segment 'skin'"), ([0], ">= 1"), (255, "list")):
        doc["ignore_values"] = bad
        cj.write_text(json.dumps(doc))
        with pytest.raises(DrlabInputError, match=f"hair.json: 'ignore_values'.*{msg}"):
            load_target(png, cj, label_names=fm.label_names)


def test_save_target_keeps_the_left_out_pixels(tmp_path, fm):
    """The run's own target_labels.png (the external-target format) writes left-out pixels as
    255 with ``ignore_values: [255]``: reading it back gives the same masks and `valid`."""
    png, cj, masks, band = _hair_target(tmp_path, fm)
    with pytest.warns(UserWarning):
        t = load_target(png, cj, label_names=fm.label_names)
    save_target(tmp_path / "o.png", tmp_path / "o.json", t.masks, t.camera, fm.label_names,
                valid=t.valid)  # fmt: skip
    assert json.loads((tmp_path / "o.json").read_text())["ignore_values"] == [255]
    back = load_target(tmp_path / "o.png", tmp_path / "o.json", label_names=fm.label_names)
    assert torch.equal(back.masks, t.masks) and torch.equal(back.valid, t.valid)


def test_loads_a_drlab_render_manifest(tmp_path, fm):
    from drlab.framework.cli.render import render_to_dir

    mesh = fm.mesh()
    manifest = render_to_dir(
        mesh, None, "builtin:face", "orbit:2", ["mask"], 16, 1, 1, tmp_path / "r"
    )
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(tmp_path / "z.png")
    with pytest.raises(DrlabInputError, match="2 views"):
        load_target(tmp_path / "z.png", tmp_path / "r" / "manifest.json")
    t = load_target(tmp_path / "z.png", tmp_path / "r" / "manifest.json", view="orbit01")
    assert np.allclose(t.camera.to_world, manifest["views"][1]["to_world"])
    t = load_target(tmp_path / "z.png", tmp_path / "r" / "manifest.json", view=0)
    assert t.camera.name == "orbit00" and float(t.masks.sum()) == 0


def test_bad_target_files_give_clear_errors(tmp_path, fm):
    cam = default_camera(16)
    masks = torch.zeros(6, 16, 16)
    masks[1, 3:6, 3:9] = 1
    save_target(tmp_path / "ok.png", tmp_path / "ok.json", masks, cam, fm.label_names)
    ok_png, ok_json = tmp_path / "ok.png", tmp_path / "ok.json"

    def err(png, js, match, **kw):
        with pytest.raises(DrlabInputError, match=match):
            load_target(png, js, **kw)

    err(tmp_path / "nope.png", ok_json, "label PNG not found")
    err(ok_png, tmp_path / "nope.json", "camera JSON not found")
    (tmp_path / "bad.json").write_text("{not json")
    err(ok_png, tmp_path / "bad.json", "not valid JSON")
    (tmp_path / "list.json").write_text("[1, 2]")
    err(ok_png, tmp_path / "list.json", "JSON object")
    (tmp_path / "nocam.json").write_text(json.dumps({"views": [{"name": "a", "fov_deg": 20}]}))
    err(ok_png, tmp_path / "nocam.json", "bad camera")
    (tmp_path / "m33.json").write_text(
        json.dumps({**cam.as_dict(), "to_world": np.eye(3).tolist()})
    )
    err(ok_png, tmp_path / "m33.json", "4x4")
    (tmp_path / "junk.png").write_bytes(b"this is not a png")
    err(tmp_path / "junk.png", ok_json, "cannot read")
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[0, 0] = (1, 2, 3)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    err(tmp_path / "rgb.png", ok_json, "one integer per pixel")
    Image.fromarray(np.zeros((8, 16), np.uint8)).save(tmp_path / "small.png")
    err(tmp_path / "small.png", ok_json, "does not match the camera 16x16")
    Image.fromarray(np.full((16, 16), 42, np.uint8)).save(tmp_path / "val.png")
    err(tmp_path / "val.png", ok_json, r"pixel value\(s\) \[42\]")
    err(ok_png, ok_json, "no label value for hair", label_names=("skin", "hair"))
    err(ok_png, ok_json, "no view named", view="side")
    # a grey RGB PNG is fine
    grey = np.repeat(masks_to_label_map(masks).astype(np.uint8)[..., None], 3, axis=2)
    Image.fromarray(grey).save(tmp_path / "grey.png")
    assert torch.equal(load_target(tmp_path / "grey.png", ok_json).masks, masks)


def test_several_views_of_one_face(tmp_path, fm):
    """load_targets: comma-separated PNGs with one camera JSON each, or one manifest holding a
    view per PNG (in order); count mismatches are one-line input errors."""
    cams = [default_camera(16, name="front"), default_camera(16, azimuth_deg=60, name="side")]
    masks = []
    for i, cam in enumerate(cams):
        m = torch.zeros(6, 16, 16)
        m[1 + i, 2:6, 3:9] = 1
        masks.append(m)
        save_target(
            tmp_path / f"{cam.name}.png", tmp_path / f"{cam.name}.json", m, cam, fm.label_names
        )
    pngs = f"{tmp_path / 'front.png'}, {tmp_path / 'side.png'}"
    ts = load_targets(pngs, f"{tmp_path / 'front.json'},{tmp_path / 'side.json'}", fm.label_names)
    assert [t.camera.name for t in ts] == ["front", "side"]
    assert all(torch.equal(t.masks, m) for t, m in zip(ts, masks))
    doc = json.loads((tmp_path / "front.json").read_text())
    doc["views"] += json.loads((tmp_path / "side.json").read_text())["views"]
    (tmp_path / "both.json").write_text(json.dumps(doc))
    ts2 = load_targets(pngs, str(tmp_path / "both.json"), fm.label_names)
    assert np.allclose(ts2[1].camera.to_world, cams[1].to_world)
    with pytest.raises(DrlabInputError, match="2 label PNGs need 2 views"):
        load_targets(pngs, str(tmp_path / "front.json"), fm.label_names)
    with pytest.raises(DrlabInputError, match="3 camera JSONs for 2 label PNGs"):
        load_targets(pngs, ",".join(str(tmp_path / "front.json") for _ in range(3)))
    rgb = segments_rgb(masks[0])
    assert rgb.shape == (16, 16, 3) and rgb.dtype == np.float32
    assert float(rgb[0, 0].max()) == 0.0 and float(rgb[3, 4].min()) > 0.0


def test_parser_like_degradations(fm, scene):
    clean = scene.render(fm.template, seed=3).detach()
    blurred = parser_like(clean, blur_px=1.5)
    assert blurred.shape == clean.shape
    assert abs(float(blurred.sum()) - float(clean.sum())) < 0.02 * float(clean.sum())
    assert float(gaussian_blur(clean, 0.0).sub(clean).abs().max()) == 0.0
    g = torch.Generator().manual_seed(0)
    noisy = parser_like(clean, blur_px=0.5, noise=0.2, noise_scale_px=1.0, generator=g)
    assert set(torch.unique(noisy).tolist()) <= {0.0, 1.0}
    assert float(noisy.sum(0).max()) <= 1.0
    from drlab.losses.silhouette import hard_iou

    iou = hard_iou(noisy, clean)
    assert float(iou[fm.label_names.index("skin")]) > 0.9
    assert float(iou.min()) > 0.6 and float(iou.mean()) < 0.99  # ragged, still recognisable
    hard = parser_like(clean, blur_px=0.5, hard=True)  # argmax without noise
    assert float(hard_iou(hard, clean).min()) > float(iou.min())
    noisy2 = parser_like(
        clean,
        blur_px=0.5,
        noise=0.2,
        noise_scale_px=1.0,
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.equal(noisy, noisy2)


def test_border_softness_measures_how_much_a_target_was_blurred(fm, scene):
    """A render's own (anti-aliased) borders measure about half a pixel, a one-hot label map 0;
    a render blurred by s measures s more (extra_blur_px within 12 %), at a different face."""
    clean = scene.render(fm.template, seed=3).detach()
    own = border_softness_px(clean)
    assert 0.3 <= own <= 0.7, own
    assert border_softness_px(parser_like(clean, blur_px=1.0, hard=True)) == 0.0
    assert extra_blur_px(own, own) == 0.0 and extra_blur_px(0.2, own) == 0.0
    other = scene.render(fm.vertices(torch.full((fm.n_shape,), 0.4)), seed=5).detach()
    for s in (1.0, 2.0):
        got = extra_blur_px(border_softness_px(gaussian_blur(other, s)), own)
        assert got == pytest.approx(s, rel=0.12), (s, got)
    with pytest.raises(ValueError, match="L, H, W"):
        border_softness_px(clean[0])
