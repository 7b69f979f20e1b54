"""`drlab fit wrinkles`: end to end on a synthetic capture (the independent generator's relief,
rendered with cast shadows at another resolution, PNG and EXR inputs, an albedo and a depth
scale the fit does not know), and bad inputs (exit 2, one line, nothing written)."""

import json

import numpy as np
import pytest

from drlab.framework.cli.main import main

LIGHTS = [
    {"position": [0.8, 0.1, 1.5], "intensity": 3.0},
    {"position": [-0.4, 0.7, 1.6], "intensity": 5.0},
]
ALBEDO_SRGB = (0.7, 0.5, 0.45)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One cache for the session's tiny (quick) builds."""
    return tmp_path_factory.getbasetemp() / "wrinkles-cache"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Two 96 px images of the other generator's relief (geometry mode: cast shadows)."""
    import torch

    from drlab.framework.imaging.files import write_exr
    from drlab.framework.imaging.srgb import linear_to_srgb
    from drlab.runs.wrinkles.othergen import OtherParams, other_height
    from drlab.scenes.skin_patch import SkinPatch

    d = tmp_path_factory.mktemp("capture")
    sp = SkinPatch(96, mode="geometry", spp=8, albedo_srgb=ALBEDO_SRGB, height_scale=0.006)
    h = other_height(OtherParams(groove_angle=0.4, pore_count=120), 96, seed=4)
    paths = []
    with torch.no_grad():
        imgs = [
            sp.render(h, light_pos=l["position"], intensity=l["intensity"]).numpy() for l in LIGHTS
        ]
    write_exr(d / "k0.exr", imgs[0])
    from PIL import Image

    Image.fromarray((linear_to_srgb(imgs[1]) * 255 + 0.5).astype(np.uint8)).save(d / "k1.png")
    paths = [d / "k0.exr", d / "k1.png"]
    (d / "lights.json").write_text(json.dumps(LIGHTS))
    return d, paths, imgs, sp.albedo_linear


def test_fit_a_synthetic_capture_end_to_end(capture, cache, tmp_path, monkeypatch, capsys):
    from drlab.framework.imaging.files import read_exr

    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    d, paths, imgs, albedo = capture
    out = tmp_path / "fit"
    rc = main(
        [
            "fit",
            "wrinkles",
            *map(str, paths),
            "--lights",
            str(d / "lights.json"),
            "--budget",
            "9",
            "--out",
            str(out),
            "quick=true",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    names = {p.name for p in out.iterdir()}
    assert names == {
        "params.json",
        "displacement.exr",
        "summary.json",
        "rerender_0.exr",
        "rerender_0.png",
        "rerender_1.exr",
        "rerender_1.png",
    }
    p = json.loads((out / "params.json").read_text())
    assert len(p["params"]) == 11 and p["depth_scale"] > 0 and len(p["albedo_linear"]) == 3
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "regressor_generator_fit" and 0 < s["evaluations"] <= 9
    assert np.isfinite(s["texture_loss"]) and s["input_size"] == 96 and s["fit_size"] == 64
    # re-scored on other realisations than the one fitted: another (finite) number
    assert np.isfinite(s["texture_loss_heldout"])
    assert s["texture_loss_heldout"] != s["texture_loss"]
    assert s["photometric_stereo"] is None and s["relief_slope_deg"] > 0  # 2 lights: no PS
    disp, _ = read_exr(out / "displacement.exr")
    assert disp.shape == (96, 96, 1) and np.isfinite(disp).all() and disp.std() > 0
    for k, img in enumerate(imgs):
        r, _ = read_exr(out / f"rerender_{k}.exr")
        assert r.shape == (96, 96, 3)
    # the albedo is unknown to the fit; the re-renders' colour matches the inputs'
    r0 = np.mean(
        [read_exr(out / f"rerender_{k}.exr")[0].reshape(-1, 3).mean(0) for k in range(2)], 0
    )
    i0 = np.mean([a.reshape(-1, 3).mean(0) for a in imgs], 0)
    assert np.allclose(r0, i0, rtol=0.03)
    assert np.allclose(p["albedo_linear"], albedo, rtol=0.15)  # shading mean ~ matched too

    # a second fit into the same folder: refused without --overwrite (nothing touched); with it,
    # the earlier fit is replaced (a one-light fit leaves no stale rerender_1) and other files stay
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    (d / "one.json").write_text(json.dumps(LIGHTS[:1]))
    again = [*map(str, paths[:1]), "--lights", str(d / "one.json"), "--budget", "3"]
    capsys.readouterr()
    rc = main(["fit", "wrinkles", *again, "--out", str(out), "quick=true"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "exists and is not empty" in err and len(err.splitlines()) == 1
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    (out / "notes.txt").write_text("mine")
    rc = main(["fit", "wrinkles", *again, "--out", str(out), "--overwrite", "quick=true"])
    assert rc == 0, capsys.readouterr().err
    names = {f.name for f in out.iterdir()}
    assert "rerender_1.exr" not in names and "rerender_0.exr" in names and "notes.txt" in names
    assert json.loads((out / "summary.json").read_text())["evaluations"] <= 3
    other = tmp_path / "other"
    other.mkdir()
    (other / "x.txt").write_text("x")
    rc = main(["fit", "wrinkles", *again, "--out", str(other), "--overwrite", "quick=true"])
    assert rc == 2 and "params.json is missing" in capsys.readouterr().err
    assert [f.name for f in other.iterdir()] == ["x.txt"]


def _bad(args, capsys, out):
    rc = main(["fit", "wrinkles", *map(str, args), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("drlab fit")
    assert not out.exists()
    return err


def test_bad_inputs_exit_2_and_write_nothing(capture, tmp_path, capsys):
    from PIL import Image

    d, paths, imgs, _ = capture
    lights = d / "lights.json"
    out = tmp_path / "never"
    assert "no such file" in _bad([d / "missing.png", paths[1], "--lights", lights], capsys, out)
    Image.fromarray(np.zeros((80, 80, 3), np.uint8) + 50).save(tmp_path / "flat.png")
    small = tmp_path / "small.png"
    Image.fromarray(
        (np.random.default_rng(0).uniform(size=(72, 72, 3)) * 255).astype(np.uint8)
    ).save(small)
    assert "sizes must agree" in _bad([paths[0], small, "--lights", lights], capsys, out)
    (tmp_path / "one.json").write_text(json.dumps(LIGHTS[:1]))
    assert "no contrast" in _bad(
        [tmp_path / "flat.png", "--lights", tmp_path / "one.json"], capsys, out
    )
    (tmp_path / "bad.json").write_text("[{position: 1}")
    assert "invalid JSON" in _bad([*paths, "--lights", tmp_path / "bad.json"], capsys, out)
    assert "one per image" in _bad([*paths, "--lights", tmp_path / "one.json"], capsys, out)
    (tmp_path / "below.json").write_text(
        json.dumps([LIGHTS[0], {"position": [0, 0, -1], "intensity": 1}])
    )
    assert "above the patch" in _bad([*paths, "--lights", tmp_path / "below.json"], capsys, out)
    assert "--method" in _bad([*paths, "--lights", lights, "--method", "magic"], capsys, out)
    tiny = tmp_path / "tiny.png"
    Image.fromarray(
        (np.random.default_rng(0).uniform(size=(32, 32, 3)) * 255).astype(np.uint8)
    ).save(tiny)
    assert "at least 64" in _bad([tiny, "--lights", tmp_path / "one.json"], capsys, out)


def test_images_whose_exposures_disagree_with_the_lights_are_refused(capture, tmp_path, capsys):
    """One image 1e30 times brighter than its light makes it: refused (it fitted to an infinite
    loss and exit 0); all images 1e30 times brighter are one exposure, and fit (the end-to-end
    test's capture in other units)."""
    from drlab.framework.imaging.files import write_exr

    d, paths, imgs, _ = capture
    write_exr(tmp_path / "bright.exr", (imgs[0] * 1e30).astype(np.float32))
    err = _bad(
        [tmp_path / "bright.exr", paths[1], "--lights", d / "lights.json"], capsys, tmp_path / "o"
    )
    assert "bright.exr is 1e+30x brighter than" in err and "disagree" in err


def test_images_exposed_otherwise_warn_or_are_refused_after_the_fit(
    capture, cache, tmp_path, monkeypatch, capsys
):
    """One image of the capture at 2x its exposure (within the coarse check's 1e3) was fitted,
    exit 0, silently, with the albedo biased towards it. After the fit every image's mean over
    its re-render's is compared (`check_rerender_gains`): at 2x a warning names the image (a
    grazing light over deep relief casts shadows worth up to 1.7x, so 2x is not refused); at
    4x the fit is refused, one line, exit 2, nothing written. The consistent capture's gains
    agree to 10 %."""
    import warnings

    from drlab.framework.imaging.files import write_exr

    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    d, paths, imgs, _ = capture
    write_exr(tmp_path / "k0.exr", imgs[0])
    write_exr(tmp_path / "k1.exr", imgs[1])
    for gain in (2.0, 4.0):
        write_exr(tmp_path / f"x{gain:g}.exr", (imgs[1] * gain).astype(np.float32))

    def fit(second, out):  # (exit code, stderr lines: the CLI prints warnings one a line)
        args = [tmp_path / "k0.exr", tmp_path / second, "--lights", d / "lights.json"]
        args += ["--budget", "4", "--out", str(tmp_path / out), "quick=true"]
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            rc = main(["fit", "wrinkles", *map(str, args)])
        return rc, capsys.readouterr().err.strip().splitlines()

    rc, said = fit("x4.exr", "o4")
    err = said[-1]  # after the build's progress lines
    assert rc == 2 and err.startswith("drlab fit") and not (tmp_path / "o4").exists()
    assert "x4.exr is 4" in err and "brighter than" in err and "k0.exr" in err
    rc, said = fit("x2.exr", "o2")
    assert rc == 0 and any("warning: " in m and "x2.exr is 2" in m for m in said), said
    rc, said = fit("k1.exr", "f")
    assert rc == 0 and not any("brighter than" in m for m in said), said
    gains = json.loads((tmp_path / "f" / "summary.json").read_text())["rerender_gain_per_image"]
    assert max(gains) / min(gains) < 1.1, gains


def test_fit_lists_only_packages_that_define_a_fitter(capsys):
    """runs/lego has a cli module (lego apply) but no cmd_fit: not a fitter."""
    assert main(["fit", "--help"]) == 0
    assert capsys.readouterr().out.strip().endswith("fitters: wrinkles")
    assert main(["fit", "lego"]) == 2
    assert "no fitter 'lego'" in capsys.readouterr().err


def test_read_capture_decodes_every_png_layout_to_the_same_linear_image(tmp_path):
    """An sRGB grey ramp saved as 8-bit RGB, palette, grey, grey + alpha, RGBA and 16-bit grey:
    every layout decodes to the same linear values (a palette's indices are not intensities)."""
    from PIL import Image

    from drlab.framework.imaging.srgb import srgb_to_linear
    from drlab.runs.wrinkles.cli import read_capture

    rng = np.random.default_rng(3)
    g8 = rng.integers(0, 256, size=(64, 64)).astype(np.uint8)
    want = srgb_to_linear(g8.astype(np.float64) / 255.0)
    rgb = np.repeat(g8[..., None], 3, -1)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    Image.fromarray(rgb).quantize(256, method=Image.Quantize.MAXCOVERAGE).save(tmp_path / "p.png")
    Image.fromarray(g8).save(tmp_path / "l.png")
    Image.fromarray(g8).convert("LA").save(tmp_path / "la.png")
    Image.fromarray(rgb).convert("RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(g8.astype(np.uint16) * 257).save(tmp_path / "i16.png")
    assert Image.open(tmp_path / "p.png").mode == "P"
    for name in ("rgb", "p", "l", "la", "rgba", "i16"):
        a = read_capture(tmp_path / f"{name}.png")
        assert a.shape == (64, 64, 3), name
        np.testing.assert_allclose(a, np.repeat(want[..., None], 3, -1), atol=2e-3, err_msg=name)


def test_read_capture_keeps_16_bit_rgb_precision(tmp_path):
    """A 16-bit RGB PNG (written by pypng, as a camera pipeline would) decodes at 16 bits: values
    between two 8-bit levels stay there (Pillow keeps only the high byte of such files)."""
    import png

    from drlab.framework.imaging.srgb import srgb_to_linear
    from drlab.runs.wrinkles.cli import read_capture

    rng = np.random.default_rng(4)
    v16 = rng.integers(0, 65536, size=(64, 64, 3)).astype(np.uint16)
    with open(tmp_path / "rgb16.png", "wb") as f:
        png.Writer(64, 64, greyscale=False, bitdepth=16).write(f, v16.reshape(64, -1).tolist())
    a = read_capture(tmp_path / "rgb16.png")
    want = srgb_to_linear(v16.astype(np.float64) / 65535.0)
    # 8-bit rounding would be off by up to half a level, ~2e-3 in sRGB
    np.testing.assert_allclose(a, want, atol=1e-5)


def test_lights_refuse_booleans(tmp_path):
    """JSON `true` is not an intensity (Python would read it as 1.0)."""
    from drlab.framework.errors import DrlabInputError
    from drlab.runs.wrinkles.cli import read_lights

    f = tmp_path / "l.json"
    f.write_text(json.dumps([{"position": [0, 0, 1], "intensity": True}]))
    with pytest.raises(DrlabInputError, match="boolean"):
        read_lights(f, 1)


def _fit_exrs(d, imgs, lights, side, out, capsys):
    """Fit the linear images `imgs` (written as EXRs into `d`) under `lights`; (params,
    summary, re-render 0) of the fit in `out`."""
    from drlab.framework.imaging.files import read_exr, write_exr

    d.mkdir()
    paths = [str(write_exr(d / f"k{k}.exr", a)) for k, a in enumerate(imgs)]
    (d / "lights.json").write_text(json.dumps(lights))
    args = [*paths, "--lights", str(d / "lights.json"), "--side", str(side), "--budget", "4"]
    rc = main(["fit", "wrinkles", *args, "--out", str(out), "quick=true"])
    assert rc == 0, capsys.readouterr().err
    strict = {"parse_constant": lambda c: pytest.fail(f"{c} in a JSON output")}
    return (
        json.loads((out / "params.json").read_text(), **strict),
        json.loads((out / "summary.json").read_text(), **strict),
        read_exr(out / "rerender_0.exr")[0],
    )


def test_fit_does_not_depend_on_units_or_exposure(capture, cache, tmp_path, monkeypatch, capsys):
    """The same capture in millimetres (side, positions x 1000, intensities x 1e6: the same
    radiance) with an exposure of 1e-7, or with an exposure of 1e25, is the same fit: the
    same parameters and texture loss, depth scale x 1000, albedo and re-renders x exposure
    (the fit used to run in the capture's units: a 0.004-unit relief on a 600-unit patch, a
    shading MSE clamped at tiny means and float32 squares overflowing into NaN), and the
    PNG previews look the same (they were all white past an exposure of 1)."""
    from PIL import Image

    from drlab.framework.imaging.files import read_exr

    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    _, _, imgs, _ = capture
    p0, s0, r0 = _fit_exrs(tmp_path / "m", imgs, LIGHTS, 0.6, tmp_path / "o0", capsys)
    mm = [
        {"position": [v * 1000 for v in l["position"]], "intensity": l["intensity"] * 1e6}
        for l in LIGHTS
    ]
    for scale, lights, side, f in ((1e-7, mm, 600.0, 1000.0), (1e25, LIGHTS, 0.6, 1.0)):
        out = tmp_path / f"o{scale:g}"
        dim = [a * np.float32(scale) for a in imgs]
        p, s, r = _fit_exrs(tmp_path / f"in{scale:g}", dim, lights, side, out, capsys)
        assert p["params"] == pytest.approx(p0["params"], rel=1e-4)
        assert s["texture_loss"] == pytest.approx(s0["texture_loss"], rel=1e-3)
        assert p["depth_scale"] == pytest.approx(p0["depth_scale"] * f, rel=1e-4)
        assert np.allclose(p["albedo_linear"], np.multiply(p0["albedo_linear"], scale), rtol=1e-3)
        assert np.isfinite(r).all() and np.allclose(r, r0 * scale, rtol=1e-3, atol=1e-6 * scale)
        # the displacement map is in the capture's units too: x 1000 in millimetres
        d0 = read_exr(tmp_path / "o0" / "displacement.exr")[0]
        d = read_exr(out / "displacement.exr")[0]
        assert np.ptp(d0) > 0 and np.allclose(d, d0 * f, rtol=1e-3, atol=1e-4 * f * np.ptp(d0))
        # the PNG previews show the same picture (not all white or black)
        png0 = np.asarray(Image.open(tmp_path / "o0" / "rerender_0.png"), np.int16)
        png = np.asarray(Image.open(out / "rerender_0.png"), np.int16)
        assert np.abs(png - png0).max() <= 1 and 40 < png0.mean() < 215


def _flat_capture(n: int, side: float, albedo, lights, variation: float = 0.0):
    """Lambert radiance (n, n, 3) of a flat patch under each light (written here, not by the
    renderer), its albedo times 1 + variation sin(3 pi x / side) cos(2 pi y / side); and that
    factor (n, n)."""
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid((c - 0.5) * side, (0.5 - c) * side)
    f = 1 + variation * np.sin(3 * np.pi * x / side) * np.cos(2 * np.pi * y / side)
    imgs = []
    for l in lights:
        d = np.asarray(l["position"]) - np.stack([x, y, 0 * x], -1)
        r2 = (d * d).sum(-1)
        shade = l["intensity"] / np.pi * d[..., 2] / r2**1.5
        imgs.append((np.asarray(albedo) * (f * shade)[..., None]).astype(np.float32))
    return imgs, f


FOUR = [*LIGHTS, {"position": [-0.5, -0.6, 1.7], "intensity": 4.0}]


def test_a_flat_capture_is_said_to_be_flat(cache, tmp_path, monkeypatch, capsys):
    """A capture of a flat patch (3 lights) has no relief the fit could measure, yet the
    simulator's smallest relief is not flat: the fit warns, and summary.json holds photometric
    stereo's albedo (the true one) and slope (~0)."""
    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    albedo = np.array([0.6, 0.45, 0.4])
    imgs, _ = _flat_capture(64, 0.6, albedo, FOUR)
    capsys.readouterr()
    p, s, _ = _fit_exrs(tmp_path / "flat", imgs, FOUR, 0.6, tmp_path / "o", capsys)
    err = capsys.readouterr().err
    ps = s["photometric_stereo"]
    assert np.allclose(ps["albedo_linear"], albedo, rtol=1e-3) and ps["relief_slope_deg"] < 0.01
    assert ps["tilt_deg"] < 0.01 and s["relief_slope_deg"] > 0.1
    assert "looks flat" in err, err
    assert s["depth_at_bound"] in (None, "lower")
    assert not s["albedo_map_removed"] and not (tmp_path / "o" / "albedo_map.exr").exists()


def test_an_albedo_that_varies_is_taken_out_before_the_fit(cache, tmp_path, monkeypatch, capsys):
    """A +-30 % albedo over a flat patch: the fit has one albedo and read such a variation as
    relief (4x too deep, probe 50); photometric stereo's albedo map is divided out first, written
    as albedo_map.exr, and put back into the re-renders (which then match the captures)."""
    from drlab.framework.imaging.files import read_exr

    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    albedo = np.array([0.6, 0.45, 0.4])
    imgs, f = _flat_capture(64, 0.6, albedo, FOUR, variation=0.3)
    capsys.readouterr()
    p, s, _ = _fit_exrs(tmp_path / "v", imgs, FOUR, 0.6, tmp_path / "o", capsys)
    err = capsys.readouterr().err
    assert "the albedo varies across the patch" in err and s["albedo_map_removed"], err
    amap = read_exr(tmp_path / "o" / "albedo_map.exr")[0][..., 0]
    inner = (slice(1, -1), slice(1, -1))  # (the 3 x 3 median's edge rows)
    assert np.abs(amap - f / f.mean())[inner].max() < 0.01
    # the patch's mean albedo, and re-renders with the capture's albedo map
    assert np.allclose(p["albedo_linear"], albedo * f.mean(), rtol=0.03), p["albedo_linear"]
    for k, a in enumerate(imgs):
        r = read_exr(tmp_path / "o" / f"rerender_{k}.exr")[0]
        assert abs(np.corrcoef(r.ravel(), a.ravel())[0, 1]) > 0.95
