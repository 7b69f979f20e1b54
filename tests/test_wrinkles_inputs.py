"""`drlab fit wrinkles` inputs a user's own capture pipeline produces: EXR channel layouts,
alpha, PNG gamma, exposure scale and noise, and the lights file (one-line refusals)."""

import json

import numpy as np
import pytest

from drlab.framework.cli.main import main
from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.cli import check_images, read_capture, read_lights


def _ramp(n=64) -> np.ndarray:
    """(n, n, 3) float32 linear image whose channels differ (R > G > B), with contrast."""
    rng = np.random.default_rng(0)
    g = rng.uniform(0.2, 0.8, size=(n, n)).astype(np.float32)
    return np.stack([g, 0.6 * g, 0.3 * g], -1)


def _exr(path, planes: dict):
    import OpenEXR

    data = {k: np.ascontiguousarray(v) for k, v in planes.items()}
    OpenEXR.File(
        {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, data
    ).write(str(path))
    return path


def test_exr_colour_channels_are_found_by_name(tmp_path):
    """A layered EXR (`diffuse.R` ...) keeps R, G, B in that order (the file stores channels
    sorted by name, B first); grey Y with alpha is grey; X, Y, Z, luminance/chroma, two
    layers and UINT channels are refused, not read as R, G, B."""
    a = _ramp()
    rgb = {c: a[..., i] for i, c in enumerate("RGB")}
    got = read_capture(_exr(tmp_path / "layer.exr", {f"diffuse.{c}": v for c, v in rgb.items()}))
    np.testing.assert_array_equal(got, a)
    grey = read_capture(_exr(tmp_path / "ya.exr", {"Y": a[..., 0], "A": np.ones_like(a[..., 0])}))
    np.testing.assert_array_equal(grey, np.repeat(a[..., :1], 3, -1))
    bad = {
        "xyz": ({c: a[..., i] for i, c in enumerate("XYZ")}, "need R, G, B or Y"),
        "ycc": ({"Y": a[..., 0], "RY": a[..., 1], "BY": a[..., 2]}, "need R, G, B or Y"),
        "two": (
            {**{f"a.{c}": v for c, v in rgb.items()}, **{f"b.{c}": v for c, v in rgb.items()}},
            "several colour layers",
        ),
        "uint": ({c: (v * 1000).astype(np.uint32) for c, v in rgb.items()}, "need float"),
    }
    for name, (planes, why) in bad.items():
        with pytest.raises(DrlabInputError, match=why) as e:
            read_capture(_exr(tmp_path / f"{name}.exr", planes))
        assert f"{name}.exr" in str(e.value) and "\n" not in str(e.value)


def test_transparent_pixels_are_refused(tmp_path):
    """Alpha is dropped only where it is opaque everywhere: transparent pixels (RGBA PNG,
    palette PNG with tRNS, EXR A < 1) are not part of the patch."""
    from PIL import Image

    rgb8 = (np.random.default_rng(1).uniform(0.2, 0.9, size=(64, 64, 3)) * 255).astype(np.uint8)
    rgba = np.concatenate([rgb8, np.full((64, 64, 1), 255, np.uint8)], -1)
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    assert read_capture(tmp_path / "opaque.png").shape == (64, 64, 3)
    rgba[:10, :10, 3] = 0
    Image.fromarray(rgba).save(tmp_path / "holes.png")
    with pytest.raises(DrlabInputError, match="alpha below 1 at 100 pixel"):
        read_capture(tmp_path / "holes.png")
    a = _ramp()
    planes = {**{c: a[..., i] for i, c in enumerate("RGB")}, "A": np.full(a.shape[:2], 0.5)}
    with pytest.raises(DrlabInputError, match="alpha below 1"):
        read_capture(
            _exr(tmp_path / "half_alpha.exr", {k: np.float32(v) for k, v in planes.items()})
        )


def test_png_gamma_chunk_is_honoured(tmp_path):
    """A PNG whose gAMA chunk says 1.0 holds linear values (a raw converter's 16-bit output);
    one with sRGB's 1/2.2 (or none) is decoded with the sRGB curve."""
    import png

    from drlab.framework.imaging.srgb import srgb_to_linear

    v = np.random.default_rng(2).integers(0, 65536, size=(64, 64)).astype(np.uint16)
    for gamma in (1.0, 0.45455, None):
        kw = {} if gamma is None else {"gamma": gamma}
        with open(tmp_path / "g.png", "wb") as f:
            png.Writer(64, 64, greyscale=True, bitdepth=16, **kw).write(f, v.tolist())
        x = v.astype(np.float64) / 65535
        want = x if gamma == 1.0 else srgb_to_linear(x)
        np.testing.assert_allclose(read_capture(tmp_path / "g.png")[..., 0], want, atol=1e-6)


def test_image_checks_are_exposure_free_and_keep_sensor_noise():
    """The contrast check does not depend on the exposure's units (a float32 variance of
    values near 1e-20 underflows to 0), noise below a subtracted black level is kept, and
    values far below zero are refused."""
    a = _ramp()
    for s in (1e-25, 1.0, 1e25):
        assert check_images(["a.exr"], [a * np.float32(s)]) == 64
    noisy = a + np.random.default_rng(3).normal(0, 0.02, a.shape).astype(np.float32)
    noisy[:4] = -0.01  # dark-frame-subtracted noise in a shadow
    assert check_images(["n.exr"], [noisy]) == 64
    with pytest.raises(DrlabInputError, match="values down to -0.5"):
        check_images(["neg.exr"], [np.where(a > 0.7, -0.5, a).astype(np.float32)])


LIGHT = {"position": [0.5, 0.1, 1.5], "intensity": 3.0}


@pytest.mark.parametrize(
    "text, why",
    [
        (json.dumps([{"position": ["0.5", "0", "1.5"], "intensity": 3}]), "str '0.5' where a"),
        (json.dumps([{**LIGHT, "intensity": "3"}]), "intensity has str"),
        (json.dumps([{**LIGHT, "color": [1, 0.9, 0.8]}]), "unknown key 'color'"),
        (json.dumps([{**LIGHT, "intensty": 5}]), "unknown key 'intensty'"),
        (json.dumps({"lights": [LIGHT], "units": "mm"}), "unknown key 'units'"),
        ("[" * 50000 + "]" * 50000, "nested too deeply"),
        (json.dumps([{**LIGHT, "position": [0, 0, 1e300]}]), "world units away"),
        (json.dumps([{**LIGHT, "position": [0, 0, 10**400]}]), "out of range"),
    ],
)
def test_lights_file_refusals(tmp_path, text, why):
    f = tmp_path / "l.json"
    f.write_text(text)
    with pytest.raises(DrlabInputError, match=why) as e:
        read_lights(f, 1)
    assert "\n" not in str(e.value) and str(f) in str(e.value)


def test_lights_file_size_bom_and_directory(tmp_path):
    """A huge file is refused before it is parsed; a UTF-8 BOM (Windows editors) is fine; a
    directory is named as one."""
    f = tmp_path / "l.json"
    f.write_text(json.dumps([LIGHT] * 30000))
    with pytest.raises(DrlabInputError, match="at most"):
        read_lights(f, 1)
    f.write_bytes(b"\xef\xbb\xbf" + json.dumps([LIGHT]).encode())
    pos, inten = read_lights(f, 1)
    assert pos.tolist() == [LIGHT["position"]] and inten.tolist() == [3.0]
    with pytest.raises(DrlabInputError, match="is a directory"):
        read_lights(tmp_path, 1)


def test_two_lights_at_one_position_warn(tmp_path):
    """Two lights at the same place (a copy-paste slip) give no new direction: one warning
    naming the pair; lights apart by a millimetre of a 1.5 m distance do not warn."""
    import warnings

    f = tmp_path / "l.json"
    other = {"position": [-0.8, 0.0, 1.5], "intensity": 3.0}
    f.write_text(json.dumps([LIGHT, other, dict(LIGHT, intensity=5.0)]))
    with pytest.warns(UserWarning, match="lights 0 and 2 are at the same position"):
        read_lights(f, 3)
    near = dict(LIGHT, position=[LIGHT["position"][0] + 1e-3, *LIGHT["position"][1:]])
    f.write_text(json.dumps([LIGHT, other, near]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_lights(f, 3)


@pytest.mark.parametrize(
    "extra, why",
    [
        (["--budget", "99999999999999999999"], "--budget 99999999999999999999: must be in"),
        (["--side", "1e30"], "--side 1e+30: must be in"),
        (["--side", "1e-30"], "--side 1e-30: must be in"),
        (["--budget", "1"], "--budget 1: must be in [3, "),  # it spent 3
    ],
)
def test_cli_out_of_range_numbers_exit_2(tmp_path, capsys, extra, why):
    """Numbers past what the fit can use are one line and exit 2 (a huge budget crashed PSO
    with a numpy casting error; a side of 1e30 fitted an albedo of 3e11)."""
    from drlab.framework.imaging.files import write_exr

    write_exr(tmp_path / "k0.exr", _ramp())
    (tmp_path / "l.json").write_text(json.dumps([LIGHT]))
    out = tmp_path / "out"
    args = [str(tmp_path / "k0.exr"), "--lights", str(tmp_path / "l.json"), "--out", str(out)]
    rc = main(["fit", "wrinkles", *args, *extra, "quick=true"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and why in err, err
    assert not out.exists()


def test_a_missing_image_with_an_equals_sign_is_a_missing_image(tmp_path, capsys):
    """ "shots/a=1.exr" is a file name, not a KEY=VALUE override (its key is not a dotted name):
    missing, it is said to be missing (it was taken for a bad override)."""
    from drlab.framework.imaging.files import write_exr

    write_exr(tmp_path / "k0.exr", _ramp())
    (tmp_path / "l.json").write_text(json.dumps([LIGHT, LIGHT]))
    out = tmp_path / "out"
    gone = str(tmp_path / "a=1.exr")
    args = [gone, str(tmp_path / "k0.exr"), "--lights", str(tmp_path / "l.json"), "--out", str(out)]
    rc = main(["fit", "wrinkles", *args, "quick=true"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == f"drlab fit: {gone}: no such file", err
    assert not out.exists()


def test_json_outputs_are_strict():
    """NaN / inf never reach params.json or summary.json as `NaN` (not JSON)."""
    from drlab.runs.wrinkles.cli import json_text

    text = json_text({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2.5}})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": {"d": 2.5}}


def test_images_past_the_simulators_size_are_refused_up_front():
    """4100 px: refused with the other image checks (it failed after the whole fit, 39 s and
    1.6 GB later, naming neither the image nor the remedy)."""
    from drlab.runs.wrinkles.cli import MAX_SIZE, check_images

    big = np.broadcast_to(np.float32(0.5), (MAX_SIZE + 4, MAX_SIZE + 4, 3))
    with pytest.raises(DrlabInputError, match=r"big.exr: image is 4100x4100; at most 4096x4096"):
        check_images(["big.exr"], [big])


def test_a_png_with_clipped_highlights_warns(tmp_path):
    """8-bit PNG with 10 % of its values at 255: a warning naming the file (it was silent);
    one with a few (0.2 %) does not warn."""
    import warnings

    from PIL import Image

    from drlab.runs.wrinkles.cli import read_capture

    g = np.random.default_rng(1).integers(20, 250, size=(64, 64, 3)).astype(np.uint8)
    for frac, warns in ((0.10, True), (0.002, False)):
        a = g.copy()
        a.reshape(-1)[: int(frac * a.size)] = 255
        Image.fromarray(a).save(tmp_path / "c.png")
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            read_capture(tmp_path / "c.png")
        said = [str(w.message) for w in seen if "top code" in str(w.message)]
        assert bool(said) == warns, (frac, said)
        if warns:
            assert said[0].startswith(f"{tmp_path / 'c.png'}: 10.0 % of its values")


def test_a_truncated_exr_is_one_line(tmp_path, capfd):
    """A truncated EXR among the captures: one line saying so (OpenEXR printed its own error
    on stderr and a warning on stdout besides drlab's line), exit 2, nothing written."""
    from drlab.framework.imaging.files import write_exr

    for k in range(2):
        write_exr(tmp_path / f"k{k}.exr", _ramp(96))
    data = (tmp_path / "k1.exr").read_bytes()
    (tmp_path / "k1.exr").write_bytes(data[: len(data) * 3 // 4])
    (tmp_path / "l.json").write_text(json.dumps([LIGHT, {**LIGHT, "position": [0.0, 0.5, 1.5]}]))
    out = tmp_path / "out"
    files = [str(tmp_path / "k0.exr"), str(tmp_path / "k1.exr")]
    capfd.readouterr()
    rc = main(["fit", "wrinkles", *files, "--lights", str(tmp_path / "l.json"), "--out", str(out)])
    got = capfd.readouterr()
    assert rc == 2 and got.out == "", got
    err = got.err.strip().splitlines()
    assert len(err) == 1 and "k1.exr: cannot read image (corrupt or truncated EXR" in err[0], err
    assert not out.exists()
