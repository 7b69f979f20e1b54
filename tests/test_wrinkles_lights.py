"""`drlab wrinkles lights`: point lights (positions, intensity ratios) from mirror-sphere photos.

The images come from a ray tracer of this file (numpy: mirror spheres, a small spherical
emitter, a graded background), not from Mitsuba nor from `lightcal`'s formulas, seen through
OpenCV-calibrated cameras with an off-centre principal point and fx != fy (which drlab's
`Camera` cannot express), three cameras and two spheres of different radii; and, once, from
Mitsuba's renders of `scenes.light_rig`."""

import json
import shutil

import numpy as np
import pytest

from drlab.framework.cli.main import main
from drlab.framework.imaging.files import write_exr, write_png
from drlab.framework.render.cameras import Camera, PinholeCamera, camera_from_dict, look_at
from drlab.runs.wrinkles import lightcal
from drlab.runs.wrinkles.cli import read_lights

SPHERES = [
    {"center": [-0.55, 0.1, 0.25], "radius": 0.25},
    {"center": [0.6, -0.05, 0.2], "radius": 0.2},
]
EMITTER_RADIUS = 0.12
#: (position, intensity in W/sr): near and far, to the side and overhead
LIGHTS = [
    ([0.3, 0.4, 2.0], 1.0),
    ([-0.7, 0.6, 0.9], 0.4),
    ([0.9, -0.5, 1.1], 2.5),
    ([0.1, 0.2, 3.2], 3.0),
]


def opencv_camera(name, origin, target, fx, fy, cx, cy, w, h) -> PinholeCamera:
    """A calibrated camera at `origin` looking at `target`, z up (x_cam right, y_cam down)."""
    z = np.subtract(target, origin) / np.linalg.norm(np.subtract(target, origin))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return PinholeCamera(name, K, R, -R @ np.asarray(origin, float), w, h)


CAMERAS = [
    opencv_camera("left", [-0.9, -2.4, 1.8], [0.0, 0.0, 0.2], 620.0, 600.0, 300.0, 170.0, 560, 360),
    opencv_camera(
        "right", [0.8, -2.5, 2.1], [0.05, 0.0, 0.2], 700.0, 690.0, 260.0, 190.0, 560, 360
    ),
    opencv_camera("top", [0.1, -1.2, 3.0], [0.0, 0.0, 0.2], 560.0, 560.0, 290.0, 175.0, 560, 360),
]


def flat_room(v: np.ndarray) -> np.ndarray:
    """`images`' room: a dim gradient (a lab's walls): radiance (K,) of directions (K, 3)."""
    return 0.02 + 0.01 * (v[:, 2] + 1)


def lit_room(v: np.ndarray) -> np.ndarray:
    """A brighter, less even room (a gradient and a ripple), for outlines to be seen against."""
    return 0.05 + 0.04 * (v[:, 2] + 1) + 0.02 * np.sin(5 * v[:, 0])


def trace(cam, light, intensity, ss=3, spheres=SPHERES, rho=1.0, room=flat_room) -> np.ndarray:
    """(H, W, 3) radiance: `ss` x `ss` rays a pixel; a ray reflects in the nearest mirror
    sphere (reflectance `rho` at every angle) and sees the emitter (a sphere of
    `EMITTER_RADIUS`, radiance intensity / (pi r^2), so that its intensity is `intensity` W/sr)
    or the `room` (the sphere reflects it too)."""
    h, w = cam.height, cam.width
    off = (np.arange(ss) + 0.5) / ss
    py = (np.arange(h)[:, None] + off[None, :]).reshape(-1)
    px = (np.arange(w)[:, None] + off[None, :]).reshape(-1)
    PX, PY = np.meshgrid(px, py)
    d = cam.ray_directions(PX.ravel(), PY.ravel())
    o = np.broadcast_to(cam.origin, d.shape)
    t_best = np.full(len(d), np.inf)
    hit_c = np.zeros((len(d), 3))
    for s in spheres:
        t = lightcal.ray_sphere(o, d, s["center"], s["radius"])
        better = np.isfinite(t) & (t < t_best)
        t_best[better] = t[better]
        hit_c[better] = s["center"]
    hit = np.isfinite(t_best)
    O = o[hit] + t_best[hit, None] * d[hit]
    N = O - hit_c[hit]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    r = d[hit] - 2 * np.sum(d[hit] * N, 1, keepdims=True) * N
    sees = np.isfinite(lightcal.ray_sphere(O, r, light, EMITTER_RADIUS))
    radiance = intensity / (np.pi * EMITTER_RADIUS**2)
    val = room(d)
    val[np.flatnonzero(hit)] = rho * np.where(sees, radiance, room(r))
    img = val.reshape(h, ss, w, ss).mean((1, 3))
    return np.repeat(img[..., None], 3, -1).astype(np.float32)


@pytest.fixture(scope="module")
def images():
    return [[trace(c, np.array(p), i) for c in CAMERAS] for p, i in LIGHTS]


def _true_ratios():
    s = np.array([i for _, i in LIGHTS])
    return s / np.exp(np.mean(np.log(s)))


def test_pinhole_camera_equals_the_drlab_camera_it_describes():
    cam = Camera("a", look_at([0.5, -2, 1.5], [0, 0, 0.2], up=(0, 0, 1)), 35.0, 320, 200)
    R = (cam.to_world[:3, :3] @ np.diag([-1.0, -1.0, 1.0])).T  # Mitsuba's x left, y up
    fx = cam.focal_px()[0]
    K = np.array([[fx, 0, 159.5], [0, fx, 99.5], [0, 0, 1]])  # OpenCV: pixel centres at integers
    pin = camera_from_dict(
        {
            "K": K.tolist(),
            "R": R.tolist(),
            "t": (-R @ cam.origin).tolist(),
            "width": 320,
            "height": 200,
        }
    )
    px, py = np.array([10.5, 160.0, 300.0]), np.array([20.25, 100.0, 190.0])
    assert np.allclose(pin.ray_directions(px, py), cam.ray_directions(px, py), atol=1e-12)
    assert np.allclose(pin.origin, cam.origin, atol=1e-12)
    pts = cam.origin + 2.5 * cam.ray_directions(px, py)
    assert np.allclose(pin.project(pts), np.stack([px, py], 1), atol=1e-9)
    assert np.allclose(pin.pixel_solid_angle(px, py), cam.pixel_solid_angle(px, py), rtol=1e-12)
    # the solid angles of all pixels add up to that of the image rectangle (exact formula)
    rows, cols = np.mgrid[0:200, 0:320] + 0.5
    hx, hy = 160 / fx, 100 / fx
    rect = 4 * np.arcsin(hx * hy / np.sqrt((1 + hx**2) * (1 + hy**2)))
    assert cam.pixel_solid_angle(cols.ravel(), rows.ravel()).sum() == pytest.approx(rect, rel=1e-4)


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}, "K must be"),
        ({"K": [[-5, 0, 0], [0, 5, 0], [0, 0, 1]]}, "K must be"),
        ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "rotation"),
        ({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "rotation"),
        ({"t": [0, 0]}, "t must be 3 numbers"),
        ({"width": 0}, "width must be between 1 and 100000"),
        ({"width": 10.5}, "width must be a positive integer"),
        ({"width": float("inf")}, "width must be a positive integer"),
        ({"height": True}, "height must be a positive integer"),
        ({"K": [[500, 0, "100"], [0, 500, 80], [0, 0, 1]]}, "K must hold numbers only"),
        ({"t": [0, float("nan"), 0]}, "finite"),
    ],
)
def test_pinhole_camera_refuses_bad_calibrations(bad, match):
    good = {
        "K": [[500, 0, 100], [0, 500, 80], [0, 0, 1]],
        "R": np.eye(3).tolist(),
        "t": [0, 0, 1],
        "width": 200,
        "height": 160,
    }
    with pytest.raises(ValueError, match=match):
        PinholeCamera.from_dict({**good, **bad})


def test_reflection_gain_limits():
    """A plane mirror gives (s + D)^2; a far light and a far camera 4 D^2 / r^2 (a sphere
    reflects parallel light equally in all directions); both from the same formula."""
    cam = Camera("c", look_at([0, 0, 5.0], [0, 0, 0], up=(0, 1, 0)), 10.0, 101, 101)
    centre_px = cam.project(np.zeros((1, 3)))[0]
    big = {"center": [0.0, 0.0, -1e6], "radius": 1e6}  # its top at z = 0, under the camera
    g = lightcal.reflection_gain(cam, big, centre_px, [0.0, 0.0, 3.0])
    assert g == pytest.approx((3.0 + 5.0) ** 2, rel=1e-5)
    far_cam = Camera("f", look_at([0, 0, 1e5], [0, 0, 0], up=(0, 1, 0)), 1e-3, 101, 101)
    small = {"center": [0.0, 0.0, 0.0], "radius": 0.5}
    for light, tilt in (([0, 0, 2e5], 0.0), ([1.4e5, 0, 1.4e5], np.pi / 8)):
        # the highlight lies where the normal bisects the directions to camera and light
        n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
        pix = far_cam.project((0.5 * n)[None])[0]
        O, _ = lightcal.reflected_ray(far_cam, small, pix)
        D = np.linalg.norm(far_cam.origin - O)
        s = np.linalg.norm(np.asarray(light, float) - O)
        g = lightcal.reflection_gain(far_cam, small, pix, light)
        assert g == pytest.approx(s**2 * 4 * D**2 / 0.5**2, rel=1e-3)


def test_positions_and_intensity_ratios_from_traced_photos(images):
    res = lightcal.calibrate_lights(images, CAMERAS, SPHERES)
    truth = _true_ratios()
    for (P, _), est, pl in zip(LIGHTS, res["positions"], res["per_light"]):
        rel = np.linalg.norm(est - P) / np.linalg.norm(P)
        print(P, est, f"{rel:.3%}", pl["ray_residual_max"], pl["position_per_px"])
        assert rel < 0.01
        assert len(pl["detections"]) == 6
    ratio = res["intensities"] / truth
    print("intensity / truth", ratio)
    assert np.abs(ratio - 1).max() < 0.03
    # the mirror's geometry matters: the inverse square law from the reflection point alone
    # is off by several percent on these lights (tested so that the check above has teeth)
    orig = lightcal.reflection_gain
    try:
        lightcal.reflection_gain = lambda cam, sph, pix, light: float(
            np.sum((np.asarray(light) - lightcal.reflected_ray(cam, sph, pix)[0]) ** 2)
        )
        naive = lightcal.calibrate_lights(images, CAMERAS, SPHERES)["intensities"] / truth
    finally:
        lightcal.reflection_gain = orig
    print("inverse square only", naive)
    assert np.abs(naive - 1).max() > 0.08


def test_camera_exposures_and_sphere_reflectances_cancel(images):
    """Each camera at its own exposure, one sphere darker: the ratios do not move."""
    gains = [1.0, 7.0, 0.05]
    scaled = [[im * g for im, g in zip(imgs, gains)] for imgs in images]
    a = lightcal.calibrate_lights(images, CAMERAS, SPHERES)["intensities"]
    b = lightcal.calibrate_lights(scaled, CAMERAS, SPHERES)["intensities"]
    assert np.allclose(a, b, rtol=1e-6)


def _write(tmp_path, images, suffix=".exr", scale=1.0):
    paths = []
    for li, imgs in enumerate(images):
        for k, im in enumerate(imgs):
            p = tmp_path / f"light{li}_{CAMERAS[k].name}{suffix}"
            if suffix == ".exr":
                write_exr(p, im * scale)
            else:
                from drlab.framework.imaging.previews import srgb8_image

                write_png(p, srgb8_image(im, scale))
            paths.append(str(p))
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"cameras": [c.as_dict() for c in CAMERAS], "spheres": SPHERES}))
    return paths, str(rig)


def test_cli_writes_the_lights_file_that_fit_wrinkles_reads(tmp_path, images, capsys):
    paths, rig = _write(tmp_path, images)
    out = tmp_path / "out"
    assert (
        main(["wrinkles", "lights", *paths, "--rig", rig, "--out", str(out), "--intensity", "3"])
        == 0
    )
    pos, inten = read_lights(out / "LIGHTS.json", len(LIGHTS))
    truth = np.array([p for p, _ in LIGHTS])
    assert np.abs(pos - truth).max() < 0.01
    assert np.abs(inten / (3 * _true_ratios()) - 1).max() < 0.03
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["images_per_light"][1] == paths[3:6]
    assert len(cal["lights"][0]["intensity_per_pair"]) == 6
    assert sorted(p.name for p in out.iterdir()) == ["LIGHTS.json", "calibration.json"]
    # a second run into the same folder is refused, --overwrite replaces
    assert main(["wrinkles", "lights", *paths, "--rig", rig, "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (
        main(
            [
                "wrinkles",
                "lights",
                *paths,
                "--rig",
                rig,
                "--out",
                str(out),
                "--overwrite",
                "--equal-intensities",
            ]
        )
        == 0
    )
    _, inten = read_lights(out / "LIGHTS.json", len(LIGHTS))
    assert np.all(inten == 1.0)


#: a drlab camera as a rig may give it
DRLAB_CAMERA = {
    "name": "d",
    "to_world": np.eye(4).tolist(),
    "fov_deg": 40.0,
    "width": 560,
    "height": 360,
}


def _fails(args, match, capsys, out):
    assert main(["wrinkles", "lights", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert not out.exists()


def test_cli_refuses_bad_input_naming_the_file(tmp_path, images, capsys):
    for argv, match in [([], "missing ACTION"), (["shadows"], "unknown action 'shadows'")]:
        assert main(["wrinkles", *argv]) == 2
        assert match in capsys.readouterr().err
    paths, rig = _write(tmp_path, images[:2])
    out = tmp_path / "out"
    _fails([*paths[:5], "--rig", rig], "5 image(s) for 3 camera(s)", capsys, out)
    small = tmp_path / "small.exr"
    write_exr(small, images[0][0][:100])
    _fails([str(small), *paths[1:3], "--rig", rig], "small.exr: image is 560x100", capsys, out)
    # a highlight painted out: the light is placed by the other five reflections, with a
    # warning naming the image; painted out of all but one image, the light is refused
    dark = tmp_path / "dark.exr"
    im = images[0][1].copy()
    im[lightcal.sphere_mask(CAMERAS[1], SPHERES[1], shrink_px=0)] = 0.02
    write_exr(dark, im)
    assert (
        main(["wrinkles", "lights", paths[0], str(dark), paths[2], "--rig", rig, "--out", str(out)])
        == 0
    )
    assert (
        "dark.exr: no highlight found on sphere 1; light 0 is placed by its 5 other"
        in capsys.readouterr().err
    )
    pos, _ = read_lights(out / "LIGHTS.json", 1)
    assert np.abs(pos[0] - LIGHTS[0][0]).max() < 0.01
    shutil.rmtree(out)
    blank = []
    for k in range(3):
        im = images[0][k].copy()
        for j in range(2):
            if (k, j) != (0, 0):
                im[lightcal.sphere_mask(CAMERAS[k], SPHERES[j], shrink_px=0)] = 0.02
        blank.append(tmp_path / f"blank{k}.exr")
        write_exr(blank[-1], im)
    _fails(
        [*map(str, blank), "--rig", rig],
        "blank0.exr: no highlight of the light found on sphere 1, and fewer than two",
        capsys,
        out,
    )
    doc = json.loads(open(rig).read())
    for change, match in [
        (lambda d: d.update(extra=1), "unknown key 'extra'"),
        (lambda d: d["spheres"][0].update(radius=-1), "sphere 0"),
        (lambda d: d["cameras"][2].pop("K"), "camera 2: unknown key 'R'"),
        (
            lambda d: d["cameras"][1].update(to_world=np.eye(4).tolist()),
            "camera 1: unknown key 'to_world'",
        ),
        (lambda d: d["cameras"][1].update(foo=1), "camera 1: unknown key 'foo'"),
        (
            lambda d: d["cameras"].__setitem__(
                1, {**DRLAB_CAMERA, "to_world": (2 * np.eye(4)).tolist()}
            ),
            "camera 1: to_world must be a rotation and a translation",
        ),
        (
            lambda d: d["cameras"].__setitem__(1, {**DRLAB_CAMERA, "fov_deg": -30}),
            "camera 1: fov_deg must be in (0, 180)",
        ),
        (
            lambda d: d["cameras"].__setitem__(1, {**DRLAB_CAMERA, "projection": "fisheye"}),
            "projection must be perspective or orthographic",
        ),
        (lambda d: d["cameras"][1].update(t=["0", 0, 3]), "camera 1: t must hold numbers only"),
        (lambda d: d["cameras"][0].update(width=1e300), "camera 0: width must be between 1 and"),
        (lambda d: d["cameras"].append(dict(d["cameras"][0])), "camera 3 is camera 0 again"),
        (
            lambda d: d["spheres"].append({"center": [-0.5, 0.1, 0.3], "radius": 0.1}),
            "spheres 0 and 2 overlap",
        ),
        (lambda d: d["spheres"][0].update(center=[1e300, 0, 0]), "within 1e+06 world units"),
        # behind camera 0 (it looks towards +y, from y = -2.4): on its axis, 1 unit back
        (
            lambda d: d["spheres"].append(
                {"center": (CAMERAS[0].origin - CAMERAS[0].axis).tolist(), "radius": 0.3}
            ),
            "sphere 2 is not in the image of camera 0",
        ),
        (
            lambda d: d.update(spheres=[{"center": [0, 0, -50], "radius": 0.1}]),
            "not in the image of camera 0",
        ),
        (
            lambda d: d.update(spheres=[{"center": CAMERAS[0].origin.tolist(), "radius": 0.2}]),
            "camera 0 is inside sphere 0",
        ),
    ]:
        d = json.loads(json.dumps(doc))
        change(d)
        bad = tmp_path / "bad_rig.json"
        bad.write_text(json.dumps(d))
        _fails([*paths, "--rig", str(bad)], match, capsys, out)
    # the rig turned upside down (z down): every light lands below the patch
    d = json.loads(json.dumps(doc))
    flip = np.diag([1.0, -1.0, -1.0])
    for c in d["cameras"]:
        c["R"] = (np.asarray(c["R"]) @ flip).tolist()
    for s in d["spheres"]:
        s["center"] = (flip @ s["center"]).tolist()
    bad = tmp_path / "flipped.json"
    bad.write_text(json.dumps(d))
    _fails([*paths, "--rig", str(bad)], "RIG.json must be in the patch frame", capsys, out)


def test_clipped_png_highlights_are_refused_for_ratios_only(tmp_path, images, capsys):
    paths, rig = _write(tmp_path, images[:2], suffix=".png", scale=1.0)
    out = tmp_path / "out"
    _fails([*paths, "--rig", rig], "clipped", capsys, out)
    assert (
        main(["wrinkles", "lights", *paths, "--rig", rig, "--out", str(out), "--equal-intensities"])
        == 0
    )
    pos, _ = read_lights(out / "LIGHTS.json", 2)
    assert np.abs(pos - np.array([p for p, _ in LIGHTS[:2]])).max() < 0.02


def test_intensity_ratios_from_mitsuba_renders_of_the_light_rig():
    from drlab.scenes.light_rig import LightRig

    rig = LightRig(spp=32)
    lights = [[0.3, 0.4, 2.0], [-0.6, 0.7, 1.5], [0.9, -0.3, 1.2]]
    scale = np.array([1.0, 2.0, 0.5])  # the emitter's radiance times these
    imgs = [
        [im * s for im in rig.render(np.array(P), seed=3 + i)]
        for i, (P, s) in enumerate(zip(lights, scale))
    ]
    cams = [camera_from_dict(c) for c in rig.rig_dict()["cameras"]]
    res = lightcal.calibrate_lights(imgs, cams, rig.spheres)
    assert np.abs(res["positions"] - np.array(lights)).max() < 0.01
    assert np.abs(res["intensities"] / scale - 1).max() < 0.03


# ------------------------------------------------------------------------ sphere outlines
OFFSETS = [np.array([0.01, -0.008, 0.006]), np.array([-0.006, 0.01, -0.008])]  # 5-7 % of r


def _moved(spheres):
    return [
        dict(s, center=[float(v) for v in np.add(s["center"], o)]) for s, o in zip(spheres, OFFSETS)
    ]


@pytest.fixture(scope="module")
def chrome_images():
    """The traced lights, spheres of reflectance 0.6 (chrome's, at every angle) in a lit room."""
    return [[trace(c, np.array(p), i, rho=0.6, room=lit_room) for c in CAMERAS] for p, i in LIGHTS]


def test_sphere_centres_from_their_outlines(chrome_images):
    from drlab.runs.wrinkles.sphere_fit import fit_sphere

    truth = np.array([p for p, _ in LIGHTS])
    off = lightcal.calibrate_lights(chrome_images, CAMERAS, _moved(SPHERES))
    err_off = np.linalg.norm(off["positions"] - truth, axis=1)
    med = [np.median([g[k] for g in chrome_images], 0) for k in range(len(CAMERAS))]
    fits = [fit_sphere(med, CAMERAS, s) for s in _moved(SPHERES)]
    for f, s in zip(fits, SPHERES):
        print(f, np.asarray(f.center) - s["center"])
        assert f.ok and f.kept > 0.9 and f.rms_px < 1.0
        assert np.linalg.norm(f.center - np.asarray(s["center"])) < 0.001  # from 0.012-0.014
    fitted = [dict(s, center=list(f.center)) for s, f in zip(SPHERES, fits)]
    ref = lightcal.calibrate_lights(chrome_images, CAMERAS, fitted)
    err = np.linalg.norm(ref["positions"] - truth, axis=1)
    print("light error, spheres off / refitted:", err_off, err)
    assert err_off.min() > 0.04 and err.max() < 0.02
    assert np.abs(ref["intensities"] / _true_ratios() - 1).max() < 0.03


def test_an_outline_seen_by_one_camera_is_not_trusted(chrome_images):
    """One camera's outline is a cone that any centre on its axis fits with a radius in
    proportion to its distance; the free-radius fit slides down the cone (its residuals scale
    with the distance) and the radius check refuses it."""
    from drlab.runs.wrinkles.sphere_fit import fit_sphere

    med = [np.median([g[k] for g in chrome_images], 0) for k in range(len(CAMERAS))]
    for s in _moved(SPHERES):
        assert fit_sphere(med, CAMERAS, s).ok
        assert not fit_sphere(med[:1], CAMERAS[:1], s).ok


def test_outline_of_a_perfect_mirror_on_black_is_not_trusted():
    """Mitsuba's rig: perfect mirrors in a black room show no outline; the fit says so."""
    from drlab.runs.wrinkles.sphere_fit import fit_sphere
    from drlab.scenes.light_rig import LightRig

    rig = LightRig(width=400, height=240, spp=4)
    imgs = [rig.render(np.array(p), seed=3) for p, _ in LIGHTS[:3]]
    med = [np.median([g[k] for g in imgs], 0) for k in range(2)]
    for s in _moved(rig.spheres):
        assert not fit_sphere(med, rig.cameras, s).ok


def test_sphere_outlines_in_mitsuba_chrome_renders():
    """Mitsuba's conductor (chrome's measured Fresnel: reflectance rising to 1 at grazing
    angles, which fades the outline's last pixel) in a uniform room."""
    import mitsuba as mi

    from drlab.runs.wrinkles.sphere_fit import fit_sphere
    from drlab.scenes.light_rig import LightRig

    rig = LightRig(spp=16)
    lights = [[0.3, 0.4, 2.0], [-0.6, 0.7, 1.5], [0.9, -0.3, 1.2]]
    imgs = []
    for i, p in enumerate(lights):
        d = rig.scene_dict(np.array(p))
        for k in range(len(rig.spheres)):
            d[f"mirror{k}"]["bsdf"] = {"type": "conductor", "material": "Cr"}
        d["room"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.05] * 3}}
        scene = mi.load_dict(d)
        imgs.append([np.array(mi.render(scene, sensor=k, spp=16, seed=3 + i)) for k in range(2)])
    med = [np.median([g[k] for g in imgs], 0) for k in range(2)]
    fits = [fit_sphere(med, rig.cameras, s) for s in _moved(rig.spheres)]
    for f, s in zip(fits, rig.spheres):
        print(f, np.asarray(f.center) - s["center"])
        assert f.ok and np.linalg.norm(f.center - np.asarray(s["center"])) < 0.002
    res = lightcal.calibrate_lights(
        imgs, rig.cameras, [dict(s, center=list(f.center)) for s, f in zip(rig.spheres, fits)]
    )
    assert np.abs(res["positions"] - np.array(lights)).max() < 0.015


def test_cli_refine_spheres(tmp_path, chrome_images, images, capsys):
    paths, _ = _write(tmp_path, chrome_images)
    rig = tmp_path / "moved.json"
    rig.write_text(
        json.dumps({"cameras": [c.as_dict() for c in CAMERAS], "spheres": _moved(SPHERES)})
    )
    out = tmp_path / "out"
    assert (
        main(
            ["wrinkles", "lights", *paths, "--rig", str(rig), "--out", str(out), "--refine-spheres"]
        )
        == 0
    )
    pos, _ = read_lights(out / "LIGHTS.json", len(LIGHTS))
    assert np.abs(pos - np.array([p for p, _ in LIGHTS])).max() < 0.02
    fits = json.loads((out / "calibration.json").read_text())["sphere_fits"]
    assert [f["used"] for f in fits] == [True, True] and all(f["moved"] > 0.01 for f in fits)
    # no outline to be seen (perfect mirrors in a dim, even room): RIG.json's centres, a warning
    flat = tmp_path / "flat"
    flat.mkdir()
    paths, rig2 = _write(flat, images[:2])
    capsys.readouterr()
    assert (
        main(
            [
                "wrinkles",
                "lights",
                *paths,
                "--rig",
                rig2,
                "--out",
                str(tmp_path / "o2"),
                "--refine-spheres",
            ]
        )
        == 0
    )
    assert "outline was not found consistently" in capsys.readouterr().err
    fits = json.loads((tmp_path / "o2" / "calibration.json").read_text())["sphere_fits"]
    assert [f["used"] for f in fits] == [False, False]


# ------------------------------------------------------------------ what is not the light
def window_room(v: np.ndarray) -> np.ndarray:
    """`flat_room` with a window: a 12-degree disc of radiance 30 up and to one side,
    brighter than the reflection of the dimmest light (radiance 8.8)."""
    w = np.array([0.6, 0.3, 0.74])
    w /= np.linalg.norm(w)
    return flat_room(v) + np.where(v @ w > np.cos(np.radians(6)), 30.0, 0.0)


def test_a_window_brighter_than_a_highlight_is_not_taken_for_the_light():
    imgs = [[trace(c, np.array(p), i, room=window_room) for c in CAMERAS] for p, i in LIGHTS]
    truth = np.array([p for p, _ in LIGHTS])
    naive = lightcal.calibrate_lights(imgs, CAMERAS, SPHERES, remove_static=False)
    res = lightcal.calibrate_lights(imgs, CAMERAS, SPHERES)
    err_naive = np.linalg.norm(naive["positions"] - truth, axis=1)
    err = np.linalg.norm(res["positions"] - truth, axis=1)
    print("window: light error without / with the static part removed", err_naive, err)
    assert err_naive.max() > 0.5  # the window's reflection, taken for the dim light
    assert err.max() < 0.01
    assert np.abs(res["intensities"] / _true_ratios() - 1).max() < 0.03


def test_a_hot_pixel_brighter_than_the_highlight_is_not_taken_for_it(images):
    """One pixel of one photo (not the same in the others: a cosmic ray, a glint) at twice
    the image's peak, inside a sphere: the highlight is the spot of the largest flux."""
    imgs = [list(g) for g in images]
    im = imgs[1][0].copy()
    m = lightcal.sphere_mask(CAMERAS[0], SPHERES[0])
    r, c = np.argwhere(m)[len(np.argwhere(m)) // 3]
    im[r, c] = 2 * im.max()
    imgs[1][0] = im
    res = lightcal.calibrate_lights(imgs, CAMERAS, SPHERES, remove_static=False)
    assert np.abs(res["positions"][1] - LIGHTS[1][0]).max() < 0.01
    assert np.abs(res["intensities"] / _true_ratios() - 1).max() < 0.03


def test_outputs_that_cannot_be_written_are_one_line(tmp_path, images, capsys):
    paths, rig = _write(tmp_path, images[:2])
    out = tmp_path / "out"
    assert main(["wrinkles", "lights", *paths, "--rig", rig, "--out", str(out)]) == 0
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    (out / "calibration.json").unlink()
    (out / "calibration.json").mkdir()  # a folder where a file of the result goes
    for args, match in [
        (["--out", str(out), "--overwrite"], "calibration.json there is not a file"),
        (["--out", ""], "--out: give a folder"),
        (["--out", "/proc/drlab-no-such-dir/x"], "/proc/drlab-no-such-dir/x"),
    ]:
        assert main(["wrinkles", "lights", *paths, "--rig", rig, *args]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err
    assert (out / "LIGHTS.json").read_bytes() == before["LIGHTS.json"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".out")) == []
