"""The golden-image plugin (`framework/testing.py`) as a user meets it: NaN never passes, many
channels keep their order, names stay inside the goldens folder, failures say where, and the
fixture catches a golden name used twice. Tiny synthetic images, no rendering."""

import numpy as np
import pytest
import torch

from drlab.framework.imaging.files import write_exr
from drlab.framework.testing import check_golden, compare_images

pytest_plugins = ["pytester"]


def _img(shape, seed=0):
    """A reproducible random float32 image."""
    return np.random.default_rng(seed).random(shape).astype(np.float32)


def _exact(name, image, folder, **kw):
    """check_golden with zero tolerance."""
    return check_golden(name, image, folder, atol=0, pixel_tol=0, max_bad_fraction=0, **kw)


@pytest.mark.parametrize("where", ["one", "all"])
def test_nan_image_fails(tmp_path, where):
    a = _img((8, 8, 3))
    check_golden("g", a, tmp_path, update=True)
    b = a.copy()
    b[(0, 1, 2) if where == "one" else ...] = np.nan
    with pytest.raises(AssertionError, match=r"1 NaN|192 NaN"):
        check_golden("g", b, tmp_path, update=False)


def test_nan_golden_is_not_written(tmp_path):
    with pytest.raises(AssertionError, match="NaN"):
        check_golden("g", np.full((4, 4), np.nan), tmp_path, update=True)
    assert not (tmp_path / "g.exr").exists()


def test_nan_error_counts_as_a_bad_pixel():
    a = _img((4, 4, 1))
    b = a.copy()
    b[0, 0, 0] = np.nan
    assert compare_images(b, a).n_bad == 1


@pytest.mark.parametrize("channels", [2, 6, 12, 16])
def test_many_channels_keep_their_order(tmp_path, channels):
    """Segments of 10+ labels: the EXR lists C10 before C2; read back in index order."""
    a = _img((6, 5, channels))
    check_golden("seg", a, tmp_path, update=True)
    assert _exact("seg", a, tmp_path, update=False).max_abs_error == 0


@pytest.mark.parametrize("image", ["float64", "grad", "bfloat16", "hw"])
def test_inputs_of_every_kind(tmp_path, image):
    a = _img((8, 8, 1)).round(2)
    made = {
        "float64": lambda: a.astype(np.float64),
        "grad": lambda: torch.tensor(a, requires_grad=True) * 1,
        "bfloat16": lambda: torch.tensor(a).to(torch.bfloat16),
        "hw": lambda: a[..., 0],
    }[image]()
    check_golden("k", a, tmp_path, update=True)
    tol = 0.01 if image == "bfloat16" else 0
    assert check_golden("k", made, tmp_path, atol=tol, pixel_tol=tol, max_bad_fraction=0)


@pytest.mark.parametrize("name", ["../out", "/tmp/drlab_golden_abs", "a/../../b", "", "  "])
def test_names_stay_inside_the_goldens_folder(tmp_path, name):
    folder = tmp_path / "goldens"
    with pytest.raises(ValueError, match="golden name"):
        check_golden(name, _img((2, 2)), folder, update=True)
    assert not any(tmp_path.rglob("*.exr"))


def test_names_with_slashes_and_spaces(tmp_path):
    check_golden("views/front view", _img((3, 3)), tmp_path, update=True)
    assert (tmp_path / "views" / "front view.exr").exists()
    assert _exact("views/front view", _img((3, 3)), tmp_path, update=False)


def test_rtol_is_relative_to_the_golden(tmp_path):
    a = _img((8, 8, 3)) + 1.0
    check_golden("r", a, tmp_path, update=True)
    off = a * 1.04
    kw = dict(atol=1, pixel_tol=0, max_bad_fraction=0, update=False)
    assert check_golden("r", off, tmp_path, rtol=0.05, **kw).n_bad == 0
    with pytest.raises(AssertionError, match=r"0 \+ 0.03 \* \|golden\|"):
        check_golden("r", off, tmp_path, rtol=0.03, **kw)


def test_failure_says_where_and_writes_the_images(tmp_path):
    a = _img((16, 16, 3))
    check_golden("f", a, tmp_path, update=True)
    b = a.copy()
    b[2:5, 7:9] += 0.5
    b[3, 8, 1] += 0.25
    with pytest.raises(AssertionError) as e:
        check_golden("f", b, tmp_path, update=False, failure_dir=tmp_path / "fail")
    msg = str(e.value)
    assert "6 pixels" in msg and "rows 2-4, columns 7-8" in msg and "(3, 8, 1)" in msg, msg
    diff = tmp_path / "fail" / "f.diff.exr"
    assert str(diff) in msg and (tmp_path / "fail" / "f.actual.exr").exists()


def test_shape_mismatch_is_clear(tmp_path):
    check_golden("s", _img((8, 8, 3)), tmp_path, update=True)
    with pytest.raises(AssertionError, match=r"\(9, 8, 3\) differs.*--update-goldens"):
        check_golden("s", _img((9, 8, 3)), tmp_path, update=False)
    with pytest.raises(ValueError, match=r"\(H, W\) or \(H, W, C\)"):
        check_golden("s", _img((1, 8, 8, 3)), tmp_path, update=False)


@pytest.mark.parametrize(
    "tol",
    [
        {"atol": -1},
        {"atol": float("nan")},
        {"pixel_tol": float("inf")},
        {"rtol": -0.1},
        {"max_bad_fraction": 2},
        {"max_bad_fraction": "all"},
    ],  # fmt: skip
)
def test_bad_tolerances_are_refused(tmp_path, tol):
    """A negative or NaN tolerance failed identical images; max_bad_fraction=2 passed any."""
    check_golden("t", _img((4, 4)), tmp_path, update=True)
    with pytest.raises(ValueError, match=f"golden check: {next(iter(tol))}="):
        check_golden("t", _img((4, 4)), tmp_path, update=False, **tol)


def test_a_golden_that_cannot_be_read_says_how_to_write_it_again(tmp_path):
    (tmp_path / "c.exr").write_bytes(b"not an exr")
    with pytest.raises(AssertionError, match=r"c.exr cannot be read .*--update-goldens"):
        check_golden("c", _img((4, 4)), tmp_path, update=False)


def test_unwritable_goldens_folder(tmp_path):
    blocker = tmp_path / "goldens"
    blocker.write_text("not a folder")  # root ignores chmod; a file blocks even root
    with pytest.raises(AssertionError, match="cannot write golden"):
        check_golden("x", _img((2, 2)), blocker, update=True)


def test_update_env_values(tmp_path, monkeypatch):
    monkeypatch.setenv("DRLAB_UPDATE_GOLDENS", "yes")
    check_golden("e", _img((2, 2)), tmp_path)
    assert (tmp_path / "e.exr").exists()
    monkeypatch.setenv("DRLAB_UPDATE_GOLDENS", "maybe")
    with pytest.raises(ValueError, match="DRLAB_UPDATE_GOLDENS"):
        check_golden("e", _img((2, 2)), tmp_path)


def test_old_goldens_still_read(tmp_path):
    """Goldens written before the fix (C0..C5, as before) compare unchanged."""
    a = _img((4, 4, 6))
    write_exr(tmp_path / "old.exr", a, [f"C{i}" for i in range(6)])
    assert _exact("old", a, tmp_path, update=False)


_FIXTURE_TESTS = """
import numpy as np
import pytest


def img(seed):
    return np.random.default_rng(seed).random((4, 4, 3)).astype(np.float32)


def test_twice(golden):
    golden.check("t", img(0))
    golden.check("t", img(1))


@pytest.mark.parametrize("k", [0, 1])
def test_same_name(golden, k):
    golden.check("shared", img(k))


@pytest.mark.parametrize("k", [0, 1])
def test_own_name(golden, k):
    golden.check(f"own_{k}", img(k))
"""


def _project(pytester):
    """A user's project: the plugin in conftest.py, the tests above. Its pytest runs in a
    process of its own (`runpytest_subprocess`), as a user's would: pytester's in-process runs
    save and restore ``sys.modules`` around each inner session, and in a process that had
    rendered before (Mitsuba's module alias in ``sys.modules``) the second such session
    crashed the interpreter (a recursion in Dr.Jit's attribute lookup)."""
    pytester.makeconftest('pytest_plugins = ["drlab.framework.testing"]')
    pytester.makepyfile(test_user=_FIXTURE_TESTS)


def test_fixture_missing_then_update_then_pass(pytester):
    _project(pytester)
    first = pytester.runpytest_subprocess("-k", "own")
    first.assert_outcomes(failed=2)
    first.stdout.fnmatch_lines(["*does not exist: run pytest with --update-goldens*"])
    upd = pytester.runpytest_subprocess("-k", "own", "--update-goldens")
    upd.assert_outcomes(passed=2)
    upd.stdout.fnmatch_lines(["drlab: wrote 2 golden(s):", "*goldens/own_0.exr"])
    pytester.runpytest_subprocess("-k", "own").assert_outcomes(passed=2)


def test_fixture_rejects_a_name_used_twice(pytester):
    _project(pytester)
    res = pytester.runpytest_subprocess("-k", "twice or same", "--update-goldens")
    res.assert_outcomes(passed=1, failed=2)
    res.stdout.fnmatch_lines(["*'t' checked twice in one test*", "*'shared' is also written by*"])


def test_a_32px_render_golden_is_exact_over_five_renders(tmp_path):
    """Renders are deterministic, so a 32 px, spp 4 golden holds with zero tolerance, and one
    moved vertex fails it with the pixels named."""
    import trimesh

    from drlab import MeshRenderer, RenderSettings, front_rig

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    r = MeshRenderer(
        m.faces, len(v), front_rig(32), ["normals", "mask"], settings=RenderSettings(spp=4)
    )
    for k, img in r.render(v, seed=2)[0].items():
        check_golden(k, img, tmp_path, update=True)
    for _ in range(5):
        for k, img in r.render(v, seed=2)[0].items():
            _exact(k, img, tmp_path, update=False)
    moved = v.clone()
    moved[int(v[:, 2].argmax()), 2] += 0.3  # the vertex facing the camera
    with pytest.raises(AssertionError, match=r"normals: .* pixels .* in rows"):
        _exact("normals", r.render(moved, seed=2)[0]["normals"], tmp_path, update=False)


def test_gradient_check_helpers_measure_the_scale():
    """`directional_derivatives` on a closed form (d/dth of sum(th^2 + c th) at 0 is c) gives AD
    = FD = c; a gradient scaled by 1.3 reads as slope 1.3 with correlation 1 (what a
    correlation-only check would pass)."""
    from drlab.framework.testing import directional_derivatives, gradient_agreement

    c = torch.tensor([3.0, -1.0, 0.5, 2.0], dtype=torch.float64)
    ad, fd = directional_derivatives(lambda th: (th**2 + c * th).sum(), 4, 1e-3)
    assert np.allclose(ad, c.numpy()) and np.allclose(fd, c.numpy(), rtol=1e-6)
    slope, corr, worst = gradient_agreement(1.3 * ad, fd)
    assert abs(slope - 1.3) < 1e-6 and corr > 0.999999 and worst > 0.1


def test_gradient_agreement_for_one_or_two_directions_and_degenerate_input():
    """The correlation is the cosine of AD and FD: with two directions a gradient 5x wrong in
    one of them reads 0.20 (Pearson's read 1.0 for any two points, and was then set to 1.0);
    equal derivatives read 1 (Pearson's: NaN); one direction gives its sign; FD all zero or
    non-finite is a ValueError, not a NaN slope."""
    from drlab.framework.testing import gradient_agreement

    slope, corr, _ = gradient_agreement([1.0, 5.0], [1.0, 0.0])
    assert slope == pytest.approx(1.0) and corr == pytest.approx(1 / np.sqrt(26))
    assert gradient_agreement([1.0, -2.0], [-1.0, 2.0])[1] == pytest.approx(-1.0)
    assert gradient_agreement([2.0, 2.0, 2.0], [2.0, 2.0, 2.0])[:2] == pytest.approx((1.0, 1.0))
    assert gradient_agreement([-0.5], [0.25]) == pytest.approx((-2.0, -1.0, 3.0))
    with pytest.raises(ValueError, match="every finite difference is 0"):
        gradient_agreement([1.0, 2.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        gradient_agreement([1.0, float("nan")], [1.0, 2.0])
    with pytest.raises(ValueError, match="must be"):
        gradient_agreement([1.0, 2.0], [1.0])


def test_directional_derivatives_refuse_what_they_cannot_measure():
    """A loss that ignores theta (the undeformed vertices rendered: a raw AttributeError), a
    non-scalar loss, and eps of 0 (ZeroDivisionError) or NaN (FD all NaN, no error)."""
    from drlab.framework.testing import directional_derivatives

    v0 = torch.ones(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="does not depend on theta"):
        directional_derivatives(lambda th: (v0**2).sum(), 3, 1e-3)
    with pytest.raises(ValueError, match="scalar tensor"):
        directional_derivatives(lambda th: th * 2, 3, 1e-3)
    for eps in (0, float("nan"), -1e-3, "x"):
        with pytest.raises(ValueError, match="eps must be"):
            directional_derivatives(lambda th: (th**2).sum(), 3, eps)
