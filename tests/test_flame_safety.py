"""FLAME loader against hostile pickles: every scipy sparse matrix and dense array the restricted
unpickler builds is checked before use. The hostile files are loaded in a subprocess, so a
segfault (what an unchecked ``toarray()`` did) fails the test instead of killing pytest."""

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from drlab.framework.errors import MeshError
from drlab.framework.faces.flame import check_sparse, load_flame

PROBE = """
import json, sys
from drlab.framework.errors import MeshError
from drlab.framework.faces.flame import load_flame
out = {}
for path in sys.argv[1:]:
    try:
        load_flame(path)
        out[path] = "loaded"
    except MeshError as e:
        out[path] = "MeshError: " + str(e)
print(json.dumps(out))
"""


def _model(**over):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    d = {"v_template": v, "shapedirs": np.zeros((4, 3, 2)), "f": np.array([[0, 1, 2], [0, 2, 3]])}
    d.update(over)
    return d


def _csc(**tamper):
    """A valid 4x3 csc matrix whose arrays are then replaced without scipy's checks."""
    m = sp.csc_matrix(np.arange(12, dtype=np.float64).reshape(4, 3) + 1)
    for k, val in tamper.items():
        m.__dict__[k] = val
    return m


HOSTILE = {
    # indices far past the 4 rows: toarray() wrote out of bounds (segfault)
    "indices_out_of_range": _model(v_template=_csc(indices=np.full(12, 10**8, np.int32))),
    "negative_index": _model(v_template=_csc(indices=np.full(12, -7, np.int32))),
    # indptr jumping past the data: toarray() read out of bounds
    "indptr_past_data": _model(v_template=_csc(indptr=np.array([0, 10**7, 11, 12], np.int32))),
    "indptr_decreasing": _model(v_template=_csc(indptr=np.array([0, 8, 4, 12], np.int32))),
    "indptr_wrong_length": _model(v_template=_csc(indptr=np.array([0, 12], np.int32))),
    "data_shorter": _model(v_template=_csc(data=np.ones(3))),
    "bad_shape": _model(v_template=_csc(_shape=(4, -3))),
    "huge_shape": _model(v_template=_csc(_shape=(10**6, 10**6))),
    "object_indices": _model(v_template=_csc(indices=np.array([object()] * 12))),
    # a sparse matrix in a key drlab does not even use is checked too
    "unused_key_coo": _model(J_regressor=sp.coo_matrix(np.eye(4))),
    # dense arrays: wrong dtype, NaN, wrong shapes, non-string names
    "object_template": _model(v_template=np.array([[None] * 3] * 4, dtype=object)),
    "nan_exprdirs": _model(exprdirs=np.full((4, 3, 1), np.nan)),
    "float_labels": _model(labels=np.array([0.5, 0, 0, 0])),
    "pivots_wrong": _model(pivots=np.zeros((3, 3))),
    "names_not_list": _model(label_names=7),
}


def _coo_bypass(d):
    """coo_matrix checks its coordinates when built: put a bad row in afterwards."""
    m = d["J_regressor"]
    row = np.array([0, 1, 2, 9**9])
    if "coords" in m.__dict__:  # scipy >= 1.13
        m.__dict__["coords"] = (row, m.__dict__["coords"][1])
    else:
        m.__dict__["row"] = row
    return d


def test_hostile_pickles_give_one_clean_mesh_error(tmp_path):
    paths = []
    for name, model in HOSTILE.items():
        if name == "unused_key_coo":
            model = _coo_bypass(model)
        p = tmp_path / f"{name}.pkl"
        p.write_bytes(pickle.dumps(model, protocol=2))
        paths.append(str(p))
    r = subprocess.run(
        [sys.executable, "-c", PROBE, *paths], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, f"loader crashed (rc {r.returncode}): {r.stderr[-2000:]}"
    got = json.loads(r.stdout.strip().splitlines()[-1])
    for path in paths:
        msg = got[path]
        assert msg.startswith("MeshError: "), (path, msg)
        assert "\n" not in msg and path in msg, msg
    # the problem is named
    by = {k: got[str(tmp_path / f"{k}.pkl")] for k in HOSTILE}
    assert "index out of range" in by["indices_out_of_range"]
    assert "indptr" in by["indptr_past_data"] and "indptr" in by["indptr_decreasing"]
    assert "J_regressor" in by["unused_key_coo"]
    assert "too large" in by["huge_shape"]
    assert "numeric" in by["object_template"] and "exprdirs" in by["nan_exprdirs"]


def test_valid_sparse_template_still_loads(tmp_path):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    p = tmp_path / "ok.pkl"
    model = _model(v_template=sp.csr_matrix(v), J_regressor=sp.csc_matrix(np.eye(2, 4)))
    p.write_bytes(pickle.dumps(model, protocol=2))
    fm = load_flame(p, normalize=False)
    assert np.allclose(fm.template.numpy(), v)


def test_check_sparse_rebuilds_from_checked_arrays(tmp_path):
    m = _csc()
    m.__dict__["maxprint"] = object()  # any other attribute is dropped by the rebuild
    r = check_sparse(m, "x")
    assert r is not m and np.array_equal(r.toarray(), m.toarray())
    with pytest.raises(ValueError, match=r"x: sparse index out of range \(0\.\.3\)"):
        check_sparse(_csc(indices=np.full(12, 4, np.int32)), "x")  # 4 rows: 0..3
    # sparse types other than csc/csr/coo are not unpickled at all
    p = tmp_path / "lil.pkl"
    p.write_bytes(pickle.dumps(_model(extra=sp.lil_matrix((2, 2))), protocol=2))
    with pytest.raises(MeshError, match="refusing to unpickle global"):
        load_flame(p)
