"""A researcher's own face model in FLAME's file layout (synthetic files, no FLAME weights):
the loader's framing, size limits, float32 range, Python-2 pickles, name errors, gradients."""

import copy
import io
import pickle
import pickletools
import zipfile

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from drlab.framework.errors import MeshError
from drlab.framework.faces import flame
from drlab.framework.faces.flame import load_flame


def _icosphere(n_sub: int = 1):
    """(V (N,3) float64 unit sphere, F (M,3) uint32) by subdividing an icosahedron."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t]]
    v += [[0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4]]
    f += [[11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8]]
    f += [[3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    v = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(n_sub):
        mid, nf = {}, []
        for a, b, c in f:
            m = []
            for i, j in ((a, b), (b, c), (c, a)):
                key = (min(i, j), max(i, j))
                if key not in mid:
                    p = v[i] + v[j]
                    v.append(p / np.linalg.norm(p))
                    mid[key] = len(v) - 1
                m.append(mid[key])
            nf += [[a, m[0], m[2]], [b, m[1], m[0]], [c, m[2], m[1]], m]
        f = nf
    return np.array(v), np.array(f, dtype=np.uint32)


def _flame_dict(scale=0.1, k=12, dtype=np.float64):
    """A FLAME-layout dict: a head of radius `scale` (metres like FLAME), (N,3,k) shapedirs,
    posedirs, a csc J_regressor, weights, kintree_table, bs_style / bs_type strings."""
    v, f = _icosphere(1)
    n = len(v)
    rng = np.random.default_rng(0)
    return {
        "v_template": (v * scale).astype(dtype),
        "f": f,
        "shapedirs": rng.normal(scale=1e-2 * scale, size=(n, 3, k)).astype(dtype),
        "posedirs": rng.normal(scale=1e-4, size=(n, 3, 36)).astype(dtype),
        "J_regressor": sp.csc_matrix(np.eye(5, n)),
        "weights": np.full((n, 5), 0.2, dtype=dtype),
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


class _Py2Pickler(pickle._Pickler):
    """Pickles as Python 2's cPickle did (FLAME's files): str and bytes as 8-bit STRING opcodes
    (read back with encoding='latin1'), Python 2 module names for numpy / scipy globals."""

    dispatch = copy.copy(pickle._Pickler.dispatch)
    MODULES = {
        "numpy._core.multiarray": "numpy.core.multiarray",
        "scipy.sparse._csc": "scipy.sparse.csc",
    }

    def _py2_string(self, raw: bytes, memo_obj):
        n = len(raw)
        head = (
            pickle.SHORT_BINSTRING + bytes([n])
            if n < 256
            else pickle.BINSTRING + n.to_bytes(4, "little")
        )
        self.write(head + raw)
        self.memoize(memo_obj)

    def _save_bytes(self, obj):
        self._py2_string(obj, obj)

    def _save_str(self, obj):
        self._py2_string(obj.encode("latin1"), obj)

    def save_global(self, obj, name=None):  # classes and functions (numpy's _reconstruct)
        module = self.MODULES.get(obj.__module__, obj.__module__)
        self.write(pickle.GLOBAL + f"{module}\n{name or obj.__qualname__}\n".encode())
        self.memoize(obj)

    dispatch[bytes] = _save_bytes
    dispatch[str] = _save_str
    dispatch[type] = save_global


def _py2_dumps(obj) -> bytes:
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


def test_python2_latin1_pickle_loads_like_the_npz(tmp_path):
    d = _flame_dict()
    raw = _py2_dumps(d)
    opcodes = {op.name for op, _, _ in pickletools.genops(raw)}
    assert b"numpy.core.multiarray\n_reconstruct" in raw and b"scipy.sparse.csc\n" in raw
    assert "SHORT_BINSTRING" in opcodes and not any("UNICODE" in o for o in opcodes)
    (tmp_path / "py2.pkl").write_bytes(raw)
    arrays = {k: v for k, v in d.items() if isinstance(v, np.ndarray)}
    np.savez(tmp_path / "same.npz", **arrays)
    a = load_flame(tmp_path / "py2.pkl", n_shape=8)
    b = load_flame(tmp_path / "same.npz", n_shape=8)
    assert (a.n_shape, a.n_expr, a.n_vertices) == (8, 4, len(d["v_template"]))
    for x, y in ((a.template, b.template), (a.shapedirs, b.shapedirs), (a.exprdirs, b.exprdirs)):
        assert torch.equal(x, y)


def test_default_is_normalised_and_maps_back(tmp_path):
    """FaceModel and the rigs assume normalised coordinates; FLAME files are in metres."""
    d = _flame_dict(scale=0.1)
    np.savez(tmp_path / "m.npz", v_template=d["v_template"], f=d["f"], shapedirs=d["shapedirs"])
    fm = load_flame(tmp_path / "m.npz", n_shape=12)
    radius = fm.template.norm(dim=1).max().item()
    assert radius == pytest.approx(1.0, abs=1e-6)
    back = fm.normalization.invert(fm.template.double().numpy())
    assert np.allclose(back, d["v_template"], atol=1e-8)
    # the directions are scaled with the template: same shape change in the file's units
    dv = fm.normalization.invert(fm.vertices(torch.ones(12)).double().numpy()) - back
    assert np.allclose(dv, d["shapedirs"].sum(-1), atol=1e-7)
    assert all(np.linalg.norm(p.numpy()) <= 1.0 + 1e-6 for p in fm.pivots.values())
    raw = load_flame(tmp_path / "m.npz", n_shape=12, normalize=False)
    assert raw.normalization is None and raw.template.norm(dim=1).max().item() == pytest.approx(0.1)


def test_the_normalised_model_is_the_similarity_image_of_the_raw_one(tmp_path):
    """With normalize=True every mesh of the model, for any identity AND expression, is the
    normalisation's image of the raw model's mesh: the shape and expression directions are
    scaled with the template (FLAME layout: 12 components, the first 8 shape, the rest
    expression)."""
    d = _flame_dict(scale=0.1, k=12)
    np.savez(tmp_path / "m.npz", v_template=d["v_template"], f=d["f"], shapedirs=d["shapedirs"])
    fm = load_flame(tmp_path / "m.npz", n_shape=8)
    raw = load_flame(tmp_path / "m.npz", n_shape=8, normalize=False)
    assert (fm.n_shape, fm.n_expr) == (8, 4) and fm.normalization.scale > 5
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        beta, psi = torch.randn(8, generator=g), 2 * torch.randn(4, generator=g)
        want = fm.normalization.apply(raw.vertices(beta, psi).double().numpy())
        got = fm.vertices(beta, psi).double().numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)
    # the expression alone moves the normalised face by scale x the raw displacement
    psi = torch.ones(4)
    d_raw = (raw.vertices(None, psi) - raw.template).double().numpy()
    d_norm = (fm.vertices(None, psi) - fm.template).double().numpy()
    np.testing.assert_allclose(d_norm, fm.normalization.scale * d_raw, atol=1e-5)


def test_file_pivots_are_normalised_with_the_mesh_and_to_keeps_every_field(tmp_path):
    """Pivots stored in the file (the file's units) go through the same normalisation as the
    vertices; `FaceModel.to` keeps every field (the normalisation that maps results back to
    the file's units, the pivots, names, uvs), casting only the floating tensors."""
    import dataclasses

    from drlab.framework.geometry.mesh import Normalization

    d = _flame_dict(scale=0.1, k=12)
    piv = np.array([[-0.03, 0.02, 0.09], [0.03, 0.02, 0.09], [0.0, 0.0, 0.1], [0.0, -0.03, 0.09]])
    kw = dict(v_template=d["v_template"] + [0.5, 0.2, -0.1], f=d["f"], shapedirs=d["shapedirs"])
    np.savez(tmp_path / "m.npz", pivots=piv + [0.5, 0.2, -0.1], **kw)
    fm = load_flame(tmp_path / "m.npz", n_shape=8)
    raw = load_flame(tmp_path / "m.npz", n_shape=8, normalize=False)
    assert isinstance(fm.normalization, Normalization) and fm.normalization.scale > 5
    for k, p in raw.pivots.items():
        want = fm.normalization.apply(p.double().numpy()[None])[0]
        np.testing.assert_allclose(fm.pivots[k].double().numpy(), want, atol=1e-6)
    moved = fm.to(dtype=torch.float64)
    for f in dataclasses.fields(fm):
        a, b = getattr(fm, f.name), getattr(moved, f.name)
        if isinstance(a, torch.Tensor):
            assert torch.equal(a.double() if a.is_floating_point() else a, b), f.name
            assert b.dtype == (torch.float64 if a.is_floating_point() else a.dtype), f.name
        elif f.name == "pivots":
            assert a.keys() == b.keys() and all(torch.equal(a[k].double(), b[k]) for k in a)
        else:
            assert b is a or b == a, f.name


def test_values_past_float32_are_refused(tmp_path):
    d = _flame_dict()
    v = d["v_template"].copy()
    v[0, 0] = 1e300
    np.savez(tmp_path / "big.npz", v_template=v, f=d["f"], shapedirs=d["shapedirs"])
    with pytest.raises(MeshError, match=r"big\.npz: 'v_template' has values beyond float32") as e:
        load_flame(tmp_path / "big.npz", normalize=False)
    assert "\n" not in str(e.value)


def _npz_declaring(path, key, shape, dtype="<u1"):
    """An .npz whose member `key` declares `shape` in its header but holds 64 bytes."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        head, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    d = _flame_dict()
    with zipfile.ZipFile(path, "w") as z:
        for k in ("v_template", "f", "shapedirs"):
            if k != key:
                buf = io.BytesIO()
                np.save(buf, d[k])
                z.writestr(f"{k}.npy", buf.getvalue())
        z.writestr(f"{key}.npy", head.getvalue() + bytes(64))


def test_huge_npz_member_refused_by_its_header(tmp_path):
    path = tmp_path / "huge.npz"
    _npz_declaring(path, "shapedirs", (flame.MAX_DENSE_ELEMENTS + 1,))
    with pytest.raises(MeshError, match=r"huge\.npz: key 'shapedirs' is too large") as e:
        load_flame(path)
    assert "\n" not in str(e.value)


def test_unused_npz_members_are_not_read(tmp_path):
    """posedirs, J_regressor, textures ... are not used: neither decompressed nor refused."""
    path = tmp_path / "extra.npz"
    _npz_declaring(path, "posedirs", (10**12,), dtype="<f8")  # truncated and huge
    fm = load_flame(path, n_shape=4)
    assert fm.n_shape == 4 and fm.n_expr == 8


def test_file_over_the_size_limit_is_refused_before_reading(tmp_path, monkeypatch):
    path = tmp_path / "big.pkl"
    path.write_bytes(pickle.dumps(_flame_dict(), protocol=2))
    monkeypatch.setattr(flame, "MAX_FILE_BYTES", 1000)
    with pytest.raises(MeshError, match=r"big\.pkl: file is too large for a face model"):
        load_flame(path)


def test_unknown_expression_or_label_names_say_what_exists(tmp_path):
    d = _flame_dict()
    np.savez(tmp_path / "m.npz", v_template=d["v_template"], f=d["f"], shapedirs=d["shapedirs"])
    fm = load_flame(tmp_path / "m.npz", n_shape=10)
    with pytest.raises(ValueError, match=r"unknown expression 'jaw_open'.*expr_000, expr_001$"):
        fm.expression(jaw_open=1.0)
    # an unlabelled model has one label, skin: asking it for the eyes says so (it returned an
    # empty mask, under drlab's six label names the file never had)
    with pytest.raises(ValueError, match=r"unknown label 'eyes'; this face model has: skin$"):
        fm.label_mask("eyes")
    assert bool(fm.label_mask("skin").all())
    lab = np.zeros(len(d["v_template"]), np.int64)
    lab[:5] = 3
    np.savez(tmp_path / "l.npz", v_template=d["v_template"], f=d["f"], shapedirs=d["shapedirs"],
             labels=lab)  # fmt: skip
    fm = load_flame(tmp_path / "l.npz", n_shape=10)
    with pytest.raises(ValueError, match=r"unknown label 'ears'.*skin, eyebrows"):
        fm.label_mask("ears")
    assert int(fm.label_mask("nose").sum()) == 5


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dvertices_dbeta_matches_central_differences(tmp_path, dtype):
    d = _flame_dict(dtype=dtype)
    np.savez(tmp_path / "m.npz", v_template=d["v_template"], f=d["f"], shapedirs=d["shapedirs"])
    fm = load_flame(tmp_path / "m.npz", n_shape=12).to(dtype=torch.float64)
    beta = torch.linspace(-0.5, 0.5, 12, dtype=torch.float64, requires_grad=True)
    w = torch.randn(
        fm.n_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    (grad,) = torch.autograd.grad((fm.vertices(beta) * w).sum(), beta)
    h = 1e-3
    for k in range(12):
        e = torch.zeros(12, dtype=torch.float64)
        e[k] = h
        with torch.no_grad():
            fd = ((fm.vertices(beta + e) - fm.vertices(beta - e)) * w).sum() / (2 * h)
        assert (grad[k] / fd).item() == pytest.approx(1.0, abs=1e-9)


def test_out_of_memory_while_unpickling_is_one_clear_line(tmp_path, monkeypatch):
    class _NoMemory(flame.SafeUnpickler):
        def load(self):
            raise MemoryError("Unable to allocate 11.2 GiB")

    path = tmp_path / "m.pkl"
    path.write_bytes(pickle.dumps(_flame_dict(), protocol=2))
    monkeypatch.setattr(flame, "SafeUnpickler", _NoMemory)
    with pytest.raises(MeshError, match=r"m\.pkl: not enough memory to read the face model$"):
        load_flame(path)


def test_drlab_render_takes_a_face_model_file(tmp_path):
    """`drlab render MODEL.npz` renders the model's template (in the file's units: the render
    frames it itself) with its labels; a model file with NaN is one line, exit 2, no output."""
    import json
    import subprocess
    import sys

    d = _flame_dict(scale=0.1)
    labels = (d["v_template"][:, 2] > 0.05).astype(np.int64) * 3  # the front as "nose"
    model = {k: d[k] for k in ("v_template", "f", "shapedirs")}
    np.savez(tmp_path / "m.npz", labels=labels, **model)
    cmd = [sys.executable, "-m", "drlab", "render", "m.npz", "--passes", "mask,segments"]
    r = subprocess.run([*cmd, "--res", "16", "--spp", "1", "--out", "o"], cwd=tmp_path,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    man = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert man["label_names"][3] == "nose"
    # without labels the segments pass is refused (it rendered six channels the file never had)
    np.savez(tmp_path / "u.npz", **model)
    r = subprocess.run([*cmd[:4], "u.npz", *cmd[5:], "--out", "o3"], cwd=tmp_path,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "needs per-vertex labels" in r.stderr, r.stderr
    assert not (tmp_path / "o3").exists()
    from drlab.framework.imaging.files import read_exr

    mask = read_exr(tmp_path / "o" / man["views"][0]["files"]["mask"])[0]
    assert mask.mean() > 0.05 and man["normalization"]["scale"] > 5  # a 0.1-radius head
    bad = {k: d[k].copy() for k in ("v_template", "f", "shapedirs")}
    bad["v_template"][0, 0] = np.nan
    np.savez(tmp_path / "bad.npz", **bad)
    r = subprocess.run([*cmd[:4], "bad.npz", "--out", "o2"], cwd=tmp_path,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o2").exists()
